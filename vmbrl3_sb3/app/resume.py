"""Resumable checkpoints of a ``vmbrl3 train`` run: what one keeps, when one is taken, how a run restores one.

A checkpoint is a folder ``checkpoints/step_<N>/`` (``model.zip``: networks, optimizers, counters;
``replay.npz``; ``state.json``: RNG states, logger and evaluation positions) and ``checkpoints/latest.json``,
the pointer to the newest complete one, written last. Every file is written atomically, so a run killed at
any moment resumes from its newest complete checkpoint. The one before it is pruned only once the next is
complete, so two are kept: a resume that cannot read the newest one (or finds ``latest.json`` lost or truncated)
goes on from the newest one it can read, keeps the unreadable one as ``unreadable_step_<N>/``, and never deletes
a checkpoint it could not read.

Exact resume: a checkpoint is taken between rollouts (after the updates of the last one) at an episode
boundary: the first rollout start at or after each multiple of ``--checkpoint-freq`` at which every env has
just finished an episode (with one env: the first episode end after the multiple that is also a rollout end;
fixed-length episodes whose length ``train_freq`` divides end exactly there). Every reset of training env
``i`` is seeded from ``(seed, i, episode index)`` (:class:`~wrappers.episodes.SeededEpisodes`), and a
checkpoint keeps the networks, optimizers, replay buffer (with its RNG), step/update/episode counters, the
numerical guard's counters, the logger's position and pending values, and the torch/numpy/python/action-space
RNG states. So a run resumed from step N resets its envs into the same episodes and computes the same losses
and weights as an uninterrupted one (on the CPU, with a fixed seed). When no episode boundary comes within a
whole ``--checkpoint-freq`` after the multiple (episodes of varying length), and at the end of a run that
stops mid-episode, the checkpoint is taken where the run is: resuming from it ends the episodes in progress
(also in the replay buffer) and starts new ones, so it continues deterministically but not as the
uninterrupted run would.

On Ctrl-C or SIGTERM (:class:`~vmbrl3_sb3.common.stopping.StopRequest`) the run trains on to the next episode
boundary, at most until every env has finished the episode it is in, writes a checkpoint there and stops; so
a stopped run loses no work and still resumes exactly. A second signal stops at once (the newest periodic
checkpoint is where it goes on from).
"""

from __future__ import annotations

import errno
import json
import os
import random
import re
import shutil
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import CSVOutputFormat, Logger, make_output_format
from stable_baselines3.common.vec_env import VecEnv

from vmbrl3_sb3.app.run_folder import resume_command
from vmbrl3_sb3.common.io import atomic_write, atomic_write_bytes, yaml_safe
from vmbrl3_sb3.common.stopping import StopRequest

CHECKPOINT_FORMAT = "vmbrl3-train-checkpoint-1"
CHECKPOINTS = "checkpoints"
LATEST = "latest.json"
STEP_DIR = re.compile(r"step_\d{9}")
FILES = ("model.zip", "replay.npz", "state.json")
FINAL_MODEL = "final_model.zip"
BEST_MODEL = "best_model.zip"


class Evaluation(Protocol):
    """What a checkpoint needs of the evaluation callback: its position (evaluations so far, call counter)."""

    def position(self) -> dict[str, Any]: ...


def _rng_state(model: Any) -> dict[str, Any]:
    np_state = np.random.get_state(legacy=False)
    np_state["state"]["key"] = np_state["state"]["key"].tolist()
    cuda = [s.tolist() for s in torch.cuda.get_rng_state_all()] if torch.cuda.is_available() else []
    return {"torch": torch.get_rng_state().tolist(), "cuda": cuda, "numpy": np_state, "python": list(random.getstate()),
            "action_space": model.action_space.np_random.bit_generator.state}


def _set_rng_state(model: Any, state: dict[str, Any]) -> None:
    torch.set_rng_state(torch.tensor(state["torch"], dtype=torch.uint8))
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([torch.tensor(s, dtype=torch.uint8) for s in state["cuda"]])
    np_state = state["numpy"]
    np_state["state"]["key"] = np.asarray(np_state["state"]["key"], dtype=np.uint32)
    np.random.set_state(np_state)
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    model.action_space.np_random.bit_generator.state = state["action_space"]


def _guard_state(guard: Any) -> dict[str, Any]:
    return {"updates": guard.updates, "consecutive": guard.consecutive, "total_skips": guard.total_skips,
            "skips": dict(guard.skips), "streak": dict(guard._streak), "last_reason": guard._last_reason}


def _set_guard_state(guard: Any, state: dict[str, Any]) -> None:
    guard.updates, guard.consecutive = int(state["updates"]), int(state["consecutive"])
    guard.total_skips, guard._last_reason = int(state["total_skips"]), str(state["last_reason"])
    guard.skips.clear()
    guard.skips.update(state["skips"])
    guard._streak.clear()
    guard._streak.update(state["streak"])


def _pending_logs(logger: Logger) -> dict[str, Any]:
    """The values recorded since the logger's last dump (plain ones only), to be dumped after a resume."""
    plain = (bool, int, float, str, np.generic)
    keys = [k for k, v in logger.name_to_value.items() if isinstance(v, plain)]
    return {"values": {k: yaml_safe(logger.name_to_value[k]) for k in keys},
            "counts": {k: int(logger.name_to_count[k]) for k in keys if k in logger.name_to_count},
            "excluded": {k: yaml_safe(logger.name_to_excluded[k]) for k in keys if k in logger.name_to_excluded}}


def set_pending_logs(logger: Logger, pending: dict[str, Any]) -> None:
    """Put a checkpoint's not-yet-dumped logger values back, so the next dump writes the row the uninterrupted run
    would have written."""
    logger.name_to_value.update(pending["values"])
    logger.name_to_count.update(pending["counts"])
    logger.name_to_excluded.update({k: tuple(v) if isinstance(v, list) else v
                                    for k, v in pending["excluded"].items()})


def _next_episodes(env: VecEnv) -> list[int] | None:
    """Each training env's next episode index (:class:`SeededEpisodes`), or None when they are not wrapped."""
    try:
        return [int(n) for n in env.env_method("get_next_episode")]
    except AttributeError:
        return None


def at_episode_boundary(model: Any) -> bool:
    """Whether every env has just finished an episode (true before the first step of ``learn``, too)."""
    starts = model._rollout_starts
    return starts is None or bool(np.all(starts))


def _pointer(run_dir: Path) -> tuple[Path | None, str | None]:
    """The folder ``latest.json`` names, or None and what is wrong with it (None when it is simply absent)."""
    path = run_dir / CHECKPOINTS / LATEST
    if not path.is_file():
        return None, None
    try:
        name = json.loads(path.read_text())["dir"]
        if not isinstance(name, str) or not STEP_DIR.fullmatch(name):
            raise ValueError(f"'dir' is {name!r}, not a step_<N> folder")
    except (OSError, ValueError, KeyError, TypeError) as err:
        return None, f"{path} is unreadable ({type(err).__name__}: {err})"
    folder = path.parent / name
    missing = [f for f in FILES if not (folder / f).is_file()]
    if missing:
        return None, f"{path} names {name}, which lacks {', '.join(missing)}"
    return folder, None


def checkpoint_candidates(run_dir: str | Path) -> tuple[list[Path], str | None]:
    """The checkpoints a resume may go on from, newest first, and what is wrong with ``latest.json`` (or None).

    With a readable pointer: the folder it names, then the older complete ones (those whose ``state.json``, written
    last, exists). Without one (missing, empty, truncated, naming a broken folder): every complete folder, so that
    a lost pointer never costs a checkpoint. A resume tries them in turn (see ``vmbrl3_sb3.app.training``).
    """
    run_dir = Path(run_dir)
    folders = sorted((f for f in (run_dir / CHECKPOINTS).glob("step_*")
                      if f.is_dir() and STEP_DIR.fullmatch(f.name) and (f / "state.json").is_file()),
                     key=lambda f: f.name, reverse=True)
    pointed, problem = _pointer(run_dir)
    if pointed is not None:
        return [pointed, *(f for f in folders if f.name < pointed.name)], None
    if problem is None and folders:
        problem = f"{run_dir / CHECKPOINTS / LATEST} is missing"
    return folders, problem


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """The newest complete checkpoint folder of a run (the one ``latest.json`` names, else the newest complete
    folder), or None."""
    candidates, _ = checkpoint_candidates(run_dir)
    return candidates[0] if candidates else None


def step_of(folder: Path) -> int:
    """The step a checkpoint folder ``step_<N>`` was taken at."""
    return int(folder.name.removeprefix("step_"))


def latest_step(run_dir: str | Path) -> int | None:
    """The step of the newest complete checkpoint (the one ``latest.json`` names; without a readable pointer, the
    newest complete folder), or None."""
    try:
        return int(json.loads((Path(run_dir) / CHECKPOINTS / LATEST).read_text())["num_timesteps"])
    except (OSError, ValueError, KeyError, TypeError):
        folder = latest_checkpoint(run_dir)
        return step_of(folder) if folder is not None else None


def resume_hint(run_dir: Path) -> str:
    """```vmbrl3 train --resume RUN` continues from step N`` (or ``from the start``), for messages."""
    step = latest_step(run_dir)
    return f"`{resume_command(run_dir)}` continues {f'from step {step}' if step is not None else 'from the start'}"


def set_aside(folder: Path) -> Path:
    """Rename an unreadable checkpoint to ``unreadable_step_<N>`` (never pruned nor overwritten); returns the name."""
    target = folder.with_name(f"unreadable_{folder.name}")
    n = 1
    while target.exists():
        n += 1
        target = folder.with_name(f"unreadable_{folder.name}.{n}")
    folder.rename(target)
    return target


def prune_checkpoints(run_dir: Path, keep: Path | None, previous: Path | None = None) -> None:
    """Delete every ``step_*`` folder but ``keep`` and ``previous`` (older ones, and half-written ones of a killed
    run); set-aside ``unreadable_*`` folders are never touched."""
    kept = {folder.name for folder in (keep, previous) if folder is not None}
    for folder in (run_dir / CHECKPOINTS).glob("step_*"):
        if folder.is_dir() and folder.name not in kept:
            shutil.rmtree(folder, ignore_errors=True)


def _csv_format(logger: Logger) -> CSVOutputFormat | None:
    return next((f for f in logger.output_formats if isinstance(f, CSVOutputFormat)), None)


def _csv_rows(logger: Logger) -> int:
    csv = _csv_format(logger)
    if csv is None:
        return 0
    csv.file.flush()
    return max(0, len(Path(csv.file.name).read_text().splitlines()) - 1)


class _ContinuedCSV(CSVOutputFormat):
    """SB3's CSV output continuing a ``progress.csv`` from its first ``rows`` rows (those before the checkpoint)."""

    def __init__(self, filename: str, kept: list[str]) -> None:
        atomic_write_bytes(filename, "".join(kept).encode())  # a kill now leaves the old rows or the kept ones
        self.file = open(filename, "r+")  # noqa: SIM115 (closed by close(), as SB3's)
        self.file.seek(0, os.SEEK_END)
        self.keys = kept[0].rstrip("\n").split(",") if kept else []
        self.separator, self.quotechar = ",", '"'


def make_logger(run_dir: Path, csv_rows: int | None = None, tensorboard_log: str | Path | None = None) -> Logger:
    """stdout, ``progress.csv`` in ``run_dir`` and tensorboard (``tensorboard_log/<run folder name>/``, by default
    ``run_dir``); with ``csv_rows`` the CSV keeps that many old rows."""
    run_dir.mkdir(parents=True, exist_ok=True)
    formats = [make_output_format("stdout", str(run_dir))]
    if csv_rows is None:
        formats.append(make_output_format("csv", str(run_dir)))
    else:
        path = run_dir / "progress.csv"
        lines = path.read_text().splitlines(keepends=True) if path.is_file() else []
        formats.append(_ContinuedCSV(str(path), lines[: 1 + csv_rows] if lines and csv_rows > 0 else []))
    events = run_dir if tensorboard_log is None else Path(tensorboard_log) / run_dir.name
    formats.append(make_output_format("tensorboard", str(events)))
    logger = Logger(str(run_dir), formats)
    logger.log(f"Logging to {run_dir}")  # as SB3's configure
    return logger


def remove_temp_files(run_dir: Path) -> None:
    """Remove the temp files of atomic writes a killed run left (``.<name>.<hex>.tmp``, never a complete file)."""
    for path in run_dir.rglob(".*.tmp"):
        if path.is_file():
            path.unlink(missing_ok=True)


def clear_outputs(run_dir: Path) -> None:
    """Remove what a killed run left before its first complete checkpoint, before starting it over (half-written
    ``step_*`` folders included; there is no complete one when this is called)."""
    for path in [run_dir / "evaluations.npz", run_dir / "progress.csv", run_dir / FINAL_MODEL, run_dir / BEST_MODEL,
                 *run_dir.glob("events.out.tfevents.*")]:
        path.unlink(missing_ok=True)
    prune_checkpoints(run_dir, None)


def disk_full(err: OSError, run_dir: Path) -> OSError | None:
    """For a plain disk-full error (not a checkpoint's, which says more): one that names the file and says how the
    run goes on, from its newest checkpoint or from the start when it has none; else None."""
    if err.errno != errno.ENOSPC or err.strerror != os.strerror(errno.ENOSPC):
        return None
    then = resume_hint(run_dir) if latest_step(run_dir) is not None else (
        "start the run again: it has no checkpoint to resume from (--checkpoint-freq 0, or none written yet)")
    return OSError(errno.ENOSPC, f"disk full while writing {err.filename or 'a file of the run'} on "
                                 f"{_mount_of(run_dir)}: free space, then {then}", err.filename)


def save_checkpoint(model: Any, run_dir: Path, evaluation: Evaluation | None) -> Path:
    """Write a complete resumable state into ``checkpoints/step_<N>/``, then point ``latest.json`` at it."""
    step = int(model.num_timesteps)
    folder = run_dir / CHECKPOINTS / f"step_{step:09d}"
    try:
        return _write_checkpoint(model, run_dir, folder, step, evaluation)
    except OSError as err:
        if err.errno != errno.ENOSPC:
            raise
        if latest_step(run_dir) != step:
            shutil.rmtree(folder, ignore_errors=True)  # the half-written one; frees its space
        kept = latest_step(run_dir)
        if kept is None:
            old = "no earlier checkpoint exists: free space and start the run again"
        else:
            old = (f"the previous checkpoint (step {kept}, {run_dir / CHECKPOINTS / LATEST}) is intact: free space, "
                   f"then `{resume_command(run_dir)}` continues from it")
        raise OSError(errno.ENOSPC, f"disk full while writing checkpoint {folder} (step {step}) on "
                                    f"{_mount_of(run_dir)}; {old}") from err


def _mount_of(path: Path) -> str:
    """The mount point holding ``path`` (where space must be freed)."""
    path = path.resolve()
    while not path.is_mount() and path != path.parent:
        path = path.parent
    return str(path)


def _write_checkpoint(model: Any, run_dir: Path, folder: Path, step: int, evaluation: Evaluation | None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write(folder / "model.zip", model.save)
    model.save_replay_buffer(folder / "replay.npz")
    state = {
        "format": CHECKPOINT_FORMAT,
        "num_timesteps": step,
        "n_updates": int(model._n_updates),
        "episode_num": int(model._episode_num),
        "at_episode_boundary": at_episode_boundary(model),
        "next_episodes": _next_episodes(model.env),
        "guard": _guard_state(model.guard),
        "rng": _rng_state(model),
        "evaluation": evaluation.position() if evaluation is not None else None,
        "logger": {"csv_rows": _csv_rows(model.logger), "pending": _pending_logs(model.logger)},
    }
    atomic_write_bytes(folder / "state.json", json.dumps(state).encode())
    older = [f for f in checkpoint_candidates(run_dir)[0] if f.name < folder.name]
    write_pointer(run_dir, folder, step)
    prune_checkpoints(run_dir, folder, older[0] if older else None)  # the one before stays until the next is complete
    return folder


def write_pointer(run_dir: Path, folder: Path, step: int) -> None:
    """Point ``latest.json`` at the complete checkpoint ``folder`` (taken at ``step``), atomically."""
    pointer = {"dir": folder.name, "num_timesteps": step, "files": list(FILES)}
    atomic_write_bytes(run_dir / CHECKPOINTS / LATEST, json.dumps(pointer, indent=1).encode())


class CheckpointEveryCallback(BaseCallback):
    """A complete checkpoint (:func:`save_checkpoint`) at the first episode boundary at or after every ``freq`` steps,
    and, once ``stop`` was requested, at the next boundary, after which it stops the run.

    The boundary is a rollout start at which every env has just finished an episode, so that resuming is
    exact; when none comes within ``freq`` steps after the multiple, the checkpoint is taken there anyway, and
    a requested stop takes it once every env has finished the episode it was in when the stop came.

    :param run_dir: the run folder (checkpoints go to ``run_dir/checkpoints/``).
    :param freq: agent steps between periodic checkpoints (> 0).
    :param evaluation: the run's evaluation callback, whose position the checkpoint keeps (or None).
    :param stop: the run's :class:`~vmbrl3_sb3.common.stopping.StopRequest` (or None: signals stop the run at once).
    """

    def __init__(self, run_dir: Path, freq: int, evaluation: Evaluation | None,
                 stop: StopRequest | None = None) -> None:
        super().__init__()
        self.run_dir, self.freq, self.evaluation, self.stop = run_dir, freq, evaluation, stop
        self.next_step = freq
        self._episodes_at_stop: list[int] | None = None

    def _init_callback(self) -> None:
        self.next_step = (self.model.num_timesteps // self.freq + 1) * self.freq

    def _on_rollout_start(self) -> None:
        step = self.model.num_timesteps
        if self.stop is not None and self.stop.requested:
            if at_episode_boundary(self.model) or self._episode_ended_since_stop():
                save_checkpoint(self.model, self.run_dir, self.evaluation)
                self.stop.stop()
            return
        if step >= self.next_step and (at_episode_boundary(self.model) or step >= self.next_step + self.freq):
            save_checkpoint(self.model, self.run_dir, self.evaluation)
            self.next_step = (step // self.freq + 1) * self.freq

    def _episode_ended_since_stop(self) -> bool:
        """Whether every env has begun a new episode since the first rollout start after the stop request."""
        now = _episodes_begun(self.model)
        if self._episodes_at_stop is None:
            self._episodes_at_stop = now
            return False
        return all(n > s for n, s in zip(now, self._episodes_at_stop, strict=True))

    def _on_step(self) -> bool:
        return True


def _episodes_begun(model: Any) -> list[int]:
    """Per env, the episodes begun so far (:class:`SeededEpisodes`' counters; else the run's episode count)."""
    episodes = _next_episodes(model.env)
    return episodes if episodes is not None else [int(model._episode_num)] * model.env.num_envs


def restore_checkpoint(model: Any, checkpoint: Path, seed: int) -> dict[str, Any]:
    """Load ``checkpoint``'s replay buffer, RNG and guard states into ``model`` (loaded from its ``model.zip``) and
    point its envs at the episodes the uninterrupted run would reset into; returns the checkpoint's state.json
    (the logger and evaluation positions are the caller's to restore)."""
    model.load_replay_buffer(checkpoint / "replay.npz")
    model.replay_buffer.end_episodes()  # the envs start new episodes after a resume (a no-op at a boundary)
    state = json.loads((checkpoint / "state.json").read_text())
    _set_rng_state(model, state["rng"])
    if state.get("guard") is not None:
        _set_guard_state(model.guard, state["guard"])
    env = model.env
    next_episodes = state.get("next_episodes")
    if next_episodes is not None and len(next_episodes) == env.num_envs:
        # At a boundary each env's current episode (already reset) is started again, as the uninterrupted run has it.
        again = 1 if state.get("at_episode_boundary") else 0
        for i, episode in enumerate(next_episodes):
            env.env_method("set_next_episode", max(0, int(episode) - again), indices=[i])
    else:
        env.seed(seed + model.num_timesteps)  # new episodes, seeded by where the run is
    return state


def restore_newest(candidates: list[Path], problem: str | None, load: Callable[[Path], Any],
                   seed: int) -> tuple[Any, dict[str, Any]]:
    """The model of the newest checkpoint of ``candidates`` (:func:`checkpoint_candidates`) that can be read
    (``load(folder)`` then :func:`restore_checkpoint`), and its state.json; ``problem``: what is wrong with
    latest.json. A checkpoint that cannot be read is never deleted: when an older one is read instead, the newer
    ones are renamed ``unreadable_step_<N>`` (never pruned nor overwritten); when none can be read, nothing is
    touched and a ValueError names them all."""
    failed: list[tuple[Path, BaseException]] = []
    for checkpoint in candidates:
        try:
            model = load(checkpoint)
            state = restore_checkpoint(model, checkpoint, seed)
            break
        except (ValueError, KeyError, TypeError, FileNotFoundError) as err:
            failed.append((checkpoint, err))
    else:
        tried = "; ".join(f"{c.name}: {_first_line(e)}" for c, e in failed)
        run_dir = candidates[0].parent.parent if candidates else "the run"
        raise ValueError(f"--resume {run_dir}: no checkpoint can be read ({tried}){'; ' + problem if problem else ''}. "
                         "They are left as they are: restore them from a copy, or start another run")
    if problem is not None:
        print(f"{problem}: resuming from the newest complete checkpoint, {checkpoint.name}", file=sys.stderr)
    for folder, err in failed:
        aside = set_aside(folder)
        print(f"checkpoint {folder} cannot be read ({_first_line(err)}): kept as {aside}; resuming from the one "
              f"before it, {checkpoint.name}", file=sys.stderr)
    return model, state


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


__all__ = [
    "CHECKPOINTS", "CheckpointEveryCallback", "Evaluation", "at_episode_boundary", "checkpoint_candidates",
    "clear_outputs", "disk_full", "remove_temp_files",
    "latest_checkpoint", "latest_step", "make_logger", "prune_checkpoints", "restore_checkpoint", "restore_newest",
    "resume_hint", "save_checkpoint", "set_aside", "set_pending_logs", "step_of", "write_pointer",
]
