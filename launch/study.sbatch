#!/usr/bin/env bash
# SLURM: a study's members side by side, one per array task (the paper preset trains each on a GPU of its
# own), all filed under one parent run of one MLflow server; each task writes the table of what has
# finished when it ends, so the last to end writes the whole table (`cage study report` rebuilds it too).
#   export MLFLOW_TRACKING_URI=http://host:5000     # a server: sqlite on a shared filesystem takes no
#                                                   # writers from several nodes
#   N=$(.venv/bin/cage study members ablations | wc -l)
#   sbatch --array=0-$((N - 1)) launch/study.sbatch ablations paper
# With SEEDS, one task per member and seed (the table: each member's mean and standard deviation):
#   SEEDS="42 0 1" sbatch --array=0-$((N * 3 - 1)) launch/study.sbatch ablations paper
# The first task to need a task's demonstrations generates them into data/<preset>/<task> (a shared
# folder); the others wait for it. Re-submitting resumes: finished members are skipped.
#SBATCH --job-name=cage-study
#SBATCH --ntasks=1
#SBATCH --gpus-per-task=1
#SBATCH --cpus-per-task=8
#SBATCH --time=48:00:00
set -euo pipefail
STUDY=${1:?usage: sbatch --array=0-N launch/study.sbatch STUDY [PRESET]}
PRESET=${2:-paper}
read -r -a SEED_LIST <<< "${SEEDS:-}"
PER_MEMBER=$(( ${#SEED_LIST[@]} > 0 ? ${#SEED_LIST[@]} : 1 ))
MEMBER=$(.venv/bin/cage study members "$STUDY" | sed -n "$((SLURM_ARRAY_TASK_ID / PER_MEMBER + 1))p")
if [[ -z $MEMBER ]]; then
  echo "array index $SLURM_ARRAY_TASK_ID: study $STUDY has fewer members" \
    "(cage study members $STUDY; $PER_MEMBER task(s) a member)" >&2
  exit 2
fi
SEED_ARGS=()
if (( ${#SEED_LIST[@]} > 0 )); then
  SEED_ARGS=(--seeds "[${SEED_LIST[$((SLURM_ARRAY_TASK_ID % PER_MEMBER))]}]")
fi
if [[ -z ${MLFLOW_TRACKING_URI:-} ]]; then
  echo "set MLFLOW_TRACKING_URI to the tracking server every task logs to" >&2
  exit 2
fi
exec .venv/bin/cage study run "$STUDY" --preset "$PRESET" --members "[$MEMBER]" "${SEED_ARGS[@]}"
