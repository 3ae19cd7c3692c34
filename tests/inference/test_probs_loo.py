"""Leave-one-out folds that also leave out related demonstrations (``exclude``,
:func:`pgm.inference.probs.leave_one_out_log_likelihood`)."""

import pytest
import torch
from hypothesis import given, settings, strategies as st

from pgm.errors import DataError
from pgm.inference.probs import leave_one_out_log_likelihood
from pgm.segments import SegmentGraph

F64 = torch.float64


def _demos(seed=0, n=4, copies=()):
    """2-D demos of a bump then a ramp, true segmentations; ``copies`` = (i, j): demo j is demo i
    translated (no new noise), like a LASA letter recording replayed in two words."""
    g = torch.Generator().manual_seed(seed)
    demos, segs, graphs = [], [], []
    for _ in range(n):
        L1, L2 = (int(torch.randint(18, 24, (), generator=g)) for _ in range(2))
        z1 = torch.linspace(0, 1, L1, dtype=F64)[:, None]
        z2 = torch.linspace(0, 1, L2, dtype=F64)[:, None]
        amp = 1.0 + 0.3 * float(torch.rand((), generator=g))
        bump = torch.cat([3 * z1, amp * 2 * torch.sin(torch.pi * z1)], 1)
        ramp = bump[-1] + torch.cat([z2, -amp * 3 * z2 ** 2], 1)[1:]
        x = torch.cat([bump, ramp]) + 0.02 * torch.randn(L1 + L2 - 1, 2, generator=g, dtype=F64)
        demos.append(x)
        segs.append([(0, L1 - 1, 0), (L1 - 1, x.shape[0], 1)])
    for i, j in copies:
        demos[j] = demos[i] + torch.tensor([5.0, -2.0], dtype=F64)
        segs[j] = list(segs[i])
    for x, s in zip(demos, segs):
        graphs.append(SegmentGraph(x.shape[0], [s[1][0] // 2, s[1][0]], transition_prob=0.2))
    return demos, graphs, segs


@pytest.mark.parametrize("score", ["segments", "evidence"])
def test_empty_exclusions_are_the_thesis_folds(score):
    demos, graphs, segs = _demos(1, n=3)
    kw = dict(n_basis=5, translation_invariant=True, score=score)
    assert leave_one_out_log_likelihood(demos, graphs, segs, exclude=[[], [], []], **kw) == \
        leave_one_out_log_likelihood(demos, graphs, segs, **kw)


def test_excluded_folds_are_the_thesis_folds_of_the_blocks():
    """exclude splitting 4 demos into blocks {0,1} and {2,3}: each fold trains on its block
    partner only, so the average is the mean of the two 2-demo thesis-fold scores."""
    demos, graphs, segs = _demos(2, n=4)
    kw = dict(n_basis=5, translation_invariant=True, score="segments")
    got = leave_one_out_log_likelihood(demos, graphs, segs, exclude=[[2, 3], [2, 3], [0, 1], [0, 1]], **kw)
    a = leave_one_out_log_likelihood(demos[:2], graphs[:2], segs[:2], **kw)
    b = leave_one_out_log_likelihood(demos[2:], graphs[2:], segs[2:], **kw)
    assert got == pytest.approx((a + b) / 2, rel=1e-12, abs=1e-9)


def test_a_replayed_demo_inflates_the_thesis_folds_and_exclusion_removes_it():
    """Demo 3 replays demo 0 (translated): on the thesis' folds demo 0 is scored by primitives
    that saw an exact copy of it; leaving the copy out gives the score of the demo set without
    the replay's help (same folds as a data set where demo 3 is absent for demo 0)."""
    demos, graphs, segs = _demos(3, n=4, copies=[(0, 3)])
    kw = dict(n_basis=5, translation_invariant=True, score="segments")
    thesis = leave_one_out_log_likelihood(demos, graphs, segs, **kw)
    held = leave_one_out_log_likelihood(demos, graphs, segs, exclude=[[3], [], [], [0]], **kw)
    assert held < thesis


@settings(max_examples=15, deadline=None)
@given(kind=st.sampled_from(["length", "range", "empty"]), i=st.integers(0, 2), bad=st.integers(3, 50))
def test_bad_exclusions_are_data_errors(kind, i, bad):
    demos, graphs, segs = _demos(4, n=3)
    ex = [[], [], []]
    if kind == "length":
        ex = ex[:1]
    elif kind == "range":
        ex[i] = [bad]
    else:
        ex[i] = [j for j in range(3) if j != i]
    with pytest.raises(DataError, match="exclude"):
        leave_one_out_log_likelihood(demos, graphs, segs, n_basis=5, exclude=ex)


def test_ledoit_wolf_equals_the_formula_term_by_term():
    """The closed form of β (Σ_i ||d_i||^4 / N^2 - ||S||^2 / N) against the definition
    (1/N^2) Σ_i ||d_i d_iᵀ - S||_F^2 with an explicit loop, and the shrunk estimate built from it."""
    from pgm.inference.probs import _ledoit_wolf

    g = torch.Generator().manual_seed(5)
    for n, p in [(5, 12), (40, 6), (3, 3)]:
        x = torch.randn(n, p, generator=g, dtype=F64) * torch.linspace(0.2, 3.0, p, dtype=F64)
        d = x - x.mean(0)
        s = sum(torch.outer(r, r) for r in d) / n
        mu = s.trace() / p
        delta = ((s - mu * torch.eye(p, dtype=F64)) ** 2).sum()
        beta = sum(((torch.outer(r, r) - s) ** 2).sum() for r in d) / n ** 2
        a = min(float(beta), float(delta)) / float(delta)
        want = (1 - a) * s + a * mu * torch.eye(p, dtype=F64)
        assert torch.allclose(_ledoit_wolf(x), want, rtol=1e-12, atol=1e-12)


def test_ledoit_wolf_is_closer_to_the_truth_than_the_sample_covariance_with_few_samples():
    """5 samples in 30 dimensions (a chair phase's segments per fold against its weight
    dimensions): the shrunk estimate has the smaller Frobenius error on 20 of 20 draws."""
    from pgm.inference.probs import _ledoit_wolf

    g = torch.Generator().manual_seed(6)
    p = 30
    q = torch.linalg.qr(torch.randn(p, p, generator=g, dtype=F64))[0]
    cov = q @ torch.diag(torch.linspace(0.5, 2.0, p, dtype=F64)) @ q.T
    chol = torch.linalg.cholesky(cov)
    wins = 0
    for _ in range(20):
        x = torch.randn(5, p, generator=g, dtype=F64) @ chol.T
        d = x - x.mean(0)
        wins += float(((_ledoit_wolf(x) - cov) ** 2).sum()) < float(((d.T @ d / 5 - cov) ** 2).sum())
    assert wins == 20


def test_shrunk_covariances_give_a_finite_other_score_and_bad_names_fail():
    """covariance='ledoit-wolf' gives another finite score on the same folds; a bad name is a
    ConfigError."""
    from pgm.errors import ConfigError

    demos, graphs, segs = _demos(7, n=4)
    kw = dict(n_basis=5, translation_invariant=True)
    a = leave_one_out_log_likelihood(demos, graphs, segs, **kw)
    b = leave_one_out_log_likelihood(demos, graphs, segs, covariance="ledoit-wolf", **kw)
    assert torch.isfinite(torch.tensor([a, b])).all() and a != b
    with pytest.raises(ConfigError, match="covariance"):
        leave_one_out_log_likelihood(demos, graphs, segs, covariance="oas", **kw)


def test_a_tuple_of_scores_equals_the_separate_calls():
    demos, graphs, segs = _demos(8, n=3)
    kw = dict(n_basis=5, translation_invariant=True)
    both = leave_one_out_log_likelihood(demos, graphs, segs, score=("segments", "evidence"), **kw)
    assert both == (leave_one_out_log_likelihood(demos, graphs, segs, **kw),
                    leave_one_out_log_likelihood(demos, graphs, segs, score="evidence", **kw))


def test_tempered_score_is_the_tempered_evidence_of_every_segmentation():
    """``score="tempered"``: at κ = 1 the exact evidence; at κ = 3 the brute-force sum over every
    segmentation of the held-out graph of p(S) Π_s Σ_k λ_k p(s | θ_k)^(1/κ), with the fold's
    library fitted here from the other demonstrations (thesis folds, ridge covariances)."""
    import itertools

    from pgm.inference.probs import _noise_floor, library_from_segments
    from pgm.models.segmentation import segment_log_likelihood
    from pgm.promp import RBFBasis

    demos, graphs, segs = _demos(6, n=3)
    kw = dict(n_basis=5, score=("evidence", "tempered"))
    ev, tempered = leave_one_out_log_likelihood(demos, graphs, segs, **kw)
    assert tempered == pytest.approx(ev, rel=1e-12)
    kappa, total = 3.0, 0.0
    for i in range(3):
        others = [j for j in range(3) if j != i]
        lib, _ = library_from_segments([demos[j] for j in others], [segs[j] for j in others], RBFBasis(5),
                                       noise_floor=_noise_floor([demos[j] for j in others]))
        g = graphs[i]
        table = segment_log_likelihood(demos[i], g, lib) / kappa
        factor = g.log_prior + torch.logsumexp(table + torch.log(lib.weights), -1)
        scores = []
        for mask in itertools.product([False, True], repeat=g.n_candidates):
            try:
                s = g.segmentation_from_active(torch.tensor(mask, dtype=torch.bool))
            except DataError:
                continue
            scores.append(factor[s].sum())
        total += float(torch.logsumexp(torch.stack(scores), 0)) + g.log_prior_constant
    got = leave_one_out_log_likelihood(demos, graphs, segs, n_basis=5, score="tempered", temperature=kappa)
    assert got == pytest.approx(total / 3, rel=1e-9)
    assert got != pytest.approx(ev, rel=1e-3)


@settings(max_examples=15, deadline=None)
@given(bad=st.one_of(st.floats(max_value=0.999), st.just(float("inf")), st.just(float("nan")),
                     st.just(True), st.text(max_size=3)))
def test_bad_temperature_is_a_config_error(bad):
    from pgm.errors import ConfigError

    demos, graphs, segs = _demos(4, n=3)
    with pytest.raises(ConfigError, match="temperature"):
        leave_one_out_log_likelihood(demos, graphs, segs, n_basis=5, score="tempered", temperature=bad)
