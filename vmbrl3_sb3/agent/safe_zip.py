"""Pickle-free loading of VMBRL3 agent zips.

SB3's ``save`` stores every attribute that is not plain JSON (spaces, classes, schedules, numpy arrays,
deques) as a base64 cloudpickle blob marked ``:serialized:`` in the zip's ``data``; unpickling it on
``load`` would run any code a stranger put there. :func:`write_safe_zip` adds a ``vmbrl3_safe.json``
entry holding each such value as plain JSON, and :func:`prepare_load` / :func:`custom_objects_for` rebuild
them as SB3 ``custom_objects``: SB3's ``json_to_data`` then uses those instead of unpickling. A pickled
value that cannot be rebuilt is refused, never unpickled; ``.pth`` entries are checked with
``torch.load(weights_only=True)``; truncated or corrupted files give one clear error naming the file.

Every member has a size limit, checked against its declared size before it is read and again while it is
inflated (a member that inflates past its declared size is refused), so a zip bomb cannot exhaust memory:
:data:`MAX_MEMBER_BYTES` per tensor file, :data:`MAX_TOTAL_BYTES` in all, :data:`MAX_TEXT_BYTES` per JSON or text
member. A ``paper`` agent (37 M parameters with its Adam states) holds 148 MB in ``policy.pth``, 233 MB in the
world model's optimizer and 435 MB in all.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import warnings
import zipfile
import zlib
from collections import deque
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit
from stable_baselines3.common.utils import ConstantSchedule, FloatSchedule, LinearSchedule

from vmbrl3_sb3.agent.buffers import SequenceReplayBuffer
from vmbrl3_sb3.agent.policies import VMBRL3Policy
from vmbrl3_sb3.common import bounded_zip
from vmbrl3_sb3.common.io import atomic_write_bytes

FORMAT = "vmbrl3-safe-zip-1"
#: Zip entry holding the JSON rebuild of every pickled value of ``data``.
SAFE_ENTRY = "vmbrl3_safe.json"
#: Spaces with more elements than this are refused (a crafted shape must not exhaust memory): 4.2 M, frames of
#: 1182x1182x3; each float64 bound then takes 34 MB.
MAX_ELEMENTS = 1 << 22
#: Largest ``.pth`` member (4x a ``paper`` agent's largest, its world model's optimizer: 233 MB).
MAX_MEMBER_BYTES = 1 << 30
#: Largest sum of the members' sizes (4.9x a ``paper`` agent's 435 MB) and of the zip file itself.
MAX_TOTAL_BYTES = 2 << 30
#: Largest JSON or text member (``data`` of a ``paper`` agent: 78 kB).
MAX_TEXT_BYTES = 16 << 20
#: Most members (an agent zip has 10).
MAX_MEMBERS = 256
#: Most episode statistics kept (SB3's window is 100).
MAX_DEQUE_ITEMS = 100_000
#: The policy's module as zips name it: now, and before the layers (a zip saved before them still loads).
POLICY_MODULES = (VMBRL3Policy.__module__, "vmbrl3_sb3.policies")
#: Attributes SB3 pickles that are reset rather than stored: the next ``learn`` resets the env.
RESET_KEYS = ("_last_obs", "_last_original_obs", "_last_episode_starts")
_ZIP_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, NotImplementedError, KeyError)
_CLASSES: dict[str, dict[str, type]] = {
    "policy_class": {"VMBRL3Policy": VMBRL3Policy},
    "replay_buffer_class": {"SequenceReplayBuffer": SequenceReplayBuffer},
}
_NUMERIC_KINDS = "biuf"
#: Plain-JSON keys SB3's ``load`` would act on although SB3 never saves them: replaced by these values.
NEUTRALIZED: dict[str, Any] = {"env": None}

PathOrFile = str | os.PathLike[str] | BinaryIO


class Unsupported(TypeError):
    """A value has no pickle-free encoding."""


class UnsafeSaveWarning(UserWarning):
    """A saved agent holds a pickled value that :func:`prepare_load` will refuse to rebuild."""


def space_to_json(space: Any) -> dict[str, Any]:
    """A Box as JSON: shape, dtype and bounds (one number when uniform, else nested lists)."""
    if not isinstance(space, spaces.Box):
        raise Unsupported(f"only Box spaces are stored without pickle, got {space}")

    def bound(values: np.ndarray) -> Any:
        flat = values.reshape(-1)
        return flat[0].item() if flat.size and bool((flat == flat[0]).all()) else values.tolist()

    return {"shape": list(space.shape), "dtype": space.dtype.name, "low": bound(space.low), "high": bound(space.high)}


def _checked_dtype(name: Any) -> np.dtype:
    if not isinstance(name, str):
        raise ValueError(f"dtype must be a string, got {name!r}")
    dtype = np.dtype(name)
    if dtype.kind not in _NUMERIC_KINDS:
        raise ValueError(f"dtype {name!r} is not numeric")
    return dtype


def space_from_json(spec: dict[str, Any]) -> spaces.Box:
    """The Box :func:`space_to_json` describes; refuses non-numeric dtypes, bad shapes and huge sizes."""
    shape = spec["shape"]
    if not isinstance(shape, list) or not all(isinstance(n, int) and n >= 0 for n in shape):
        raise ValueError(f"bad shape {shape!r}")
    if len(shape) > 8 or math.prod(shape) > MAX_ELEMENTS:
        raise ValueError(f"shape {shape} is too large (over {MAX_ELEMENTS} elements)")
    dtype = _checked_dtype(spec["dtype"])

    def bound(value: Any) -> np.ndarray:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return np.full(shape, value, dtype=dtype)
        array = np.asarray(value, dtype=dtype)
        if list(array.shape) != shape:
            raise ValueError(f"bound of shape {list(array.shape)} for a space of shape {shape}")
        return array

    return spaces.Box(low=bound(spec["low"]), high=bound(spec["high"]), shape=tuple(shape), dtype=dtype)


def _class_rule(key: str) -> tuple[Callable[[Any], Any], Callable[[Any], Any]]:
    allowed = _CLASSES[key]

    def encode(value: Any) -> dict[str, Any]:
        name = getattr(value, "__name__", None)
        if allowed.get(name) is not value:
            raise Unsupported(f"{value!r} is not one of {sorted(allowed)}")
        return {"name": name}

    def decode(spec: dict[str, Any]) -> type:
        if spec["name"] not in allowed:
            raise ValueError(f"class {spec['name']!r} is not one of {sorted(allowed)}")
        return allowed[spec["name"]]

    return encode, decode


def _schedule_to_json(value: Any) -> dict[str, Any]:
    inner = value.value_schedule if isinstance(value, FloatSchedule) else value
    wrapped = isinstance(value, FloatSchedule)
    if isinstance(inner, ConstantSchedule):
        return {"kind": "constant", "value": float(inner.val), "float": wrapped}
    if isinstance(inner, LinearSchedule):
        return {
            "kind": "linear",
            "start": float(inner.start),
            "end": float(inner.end),
            "end_fraction": float(inner.end_fraction),
            "float": wrapped,
        }
    raise Unsupported(
        f"schedule {value!r} has no pickle-free form; use a float or stable_baselines3's LinearSchedule"
    )


def _schedule_from_json(spec: dict[str, Any]) -> Any:
    numbers = {k: float(spec[k]) for k in ("value", "start", "end", "end_fraction") if k in spec}
    if spec["kind"] == "constant":
        inner: Any = ConstantSchedule(numbers["value"])
    elif spec["kind"] == "linear":
        inner = LinearSchedule(numbers["start"], numbers["end"], numbers["end_fraction"])
    else:
        raise ValueError(f"unknown schedule kind {spec['kind']!r}")
    return FloatSchedule(inner) if spec.get("float", True) else inner


def _train_freq_to_json(value: Any) -> dict[str, Any]:
    if not isinstance(value, TrainFreq):
        raise Unsupported(f"train_freq {value!r} is not a TrainFreq")
    return {"frequency": int(value.frequency), "unit": TrainFrequencyUnit(value.unit).value}


def _train_freq_from_json(spec: dict[str, Any]) -> TrainFreq:
    if not isinstance(spec["frequency"], int):
        raise ValueError(f"bad frequency {spec['frequency']!r}")
    return TrainFreq(spec["frequency"], TrainFrequencyUnit(spec["unit"]))


def _is_number(value: Any) -> bool:
    return isinstance(value, (bool, int, float, np.bool_, np.integer, np.floating))


def _number(value: Any) -> bool | int | float:
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    raise Unsupported(f"{value!r} is not a number")


def _deque_to_json(value: Any) -> dict[str, Any]:
    """Episode statistics: numeric fields are kept, anything else is dropped."""
    if not isinstance(value, deque):
        raise Unsupported(f"{value!r} is not a deque")
    items: list[Any] = []
    for item in value:
        if isinstance(item, dict):
            items.append({str(k): _number(v) for k, v in item.items() if _is_number(v)})
        elif _is_number(item):
            items.append(_number(item))
    return {"maxlen": value.maxlen, "items": items}


def _deque_from_json(spec: dict[str, Any]) -> deque:
    maxlen, items = spec["maxlen"], spec["items"]
    if maxlen is not None and not isinstance(maxlen, int):
        raise ValueError(f"bad maxlen {maxlen!r}")
    if not isinstance(items, list) or len(items) > MAX_DEQUE_ITEMS or (maxlen or 0) > MAX_DEQUE_ITEMS:
        raise ValueError(f"episode statistics over the limit of {MAX_DEQUE_ITEMS} entries")
    for item in items:
        values = item.values() if isinstance(item, dict) else [item]
        if not all(isinstance(v, (bool, int, float)) for v in values):
            raise ValueError(f"bad entry {item!r}")
    return deque(items, maxlen=maxlen)


def _reset_to_json(value: Any) -> dict[str, Any]:
    return {}


def _reset_from_json(spec: dict[str, Any]) -> None:
    return None


#: key -> (encode the attribute as JSON, rebuild it from that JSON); any other pickled key is refused.
RULES: dict[str, tuple[Callable[[Any], Any], Callable[[Any], Any]]] = {
    "observation_space": (space_to_json, space_from_json),
    "action_space": (space_to_json, space_from_json),
    "policy_class": _class_rule("policy_class"),
    "replay_buffer_class": _class_rule("replay_buffer_class"),
    "lr_schedule": (_schedule_to_json, _schedule_from_json),
    "learning_rate": (_schedule_to_json, _schedule_from_json),
    "train_freq": (_train_freq_to_json, _train_freq_from_json),
    "ep_info_buffer": (_deque_to_json, _deque_from_json),
    "ep_success_buffer": (_deque_to_json, _deque_from_json),
    **{key: (_reset_to_json, _reset_from_json) for key in RESET_KEYS},
}


def serialized_keys(data: dict[str, Any]) -> list[str]:
    """Keys of a parsed ``data`` JSON whose value is a cloudpickle blob."""
    return [k for k, v in data.items() if isinstance(v, dict) and ":serialized:" in v]


def safe_save_extras(model: Any, keys: Iterable[str]) -> dict[str, Any]:
    """The ``vmbrl3_safe.json`` content for the pickled attributes ``keys`` of ``model``.

    A key without a rule (or whose value has no JSON form) is listed under ``"unsupported"`` and
    warned about: such a file loads only with that key in ``custom_objects``.
    """
    values: dict[str, Any] = {}
    unsupported: dict[str, str] = {}
    for key in keys:
        value = model.__dict__.get(key)
        if key not in RULES:
            unsupported[key] = f"no pickle-free rule for {type(value).__name__}"
            continue
        try:
            values[key] = RULES[key][0](value)
        except Unsupported as err:
            unsupported[key] = str(err)
    if unsupported:
        warnings.warn(
            f"these attributes are stored only as pickles, which VMBRL3.load refuses: {unsupported}. "
            "Make them JSON values, exclude them from saving, or pass them as custom_objects when loading.",
            UnsafeSaveWarning,
            stacklevel=3,
        )
    return {"format": FORMAT, "values": values, "unsupported": sorted(unsupported)}


def _zip_path(path: str | os.PathLike[str]) -> Path:
    """SB3's rule: a path without a suffix gets ``.zip``."""
    path = Path(path)
    return Path(f"{path}.zip") if path.suffix == "" else path


def write_safe_zip(target: PathOrFile, zip_bytes: bytes, model: Any) -> Path | None:
    """Add :data:`SAFE_ENTRY` to the zip SB3's ``save`` wrote as ``zip_bytes`` and write it to ``target``.

    A path is written atomically (SB3's suffix rule: no suffix gets ``.zip``) and returned; an open
    binary file is written to as is (the caller owns atomicity) and None is returned.
    """
    buffer = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(zip_bytes)) as source, zipfile.ZipFile(buffer, "w") as archive:
        for info in source.infolist():
            if info.filename != SAFE_ENTRY:
                archive.writestr(info, source.read(info))
        extras = safe_save_extras(model, serialized_keys(json.loads(source.read("data"))))
        archive.writestr(SAFE_ENTRY, json.dumps(extras, indent=1))
    raw = buffer.getvalue()
    if hasattr(target, "write"):
        target.write(raw)  # type: ignore[union-attr]
        return None
    return atomic_write_bytes(_zip_path(target), raw)


def _read(source: PathOrFile) -> tuple[bytes, str]:
    """The bytes of an agent zip and a name for errors (SB3's rule: ``path`` else ``path.zip``), at most
    :data:`MAX_TOTAL_BYTES` of them (the size of a file is checked before it is read)."""
    if hasattr(source, "read"):
        name = str(getattr(source, "name", "<agent zip stream>"))
        start = source.tell()  # type: ignore[union-attr]
        raw = source.read(MAX_TOTAL_BYTES + 1)  # type: ignore[union-attr]
        source.seek(start)  # type: ignore[union-attr]
    else:
        path = Path(source)
        if not path.exists() and _zip_path(path).exists():
            path = _zip_path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no agent zip at {path}")
        name, size = str(path), path.stat().st_size
        if size > MAX_TOTAL_BYTES:
            raise bounded_zip.too_large(name, "the file", size, MAX_TOTAL_BYTES)
        raw = path.read_bytes()
    if len(raw) > MAX_TOTAL_BYTES:  # a stream
        raise bounded_zip.too_large(name, "the file", len(raw), MAX_TOTAL_BYTES)
    return raw, name


def _limit(entry: str) -> int:
    return MAX_MEMBER_BYTES if entry.endswith(".pth") else MAX_TEXT_BYTES


def read_member(archive: zipfile.ZipFile, entry: str, name: str, keep: bool = True) -> bytes:
    """One entry of an agent zip, inflated within its limit (:func:`~vmbrl3_sb3.common.bounded_zip.read_member`)."""
    return bounded_zip.read_member(archive, entry, name, _limit(entry), keep)


def _open_checked(raw: bytes, name: str) -> zipfile.ZipFile:
    """Open the zip, check every entry's size limit, then its CRC: one clear error for a truncated, corrupted or
    oversized file."""
    try:
        archive = zipfile.ZipFile(io.BytesIO(raw))
    except _ZIP_ERRORS as err:
        raise ValueError(
            f"{name} is not a readable agent zip ({type(err).__name__}: {err}); "
            "it may be truncated or corrupted: save it again or copy it again"
        ) from err
    bounded_zip.check_member_sizes(archive, name, _limit, MAX_TOTAL_BYTES, MAX_MEMBERS)
    for entry in archive.namelist():
        read_member(archive, entry, name, keep=False)
    if "data" not in archive.namelist():
        raise ValueError(f"{name} has no 'data' entry: it is not an agent saved by SB3/VMBRL3")
    return archive


def check_readable_zip(path: PathOrFile) -> None:
    """Raise one clear ValueError naming ``path`` when it is truncated, corrupted or not an agent zip."""
    raw, name = _read(path)
    _open_checked(raw, name).close()


def _parse_json(archive: zipfile.ZipFile, entry: str, name: str) -> dict[str, Any]:
    try:
        value = json.loads(read_member(archive, entry, name))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{name}: entry {entry!r} is not valid JSON ({err})") from err
    if not isinstance(value, dict):
        raise ValueError(f"{name}: entry {entry!r} is not a JSON object")
    return value


def _load_pth(archive: zipfile.ZipFile, entry: str, name: str, device: torch.device | str) -> Any:
    """``torch.load(weights_only=True)`` of one entry; a refused or broken pickle names the file and entry."""
    raw = read_member(archive, entry, name)
    if raw[:4] == b"PK\x03\x04":  # torch's zip format: its own members are limited too
        try:
            with zipfile.ZipFile(io.BytesIO(raw)) as inner:
                total = sum(info.file_size for info in inner.infolist())
        except _ZIP_ERRORS:
            total = 0  # torch.load names what is wrong
        if total > MAX_MEMBER_BYTES:
            raise bounded_zip.too_large(name, f"entry {entry!r} unpacked", total, MAX_MEMBER_BYTES)
    try:
        return torch.load(io.BytesIO(raw), map_location=device, weights_only=True)
    except Exception as err:  # any failure means the entry is not a plain tensor file
        lines = [line for line in str(err).splitlines() if line.strip()]
        detail = next((line for line in lines if "GLOBAL" in line or "Unsupported" in line), lines[0] if lines else "")
        detail = detail.split(". Please")[0].strip()
        raise ValueError(
            f"{name}: entry {entry!r} is not a plain tensor file; refusing to load it "
            f"({type(err).__name__}: {detail})"
        ) from err


def _foreign_policy(data: dict[str, Any]) -> str | None:
    """The policy class a zip of another algorithm names (SB3 stores a class's module and methods as plain text
    beside its pickle), or None for a VMBRL3 agent or when it cannot tell."""
    spec = data.get("policy_class")
    module = spec.get("__module__") if isinstance(spec, dict) else None
    if not isinstance(module, str) or module in POLICY_MODULES:
        return None
    found = re.search(r"<function (\w+)\.__init__", str(spec.get("__init__", "")))
    return f"{module}.{found.group(1)}" if found else module


def _objects(archive: zipfile.ZipFile, name: str, custom_objects: dict[str, Any] | None) -> dict[str, Any]:
    data = _parse_json(archive, "data", name)
    foreign = _foreign_policy(data)
    if foreign is not None and "policy_class" not in (custom_objects or {}):
        raise ValueError(f"{name} is not a VMBRL3 agent: its policy is {foreign} (e.g. a zip saved by SB3's PPO or "
                         "SAC); load it with the algorithm that saved it, e.g. stable_baselines3.PPO.load")
    pending = [k for k in serialized_keys(data) if k not in (custom_objects or {}) and k not in NEUTRALIZED]
    values: dict[str, Any] = {}
    if pending and SAFE_ENTRY in archive.namelist():
        safe = _parse_json(archive, SAFE_ENTRY, name)
        if safe.get("format") != FORMAT or not isinstance(safe.get("values"), dict):
            raise ValueError(f"{name}: entry {SAFE_ENTRY!r} has an unknown format {safe.get('format')!r}")
        values = safe["values"]
    objects: dict[str, Any] = {k: v for k, v in NEUTRALIZED.items() if k in data}
    for key in pending:
        if key not in RULES or key not in values:
            raise ValueError(
                f"{name}: {key!r} is stored only as a pickle, which could run arbitrary code; refusing to load it. "
                f"If you trust this file and know the value, pass custom_objects={{{key!r}: ...}}."
            )
        try:
            spec = values[key]
            if not isinstance(spec, dict):
                raise ValueError("not a JSON object")
            objects[key] = RULES[key][1](spec)
        except (KeyError, TypeError, ValueError, OverflowError) as err:
            raise ValueError(f"{name}: cannot rebuild {key!r} from {SAFE_ENTRY} ({type(err).__name__}: {err})") from err
    return {**objects, **(custom_objects or {})}


def prepare_load(
    path: PathOrFile, custom_objects: dict[str, Any] | None = None
) -> tuple[io.BytesIO, dict[str, Any]]:
    """Read and check an agent zip once: its bytes (to hand to SB3's ``load``) and the ``custom_objects``.

    The objects rebuild every pickled value of ``data`` (``custom_objects`` given here win and may
    cover the rest); every ``.pth`` entry is checked with ``torch.load(weights_only=True)``. Raises a
    ValueError naming the file (and the key or entry) for a pickled value it cannot rebuild, a tensor
    file that needs arbitrary unpickling, or a truncated or corrupted zip. Nothing is unpickled.
    """
    raw, name = _read(path)
    with _open_checked(raw, name) as archive:
        objects = _objects(archive, name, custom_objects)
        for entry in archive.namelist():
            if entry.endswith(".pth"):
                _load_pth(archive, entry, name, "cpu")
    return io.BytesIO(raw), objects


def custom_objects_for(path: PathOrFile, custom_objects: dict[str, Any] | None = None) -> dict[str, Any]:
    """The ``custom_objects`` that let SB3's ``load`` read ``path`` without unpickling (see :func:`prepare_load`)."""
    return prepare_load(path, custom_objects)[1]


def safe_load_data(
    path: PathOrFile, custom_objects: dict[str, Any] | None = None, device: torch.device | str = "cpu"
) -> tuple[dict[str, Any], dict[str, Any], Any]:
    """``(data, params, pytorch_variables)`` like SB3's ``load_from_zip_file``, without any unpickling."""
    raw, name = _read(path)
    with _open_checked(raw, name) as archive:
        objects = _objects(archive, name, custom_objects)
        data = {k: objects.get(k, v) for k, v in _parse_json(archive, "data", name).items()}
        params: dict[str, Any] = {}
        pytorch_variables = None
        for entry in archive.namelist():
            if not entry.endswith(".pth"):
                continue
            value = _load_pth(archive, entry, name, device)
            if entry in ("pytorch_variables.pth", "tensors.pth"):
                pytorch_variables = value
            else:
                params[entry[: -len(".pth")]] = value
    return data, params, pytorch_variables


__all__ = [
    "FORMAT",
    "RULES",
    "SAFE_ENTRY",
    "UnsafeSaveWarning",
    "Unsupported",
    "check_readable_zip",
    "custom_objects_for",
    "prepare_load",
    "safe_load_data",
    "safe_save_extras",
    "serialized_keys",
    "space_from_json",
    "space_to_json",
    "write_safe_zip",
]
