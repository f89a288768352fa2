"""The notebooks run top to bottom without an error, and the committed copies carry outputs.

Each notebook is executed with nbclient (the `python3` kernel of ipykernel) in a temporary copy,
so the committed file is never modified; the kernel imports `difflight` / `fitting` from this
checkout (the repository root is put first on its PYTHONPATH). A failing cell raises
`nbclient.exceptions.CellExecutionError` naming the cell and its traceback.

To refresh the committed outputs after changing a notebook, execute it in place in a fresh
kernel (`cd notebooks && jupyter execute --inplace NAME.ipynb`, nbclient's command) and commit
the result.

Each notebook takes up to about a minute of CPU (mostly XLA compilation), so this file is the
slowest of the suite; the runs are not timed here (timings are reported by the notebooks).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK_DIR = ROOT / "notebooks"
NOTEBOOKS = ("01_lighting_model.ipynb", "02_shading_and_rasterisation.ipynb",
             "03_fit_material.ipynb", "04_accuracy_vs_time.ipynb")
HELPERS = ("_nbutil.py",)
CELL_TIMEOUT_S = 600          # a guard against a hung kernel, not a speed target
MAX_NOTEBOOK_BYTES = 1_000_000


def _code_cells(nb):
    return [c for c in nb.cells if c.cell_type == "code"]


def _errors(nb):
    return [(i, o.get("ename"), o.get("evalue")) for i, c in enumerate(nb.cells)
            if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]


def test_the_notebooks_are_all_there():
    found = sorted(p.name for p in NOTEBOOK_DIR.glob("[0-9][0-9]_*.ipynb"))
    assert found == sorted(NOTEBOOKS)
    for helper in HELPERS:
        assert (NOTEBOOK_DIR / helper).is_file()


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_committed_notebook_is_executed_with_outputs(name):
    """The committed copy reads on a code host: run top to bottom once, outputs saved."""
    path = NOTEBOOK_DIR / name
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    code = _code_cells(nb)
    assert code, f"{name} has no code cells"
    counts = [c.execution_count for c in code]
    assert counts == list(range(1, len(code) + 1)), (
        f"{name}: execution counts {counts} are not 1..{len(code)}; execute the whole notebook "
        "in a fresh kernel and save it")
    assert not _errors(nb), f"{name} was saved with errors: {_errors(nb)}"
    images = sum("image/png" in o.get("data", {}) for c in code for o in c.outputs)
    assert images >= 1, f"{name} has no image output"
    assert path.stat().st_size < MAX_NOTEBOOK_BYTES, (
        f"{name} is {path.stat().st_size} bytes; keep its images small (<= 1 MB in all)")
    assert nb.metadata.get("kernelspec", {}).get("name") == "python3"


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_runs_top_to_bottom(name, tmp_path, monkeypatch):
    committed = (NOTEBOOK_DIR / name).read_bytes()
    for f in (name, *HELPERS):
        shutil.copy(NOTEBOOK_DIR / f, tmp_path / f)
    nb = nbformat.read(tmp_path / name, as_version=4)
    # The kernel is a child process: it gets this checkout first on its path and no XLA or JAX
    # settings from other tests (this process runs in float64; the notebooks use JAX's default).
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(
        [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    for var in ("XLA_FLAGS", "JAX_ENABLE_X64", "DIFFLIGHT_BENCH_JSON"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    client = NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}})
    client.execute()                     # raises CellExecutionError at the first failing cell
    assert not _errors(nb)
    code = _code_cells(nb)
    assert all(c.execution_count is not None for c in code), f"{name}: not every cell ran"
    assert (NOTEBOOK_DIR / name).read_bytes() == committed, "the committed copy was modified"
