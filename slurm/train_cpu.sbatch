#!/usr/bin/env bash
# CPU DDP on one node: one task per process, gloo backend. Submit from the repository root:
#   sbatch slurm/train_cpu.sbatch configs/ma2t_uniad_mini.yaml [extra ma2t fit options]
#SBATCH --job-name=ma2t-cpu
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=2          # = --trainer.devices
#SBATCH --cpus-per-task=1
#SBATCH --time=02:00:00
#SBATCH --signal=SIGUSR1@90          # Lightning checkpoints (hpc_ckpt_N.ckpt) and requeues on SIGUSR1
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=slurm-%x-%j.out
set -euo pipefail
CONFIG=${1:?usage: sbatch slurm/train_cpu.sbatch CONFIG [options]}
shift
[[ -f .venv/bin/activate ]] && source .venv/bin/activate
export OMP_NUM_THREADS=${SLURM_CPUS_PER_TASK:-1}
# No --ckpt_path here: on a requeue Lightning resumes from the newest hpc_ckpt_*.ckpt by itself.
srun ma2t fit --config "$CONFIG" \
  --trainer.accelerator cpu --trainer.strategy ddp \
  --trainer.devices "$SLURM_NTASKS_PER_NODE" --trainer.num_nodes "$SLURM_NNODES" "$@"
