"""The ``vmbrl3 train`` run: run folder, config, logs, evaluations, resumable checkpoints.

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
    .vmbrl3.lock          the run's lock, held by the ``vmbrl3 train`` writing it (its pid inside)

Checkpoints (:mod:`vmbrl3_sb3.app.resume`) are written atomically, ``latest.json`` last, so a run killed
at any moment resumes (``--resume``) from its newest complete one, exactly when it was taken at an episode
boundary; Ctrl-C or SIGTERM trains on to the next boundary, checkpoints there and stops (a second one stops
at once).
"""

from __future__ import annotations

import contextlib
import datetime
import functools
import inspect
import platform
import shutil
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
import yaml
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, EvalCallback
from stable_baselines3.common.logger import TensorBoardOutputFormat
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecTransposeImage

from vmbrl3_sb3.app.envs import action_repeat_of, make_env, make_vec_env, monitored_env
from vmbrl3_sb3.app.hyperparams import (
    NOT_HYPERPARAMS,
    agent_arguments,
    agent_parameters,
    yaml_safe,
)
from vmbrl3_sb3.app.resume import (
    BEST_MODEL,
    FINAL_MODEL,
    CheckpointEveryCallback,
    checkpoint_candidates,
    clear_outputs,
    disk_full,
    latest_step,
    make_logger,
    remove_temp_files,
    restore_newest,
    resume_hint,
    save_checkpoint,
    set_pending_logs,
)
from vmbrl3_sb3.app.run_folder import CONFIG, RUN_FORMAT, holding, next_run_dir, read_config, run_env, run_name
from vmbrl3_sb3.common.io import atomic_save_npz, atomic_write, atomic_write_bytes
from vmbrl3_sb3.common.stopping import StopRequest
from vmbrl3_sb3.common.validation import resolve_device
from wrappers.episodes import EnvError

#: ``vmbrl3 train`` settings and their defaults (``hyperparams`` are the ``-p key=value`` overrides).
DEFAULTS: dict[str, Any] = {
    "env": None,
    "env_kwargs": {},
    "pretrained": None,
    "variant": None,
    "size": None,
    "encoder": None,
    "steps": 250_000,
    "seed": 0,
    "n_envs": 1,
    "log_dir": "runs",
    "eval_freq": 10_000,
    "eval_episodes": 5,
    "checkpoint_freq": 25_000,
    "device": "auto",
    "tensorboard_log": None,
    "hyperparams": {},
}
#: Settings a resumed run may change (``log_dir``: the run folder may have moved); the others must match config.yml.
RESUMABLE_CHANGES = ("steps", "device", "log_dir", "tensorboard_log")



# ------------------------------------------------------------------------------------------ run folder


def _write_config(run_dir: Path, config: dict[str, Any]) -> None:
    text = yaml.safe_dump(yaml_safe(config), sort_keys=False, default_flow_style=False, width=120)
    atomic_write_bytes(run_dir / CONFIG, text.encode())


def _versions() -> dict[str, str]:
    import stable_baselines3

    from vmbrl3_sb3.common import __version__

    return {"vmbrl3_sb3": __version__, "stable_baselines3": stable_baselines3.__version__,
            "torch": torch.__version__, "gymnasium": gym.__version__, "numpy": np.__version__,
            "python": platform.python_version()}  # fmt: skip


def _new_config(settings: dict[str, Any], agent: dict[str, Any], env: gym.Env, command: str | None) -> dict[str, Any]:
    from vmbrl3_sb3.common.zoo import resolve_pretrained, sha256_of

    pretrained = None
    if agent["pretrained"] is not None:
        try:
            path = resolve_pretrained(agent["pretrained"]).resolve()
        except FileNotFoundError as err:
            if "does not exist" not in str(err):
                raise
            raise FileNotFoundError(f"--pretrained: {err}; give an existing .safetensors file, a zoo name "
                                    "(vmbrl3 zoo list) or --pretrained none") from err  # fmt: skip
        pretrained = {"name": str(agent["pretrained"]), "path": str(path), "sha256": sha256_of(path)}
    full = {k: p.default for k, p in agent_parameters().items()
            if k not in NOT_HYPERPARAMS and p.default is not inspect.Parameter.empty}  # fmt: skip
    full.update(agent)
    if pretrained is not None:
        full["pretrained"] = pretrained["path"]
    return {
        "format": RUN_FORMAT,
        "env": settings["env"],
        "variant": full["variant"],
        "seed": settings["seed"],
        "action_repeat": action_repeat_of(env),
        "observation_shape": list(env.observation_space.shape),
        "action_shape": list(env.action_space.shape),
        "command": command,
        "created": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "settings": settings,
        "pretrained": pretrained,
        "agent": full,
        "versions": _versions(),
        "resumed": [],
    }


class RunEvalCallback(EvalCallback):
    """SB3's ``EvalCallback`` writing ``evaluations.npz`` atomically, each evaluation's episodes seeded afresh.

    Evaluation ``k`` resets the eval env with ``seed + k``, so the episodes do not depend on what ran before
    (a resumed run evaluates as an uninterrupted one). At each new best mean return ("New best mean reward!")
    the model is saved to ``best_model.zip``, atomically (SB3's ``best_model_save_path`` writes in place).
    """

    def __init__(self, eval_env: VecEnv, run_dir: Path, seed: int, **kwargs: Any) -> None:
        super().__init__(eval_env, log_path=str(run_dir / ".evaluations"), warn=False, **kwargs)
        self.out, self.best, self.seed = run_dir / "evaluations.npz", run_dir / BEST_MODEL, seed

    def _on_training_start(self) -> None:
        """Evaluate the untrained policy first, so that every curve starts at step 0 (a resumed run has it)."""
        super()._on_training_start()
        if self.eval_freq > 0 and self.num_timesteps == 0 and not self.evaluations_timesteps:
            self._on_step()  # n_calls is 0: due

    def _on_step(self) -> bool:
        due = self.eval_freq > 0 and self.n_calls % self.eval_freq == 0
        if due:
            self.eval_env.seed(self.seed + len(self.evaluations_timesteps))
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
                  "ep_lengths": np.asarray(self.evaluations_length, dtype=np.int64)}  # fmt: skip
        if self.evaluations_successes:
            arrays["successes"] = np.asarray(self.evaluations_successes, dtype=bool)
        atomic_save_npz(self.out, **arrays)
        shutil.rmtree(Path(self.log_path).parent, ignore_errors=True)

    def position(self) -> dict[str, Any]:
        """What a checkpoint keeps: the evaluations so far and the call counter."""
        return {"n_calls": self.n_calls, "timesteps": self.evaluations_timesteps,
                "results": self.evaluations_results, "ep_lengths": self.evaluations_length,
                "successes": self.evaluations_successes, "best_mean_reward": float(self.best_mean_reward),
                "last_mean_reward": float(self.last_mean_reward)}  # fmt: skip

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

    def __init__(self, env_id: str, run_dir: Path, seed: int, context: int = 5, horizon: int = 15,
                 env_kwargs: dict[str, Any] | None = None) -> None:  # fmt: skip
        super().__init__()
        self.env_id, self.run_dir, self.seed, self.env_kwargs = env_id, run_dir, seed, env_kwargs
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
        write_png(self.run_dir / "imagination.png", image)
        for fmt in self.logger.output_formats:
            if isinstance(fmt, TensorBoardOutputFormat):
                fmt.writer.add_image("eval/imagination", image, self.model.num_timesteps, dataformats="HWC")
                fmt.writer.flush()
        return True

    def close(self) -> None:
        if self.env is not None:
            self.env.close()


# ------------------------------------------------------------------------------------------ the run


def _settings(options: dict[str, Any]) -> dict[str, Any]:
    settings = {**DEFAULTS, **options}
    if not settings["env"]:
        raise ValueError("vmbrl3 train needs --env ID (or --resume RUN_DIR)")
    for key in ("steps", "eval_episodes"):
        if int(settings[key]) < 1:
            flag = f"--{key.replace('_', '-')}"
            raise ValueError(f"{flag} must be a positive number, got {settings[key]}; pass e.g. {flag} 100000"
                             if key == "steps" else f"{flag} must be positive, got {settings[key]}; pass e.g. {flag} 5")
    for key in ("eval_freq", "checkpoint_freq"):
        if int(settings[key]) < 0:
            raise ValueError(f"--{key.replace('_', '-')} must be 0 (off) or positive, got {settings[key]}")
    return settings


def _check_same(options: dict[str, Any], config: dict[str, Any], run_dir: Path) -> dict[str, Any]:
    """The run's settings with the allowed changes of ``options``; a ValueError for any other difference."""
    stored = {**DEFAULTS, **config["settings"]}  # settings added since the run started take their defaults
    for key, value in options.items():
        if key not in RESUMABLE_CHANGES and key in stored and stored[key] != value:
            flag = "-p" if key == "hyperparams" else f"--{key.replace('_', '-')}"
            raise ValueError(f"--resume {run_dir}: the run was started with {flag} {stored[key]!r}, not {value!r}; "
                             "drop the flag or start another run")  # fmt: skip
    stored.update({k: options[k] for k in RESUMABLE_CHANGES if k in options})
    return stored


def locate_run(options: dict[str, Any], resume: str | bool | None) -> tuple[Path, dict[str, Any] | None]:
    """The run folder and its existing config (None for a new run).

    Without ``resume``, a run of flags whose run folder exists starts in the next numbered one (``..._2``).
    """
    if isinstance(resume, str):
        run_dir = Path(resume)
        return run_dir, read_config(run_dir)
    settings = _settings(options)
    variant = agent_arguments(settings["env"], settings).get("variant", "vmbrl3")
    name = run_name(settings["env"], variant, settings["seed"])
    run_dir = Path(settings["log_dir"]) / name
    if not (run_dir / CONFIG).is_file():
        return run_dir, None
    if resume:
        return run_dir, read_config(run_dir)
    new = next_run_dir(settings["log_dir"], name)
    print(f"{run_dir} exists: this run goes to {new} (--resume continues {run_dir})", file=sys.stderr)
    return new, None


def train(
    options: dict[str, Any], resume: str | bool | None = None, progress: bool | None = None, command: str | None = None
) -> Path:
    """Run ``vmbrl3 train``: ``options`` are the flags given (keys of :data:`DEFAULTS`); returns the run folder.

    The run folder is locked while the run goes on (:class:`~vmbrl3_sb3.app.run_folder.RunLock`).

    :param resume: a run folder, or True to continue the run these options name (a new run if there is none).
    :param progress: show a progress bar (default: when stdout is a terminal).
    :param command: the command line, recorded in config.yml.
    """
    run_dir, _ = locate_run(options, resume)
    if "device" in options:
        resolve_device(options["device"], "--device")
    with holding(run_dir, CONFIG):
        try:
            return _train(run_dir, options, progress, command)
        except OSError as err:
            full = disk_full(err, run_dir)
            if full is None:
                raise
            raise full from err


def _train(run_dir: Path, options: dict[str, Any], progress: bool | None, command: str | None) -> Path:
    """:func:`train` in ``run_dir``, once it is locked (its config is read under the lock)."""
    config = read_config(run_dir) if (run_dir / CONFIG).is_file() else None
    candidates, problem = checkpoint_candidates(run_dir) if config is not None else ([], None)
    if config is not None:
        remove_temp_files(run_dir)
        settings = _check_same(options, config, run_dir)
        settings["env"] = run_env(settings.get("env"), run_dir, options.get("env"))
        settings["log_dir"] = str(run_dir.parent)
        config["settings"] = settings
        if not candidates and (run_dir / FINAL_MODEL).is_file():
            raise ValueError(f"--resume {run_dir}: the run has finished and kept no checkpoint (--checkpoint-freq 0), "
                             "so it cannot go on; start another run")  # fmt: skip
        if not candidates:
            print(f"{run_dir} has no complete checkpoint yet: starting it over", file=sys.stderr)
            clear_outputs(run_dir)
    else:
        settings = _settings(options)
    agent = agent_arguments(settings["env"], settings)
    env_kwargs = settings["env_kwargs"]
    probe = make_env(settings["env"], env_kwargs=env_kwargs)
    try:
        _check_spaces(settings["env"], probe)
        if not candidates:
            created = config["created"] if config is not None else None
            config = _new_config(settings, agent, probe, command)
            config["created"] = created or config["created"]
    finally:
        probe.close()
    env = make_vec_env(settings["env"], int(settings["n_envs"]), seed=int(settings["seed"]), env_kwargs=env_kwargs)
    eval_env = VecTransposeImage(DummyVecEnv([functools.partial(monitored_env, settings["env"],
                                                                env_kwargs=env_kwargs)]))  # fmt: skip
    callbacks: list[BaseCallback] = []
    try:
        model, state = _model(run_dir, env, settings, agent, config, candidates, problem)
        _write_config(run_dir, config)
        with _stop_request(run_dir, settings) as stop:
            callbacks = _callbacks(run_dir, eval_env, settings, state, stop)
            _learn(model, run_dir, int(settings["steps"]), CallbackList(callbacks), resumed=state is not None,
                   progress=sys.stdout.isatty() if progress is None else progress)  # fmt: skip
        evaluation = next((c for c in callbacks if isinstance(c, RunEvalCallback)), None)
        atomic_write(run_dir / FINAL_MODEL, model.save)
        if settings["checkpoint_freq"] > 0 and latest_step(run_dir) != model.num_timesteps:
            save_checkpoint(model, run_dir, evaluation)
        print(f"final model: {run_dir / FINAL_MODEL} ({model.num_timesteps} steps)")
        model.logger.close()
        return run_dir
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


def _model(run_dir: Path, env: VecEnv, settings: dict[str, Any], agent: dict[str, Any], config: dict[str, Any],
           candidates: list[Path], problem: str | None) -> tuple[Any, dict[str, Any] | None]:  # fmt: skip
    """A new agent (no ``candidates``), or the agent of the newest readable checkpoint of ``candidates`` (newest
    first) with its replay buffer, RNG states and logger position; ``problem`` says what is wrong with latest.json.

    A checkpoint that cannot be read is never deleted (:func:`~vmbrl3_sb3.app.resume.restore_newest`).
    """
    from vmbrl3_sb3.agent.vmbrl3 import VMBRL3

    seed = int(settings["seed"])
    if not candidates:
        kwargs = {**agent, "pretrained": config["pretrained"]["path"] if config["pretrained"] else None}
        model = VMBRL3(env, seed=seed, device=settings["device"], **kwargs)  # agent: the zoo merged with the flags
        model.set_logger(make_logger(run_dir, tensorboard_log=settings["tensorboard_log"]))
        return model, None
    model, state = restore_newest(candidates, problem, lambda c: VMBRL3.load(c / "model.zip", env=env,
                                                                          device=settings["device"]), seed)  # fmt: skip
    model.set_logger(make_logger(run_dir, state["logger"]["csv_rows"], settings["tensorboard_log"]))
    if "pending" in state["logger"]:
        set_pending_logs(model.logger, state["logger"]["pending"])
    now = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    config["resumed"].append({"from": model.num_timesteps, "at": now})
    return model, state


def _callbacks(run_dir: Path, eval_env: VecEnv, settings: dict[str, Any], state: dict[str, Any] | None,
               stop: StopRequest | None) -> list[BaseCallback]:  # fmt: skip
    """Evaluations (with the imagination strip after each) and checkpoints, continuing from ``state``; a requested
    ``stop`` checkpoints at the next episode boundary and stops."""
    callbacks: list[BaseCallback] = []
    evaluation = None
    if settings["eval_freq"] > 0:
        seed = int(settings["seed"])
        evaluation = RunEvalCallback(
            eval_env, run_dir, seed + 10_000,
            callback_after_eval=ImaginationCallback(settings["env"], run_dir, seed, env_kwargs=settings["env_kwargs"]),
            n_eval_episodes=int(settings["eval_episodes"]),
            eval_freq=max(1, int(settings["eval_freq"]) // int(settings["n_envs"])), deterministic=True, verbose=1,
        )  # fmt: skip
        if state is not None and state["evaluation"] is not None:
            evaluation.restore(state["evaluation"])
        callbacks.append(evaluation)
    if settings["checkpoint_freq"] > 0:
        callbacks.append(CheckpointEveryCallback(run_dir, int(settings["checkpoint_freq"]), evaluation, stop))
    return callbacks


def _stop_request(run_dir: Path, settings: dict[str, Any]) -> contextlib.AbstractContextManager[StopRequest | None]:
    """A :class:`StopRequest` for the run when it checkpoints (else signals stop it at once, as by default)."""
    if int(settings["checkpoint_freq"]) <= 0:
        return contextlib.nullcontext(None)

    def notice(name: str) -> str:
        step = latest_step(run_dir)
        now = f"from step {step}" if step is not None else "from the start"
        return (f"vmbrl3 train: {name}: training on to the end of the current episode to write a checkpoint there, "
                f"then stopping; {name} again stops at once (`--resume` then goes on {now})")  # fmt: skip

    return StopRequest(notice)


def _learn(model: Any, run_dir: Path, steps: int, callback: BaseCallback, resumed: bool, progress: bool) -> None:
    """``learn`` up to ``steps`` in all; on Ctrl-C / SIGTERM say where ``--resume`` would go on from."""
    remaining = steps - int(model.num_timesteps)
    if remaining <= 0:
        print(f"{run_dir} has already run {model.num_timesteps} of {steps} steps; raise --steps to train on",
              file=sys.stderr)  # fmt: skip
        return
    try:
        model.learn(remaining, callback=callback, reset_num_timesteps=not resumed, progress_bar=progress)
    except KeyboardInterrupt:
        print(f"\ninterrupted; {resume_hint(run_dir)}", file=sys.stderr)
        raise
    except (EnvError, EOFError, BrokenPipeError, ConnectionResetError) as err:
        what = str(err) if isinstance(err, EnvError) else "an env worker process died (its error is above); fix the env"
        raise EnvError(f"{what.removesuffix('; fix the env')} (agent step {model.num_timesteps}); fix the env, then "
                       f"{resume_hint(run_dir)}") from err


__all__ = ["DEFAULTS", "ImaginationCallback", "RunEvalCallback", "locate_run", "train"]
