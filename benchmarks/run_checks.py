"""Integrity checks of a ``vmbrl3 train`` run folder, read from its files while no process writes them: every file
parses, ``latest.json`` names a complete checkpoint, ``progress.csv``'s steps. The soak (:mod:`benchmarks.soak`)
runs them after each SIGKILL and at the end.
"""

from __future__ import annotations

import csv
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import yaml

STEP_KEY = "time/total_timesteps"
PNG_END = b"IEND\xaeB`\x82"


def _json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def checkpoint_step(run_dir: Path) -> int | None:
    """The step ``checkpoints/latest.json`` names, or None."""
    pointer = _json(run_dir / "checkpoints" / "latest.json")
    return int(pointer["num_timesteps"]) if isinstance(pointer, dict) and "num_timesteps" in pointer else None


def checkpoint_fill(run_dir: Path) -> int | None:
    """Frames in the newest checkpoint's replay buffer (its ``written`` counters, capped at the capacity)."""
    pointer = _json(run_dir / "checkpoints" / "latest.json")
    if not isinstance(pointer, dict):
        return None
    try:
        with np.load(run_dir / "checkpoints" / pointer["dir"] / "replay.npz", allow_pickle=False) as data:
            meta = json.loads(bytes(data["meta"]).decode())
            return int(np.minimum(data["written"], meta["capacity"]).sum())
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError):
        return None  # pruned or replaced while reading


def csv_steps(run_dir: Path) -> list[int]:
    """``time/total_timesteps`` of the complete rows of ``progress.csv``."""
    try:
        with open(run_dir / "progress.csv", newline="") as f:
            rows = list(csv.reader(f))
    except OSError:
        return []
    if not rows or STEP_KEY not in rows[0]:
        return []
    col, steps = rows[0].index(STEP_KEY), []
    for row in rows[1:]:
        if len(row) == len(rows[0]) and row[col]:
            try:
                steps.append(int(float(row[col])))
            except ValueError:
                pass
    return steps


def resumed_list(run_dir: Path) -> list[dict[str, Any]] | None:
    try:
        config = yaml.safe_load((run_dir / "config.yml").read_text())
    except (OSError, yaml.YAMLError):
        return None
    return list(config.get("resumed") or []) if isinstance(config, dict) else None


def check_files(run_dir: Path, partial_csv_ok: bool) -> dict[str, Any]:
    """Parse every file of a run folder (the process must not be running).

    ``.zip``: ``testzip`` (every CRC); ``.npz``: every array loaded without pickle; ``.json``, ``.yml``: parsed;
    ``.csv``: every row as long as the header (with ``partial_csv_ok`` the last row may be cut short: a kill
    during a write; the resume drops the rows after the checkpoint); ``.png``: signature and end chunk. Temp files
    of atomic writes (``.<name>.<hex>.tmp``) are listed, never read; tensorboard event files are not checked.
    ``latest.json`` must name a checkpoint folder holding its files.
    """
    problems, temp, notes, checked, unchecked = [], [], [], 0, []
    for path in sorted(p for p in run_dir.rglob("*") if p.is_file()):
        rel, name = str(path.relative_to(run_dir)), path.name
        if name.startswith(".") and name.endswith(".tmp"):
            temp.append(rel)
            continue
        try:
            if name.endswith(".zip"):
                with zipfile.ZipFile(path) as zf:
                    bad = zf.testzip()
                if bad is not None:
                    problems.append(f"{rel}: bad CRC in member {bad}")
            elif name.endswith(".npz"):
                with np.load(path, allow_pickle=False) as data:
                    for key in data.files:
                        data[key]
            elif name.endswith(".json"):
                json.loads(path.read_text())
            elif name.endswith((".yml", ".yaml")):
                if yaml.safe_load(path.read_text()) is None:
                    problems.append(f"{rel}: empty YAML")
            elif name.endswith(".csv"):
                text = path.read_text()
                rows = list(csv.reader(text.splitlines()))
                bad_rows = [i for i, row in enumerate(rows[1:], 1) if len(row) != len(rows[0])]
                if bad_rows == [len(rows) - 1] and partial_csv_ok and not text.endswith("\n"):
                    notes.append(f"{rel}: last row cut short by the kill")
                elif bad_rows:
                    problems.append(f"{rel}: rows {bad_rows[:5]} do not match the header's {len(rows[0])} fields")
            elif name.endswith(".png"):
                data = path.read_bytes()
                if not (data.startswith(b"\x89PNG\r\n\x1a\n") and data.endswith(PNG_END)):
                    problems.append(f"{rel}: not a complete PNG")
            else:
                unchecked.append(rel)
                continue
            checked += 1
        except Exception as err:  # noqa: BLE001 (any failure to parse is what this check reports)
            problems.append(f"{rel}: {type(err).__name__}: {err}")
    pointer = _json(run_dir / "checkpoints" / "latest.json")
    if pointer is not None:
        folder = run_dir / "checkpoints" / str(pointer.get("dir"))
        missing = [f for f in pointer.get("files", []) if not (folder / f).is_file()]
        if missing:
            problems.append(f"checkpoints/latest.json names {folder.name}, which lacks {missing}")
    return {
        "ok": not problems,
        "files_checked": checked,
        "problems": problems,
        "temp_files": temp,
        "notes": notes,
        "unchecked": sorted({Path(u).name.split(".")[0] + "..." if "tfevents" in u else u for u in unchecked}),
    }


def monotonic_steps(steps: list[int]) -> bool:
    return all(b >= a for a, b in zip(steps, steps[1:], strict=False))
