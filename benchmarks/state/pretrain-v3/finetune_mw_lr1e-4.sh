#!/usr/bin/env bash
# Issue 15 item 3 (session 17): remake the Meta-world videos (the seeds of metaworld-varied-small's recipe; their
# manifests equal manifest-mw-*.json here) and the fresh test videos, then fine-tune stage 2 on from
# mw-small-step4000.safetensors at lr 1e-4 (a fresh Adam). Code: the worktree /work/wt-mw (e2b854c).
# Rerun to resume (collect skips the episodes on disk; pretrain resumes from its .state.pt; STEPS=N to go on
# further). On a new machine the run goes on from mw-small-lr1e-4.safetensors.state.pt here (step 4,000 of it).
# DEADLINE: epoch seconds when everything must have stopped (SIGTERM; collection and pretrain resume).
set -uo pipefail
. /work/venv/bin/activate
cd /work/wt-mw
export OMP_NUM_THREADS=1
left() { echo $(( ${DEADLINE:?} - $(date +%s) )); }
run() { local s; s=$(left); [ "$s" -gt 30 ] || { echo "deadline"; exit 0; }; echo "[$(date -Is)] $*"; timeout -s TERM "$s" "$@"; echo "[$(date -Is)] rc=$?"; }
EX=drawer-open,lever-pull,door-open,button-press-topdown,window-open,hammer
# The four collections in two streams of about equal length (one core each); each resumes on its own.
{ run vmbrl3 collect metaworld --out /work/data/heldout-mw/seen-tasks --tasks assembly,basketball,button-press,coffee-push,dial-turn,door-close,faucet-open,handle-pull,pick-place,push,reach,sweep --cameras corner2 --episodes-per-task 3 --policy mixed --noise 0.1 --seed 7 --no-progress
  run vmbrl3 collect metaworld --out /work/data/heldout-mw/held-out-tasks --tasks $EX --cameras corner2 --episodes-per-task 3 --policy mixed --noise 0.1 --seed 7 --no-progress
  run vmbrl3 collect metaworld --out /work/data/v3-mw/mw-mixed --tasks all --exclude $EX --cameras corner2,topview --episodes-per-task 3 --policy mixed --noise 0.1 --seed 2 --no-progress; } &
run vmbrl3 collect metaworld --out /work/data/v3-mw/mw-expert-noise0.3 --tasks all --exclude $EX --cameras corner,corner2,corner3,topview --episodes-per-task 2 --noise 0.3 --seed 1 --no-progress
wait
C=/work/data/ckpt-mw-lr1e-4
S=/work/main/benchmarks/state/pretrain-v3
mkdir -p $C
[ -f $C/init.safetensors ] || cp $S/mw-small-step4000.safetensors $C/init.safetensors
[ -f $C/mw-small.safetensors.state.pt ] || cp $S/mw-small-lr1e-4.safetensors.state.pt $C/mw-small.safetensors.state.pt
run python -m vmbrl3_sb3.cli pretrain --data /work/data/v3-mw --out $C/mw-small.safetensors --stage 2 --init $C/init.safetensors \
  --steps ${STEPS:-4000} --lr 1e-4 --batch-size 16 --seq-len 50 --kl-scale 1.0 --free-nats 1.0 --checkpoint-every 250 \
  --eval-every 500 --seed 0 --log-dir $C/logs
