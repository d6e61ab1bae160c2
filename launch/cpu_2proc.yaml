# 2-process DDP on one CPU machine (gloo). Note: `--cpu --num_processes 2` silently runs ONE process;
# multi_gpu with use_cpu gives real DDP.
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_CPU
num_machines: 1
num_processes: 2
machine_rank: 0
main_process_ip: 127.0.0.1
main_process_port: 29511
mixed_precision: "no"
use_cpu: true
rdzv_backend: static
same_network: true
