"""pgm.plots: every figure is written as a PNG without pyplot, leaving matplotlib's backend alone."""

import matplotlib
import pytest
import torch

from pgm import plots
from pgm.promp import Library, ProMP

PNG = b"\x89PNG\r\n\x1a\n"


class _Segmentation:
    def __init__(self, library, segmentations, history=()):
        self.library, self.segmentations, self.history = library, segmentations, list(history)


def _demos():
    g = torch.Generator().manual_seed(0)
    z = torch.linspace(0, 1, 40, dtype=torch.float64)[:, None]
    return [torch.cat([z, z ** 2], 1) + 0.01 * torch.randn(40, 2, generator=g, dtype=torch.float64) for _ in range(3)]


@pytest.fixture
def result():
    demos = _demos()
    halves = [d[:21] for d in demos], [d[20:] for d in demos]
    lib = Library(tuple(ProMP.fit(list(h), n_basis=5) for h in halves), names=("up", "on"))
    segs = [[(0, 20, 0), (20, 40, 1)] for _ in demos]
    hist = [{"iteration": i, "active_transitions": 1.0, "n_primitives": 2, "log_likelihood": -float(i)} for i in range(3)]
    return demos, _Segmentation(lib, segs, hist)


def _check_png(path):
    data = path.read_bytes()
    assert data.startswith(PNG) and len(data) > 5_000


def test_segmentation_figures(tmp_path, result):
    backend = matplotlib.get_backend()
    demos, res = result
    plots.plot_segmentation(demos, res, tmp_path / "seg.png", title="t")
    plots.plot_segmentation_history({"a": res, "b": res}, tmp_path / "hist.png")
    _check_png(tmp_path / "seg.png")
    _check_png(tmp_path / "hist.png")
    assert matplotlib.get_backend() == backend
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hist.png", "seg.png"]  # no temporary files left


def test_induction_figure(tmp_path):
    traces = {"step": [0, 3, 7], "log_likelihood": [-9.0, -5.0, -4.0]}
    for key, _ in plots.INDUCTION_PANELS[:-1]:
        traces[key] = [-12.0, -8.0, -9.5]
    plots.plot_induction(traces, tmp_path / "ind.png", grammar_text="START -> a [1.0]", title="demo")
    _check_png(tmp_path / "ind.png")


def test_learning_figure_for_each_task_shape(tmp_path):
    h = {"return": [[0.0, 0.1], [0.2, 0.3]], "length": [[4.0, 5.0], [6.0, 7.0]], "n_c": [[0.0, 0.0], [0.1, 0.0]],
         "win": [[0.5, 0.4], [0.6, 0.5]], "draw": [[0.3, 0.3], [0.3, 0.3]], "loss": [[0.2, 0.3], [0.1, 0.2]]}
    plots.plot_learning({"task": "anbn", "history": h, "desired_length": 10.0}, tmp_path / "a.png")
    plots.plot_learning({"task": "tictactoe", "history": h, "evaluation": {"expectimax": 0.9}}, tmp_path / "t.png")
    stages = [{"markers": m, "return": [[1.0], [2.0]], "return_std": [[0.1], [0.2]]} for m in (2, 3)]
    plots.plot_learning({"task": "cleaning", "history": {"stages": stages}}, tmp_path / "c.png")
    for name in ("a.png", "t.png", "c.png"):
        _check_png(tmp_path / name)


def test_promp_shapes_figure(tmp_path):
    demos = _demos()
    plots.plot_promp_shapes({"line": (demos, ProMP.fit(demos, n_basis=5))}, tmp_path / "p.png")
    _check_png(tmp_path / "p.png")
