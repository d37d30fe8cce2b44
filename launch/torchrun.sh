#!/usr/bin/env bash
# One node, several GPUs, or several nodes under torchrun (Lightning's DDP picks up torchrun's env).
#   launch/torchrun.sh --config experiments/transport.yaml                       # all GPUs of this node
#   NNODES=2 NODE_RANK=0 MASTER_ADDR=host0 launch/torchrun.sh --config ...       # on each node
# Every rank reads a disjoint share of the shards and yields the same number of batches per epoch.
set -euo pipefail
GPUS=${GPUS:-$(nvidia-smi --list-gpus 2>/dev/null | wc -l)}
NNODES=${NNODES:-1}
exec torchrun \
  --nnodes "$NNODES" --nproc-per-node "$GPUS" \
  --node-rank "${NODE_RANK:-0}" --master-addr "${MASTER_ADDR:-127.0.0.1}" --master-port "${MASTER_PORT:-29500}" \
  -m cage fit --trainer.strategy ddp --trainer.devices "$GPUS" --trainer.num_nodes "$NNODES" "$@"
