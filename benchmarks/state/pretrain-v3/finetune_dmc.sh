#!/usr/bin/env bash
# Issue 15 item 3, DMC targets: stage 2 fine-tuned on the DMC videos only (dmc-mixed), from the mixed checkpoint
# exported at step $FROM (the encoder and the task-agnostic model; a fresh Adam), code of worktree /work/wt-pretrain.
# Rerun to resume (from its own .state.pt). STEPS (default 3000), LIMIT (minutes of this invocation, default none).
set -euo pipefail
. /work/venv/bin/activate
cd ${WT:-/work/wt-pretrain}
export OMP_NUM_THREADS=${THREADS:-1}
D=/work/data/pretrain-v2/dmc-mixed; C=/work/data/ckpt-dmc
mkdir -p $C
[ -f $C/init.safetensors ] || cp /work/data/ckpt-eval/mixed-small.safetensors $C/init.safetensors
limit=(); [ -n "${LIMIT:-}" ] && limit=(--time-limit "$LIMIT")
python -m vmbrl3_sb3.cli pretrain --data $D --out $C/dmc-small.safetensors --stage 2 --init $C/init.safetensors \
  --steps ${STEPS:-3000} --batch-size 16 --seq-len 50 --kl-scale 1.0 --free-nats 1.0 --checkpoint-every 250 \
  --eval-every 500 --seed 0 --log-dir $C/logs "${limit[@]}"
