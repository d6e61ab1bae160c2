# 2-process DDP on one CPU machine (gloo backend, chosen by accelerate when no GPU is present).
# MULTI_GPU is what starts real torchrun workers; `--cpu --num_processes 2` and MULTI_CPU without MPI
# silently run ONE process (measured).
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 1
num_processes: 2
machine_rank: 0
main_process_ip: 127.0.0.1
main_process_port: 29511
mixed_precision: "no"
use_cpu: true
rdzv_backend: static
same_network: true
