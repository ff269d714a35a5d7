# Pre-trained stage-1+2 checkpoints by name: VMBRL3(..., pretrained=NAME), vmbrl3 zoo list.
# Resolution: $VMBRL3_HOME/pretrained/<file>, then zoo_configs/pretrained/<file>, then `url`.
metaworld-small:
  description: 'small preset (16x16 patches: 16 tokens per frame, 16x16 latents), ConvMAE + action-free world model pre-trained
    on Meta-world scripted-expert videos (44 v3 tasks, 4 cameras) on 2 CPU cores; the evaluation tasks are held out'
  file: metaworld-small.safetensors
  sha256: cb2134f6cb14f1365e36dfdae9f35d5a12be35e558ae19a94ad829559d6f9c1b
  bytes: 4884608
  size: small
  encoder: conv_mae
  image_size: 64
  data:
    source: metaworld scripted experts (metaworld.policies), action noise 0.1, action repeat 2
    tasks: 44
    cameras:
    - corner
    - corner2
    - corner3
    - topview
    videos: 352
    frames: 88352
  held_out_tasks:
  - drawer-open
  - lever-pull
  - door-open
  - button-press-topdown
  - window-open
  - hammer
  steps:
    stage1: 5000
    stage2: 4000
    batch_stage1_frames: 64
    batch_stage2:
    - 16
    - 50
  validation:
    val_mae_loss: 0.11988
    val_tf_rep_loss: 2.06878
    val_tf_kl: 1.64043
    val_tf_loss: 3.70921
    val_open_loop_mse: 0.01336
    val_open_loop_mse_copy_last: 0.00601
  validation_before_training:
    val_mae_loss: 1.58456
    val_tf_rep_loss: 649.61368
    val_tf_kl: 2.92351
    val_tf_loss: 652.53717
    val_open_loop_mse: 1.2692
  note: val_open_loop_mse (45-step open-loop token MSE of one sample, the validation of its time; it now takes 15 steps)
    0.0134 vs 0.0060 for copying the last context frame
    (val_open_loop_mse_copy_last); consecutive frames of these videos barely differ. Pre-training took 2549 s on one core
    of a 2-core machine that was busy with other work (stage 1 ~11 steps/s, stage 2 ~1.2-2 steps/s).
  commands:
  - vmbrl3 collect metaworld --out data/mw-pretrain --tasks all --exclude drawer-open,lever-pull,door-open,button-press-topdown,window-open,hammer
    --cameras corner,corner2,corner3,topview --episodes-per-task 2 --noise 0.1 --seed 0
  - OMP_NUM_THREADS=1 vmbrl3 pretrain --data data/mw-pretrain --out ~/.cache/vmbrl3/pretrained/metaworld-small.safetensors
    --size small --stage all --steps1 5000 --steps2 4000 --batch-size1 64 --batch-size2 16 --seq-len 50 --eval-every 1000
    --checkpoint-every 250 --seed 0
  recorded_command: vmbrl3 pretrain --data data/mw-pretrain --out data/ckpt2/metaworld-small.safetensors --size small --stage
    all --steps1 5000 --steps2 4000 --batch-size1 64 --batch-size2 16 --seq-len 50 --eval-every 1000 --checkpoint-every 250
    --seed 0 --log-dir data/ckpt2/logs
# The encoder ablation (benchmarks/transfer.py --encoders conv_mae mae cnn; the paper's Figure 9b): the same
# data, steps and seed as metaworld-small, only the encoder differs.
metaworld-small-mae:
  description: 'encoder ablation: small preset with a plain-patch MAE (16x16 patches, no conv stem) instead of the
    ConvMAE, + the action-free world model, pre-trained like metaworld-small'
  file: metaworld-small-mae.safetensors
  sha256: bce82d5e3e9f3aa9d5edb5db7bd081db5cf2bf31cc0122cd8e55b735bfdea721
  bytes: 4847856
  size: small
  encoder: mae
  image_size: 64
  data: same as metaworld-small (352 videos, 44 tasks, the 6 evaluation tasks held out)
  held_out_tasks:
  - drawer-open
  - lever-pull
  - door-open
  - button-press-topdown
  - window-open
  - hammer
  steps:
    stage1: 5000
    stage2: 4000
  validation:
    val_mae_loss: 0.1182
    val_tf_rep_loss: 11.94
    val_tf_kl: 2.068
    val_open_loop_mse: 0.03531
    val_open_loop_mse_copy_last: 0.01184
  note: tf_rep_loss is in this encoder's token space (not comparable across encoders). Pre-training took ~45 min
    on one core of the 2-core machine (stage 1 ~17 steps/s, stage 2 ~2.6 steps/s), paused now and then for benchmarks.
  commands:
  - OMP_NUM_THREADS=1 vmbrl3 pretrain --data data/mw-pretrain --out ~/.cache/vmbrl3/pretrained/metaworld-small-mae.safetensors
    --encoder mae --size small --stage all --steps1 5000 --steps2 4000 --batch-size1 64 --batch-size2 16 --seq-len 50
    --eval-every 1000 --checkpoint-every 250 --seed 0
metaworld-small-cnn:
  description: 'encoder ablation: small preset with a plain CNN autoencoder (mask ratio 0) instead of the ConvMAE,
    + the action-free world model, pre-trained like metaworld-small'
  file: metaworld-small-cnn.safetensors
  sha256: d801f7c2e5ae8ff12aa1d9eb3f2eaa5ce19ecde95416cc081db67f04009177e4
  bytes: 4476324
  size: small
  encoder: cnn
  image_size: 64
  data: same as metaworld-small (352 videos, 44 tasks, the 6 evaluation tasks held out)
  held_out_tasks:
  - drawer-open
  - lever-pull
  - door-open
  - button-press-topdown
  - window-open
  - hammer
  steps:
    stage1: 5000
    stage2: 4000
  validation:
    val_mae_loss: 0.02625
    val_tf_rep_loss: 77.34
    val_tf_kl: 2.921
    val_open_loop_mse: 0.2034
    val_open_loop_mse_copy_last: 0.0556
  note: val_mae_loss is an unmasked reconstruction here (mask ratio 0), not comparable with the MAEs' masked one.
    Pre-training took 34 min on one core of the 2-core machine (stage 2 ~2.6 steps/s).
  commands:
  - OMP_NUM_THREADS=1 vmbrl3 pretrain --data data/mw-pretrain --out ~/.cache/vmbrl3/pretrained/metaworld-small-cnn.safetensors
    --encoder cnn --size small --stage all --steps1 5000 --steps2 4000 --batch-size1 64 --batch-size2 16 --seq-len 50
    --eval-every 1000 --checkpoint-every 250 --seed 0
# Pre-trained on varied videos (issue 15 item 3): DMC domains other than the RL targets, several policies; stage 1 on
# the DMC and Meta-world videos together, stage 2 on both, then on the DMC videos alone.
dmc-small:
  description: 'small preset (16x16 patches: 16 tokens per frame, 16x16 latents), ConvMAE + action-free world model
    pre-trained on videos of 8 DMC domains (random, smooth-noise and sine policies) for DMC targets, as the paper
    pre-trains on other DMC domains (its Figure 1); cheetah is in none of the videos'
  file: dmc-small.safetensors
  sha256: 9826f93bf1f4139681a2d014c663085da94ad916e01d51a9b99ec394d54aa79b
  bytes: 4885632
  size: small
  encoder: conv_mae
  image_size: 64
  data:
    source: 'DMC, vmbrl3 collect dmc --policy mixed (episode k: random, smooth, sine actions in turn), action repeat 2;
      stage 1 and the first stage 2 also on 154,616 Meta-world frames (scripted experts with action noise 0.3, and the
      mixed policies with noise 0.1; the six evaluation tasks held out)'
    tasks:
    - walker-walk
    - hopper-hop
    - quadruped-walk
    - finger-spin
    - reacher-easy
    - cartpole-swingup
    - acrobot-swingup
    - pendulum-swingup
    videos: 80
    frames: 40080
  held_out_tasks:
  - cheetah-run
  - drawer-open
  - lever-pull
  - door-open
  - button-press-topdown
  - window-open
  - hammer
  steps:
    stage1: 6000
    stage2_mixed: 15368
    stage2_dmc: 4000
    batch_stage1_frames: 64
    batch_stage2:
    - 16
    - 50
  validation:
    val_mae_loss: 0.12207
    val_tf_rep_loss: 1.63303
    val_tf_kl: 1.27333
    val_open_loop_mse: 0.00478
    val_open_loop_mse_mean: 0.00409
    val_open_loop_mse_copy_last: 0.00302
  validation_before_dmc_stage:
    val_tf_rep_loss: 2.35719
    val_open_loop_mse_mean: 0.00485
  note: 'the 15-step predictive mean on fresh videos (benchmarks/results/open_loop_heldout_dmc_dmc.json, 24 videos of
    the 8 domains, new seeds) is 0.0015 below copying the last frame ([-0.0029, -0.0001] over windows, [-0.0064,
    +0.0018] over videos: below on walker, hopper and finger, above on the small-motion domains); on cheetah-run, a
    body in none of its videos, it is 0.021 above (posterior floor 0.012). Its own 4 validation videos: 0.0041 vs
    0.0030. The stage-2 length is that of a 30,000-step run stopped at step 15,368, whose code changed at step 7,049
    (1123e3f, then e717c4b: the same training math); the commands remake the recipe, not these bytes. Training
    took about 6 h of one core of the 2-core AMD EPYC, shared with RL runs (stage 2 ~0.7-1 steps/s).'
  commands:
  - vmbrl3 collect dmc --out data/v3/dmc-mixed --tasks walker-walk,hopper-hop,quadruped-walk,finger-spin,reacher-easy,cartpole-swingup,acrobot-swingup,pendulum-swingup
    --episodes-per-task 10 --policy mixed --seed 0
  - vmbrl3 collect metaworld --out data/v3/mw-expert-noise0.3 --tasks all --exclude drawer-open,lever-pull,door-open,button-press-topdown,window-open,hammer
    --cameras corner,corner2,corner3,topview --episodes-per-task 2 --noise 0.3 --seed 1
  - vmbrl3 collect metaworld --out data/v3/mw-mixed --tasks all --exclude drawer-open,lever-pull,door-open,button-press-topdown,window-open,hammer
    --cameras corner2,topview --episodes-per-task 3 --policy mixed --noise 0.1 --seed 2
  - OMP_NUM_THREADS=1 vmbrl3 pretrain --data data/v3 --out data/v3-ckpt/stage1.safetensors --size small --stage 1
    --steps 6000 --batch-size 64 --eval-every 1000 --checkpoint-every 500 --seed 0
  - OMP_NUM_THREADS=1 vmbrl3 pretrain --data data/v3 --out data/v3-ckpt/mixed-small.safetensors --stage 2 --init data/v3-ckpt/stage1.safetensors
    --steps 15368 --batch-size 16 --seq-len 50 --kl-scale 1.0 --free-nats 1.0 --eval-every 1000 --checkpoint-every 250 --seed 0
  - OMP_NUM_THREADS=1 vmbrl3 pretrain --data data/v3/dmc-mixed --out ~/.cache/vmbrl3/pretrained/dmc-small.safetensors --stage 2
    --init data/v3-ckpt/mixed-small.safetensors --steps 4000 --batch-size 16 --seq-len 50 --kl-scale 1.0 --free-nats 1.0
    --eval-every 500 --checkpoint-every 250 --seed 0
# The same varied videos for Meta-world targets: stage 1 and the first stage 2 as dmc-small's, then stage 2 on the
# Meta-world videos alone.
metaworld-varied-small:
  description: 'small preset (16x16 patches: 16 tokens per frame, 16x16 latents), ConvMAE + action-free world model
    pre-trained on videos of the 44 Meta-world tasks that are not evaluation tasks (scripted experts with action
    noise 0.3 on 4 cameras, and random, smooth-noise and sine policies on 2) for Meta-world targets'
  file: metaworld-varied-small.safetensors
  sha256: 70969479a75e7fd41fbf5e5d8d9aeb5feaa122529b17dc7711a6bdbf9e7a3083
  bytes: 4886248
  size: small
  encoder: conv_mae
  image_size: 64
  data:
    source: 'Meta-world, vmbrl3 collect metaworld: the scripted experts with action noise 0.3 (cameras corner, corner2,
      corner3, topview; 2 episodes per task and camera) and the mixed policies with noise 0.1 (episode k: random,
      smooth, sine actions in turn; corner2, topview; 3 episodes), action repeat 2; stage 1 and the first stage 2
      also on 40,080 frames of 8 DMC domains (dmc-small''s videos)'
    tasks:
    - assembly
    - basketball
    - bin-picking
    - box-close
    - button-press
    - button-press-topdown-wall
    - button-press-wall
    - coffee-button
    - coffee-pull
    - coffee-push
    - dial-turn
    - disassemble
    - door-close
    - door-lock
    - door-unlock
    - drawer-close
    - faucet-close
    - faucet-open
    - hand-insert
    - handle-press
    - handle-press-side
    - handle-pull
    - handle-pull-side
    - peg-insert-side
    - peg-unplug-side
    - pick-out-of-hole
    - pick-place
    - pick-place-wall
    - plate-slide
    - plate-slide-back
    - plate-slide-back-side
    - plate-slide-side
    - push
    - push-back
    - push-wall
    - reach
    - reach-wall
    - shelf-place
    - soccer
    - stick-pull
    - stick-push
    - sweep
    - sweep-into
    - window-close
    cameras:
    - corner
    - corner2
    - corner3
    - topview
    videos: 616
    frames: 154616
  held_out_tasks:
  - drawer-open
  - lever-pull
  - door-open
  - button-press-topdown
  - window-open
  - hammer
  - cheetah-run
  steps:
    stage1: 6000
    stage2_mixed: 15368
    stage2_metaworld: 4000
    batch_stage1_frames: 64
    batch_stage2:
    - 16
    - 50
  validation:
    val_mae_loss: 0.12207
    val_tf_rep_loss: 2.28574
    val_tf_kl: 2.47522
    val_open_loop_mse: 0.02275
    val_open_loop_mse_mean: 0.01960
    val_open_loop_mse_copy_last: 0.01989
  validation_before_metaworld_stage:
    val_tf_rep_loss: 2.49431
    val_open_loop_mse_mean: 0.02265
  note: 'the 15-step predictive mean on fresh Meta-world videos (benchmarks/results/open_loop_heldout_mw_mw.json, 54
    videos: 12 pre-training tasks and the 6 held-out ones, new seeds) is 0.0008 above copying the last frame
    ([+0.0002, +0.0013] over windows, [-0.0002, +0.0014] over videos; 15 of 54 videos below copying); its posterior
    floor is 0.0030. It became Meta-world''s small default by the checkpoint probe
    (benchmarks/results/probe_checkpoints_mw.json). The stage-2 lengths are those of dmc-small''s mixed run (stopped
    at step 15,368 of 30,000) and of a 4,000-step fine-tune (80 min of one core); the commands remake the recipe, not
    these bytes.'
  commands:
  - vmbrl3 collect dmc --out data/v3/dmc-mixed --tasks walker-walk,hopper-hop,quadruped-walk,finger-spin,reacher-easy,cartpole-swingup,acrobot-swingup,pendulum-swingup
    --episodes-per-task 10 --policy mixed --seed 0
  - vmbrl3 collect metaworld --out data/v3/mw-expert-noise0.3 --tasks all --exclude drawer-open,lever-pull,door-open,button-press-topdown,window-open,hammer
    --cameras corner,corner2,corner3,topview --episodes-per-task 2 --noise 0.3 --seed 1
  - vmbrl3 collect metaworld --out data/v3/mw-mixed --tasks all --exclude drawer-open,lever-pull,door-open,button-press-topdown,window-open,hammer
    --cameras corner2,topview --episodes-per-task 3 --policy mixed --noise 0.1 --seed 2
  - OMP_NUM_THREADS=1 vmbrl3 pretrain --data data/v3 --out data/v3-ckpt/stage1.safetensors --size small --stage 1
    --steps 6000 --batch-size 64 --eval-every 1000 --checkpoint-every 500 --seed 0
  - OMP_NUM_THREADS=1 vmbrl3 pretrain --data data/v3 --out data/v3-ckpt/mixed-small.safetensors --stage 2 --init data/v3-ckpt/stage1.safetensors
    --steps 15368 --batch-size 16 --seq-len 50 --kl-scale 1.0 --free-nats 1.0 --eval-every 1000 --checkpoint-every 250 --seed 0
  - mkdir -p data/v3-mw && cp -al data/v3/mw-expert-noise0.3 data/v3/mw-mixed data/v3-mw/
  - OMP_NUM_THREADS=1 vmbrl3 pretrain --data data/v3-mw --out ~/.cache/vmbrl3/pretrained/metaworld-varied-small.safetensors
    --stage 2 --init data/v3-ckpt/mixed-small.safetensors --steps 4000 --batch-size 16 --seq-len 50 --kl-scale 1.0
    --free-nats 1.0 --eval-every 500 --checkpoint-every 250 --seed 0
# The quick check's checkpoint (README: "A quick check") and the tiny preset's zoo default: small data, few steps.
metaworld-tiny:
  description: 'tiny preset (16x16 patches: 16 tokens per frame, 8x8 latents), ConvMAE + action-free world model
    pre-trained briefly on 44 Meta-world scripted-expert videos (camera corner2): for quick checks and tests
    of the whole pipeline, not for results (its open-loop prediction is worse than copying the last frame)'
  file: metaworld-tiny.safetensors
  sha256: de94601d78480fed16e92dc2251442c6d38b78c24e055cf6fa3a5d10330f5974
  bytes: 1011568
  size: tiny
  encoder: conv_mae
  image_size: 64
  data:
    source: metaworld scripted experts (metaworld.policies), action noise 0.1, action repeat 2
    tasks: 44
    cameras:
    - corner2
    videos: 44
    frames: 11044
  held_out_tasks:
  - drawer-open
  - lever-pull
  - door-open
  - button-press-topdown
  - window-open
  - hammer
  steps:
    stage1: 3000
    stage2: 400
    batch_stage1_frames: 64
    batch_stage2:
    - 16
    - 50
  validation:
    val_mae_loss: 0.1017
    val_tf_rep_loss: 6.196
    val_tf_kl: 1.272
    val_tf_loss: 7.468
    val_open_loop_mse: 0.1318
    val_open_loop_mse_copy_last: 0.05604
  validation_before_training:
    val_mae_loss: 1.296
    val_tf_rep_loss: 296.3
    val_open_loop_mse: 1.155
  note: remade for the 16x16-patch tiny preset (the 8x8 one, 64 tokens, was 1,121,272 bytes; the validation figures
    are in another token space and do not compare; its open-loop figures are the 45-step validation of its time).
    Collecting took 391 s and pre-training 742 s, each on one core
    of the 2-core AMD EPYC while 3 other processes ran (stage 2 ~1.5 steps/s); 11,044 frames, as before.
  commands:
  - vmbrl3 collect metaworld --out data/mw-tiny --tasks all --exclude drawer-open,lever-pull,door-open,button-press-topdown,window-open,hammer
    --cameras corner2 --episodes-per-task 1 --noise 0.1 --seed 0
  - OMP_NUM_THREADS=1 vmbrl3 pretrain --data data/mw-tiny --out ~/.cache/vmbrl3/pretrained/metaworld-tiny.safetensors
    --size tiny --stage all --steps1 3000 --steps2 400 --batch-size1 64 --batch-size2 16 --seq-len 50 --eval-every 500
    --checkpoint-every 100 --seed 0
