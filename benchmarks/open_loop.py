"""Open-loop prediction of a pre-trained checkpoint against copying the last frame, per data source.

``vmbrl3 pretrain`` validates the same errors (:mod:`vmbrl3_sb3.pretraining.open_loop`: 15 steps after 5
context frames, token MSE; a sample, the prior's mode, the predictive mean of 8 draws, copying the last frame,
and the posterior's reconstruction of the same frames, the floor of the prior's)
on its validation windows of all sources together. This benchmark reports them per data source (the top folder
of ``--data``: e.g. DMC random-action videos, Meta-world experts), on the pre-training run's own validation
rollouts (the same split: ``--val-fraction`` and ``--seed`` of the run), and for all sources together. Whether
the predictive mean beats copying the last frame is a paired comparison on the same windows: the mean of each
window's error difference with its 95% bootstrap interval (rliable, over windows); ``beats_copy_last`` only when
the whole interval is below 0::

    OMP_NUM_THREADS=1 python -m benchmarks.open_loop --checkpoint CKPT --data DATA \
        --out benchmarks/results/open_loop.json
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.common import command_line, git_commit, machine_info, write_json
from vmbrl3_sb3.agent.world_model import TaskAgnosticModel
from vmbrl3_sb3.app.aggregate import bootstrap_band
from vmbrl3_sb3.common.checkpoint import load_pretrained
from vmbrl3_sb3.common.presets import get_preset
from vmbrl3_sb3.nets import make_encoder
from vmbrl3_sb3.pretraining.data import SequenceDataset, VideoFolder
from vmbrl3_sb3.pretraining.open_loop import CONTEXT, HORIZON, SAMPLES, open_loop_window_errors


def against_copy_last(errors: dict[str, torch.Tensor]) -> dict[str, Any]:
    """Mean errors of per-window ``errors`` (each (W,)) and the paired difference predictive mean - copy last."""
    diff = (errors["mean"] - errors["copy_last"]).double().numpy()
    low, high = bootstrap_band(diff[:, None])
    return {**{key: value.mean().item() for key, value in errors.items()},
            "mean_minus_copy_last": float(diff.mean()), "mean_minus_copy_last_ci95": [float(low[0]), float(high[0])],
            "beats_copy_last": bool(high[0] < 0)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    a = parser.add_argument
    a("--checkpoint", required=True, help="a stage-1+2 checkpoint (vmbrl3 pretrain)")
    a("--data", required=True, help="the folder it was pre-trained on")
    a("--val-fraction", type=float, default=0.05, help="the pre-training run's --val-fraction")
    a("--seed", type=int, default=0, help="the pre-training run's --seed (it fixes the validation split)")
    a("--windows", type=int, default=64, help="validation windows per source")
    a("--samples", type=int, default=SAMPLES, help="prior draws averaged into the predictive mean")
    a("--out", type=Path, required=True, help="the JSON report")
    args = parser.parse_args()
    start = time.perf_counter()
    ckpt = load_pretrained(args.checkpoint)
    preset = get_preset(ckpt.config["size"])
    encoder = make_encoder(ckpt.config["encoder"], preset)
    encoder.load_state_dict(ckpt.encoder)
    model = TaskAgnosticModel(encoder.num_tokens, encoder.token_dim, preset)
    model.load_state_dict(ckpt.task_agnostic)
    encoder.eval(), model.eval()
    folder = VideoFolder(args.data)
    _, val = folder.split(args.val_fraction, args.seed)
    sources: dict[str, list[int]] = {}
    for index in val:
        source = folder.videos[index].path.relative_to(folder.root).parts[0]
        sources.setdefault(source, []).append(index)
    torch.manual_seed(0)
    results: dict[str, Any] = {}
    pooled: dict[str, list[torch.Tensor]] = {}
    for source, ids in sorted(sources.items()):
        windows = SequenceDataset(folder, CONTEXT + HORIZON, ids)
        picks = np.random.default_rng(0).choice(len(windows), min(args.windows, len(windows)), replace=False)
        frames = torch.stack([windows[int(i)] for i in np.sort(picks)])
        tokens = torch.cat([encoder.features(chunk) for chunk in frames.split(8)])
        errors = open_loop_window_errors(model, tokens, args.samples)
        for key, value in errors.items():
            pooled.setdefault(key, []).append(value)
        results[source] = {"windows": len(picks), "videos": len(ids), **against_copy_last(errors)}
        print(source, {k: round(v, 5) if isinstance(v, float) else v for k, v in results[source].items()})
    every = {key: torch.cat(values) for key, values in pooled.items()}
    results["all"] = {"windows": len(every["mean"]), "videos": len(val), **against_copy_last(every)}
    print("all", {k: round(v, 5) if isinstance(v, float) else v for k, v in results["all"].items()})
    write_json(args.out, {
        "benchmark": "open_loop",
        "command": command_line(),
        "commit": git_commit(),
        "description": __doc__.split("\n\n")[1].replace("\n", " "),
        "machine": machine_info(),
        "checkpoint": str(args.checkpoint),
        "checkpoint_stages": ckpt.info.get("stages", {}).get("2", {}).get("steps"),
        "context": CONTEXT, "horizon": HORIZON, "samples": args.samples,
        "seconds": round(time.perf_counter() - start, 1),
        "results": results,
    })


if __name__ == "__main__":
    main()
