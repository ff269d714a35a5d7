"""``vmbrl3 imagine``: the imagination strip (:mod:`vmbrl3_sb3.agent.imagine`) of a saved agent, as a PNG."""

from __future__ import annotations

from pathlib import Path

from vmbrl3_sb3.agent.imagine import imagination_strip
from vmbrl3_sb3.app.evaluation import load_for_env
from vmbrl3_sb3.common.images import write_png
from vmbrl3_sb3.common.io import check_writable


def run_imagine(model_path: str | Path, env_id: str | None, out: str | Path, context: int = 5, horizon: int = 15,
                seed: int = 0, device: str = "auto") -> Path:
    """``vmbrl3 imagine``: write the strip of the model at ``model_path`` in ``env_id`` as a PNG."""
    check_writable(out, "--out")
    model, env, env_id = load_for_env(model_path, env_id, device=device)
    try:
        image = imagination_strip(model, env, context, horizon, seed=seed)
    finally:
        env.close()
    path = write_png(out, image)
    print(f"imagination strip ({context} observed + {horizon} imagined frames of {env_id}): {path}")
    return path


__all__ = ["run_imagine"]
