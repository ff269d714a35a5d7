"""The zoo's data, installed with the package: ``vmbrl3.yml`` (hyperparameters per env id),
``pretrained.yml`` (named stage-1+2 checkpoints) and the shipped checkpoints in ``pretrained/``.

Read through :mod:`vmbrl3_sb3.common.zoo`, which finds this folder with ``importlib.resources``.
"""
