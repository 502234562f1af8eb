"""The import contract: one-way layers and no file-level import cycles.

Every module of the project is parsed (imports inside functions and ``TYPE_CHECKING`` blocks
included) and its imports of project modules are resolved to files. The layers, bottom up::

    mavkit                      base: URLs, tlog, config reader, constants
    sitl_stub                   the world            (mavkit only)
    models (inference)          cnn, lstm, checkpoint (mavkit only)
    companion (below its CLI)   the board             (mavkit, models inference)
    lab, models.training        flights against the world (anything below the CLI)
    companion.cli, companion.commands   the CLI floor (anything)

``docs/architecture.md`` draws the same picture.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mavkit", "sitl_stub", "models", "companion", "lab")


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            out[_module_name(path)] = path
    return out


MODULES = _modules()


def _resolve(name: str) -> str | None:
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(name: str, path: Path) -> set[str]:
    """Project modules that ``name`` imports anywhere in its file."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
                pkg = pkg[:len(pkg) - (node.level - 1)]
                base = ".".join(pkg + ([base] if base else []))
            # "from pkg import mod" imports the submodule when there is one
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
        else:
            continue
        for t in targets:
            if t.split(".")[0] in PACKAGES:
                r = _resolve(t)
                if r is not None and r != name:
                    found.add(r)
    return found


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def _layer(name: str) -> str:
    top = name.split(".")[0]
    if top == "companion" and (name in ("companion.cli", "companion.__main__") or name.startswith("companion.commands")):
        return "cli"
    if top == "models":
        return "training" if name.startswith("models.training") else "inference"
    return top


#: What each layer may import besides itself.
ALLOWED = {
    "mavkit": set(),
    "sitl_stub": {"mavkit"},
    "inference": {"mavkit"},
    "companion": {"mavkit", "inference"},
    "lab": {"mavkit", "sitl_stub", "inference", "companion", "training"},
    "training": {"mavkit", "sitl_stub", "inference", "companion", "lab"},
    "cli": {"mavkit", "sitl_stub", "inference", "companion", "lab", "training"},
}


def test_the_project_is_found() -> None:
    # A contract over nothing would pass: check the parser sees the layers.
    layers = {_layer(n) for n in MODULES}
    assert layers == set(ALLOWED), layers
    assert len(MODULES) > 50


@pytest.mark.parametrize("layer", sorted(ALLOWED))
def test_no_layer_imports_above_itself(layer: str) -> None:
    bad = sorted(f"{a} -> {b}" for a, targets in GRAPH.items() if _layer(a) == layer
                 for b in targets if _layer(b) != layer and _layer(b) not in ALLOWED[layer])
    assert not bad, "forbidden imports:\n" + "\n".join(bad)


def test_no_file_level_import_cycle() -> None:
    # Tarjan's strongly connected components over the file graph; any component with more
    # than one file (or a file importing itself) is a cycle.
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in GRAPH[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(GRAPH):
        if v not in index:
            visit(v)
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_package_inits_do_not_hide_upward_imports() -> None:
    # An __init__ re-export would let a layer reach upward through a package name.
    graph = defaultdict(set)
    for a, targets in GRAPH.items():
        if a.count(".") == 0:
            graph[a] |= targets
    for pkg, targets in graph.items():
        assert all(_layer(t) in ALLOWED[_layer(pkg)] | {_layer(pkg)} for t in targets), (pkg, targets)


def test_no_code_cites_files_outside_the_repository() -> None:
    # The project carries its own documents; code refers to docs/ inside the repository only.
    outside = ("PX4_INTERFACE.md", "DESIGN.md", "../shared")
    hits = [f"{p.relative_to(ROOT)}: {word}" for p in MODULES.values()
            for word in outside if word in p.read_text(encoding="utf-8")]
    assert not hits, hits


def test_every_kernel_is_compiled_through_the_one_decorator() -> None:
    # mavkit.jit.kernel fixes the compile options (cache, IEEE division); a module calling numba's
    # njit itself would compile with other options (and numba's zero-divisor check) unnoticed.
    direct = []
    for name, path in MODULES.items():
        if name == "mavkit.jit":
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.module == "numba":
                direct += [f"{name}: from numba import {a.name}" for a in node.names if a.name in ("njit", "jit")]
            elif isinstance(node, ast.Attribute) and node.attr in ("njit", "jit") and \
                    isinstance(node.value, ast.Name) and node.value.id == "numba":
                direct.append(f"{name}: numba.{node.attr}")
    assert not direct, direct
    users = [n for n, p in MODULES.items() if "from mavkit.jit import kernel" in p.read_text(encoding="utf-8")]
    assert len(users) >= 10, users  # the contract is over the project's kernels, not over nothing
