"""Data flows one way: maps -> raycast -> models -> filters -> experiments. Every gbptorch
module imports only gbptorch packages of a strictly lower layer (or its own package)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "gbptorch"

#: package (or top-level module) -> layer
LAYERS = {
    "_jit": 0, "geometry": 0, "threads": 0, "validation": 0,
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


def _package(path: Path) -> str:
    rel = path.relative_to(ROOT)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        out |= {n.split(".")[1] for n in names if n.startswith("gbptorch.")}
    return out


MODULES = sorted(p for p in ROOT.rglob("*.py") if p != ROOT / "__init__.py")


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(ROOT)))
def test_imports_go_down_the_layers(path):
    pkg = _package(path)
    assert pkg in LAYERS, f"{pkg!r} has no layer: add it to LAYERS in {Path(__file__).name}"
    bad = sorted(dep for dep in _imports(path) - {pkg} if LAYERS.get(dep, 99) >= LAYERS[pkg])
    assert not bad, f"{path.relative_to(ROOT)} (layer {LAYERS[pkg]}) imports higher or equal layers: {bad}"


def test_the_check_catches_an_upward_import(tmp_path):
    """The parser sees an upward import (so the test above can fail)."""
    f = tmp_path / "m.py"
    f.write_text("from gbptorch.experiments.common import build_model\nimport gbptorch.filters.particle\n")
    assert _imports(f) == {"experiments", "filters"}
