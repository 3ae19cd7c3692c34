"""Every notebook under notebooks/ executes top to bottom without errors, and shows its figures.

The kernel runs with matplotlib's inline backend (non-interactive, set through the environment,
as Jupyter itself does), so a figure a cell draws becomes an ``image/png`` output; each notebook
must show at least one.  Run times are printed (``pytest -s``) and kept small: docs/notebooks.md.
"""

import os
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


def _images(nb) -> int:
    return sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_executes_and_shows_figures(path, monkeypatch, tmp_path):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    monkeypatch.setenv("PGM_CACHE_DIR", os.environ.get("PGM_CACHE_DIR", str(tmp_path / "cache")))
    # the kernel must import this checkout's packages
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # one core, as the time budget counts
    nb = nbformat.read(path, as_version=4)
    # a last cell reports the kernel's CPU seconds (comparable across loaded and idle machines)
    nb.cells.append(nbformat.v4.new_code_cell(
        "import resource as _r; _u = _r.getrusage(_r.RUSAGE_SELF); print('cpu', _u.ru_utime + _u.ru_stime)"))
    client = nbclient.NotebookClient(nb, timeout=180, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    start = time.perf_counter()
    client.execute()  # raises CellExecutionError naming the failing cell
    cpu = nb.cells.pop().outputs[0]["text"].split()[-1]
    print(f"{path.name}: {time.perf_counter() - start:.1f} s wall, {float(cpu):.1f} s kernel CPU")
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors
    assert _images(nb) >= 1, f"{path.name} shows no figure"
