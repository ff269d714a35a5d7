"""``vmbrl3 train``: settings, the agent, evaluations and checkpoints of a run (:class:`~vmbrl3_sb3.app.run.Run`).

Checkpoints (:mod:`vmbrl3_sb3.app.resume`) are written atomically, ``latest.json`` last, so a run killed
at any moment resumes (``--resume``) from its newest complete one, exactly when it was taken at an episode
boundary; Ctrl-C or SIGTERM trains on to the next boundary, checkpoints there and stops (a second one stops
at once).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import platform
import shutil
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, EvalCallback
from stable_baselines3.common.logger import TensorBoardOutputFormat
from stable_baselines3.common.vec_env import VecEnv

from vmbrl3_sb3.app.envs import action_repeat_of, make_env, make_eval_env, make_vec_env
from vmbrl3_sb3.app.hyperparams import NOT_HYPERPARAMS, agent_arguments, agent_defaults, agent_inputs
from vmbrl3_sb3.app.resume import CheckpointEveryCallback, restore_newest, set_pending_logs
from vmbrl3_sb3.app.run import Run
from vmbrl3_sb3.app.run_folder import RUN_FORMAT, next_run_dir, run_name
from vmbrl3_sb3.app.train_config import TrainConfig
from vmbrl3_sb3.common.io import atomic_save_npz, atomic_write
from vmbrl3_sb3.common.stopping import StopRequest
from vmbrl3_sb3.common.validation import resolve_device
from wrappers.episodes import EnvError

# ------------------------------------------------------------------------------------------ config and callbacks


def _versions() -> dict[str, str]:
    import stable_baselines3

    from vmbrl3_sb3.common import __version__

    return {"vmbrl3_sb3": __version__, "stable_baselines3": stable_baselines3.__version__,
            "torch": torch.__version__, "gymnasium": gym.__version__, "numpy": np.__version__,
            "python": platform.python_version()}


def _new_config(settings: TrainConfig, agent: dict[str, Any], env: gym.Env, command: str | None) -> dict[str, Any]:
    from vmbrl3_sb3.common.zoo import resolve_pretrained, sha256_of

    pretrained = None
    if agent["pretrained"] is not None:
        try:
            path = resolve_pretrained(agent["pretrained"]).resolve()
        except FileNotFoundError as err:
            if "does not exist" not in str(err):
                raise
            raise FileNotFoundError(f"--pretrained: {err}; give an existing .safetensors file, a zoo name "
                                    "(vmbrl3 zoo list) or --pretrained none") from err
        pretrained = {"name": str(agent["pretrained"]), "path": str(path), "sha256": sha256_of(path)}
    full = {k: v for k, v in agent_defaults().items() if k not in NOT_HYPERPARAMS}
    full.update(agent)
    if pretrained is not None:
        full["pretrained"] = pretrained["path"]
    return {
        "format": RUN_FORMAT,
        "env": settings.env,
        "variant": full["variant"],
        "seed": settings.seed,
        "action_repeat": action_repeat_of(env),
        "observation_shape": list(env.observation_space.shape),
        "action_shape": list(env.action_space.shape),
        "command": command,
        "created": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "settings": settings.as_dict(),
        "pretrained": pretrained,
        "agent": full,
        "versions": _versions(),
        "resumed": [],
    }


class RunEvalCallback(EvalCallback):
    """SB3's ``EvalCallback`` writing ``evaluations.npz`` atomically, each evaluation's episodes seeded afresh.

    Evaluation ``k`` seeds eval env ``i`` (of ``n``) with ``seed + k * n + i``, so the episodes do not depend on
    what ran before (a resumed run evaluates as an uninterrupted one) and no two evaluations share a seed.
    At each new best mean return ("New best mean reward!") the model is saved to ``best_model.zip``, atomically
    (SB3's ``best_model_save_path`` writes in place).
    """

    def __init__(self, eval_env: VecEnv, run: Run, seed: int, **kwargs: Any) -> None:
        super().__init__(eval_env, log_path=str(run.path / ".evaluations"), warn=False, **kwargs)
        self.out, self.best, self.seed = run.evaluations, run.best_model, seed

    def _on_training_start(self) -> None:
        """Evaluate the untrained policy first, so that every curve starts at step 0 (a resumed run has it)."""
        super()._on_training_start()
        if self.eval_freq > 0 and self.num_timesteps == 0 and not self.evaluations_timesteps:
            self._on_step()  # n_calls is 0: due

    def _on_step(self) -> bool:
        due = self.eval_freq > 0 and self.n_calls % self.eval_freq == 0
        if due:
            self.eval_env.seed(self.seed + len(self.evaluations_timesteps) * self.eval_env.num_envs)
            Path(self.log_path).parent.mkdir(parents=True, exist_ok=True)
        best = self.best_mean_reward
        keep_going = super()._on_step()
        if due:
            self.write()
        if self.best_mean_reward > best:
            atomic_write(self.best, self.model.save)
        return keep_going

    def write(self) -> None:
        """``evaluations.npz`` with SB3's keys, atomically (SB3's own file in ``.evaluations/`` is removed)."""
        arrays = {"timesteps": np.asarray(self.evaluations_timesteps, dtype=np.int64),
                  "results": np.asarray(self.evaluations_results, dtype=np.float64),
                  "ep_lengths": np.asarray(self.evaluations_length, dtype=np.int64)}
        if self.evaluations_successes:
            arrays["successes"] = np.asarray(self.evaluations_successes, dtype=bool)
        atomic_save_npz(self.out, **arrays)
        shutil.rmtree(Path(self.log_path).parent, ignore_errors=True)

    def position(self) -> dict[str, Any]:
        """What a checkpoint keeps: the evaluations so far and the call counter."""
        return {"n_calls": self.n_calls, "timesteps": self.evaluations_timesteps,
                "results": self.evaluations_results, "ep_lengths": self.evaluations_length,
                "successes": self.evaluations_successes, "best_mean_reward": float(self.best_mean_reward),
                "last_mean_reward": float(self.last_mean_reward)}

    def restore(self, position: dict[str, Any]) -> None:
        """Continue from :meth:`position`, rewriting ``evaluations.npz`` to match it."""
        self.n_calls = int(position["n_calls"])
        self.evaluations_timesteps = list(position["timesteps"])
        self.evaluations_results = [list(r) for r in position["results"]]
        self.evaluations_length = [list(r) for r in position["ep_lengths"]]
        self.evaluations_successes = [list(r) for r in position["successes"]]
        self.best_mean_reward = float(position["best_mean_reward"])
        self.last_mean_reward = float(position["last_mean_reward"])
        if self.evaluations_timesteps:
            self.write()
        else:
            self.out.unlink(missing_ok=True)


class ImaginationCallback(BaseCallback):
    """After each evaluation: the imagination strip (:mod:`vmbrl3_sb3.agent.imagine`) as a tensorboard image and PNG."""

    def __init__(self, env_id: str, run: Run, seed: int, context: int = 5, horizon: int = 15,
                 env_kwargs: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.env_id, self.run, self.seed, self.env_kwargs = env_id, run, seed, env_kwargs
        self.context, self.horizon = context, horizon
        self.env: gym.Env | None = None

    def _on_step(self) -> bool:
        from vmbrl3_sb3.agent.imagine import imagination_strip
        from vmbrl3_sb3.common.images import write_png

        if self.env is None:
            self.env = make_env(self.env_id, env_kwargs=self.env_kwargs)
        try:
            image = imagination_strip(self.model, self.env, self.context, self.horizon, seed=self.seed)
        except ValueError as err:
            print(f"imagination strip skipped: {err}", file=sys.stderr)
            return True
        write_png(self.run.imagination, image)
        for fmt in self.logger.output_formats:
            if isinstance(fmt, TensorBoardOutputFormat):
                fmt.writer.add_image("eval/imagination", image, self.model.num_timesteps, dataformats="HWC")
                fmt.writer.flush()
        return True

    def close(self) -> None:
        if self.env is not None:
            self.env.close()


# ------------------------------------------------------------------------------------------ the run


@dataclasses.dataclass
class Planned:
    """The settings and agent arguments (the zoo merged with the flags) of a new run, computed once: they name
    the run folder (:func:`locate_run`) and, under its lock, build the agent (:func:`train`)."""

    settings: TrainConfig
    agent: dict[str, Any]


def locate_run(options: dict[str, Any], resume: str | bool | None) -> tuple[Run, Planned | None]:
    """The run these options (or ``resume``, a run folder) name, and what was planned from the options to name it
    (None for ``resume`` a folder); the run's config is checked when it exists.

    The folder is ``LOG_DIR/<env>_<variant>_s<seed>``, or ``LOG_DIR/<run_name>`` when the options name it. Without
    ``resume``, a run of flags whose run folder exists starts in the next numbered one (``..._2``).
    """
    if isinstance(resume, str):
        run = Run(Path(resume))
        run.config()
        return run, None
    settings = TrainConfig.from_options(options)
    planned = Planned(settings, agent_arguments(settings.env, settings))
    name = settings.run_name or run_name(settings.env, planned.agent.get("variant", "vmbrl3"), settings.seed)
    run = Run(Path(settings.log_dir) / name)
    if not run.exists():
        return run, planned
    if resume:
        run.config()
        return run, planned
    new = next_run_dir(settings.log_dir, name)
    print(f"{run.path} exists: this run goes to {new} (--resume continues {run.path})", file=sys.stderr)
    return Run(new), planned


def train(
    options: dict[str, Any], resume: str | bool | None = None, progress: bool | None = None, command: str | None = None
) -> Path:
    """Run ``vmbrl3 train``: ``options`` are the flags given (fields of :class:`TrainConfig`); returns the run folder.

    The run folder is locked while the run goes on (:class:`~vmbrl3_sb3.app.run_folder.RunLock`).

    :param resume: a run folder, or True to continue the run these options name (a new run if there is none).
    :param progress: show a progress bar (default: when stdout is a terminal).
    :param command: the command line, recorded in config.yml.
    """
    run, planned = locate_run(options, resume)
    if "device" in options:
        resolve_device(options["device"], "--device")
    with run.lock():
        try:
            return _train(run, options, planned, progress, command)
        except OSError as err:
            full = run.disk_full(err)
            if full is None:
                raise
            raise full from err


def _train(run: Run, options: dict[str, Any], planned: Planned | None, progress: bool | None,
           command: str | None) -> Path:
    """:func:`train` in ``run``, once it is locked (its config is read under the lock).

    :param planned: what :func:`locate_run` computed from the options; a resumed run's settings come from its
        ``config.yml``, and its agent arguments are merged anew only when it starts over from settings
        that merge differently (:func:`~vmbrl3_sb3.app.hyperparams.agent_inputs`).
    """
    config = run.config() if run.exists() else None
    candidates, problem = run.checkpoints() if config is not None else ([], None)
    if config is not None:
        run.remove_temp_files()
        settings = TrainConfig.resumed(config["settings"], options, run.path)
        settings.env = run.env(options.get("env"))
        settings.log_dir = str(run.path.parent)
        config["settings"] = settings.as_dict()
        if not candidates and run.final_model.is_file():
            raise ValueError(f"--resume {run.path}: the run has finished and kept no checkpoint (--checkpoint-freq 0), "
                             "so it cannot go on; start another run")
        if not candidates:
            print(f"{run.path} has no complete checkpoint yet: starting it over", file=sys.stderr)
            run.clear_outputs()
    else:
        settings = planned.settings if planned is not None else TrainConfig.from_options(options)
    agent: dict[str, Any] = {}  # a resumed run's agent comes from its checkpoint
    if not candidates:
        same = planned is not None and agent_inputs(planned.settings) == agent_inputs(settings)
        agent = planned.agent if same else agent_arguments(settings.env, settings)
    env_kwargs = settings.env_kwargs
    probe = make_env(settings.env, env_kwargs=env_kwargs)
    try:
        _check_spaces(settings.env, probe)
        if not candidates:
            created = config["created"] if config is not None else None
            config = _new_config(settings, agent, probe, command)
            config["created"] = created or config["created"]
    finally:
        probe.close()
    env = make_vec_env(settings.env, settings.n_envs, seed=settings.seed, env_kwargs=env_kwargs)
    eval_env = make_eval_env(settings.env, min(settings.n_eval_envs, settings.eval_episodes), env_kwargs)
    callbacks: list[BaseCallback] = []
    try:
        model, state = _model(run, env, settings, agent, config, candidates, problem)
        run.write_config(config)
        with _stop_request(run, settings) as stop:
            callbacks = _callbacks(run, eval_env, settings, state, stop)
            _learn(model, run, settings.steps, CallbackList(callbacks), resumed=state is not None,
                   progress=sys.stdout.isatty() if progress is None else progress)
        evaluation = next((c for c in callbacks if isinstance(c, RunEvalCallback)), None)
        atomic_write(run.final_model, model.save)
        if settings.checkpoint_freq > 0 and run.latest_step() != model.num_timesteps:
            run.save_checkpoint(model, evaluation)
        print(f"final model: {run.final_model} ({model.num_timesteps} steps)")
        model.logger.close()
        return run.path
    finally:
        for callback in callbacks:
            if isinstance(callback, RunEvalCallback) and isinstance(callback.callback, ImaginationCallback):
                callback.callback.close()
        env.close()
        eval_env.close()


def _check_spaces(env_id: str, env: gym.Env) -> None:
    """The agent's space checks, before any vectorised env is built, naming the env."""
    from vmbrl3_sb3.common.validation import check_env_spaces

    try:
        check_env_spaces(env.observation_space, env.action_space)
    except ValueError as err:
        raise ValueError(f"--env {env_id}: {err}") from err


def _model(run: Run, env: VecEnv, settings: TrainConfig, agent: dict[str, Any], config: dict[str, Any],
           candidates: list[Path], problem: str | None) -> tuple[Any, dict[str, Any] | None]:
    """A new agent (no ``candidates``), or the agent of the newest readable checkpoint of ``candidates`` (newest
    first) with its replay buffer, RNG states and logger position; ``problem`` says what is wrong with latest.json.

    A checkpoint that cannot be read is never deleted (:func:`~vmbrl3_sb3.app.resume.restore_newest`).
    """
    from vmbrl3_sb3.agent.vmbrl3 import VMBRL3

    seed = settings.seed
    if not candidates:
        kwargs = {**agent, "pretrained": config["pretrained"]["path"] if config["pretrained"] else None}
        model = VMBRL3(env, seed=seed, device=settings.device, **kwargs)  # agent: the zoo merged with the flags
        model.set_logger(run.logger(tensorboard_log=settings.tensorboard_log))
        return model, None
    model, state = restore_newest(candidates, problem, lambda c: VMBRL3.load(c / "model.zip", env=env,
                                                                          device=settings.device), seed)
    model.set_logger(run.logger(state["logger"]["csv_rows"], settings.tensorboard_log))
    if "pending" in state["logger"]:
        set_pending_logs(model.logger, state["logger"]["pending"])
    now = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    config["resumed"].append({"from": model.num_timesteps, "at": now})
    return model, state


def _callbacks(run: Run, eval_env: VecEnv, settings: TrainConfig, state: dict[str, Any] | None,
               stop: StopRequest | None) -> list[BaseCallback]:
    """Evaluations (with the imagination strip after each) and checkpoints, continuing from ``state``; a requested
    ``stop`` checkpoints at the next episode boundary and stops."""
    callbacks: list[BaseCallback] = []
    evaluation = None
    if settings.eval_freq > 0:
        seed = settings.seed
        evaluation = RunEvalCallback(
            eval_env, run, seed + 10_000,
            callback_after_eval=ImaginationCallback(settings.env, run, seed, env_kwargs=settings.env_kwargs),
            n_eval_episodes=settings.eval_episodes,
            eval_freq=max(1, settings.eval_freq // settings.n_envs), deterministic=True, verbose=1,
        )
        if state is not None and state["evaluation"] is not None:
            evaluation.restore(state["evaluation"])
        callbacks.append(evaluation)
    if settings.checkpoint_freq > 0:
        callbacks.append(CheckpointEveryCallback(run.path, settings.checkpoint_freq, evaluation, stop))
    return callbacks


def _stop_request(run: Run, settings: TrainConfig) -> contextlib.AbstractContextManager[StopRequest | None]:
    """A :class:`StopRequest` for the run when it checkpoints (else signals stop it at once, as by default)."""
    if settings.checkpoint_freq <= 0:
        return contextlib.nullcontext(None)

    def notice(name: str) -> str:
        step = run.latest_step()
        now = f"from step {step}" if step is not None else "from the start"
        return (f"vmbrl3 train: {name}: training on to the end of the current episode to write a checkpoint there, "
                f"then stopping; {name} again stops at once (`--resume` then goes on {now})")

    return StopRequest(notice)


def _learn(model: Any, run: Run, steps: int, callback: BaseCallback, resumed: bool, progress: bool) -> None:
    """``learn`` up to ``steps`` in all; on Ctrl-C / SIGTERM say where ``--resume`` would go on from."""
    remaining = steps - int(model.num_timesteps)
    if remaining <= 0:
        print(f"{run.path} has already run {model.num_timesteps} of {steps} steps; raise --steps to train on",
              file=sys.stderr)
        return
    try:
        model.learn(remaining, callback=callback, reset_num_timesteps=not resumed, progress_bar=progress)
    except KeyboardInterrupt:
        print(f"\ninterrupted; {run.resume_hint()}", file=sys.stderr)
        raise
    except (EnvError, EOFError, BrokenPipeError, ConnectionResetError) as err:
        what = str(err) if isinstance(err, EnvError) else "an env worker process died (its error is above); fix the env"
        raise EnvError(f"{what.removesuffix('; fix the env')} (agent step {model.num_timesteps}); fix the env, then "
                       f"{run.resume_hint()}") from err


__all__ = ["ImaginationCallback", "Planned", "RunEvalCallback", "locate_run", "train"]
