"""The shape of the code, from the AST of every module: imports run downhill only (shared/ at the bottom;
stations/ and services/ above it, never importing each other; linecal/ above them; bench/ on top), no module
imports itself round a circle (lazy imports inside functions count too: they hide a loop, they do not break
it), no file outside tests/ and bench/ is over 500 lines and no class over 300, and every pydantic model is
frozen and strict through the one base, ``shared.frozen.Frozen``."""

from __future__ import annotations

import ast
import functools
from collections.abc import Iterator
from pathlib import Path

import pytest

#: One xdist worker parses every module (the trees are cached for the module's tests), not each worker.
pytestmark = pytest.mark.xdist_group("layers")

ROOT = Path(__file__).parents[1]
PACKAGES = ("shared", "stations", "services", "linecal", "bench")
#: What each top-level package may import of the others (itself always).
ALLOWED: dict[str, frozenset[str]] = {
    "shared": frozenset(),
    "stations": frozenset({"shared"}),
    "services": frozenset({"shared"}),
    "linecal": frozenset({"shared", "stations", "services"}),
    "bench": frozenset({"shared", "stations", "services", "linecal", "tests"}),
}
MAX_FILE_LINES = 500
MAX_CLASS_LINES = 300


def _modules() -> dict[str, Path]:
    out: dict[str, Path] = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = _modules()


@functools.cache
def _tree(path: Path) -> ast.Module:
    return ast.parse(path.read_text(encoding="utf-8"))


def _imported(path: Path, name: str) -> Iterator[tuple[int, str]]:
    """Every module ``path`` (module ``name``) imports, anywhere in it, with the line."""
    tree = _tree(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*up, base] if base else up)
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                yield node.lineno, sub if sub in MODULES else base


def _ours(target: str) -> str | None:
    """The module of ours that ``target`` names (its closest enclosing one), or None for another package."""
    while target and target not in MODULES:
        target = target.rpartition(".")[0]
    return target or None


def _edges() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {name: set() for name in MODULES}
    for name, path in MODULES.items():
        for _, target in _imported(path, name):
            mod = _ours(target)
            if mod is not None and mod != name:
                graph[name].add(mod)
    return graph


def test_imports_run_downhill() -> None:
    uphill = []
    for name, path in MODULES.items():
        layer = name.split(".")[0]
        for line, target in _imported(path, name):
            top = target.split(".")[0]
            if top in ALLOWED and top != layer and top not in ALLOWED[layer]:
                uphill.append(f"{path.relative_to(ROOT)}:{line} imports {target}")
            if top == "tests" and layer != "bench":
                uphill.append(f"{path.relative_to(ROOT)}:{line} imports {target}")
    assert not uphill, "imports from a lower layer to a higher one (or sideways):\n" + "\n".join(sorted(set(uphill)))


def test_no_circle_of_imports() -> None:
    graph = _edges()
    circles: list[list[str]] = []
    state: dict[str, int] = {}  # 1 on the path, 2 done
    path: list[str] = []

    def visit(node: str) -> None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                circles.append([*path[path.index(nxt):], nxt])
            elif nxt not in state:
                visit(nxt)
        path.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node)
    assert not circles, "circles of imports:\n" + "\n".join(" -> ".join(c) for c in circles)


def test_files_and_classes_are_small() -> None:
    big = []
    for name, path in MODULES.items():
        if name.startswith("bench"):
            continue
        lines = len(path.read_text(encoding="utf-8").splitlines())
        if lines > MAX_FILE_LINES:
            big.append(f"{path.relative_to(ROOT)}: {lines} lines (at most {MAX_FILE_LINES})")
        for node in ast.walk(_tree(path)):
            if isinstance(node, ast.ClassDef) and node.end_lineno is not None:
                size = node.end_lineno - node.lineno + 1
                if size > MAX_CLASS_LINES:
                    big.append(f"{path.relative_to(ROOT)}: class {node.name} {size} lines (at most "
                               f"{MAX_CLASS_LINES})")
    assert not big, "\n".join(big)


def test_models_derive_from_the_one_frozen_base() -> None:
    # a class on pydantic's BaseModel itself is a second, private copy of shared.frozen.Frozen (or a model
    # that may change after it is made, or take a field nobody declared)
    private = []
    for name, path in MODULES.items():
        if name == "shared.frozen":
            continue
        for node in ast.walk(_tree(path)):
            if isinstance(node, ast.ClassDef) and any(ast.unparse(b).split(".")[-1] == "BaseModel"
                                                      for b in node.bases):
                private.append(f"{path.relative_to(ROOT)}:{node.lineno}: class {node.name}")
    assert not private, "models on BaseModel instead of shared.frozen.Frozen:\n" + "\n".join(private)


def test_the_checks_see_every_package() -> None:
    # an import graph of nothing passes every check: make sure the modules were found
    assert {name.split(".")[0] for name in MODULES} == set(PACKAGES)
    assert "stations.agent" in MODULES and "shared.batch" in MODULES
