#!/usr/bin/env bash
# Issue 15 item 3: stage 2 fine-tuned on one domain's videos, from the mixed checkpoint exported at step 15,368
# (the encoder and the task-agnostic model; a fresh Adam), with the code of worktree $WT (default /work/wt-pretrain).
# DOMAIN=dmc: /work/data/pretrain-v2/dmc-mixed; DOMAIN=mw: /work/data/pretrain-mw, hard links to the two Meta-world
# sources (cp -al; pretrain's folder scan does not follow symlinks). Rerun to resume (its own .state.pt).
# STEPS (default 4000), LIMIT (minutes of this invocation, default none), THREADS (default 1); KL and FREE (the
# stage-2 KL scale and free nats, default 1.0 each) with TAG naming the run's folder /work/data/ckpt-$DOMAIN-$TAG.
set -euo pipefail
. /work/venv/bin/activate
cd ${WT:-/work/wt-pretrain}
export OMP_NUM_THREADS=${THREADS:-1}
case ${DOMAIN:?DOMAIN=dmc or DOMAIN=mw} in
  dmc) D=/work/data/pretrain-v2/dmc-mixed ;;
  mw) D=/work/data/pretrain-mw
      [ -d $D ] || { mkdir -p $D; cp -al /work/data/pretrain-v2/mw-expert-noise0.3 /work/data/pretrain-v2/mw-mixed $D/; } ;;
  *) echo "DOMAIN must be dmc or mw" >&2; exit 2 ;;
esac
C=/work/data/ckpt-$DOMAIN${TAG:+-$TAG}
mkdir -p $C
[ -f $C/init.safetensors ] || cp /work/data/ckpt-eval/mixed-small.safetensors $C/init.safetensors
limit=(); [ -n "${LIMIT:-}" ] && limit=(--time-limit "$LIMIT")
python -m vmbrl3_sb3.cli pretrain --data $D --out $C/$DOMAIN-small.safetensors --stage 2 --init $C/init.safetensors \
  --steps ${STEPS:-4000} --batch-size 16 --seq-len 50 --kl-scale ${KL:-1.0} --free-nats ${FREE:-1.0} --checkpoint-every 250 \
  --eval-every 500 --seed 0 --log-dir $C/logs "${limit[@]}"
