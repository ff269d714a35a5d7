# VMBRL3 hyperparameters per env id, rl-baselines3-zoo style: only what differs from the defaults of
# `VMBRL3.__init__` (its signature is the one place they are written; `vmbrl3 zoo hyperparams ID` prints
# them merged with this file).
# Resolution: the signature's defaults, then `default` (absent here: the signature is the default), then the
# env's group (`dmc` for DMC-*, `metaworld` for MW-*), then the env id's own entry; the arguments of
# `VMBRL3(env_id, ...)`, `VMBRL3.from_zoo(env_id, **overrides)` and `vmbrl3 train --env ID -p key=value`
# apply last. `pretrained` maps each size preset to its checkpoint (zoo_configs/pretrained.yml); a preset it
# does not name trains from scratch. The signature's defaults follow DreamerV2's dmc_vision, APV and MWM.

dmc:
  pretrained: {tiny: metaworld-tiny, small: dmc-small}  # benchmarks/results/probe_checkpoints_dmc.json

metaworld:
  pretrained: {tiny: metaworld-tiny, small: metaworld-varied-small}  # benchmarks/results/probe_checkpoints_mw.json
  concat_embed: false

# Per-task entries (keyed by env id) override the groups, e.g.
# DMC-quadruped-run:
#   imagination_horizon: 15
