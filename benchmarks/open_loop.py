"""Open-loop prediction of a pre-trained checkpoint against copying the last frame, per data source.

``vmbrl3 pretrain`` validates the same errors (:mod:`vmbrl3_sb3.pretraining.open_loop`: 15 steps after 5
context frames, token MSE; a sample, the prior's mode, the predictive mean of 8 draws, copying the last frame,
and the posterior's reconstruction of the same frames, the floor of the prior's)
on its validation windows of all sources together. This benchmark reports them per data source (the top folder
of ``--data``: e.g. DMC random-action videos, Meta-world experts), on the pre-training run's own validation
rollouts (the same split: ``--val-fraction`` and ``--seed`` of the run), and for all sources together; ``--by
policy`` splits each source by the policy that played its episodes (from the collection's manifest), since
copying the last frame is nearly the best guess for random actions and far from it for a scripted expert. Whether
the predictive mean beats copying the last frame is a paired comparison on the same windows: the mean of each
window's error difference with its 95% bootstrap intervals (rliable) over windows and over videos (each video's
mean difference: a window's neighbours are alike); ``beats_copy_last`` only when both intervals are below 0.
``per_step`` gives each error at each of the 15 steps: where the posterior's floor is above copying's error
(the first steps), no prior can win there::

    OMP_NUM_THREADS=1 python -m benchmarks.open_loop --checkpoint CKPT --data DATA \
        --out benchmarks/results/open_loop.json

The PNG beside the JSON plots each group's ``per_step`` curves; ``--replot JSON`` draws it again from a report.
"""

from __future__ import annotations

import argparse
import json
import time
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.common import command_line, git_commit, machine_info, subplots, write_json
from vmbrl3_sb3.agent.world_model import TaskAgnosticModel
from vmbrl3_sb3.app.aggregate import bootstrap_band
from vmbrl3_sb3.common.checkpoint import load_pretrained
from vmbrl3_sb3.common.presets import get_preset
from vmbrl3_sb3.nets import make_encoder
from vmbrl3_sb3.pretraining.collect import episode_policy
from vmbrl3_sb3.pretraining.data import MANIFEST, SequenceDataset, VideoFolder
from vmbrl3_sb3.pretraining.open_loop import CONTEXT, HORIZON, SAMPLES, open_loop_step_errors


def against_copy_last(errors: dict[str, torch.Tensor], videos: np.ndarray | None = None,
                      names: dict[int, str] | None = None) -> dict[str, Any]:
    """Mean errors of per-window ``errors`` (each (W,)) and the paired difference predictive mean - copy last,
    with its 95% bootstrap interval over windows and, given each window's video (``videos``, (W,)), over videos:
    the windows of one video are alike, so the interval over videos (each video's mean difference resampled) is the
    honest one. ``beats_copy_last`` only when both intervals are below 0. With ``names`` (video -> name), each
    video's mean difference too (``per_video_mean_minus_copy_last``)."""
    diff = (errors["mean"] - errors["copy_last"]).double().numpy()
    low, high = bootstrap_band(diff[:, None])
    out = {**{key: value.mean().item() for key, value in errors.items()},
           "mean_minus_copy_last": float(diff.mean()), "mean_minus_copy_last_ci95": [float(low[0]), float(high[0])]}
    below = high[0] < 0
    if videos is not None:
        ids = np.unique(videos)
        per_video = np.array([diff[videos == v].mean() for v in ids])
        v_low, v_high = bootstrap_band(per_video[:, None])
        out.update(videos_scored=len(per_video), videos_below_copy_last=int((per_video < 0).sum()),
                   mean_minus_copy_last_ci95_over_videos=[float(v_low[0]), float(v_high[0])])
        if names is not None:
            out["per_video_mean_minus_copy_last"] = {names[int(v)]: round(float(d), 6)
                                                     for v, d in zip(ids, per_video, strict=True)}
        below = below and v_high[0] < 0
    return {**out, "beats_copy_last": bool(below)}


def per_step(steps: dict[str, torch.Tensor]) -> dict[str, list[float]]:
    """The mean over windows of each error at each predicted step, from (W, H) errors: the curve that shows
    whether the prediction or the posterior's floor loses to copying (the floor dominates the first steps,
    where consecutive frames barely differ)."""
    return {key: [round(float(x), 6) for x in value.mean(0)] for key, value in steps.items()}


def _brief(result: dict[str, Any]) -> dict[str, Any]:
    return {k: round(v, 5) if isinstance(v, float) else v for k, v in result.items() if not isinstance(v, dict)}


@cache
def _manifest(folder: Path) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """A collection folder's manifest (empty without one) and its episodes by file name."""
    path = folder / MANIFEST
    manifest = json.loads(path.read_text()) if path.is_file() else {}
    return manifest, {e["file"]: e for e in manifest.get("episodes", [])}


def video_group(folder: VideoFolder, index: int, by: str = "source") -> str:
    """The group a video's windows are reported in: its source (the top folder under ``--data``, or the folder
    itself when the videos lie in it), and with ``by="policy"`` ``source/policy``, the policy from the manifest of
    the video's collection folder (``source/unknown`` without one, or one that names no policy or source)."""
    path = folder.videos[index].path
    parts = path.relative_to(folder.root).parts
    source = parts[0] if len(parts) > 1 else folder.root.name
    if by == "source":
        return source
    manifest, episodes = _manifest(path.parent)
    entry = episodes.get(path.name)
    if entry is None or "policy" not in manifest or "source" not in manifest:
        return f"{source}/unknown"
    return f"{source}/{episode_policy(manifest['source'], manifest['policy'], entry['episode'])}"


CURVES = {"mean": "predictive mean", "mode": "prior's mode", "copy_last": "copy the last frame",
          "posterior": "posterior's reconstruction (floor)"}


def plot(report: dict[str, Any], path: Path) -> None:
    """One panel per group of ``report["results"]`` (the JSON this benchmark writes): each error (log scale) against the
    predicted step, titled with the paired difference predictive mean - copy last and its interval over videos."""
    from vmbrl3_sb3.app.plotting import save_figure

    groups = [g for g, r in report["results"].items() if "per_step" in r]
    if not groups:
        raise ValueError("the report has no per_step curves to plot (written before they were recorded)")
    cols = min(3, len(groups))
    rows = -(-len(groups) // cols)
    fig, axes = subplots(rows, cols, figsize=(4.4 * cols, 3.2 * rows), dpi=110, squeeze=False)
    for ax in axes.flat[len(groups):]:
        ax.axis("off")
    for ax, group in zip(axes.flat, groups, strict=False):
        result = report["results"][group]
        for key, label in CURVES.items():
            curve = result["per_step"].get(key)
            if curve is not None:
                ax.plot(range(1, len(curve) + 1), curve, label=label, lw=1.2,
                        ls="--" if key in ("copy_last", "posterior") else "-")
        low, high = result.get("mean_minus_copy_last_ci95_over_videos", result["mean_minus_copy_last_ci95"])
        verdict = "beats copying" if result["beats_copy_last"] else "does not beat copying"
        ax.set_title(f"{group} ({result['windows']} windows)\nmean - copy {result['mean_minus_copy_last']:+.4f} "
                     f"[{low:+.4f}, {high:+.4f}]: {verdict}", fontsize=8)
        ax.set_xlabel("predicted step", fontsize=8)
        ax.set_ylabel("token MSE", fontsize=8)
        ax.set_yscale("log")
        ax.tick_params(labelsize=7)
    axes.flat[0].legend(fontsize=6, frameon=False)
    fig.suptitle(f"open-loop errors: {report.get('checkpoint', '')}", fontsize=9)
    save_figure(fig, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    a = parser.add_argument
    a("--checkpoint", help="a stage-1+2 checkpoint (vmbrl3 pretrain)")
    a("--data", help="the folder it was pre-trained on")
    a("--val-fraction", type=float, default=0.05, help="the pre-training run's --val-fraction")
    a("--seed", type=int, default=0, help="the pre-training run's --seed (it fixes the validation split)")
    a("--windows", type=int, default=64, help="validation windows per group")
    a("--by", choices=("source", "policy"), default="source",
      help="group the windows by source, or by source and the policy of the episode (default source)")
    a("--samples", type=int, default=SAMPLES, help="prior draws averaged into the predictive mean")
    a("--out", type=Path, help="the JSON report (its PNG beside it)")
    a("--replot", type=Path, help="draw the PNG of this JSON report again (beside it) and exit")
    args = parser.parse_args()
    if args.replot is not None:
        plot(json.loads(args.replot.read_text()), args.replot.with_suffix(".png"))
        return
    missing = [f"--{name}" for name in ("checkpoint", "data", "out") if getattr(args, name) is None]
    if missing:
        parser.error(f"the following arguments are required: {', '.join(missing)} (or --replot JSON)")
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
        sources.setdefault(video_group(folder, index, args.by), []).append(index)
    torch.manual_seed(0)
    results: dict[str, Any] = {}
    pooled: dict[str, list[torch.Tensor]] = {}
    pooled_videos: list[np.ndarray] = []
    for source, ids in sorted(sources.items()):
        windows = SequenceDataset(folder, CONTEXT + HORIZON, ids)
        picks = np.random.default_rng(0).choice(len(windows), min(args.windows, len(windows)), replace=False)
        frames = torch.stack([windows[int(i)] for i in np.sort(picks)])
        video_of = np.array([windows.locate(int(i))[0] for i in np.sort(picks)])
        tokens = torch.cat([encoder.features(chunk) for chunk in frames.split(8)])
        steps = open_loop_step_errors(model, tokens, args.samples)
        errors = {key: value.mean(1) for key, value in steps.items()}
        for key, value in steps.items():
            pooled.setdefault(key, []).append(value)
        pooled_videos.append(video_of)
        names = {int(v): folder.videos[v].path.name for v in np.unique(video_of)}
        results[source] = {"windows": len(picks), "videos": len(ids), **against_copy_last(errors, video_of, names),
                           "per_step": per_step(steps)}
        print(source, _brief(results[source]))
    every = {key: torch.cat(values) for key, values in pooled.items()}
    results["all"] = {"windows": len(every["mean"]), "videos": len(val),
                      **against_copy_last({key: value.mean(1) for key, value in every.items()},
                                          np.concatenate(pooled_videos)),
                      "per_step": per_step(every)}
    print("all", _brief(results["all"]))
    report = {
        "benchmark": "open_loop",
        "command": command_line(),
        "commit": git_commit(),
        "description": __doc__.split("\n\n")[1].replace("\n", " "),
        "machine": machine_info(),
        "checkpoint": str(args.checkpoint),
        "checkpoint_stages": ckpt.info.get("stages", {}).get("2", {}).get("steps"),
        "context": CONTEXT, "horizon": HORIZON, "samples": args.samples, "by": args.by,
        "seconds": round(time.perf_counter() - start, 1),
        "results": results,
    }
    write_json(args.out, report)
    plot(report, args.out.with_suffix(".png"))


if __name__ == "__main__":
    main()
