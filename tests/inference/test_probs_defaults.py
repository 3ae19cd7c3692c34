"""What ``ProbS()`` and ``pgm segment`` use without options (docs/segmentation-study.md says why):
the larger of the signal and the candidate temperature, which false candidates cannot lower
below the signal value, and G-means' normality test."""

import pytest
import torch
from hypothesis import given, settings, strategies as st

from pgm.errors import DataError
from pgm.inference.gmeans import unimodal_pairs
from pgm.inference.probs import DEFAULT_STARTS, ProbS, auto_temperature, signal_temperature
from pgm.segments import SegmentGraph
from strokes import minimum_jerk_strokes

DT = torch.float64


def _strokes(n=5, L=40):
    # n minimum-jerk strokes of L samples, alternating direction (the speed dips to 0 between them)
    return minimum_jerk_strokes(n, L), L


def test_default_options():
    algo = ProbS()
    assert algo.temperature == "max" and algo.dip_alpha is None
    assert algo.init == "auto" and algo.auto_starts == DEFAULT_STARTS


def test_default_temperature_does_not_move_with_false_candidates():
    x, L = _strokes()
    true = SegmentGraph(x.shape[0], torch.arange(L, x.shape[0] - 1, L))
    # a false candidate in the middle of every stroke: the candidate-based value halves
    noisy = SegmentGraph(x.shape[0], torch.arange(L // 2, x.shape[0] - 1, L // 2))
    assert auto_temperature([noisy]) < 0.6 * auto_temperature([true])
    sparse = SegmentGraph(x.shape[0], torch.arange(2 * L, x.shape[0] - 1, 2 * L))  # every other stroke end
    kappas = [ProbS(n_basis=5, init="prior", max_iter=1).fit([x], [g]).history[0]["temperature"]
              for g in (true, noisy, sparse)]
    assert kappas[0] == kappas[1] == signal_temperature([x]) == pytest.approx(2 * L)
    # candidates sparser than the strokes: the candidate value is the larger one and is kept
    assert kappas[2] == auto_temperature([sparse]) > 1.5 * signal_temperature([x])


def test_pgm_segment_library_entry_uses_the_default_temperature():
    from pgm.inference.tasks import segment

    x, L = _strokes(n=4)
    res, graphs = segment([x], [torch.arange(L // 2, x.shape[0] - 1, L // 2)], n_basis=5, max_iter=1, init="prior")
    assert res.history[0]["temperature"] == max(signal_temperature([x]), auto_temperature(graphs))


@settings(max_examples=25, deadline=None)
@given(n=st.integers(1, 30), extra=st.integers(1, 5), p=st.integers(1, 4))
def test_unimodal_pairs_rejects_labels_of_another_length(n, extra, p):
    x = torch.zeros(n, p, dtype=DT)
    with pytest.raises(DataError, match="labels"):
        unimodal_pairs(x, torch.zeros(n + extra, dtype=torch.long))
    with pytest.raises(DataError, match="labels"):
        unimodal_pairs(x[0], torch.zeros(n, dtype=torch.long))  # points must be (N, P)
    bad = x.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(DataError, match="NaN"):
        unimodal_pairs(bad, torch.zeros(n, dtype=torch.long))


# ---- the per-primitive charge of init="auto" (primitive_charge) -----------------------------------
def test_default_charge_is_schwarz_with_two_parameters_per_dof():
    import math
    from types import SimpleNamespace

    from pgm.inference.probs import primitive_charge

    assert ProbS().primitive_charge == "bic"
    for dof, n in ((1, 1), (2, 35), (7, 24)):
        assert primitive_charge(dof, n) == pytest.approx((2 * dof / 2) * math.log(n), rel=1e-15)
    # the score of a run: its objective minus K charges of its own MAP segment count (2 DoF, 6 segments)
    ctx = SimpleNamespace(demos=[torch.zeros(10, 2, dtype=DT)])
    run = SimpleNamespace(objective=-10.0, n_primitives=3, segmentations=[[(0, 5, 0), (5, 10, 1)]] * 3)
    assert ProbS()._scorer(ctx)(run) == pytest.approx(-10.0 - 3 * 2 * math.log(6))
    assert ProbS(primitive_charge="none")._scorer(ctx)(run) == -10.0
    assert ProbS(primitive_charge=1.5)._scorer(ctx)(run) == pytest.approx(-10.0 - 4.5)
    with pytest.raises(DataError, match="segment"):
        primitive_charge(2, 0)


def test_climb_keeps_the_smaller_library_exactly_when_the_charge_pays_for_it():
    from types import SimpleNamespace

    from pgm.inference.probs import _climb

    # from a 4-primitive state one move reaches 3 primitives, 2.5 lower in objective; from there
    # a move to 2 primitives costs 40 more (the gaps LASA's variant and the chair's true phase have)
    states = {4: -214.8, 3: -217.3, 2: -257.3}

    def runs(best):
        if best.n_primitives > 2:
            k = best.n_primitives - 1
            yield SimpleNamespace(objective=states[k], n_primitives=k)

    start = SimpleNamespace(objective=states[4], n_primitives=4)
    for charge in (0.0, 1.0, 2.4, 2.6, 10.0, 39.0, 41.0, 100.0):
        best, tried = _climb(start, runs, lambda r: r.objective - charge * r.n_primitives)
        # brute force: the greedy climb from 4 stops at the first k whose next step does not pay
        expect = 4
        while expect > 2 and states[expect - 1] - charge * (expect - 1) > states[expect] - charge * expect:
            expect -= 1
        assert best.n_primitives == expect, charge
    assert _climb(start, runs)[0] is start  # the objective alone keeps the 4 primitives


def test_auto_returns_the_run_of_the_highest_score():
    x, L = _strokes(n=4)
    g = SegmentGraph(x.shape[0], torch.arange(L // 2, x.shape[0] - 1, L // 2))
    from pgm.inference.probs import _distinct_share

    # noise-free strokes repeat each other (share < 1): the score scales the objective and n by it
    share = _distinct_share([x, x.flip(0)])
    assert share < 1.0
    for charge in ("bic", "none"):
        res = ProbS(n_basis=5, max_iter=4, primitive_charge=charge).fit([x, x.flip(0)], [g, g])
        kept = [a for a in res.alternatives if not a["pruned"]]
        n = share * sum(len(s) for s in res.segmentations)
        assert kept and max(a["score"] for a in kept) == pytest.approx(
            res.objective if charge == "none" else
            share * res.objective - 2 * torch.log(torch.tensor(n)).item() * res.n_primitives)
        if charge == "none":
            assert all(a["score"] == a["objective"] for a in res.alternatives)


@settings(max_examples=30, deadline=None)
@given(bad=st.one_of(st.floats(max_value=-1e-12), st.just(float("nan")), st.just(float("inf")),
                     st.booleans(), st.text(max_size=6).filter(lambda s: s not in ("bic", "none")), st.none()))
def test_bad_primitive_charge_is_a_config_error(bad):
    from pgm.errors import ConfigError

    with pytest.raises(ConfigError, match="primitive_charge"):
        ProbS(primitive_charge=bad)


def test_variant_merges_skip_pairs_that_every_demonstration_uses():
    from pgm.inference.probs import _both_in_every_demo

    # chair-like: every demonstration runs through phases 0..3 (one phase sometimes in two pieces)
    phases = [[(0, 5, 0), (5, 9, 1), (9, 14, 2), (14, 20, 3)], [(0, 4, 0), (4, 9, 1), (9, 12, 2), (12, 16, 3), (16, 20, 3)]]
    assert all(_both_in_every_demo(phases, a, b) for a in range(4) for b in range(a + 1, 4))
    # LASA-like: primitive 2 is a variant of 1, so a demonstration uses one of them, not both
    variants = [[(0, 5, 0), (5, 9, 1)], [(0, 5, 0), (5, 9, 2)], [(0, 4, 1), (4, 9, 2)]]
    assert not _both_in_every_demo(variants, 1, 2)
    assert not _both_in_every_demo(variants, 0, 1) and not _both_in_every_demo(variants, 0, 2)


# ---- held-out choice where demonstrations replay recordings (LASA words) --------------------

def _replayed_words(n_words=10, n_rec=5, L=30, seed=0, spread=0.15):
    """Words of two letters over two shapes (an arch, a descending wave), every letter one of
    ``n_rec`` recordings of its shape (a random stretch plus drift: noisy variants), replayed
    translated and without new noise (as LASA words reuse its 7 recordings per shape).  Returns
    the demos and the segmentations labelled by shape and by recording."""
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, L, dtype=DT)
    shapes = [torch.stack([t, torch.sin(torch.pi * t)], -1), torch.stack([0.5 * torch.sin(2 * torch.pi * t), -t], -1)]
    rec = {(k, r): shapes[k] * (1 + spread * torch.randn(1, 2, generator=g, dtype=DT))
           + 0.007 * torch.randn(L, 2, generator=g, dtype=DT).cumsum(0) for k in range(2) for r in range(n_rec)}
    demos, by_shape, by_rec = [], [], []
    for _ in range(n_words):
        end, pieces, ss, sr, t0 = torch.zeros(2, dtype=DT), [], [], [], 0
        for _ in range(2):
            k, r = int(torch.randint(2, (), generator=g)), int(torch.randint(n_rec, (), generator=g))
            p = rec[k, r] - rec[k, r][0] + end
            pieces.append(p if not pieces else p[1:])
            end, n = p[-1], pieces[-1].shape[0]
            ss.append((t0, t0 + n, k))
            sr.append((t0, t0 + n, k * n_rec + r))
            t0 += n
        demos.append(torch.cat(pieces))
        by_shape.append(ss)
        by_rec.append(sr)
    return demos, by_shape, by_rec


def test_replays_equal_brute_force_over_all_windows():
    """:func:`_replays` against comparing every moving window of every pair of demonstrations."""
    from pgm.inference.probs import REPLAY_WINDOW, _replays

    g = torch.Generator().manual_seed(3)
    demos = [torch.randn(n, 2, generator=g, dtype=DT).cumsum(0) for n in (25, 26, 22, 20, 24, 23)]
    demos[4][5:17] = demos[1][8:20] - demos[1][8] + demos[4][5]  # 12 replayed samples, translated
    demos[5][:11] = demos[2][-11:] + 7.0
    demos[3][2:10] = demos[0][2:10] + 1.0  # 8 samples: shorter than a window
    scale = max(float((x.max(0).values - x.min(0).values).max()) for x in demos)

    def windows(x):
        w = x.unfold(0, REPLAY_WINDOW, 1)
        w = w - w[..., :1]
        return w[w.abs().amax(dim=(1, 2)) >= 1e-2 * scale].flatten(1)

    want = [[j for j in range(6) if j != i and bool((torch.cdist(windows(demos[i]), windows(demos[j]))
                                                       < 1e-9 * scale).any())] for i in range(6)]
    assert _replays(demos) == want == [[], [4], [5], [], [1], [2]]
    assert _replays([x + 0.01 * torch.randn(x.shape, generator=g, dtype=DT) for x in demos]) == [[]] * 6


def test_replayed_words_keep_two_shapes_not_their_variants():
    """The default criterion where demonstrations replay recordings: 16 words over 2 shapes of 3
    noisy recordings each (every recording about 5 times).  Counting every copy, the charged
    score keeps a variant of the arch as a third primitive (measured: K 3); with the objective
    and the segment count scaled by the distinct share (each recording counted about once) and
    the variant merges capped at K - 1, ``ProbS()`` ends with the two shapes, labelled purely,
    and the tried join of the two shapes (K = 1) scores lower."""
    from pgm.inference.probs import _distinct_share

    demos, by_shape, _ = _replayed_words(n_words=16, n_rec=3)
    graphs = [SegmentGraph(x.shape[0], sorted({a for a, _, _ in s[1:]} | {(a + b) // 2 for a, b, _ in s}))
              for x, s in zip(demos, by_shape)]
    assert 0.2 < _distinct_share(demos) < 0.35
    res = ProbS(n_basis=5, translation_invariant=True).fit(demos, graphs)
    assert res.n_primitives == 2
    pairs = {(k0, k) for seg, s0 in zip(res.segmentations, by_shape) for (_, _, k), (_, _, k0) in zip(seg, s0)}
    assert len(pairs) == 2 and len({k for _, k in pairs}) == 2  # one primitive per shape
    assert any(a["start"].startswith("variants") for a in res.alternatives if a["n_primitives"] == 1)
    best = max(a["score"] for a in res.alternatives)
    assert all(a["score"] < best for a in res.alternatives if a["n_primitives"] == 1)


def test_distinct_share_counts_every_replayed_window_once():
    """:func:`_distinct_share` against brute force: whole demonstrations replayed m times give
    1/m; fresh noise gives exactly 1.0 (then the score is the plain charged score)."""
    from pgm.inference.probs import _distinct_share

    g = torch.Generator().manual_seed(4)
    base = [torch.randn(n, 2, generator=g, dtype=DT).cumsum(0) for n in (30, 40, 25)]
    assert _distinct_share(base) == 1.0
    for m in (2, 3):
        copies = [x + float(c) for c in range(m) for x in base]
        assert _distinct_share(copies) == pytest.approx(1 / m, rel=1e-12)


def test_held_out_option_ranks_shapes_above_replayed_variants():
    """``held_out`` (measured, not the default): the held-out evidence with the replays left out
    of each fold ranks the two shapes above one primitive per recording; on the thesis' folds,
    which train on replays of the held-out letters, the variants win (the memorising the
    exclusion removes)."""
    import types

    from pgm.inference.probs import _replays, leave_one_out_log_likelihood

    demos, by_shape, by_rec = _replayed_words(n_words=7, n_rec=4, spread=0.05)
    graphs = [SegmentGraph(x.shape[0], sorted({a for a, _, _ in s[1:]} | {(a + b) // 2 for a, b, _ in s}))
              for x, s in zip(demos, by_shape)]
    ctx = types.SimpleNamespace(demos=demos, graphs=graphs, kappa=30.0)
    assert any(_replays(demos))
    held = ProbS(n_basis=5, translation_invariant=True, held_out="replays")._held_out_scorer(ctx)
    shapes, variants = (held(types.SimpleNamespace(segmentations=s)) for s in (by_shape, by_rec))
    assert shapes > variants
    thesis = [leave_one_out_log_likelihood(demos, graphs, s, n_basis=5, translation_invariant=True,
                                           score="evidence", covariance="ledoit-wolf") for s in (by_shape, by_rec)]
    assert thesis[1] > thesis[0]
    assert ProbS(held_out="replays")._held_out_scorer(types.SimpleNamespace(
        demos=[x + 1e-3 * torch.randn(x.shape, dtype=DT) for x in demos], graphs=graphs, kappa=30.0)) is None


@settings(max_examples=20, deadline=None)
@given(bad=st.one_of(st.text(max_size=8).filter(lambda s: s not in ("replays", "always", "never")),
                     st.none(), st.booleans(), st.integers()))
def test_bad_held_out_is_a_config_error(bad):
    from pgm.errors import ConfigError

    with pytest.raises(ConfigError, match="held_out"):
        ProbS(held_out=bad)
