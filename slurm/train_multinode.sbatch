#!/usr/bin/env bash
# Multi-node multi-GPU DDP: nodes x GPUs-per-node tasks. Submit from the repository root:
#   sbatch slurm/train_multinode.sbatch configs/ma2t_uniad_mini.yaml [extra ma2t fit options]
#SBATCH --job-name=ma2t-multinode
#SBATCH --nodes=2
#SBATCH --gres=gpu:8
#SBATCH --ntasks-per-node=8          # = GPUs per node = --trainer.devices
#SBATCH --cpus-per-task=8
#SBATCH --time=24:00:00
#SBATCH --signal=SIGUSR1@90
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=slurm-%x-%j.out
set -euo pipefail
CONFIG=${1:?usage: sbatch slurm/train_multinode.sbatch CONFIG [options]}
shift
[[ -f .venv/bin/activate ]] && source .venv/bin/activate
srun ma2t fit --config "$CONFIG" \
  --trainer.accelerator gpu --trainer.strategy ddp \
  --trainer.devices "$SLURM_NTASKS_PER_NODE" --trainer.num_nodes "$SLURM_NNODES" \
  --data.num_workers "$((SLURM_CPUS_PER_TASK - 1))" "$@"
