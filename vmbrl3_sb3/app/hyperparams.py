"""``-p key=value`` hyperparameters: parsed as YAML and checked against ``VMBRL3``'s signature.

An unknown key is an error naming the nearest valid keys; a value of the wrong type names the key, the
expected type and the value. :func:`agent_arguments` merges the zoo's entry for an env id with the flags.
"""

from __future__ import annotations

import difflib
import inspect
import types
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

if TYPE_CHECKING:
    from vmbrl3_sb3.app.train_config import TrainConfig

#: Agent arguments that flags set, not ``-p``.
NOT_HYPERPARAMS = {"env": "--env", "seed": "--seed", "device": "--device", "tensorboard_log": "--tensorboard-log",
                   "policy": None, "_init_setup_model": None}
SHORTCUT_FLAGS = ("pretrained", "variant", "size", "encoder")


def agent_parameters() -> dict[str, inspect.Parameter]:
    """``VMBRL3.__init__``'s parameters by name (imported lazily: the CLI starts fast)."""
    from vmbrl3_sb3.agent.vmbrl3 import VMBRL3

    params = dict(inspect.signature(VMBRL3.__init__).parameters)
    params.pop("self")
    return params


def agent_defaults() -> dict[str, Any]:
    """``VMBRL3``'s defaults by name (:meth:`~vmbrl3_sb3.agent.vmbrl3.VMBRL3.defaults`, imported lazily)."""
    from vmbrl3_sb3.agent.vmbrl3 import VMBRL3

    return VMBRL3.defaults()


def _allowed_types(annotation: Any) -> tuple[type, ...]:
    """The plain (YAML) types an annotation admits; () when it names none (anything goes)."""
    if isinstance(annotation, str):
        from vmbrl3_sb3.agent import vmbrl3

        try:
            annotation = eval(annotation, vars(vmbrl3))  # noqa: S307 (the agent's own annotations)
        except Exception:  # noqa: BLE001 (an annotation that does not evaluate constrains nothing here)
            return ()
    union = typing.get_origin(annotation) in (typing.Union, types.UnionType)
    allowed = []
    for arg in typing.get_args(annotation) if union else (annotation,):
        arg = typing.get_origin(arg) or arg
        if arg is Path:
            arg = str
        if arg in (type(None), bool, int, float, str, dict, list):
            allowed.append(arg)
    return tuple(allowed)


def _type_name(types_: tuple[type, ...]) -> str:
    return " or ".join("null" if t is type(None) else t.__name__ for t in types_)


def check_hyperparam(key: str, value: Any, source: str = "-p") -> Any:
    """``value`` checked (and int -> float converted) against the agent's argument ``key``; ValueError if not."""
    params = agent_parameters()
    if key in NOT_HYPERPARAMS:
        flag = NOT_HYPERPARAMS[key]
        raise ValueError(f"{source} {key}: set by {flag}, not a hyperparameter" if flag else
                         f"{source} {key}: not settable")
    if key not in params:
        valid = [k for k in params if k not in NOT_HYPERPARAMS]
        nearest = difflib.get_close_matches(key, valid, n=3, cutoff=0.0)
        raise ValueError(f"{source} {key}: unknown hyperparameter; nearest valid keys: {', '.join(nearest)}")
    allowed = _allowed_types(params[key].annotation)
    if not allowed:
        return value
    is_number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if float in allowed and (is_number or isinstance(value, str)):
        try:
            return float(value)
        except ValueError:
            pass
    if int in allowed and isinstance(value, int) and not isinstance(value, bool):
        return value
    if any(isinstance(value, t) for t in allowed if t not in (int, float)):
        return value
    raise ValueError(f"{source} {key}: expected {_type_name(allowed)}, got {type(value).__name__} {value!r}")


def parse_hyperparams(items: Sequence[str]) -> dict[str, Any]:
    """``["key=value", ...]`` -> checked dict; values are YAML (``1e-4``, ``true``, ``{a: 1}``, ``null``)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"-p {item!r}: expected key=value, e.g. -p learning_rate=1e-4")
        try:
            value = yaml.safe_load(raw) if raw.strip() else None
        except yaml.YAMLError as err:
            raise ValueError(f"-p {item}: the value is not valid YAML ({str(err).splitlines()[0]})") from err
        out[key] = check_hyperparam(key, value)
    return out


def agent_inputs(settings: TrainConfig) -> tuple[Any, ...]:
    """What :func:`agent_arguments` reads of ``settings``: equal inputs merge to equal arguments."""
    return (settings.env, settings.hyperparams, *(getattr(settings, key) for key in SHORTCUT_FLAGS))


def agent_arguments(env_id: str, settings: TrainConfig) -> dict[str, Any]:
    """The agent's arguments: the zoo's, then ``-p`` overrides, then the shortcut flags (``--size`` etc.).

    The merge is :func:`vmbrl3_sb3.common.zoo.zoo_arguments`, as ``VMBRL3(env_id)``'s; the zoo's values are checked
    against the agent's signature here, naming the file.
    """
    from vmbrl3_sb3.common.zoo import zoo_arguments

    overrides = dict(settings.hyperparams)
    for key in SHORTCUT_FLAGS:
        value = getattr(settings, key)
        if value is None:
            continue
        if key in overrides and overrides[key] != value:
            raise ValueError(f"--{key} {value} and -p {key}={overrides[key]} disagree; give one")
        overrides[key] = value
    if overrides.get("variant") == "scratch":  # as before: --variant scratch trains without any checkpoint
        overrides.pop("pretrained", None)
    merged = zoo_arguments(env_id, overrides, agent_defaults())
    return {key: value if key in overrides else
            check_hyperparam(key, value, source=f"zoo_configs/vmbrl3.yml ({env_id}):")
            for key, value in merged.items()}


__all__ = ["agent_arguments", "agent_defaults", "agent_inputs", "agent_parameters", "check_hyperparam",
           "parse_hyperparams"]
