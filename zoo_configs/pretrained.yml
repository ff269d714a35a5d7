# Pre-trained stage-1+2 checkpoints by name: VMBRL3(..., pretrained=NAME), vmbrl3 zoo list.
# Resolution: $VMBRL3_HOME/pretrained/<file>, then zoo_configs/pretrained/<file>, then `url`.
metaworld-small:
  description: small preset, ConvMAE + action-free world model pre-trained on Meta-world scripted-expert videos
    (44 v3 tasks, 4 cameras) on 2 CPU cores; the evaluation tasks are held out
  file: metaworld-small.safetensors
  sha256: 9172d04ea3b61e7ee1277eacf94debb05f9a6bbb42ef187aad5d1620d2a0f73f
  bytes: 8809856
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
    stage2: 1200
    batch_stage1_frames: 64
    batch_stage2:
    - 16
    - 50
  validation:
    val_mae_loss: 0.1174
    val_tf_rep_loss: 24.72443
    val_tf_kl: 2.83269
    val_tf_loss: 27.55711
    val_open_loop_mse: 0.03215
    val_open_loop_mse_copy_last: 0.00425
  validation_before_training:
    val_mae_loss: 2.33664
    val_tf_rep_loss: 2980.77667
    val_tf_kl: 6.46767
    val_open_loop_mse: 1.45545
  note: val_open_loop_mse (15-step open-loop prediction decoded to pixels) is still above copying the last context
    frame (val_open_loop_mse_copy_last); consecutive frames of these videos barely differ. Pre-training took 3,766 s on
    one core of a 2-core machine that was busy with other work.
  commands:
  - vmbrl3 collect metaworld --out data/mw-pretrain --tasks all --exclude drawer-open,lever-pull,door-open,button-press-topdown,window-open,hammer
    --cameras corner,corner2,corner3,topview --episodes-per-task 2 --noise 0.1 --seed 0
  - OMP_NUM_THREADS=1 vmbrl3 pretrain --data data/mw-pretrain --out ~/.cache/vmbrl3/pretrained/metaworld-small.safetensors
    --size small --stage all --steps1 5000 --steps2 1200 --batch-size1 64 --batch-size2 16 --seq-len 50 --eval-every
    1000 --checkpoint-every 250 --seed 0
  recorded_command: vmbrl3 pretrain --data data/mw-pretrain --out data/ckpt/metaworld-small.safetensors --size small
    --stage all --steps1 5000 --steps2 1200 --batch-size1 64 --batch-size2 16 --seq-len 50 --eval-every 1000 --checkpoint-every
    250 --seed 0 --log-dir data/ckpt/logs
