"""The package's layers, read from the source: no import circle, and no layer imports one above it.

Layers, low to high: ``wrappers`` (the envs) and ``zoo_configs`` (data) < ``vmbrl3_sb3.common`` (files, signals,
zoo, presets, checks) < ``vmbrl3_sb3.nets`` < ``vmbrl3_sb3.agent`` and ``wrappers.encoder`` (a pretrained encoder
as a gym wrapper) < ``vmbrl3_sb3.pretraining`` < ``vmbrl3_sb3.app`` < the ``vmbrl3_sb3`` package itself (its
``__init__`` and the old module paths). Every import counts, also those inside functions.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("vmbrl3_sb3", "wrappers", "zoo_configs")
#: Module prefix -> layer; the longest prefix that matches a module names its layer.
LAYERS = {
    "wrappers": 0, "zoo_configs": 0,
    "vmbrl3_sb3.common": 1,
    "vmbrl3_sb3.nets": 2,
    "vmbrl3_sb3.agent": 3, "wrappers.encoder": 3,
    "vmbrl3_sb3.pretraining": 4,
    "vmbrl3_sb3.app": 5,
    "vmbrl3_sb3": 6,
}


def modules(root: Path, packages: tuple[str, ...] = PACKAGES) -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` file of ``packages`` under ``root``."""
    found = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def imports(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The modules of ``known`` that module ``name`` (file ``path``) imports, anywhere in the file."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base for alias in node.names]
        else:
            continue
        for target in targets:
            while target and target not in known:  # ``import a.b.c`` of a name inside a module: its module
                target = target.rpartition(".")[0]
            if target and target != name:
                out.add(target)
    return out


def graph(root: Path = ROOT, packages: tuple[str, ...] = PACKAGES) -> dict[str, set[str]]:
    known = modules(root, packages)
    return {name: imports(name, path, known) for name, path in known.items()}


def layer(name: str, layers: dict[str, int] = LAYERS) -> int:
    prefix = max((p for p in layers if name == p or name.startswith(p + ".")), key=len)
    return layers[prefix]


def upward(edges: dict[str, set[str]], layers: dict[str, int] = LAYERS) -> list[str]:
    """``importer -> imported`` for each import of a higher layer."""
    return sorted(f"{a} -> {b}" for a, targets in edges.items() for b in targets
                  if layer(b, layers) > layer(a, layers))


def circles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Each import circle once, as the modules along it (Tarjan's strongly connected components)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        for nxt in sorted(edges.get(node, ())):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(edges):
        if node not in index:
            visit(node)
    return found


def test_no_import_circle():
    assert circles(graph()) == []


def test_no_layer_imports_one_above_it():
    assert upward(graph()) == []


def test_every_module_has_a_layer_and_the_layers_are_folders():
    names = modules(ROOT)
    assert all(layer(name) >= 0 for name in names)
    top = {name.split(".")[1] for name in names if name.startswith("vmbrl3_sb3.") and name.count(".") >= 1}
    assert {"common", "nets", "agent", "pretraining", "app"} <= top
    flat = sorted(n for n in names if n.count(".") == 1 and n.startswith("vmbrl3_sb3.") and not n.endswith("_old_paths")
                  and n.split(".")[1] not in {"common", "nets", "agent", "pretraining", "app"})
    assert flat == [], f"modules outside the layers' folders: {flat}"


def test_the_checks_find_a_circle_and_an_upward_import(tmp_path):
    for name, text in {"pkg/__init__.py": "", "pkg/low/__init__.py": "", "pkg/high/__init__.py": "",
                       "pkg/low/a.py": "def f():\n    from pkg.high import b\n",
                       "pkg/high/b.py": "from ..low import a\n"}.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    edges = graph(tmp_path, ("pkg",))
    assert circles(edges) == [["pkg.high.b", "pkg.low.a"]]
    assert upward(edges, {"pkg": 9, "pkg.low": 0, "pkg.high": 1}) == ["pkg.low.a -> pkg.high.b"]
