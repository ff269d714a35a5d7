#!/usr/bin/env bash
# Issue 15 item 3: stage 1 then a long, resumable stage 2 on /work/data/pretrain-v2, code of worktree $WT (default /work/wt-pretrain; /work/wt-screen before step 7,049).
# Rerun to resume (stage 1 is skipped once its checkpoint exists; stage 2 goes on from its .state.pt).
# STEPS2 (default 30000), LIMIT (minutes of this invocation, default none).
set -euo pipefail
. /work/venv/bin/activate
cd ${WT:-/work/wt-pretrain}
export OMP_NUM_THREADS=${THREADS:-1}
D=/work/data/pretrain-v2; C=/work/data/ckpt-v3
limit=(); [ -n "${LIMIT:-}" ] && limit=(--time-limit "$LIMIT")
if [ ! -f $C/stage1.safetensors ]; then
  python -m vmbrl3_sb3.cli pretrain --data $D --out $C/stage1.safetensors --size small --stage 1 --steps 6000 \
    --batch-size 64 --seed 0 --eval-every 1000 --checkpoint-every 500 --log-dir $C/logs-stage1
fi
python -m vmbrl3_sb3.cli pretrain --data $D --out $C/mixed-small.safetensors --stage 2 --init $C/stage1.safetensors \
  --steps ${STEPS2:-30000} --batch-size 16 --seq-len 50 --kl-scale 1.0 --free-nats 1.0 --checkpoint-every 250 \
  --eval-every 1000 --seed 0 --log-dir $C/logs-stage2 "${limit[@]}"
