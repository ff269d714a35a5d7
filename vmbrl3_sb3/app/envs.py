"""Environments for training and evaluation: ids or import paths -> gym envs and seeded VecEnvs.

``make_env`` accepts a registered id (``DMC-cheetah-run``, ``MW-drawer-open``) or any ``gym.Env`` class or
factory by import path (``package.module:EnvClass``); ``make_vec_env`` wraps K of them (``SubprocVecEnv``
when K > 1) with Monitor, success tracking and per-episode seeding (the wrappers of :mod:`wrappers.episodes`:
a resumed run resets its envs as an uninterrupted one would).
"""

from __future__ import annotations

import functools
import importlib
import inspect
import os
import signal
import sys
from collections.abc import Callable
from typing import Any

import gymnasium as gym
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecTransposeImage

from vmbrl3_sb3.common.stopping import STOP_SIGNALS
from wrappers.episodes import AnySuccess, EnvErrors, SeededEpisodes


def _import_env(spec: str) -> Callable[..., gym.Env]:
    """``module:attr`` -> a ``gym.Env`` class or factory; the current folder is importable (as ``python -m``)."""
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        raise ValueError(f"env import path {spec!r} must look like 'package.module:EnvClass'")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        if os.getcwd() in sys.path or "" in sys.path:
            raise ValueError(f"cannot import {module_name!r} for --env {spec}: {err}") from err
        sys.path.insert(0, os.getcwd())
        return _import_env(spec)
    try:
        return functools.reduce(getattr, attr.split("."), module)
    except AttributeError as err:
        raise ValueError(f"--env {spec}: {module_name} has no {attr!r}") from err


def parse_env_kwargs(pairs: list[str] | None) -> dict[str, Any]:
    """``--env-kwargs`` as rl-zoo writes it, ``KEY:VALUE`` (or ``KEY=VALUE``) pairs -> a dict, values read as YAML.

    >>> parse_env_kwargs(["size:84", "camera=corner"])
    {'size': 84, 'camera': 'corner'}
    """
    import yaml

    kwargs: dict[str, Any] = {}
    for pair in pairs or []:
        cut = min((i for i in (pair.find(":"), pair.find("=")) if i > 0), default=-1)
        key, value = pair[:cut].strip(), pair[cut + 1 :]
        if cut < 0 or not key.isidentifier():
            raise ValueError(f"--env-kwargs {pair!r}: expected KEY:VALUE, e.g. --env-kwargs size:84 action_repeat:4")
        try:
            kwargs[key] = yaml.safe_load(value) if value.strip() else ""
        except yaml.YAMLError as err:
            raise ValueError(f"--env-kwargs {pair!r}: the value is not YAML ({err.problem})") from err
    return kwargs


def make_env(env_id: str, render_mode: str | None = None, env_kwargs: dict[str, Any] | None = None) -> gym.Env:
    """A registered id (``DMC-cheetah-run``) or any ``gym.Env`` class/factory by import path (``pkg.mod:MyEnv``).

    ``render_mode="rgb_array"`` is passed where the env takes it (for videos); ``env_kwargs`` always (``--env-kwargs``).
    """
    env_kwargs = dict(env_kwargs or {})
    try:
        return _make_env(env_id, render_mode, env_kwargs)
    except TypeError as err:
        if not env_kwargs or "argument" not in str(err):
            raise
        raise ValueError(f"--env-kwargs {env_kwargs}: {env_id} does not take them ({err}); pass only arguments "
                         "of the env, e.g. --env-kwargs size:84") from err


def _make_env(env_id: str, render_mode: str | None, env_kwargs: dict[str, Any]) -> gym.Env:
    kwargs = {} if render_mode is None else {"render_mode": render_mode}
    if ":" not in env_id:
        import wrappers

        return wrappers.make(env_id, **kwargs, **env_kwargs)
    factory = _import_env(env_id)
    try:
        accepted = inspect.signature(factory).parameters
    except (TypeError, ValueError):
        accepted = {}
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in accepted.values())
    env = factory(**{k: v for k, v in kwargs.items() if k in accepted or takes_any}, **env_kwargs)
    if not isinstance(env, gym.Env):
        raise ValueError(f"--env {env_id} made a {type(env).__name__}, not a gymnasium.Env")
    return env


def action_repeat_of(env: gym.Env) -> int:
    """Simulator frames per agent step (``env.action_repeat``, else 1)."""
    return int(getattr(env.unwrapped, "action_repeat", getattr(env, "action_repeat", 1)))


def monitored_env(env_id: str, seed: int | None = None, index: int = 0,
                  env_kwargs: dict[str, Any] | None = None) -> gym.Env:
    """``env_id`` with success tracking (:class:`AnySuccess`) in SB3's ``Monitor``; with ``seed`` its resets are
    seeded per episode (:class:`SeededEpisodes`, env ``index`` of a vectorised set)."""
    env: gym.Env = AnySuccess(EnvErrors(make_env(env_id, env_kwargs=env_kwargs), env_id))
    if seed is not None:
        env = SeededEpisodes(env, seed, index)
    return Monitor(env)


def _worker_env(env_id: str, seed: int | None, index: int, env_kwargs: dict[str, Any] | None = None) -> gym.Env:
    """:func:`monitored_env` in a ``SubprocVecEnv`` worker, which ignores Ctrl-C and SIGTERM: the training process
    handles them (it may train on to an episode boundary) and closes its workers (they also exit when it dies)."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
    return monitored_env(env_id, seed, index, env_kwargs)


def make_vec_env(env_id: str, n_envs: int = 1, seed: int | None = None,
                 env_kwargs: dict[str, Any] | None = None) -> VecEnv:
    """``n_envs`` monitored copies: ``DummyVecEnv`` for one, ``SubprocVecEnv`` (one process each) for more.

    With ``seed``, every reset of env ``i`` is seeded from ``(seed, i, episode index)`` (:class:`SeededEpisodes`);
    ``env_kwargs`` go to every copy.
    """
    if n_envs < 1:
        raise ValueError(f"--n-envs must be at least 1, got {n_envs}")
    if n_envs == 1:
        return DummyVecEnv([functools.partial(monitored_env, env_id, seed, 0, env_kwargs)])
    try:
        return SubprocVecEnv([functools.partial(_worker_env, env_id, seed, i, env_kwargs) for i in range(n_envs)])
    except (EOFError, ConnectionError, OSError) as err:
        raise ValueError(
            f"--n-envs {n_envs}: {env_id} cannot be vectorised: its worker processes died while starting "
            f"({type(err).__name__}: {err}). The env must be buildable in a fresh process (a registered id or an "
            "importable class, no state from the parent process); run with --n-envs 1, or see the workers' errors "
            "above."
        ) from err


def make_eval_env(env_id: str, n_envs: int = 1, env_kwargs: dict[str, Any] | None = None) -> VecEnv:
    """``vmbrl3 train``'s evaluation envs: ``n_envs`` monitored copies in this process, stepped together (the
    policy acts for all in one batch), channel-first as the agent sees them. Their seeds come from the caller
    (``VecEnv.seed``), not per episode."""
    if n_envs < 1:
        raise ValueError(f"--n-eval-envs must be positive, got {n_envs}; pass e.g. --n-eval-envs 5")
    return VecTransposeImage(DummyVecEnv([functools.partial(monitored_env, env_id, env_kwargs=env_kwargs)
                                          for _ in range(n_envs)]))


__all__ = ["action_repeat_of", "make_env", "make_eval_env", "make_vec_env", "monitored_env", "parse_env_kwargs"]
