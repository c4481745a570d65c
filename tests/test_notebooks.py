"""Execute every notebook in notebooks/ in its smoke setting (DECONF_SMOKE=1) with a kernel of this interpreter."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path, monkeypatch, tmp_path):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    monkeypatch.setenv("DECONF_SMOKE", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # two cores are shared; one thread is faster for small tensors
    nb = nbformat.read(path, as_version=4)
    for c in nb.cells:  # run from a clean slate: the committed outputs are the full-data run's
        if c.cell_type == "code":
            c.outputs, c.execution_count = [], None
    # the kernel runs this interpreter (the venv), so the notebook sees the installed package
    client = nbclient.NotebookClient(nb, timeout=120, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}})
    client.execute()


def test_there_is_a_notebook():
    assert NOTEBOOKS, "notebooks/ holds no notebook"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_committed_notebook_is_executed(path):
    """The committed copy shows its tables and figures to a reader who only opens the file (``make notebooks``)."""
    nbformat = pytest.importorskip("nbformat")
    nb = nbformat.read(path, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(c.execution_count is not None for c in code), f"{path.name}: run `make notebooks`"
    kinds = {k for c in code for o in c.outputs for k in o.get("data", {})}
    assert "image/png" in kinds, f"{path.name} shows no figure"
    assert not [o for c in code for o in c.outputs if o.get("output_type") == "error"], f"{path.name} has errors"
