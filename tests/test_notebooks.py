"""Every notebook under notebooks/ executes top to bottom without error (its cells assert; e2e
tier, about a minute for the two synthetic ones), and every notebook is stored stripped (no
outputs, no execution counts). The default tier checks that every code cell compiles and that
every name a notebook imports from gbptorch exists.

``real_log.ipynb`` tracks the Intel log (about 1.5 minutes on 2 cores, more when its ray-cast
and moment tables are not yet cached in ``outputs/cache``): it is marked slow and skips when the
shared data sets are absent (the notebook itself then prints a message and does nothing).
"""

from __future__ import annotations

import ast
import importlib
import importlib.util
import os
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOK_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
DATASETS_ENV = "GBPTORCH_DATASETS"


def _intel_present() -> bool:
    env = os.environ.get(DATASETS_ENV)
    root = Path(env).expanduser() if env else NOTEBOOK_DIR.parents[1] / "shared" / "datasets"
    return all((root / "intel" / f).exists() for f in ("intel-corrected.log.gz", "intel-odometry-raw.csv"))


#: notebooks that need more than the CPU and a minute: name -> pytest marks
SPECIAL = {
    "real_log.ipynb": [pytest.mark.slow,
                       pytest.mark.skipif(not _intel_present(),
                                          reason=f"shared data sets absent (set ${DATASETS_ENV})")],
}


def _execute(path: Path, tmp_path: Path):
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    return nb


def _outputs_text(nb) -> str:
    parts = []
    for c in nb.cells:
        if c.cell_type == "code":
            for o in c.get("outputs", []):
                parts.append(o.get("text", "") if o.output_type == "stream" else str(o.get("data", {}).get("text/plain", "")))
    return "".join(parts)


@pytest.mark.parametrize("path", [pytest.param(p, marks=SPECIAL.get(p.name, [pytest.mark.e2e]), id=p.name)
                                  for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path):
    nb = _execute(path, tmp_path)
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors
    if path.name == "real_log.ipynb":  # the data are there (else skipped): it must have really run
        assert "SKIPPED" not in _outputs_text(nb)
        assert "notebook ran in" in _outputs_text(nb)


def test_notebooks_exist_and_are_stripped():
    assert NOTEBOOKS, "notebooks/ holds no notebook"
    names = {p.name for p in NOTEBOOKS}
    assert {"quickstart.ipynb", "gbp_anatomy.ipynb", "real_log.ipynb"} <= names
    for path in NOTEBOOKS:
        nb = nbformat.read(path, as_version=4)
        nbformat.validate(nb)
        for i, c in enumerate(nb.cells):
            if c.cell_type != "code":
                continue
            assert not c.get("outputs"), f"{path.name}: cell {i} has outputs (strip them before committing)"
            assert c.get("execution_count") is None, f"{path.name}: cell {i} has an execution count"


def _code(cell) -> str:
    """A code cell's Python source: IPython magics and shell lines (``%``, ``!``) blanked."""
    return "\n".join("" if line.lstrip().startswith(("%", "!")) else line for line in cell.source.splitlines())


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_cells_compile_and_their_gbptorch_imports_exist(path):
    nb = nbformat.read(path, as_version=4)
    imported = 0
    for i, cell in enumerate(nb.cells):
        if cell.cell_type != "code":
            continue
        tree = ast.parse(_code(cell), filename=f"{path.name}[cell {i}]")  # a SyntaxError names the cell
        compile(tree, f"{path.name}[cell {i}]", "exec")
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "gbptorch":
                module = importlib.import_module(node.module)
                for alias in node.names:
                    assert alias.name == "*" or hasattr(module, alias.name) or importlib.util.find_spec(
                        f"{node.module}.{alias.name}") is not None, f"{path.name} cell {i}: {node.module}.{alias.name}"
                    imported += 1
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name.split(".")[0] == "gbptorch":
                        importlib.import_module(alias.name)
                        imported += 1
    assert imported, f"{path.name} imports nothing from gbptorch"
