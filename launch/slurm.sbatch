#!/usr/bin/env bash
# SLURM: N nodes x 4 GPUs; Lightning reads SLURM's environment (one task per GPU).
#   sbatch --nodes 2 launch/slurm.sbatch --config experiments/transport.yaml
#SBATCH --job-name=cage
#SBATCH --ntasks-per-node=4
#SBATCH --gpus-per-node=4
#SBATCH --cpus-per-task=8
#SBATCH --time=48:00:00
set -euo pipefail
# A shared tracking server keeps every node's run in one place (default: sqlite in the working dir).
export MLFLOW_TRACKING_URI=${MLFLOW_TRACKING_URI:-sqlite:///$PWD/mlflow.db}
srun .venv/bin/cage fit --trainer.strategy ddp --trainer.devices 4 --trainer.num_nodes "$SLURM_NNODES" "$@"
