# Several machines x GPUs. Launch once per machine with --machine_rank set (see launch/slurm.sh).
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 2
num_processes: 16          # total across machines
machine_rank: 0
main_process_ip: 10.0.0.1  # replace with the rank-0 host
main_process_port: 29500
mixed_precision: bf16
rdzv_backend: c10d
same_network: true
