"""Pre-trained stage-1+2 checkpoints: ``safetensors`` weights with their config as JSON metadata.

Loading never unpickles: a checkpoint is tensors plus strings. The config records what the weights
fit (size preset, encoder kind, image size, token and latent sizes) and is checked against the agent.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from torch import nn

from vmbrl3_sb3.common.io import atomic_write

FORMAT = "vmbrl3-pretrained-1"
#: Largest safetensors header (JSON of tensor names, shapes, offsets and the config) a checkpoint may have.
MAX_HEADER_BYTES = 16 << 20
#: Config keys whose values must match between a checkpoint and the agent that loads it.
MATCH_KEYS = ("size", "encoder", "image_size", "num_tokens", "token_dim", "deter", "stoch", "classes")


@dataclass
class PretrainedCheckpoint:
    """The parts of a stage-1+2 checkpoint: config, and state dicts of the encoder and task-agnostic model."""

    config: dict[str, Any]
    encoder: dict[str, torch.Tensor]
    task_agnostic: dict[str, torch.Tensor]
    info: dict[str, Any]


def model_config(size: str, encoder: nn.Module, task_agnostic: nn.Module | None) -> dict[str, Any]:
    """The config a checkpoint of these modules records (see :data:`MATCH_KEYS`)."""
    config = {
        "size": size,
        "encoder": encoder.kind,
        "image_size": encoder.image_size,
        "num_tokens": encoder.num_tokens,
        "token_dim": encoder.token_dim,
    }
    if task_agnostic is not None:
        rssm = task_agnostic.rssm
        config.update(deter=rssm.deter_dim, stoch=rssm.stoch, classes=rssm.classes)
    return config


def save_pretrained(
    path: str | Path,
    encoder: nn.Module,
    task_agnostic: nn.Module | None,
    config: dict[str, Any],
    info: dict[str, Any] | None = None,
) -> Path:
    """Write encoder (+ task-agnostic model) weights and config atomically; returns the path."""
    tensors = {f"encoder.{k}": v.detach().cpu().contiguous() for k, v in encoder.state_dict().items()}
    if task_agnostic is not None:
        tensors.update(
            {f"task_agnostic.{k}": v.detach().cpu().contiguous() for k, v in task_agnostic.state_dict().items()}
        )
    metadata = {"format": FORMAT, "config": json.dumps(config), "info": json.dumps(info or {})}
    data = st_save(tensors, metadata=metadata)
    path = Path(path)
    atomic_write(path, lambda f: f.write(data))
    return path


def _metadata(header: bytes, path: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(config, info)`` of a checkpoint's safetensors header (its JSON), or a ValueError naming the file."""
    try:
        metadata = json.loads(header).get("__metadata__") or {}
    except (ValueError, AttributeError) as err:
        raise ValueError(f"{path} is not a readable safetensors checkpoint ({err}); rebuild or re-download it") from err
    if metadata.get("format") != FORMAT:
        raise ValueError(f"{path} is not a vmbrl3 pre-trained checkpoint (format {metadata.get('format')!r})")
    try:
        config, info = json.loads(metadata["config"]), json.loads(metadata.get("info") or "{}")
        if not isinstance(config, dict) or not isinstance(info, dict):
            raise ValueError("not a JSON object")
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{path} has no readable 'config' in its metadata ({type(err).__name__}: {err}), so it "
                         "cannot be checked against the agent; rebuild it with vmbrl3 pretrain") from err
    return config, info


def read_pretrained_config(path: str | Path) -> dict[str, Any]:
    """The config of a checkpoint, read from its header alone (to check it fits an agent before building one)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pre-trained checkpoint {path} does not exist")
    with open(path, "rb") as f:
        head = f.read(8)
        length = int.from_bytes(head, "little") if len(head) == 8 else -1
        if not 0 < length <= min(MAX_HEADER_BYTES, path.stat().st_size - 8):
            raise ValueError(f"{path} is not a readable safetensors checkpoint (header of {length} bytes); "
                             "rebuild or re-download it")
        return _metadata(f.read(length), path)[0]


def load_pretrained(path: str | Path) -> PretrainedCheckpoint:
    """Read a checkpoint written by :func:`save_pretrained`; a clear error names a bad or foreign file."""
    path = Path(path)
    read_pretrained_config(path)  # the header first: a foreign or broken file is refused before it is read whole
    raw = path.read_bytes()
    try:
        tensors = st_load(raw)
    except (SafetensorError, ValueError) as err:
        raise ValueError(f"{path} is not a readable safetensors checkpoint ({err}); rebuild or re-download it") from err
    config, info = _metadata(raw[8 : 8 + int.from_bytes(raw[:8], "little")], path)
    parts: dict[str, dict[str, torch.Tensor]] = {"encoder": {}, "task_agnostic": {}}
    for key, value in tensors.items():
        prefix, _, name = key.partition(".")
        parts.setdefault(prefix, {})[name] = value
    return PretrainedCheckpoint(config, parts["encoder"], parts["task_agnostic"], info)


def check_config(checkpoint: dict[str, Any], expected: dict[str, Any], source: str) -> None:
    """Raise a ValueError naming every key where the checkpoint does not fit the agent."""
    wrong = [
        f"{k}: checkpoint {checkpoint.get(k)!r} vs agent {expected[k]!r}"
        for k in MATCH_KEYS
        if k in expected and checkpoint.get(k) != expected[k]
    ]
    if wrong:
        raise ValueError(
            f"pre-trained checkpoint {source} does not fit this agent ({'; '.join(wrong)}). "
            "Create the agent with the checkpoint's settings (e.g. size=..., encoder=...) "
            "or use a checkpoint pre-trained for these."
        )
