#!/usr/bin/env bash
# Multi-node training under SLURM: one `accelerate launch` per node (launch/multi_node.yaml, its machine count,
# process count, rank and rendezvous host overridden from SLURM's variables), the first node as rendezvous.
#   sbatch launch/slurm.sh --config configs/default.yaml train.steps=100000
# DIT_DRY_RUN=1 prints the per-node command (what srun runs on every node, $SLURM_NODEID unexpanded) instead.
#SBATCH --job-name=dit-policy
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=64
#SBATCH --output=runs/slurm-%j.out
set -euo pipefail
# SLURM_GPUS_PER_NODE reads like "8" or "a100:8"; GPUS_PER_NODE overrides it
GPUS_PER_NODE=${GPUS_PER_NODE:-${SLURM_GPUS_PER_NODE:-8}}
GPUS_PER_NODE=${GPUS_PER_NODE##*:}
MASTER_PORT=${MASTER_PORT:-29500}
# awk, not head -n 1: head exits after one line, and under pipefail scontrol's SIGPIPE would fail the job
MASTER=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | awk 'NR == 1')
# \$SLURM_NODEID is expanded by the bash that srun starts on each node (0 .. nodes-1), not here
CMD="accelerate launch --config_file launch/multi_node.yaml --num_machines $SLURM_NNODES \
--num_processes $((SLURM_NNODES * GPUS_PER_NODE)) --machine_rank \$SLURM_NODEID \
--main_process_ip $MASTER --main_process_port $MASTER_PORT train.py"
if [ "$#" -gt 0 ]; then
    CMD="$CMD $(printf '%q ' "$@")"
    CMD=${CMD% }
fi
if [ "${DIT_DRY_RUN:-0}" = 1 ]; then
    printf '%s\n' "$CMD"
    exit 0
fi
srun bash -c "$CMD"
