"""The layout's rules on imports, read from the source with ``ast`` (nothing is imported to check them).

Every module file of ``b23d`` and ``viz`` is parsed and each import statement resolved to the modules of
the two packages it names (relative imports included; ``from pkg import name`` counts as an import of
``pkg.name`` when that is a module, else of ``pkg``; importing ``a.b.c`` also runs ``a`` and ``a.b``, so
those packages count too, except the importer's own packages). An import is *module-level* when it runs
at import time or sits under ``if TYPE_CHECKING:`` at module level (type checkers and readers follow
those), and *lazy* when it is inside a function.

What is checked:

- module-level imports form no cycle: no module needs another one to be importable before itself;
- module-level and lazy imports together form no cycle either. A lazy import does not fail at import
  time, but it still makes two modules each depend on the other (``b23d.checkpoint`` and
  ``b23d.reference_import`` used to): a lazy import is there to defer a cost, never to hide a circle;
- ``b23d`` never imports ``viz``, ``rerun`` or ``viser``, not even inside a function;
- the viz packages import downwards only (``viz/__init__.py`` draws the order): ``viz.trace`` <
  ``viz.analysis`` < ``viz.rerun`` < ``viz.app`` < ``viz.cli``, and only ``viz.rerun`` and above may
  import rerun, only ``viz.app`` viser.
"""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("b23d", "viz")
# The viz packages from the bottom up; a module may import its own package and those before it. The
# modules directly under viz (viz.__main__ and the compatibility names) sit on top.
VIZ_LAYERS = ("viz.trace", "viz.analysis", "viz.rerun", "viz.app", "viz.cli")
# Who may import the front ends' libraries: the first layer that may, and those after it.
LIBRARY_FROM = {"rerun": "viz.rerun", "viser": "viz.app"}


@dataclass(frozen=True)
class Import:
    importer: str
    target: str  # a module of b23d / viz, or the top-level name of another library
    line: int
    lazy: bool  # inside a function


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    files = [path for package in PACKAGES for path in sorted((REPO / package).rglob("*.py"))]
    return {_module_name(path): path for path in files}


MODULES = _modules()


def _is_type_checking(test: ast.expr) -> bool:
    return ast.unparse(test) in ("TYPE_CHECKING", "typing.TYPE_CHECKING")


def _statements(tree: ast.Module):
    """(import statement, lazy) for every import of the file; module-level ``if TYPE_CHECKING`` counts as
    module-level, anything under a def or lambda as lazy."""

    def walk(node: ast.AST, lazy: bool):
        for child in ast.iter_child_nodes(node):
            inner = lazy or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda)
            if isinstance(child, ast.Import | ast.ImportFrom):
                yield child, inner
            yield from walk(child, inner)

    yield from walk(tree, False)


def _absolute(importer: str, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    is_package = MODULES[importer].name == "__init__.py"
    base = importer.split(".") if is_package else importer.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _resolve(name: str) -> str | None:
    """The module of b23d / viz that ``name`` (a module or a module's attribute) lives in."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _with_packages(importer: str, target: str) -> list[str]:
    """``target`` and the packages above it that importing it runs, but the importer's own."""
    parts = target.split(".")
    chain = [".".join(parts[:k]) for k in range(1, len(parts) + 1)]
    own = {".".join(importer.split(".")[:k]) for k in range(1, importer.count(".") + 2)}
    return [name for name in chain if name in MODULES and (name == target or name not in own)]


def _imports() -> list[Import]:
    found = []
    for importer, path in MODULES.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node, lazy in _statements(tree):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            else:
                module = _absolute(importer, node)
                # ``from pkg import name``: the submodule pkg.name when there is one, else pkg itself.
                subs = [f"{module}.{alias.name}" for alias in node.names]
                names = [sub for sub in subs if sub in MODULES]
                if len(names) < len(subs):
                    names.append(module)
            for name in names:
                top = name.split(".")[0]
                target = _resolve(name) if top in PACKAGES else top
                if target is None or target == importer:
                    continue
                for module in _with_packages(importer, target) if top in PACKAGES else [target]:
                    found.append(Import(importer, module, node.lineno, lazy))
    return found


IMPORTS = _imports()


def _cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the graph (its modules, the first repeated at the end), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(edges.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        path.pop()
        state[node] = 2
        return None

    for start in sorted(edges):
        if start not in state:
            found = visit(start)
            if found:
                return found
    return None


def _graph(lazy_too: bool) -> dict[str, set[str]]:
    edges: dict[str, set[str]] = {name: set() for name in MODULES}
    for item in IMPORTS:
        if item.target in MODULES and (lazy_too or not item.lazy):
            edges[item.importer].add(item.target)
    return edges


def _where(cycle: list[str], lazy_too: bool) -> str:
    lines = []
    for a, b in zip(cycle, cycle[1:], strict=False):
        item = next(i for i in IMPORTS if i.importer == a and i.target == b and (lazy_too or not i.lazy))
        where = f"{MODULES[a].relative_to(REPO)}:{item.line}" + (", lazy" if item.lazy else "")
        lines.append(f"  {a} -> {b} ({where})")
    return "\n".join(lines)


def test_the_walk_sees_the_whole_layout():
    # A guard on the checker itself: it found the packages' modules and the imports between them.
    assert {"b23d.checkpoint", "b23d.train", "viz.trace.trace", "viz.app.server", "viz.cli.record"} <= set(
        MODULES
    )
    assert any(i.importer == "b23d.checkpoint" and i.target == "b23d.reference_import" for i in IMPORTS)
    assert any(i.importer == "viz.rerun.record" and i.target == "rerun" and i.lazy for i in IMPORTS)


@pytest.mark.parametrize("lazy_too", [False, True], ids=["module-level", "module-level-and-lazy"])
def test_no_import_cycles(lazy_too):
    cycle = _cycle(_graph(lazy_too))
    assert cycle is None, "import cycle:\n" + _where(cycle, lazy_too)


def test_b23d_never_imports_the_viewers():
    offending = [
        f"{MODULES[i.importer].relative_to(REPO)}:{i.line} imports {i.target}"
        for i in IMPORTS
        if i.importer.split(".")[0] == "b23d" and i.target.split(".")[0] in ("viz", "rerun", "viser")
    ]
    assert not offending, "\n".join(offending)


def _layer(module: str) -> int:
    """Position in VIZ_LAYERS (b23d: -1; modules directly under viz: after the last layer)."""
    if module.split(".")[0] == "b23d":
        return -1
    for index, layer in enumerate(VIZ_LAYERS):
        if module == layer or module.startswith(layer + "."):
            return index
    return len(VIZ_LAYERS)


def test_viz_packages_import_downwards():
    offending = []
    for i in IMPORTS:
        if i.importer.split(".")[0] != "viz" or i.importer == "viz":
            continue
        if i.target in MODULES and i.target != "viz":
            allowed = _layer(i.target) <= _layer(i.importer)
        elif i.target in LIBRARY_FROM:
            allowed = _layer(i.importer) >= VIZ_LAYERS.index(LIBRARY_FROM[i.target])
        else:
            continue
        if not allowed:
            offending.append(f"{MODULES[i.importer].relative_to(REPO)}:{i.line} imports {i.target}")
    assert not offending, "\n".join(offending)


def test_the_names_users_typed_before_the_packages_still_work():
    # ``b23d train --callback viz.train_log:RerunTrainLogger`` and ``python -m viz.uncertainty_auroc``.
    old = importlib.import_module("viz.train_log").RerunTrainLogger
    assert old is importlib.import_module("viz.rerun.train_log").RerunTrainLogger
    done = subprocess.run(
        [sys.executable, "-m", "viz.uncertainty_auroc", "--help"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0 and "usage: python -m viz.uncertainty_auroc" in done.stdout, done.stderr
