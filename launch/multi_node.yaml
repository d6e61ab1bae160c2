# Several machines x GPUs. Launch once per machine with --machine_rank set (see launch/slurm.sh).
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 2
num_processes: 16          # total across machines
machine_rank: 0
main_process_ip: 10.0.0.1  # replace with the rank-0 host
main_process_port: 29500
mixed_precision: bf16
# static: each launcher's --machine_rank is its node rank, and they meet at main_process_ip:port. (accelerate
# 1.16 never reads this key from a config file, since its CLI default `static` always wins, and with
# same_network it hands torchrun a master address, which only the static rendezvous uses.)
rdzv_backend: static
same_network: true
