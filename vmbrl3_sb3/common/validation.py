"""Checks of what a user gives the agent, done before any work: spaces, settings, device, pre-trained fit.

Each raises a ValueError that names the problem and the fix, so that a bad setting fails at once (``vmbrl3``
prints it as one ``vmbrl3: error:`` line) instead of after the prefill, or after the replay buffer has been
allocated, or by training silently on another device.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces

#: Integer settings: key -> the smallest value allowed.
INT_SETTINGS: dict[str, int] = {
    "batch_size": 1, "batch_length": 1, "train_freq": 1, "imagination_horizon": 1, "mae_batch_size": 1,
    "target_update_interval": 1, "learning_starts": 0, "pretrain_gradient_steps": 0, "gradient_steps": -1,
    "encoder_warmup_steps": 0, "encoder_lr_warmup": 0,
}
#: Float settings: key -> (low, high, whether low itself is allowed); high is allowed.
FLOAT_SETTINGS: dict[str, tuple[float, float, bool]] = {
    "gamma": (0.0, 1.0, False), "lambda_": (0.0, 1.0, True), "kl_balance": (0.0, 1.0, True),
    "mask_ratio": (0.0, 0.99, True), "free_nats": (0.0, float("inf"), True), "grad_clip": (0.0, float("inf"), False),
    "encoder_lr": (0.0, float("inf"), False), "actor_lr": (0.0, float("inf"), False),
    "critic_lr": (0.0, float("inf"), False), "beta_pre": (0.0, float("inf"), True),
    "intrinsic_beta": (0.0, float("inf"), True),
}


def check_env_spaces(observation_space: spaces.Space, action_space: spaces.Space) -> None:
    """VMBRL3 needs uint8 RGB image observations and bounded continuous actions: say so clearly otherwise."""
    if not isinstance(action_space, spaces.Box):
        raise ValueError(
            f"VMBRL3 needs a continuous (Box) action space, got {action_space}. "
            "Use a continuous-control task (DMC-*, MW-*) or an algorithm for discrete actions (e.g. SB3's DQN)."
        )
    if not (np.all(np.isfinite(action_space.low)) and np.all(np.isfinite(action_space.high))):
        raise ValueError(
            f"VMBRL3 needs a bounded action space (its actor acts in [-1, 1], rescaled to the bounds), got "
            f"{action_space}. Give the env finite bounds, e.g. gymnasium.wrappers.RescaleAction(env, -1, 1) over an "
            "env whose actions are bounded."
        )
    shape = getattr(observation_space, "shape", None)
    ok = (
        isinstance(observation_space, spaces.Box)
        and observation_space.dtype == np.uint8
        and shape is not None
        and len(shape) == 3
        and 3 in (shape[0], shape[-1])
    )
    if not ok:
        raise ValueError(
            f"VMBRL3 learns from pixels: it needs uint8 RGB image observations (H, W, 3), got {observation_space}. "
            "Use a pixel env (DMC-*, MW-*) or wrap yours, e.g. gymnasium.wrappers.AddRenderObservation."
        )
    height, width = shape[:2] if shape[-1] == 3 else shape[1:]
    if height != width or height % 8:
        raise ValueError(f"VMBRL3 needs square frames with a side divisible by 8, got {shape}; resize them.")


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def check_settings(defaults: Mapping[str, Any], **settings: Any) -> None:
    """Refuse settings no update can run with (``train_freq=0``, ``batch_size=0``, ``gamma=2``, ...) up front.

    :param defaults: the agent's defaults by name, suggested in the message.
    :param settings: the values to check; ``train_freq`` may also be SB3's ``(n, "step")`` / ``(n, "episode")``, and
        a float setting given a schedule (a callable) is not checked.
    """
    for key, value in settings.items():
        if key == "train_freq" and isinstance(value, (tuple, list)) and len(value) == 2:
            value = value[0]
        good = defaults.get(key)
        if key in INT_SETTINGS:
            low = INT_SETTINGS[key]
            if not _is_int(value) or value < low or (key == "gradient_steps" and value == 0):
                rule = "-1 (as many as env steps) or at least 1" if key == "gradient_steps" else f"an integer >= {low}"
                raise ValueError(f"{key}={value!r}: must be {rule}, e.g. {key}={good} (-p {key}={good})")
        elif key in FLOAT_SETTINGS and not callable(value):
            low, high, low_ok = FLOAT_SETTINGS[key]
            numeric = isinstance(value, (int, float, np.number)) and not isinstance(value, (bool, np.bool_))
            number = float(value) if numeric else None
            if number is None or not (low < number <= high or (low_ok and number == low)):
                bound = "[" if low_ok else "("
                raise ValueError(f"{key}={value!r}: must be a number in {bound}{low:g}, {high:g}], e.g. {key}={good:g} "
                                 f"(-p {key}={good:g})")


def resolve_device(device: torch.device | str, flag: str = "device") -> torch.device:
    """The torch device ``device`` names (``auto``: CUDA when present, else the CPU); a ValueError for a name torch
    does not know and for a GPU that is not there (SB3 would fall back to the CPU silently)."""
    if isinstance(device, str) and device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError) as err:
        raise ValueError(f"{flag} {device!r} is not a torch device ({str(err).splitlines()[0]}); use auto, cpu, "
                         "cuda or cuda:N") from err
    if dev.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            build = f"torch {torch.__version__}" + ("" if torch.version.cuda else ", a build without CUDA")
            raise ValueError(f"{flag} {device!r}: no CUDA GPU is visible ({build}); use {flag} cpu (or auto, which "
                             "picks a GPU when there is one)")
        if dev.index is not None and dev.index >= count:
            raise ValueError(f"{flag} {device!r}: this machine has {count} CUDA GPU(s), cuda:0 to cuda:{count - 1}")
    elif dev.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"{flag} {device!r}: Apple's MPS backend is not available here; use {flag} cpu")
    return dev


def check_pretrained_fits(pretrained: str | Path, size: str, encoder: str, image_size: int,
                          file: Path | None = None) -> None:
    """Whether a stage-1+2 checkpoint fits an agent of ``size``/``encoder`` on ``image_size`` frames, from the
    checkpoint's header alone: before the agent's networks and replay buffer exist.

    :param pretrained: the checkpoint as the user named it (a zoo name or a path), for the messages.
    :param file: the file ``pretrained`` resolves to, when the caller has resolved it already (it is not again).
    """
    from vmbrl3_sb3.common.checkpoint import check_config, read_pretrained_config
    from vmbrl3_sb3.common.zoo import resolve_pretrained

    config = read_pretrained_config(file if file is not None else resolve_pretrained(pretrained))
    check_config(config, {"size": size, "encoder": encoder, "image_size": image_size}, str(pretrained))


__all__ = ["check_env_spaces", "check_pretrained_fits", "check_settings", "resolve_device"]
