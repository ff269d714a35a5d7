"""The module paths from before the layers (``vmbrl3_sb3.vmbrl3``, ``vmbrl3_sb3.cli``, ...), kept importable.

Files written before name them: benchmark ledgers and ``pretrain.json`` record ``python -m vmbrl3_sb3.cli`` and
``python -m vmbrl3_sb3.pretrain``, scripts import ``vmbrl3_sb3.image_callback``. An old name imports as the very
module of its new path (one module object: ``isinstance`` and ``monkeypatch`` agree), and ``python -m OLD`` runs
the new module. Saved agent zips name the policy's old module too: :mod:`vmbrl3_sb3.agent.safe_zip` accepts it.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
from types import CodeType, ModuleType

#: Old module path -> its path in the layers.
OLD_PATHS: dict[str, str] = {
    f"vmbrl3_sb3.{name}": f"vmbrl3_sb3.{layer}.{name}"
    for layer, names in {
        "common": ("io", "stopping", "bounded_zip", "download", "zoo", "presets", "checkpoint", "images",
                   "validation"),
        "nets": ("mae_image",),
        "agent": ("vmbrl3", "policies", "world_model", "behavior", "buffers", "safe_zip", "health", "allocator",
                  "image_callback", "imagine"),
        "pretraining": ("collect", "data", "pretrain", "pretrain_data"),
        "app": ("cli", "training", "resume", "run_folder", "evaluation", "plotting", "aggregate", "hyperparams",
                "envs", "video", "hub", "rl_zoo", "zoo_commands"),
    }.items()
    for name in names
}


class OldPathFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds an old module path and loads it as its new module (``get_code`` serves ``python -m``)."""

    def find_spec(self, fullname: str, path: object = None, target: ModuleType | None = None
                  ) -> importlib.machinery.ModuleSpec | None:
        new = OLD_PATHS.get(fullname)
        if new is None:
            return None
        found = importlib.util.find_spec(new)
        return importlib.util.spec_from_file_location(fullname, found.origin, loader=self) if found else None

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        return importlib.import_module(OLD_PATHS[spec.name])

    def exec_module(self, module: ModuleType) -> None:
        """Nothing: the new module ran when :meth:`create_module` imported it."""

    def get_code(self, fullname: str) -> CodeType | None:
        new = OLD_PATHS[fullname]
        return importlib.util.find_spec(new).loader.get_code(new)


def install() -> None:
    """Add the finder once, after the path finders (a module at an old path, were one there, wins)."""
    if not any(isinstance(finder, OldPathFinder) for finder in sys.meta_path):
        sys.meta_path.append(OldPathFinder())
