#!/usr/bin/env bash
# Single-node multi-GPU DDP: one task per GPU. Submit from the repository root:
#   sbatch slurm/train_gpu.sbatch configs/ma2t_uniad_mini.yaml [extra ma2t fit options]
#SBATCH --job-name=ma2t-gpu
#SBATCH --nodes=1
#SBATCH --gres=gpu:4
#SBATCH --ntasks-per-node=4          # = GPUs per node = --trainer.devices
#SBATCH --cpus-per-task=8
#SBATCH --time=12:00:00
#SBATCH --signal=SIGUSR1@90
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=slurm-%x-%j.out
set -euo pipefail
CONFIG=${1:?usage: sbatch slurm/train_gpu.sbatch CONFIG [options]}
shift
[[ -f .venv/bin/activate ]] && source .venv/bin/activate
srun ma2t fit --config "$CONFIG" \
  --trainer.accelerator gpu --trainer.strategy ddp \
  --trainer.devices "$SLURM_NTASKS_PER_NODE" --trainer.num_nodes "$SLURM_NNODES" \
  --data.num_workers "$((SLURM_CPUS_PER_TASK - 1))" "$@"
