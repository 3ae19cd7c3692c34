"""The race of ProbS's starts (pgm.inference.probs_race): stopping starts early gives the same
segmentation as running every start to the end, in fewer E-steps; the stopping rules on their own."""

import sys
from pathlib import Path

import pytest
import torch
from hypothesis import given, settings, strategies as st

from pgm.inference.probs import ProbS
from pgm.inference.probs_race import PRUNE_MARGIN, _should_stop, map_key

sys.path.insert(0, str(Path(__file__).parent))
from test_probs_unit import _graphs, _toy  # noqa: E402  (the shared two-shape toy)


@st.composite
def _segmentations(draw):
    n_demos = draw(st.integers(1, 3))
    out = []
    for _ in range(n_demos):
        cuts = sorted(draw(st.sets(st.integers(1, 40), max_size=5)))
        bounds = [0, *cuts, 41]
        out.append([(a, b, draw(st.integers(0, 4))) for a, b in zip(bounds, bounds[1:])])
    return out


@given(_segmentations(), st.permutations(range(5)))
@settings(max_examples=40, deadline=None)
def test_map_key_ignores_primitive_names_only(segs, perm):
    renamed = [[(a, b, perm[k]) for a, b, k in seg] for seg in segs]
    assert map_key(renamed) == map_key(segs)
    # moving one cut changes the key
    seg = segs[0]
    if len(seg) > 1 and seg[1][0] + 1 < seg[1][1]:
        moved = [list(s) for s in segs]
        moved[0] = [seg[0][:1] + (seg[0][1] + 1, seg[0][2]), (seg[1][0] + 1,) + seg[1][1:], *seg[2:]]
        assert map_key(moved) != map_key(segs)
    # merging two primitives changes the key where both are used
    labels = {k for s in segs for _, _, k in s}
    if len(labels) > 1:
        a, b = sorted(labels)[:2]
        merged = [[(x, y, a if k == b else k) for x, y, k in seg] for seg in segs]
        assert map_key(merged) != map_key(segs)


def test_stopping_rules():
    key_a, key_b = map_key([[(0, 5, 0), (5, 9, 1)]]), map_key([[(0, 9, 0)]])
    # (objective, frozen, at_target, key) per run
    state = {0: (-100.0, True, True, key_a), 1: (-101.0, True, True, key_a)}
    assert _should_stop(1, state, set(), set())          # same settled MAP, lower objective
    assert not _should_stop(0, state, set(), set())      # the higher one of the pair goes on
    assert not _should_stop(1, state, set(), {0})        # never against a stopped run
    assert _should_stop(0, state, {1}, set())            # a finished run with the same MAP wins ties
    state = {0: (-100.0, True, True, key_a), 1: (-100.0 * (1 + 2 * PRUNE_MARGIN), True, True, key_b)}
    assert _should_stop(1, state, set(), set())          # settled and far behind
    state[1] = (-100.0 * (1 + 0.5 * PRUNE_MARGIN), True, True, key_b)
    assert not _should_stop(1, state, set(), set())      # behind, but within the margin
    state[1] = (-1000.0, False, True, key_b)
    assert not _should_stop(1, state, set(), set())      # far behind but not settled: goes on
    state = {0: (-100.0, False, False, key_a), 1: (-1000.0, True, True, key_b)}
    assert not _should_stop(1, state, set(), set())      # run 0 is still hotter: not comparable


@pytest.mark.parametrize("seed,temperature", [(0, 4.0), (3, "auto")])
def test_race_gives_the_segmentation_of_the_full_runs_in_fewer_e_steps(seed, temperature):
    demos, cands, _ = _toy(seed)
    graphs = _graphs(demos, cands)
    kw = dict(n_basis=6, temperature=temperature)
    raced = ProbS("probs", **kw).fit(demos, graphs)
    full = ProbS("probs", prune_starts=False, **kw).fit(demos, graphs)
    assert raced.segmentations == full.segmentations and raced.n_primitives == full.n_primitives
    stopped = [a for a in raced.alternatives if a["pruned"]]
    assert stopped and not any(a["pruned"] for a in full.alternatives)
    assert sum(a["n_iter"] for a in raced.alternatives) < sum(a["n_iter"] for a in full.alternatives)
    # a stopped run is never returned; the returned objective is within a polishing step of the
    # full runs' (a duplicate start may finish first and be returned instead of its twin)
    assert raced.start not in {a["start"] for a in stopped}
    assert raced.objective == pytest.approx(full.objective, rel=1e-2)
    # the runs that were not stopped are exactly the full runs from their starts
    by_start = {a["start"]: a for a in full.alternatives}
    for a in raced.alternatives:
        if not a["pruned"] and a["start"] in by_start:
            assert a["objective"] == by_start[a["start"]]["objective"]
            assert a["n_iter"] == by_start[a["start"]]["n_iter"]


def test_a_single_start_is_not_raced():
    demos, cands, _ = _toy(0)
    graphs = _graphs(demos, cands)
    res = ProbS("probs", n_basis=6, temperature=4.0, init="prior").fit(demos, graphs)
    ref = ProbS("probs", n_basis=6, temperature=4.0, init="prior", prune_starts=False).fit(demos, graphs)
    assert res.segmentations == ref.segmentations and res.objective == ref.objective
    assert res.n_iter == ref.n_iter
    with torch.no_grad():
        assert torch.equal(res.library.weights, ref.library.weights)


def _same_fit(a, b):
    """Two fits returned the same thing, to the last bit: segmentations, library, every run."""
    assert a.segmentations == b.segmentations and a.start == b.start
    assert a.objective == b.objective and a.log_likelihood == b.log_likelihood
    assert a.alternatives == b.alternatives and list(a.history) == list(b.history)
    assert torch.equal(a.library.weights, b.library.weights)
    for p, q in zip(a.library.promps, b.library.promps, strict=True):
        assert torch.equal(p.mean_w, q.mean_w) and torch.equal(p.cov_w, q.cov_w) and torch.equal(p.obs_cov, q.obs_cov)
    assert all(torch.equal(x, y) for x, y in zip(a.alphas, b.alphas, strict=True))


def _thread_names(monkeypatch):
    """Record the thread that runs each E-step round of each start."""
    import threading

    names = []
    em_run = ProbS._em_run

    def recorded(self, ctx, start):
        run = em_run(self, ctx, start)
        sent = None
        while True:
            names.append(threading.current_thread().name)
            try:
                sent = yield run.send(sent)
            except StopIteration as end:
                return end.value

    monkeypatch.setattr(ProbS, "_em_run", recorded)
    return names


@pytest.mark.parametrize("seed,temperature", [(0, 4.0), (3, "auto")])
def test_parallel_race_returns_the_sequential_race(seed, temperature, monkeypatch):
    demos, cands, _ = _toy(seed)
    graphs = _graphs(demos, cands)
    kw = dict(n_basis=6, temperature=temperature)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        sequential = ProbS("probs", workers=1, **kw).fit(demos, graphs)
        names = _thread_names(monkeypatch)
        parallel = ProbS("probs", workers=2, **kw).fit(demos, graphs)
        assert any(n.startswith("probs-race") for n in names)  # the rounds really ran on the workers
        _same_fit(parallel, sequential)
        # each worker gets torch.get_num_threads() // workers intra-op threads: with 2 threads and
        # 2 workers each start computes exactly what it computes alone at 1 thread; restored after
        torch.set_num_threads(2)
        _same_fit(ProbS("probs", workers=2, **kw).fit(demos, graphs), sequential)
        assert torch.get_num_threads() == 2
        # workers=None: one worker per start, at most torch's thread count (here 2)
        names.clear()
        _same_fit(ProbS("probs", workers=None, **kw).fit(demos, graphs), sequential)
        assert any(n.startswith("probs-race") for n in names)
    finally:
        torch.set_num_threads(threads)


def test_an_error_in_one_worker_reaches_the_caller(monkeypatch):
    demos, cands, _ = _toy(0)
    graphs = _graphs(demos, cands)
    first = ProbS._first_library

    def failing(self, ctx, start, generator):
        if start == "annealed":
            raise RuntimeError("annealed start failed")
        return first(self, ctx, start, generator)

    monkeypatch.setattr(ProbS, "_first_library", failing)
    threads = torch.get_num_threads()
    with pytest.raises(RuntimeError, match="annealed start failed"):
        ProbS("probs", n_basis=6, temperature=4.0, workers=3).fit(demos, graphs)
    assert torch.get_num_threads() == threads


@pytest.mark.parametrize("workers", [0, -1, 1.5, True, "2"])
def test_workers_must_be_a_positive_integer(workers):
    from pgm.errors import ConfigError

    with pytest.raises(ConfigError, match="workers"):
        ProbS("probs", workers=workers)
