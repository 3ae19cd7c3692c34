"""ProbS at scale: the shared per-phase table, bounded memory, the memory budget, the figures."""

import math

import pytest
import torch

from pgm.budget import budget_setting
from pgm.errors import BudgetError
from pgm.inference import gmm
from pgm.inference.probs import ProbS
from pgm.likelihood import segment_log_likelihood, segment_log_likelihoods
from pgm.promp import Library, ProMP, RBFBasis
from pgm.segments import SegmentGraph

DT = torch.float64


def _library(K=2, D=2, B=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    basis = RBFBasis(B)
    promps = []
    for _ in range(K):
        A = torch.randn(D * B, D * B, generator=g, dtype=DT)
        promps.append(ProMP(basis, torch.randn(D * B, generator=g, dtype=DT), A @ A.T / (D * B) + 0.01 * torch.eye(D * B, dtype=DT),
                            0.01 * torch.eye(D, dtype=DT)))
    return Library(tuple(promps))


def _demos(n=3, seed=1):
    g = torch.Generator().manual_seed(seed)
    demos, graphs = [], []
    for i in range(n):
        T = 40 + 7 * i
        demos.append(torch.cumsum(0.1 * torch.randn(T, 2, generator=g, dtype=DT), 0))
        graphs.append(SegmentGraph(T, torch.arange(5 + i, T - 3, 6 + i), transition_prob=0.3))
    return demos, graphs


@pytest.mark.parametrize("mode", [False, "offset", "velocity", "first-sample"])
def test_shared_phase_table_equals_one_table_per_graph(mode):
    demos, graphs = _demos()
    lib = _library()
    many = segment_log_likelihoods(demos, graphs, lib, translation_invariant=mode)
    for _ in range(2):  # the second call reads the cached phase union and features
        again = segment_log_likelihoods(demos, graphs, lib, translation_invariant=mode)
    for x, g, a, b in zip(demos, graphs, many, again):
        one = segment_log_likelihood(x, g, lib, translation_invariant=mode)
        assert torch.allclose(a, one, rtol=1e-12, atol=1e-9)
        assert torch.equal(a, b)
    # another library on the same graphs: the cached features are the library-free part
    lib2 = _library(seed=5)
    for x, g, a in zip(demos, graphs, segment_log_likelihoods(demos, graphs, lib2, translation_invariant=mode)):
        assert torch.allclose(a, segment_log_likelihood(x, g, lib2, translation_invariant=mode), rtol=1e-12, atol=1e-9)


def test_gmm_blocks_do_not_change_the_result(monkeypatch):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(300, 4, generator=g, dtype=DT)
    w = torch.rand(300, generator=g, dtype=DT)
    full = gmm.fit_weighted_gmm(x, w, n_components=3, max_iter=20)
    monkeypatch.setattr(gmm, "CHUNK_ELEMENTS", 37)  # blocks of 3 rows
    blocked = gmm.fit_weighted_gmm(x, w, n_components=3, max_iter=20)
    assert torch.allclose(full.mixture.covs, blocked.mixture.covs, rtol=1e-10, atol=1e-12)
    assert math.isclose(full.log_likelihood, blocked.log_likelihood, rel_tol=1e-10)
    # one evaluation per iteration: the history is the penalised objective, non-decreasing
    h = [r["log_likelihood"] for r in blocked.history]
    assert all(b >= a - 1e-9 * abs(a) for a, b in zip(h, h[1:]))


def test_probs_refuses_past_the_memory_budget_before_allocating():
    T, n_cand = 6000, 1000
    graph = SegmentGraph(T, torch.arange(3, T - 3, 6)[:n_cand])  # ~500k segments
    x = torch.zeros(T, 2, dtype=DT)
    algo = ProbS("probs", init="prior", max_iter=1)
    est = algo.memory_estimate([x], [graph])
    assert est > 8 * graph.n_segments * 2 * 15  # at least the projections
    with budget_setting(est // 2):
        with pytest.raises(BudgetError, match="max_span=.*max_skip"):
            algo.fit([x], [graph])
    bounded = SegmentGraph(T, graph.candidates, max_skip=2)
    with budget_setting(est // 2):
        assert algo.memory_estimate([x], [bounded]) < est // 50


def test_probs_runs_on_many_candidates_with_max_skip():
    g = torch.Generator().manual_seed(3)
    T = 3000
    u = torch.linspace(0, 60 * math.pi, T, dtype=DT)
    x = torch.stack([torch.sin(u), torch.cos(0.5 * u)], 1) + 0.01 * torch.randn(T, 2, generator=g, dtype=DT)
    graph = SegmentGraph(T, torch.arange(5, T - 5, 6), max_skip=2, transition_prob=0.2)  # ~500 candidates
    res = ProbS("probs", n_basis=5, init="prior", max_iter=2).fit([x], [graph])
    seg = res.segmentations[0]
    assert seg[0][0] == 0 and seg[-1][1] == T and all(a[1] == b[0] for a, b in zip(seg, seg[1:]))


def test_objective_traces_and_history_figure(tmp_path):
    from pgm.plots import plot_segmentation, plot_segmentation_history

    demos, graphs = _demos(4)
    res = {m: ProbS(m, n_basis=5, init="prior" if m == "probs" else "auto", max_iter=4).fit(demos, graphs)
           for m in ("probs", "em-gmm")}
    name, values = res["probs"].objective_trace
    assert "tempered" in name and list(values) == [h["objective"] for h in res["probs"].history]
    name, values = res["em-gmm"].objective_trace
    assert "EM-GMM" in name and len(values) >= 1
    assert all(b >= a - 1e-9 * abs(a) for a, b in zip(values, values[1:]))  # EM climbs its objective
    plot_segmentation_history(res, tmp_path / "h.png")
    plot_segmentation(demos, res["probs"], tmp_path / "s.png")
    assert (tmp_path / "h.png").stat().st_size > 0 and (tmp_path / "s.png").stat().st_size > 0


def test_tube_has_no_darker_wedges():
    """The ±2 std tube is one shade: nowhere darker than a single layer, however the path turns."""
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import to_rgb
    from matplotlib.figure import Figure

    from pgm.plots import _tube

    z = torch.linspace(0, 1, 300, dtype=DT)
    mean = torch.stack([torch.cos(3 * math.pi * z) * z, torch.sin(3 * math.pi * z) * z], 1)  # a spiral
    cov = torch.diag_embed(torch.stack([0.002 + 0.01 * z, 0.004 + 0 * z], 1))
    fig = Figure(figsize=(3, 3))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    _tube(ax, mean, cov, "C0")
    ax.set_axis_off()
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].astype(float) / 255
    shade = np.array([0.75 + 0.25 * v for v in to_rgb("C0")])
    covered = np.abs(img - shade).max(-1) < 0.02
    assert covered.mean() > 0.05  # the tube is drawn
    # every pixel is white, the shade or an antialiased mix of the two: never darker
    assert (img.sum(-1) >= shade.sum() - 0.02).all()


def test_signal_temperature_counts_strokes_and_ignores_candidates():
    from pgm.inference.probs import auto_temperature, signal_temperature

    # n minimum-jerk strokes of L samples each, alternating directions: the speed dips to zero
    # between strokes, so there are n strokes of L samples: kappa = 2 L
    from strokes import minimum_jerk_strokes

    L, n = 40, 5
    x = minimum_jerk_strokes(n, L)
    assert abs(signal_temperature([x]) - 2 * L) < 1e-9
    # candidates do not enter it; the candidate-based temperature halves with twice the candidates
    few = SegmentGraph(x.shape[0], torch.arange(L, x.shape[0] - 1, L))
    many = SegmentGraph(x.shape[0], torch.arange(L // 2, x.shape[0] - 1, L // 2))
    assert auto_temperature([many]) < 0.6 * auto_temperature([few])
    for graph in (few, many):
        res = ProbS("probs", n_basis=5, init="prior", temperature="signal", max_iter=1).fit([x], [graph])
        assert res.history[0]["temperature"] == signal_temperature([x])
    with pytest.raises(Exception, match="signal"):
        ProbS("probs", temperature="sig")


from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=30, deadline=None)
@given(st.one_of(st.text(max_size=8).filter(lambda t: t not in ("auto", "signal", "max")),
                 st.floats(max_value=0.999), st.just(float("nan")), st.none()))
def test_bad_temperatures_are_config_errors(value):
    from pgm.errors import ConfigError

    try:
        float(value)
        ok_number = float(value) >= 1.0
    except (TypeError, ValueError):
        ok_number = False
    if ok_number:
        return
    with pytest.raises(ConfigError, match="temperature"):
        ProbS("probs", temperature=value)


@pytest.mark.parametrize("D,K,seed", [(1, 3, 0), (2, 4, 1), (3, 2, 2)])
def test_grouped_offset_table_equals_the_per_pair_computation(monkeypatch, D, K, seed):
    """The offset table by one matrix product per denominator (the E-step's path) against the
    per-pair scorer, float64, on random trajectories: graphs of different lengths sharing some
    denominators, a maximum span, and trajectories swapped on the same graphs (the cached
    per-pair features must follow the data)."""
    import pgm.likelihood as lk

    g = torch.Generator().manual_seed(seed)
    lib = _library(K=K, D=D, B=6, seed=seed)
    graphs, demos = [], []
    for i in range(4):
        T = 30 + 9 * i
        cand = torch.sort(torch.randperm(T - 2, generator=g)[:6 + i] + 1).values
        graphs.append(SegmentGraph(T, cand, transition_prob=0.3, max_span=None if i % 2 else 25))
        demos.append(5.0 + torch.cumsum(0.2 * torch.randn(T, D, generator=g, dtype=DT), 0))
    others = [x.flip(0) * 1.5 for x in demos]
    for xs in (demos, others, demos):
        fast = segment_log_likelihoods(xs, graphs, lib, translation_invariant="offset")
        one = segment_log_likelihood(xs[1], graphs[1], lib, translation_invariant="offset")
        monkeypatch.setattr(lk, "_GROUPED", False)
        slow = segment_log_likelihoods(xs, graphs, lib, translation_invariant="offset")
        monkeypatch.setattr(lk, "_GROUPED", True)
        for a, b in zip(fast, slow):
            assert a.shape == b.shape == (b.shape[0], K)
            assert torch.allclose(a, b, rtol=1e-11, atol=1e-9)
        assert torch.allclose(one, slow[1], rtol=1e-11, atol=1e-9)


def test_offset_table_keeps_its_gradient():
    """With library tensors that require grad the table is scored per pair (differentiable)."""
    demos, graphs = _demos(n=2)
    lib = _library()
    ref = segment_log_likelihoods(demos, graphs, lib, translation_invariant="offset")
    mean = lib.promps[0].mean_w.clone().requires_grad_(True)
    p0 = lib.promps[0]
    lib2 = Library((ProMP(p0.basis, mean, p0.cov_w, p0.obs_cov),) + tuple(lib.promps[1:]))
    tabs = segment_log_likelihoods(demos, graphs, lib2, translation_invariant="offset")
    sum(t[:, 0].sum() for t in tabs).backward()
    assert mean.grad is not None and bool(torch.isfinite(mean.grad).all()) and float(mean.grad.abs().sum()) > 0
    for a, b in zip(tabs, ref):
        assert torch.allclose(a.detach(), b, rtol=1e-11, atol=1e-9)


def test_cached_basis_products_give_the_same_tables(monkeypatch):
    """The basis features phi and their products phi_a phi_b kept between E-steps (on the
    graphs) give the tables of a fresh computation to the last bit, also after the library
    size changes (the cached products do not depend on the library)."""
    import pgm.likelihood as lk

    demos, graphs = _demos(n=3)
    fresh = lambda: _demos(n=3)[1]                                  # new graphs: nothing cached
    for K in (3, 1, 4):
        lib = _library(K=K, seed=K)
        cached = segment_log_likelihoods(demos, graphs, lib, translation_invariant="offset")
        monkeypatch.setattr(lk, "_FEATURE_CACHE_BYTES", 0)
        plain = segment_log_likelihoods(demos, fresh(), lib, translation_invariant="offset")
        monkeypatch.setattr(lk, "_FEATURE_CACHE_BYTES", 64 << 20)
        assert all(torch.equal(a, b) for a, b in zip(cached, plain))
