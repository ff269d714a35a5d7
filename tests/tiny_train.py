"""The ``vmbrl3 train`` arguments of a tiny run that trains in seconds: the ``tiny`` preset, small batches, updates
from step 100, no MAE warm-up and a 5,000-frame buffer. Test files add their env, checkpoint and schedule."""

from pathlib import Path

from vmbrl3_sb3.app.cli import main

TINY_TRAIN = ["--size", "tiny", "-p", "learning_starts=100", "-p", "batch_size=4", "-p", "batch_length=16",
              "-p", "pretrain_gradient_steps=2", "-p", "mae_batch_size=32",
              "-p", "encoder_warmup_steps=0", "-p", "encoder_lr_warmup=0", "-p", "buffer_size=5000"]


def finished_runs(runs: Path, env: str, steps: int) -> tuple[Path, Path]:
    """Two finished tiny ``scratch`` runs in ``runs`` for a final-policy diagnostic: ``env`` for ``steps`` steps
    with 100-step episodes (``time_limit:200`` frames, which the diagnostic and ``evaluate`` take from the run), and
    a DotEnv run the diagnostic has nothing to measure in; their folders."""
    base = [*TINY_TRAIN, "--no-progress", "--pretrained", "none", "--eval-freq", "0", "--log-dir", str(runs)]
    assert main(["train", *base, "--env", env, "--env-kwargs", "time_limit:200", "--steps", str(steps)]) == 0
    assert main(["train", *base, "--env", "tests.envs:DotEnv", "--steps", "40"]) == 0
    return runs / f"{env}_scratch_s0", runs / "tests.envs-DotEnv_scratch_s0"
