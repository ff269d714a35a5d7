"""One ``vmbrl3 train`` run folder and all it holds, as one object: :class:`Run`.

``train``, ``--resume``, ``eval``, ``imagine`` and ``plot`` reach a run's files only through it: its config
(``config.yml``), its lock, its logger (``progress.csv`` and tensorboard, continued from a checkpoint's position),
its checkpoints (:mod:`vmbrl3_sb3.app.resume`), its evaluations and its final and best models. The folder's
naming, lock and env rules are in :mod:`vmbrl3_sb3.app.run_folder`; the checkpoints' format in
:mod:`vmbrl3_sb3.app.resume`.

A run lives in ``LOG_DIR/<env>_<variant>_s<seed>/`` (another run of the same flags in ``..._2/``, ``..._3/``:
:mod:`vmbrl3_sb3.app.run_folder`)::

    config.yml            everything used: settings, every agent argument, pretrained path + sha256, versions
    progress.csv          SB3 logger (also printed), and tensorboard events beside it (or in --tensorboard-log)
    evaluations.npz       as SB3's EvalCallback writes it (timesteps, results, ep_lengths[, successes])
    best_model.zip        the model at its best evaluation so far (EvalCallback's "New best mean reward!")
    imagination.png       the newest imagination strip (also a tensorboard image)
    checkpoints/
      step_000010000/     model.zip (networks, optimizers, counters), replay.npz, state.json (RNG states,
                          logger and evaluation positions)
      latest.json         pointer to the newest complete checkpoint, written last (the one before it is kept
                          until the next is complete)
    final_model.zip
    carried.json          each ``vmbrl3 unpack`` that made the folder (:mod:`vmbrl3_sb3.app.portable`)
    .vmbrl3.lock          the run's lock, held by the ``vmbrl3 train`` writing it (its pid inside)
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from stable_baselines3.common.logger import Logger

from vmbrl3_sb3.app import resume, run_folder
from vmbrl3_sb3.common.io import atomic_write_bytes, yaml_safe


@dataclass(frozen=True)
class Run:
    """The run folder at ``path`` (it need not exist yet: a new run creates it)."""

    path: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", Path(self.path))

    @classmethod
    def of_model(cls, model_path: str | Path) -> Run | None:
        """The run a model file belongs to (its folder or up to two above holds ``config.yml``), or None."""
        for folder in list(Path(model_path).resolve().parents)[:3]:
            if (folder / run_folder.CONFIG).is_file():
                return cls(folder)
        return None

    # ---------------------------------------------------------------------------------------- files

    @property
    def config_path(self) -> Path:
        return self.path / run_folder.CONFIG

    @property
    def final_model(self) -> Path:
        return self.path / resume.FINAL_MODEL

    @property
    def best_model(self) -> Path:
        return self.path / resume.BEST_MODEL

    @property
    def evaluations(self) -> Path:
        """``evaluations.npz``, as SB3's ``EvalCallback`` writes it."""
        return self.path / "evaluations.npz"

    @property
    def imagination(self) -> Path:
        """The newest imagination strip, ``imagination.png``."""
        return self.path / "imagination.png"

    def exists(self) -> bool:
        """Whether the folder holds a run (its ``config.yml``)."""
        return self.config_path.is_file()

    # ---------------------------------------------------------------------------------------- config

    def config(self) -> dict[str, Any]:
        """The run's ``config.yml``, checked (a ValueError names what is wrong; FileNotFoundError without one)."""
        return run_folder.read_config(self.path)

    def write_config(self, config: dict[str, Any]) -> None:
        """Write ``config.yml`` atomically (a YAML-safe copy of ``config``)."""
        text = yaml.safe_dump(yaml_safe(config), sort_keys=False, default_flow_style=False, width=120)
        atomic_write_bytes(self.config_path, text.encode())

    def env(self, given: str | None = None) -> str:
        """The env id to use: ``given`` (``--env``), else the run's own, which must be a registered id."""
        stored = self.config().get("env") if given is None else None
        return run_folder.run_env(stored, self.path, given)

    def lock(self) -> contextlib.AbstractContextManager[run_folder.RunLock]:
        """``with run.lock():`` the folder is this process's (created if new); another holder stops it at once."""
        return run_folder.holding(self.path, run_folder.CONFIG)

    # ---------------------------------------------------------------------------------------- checkpoints

    def checkpoints(self) -> tuple[list[Path], str | None]:
        """The checkpoints a resume may go on from, newest first, and what is wrong with ``latest.json`` (or None)."""
        return resume.checkpoint_candidates(self.path)

    def latest_checkpoint(self) -> Path | None:
        return resume.latest_checkpoint(self.path)

    def latest_step(self) -> int | None:
        return resume.latest_step(self.path)

    def save_checkpoint(self, model: Any, evaluation: resume.Evaluation | None) -> Path:
        """A complete resumable checkpoint of ``model`` (and the evaluations' position), ``latest.json`` last."""
        return resume.save_checkpoint(model, self.path, evaluation)

    def newest_model(self) -> Path:
        """The final model, else the newest checkpoint's (FileNotFoundError when there is neither)."""
        if self.final_model.is_file():
            return self.final_model
        checkpoint = self.latest_checkpoint()
        if checkpoint is None:
            raise FileNotFoundError(f"{self.path} holds no {resume.FINAL_MODEL} and no checkpoint")
        return checkpoint / "model.zip"

    def resume_command(self) -> str:
        return run_folder.resume_command(self.path)

    def resume_hint(self) -> str:
        """```vmbrl3 train --resume RUN` continues from step N`` (or ``from the start``), for messages."""
        return resume.resume_hint(self.path)

    # ---------------------------------------------------------------------------------------- logs and leftovers

    def logger(self, csv_rows: int | None = None, tensorboard_log: str | Path | None = None) -> Logger:
        """stdout, ``progress.csv`` (with ``csv_rows``: its first rows kept, a checkpoint's position), tensorboard."""
        return resume.make_logger(self.path, csv_rows, tensorboard_log)

    def remove_temp_files(self) -> None:
        """Remove the temp files of atomic writes a killed run left."""
        resume.remove_temp_files(self.path)

    def clear_outputs(self) -> None:
        """Remove what a killed run left before its first complete checkpoint, before it starts over."""
        resume.clear_outputs(self.path)

    def disk_full(self, err: OSError) -> OSError | None:
        """For a plain disk-full error: one saying how the run goes on; else None."""
        return resume.disk_full(err, self.path)


__all__ = ["Run"]
