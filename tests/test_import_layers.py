"""The layers of docs/design.md ("Layout"): estimators/ <- reference/ <- service/ <- clients/, imports pointing down.

Reads every module's syntax tree (nothing is imported): a module of a lower layer never imports one of a
higher layer, at module level or inside a function, and the module-level imports (``if TYPE_CHECKING:``
blocks left out: they never run) form no cycle (strongly connected components, scipy.sparse.csgraph).
"""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

ROOT = Path(__file__).resolve().parents[1]
LAYERS = {"estimators": 0, "reference": 1, "service": 2, "clients": 3}


def _modules() -> dict[str, Path]:
    mods: dict[str, Path] = {}
    for pkg in LAYERS:
        for f in (ROOT / pkg).rglob("*.py"):
            parts = list(f.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = f
    return mods


MODULES = _modules()


def _owner(name: str) -> str | None:
    """The project module ``name`` refers to (a module, or a name inside one), None outside the project."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _targets(mod: str, node: ast.Import | ast.ImportFrom) -> list[str]:
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    base = mod.split(".")
    if MODULES[mod].name != "__init__.py":
        base = base[:-1]
    if node.level:
        base = base[: len(base) - (node.level - 1)]
        target = ".".join(base + ([node.module] if node.module else []))
    else:
        target = node.module or ""
    return [f"{target}.{a.name}" if f"{target}.{a.name}" in MODULES else target for a in node.names]


def _imports(mod: str) -> list[tuple[str, int, bool]]:
    """(imported project module, line, module level and run) of every import statement of ``mod``."""
    tree = ast.parse(MODULES[mod].read_text(encoding="utf-8"), filename=str(MODULES[mod]))
    top: set[int] = set()

    def visit(body: list[ast.stmt]) -> None:
        for n in body:
            if isinstance(n, ast.If):
                if "TYPE_CHECKING" not in ast.unparse(n.test):
                    visit(n.body)
                visit(n.orelse)
            elif isinstance(n, ast.Try):
                visit(n.body)
                for h in n.handlers:
                    visit(h.body)
                visit(n.orelse)
                visit(n.finalbody)
            elif isinstance(n, (ast.Import, ast.ImportFrom)):
                top.add(id(n))

    visit(tree.body)
    out = []
    for n in ast.walk(tree):
        if isinstance(n, (ast.Import, ast.ImportFrom)):
            for t in _targets(mod, n):
                o = _owner(t)
                if o is not None and o != mod:
                    out.append((o, n.lineno, id(n) in top))
    return out


def _layer(mod: str) -> int:
    return LAYERS[mod.split(".")[0]]


def test_the_checker_sees_the_known_edges() -> None:
    """The walk resolves relative imports and names inside modules (else the tests below could not fail)."""
    edges = {o for o, _, top in _imports("service.scoring") if top}
    assert {"service.scoring_refs", "service.scoring_report", "service.scoring_filter", "estimators.sequence"} <= edges
    lazy = {o for o, _, top in _imports("service.scoring") if not top}
    assert "service.plots" in lazy  # imported inside score_sequence
    assert len(MODULES) > 150


@pytest.mark.parametrize("layer", list(LAYERS))
def test_no_lower_layer_imports_a_higher_one(layer: str) -> None:
    bad = [
        f"{MODULES[m].relative_to(ROOT)}:{line} imports {o}"
        for m in MODULES if m.split(".")[0] == layer
        for o, line, _ in _imports(m) if _layer(o) > _layer(m)
    ]
    assert bad == [], f"imports must point down (docs/design.md, Layout): {bad}"


def test_module_level_imports_have_no_cycle() -> None:
    names = sorted(MODULES)
    index = {m: i for i, m in enumerate(names)}
    edges = {(index[m], index[o]) for m in names for o, _, top in _imports(m) if top}
    rows, cols = (np.array(x, dtype=np.int64) for x in zip(*edges))
    graph = coo_matrix((np.ones(rows.size), (rows, cols)), shape=(len(names), len(names)))
    _, label = connected_components(graph, directed=True, connection="strong")
    sizes = np.bincount(label)
    cycles = [[m for m in names if label[index[m]] == c] for c in np.flatnonzero(sizes > 1)]
    assert cycles == [], f"import cycles: {cycles}"
