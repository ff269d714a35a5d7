"""The zoo: hyperparameters per env id (``zoo_configs/vmbrl3.yml``) and named pre-trained checkpoints
(``zoo_configs/pretrained.yml``).

``zoo_configs`` is a package of its own, installed with ``vmbrl3_sb3`` (its YAML and safetensors files are
package data), so the zoo is there in a wheel install as in a checkout. A checkpoint name resolves, in order,
to the local cache (``$VMBRL3_HOME``, default ``~/.cache/vmbrl3``), then to the file shipped in
``zoo_configs/pretrained/``, then to its ``url`` (downloaded once into the cache). Every file is checked
against the registry's sha256 before use.
"""

from __future__ import annotations

import hashlib
import importlib.resources
import os
import warnings
from collections.abc import Mapping
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any

import yaml

from vmbrl3_sb3.common.download import DownloadError, download

ZOO_DIR = Path(str(importlib.resources.files("zoo_configs")))
"""The installed ``zoo_configs`` package folder (a plain folder: wheels install unzipped)."""


def zoo_dir() -> Path:
    """The folder holding ``vmbrl3.yml`` and ``pretrained.yml`` (override with ``$VMBRL3_ZOO``)."""
    return Path(os.environ.get("VMBRL3_ZOO", ZOO_DIR))


def cache_dir() -> Path:
    """``$VMBRL3_HOME`` or ``~/.cache/vmbrl3``: where downloaded checkpoints live."""
    return Path(os.environ.get("VMBRL3_HOME", Path.home() / ".cache" / "vmbrl3"))


def _read_yaml(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise FileNotFoundError(f"zoo file {path} is missing; set $VMBRL3_ZOO to a folder holding it")
    with open(path) as f:
        data = yaml.safe_load(f) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{path} must hold a mapping at the top level")
    return data


# -- hyperparameters ---------------------------------------------------------------------------------
def env_group(env_id: str) -> str | None:
    """``dmc`` for ``DMC-*`` ids, ``metaworld`` for ``MW-*`` ids."""
    if env_id.startswith("DMC-"):
        return "dmc"
    if env_id.startswith("MW-"):
        return "metaworld"
    return None


def hyperparams_table() -> dict[str, Any]:
    """``vmbrl3.yml`` as it is: ``default``, the groups and the env ids' own entries."""
    return _read_yaml(zoo_dir() / "vmbrl3.yml")


def hyperparams(env_id: str) -> dict[str, Any]:
    """``default``, then the env's group, then the env id's own entry of ``vmbrl3.yml``, merged.

    ``pretrained`` may be a name or a mapping from size preset to name (the checkpoint of each preset).
    """
    table = _read_yaml(zoo_dir() / "vmbrl3.yml")
    merged: dict[str, Any] = {}
    for key in ("default", env_group(env_id), env_id):
        if key is not None:
            merged.update(table.get(key) or {})
    return merged


def is_none(value: Any) -> bool:
    """``None``, or the string ``none`` in any case (as YAML files and ``-p pretrained=none`` spell it)."""
    return value is None or (isinstance(value, str) and value.strip().lower() == "none")


def zoo_arguments(env_id: str, explicit: Mapping[str, Any], defaults: Mapping[str, Any]) -> dict[str, Any]:
    """The agent's arguments for ``env_id``: the zoo's (:func:`hyperparams`), then ``explicit``, which win.

    ``defaults`` are the agent's own (:meth:`VMBRL3.defaults <vmbrl3_sb3.agent.vmbrl3.VMBRL3.defaults>`), for the
    ``size`` and ``variant`` neither the zoo nor ``explicit`` give; they are not merged in.

    The one merge of the zoo with a user's arguments (``VMBRL3(env_id, ...)``, ``VMBRL3.from_zoo`` and
    ``vmbrl3 train`` all come here). The zoo's ``pretrained`` is taken for the final ``size`` when it maps
    presets to names (a preset it does not name gets none), ``none`` means no checkpoint, and
    ``variant="scratch"`` drops the zoo's checkpoint. A ``vmbrl3`` variant left without pre-trained weights
    trains from scratch, so it is recorded as ``scratch`` (with a warning), as its results are.
    """
    zoo = hyperparams(env_id)
    merged = {**zoo, **explicit}
    pretrained = merged.get("pretrained")
    if "pretrained" not in explicit:
        if isinstance(pretrained, Mapping):
            pretrained = pretrained.get(merged.get("size", defaults["size"]))
        if merged.get("variant") == "scratch":
            pretrained = None
    merged["pretrained"] = None if is_none(pretrained) else pretrained
    if merged.get("variant", defaults["variant"]) == "vmbrl3" and merged["pretrained"] is None:
        warnings.warn(no_pretrained_warning(f"{env_id} (size {merged.get('size', defaults['size'])!r})"), stacklevel=3)
        merged["variant"] = "scratch"
    return merged


def no_pretrained_warning(what: str) -> str:
    """The warning for a ``vmbrl3`` agent that got no pre-trained checkpoint (it trains from scratch)."""
    return (f"no pre-trained checkpoint for {what}: VMBRL3 trains from scratch and is recorded as "
            "variant 'scratch'; pass pretrained=NAME|PATH (vmbrl3 zoo list) for the stacked, pre-trained model")


# -- pre-trained checkpoints -------------------------------------------------------------------------
def registry() -> dict[str, dict[str, Any]]:
    """The entries of ``pretrained.yml`` by name."""
    path = zoo_dir() / "pretrained.yml"
    return _read_yaml(path) if path.is_file() else {}


def sha256_of(path: str | Path) -> str:
    """The hex sha256 of a file, read 1 MiB at a time."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def build_hint(entry: dict[str, Any]) -> str:
    """The registry entry's commands that rebuild its checkpoint, one indented line each."""
    commands = entry.get("commands") or []
    return "\n".join(f"  {c}" for c in commands) or "  (the registry gives no command)"


def _verified(path: Path, entry: dict[str, Any], name: str) -> Path:
    expected = entry.get("sha256")
    actual = sha256_of(path)
    if expected and actual != expected:
        raise ValueError(
            f"pre-trained checkpoint {name!r} at {path} has sha256 {actual}, but the registry says {expected}: "
            f"refusing to load it. Delete the file and rebuild it with:\n{build_hint(entry)}"
        )
    return path


def locate(name: str) -> Path | None:
    """Where a named checkpoint is (cache, then shipped), without downloading; None if nowhere."""
    entry = registry().get(name)
    if entry is None:
        return None
    for folder in (cache_dir() / "pretrained", zoo_dir() / "pretrained"):
        candidate = folder / entry["file"]
        if candidate.is_file():
            return candidate
    return None


def entry_file(name: str, entry: dict[str, Any]) -> str:
    """The entry's ``file``, checked to be a plain file name: a registry entry cannot reach outside the cache."""
    file = entry.get("file")
    plain = (isinstance(file, str) and file not in ("", ".", "..") and PurePosixPath(file).name == file
             and PureWindowsPath(file).name == file)
    if not plain:
        raise ValueError(f"zoo entry {name!r} has file {file!r}: it must be a plain file name (no folder, no '..', "
                         f"not absolute), as it is stored in {cache_dir() / 'pretrained'}; fix pretrained.yml")
    return file


def download_entry(name: str, entry: dict[str, Any], target: Path) -> Path:
    """Download the entry's ``url`` to ``target`` (atomic, sha256 and ``bytes`` checked before it is kept)."""
    if not entry.get("sha256"):
        raise ValueError(f"zoo entry {name!r} has a url but no sha256: a download cannot be verified; add its sha256")
    try:
        return download(str(entry["url"]), target, sha256=str(entry["sha256"]), size=entry.get("bytes"))
    except DownloadError as err:
        raise DownloadError(f"pre-trained checkpoint {name!r}: {err}") from err


def resolve_pretrained(name_or_path: str | Path) -> Path:
    """A path to a verified checkpoint file for a registry name (or an existing path, as it is)."""
    path = Path(name_or_path)
    if path.suffix == ".safetensors" or path.is_file():
        if not path.is_file():
            raise FileNotFoundError(f"pre-trained checkpoint {path} does not exist")
        return path
    name = str(name_or_path)
    entries = registry()
    if name not in entries:
        known = ", ".join(sorted(entries)) or "(none)"
        raise ValueError(f"unknown pre-trained checkpoint {name!r}; the zoo knows: {known}. "
                         "Pass a registry name or a path to a .safetensors file.")
    entry = entries[name]
    file_name = entry_file(name, entry)
    found = locate(name)
    if found is not None:
        return _verified(found, entry, name)
    url = entry.get("url")
    if url:
        return download_entry(name, entry, cache_dir() / "pretrained" / file_name)
    raise FileNotFoundError(
        f"pre-trained checkpoint {name!r} ({entry['file']}) is not in {cache_dir() / 'pretrained'} nor shipped in "
        f"{zoo_dir() / 'pretrained'}, and has no url. Build it with:\n{build_hint(entry)}"
    )
