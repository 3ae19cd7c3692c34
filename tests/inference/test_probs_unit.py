"""ProbS building blocks: projections, E-step consistency, invariances, baselines, SVI, LOO."""

import pytest
import torch
from hypothesis import assume, given, settings, strategies as st

from pgm.inference.probs import ProbS, leave_one_out_log_likelihood, library_from_segments, project_graph_segments
from pgm.models.segmentation import SegmentedTrajectory
from pgm.errors import ConfigError, DataError
from pgm.promp import RBFBasis, project
from pgm.segments import SegmentGraph

F64 = torch.float64


def _toy(seed=0, n_demos=6):
    """2-D demos chaining two shapes ("bump", "ramp"); a false candidate inside every bump."""
    g = torch.Generator().manual_seed(seed)
    demos, cands, truths = [], [], []
    for _ in range(n_demos):
        pen = torch.zeros(2, dtype=F64)
        parts, c, b, n = [], [], [], 0
        for kind in torch.randint(0, 2, (3,), generator=g).tolist():
            L = int(torch.randint(18, 26, (), generator=g))
            z = torch.linspace(0, 1, L, dtype=F64)[:, None]
            if kind == 0:
                shape = torch.cat([z, torch.sin(torch.pi * z)], 1) * torch.tensor([3.0, 2.0], dtype=F64)
            else:
                shape = torch.cat([0.5 * z, -z ** 2], 1) * torch.tensor([2.0, 3.0], dtype=F64)
            piece = pen + shape + 0.01 * torch.randn(L, 2, generator=g, dtype=F64)
            if n > 0:
                piece = piece[1:]
                c.append(n - 1)
                b.append(n - 1)
            if kind == 0:
                c.append(n + piece.shape[0] // 2)
            parts.append(piece)
            n += piece.shape[0]
            pen = piece[-1].clone()
        x = torch.cat(parts)
        demos.append(x)
        cands.append(torch.tensor(sorted(v for v in c if 0 < v < x.shape[0] - 1), dtype=torch.long))
        truths.append(b)
    return demos, cands, truths


def _graphs(demos, cands):
    return [SegmentGraph(x.shape[0], c) for x, c in zip(demos, cands)]


def test_projections_match_a_per_segment_loop():
    demos, cands, _ = _toy()
    x, g = demos[0], SegmentGraph(demos[0].shape[0], cands[0])
    basis = RBFBasis(6)
    W, R = project_graph_segments(x, g, basis, 1e-4)
    Wt, Rt = project_graph_segments(x, g, basis, 1e-4, translation_invariant=True)
    for s in range(g.n_segments):
        seg = x[int(g.starts[s]):int(g.ends[s]) + 1]
        ref = project([seg], basis, 1e-4)[0]
        assert torch.allclose(W[s], ref, atol=1e-9)
        assert torch.allclose(Wt[s], project([seg - seg.mean(0)], basis, 1e-4)[0], atol=1e-9)
        fit = torch.einsum("db,tb->td", ref.reshape(2, 6), basis.basis(torch.linspace(0, 1, seg.shape[0], dtype=F64)))
        assert torch.allclose(R[s], ((seg - fit) ** 2).mean(0), atol=1e-9)
        fit_c = torch.einsum("db,tb->td", Wt[s].reshape(2, 6), basis.basis(torch.linspace(0, 1, seg.shape[0], dtype=F64)))
        assert torch.allclose(Rt[s], ((seg - seg.mean(0) - fit_c) ** 2).mean(0), atol=1e-9)


def test_e_step_is_the_segmented_trajectory_posterior():
    demos, cands, _ = _toy()
    graphs = _graphs(demos, cands)
    algo = ProbS("em-gmm", n_basis=6, temperature=1.0)
    lib = algo.fit(demos, graphs).library
    alphas, maps, ll, objective = algo._e_step(demos, graphs, lib, None, 1.0)
    assert objective == ll  # untempered: the objective is the log-likelihood
    ref_ll = 0.0
    for x, g, a, m in zip(demos, graphs, alphas, maps):
        post = SegmentedTrajectory(g, lib).posterior(x)
        assert torch.allclose(a, post.alpha, atol=1e-10)
        assert m[1] == post.map()
        ref_ll += float(post.log_z)
    assert ll == pytest.approx(ref_ll, rel=1e-12)


def _tempered_evidence(demos, graphs, library, kappa):
    """Σ_τ log Z_κ(τ) from the building blocks: segment table / κ, factors, forward pass."""
    from pgm.models.segmentation import log_partition, segment_log_factors, segment_log_likelihood

    total = 0.0
    for x, g in zip(demos, graphs):
        table = segment_log_likelihood(x, g, library) / kappa
        total += float(log_partition(g, segment_log_factors(g, table, torch.log(library.weights)))[-1])
        total += g.log_prior_constant
    return total


def test_auto_init_keeps_the_start_with_the_higher_tempered_evidence():
    demos, cands, _ = _toy(5)
    graphs = _graphs(demos, cands)
    # every start to the end (the race, which stops starts early, is tested in test_probs_race.py)
    kw = dict(n_basis=6, max_iter=8, temperature=4.0, merge_cooccurring=False, prune_starts=False)
    res = ProbS("probs", **kw).fit(demos, graphs)
    starts = ["prior", "annealed", "over-segmentation", "rests"]
    assert [a["start"] for a in res.alternatives] == starts
    single = {s: ProbS("probs", init=s, **kw).fit(demos, graphs) for s in starts}
    for alt in res.alternatives:
        assert alt["objective"] == pytest.approx(single[alt["start"]].objective, rel=1e-12)
    best = max(single.values(), key=lambda r: r.objective)  # max keeps the first of equals, as fit does
    assert res.start == best.start and res.segmentations == best.segmentations
    # the reported objective is the tempered evidence of the returned library (relabelled)
    assert res.objective == pytest.approx(_tempered_evidence(demos, graphs, res.library, 4.0), rel=1e-9)
    # the annealed run's first E-steps are hotter, then the target temperature
    temps = [h["temperature"] for h in single["annealed"].history]
    assert temps[:2] == [16.0, 12.0] and temps[-1] == 4.0


def test_cooccurring_pairs_and_joins():
    from pgm.inference.probs import _cooccurring_pairs, _join_pairs

    segs = [[(0, 5, 0), (5, 9, 1), (9, 14, 2)], [(0, 4, 2), (4, 8, 0), (8, 12, 1)],
            [(0, 3, 0), (3, 7, 1), (7, 9, 0), (9, 11, 2)]]
    # 0 is followed by 1 in 3 of its 4 uses, 1 always preceded by 0; (1, 2) and (2, 0) are rare
    assert _cooccurring_pairs(segs, 0.75, 3) == [(0, 1)]
    assert _cooccurring_pairs(segs, 0.8, 3) == []
    assert _cooccurring_pairs(segs, 0.75, 4) == []
    assert _join_pairs(segs, (0, 1)) == [[(0, 9, 3), (9, 14, 2)], [(0, 4, 2), (4, 12, 3)],
                                         [(0, 7, 3), (7, 9, 0), (9, 11, 2)]]


def test_merge_moves_only_keep_a_higher_objective():
    demos, cands, truths = _toy(8)
    graphs = _graphs(demos, cands)
    # start from the over-segmentation with every bump cut in two halves labelled 0 and 1
    # (always consecutive), ramps labelled 2
    start = []
    for x, c, t in zip(demos, cands, truths):
        edges = [0] + c.tolist() + [x.shape[0]]
        true_edges = {0, *t}
        start.append([(a, b, 2 if (a in true_edges and b in true_edges | {x.shape[0]}) else (0 if a in true_edges else 1))
                      for a, b in zip(edges, edges[1:])])
    kw = dict(n_basis=6, max_iter=4, temperature=2.0, init=start)
    plain = ProbS("probs", merge_cooccurring=False, **kw).fit(demos, graphs)
    merged = ProbS("probs", merge_cooccurring=True, **kw).fit(demos, graphs)
    assert plain.alternatives == ()
    tried = [a for a in merged.alternatives if a["start"].startswith("merge")]
    assert merged.alternatives[0]["objective"] == pytest.approx(plain.objective, rel=1e-12)
    from pgm.inference.probs import MERGE_COOCCURRENCE, _cooccurring_pairs

    # a merge is tried exactly when the plain result has an always-together pair
    assert bool(tried) == bool(_cooccurring_pairs(plain.segmentations, MERGE_COOCCURRENCE, 3))
    assert merged.objective == max(a["objective"] for a in merged.alternatives)
    assert merged.objective >= plain.objective


def test_warm_start_from_given_segmentations():
    demos, cands, truths = _toy(6)
    graphs = _graphs(demos, cands)
    labelled = [[(a, b, 0) for a, b in zip([0] + t, t + [x.shape[0]])] for x, t in zip(demos, truths)]
    res = ProbS("probs", n_basis=6, max_iter=1, init=labelled).fit(demos, graphs)
    assert res.start == "given" and res.n_primitives == 1  # one label given -> one primitive
    with pytest.raises(DataError, match="init segmentation 0"):
        bad = [list(s) for s in labelled]
        bad[0] = [(0, 5, 0), (5, demos[0].shape[0], 0)]  # 5 is not a candidate
        ProbS("probs", n_basis=6, max_iter=1, init=bad).fit(demos, graphs)
    with pytest.raises(DataError, match="segmentations for"):
        ProbS("probs", n_basis=6, init=labelled[:2]).fit(demos, graphs)
    with pytest.raises(ConfigError):
        ProbS(init="sometimes")


def test_primitives_of_too_few_map_segments_are_reclustered():
    from pgm.inference.probs import _noise_floor

    demos, cands, _ = _toy(7)
    graphs = _graphs(demos, cands)
    basis = RBFBasis(6)
    rows = None

    def m_step(min_support, labels):
        algo = ProbS("probs", n_basis=6, min_support=min_support)
        data = algo._segment_data(demos, graphs, basis)
        nonlocal rows
        rows = torch.nonzero(data.over).flatten()
        lab = labels(rows.numel())
        lib, _ = algo._m_step(data, data.over.to(F64), rows, lab, basis, _noise_floor(demos),
                              torch.Generator().manual_seed(0))
        return torch.stack([p.mean_w for p in lib.promps])

    def with_singleton(n):  # primitive 1 is the label of a single MAP segment
        lab = torch.zeros(n, dtype=torch.long)
        lab[0] = 1
        return lab

    def without(n):
        lab = with_singleton(n)
        lab[0] = -1
        return lab

    kept = m_step(1, with_singleton)
    dropped = m_step(3, with_singleton)
    reference = m_step(1, without)  # the singleton's label ignored by hand
    assert torch.equal(dropped, reference)
    assert kept.shape[0] > dropped.shape[0] or not torch.allclose(kept, dropped)
    with pytest.raises(ConfigError):
        ProbS(min_support=0)


def test_em_gmm_baseline_keeps_every_candidate():
    demos, cands, _ = _toy()
    res = ProbS("em-gmm", n_basis=6).fit(demos, _graphs(demos, cands))
    for seg, c, x in zip(res.segmentations, cands, demos):
        assert [s for s, _, _ in seg[1:]] == c.tolist()
        assert seg[0][0] == 0 and seg[-1][1] == x.shape[0]
    assert res.method == "em-gmm" and res.n_primitives == len(res.library)


def test_probs_result_is_well_formed():
    demos, cands, _ = _toy()
    res = ProbS("probs", n_basis=6, max_iter=5).fit(demos, _graphs(demos, cands))
    assert 1 <= res.n_iter <= 5 and len(res.history) == res.n_iter
    for h in res.history:
        assert set(h) >= {"iteration", "n_primitives", "log_likelihood", "active_transitions", "changed"}
    used = set()
    for seg, c, x in zip(res.segmentations, cands, demos):
        assert seg[0][0] == 0 and seg[-1][1] == x.shape[0]
        assert all(a[1] == b[0] for a, b in zip(seg, seg[1:]))  # tiles [0, T)
        assert {s for s, _, _ in seg[1:]} <= set(c.tolist())  # only candidates become transitions
        used |= {k for _, _, k in seg}
    assert used == set(range(res.n_primitives))  # every returned primitive is used
    assert res.encoding_bits() == [len(s) * max(0, (res.n_primitives - 1).bit_length()) for s in res.segmentations]


def test_translation_invariant_results_do_not_depend_on_position():
    demos, cands, _ = _toy(1)
    shifted = [x + torch.tensor([100.0 * i, -50.0], dtype=F64) for i, x in enumerate(demos)]
    graphs = _graphs(demos, cands)
    kw = dict(n_basis=6, max_iter=4, translation_invariant=True, offset_scale=torch.tensor([10.0, 10.0]))
    a = ProbS("probs", **kw).fit(demos, graphs)
    b = ProbS("probs", **kw).fit(shifted, graphs)
    assert a.segmentations == b.segmentations
    assert a.log_likelihood == pytest.approx(b.log_likelihood, rel=1e-6)


def test_results_do_not_depend_on_units():
    demos, cands, _ = _toy(2)
    graphs = _graphs(demos, cands)
    a = ProbS("probs", n_basis=6, max_iter=4).fit(demos, graphs)
    b = ProbS("probs", n_basis=6, max_iter=4).fit([1000.0 * x for x in demos], graphs)
    assert a.segmentations == b.segmentations
    # log-likelihoods of the same samples differ by the Jacobian T·D·log(1000)
    n = sum(x.numel() for x in demos)
    assert b.log_likelihood == pytest.approx(a.log_likelihood - n * torch.log(torch.tensor(1000.0)).item(), rel=1e-6)


def test_svi_climbs_the_marginal_likelihood():
    demos, cands, _ = _toy(3, n_demos=4)
    graphs = _graphs(demos, cands)
    base = ProbS("em-gmm", n_basis=5).fit(demos, graphs)
    # one SVI phase from the baseline's start climbs the tempered evidence (tests/inference/test_probs_svi.py)
    svi = ProbS("svi", n_basis=5, svi_steps=15, svi_lr=0.01, init="over-segmentation", max_iter=1).fit(demos, graphs)
    assert 1 <= len(svi.history) <= 15 and svi.method == "svi" and base.method == "em-gmm"
    assert svi.history[-1]["objective"] >= svi.history[0]["objective"] - 1e-6 * abs(svi.history[0]["objective"])


def test_leave_one_out_log_likelihood():
    demos, cands, truths = _toy(4)
    graphs = _graphs(demos, cands)
    res = ProbS("em-gmm", n_basis=6).fit(demos, graphs)
    seg_score = leave_one_out_log_likelihood(demos, graphs, res.segmentations, n_basis=6)
    ev_score = leave_one_out_log_likelihood(demos, graphs, res.segmentations, n_basis=6, score="evidence")
    assert torch.isfinite(torch.tensor([seg_score, ev_score])).all()
    with pytest.raises(ConfigError):
        leave_one_out_log_likelihood(demos, graphs, res.segmentations, score="nope")


@pytest.mark.parametrize("score", ["segments", "evidence"])
def test_leave_one_out_matches_a_by_hand_refit_without_the_held_out_demo(score):
    """§3.4.1: Θ is learned from the other demonstrations only.  Demo 0 is stretched 3x, so its
    range would set the offset prior's scale (and its variance the noise floor) of every other
    fold if anything were computed from all demonstrations."""
    from pgm.models.segmentation import segment_log_likelihood

    demos, cands, _ = _toy(4)
    demos = [demos[0] * 3.0] + demos[1:]
    graphs = _graphs(demos, cands)
    segs = ProbS("em-gmm", n_basis=6).fit(demos, graphs).segmentations
    got = leave_one_out_log_likelihood(demos, graphs, segs, n_basis=6, translation_invariant=True, score=score)
    total = 0.0
    for i in range(len(demos)):
        others = [x for j, x in enumerate(demos) if j != i]
        floor = 1e-6 * torch.stack([x.var(0) for x in others]).mean(0)
        lib, _ = library_from_segments(others, [s for j, s in enumerate(segs) if j != i], RBFBasis(6),
                                       translation_invariant=True, noise_floor=floor)
        scale = torch.stack([x.max(0).values - x.min(0).values for x in others]).max(0).values
        if score == "evidence":
            total += float(SegmentedTrajectory(graphs[i], lib, translation_invariant="offset",
                                               offset_scale=scale).log_prob(demos[i]))
        else:
            g = SegmentGraph(demos[i].shape[0], [s[0] for s in segs[i][1:]], max_skip=0)
            ll = segment_log_likelihood(demos[i], g, lib, translation_invariant="offset", offset_scale=scale)
            total += float(torch.logsumexp(ll + torch.log(lib.weights), -1).sum())
    assert got == pytest.approx(total / len(demos), rel=1e-10, abs=1e-8)


def test_merge_moves_skip_pairs_that_meet_at_a_rest():
    from pgm.inference.probs import _joined_at_rest

    # a ramp, a rest (the pen stops for 10 samples), another ramp
    ramp = torch.linspace(0, 1, 20, dtype=F64)
    x = torch.cat([ramp, torch.ones(10, dtype=F64), 1 + ramp])[:, None] * torch.tensor([[1.0, 0.5]], dtype=F64)
    at_rest = [(0, 25, 0), (25, 50, 1)]  # cut inside the rest
    moving = [(0, 10, 0), (10, 50, 1)]  # cut in the middle of the first ramp
    assert _joined_at_rest([x, x], [at_rest, at_rest], (0, 1))
    assert not _joined_at_rest([x, x], [moving, moving], (0, 1))
    assert not _joined_at_rest([x, x], [at_rest, moving], (0, 1))  # half at rest is not most
    assert not _joined_at_rest([x], [at_rest], (1, 0))  # the pair never occurs


def test_auto_runs_the_rests_start_only_for_one_sequence_of_phases():
    from pgm.inference.probs import _rests_apply

    ramp = torch.linspace(0, 1, 20, dtype=F64)
    rest = torch.zeros(10, dtype=F64)

    def demo(n_moves):  # n_moves ramps with a rest between consecutive ones; candidates in the
        parts = [ramp]     # middle of every ramp (moving) and of every rest
        for i in range(1, n_moves):
            parts += [rest + i, i + ramp]
        x = torch.cat(parts)[:, None] * torch.tensor([[1.0, 0.5]], dtype=F64)
        return x, torch.arange(10, x.shape[0] - 5, 15)

    def applies(counts):
        demos, cands = zip(*(demo(n) for n in counts))
        return _rests_apply(list(demos), _graphs(demos, cands), 5)

    assert applies([3, 3, 3]) and applies([3, 4, 3])  # one sequence, an extra pause allowed
    assert not applies([2, 4, 3])  # different numbers of movements: not one sequence


@settings(max_examples=25, deadline=None)
@given(st.one_of(st.floats(allow_nan=True), st.text(max_size=3), st.integers()))
def test_bad_dip_alpha_is_a_config_error(value):
    assume(not (isinstance(value, float) and 0.0 < value < 1.0))
    with pytest.raises(ConfigError, match="dip_alpha"):
        ProbS(dip_alpha=value)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.sampled_from(["prior", "annealed", "over-segmentation", "rests", "auto", "nope", ""]),
                max_size=4))
def test_auto_starts_must_name_known_starts(starts):
    ok = bool(starts) and all(s in ("prior", "annealed", "over-segmentation", "rests") for s in starts)
    if ok:
        assert ProbS(auto_starts=starts).auto_starts == tuple(starts)
    else:
        with pytest.raises(ConfigError, match="auto_starts"):
            ProbS(auto_starts=starts)


def test_bad_input():
    demos, cands, _ = _toy()
    graphs = _graphs(demos, cands)
    with pytest.raises(ConfigError):
        ProbS("nope")
    with pytest.raises(DataError):
        ProbS().fit(demos[:2], graphs[:3])
    bad = [demos[0].clone()] + demos[1:]
    bad[0][3, 0] = float("nan")
    with pytest.raises(DataError):
        ProbS().fit(bad, graphs)
    with pytest.raises(DataError):
        ProbS().fit(demos, graphs[1:] + graphs[:1])  # graphs of the wrong lengths


def test_fit_does_not_depend_on_the_global_rng():
    """ProbS draws its randomness from a generator made from ``seed``: the same seed gives the
    same result whatever seeded or drew from torch's global generator before."""
    demos, cands, _ = _toy(seed=3)
    graphs = _graphs(demos, cands)
    state = torch.get_rng_state()
    try:
        runs = []
        for s in (1, 2):
            torch.manual_seed(s)
            torch.rand(1000)
            runs.append(ProbS("probs", n_basis=6, max_iter=4, init="prior", seed=0).fit(demos, graphs))
    finally:
        torch.set_rng_state(state)
    a, b = runs
    assert a.segmentations == b.segmentations
    assert a.log_likelihood == b.log_likelihood and a.objective == b.objective
    for p, q in zip(a.library.promps, b.library.promps):
        assert torch.equal(p.mean_w, q.mean_w) and torch.equal(p.cov_w, q.cov_w)
