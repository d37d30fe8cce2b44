#!/usr/bin/env bash
# The GPU figures of the performance section, on one GPU, in about 6-10 minutes (an H100 / A100 80 GB):
# training step time and peak memory of the paper's CAGE at batch 16 and 64 in bf16 (with and without
# DINOv2 activation checkpointing), inference latency at N = 4 and N = 1 (official way / ours / DP, and
# ours with the denoiser compiled into CUDA graphs), and the data loader with the augmentation on the GPU.
#   bash benchmarks/gpu.sh            # with the project's .venv
#   PY=python OUT=/tmp/r bash benchmarks/gpu.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-benchmarks/results}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
"$PY" benchmarks/train_step.py --policy full --device cuda --precision bf16 --batch 16 64 --steps 5 --out "$OUT"
"$PY" benchmarks/train_step.py --policy full --device cuda --precision bf16 --batch 16 64 --steps 5 \
  --gradient_checkpointing --out "$OUT"
"$PY" benchmarks/latency.py --device cuda --repeats 3 --compile_denoiser --out "$OUT"
"$PY" benchmarks/data_loading.py --device cuda --rounds 1 --out "$OUT"
ls "$OUT"
