# VMBRL3 hyperparameters per env id, rl-baselines3-zoo style.
# Resolution: `default`, then the env's group (`dmc` for DMC-*, `metaworld` for MW-*), then the env id's
# own entry; the arguments of `VMBRL3(env_id, ...)`, `VMBRL3.from_zoo(env_id, **overrides)` and
# `vmbrl3 train --env ID -p key=value` apply last. `pretrained` maps each size preset to its checkpoint
# (zoo_configs/pretrained.yml); a preset it does not name trains from scratch.
# Defaults follow DreamerV2's dmc_vision, APV and MWM.

default:
  size: small
  variant: vmbrl3
  encoder: conv_mae
  learning_rate: 3.0e-4
  actor_lr: 8.0e-5
  critic_lr: 8.0e-5
  buffer_size: 1000000
  learning_starts: 1000
  batch_size: 16
  batch_length: 50
  train_freq: 5
  gradient_steps: 1
  gamma: 0.99
  lambda_: 0.95
  imagination_horizon: 15
  kl_balance: 0.8
  free_nats: 1.0
  freeze_pretrained: true

dmc:
  pretrained: {tiny: metaworld-tiny, small: metaworld-small}
  concat_embed: true
  use_continuation: false
  actor_dist: trunc_normal

metaworld:
  pretrained: {tiny: metaworld-tiny, small: metaworld-small}
  concat_embed: false
  use_continuation: false
  actor_dist: trunc_normal

# Per-task entries (keyed by env id) override the groups, e.g.
# DMC-quadruped-run:
#   imagination_horizon: 15
