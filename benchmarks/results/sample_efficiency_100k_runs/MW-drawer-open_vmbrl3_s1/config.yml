format: vmbrl3-run-1
env: MW-drawer-open
variant: vmbrl3
seed: 1
action_repeat: 2
observation_shape:
- 64
- 64
- 3
action_shape:
- 4
command: vmbrl3 train --env MW-drawer-open --variant vmbrl3 --seed 1 --size small --steps 50000 --log-dir /work/runs/study100k
  --eval-freq 2500 --eval-episodes 10 --checkpoint-freq 2500 --device cpu --no-progress --resume
created: '2026-12-24T20:02:09+00:00'
settings:
  env: MW-drawer-open
  env_kwargs: {}
  pretrained: null
  variant: vmbrl3
  size: small
  encoder: null
  steps: 50000
  seed: 1
  n_envs: 1
  log_dir: /work/runs/study100k
  eval_freq: 2500
  eval_episodes: 10
  n_eval_envs: 5
  checkpoint_freq: 2500
  device: cpu
  tensorboard_log: null
  hyperparams: {}
  run_name: null
pretrained:
  name: metaworld-varied-small
  path: /work/wt-study/zoo_configs/pretrained/metaworld-varied-small.safetensors
  sha256: 70969479a75e7fd41fbf5e5d8d9aeb5feaa122529b17dc7711a6bdbf9e7a3083
agent:
  size: small
  pretrained: /work/wt-study/zoo_configs/pretrained/metaworld-varied-small.safetensors
  variant: vmbrl3
  encoder: conv_mae
  learning_rate: 0.0003
  encoder_lr: 0.0003
  actor_lr: 8.0e-05
  critic_lr: 8.0e-05
  adam_eps: 1.0e-05
  grad_clip: 100.0
  buffer_size: 1000000
  learning_starts: 1000
  batch_size: 16
  batch_length: 50
  train_freq: 5
  gradient_steps: 1
  pretrain_gradient_steps: 100
  gamma: 0.99
  lambda_: 0.95
  imagination_horizon: 15
  kl_balance: 0.8
  free_nats: 1.0
  kl_scale: 1.0
  beta_pre: 0.0
  freeze_pretrained: true
  train_embedding: false
  finetune_encoder: true
  encoder_warmup_steps: 1000
  encoder_lr_warmup: 500
  intrinsic_beta: 0.0
  concat_embed: false
  use_continuation: false
  entropy_coef: 0.0001
  target_update_interval: 100
  actor_dist: trunc_normal
  mask_ratio: 0.75
  mae_batch_size: 256
  autocast: auto
  policy_kwargs: null
  verbose: 0
versions:
  vmbrl3_sb3: 0.1.0
  stable_baselines3: 2.9.2
  torch: 2.14.1+cu130
  gymnasium: 1.4.0
  numpy: 2.4.6
  python: 3.11.7
resumed:
- from: 26500
  at: '2026-12-25T12:30:48+00:00'
- from: 26750
  at: '2026-12-25T12:32:16+00:00'
- from: 36000
  at: '2026-12-25T13:23:56+00:00'
