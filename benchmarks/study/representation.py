"""What became of a study run's pre-trained representation: how far its tokens drifted, how well the task-agnostic
model fits the run's own frames at the start and at the end, and whether the stack uses it.

Diagnostics the study reports where a goal is missed, for each run that started from a pre-trained checkpoint
(``vmbrl3``, ``naive_finetune``; ``scratch`` has none), on the frames the run trained on (its replay), with the
run's model (its final model when complete, else its newest checkpoint) and the checkpoint it started from (the
path and sha256 its ``config.yml`` recorded, else the zoo name there, verified by the same sha256):

- ``token_drift``: ||tokens - tokens_0|| / ||tokens_0|| over ``--frames`` frames taken evenly over the replay, the
  run's MAE against the checkpoint's (the probe's measure, :mod:`benchmarks.probe`): a fine-tune that moves the
  tokens far may have lost what pre-training learned.
- ``task_agnostic_r2_pretrained``: the R^2 of the checkpoint's task-agnostic model's reconstruction of its own
  MAE's tokens (the posterior's representation prediction, filtered over windows of the replay), against each
  token's mean over the frames: what pre-training's model knows of this task's frames (1: all of it; 0 or below:
  no more than a constant frame).
- ``task_agnostic_r2``: the same with the run's MAE and the run's task-agnostic model (frozen by default, so
  fitting tokens that moved): what the stack's lower model makes of the tokens it is fed at the end. Stacked
  runs (``vmbrl3``) only, as is the next.
- ``task_agnostic_reliance``: whether the task-conditional posterior needs the task-agnostic model: the
  increase of its representation + reward loss on the same windows when the task-agnostic feature is replaced by
  its mean, over the increase when the embedding is (``posterior_losses`` holds the losses). Near 0: the
  posterior gets nothing from the pre-trained dynamics that the embedding does not give it.

It writes ``representation.json`` into the run folder; the study's report reads it into each arm's
``final_train`` and :mod:`benchmarks.study.save_runs` keeps it. It needs the run's checkpoint and replay, so it
runs on the machine that holds them; rerun it as the runs go on, before ``save_runs``: each rerun at a newer
checkpoint adds its figures to the file's ``history`` (one entry per step; a run whose file is up to date is
skipped), so running it while the study trains (e.g. every 10 minutes: a checkpoint comes every 2,500 steps)
gives how the representation moved over training::

    OMP_NUM_THREADS=1 python -m benchmarks.study.representation --runs-dir runs/study100k
"""

from __future__ import annotations

import contextlib
import copy
import json
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from benchmarks.common import git_commit, write_json
from benchmarks.study.each_run import measure_each_run
from benchmarks.study.runner import FINISHED, finished_step
from benchmarks.study.summary import REPRESENTATION_FILE
from vmbrl3_sb3 import VMBRL3
from vmbrl3_sb3.agent.buffers import SequenceBatch, SequenceReplayBuffer
from vmbrl3_sb3.agent.world_model import TaskAgnosticModel, WorldModel
from vmbrl3_sb3.app.resume import FINAL_MODEL, latest_checkpoint, latest_step
from vmbrl3_sb3.common.checkpoint import load_pretrained
from vmbrl3_sb3.common.presets import get_preset
from vmbrl3_sb3.common.zoo import resolve_pretrained, sha256_of
from vmbrl3_sb3.nets.rssm import State

FRAMES = 512  # frames of the token drift: enough for 3 digits, a few seconds of the small MAE
WINDOWS, WINDOW_LENGTH = 64, 50  # the task-agnostic fit: 16 windows of 20 frames gave 0.13 and 0.50 in two halves
HISTORY_KEYS = ("num_timesteps", "token_drift", "task_agnostic_r2_pretrained", "task_agnostic_r2",  # per step
                "task_agnostic_reliance")


def starting_checkpoint(config: dict[str, Any], run_dir: Path) -> Path:
    """The pre-trained checkpoint a run started from: the file its config recorded, else its zoo name's file,
    either only with the recorded sha256."""
    recorded = config["pretrained"]
    path, name, sha256 = Path(recorded["path"]), str(recorded["name"]), recorded["sha256"]
    if path.is_file() and sha256_of(path) == sha256:
        return path
    try:
        found = resolve_pretrained(name)
    except (FileNotFoundError, ValueError):
        found = None
    if found is not None and sha256_of(found) == sha256:
        return found
    raise FileNotFoundError(f"{run_dir.name} started from {name!r} (sha256 {sha256[:12]}...), which is neither at "
                            f"{path} nor by that name in the zoo with that digest: put that file back at {path}")


def replay_frames(buffer: SequenceReplayBuffer, count: int) -> np.ndarray:
    """``count`` frames (N, C, H, W) uint8 taken evenly over every frame the buffer holds."""
    stored = np.concatenate([buffer.observations[env, :n] for env, n in enumerate(buffer._counts)])
    if not len(stored):
        raise ValueError("the replay holds no frames")
    return stored[np.linspace(0, len(stored) - 1, min(count, len(stored))).round().astype(np.int64)]


def replay_windows(buffer: SequenceReplayBuffer, count: int = WINDOWS, length: int = WINDOW_LENGTH) -> SequenceBatch:
    """Up to ``count`` windows (B, T) of ``length`` consecutive frames of one episode each (the windows training
    samples from), their starts spread evenly over env 0's replay."""
    starts = buffer._valid_starts(0, length)
    if not len(starts):
        raise ValueError(f"the replay holds no episode of {length} frames")
    chosen = np.unique(starts[np.linspace(0, len(starts) - 1, count).round().astype(np.int64)])
    return buffer._get_samples((chosen[:, None] + np.arange(length)) % buffer.buffer_size)  # env 0's slots


@contextlib.contextmanager
def _evaluating(module: torch.nn.Module, seed: int | None = None) -> Iterator[None]:
    """Within the block: ``module`` in eval mode and, with ``seed``, the global generator seeded (both put back
    after)."""
    was_training = module.training
    module.eval()
    try:
        with torch.random.fork_rng():
            if seed is not None:
                torch.manual_seed(seed)
            yield
    finally:
        module.train(was_training)


@torch.no_grad()
def tokens_of(encoder: torch.nn.Module, frames: np.ndarray) -> torch.Tensor:
    """The encoder's unmasked tokens of uint8 frames (..., C, H, W): (..., L, D) float32, in eval mode."""
    with _evaluating(encoder):
        return encoder.features(torch.as_tensor(frames)).float()


def relative_drift(tokens: torch.Tensor, tokens_0: torch.Tensor) -> float:
    """||tokens - tokens_0|| / ||tokens_0|| over every element."""
    return float(torch.linalg.vector_norm((tokens - tokens_0).double()) / torch.linalg.vector_norm(tokens_0.double()))


@torch.no_grad()
def task_agnostic_r2(model: TaskAgnosticModel, tokens: torch.Tensor) -> float:
    """R^2 of the model's filtered reconstruction of ``tokens`` (B, T, L, D) against each token element's mean over
    the B * T frames: 1 - mean squared error / mean variance. The posterior's samples are drawn from a fixed seed
    (the global generator is left as it was), so the same run gives the same figure."""
    with _evaluating(model, seed=0):
        states, _, _, _ = model.observe(tokens)
        error = (model.representation(states.feat()) - tokens).double().pow(2).mean()
    variance = (tokens - tokens.mean((0, 1), keepdim=True)).double().pow(2).mean()
    return float(1.0 - error / variance)


@contextlib.contextmanager
def _mean_of(world_model: WorldModel, part: str) -> Iterator[None]:
    """Within the block, the task-conditional posterior sees ``part`` ("task_agnostic": the task-agnostic feature;
    "embedding") replaced by its mean over the batch's frames: a mean ablation of that input."""
    def posterior_input(embed: torch.Tensor, task_agnostic_states: State | None) -> torch.Tensor:
        if part == "embedding":
            embed = embed.mean((0, 1), keepdim=True).expand_as(embed)
        feat = task_agnostic_states.feat()
        if part == "task_agnostic":
            feat = feat.mean((0, 1), keepdim=True).expand_as(feat)
        return torch.cat([feat, embed], -1) if world_model.concat_embed else feat

    world_model.posterior_input = posterior_input  # the instance's, over the class's method
    try:
        yield
    finally:
        del world_model.posterior_input


@torch.no_grad()
def task_agnostic_reliance(world_model: WorldModel, tokens: torch.Tensor, batch: SequenceBatch) -> dict[str, Any]:
    """How much the stacked task-conditional posterior uses the task-agnostic model: its representation and reward
    losses on ``batch`` (its frames' tokens: ``tokens``, (B, T, L, D)) as trained, with the task-agnostic feature
    replaced by its mean, and with the embedding replaced by its mean (with ``concat_embed``);
    ``task_agnostic_reliance`` = the loss increase of the first ablation over that of the second (0: nothing the
    embedding does not give; 1: as needed as the embedding)."""

    def losses() -> dict[str, float]:
        with _evaluating(world_model, seed=0):
            _, metrics, _ = world_model.loss(tokens, batch.action, batch.reward, batch.is_terminal, frozen=True)
        return {key: metrics[key] for key in ("rep_loss", "reward_loss")}

    trained, ablated = losses(), {}
    for part in ("task_agnostic", "embedding") if world_model.concat_embed else ("task_agnostic",):
        with _mean_of(world_model, part):
            ablated[part] = losses()
    measured = {"trained": trained, **{f"{part}_mean": v for part, v in ablated.items()}}
    return {"losses": measured, "task_agnostic_reliance": reliance_ratio(measured)}


def reliance_ratio(losses: dict[str, dict[str, float]]) -> float | None:
    """The summed losses' increase without the task-agnostic feature over that without the embedding; None where
    the embedding was not ablated or its ablation cost nothing (no yardstick)."""
    total = {name: sum(values.values()) for name, values in losses.items()}
    if "embedding_mean" not in total or total["embedding_mean"] <= total["trained"]:
        return None
    return (total["task_agnostic_mean"] - total["trained"]) / (total["embedding_mean"] - total["trained"])


def representation_record(run_dir: Path, frames: int = FRAMES) -> dict[str, Any] | None:
    """The run's record (see the module's text), or None for a run without a pre-trained checkpoint."""
    config = yaml.safe_load((run_dir / "config.yml").read_text())
    if not config.get("pretrained"):
        return None
    checkpoint = latest_checkpoint(run_dir)
    if checkpoint is None and finished_step(run_dir) is not None:
        raise FileNotFoundError(f"{run_dir.name} finished on another machine ({FINISHED}) and its "
                                f"{REPRESENTATION_FILE} was not kept with it: measure it where its checkpoints are")
    if checkpoint is None:
        raise FileNotFoundError(f"{run_dir.name} has no complete checkpoint yet (its replay holds the frames)")
    complete = (run_dir / FINAL_MODEL).is_file()
    model_path = run_dir / FINAL_MODEL if complete else checkpoint / "model.zip"
    start = time.perf_counter()
    model = VMBRL3.load(model_path, device="cpu")
    encoder = model.policy.encoder
    started_from = starting_checkpoint(config, run_dir)
    pretrained = load_pretrained(started_from)
    encoder_0 = copy.deepcopy(encoder)
    task_agnostic_0 = TaskAgnosticModel(encoder.num_tokens, encoder.token_dim, get_preset(model.size))
    try:
        encoder_0.load_state_dict(pretrained.encoder)
        task_agnostic_0.load_state_dict(pretrained.task_agnostic)
    except RuntimeError as err:
        raise ValueError(f"{started_from} does not fit {run_dir.name}'s model: {err}") from err
    buffer = SequenceReplayBuffer.load(checkpoint / "replay.npz", device="cpu")
    sample, batch = replay_frames(buffer, frames), replay_windows(buffer)
    windows = batch.obs.numpy()
    world_model = model.policy.world_model
    stacked = world_model.task_agnostic is not None
    run_tokens = tokens_of(encoder, windows) if stacked else None  # the end fit and the ablations read them
    reliance = (task_agnostic_reliance(world_model, run_tokens, batch) if stacked
                else {"losses": None, "task_agnostic_reliance": None})
    return {
        "run": run_dir.name,
        "token_drift": relative_drift(tokens_of(encoder, sample), tokens_of(encoder_0, sample)),
        "task_agnostic_r2_pretrained": task_agnostic_r2(task_agnostic_0, tokens_of(encoder_0, windows)),
        "task_agnostic_r2": task_agnostic_r2(world_model.task_agnostic, run_tokens) if stacked else None,
        "task_agnostic_reliance": reliance["task_agnostic_reliance"],
        "posterior_losses": reliance["losses"],
        "num_timesteps": int(model.num_timesteps),
        "complete": complete,
        "model": str(model_path.relative_to(run_dir)),
        "frames_from": str((checkpoint / "replay.npz").relative_to(run_dir)),
        "frames": len(sample),
        "windows": list(windows.shape[:2]),
        "pretrained": {"name": config["pretrained"]["name"], "sha256": config["pretrained"]["sha256"]},
        "commit": git_commit(),
        "seconds": round(time.perf_counter() - start, 1),
    }


def up_to_date(run_dir: Path) -> bool:
    """Whether the run's file already holds its newest model (its final one, or its newest checkpoint); a run
    that finished on another machine (:data:`~benchmarks.study.runner.FINISHED`, restored without its
    checkpoints) is up to date when its file measured the final model."""
    try:
        previous = json.loads((run_dir / REPRESENTATION_FILE).read_text())
        if (run_dir / FINAL_MODEL).is_file() or finished_step(run_dir) is not None:
            return previous["complete"] is True
        return previous["complete"] is False and previous["num_timesteps"] == latest_step(run_dir)
    except (OSError, ValueError, KeyError, TypeError):
        return False


def with_history(record: dict[str, Any], run_dir: Path) -> dict[str, Any]:
    """``record`` with ``history``: the run file's earlier entries and this record's, one per step, oldest first."""
    try:
        earlier = json.loads((run_dir / REPRESENTATION_FILE).read_text())["history"]
    except (OSError, ValueError, KeyError, TypeError):
        earlier = []
    entries = {int(e["num_timesteps"]): e for e in earlier if isinstance(e, dict) and "num_timesteps" in e}
    entries[record["num_timesteps"]] = {k: record[k] for k in HISTORY_KEYS}
    return {**record, "history": [entries[step] for step in sorted(entries)]}


def measure(run_dir: Path, frames: int) -> str:
    """Measure one run folder's representation (``frames`` frames of token drift) into its
    ``representation.json``, unless it is up to date or started from no checkpoint: the line that says which."""
    if up_to_date(run_dir):
        return f"{run_dir.name}: up to date"
    record = representation_record(run_dir, frames)
    if record is None:
        return f"{run_dir.name}: no pre-trained checkpoint, nothing to compare"
    write_json(run_dir / REPRESENTATION_FILE, with_history(record, run_dir))
    r2 = record["task_agnostic_r2"]
    return (f"{run_dir.name} at step {record['num_timesteps']} ({record['model']}): token drift "
            f"{record['token_drift']:.4f}, task-agnostic R^2 {record['task_agnostic_r2_pretrained']:.3f} at the "
            f"start" + ("" if r2 is None else f", {r2:.3f} now") + f" ({record['seconds']} s)")


def main(argv: list[str] | None = None) -> int:
    return measure_each_run(argv, __doc__.splitlines()[0], "frames", FRAMES, "frames of the token drift", measure)


if __name__ == "__main__":
    sys.exit(main())
