# All GPUs of one machine, DDP (NCCL). Set num_processes to the GPU count.
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 1
num_processes: 8
machine_rank: 0
mixed_precision: bf16
gpu_ids: all
rdzv_backend: static
same_network: true
