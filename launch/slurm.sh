#!/usr/bin/env bash
# Multi-node training under SLURM: one `accelerate launch` per node, rank-0 host as rendezvous.
#   sbatch launch/slurm.sh --config configs/default.yaml train.steps=100000
#SBATCH --job-name=dit-policy
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=64
#SBATCH --output=runs/slurm-%j.out
set -euo pipefail
GPUS_PER_NODE=${GPUS_PER_NODE:-8}
# awk, not head -n 1: head exits after one line, and under pipefail scontrol's SIGPIPE would fail the job
MASTER=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | awk 'NR == 1')
srun bash -c "accelerate launch \
  --multi_gpu --num_machines $SLURM_NNODES --num_processes $((SLURM_NNODES * GPUS_PER_NODE)) \
  --machine_rank \$SLURM_NODEID --main_process_ip $MASTER --main_process_port 29500 \
  --rdzv_backend c10d --mixed_precision bf16 \
  train.py $*"
