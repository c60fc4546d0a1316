"""Data flows one way: maps -> raycast -> models -> filters -> experiments. Every gbptorch
module imports only gbptorch packages of a strictly lower layer (or its own package), and the
module import graph has no cycle.

Imports are read with ``ast`` at any depth: module level, inside functions and methods, under
``if`` / ``try`` (a function-local import hides a cycle from the interpreter until the function
runs, not from this test). Relative imports are resolved against the importing module's package.
"""

from __future__ import annotations

import ast
from functools import lru_cache
from pathlib import Path
from typing import Optional

import pytest

ROOT = Path(__file__).resolve().parents[1] / "gbptorch"

#: package (or top-level module) -> layer
LAYERS = {
    "_jit": 0, "geometry": 0, "validation": 0,
    "threads": 1,  # set_threads syncs Numba's thread count through _jit
    "motion": 1, "scans": 1,  # scans checks its range limits with validation
    "maps": 1, "gp": 1,
    "raycast": 2, "data": 2, "plotting": 2,
    "mapping": 3, "sim": 3,
    "world": 4,
    "sensor": 5, "models": 5, "testing": 5,
    "filters": 6,
    "experiments": 7,
    "report": 8,
}

#: the data flow the layers encode, lowest first
CHAIN = ("maps", "raycast", "models", "filters", "experiments")

#: Module import edges (importer, imported) that close a cycle and are still to be removed: each
#: names one remaining edge, and :func:`test_allowed_cycle_edges_still_exist` fails once it is
#: gone (remove the entry then). Nothing else may close a cycle.
ALLOWED_CYCLE_EDGES: set[tuple[str, str]] = set()


def _module_name(path: Path, root: Path = ROOT) -> str:
    """``gbptorch/a/b.py`` -> ``gbptorch.a.b``; a package's ``__init__.py`` -> the package."""
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _import_targets(path: Path, module: str) -> set[str]:
    """Every ``gbptorch...`` name the file imports, at any depth: ``import a.b`` gives ``a.b``,
    ``from a import b`` gives ``a.b`` (a submodule, or a name in ``a``: :func:`_resolve` decides),
    relative imports resolved against ``module``'s package."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")
                base_parts = parts[:len(parts) - node.level + 1]
                base = ".".join(base_parts + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            out |= {f"{base}.{a.name}" if a.name != "*" else base for a in node.names}
    return {n for n in out if n == "gbptorch" or n.startswith("gbptorch.")}


def _imports(path: Path) -> set[str]:
    """The gbptorch packages (or top-level modules) a file imports, at any depth."""
    module = _module_name(path) if ROOT in path.parents else "gbptorch._outside"
    return {n.split(".")[1] for n in _import_targets(path, module) if n != "gbptorch"}


MODULES = sorted(p for p in ROOT.rglob("*.py") if p != ROOT / "__init__.py")


@lru_cache(maxsize=None)
def _graph() -> dict[str, frozenset[str]]:
    """Module -> the gbptorch modules it imports (the package itself for a name defined in a
    package's ``__init__``), for every module of the package."""
    files = {_module_name(p): p for p in ROOT.rglob("*.py")}

    def resolve(name: str) -> Optional[str]:
        while name and name not in files:
            name = name.rpartition(".")[0]
        return name or None

    graph = {}
    for module, path in files.items():
        targets = {resolve(n) for n in _import_targets(path, module)}
        graph[module] = frozenset(t for t in targets if t is not None and t != module)
    return graph


def _cycles(graph: dict[str, frozenset[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative), each
    sorted; every import cycle lies within one."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in graph:
                    continue
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def _describe(graph: dict[str, frozenset[str]], comp: list[str]) -> str:
    members = set(comp)
    edges = [f"{a} -> {b}" for a in comp for b in sorted(graph[a] & members)]
    return "cycle among " + ", ".join(comp) + ": " + "; ".join(edges)


def _without_allowed(graph: dict[str, frozenset[str]]) -> dict[str, frozenset[str]]:
    return {m: frozenset(t for t in ts if (m, t) not in ALLOWED_CYCLE_EDGES) for m, ts in graph.items()}


# ------------------------------------------------------------------ layers
@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(ROOT)))
def test_imports_go_down_the_layers(path):
    pkg = _package(path)
    assert pkg in LAYERS, f"{pkg!r} has no layer: add it to LAYERS in {Path(__file__).name}"
    bad = sorted(dep for dep in _imports(path) - {pkg} if LAYERS.get(dep, 99) >= LAYERS[pkg])
    assert not bad, f"{path.relative_to(ROOT)} (layer {LAYERS[pkg]}) imports higher or equal layers: {bad}"


def _package(path: Path) -> str:
    rel = path.relative_to(ROOT)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def test_the_layers_follow_the_data_flow():
    """maps -> raycast -> models -> filters -> experiments: strictly increasing layers."""
    layers = [LAYERS[p] for p in CHAIN]
    assert layers == sorted(set(layers)), dict(zip(CHAIN, layers))


def test_no_module_imports_up_the_data_flow():
    """Along the chain no module imports a package later in it, through the module graph (every
    import, function-local and relative ones included)."""
    rank = {p: i for i, p in enumerate(CHAIN)}
    bad = []
    for module, targets in _graph().items():
        parts = module.split(".")
        src = rank.get(parts[1]) if len(parts) > 1 else None
        if src is None:
            continue
        for t in targets:
            tp = t.split(".")
            dst = rank.get(tp[1]) if len(tp) > 1 else None
            if dst is not None and dst > src:
                bad.append(f"{module} -> {t}")
    assert not bad, "imports up the data flow " + " -> ".join(CHAIN) + ": " + "; ".join(sorted(bad))


# ------------------------------------------------------------------ cycles
def test_the_module_graph_has_no_import_cycle():
    """No import cycle between gbptorch modules, function-local imports included (the edges in
    ALLOWED_CYCLE_EDGES aside)."""
    graph = _without_allowed(_graph())
    cycles = _cycles(graph)
    assert not cycles, "\n".join(_describe(graph, c) for c in cycles)


def test_allowed_cycle_edges_still_exist():
    """Every allowed edge is still an import (a removed one must leave the allow-list) and still
    closes a cycle (else it needs no exemption)."""
    graph = _graph()
    gone = sorted(f"{a} -> {b}" for a, b in ALLOWED_CYCLE_EDGES if b not in graph.get(a, ()))
    assert not gone, f"remove from ALLOWED_CYCLE_EDGES in {Path(__file__).name} (no longer imported): {gone}"
    in_cycle = {m for comp in _cycles(graph) for m in comp}
    idle = sorted(f"{a} -> {b}" for a, b in ALLOWED_CYCLE_EDGES if not {a, b} <= in_cycle)
    assert not idle, f"remove from ALLOWED_CYCLE_EDGES in {Path(__file__).name} (no longer in a cycle): {idle}"


# ------------------------------------------------------------------ the checks can fail
def test_the_check_catches_an_upward_import(tmp_path):
    """The parser sees an upward import (so the test above can fail)."""
    f = tmp_path / "m.py"
    f.write_text("from gbptorch.experiments.common import build_model\nimport gbptorch.filters.particle\n")
    assert _imports(f) == {"experiments", "filters"}


def test_the_parser_sees_function_local_and_relative_imports(tmp_path):
    pkg = tmp_path / "gbptorch" / "data"
    pkg.mkdir(parents=True)
    f = pkg / "a.py"
    f.write_text("import math\n\n\ndef g():\n    from gbptorch.data.b import x\n    if x:\n"
                 "        from .c import y\n        from .. import geometry\n    return y\n")
    assert _import_targets(f, _module_name(f, tmp_path / "gbptorch")) == {
        "gbptorch.data.b.x", "gbptorch.data.c.y", "gbptorch.geometry"}


def test_the_cycle_check_finds_a_hidden_cycle():
    graph = {"gbptorch.a": frozenset({"gbptorch.b"}), "gbptorch.b": frozenset({"gbptorch.c"}),
             "gbptorch.c": frozenset({"gbptorch.a"}), "gbptorch.d": frozenset({"gbptorch.a"})}
    assert _cycles(graph) == [["gbptorch.a", "gbptorch.b", "gbptorch.c"]]
    assert _cycles({**graph, "gbptorch.c": frozenset()}) == []
