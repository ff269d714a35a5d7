"""``vmbrl3 eval``: returns, success rates and episode lengths of a trained agent, and a video of it.

Episode ``k`` is reset with ``seed + k``, so an evaluation is reproducible; the agent acts with its policy's
mode unless asked to sample (``--stochastic``), as SB3's ``evaluate_policy`` and rl-zoo's ``enjoy``. Several envs
(``--n-envs``, default 5 without a video) step together, the policy acting for all of them in one batch: each
takes the next episode when its own ends and resets it with that episode's seed, so episode ``k`` is the same
episode with any number of envs (deterministic actions agree up to the float rounding of a larger batch). Meta-world
counts an episode a success when ``info["success"]`` was true at any step. The video (H.264 mp4,
:mod:`vmbrl3_sb3.app.video`) shows the episodes one after another at a watchable size: the env's ``render()``
with ``render_mode="rgb_array"`` (256x256 for the DMC and Meta-world envs), or the observation scaled up
(nearest neighbour) for envs that do not render.
"""

from __future__ import annotations

import contextlib
import json
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from vmbrl3_sb3.app.envs import make_env
from vmbrl3_sb3.app.run import Run
from vmbrl3_sb3.app.train_config import TrainConfig
from vmbrl3_sb3.app.video import VideoRecorder
from vmbrl3_sb3.common.io import atomic_write_bytes, check_writable
from vmbrl3_sb3.common.validation import resolve_device
from wrappers.episodes import EnvErrors

VIDEO_SIZE = 256
#: Envs of ``vmbrl3 eval`` without a video (``vmbrl3 train --n-eval-envs``'s default); a video plays from one.
N_ENVS = TrainConfig.n_eval_envs
#: Loads of a run folder's newest model before giving up, when a training run prunes each one first.
LOAD_TRIES = 5


def resolve_model(path: str | Path) -> Path:
    """A model zip from a path: the file itself (``.zip`` optional), or a run folder's final or newest model."""
    path = Path(path)
    if path.is_dir():
        return Run(path).newest_model()
    if not path.is_file() and path.suffix != ".zip" and path.with_name(path.name + ".zip").is_file():
        path = path.with_name(path.name + ".zip")
    if not path.is_file():
        raise FileNotFoundError(f"no model at {path}")
    return path


def _channel_first(shape: tuple[int, ...]) -> tuple[int, ...]:
    return shape if len(shape) == 3 and shape[0] == 3 else (shape[-1], *shape[:-1])


def check_fits(model: Any, env: gym.Env, model_path: Path, env_id: str) -> None:
    """A ValueError unless ``env``'s observations and actions have the shapes ``model`` was trained on."""
    trained, given = tuple(model.observation_space.shape), _channel_first(tuple(env.observation_space.shape))
    if trained != given:
        raise ValueError(f"{model_path} was trained on {trained[1]}x{trained[2]} observations, but {env_id} gives "
                         f"{given[1]}x{given[2]}; use the env (and frame size) it was trained on")
    if tuple(model.action_space.shape) != tuple(env.action_space.shape):
        raise ValueError(f"{model_path} acts with {model.action_space.shape} actions, but {env_id} takes "
                         f"{env.action_space.shape}")


def load_for_envs(model_path: str | Path, env_id: str | None = None, device: str = "auto",
                  render_mode: str | None = None, env_kwargs: dict[str, Any] | None = None, n_envs: int = 1,
                  ) -> tuple[Any, list[gym.Env], str]:
    """The model, ``n_envs`` fitting envs and the env id.

    ``env_id`` defaults to the one in the run's config.yml, which must then be a registered id
    (:meth:`~vmbrl3_sb3.app.run.Run.env`); ``env_kwargs`` to the run's ``--env-kwargs`` whenever the env is the
    run's own.
    """
    from vmbrl3_sb3.agent.vmbrl3 import VMBRL3

    resolve_device(device, "--device")
    path = resolve_model(model_path)
    run = Run.of_model(path)
    config = run.config() if run is not None else None
    if env_id is None:
        if run is None:
            raise ValueError(f"pass --env: {path} has no run config.yml beside it to take the env id from")
        env_id = run.env()
    if env_kwargs is None and config is not None and config.get("env") == env_id:
        env_kwargs = config["settings"].get("env_kwargs") or {}
    envs: list[gym.Env] = []
    try:
        envs.append(EnvErrors(make_env(env_id, render_mode=render_mode, env_kwargs=env_kwargs), env_id))
        for _ in range(LOAD_TRIES - 1):
            try:
                model = VMBRL3.load(path, device=device)
                break
            except FileNotFoundError:  # a run folder whose training pruned this checkpoint meanwhile: its newest
                newer = resolve_model(model_path) if Path(model_path).is_dir() else path
                if newer == path:
                    raise
                path = newer
        else:
            model = VMBRL3.load(path, device=device)
        check_fits(model, envs[0], path, env_id)
        envs += [EnvErrors(make_env(env_id, render_mode=render_mode, env_kwargs=env_kwargs), env_id)
                 for _ in range(n_envs - 1)]
    except BaseException:
        for env in envs:
            env.close()
        raise
    return model, envs, env_id


def load_for_env(model_path: str | Path, env_id: str | None = None, device: str = "auto",
                 render_mode: str | None = None, env_kwargs: dict[str, Any] | None = None,
                 ) -> tuple[Any, gym.Env, str]:
    """The model, a fitting env and the env id (:func:`load_for_envs` with one env)."""
    model, (env,), env_id = load_for_envs(model_path, env_id, device, render_mode, env_kwargs)
    return model, env, env_id


def video_frame(env: gym.Env, obs: np.ndarray, size: int = VIDEO_SIZE) -> np.ndarray:
    """What the video shows now: ``env.render()`` when it renders RGB arrays, else ``obs`` scaled up to ``size``."""
    if getattr(env, "render_mode", None) == "rgb_array":
        frame = env.render()
        if frame is not None:
            return np.asarray(frame, dtype=np.uint8)
    frame = np.asarray(obs, dtype=np.uint8)
    if frame.shape[0] == 3 and frame.shape[-1] != 3:
        frame = frame.transpose(1, 2, 0)
    scale = max(1, math.ceil(size / frame.shape[0]))
    return np.repeat(np.repeat(frame, scale, axis=0), scale, axis=1)


def evaluate(model: Any, env: gym.Env | Sequence[gym.Env], episodes: int = 10, deterministic: bool = True,
             seed: int = 0, recorder: VideoRecorder | None = None, progress: bool = False,
             on_step: Callable[[int, gym.Env, dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Run ``episodes`` episodes; returns, lengths and (where the env reports ``success``) successes, by episode.

    :param env: an env, or several that step together (the policy acts for all in one batch); each takes the next
        episode ``k`` when its own ends and resets it with ``seed + k``.
    :param deterministic: act with the policy's mode (the default, as SB3's ``evaluate_policy``), else sample.
    :param recorder: a video that gets every frame (the reset frame, then one per step); one env only.
    :param progress: print a line per finished episode to stderr (return, length, video frames so far).
    :param on_step: called after every step with the episode's index, the env that took it and the step's
        ``info``, before a finished episode's env resets: a diagnostic reads the env's state there (the torso's
        pitch, say, or Meta-world's distance of the object to its goal).
    """
    envs = [env] if isinstance(env, gym.Env) else list(env)
    if episodes < 1:
        raise ValueError(f"--episodes must be positive, got {episodes}")
    if not envs:
        raise ValueError("evaluate needs at least one env")
    if recorder is not None and len(envs) > 1:
        raise ValueError(f"a video shows the episodes one after another: evaluate with one env, not {len(envs)} "
                         "(--n-envs 1)")
    torch.manual_seed(seed)
    returns, lengths, successes = [0.0] * episodes, [0] * episodes, [False] * episodes
    reports_success, finished = False, 0
    episode_of: list[int | None] = [None] * len(envs)  # the episode each env plays, None when none is left
    obs: list[np.ndarray | None] = [None] * len(envs)
    state: tuple[np.ndarray, ...] | None = None
    for i, k in enumerate(range(min(episodes, len(envs)))):
        obs[i], _ = envs[i].reset(seed=seed + k)
        episode_of[i] = k
        if recorder is not None:
            recorder.add(video_frame(envs[i], obs[i]))
    next_episode = min(episodes, len(envs))
    while finished < episodes:
        active = [i for i, k in enumerate(episode_of) if k is not None]
        starts = np.array([lengths[episode_of[i]] == 0 for i in active])
        own = None if state is None else tuple(part[active] for part in state)
        actions, own = model.predict(np.stack([obs[i] for i in active]), own, starts, deterministic=deterministic)
        if state is None:  # the first step: every env plays
            state = own
        else:
            for part, new in zip(state, own, strict=True):
                part[active] = new
        for i, action in zip(active, actions, strict=True):
            k = episode_of[i]
            obs[i], reward, terminated, truncated, info = envs[i].step(action)
            returns[k] += float(reward)
            lengths[k] += 1
            if "success" in info:
                reports_success, successes[k] = True, successes[k] or bool(info["success"])
            if recorder is not None:
                recorder.add(video_frame(envs[i], obs[i]))
            if on_step is not None:
                on_step(k, envs[i], info)
            if not (terminated or truncated):
                continue
            finished += 1
            if progress:
                video = f", video {recorder.frames} frames" if recorder is not None else ""
                print(f"episode {k + 1}/{episodes}: return {returns[k]:.2f}, length {lengths[k]}{video}",
                      file=sys.stderr, flush=True)
            episode_of[i] = None
            if next_episode < episodes:
                obs[i], _ = envs[i].reset(seed=seed + next_episode)
                episode_of[i], next_episode = next_episode, next_episode + 1
                if recorder is not None:
                    recorder.add(video_frame(envs[i], obs[i]))
    return {
        "episodes": episodes,
        "deterministic": deterministic,
        "seed": seed,
        "n_envs": min(episodes, len(envs)),
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "returns": returns,
        "mean_length": float(np.mean(lengths)),
        "lengths": lengths,
        "success_rate": float(np.mean(successes)) if reports_success else None,
        "successes": successes if reports_success else None,
    }


def run_eval(model_path: str | Path, env_id: str | None = None, episodes: int = 10, deterministic: bool = True,
             video: str | Path | None = None, json_path: str | Path | None = None, seed: int = 0,
             device: str = "auto", env_kwargs: dict[str, Any] | None = None,
             n_envs: int | None = None) -> dict[str, Any]:
    """``vmbrl3 eval``: evaluate (deterministic by default) with ``n_envs`` envs stepped together (default
    :data:`N_ENVS`, one with a video), print a line per episode and a summary, and write the video (H.264 mp4) and
    the JSON if asked."""
    if episodes < 1:
        raise ValueError(f"--episodes must be positive, got {episodes}")
    if n_envs is None:
        n_envs = 1 if video is not None else N_ENVS
    if n_envs < 1:
        raise ValueError(f"--n-envs must be positive, got {n_envs}")
    if video is not None and n_envs > 1:
        raise ValueError(f"--video shows the episodes one after another: use --n-envs 1 with it (got {n_envs})")
    for path, flag in ((json_path, "--json"), (video, "--video")):
        if path is not None:
            check_writable(path, flag)  # before the episodes, not after them
    render_mode = "rgb_array" if video is not None else None
    model, envs, env_id = load_for_envs(model_path, env_id, device=device, render_mode=render_mode,
                                        env_kwargs=env_kwargs, n_envs=min(n_envs, episodes))
    try:
        fps = float(envs[0].metadata.get("render_fps") or 30)
        with VideoRecorder(video, fps) if video is not None else contextlib.nullcontext() as recorder:
            result = evaluate(model, envs, episodes, deterministic, seed, recorder, progress=True)
    finally:
        for env in envs:
            env.close()
    result = {"env": env_id, "model": str(resolve_model(model_path)), **result,
              "video": str(video) if video is not None else None}
    line = (f"{env_id}: return {result['mean_return']:.2f} +- {result['std_return']:.2f} over {episodes} episode(s), "
            f"length {result['mean_length']:.0f}")
    if result["success_rate"] is not None:
        line += f", success rate {100 * result['success_rate']:.0f}%"
    print(line)
    if video is not None:
        print(f"video: {video} ({recorder.frames} frames, H.264)")
    if json_path is not None:
        atomic_write_bytes(json_path, (json.dumps(result, indent=2) + "\n").encode())
        print(f"results: {json_path}")
    return result


__all__ = ["N_ENVS", "VideoRecorder", "check_fits", "evaluate", "load_for_env", "load_for_envs", "resolve_model",
           "run_eval", "video_frame"]
