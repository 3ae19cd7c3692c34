"""The semiring core against brute-force enumeration, on both structures it serves.

* Segment graphs: every segmentation (all 2^|C| subsets of the candidates, those the graph
  allows) enumerated directly from the candidates.
* Earley forests: every parse tree up to a size (``pgm.grammar.enumerate_trees``), grouped by
  the sentence it yields.

Each semiring is checked against the enumeration: LOG (log Z), MAX (score and derivation),
COUNT, k-best (order and values), the marginals as the gradient of log Z, SAMPLE by a
fixed-seed chi-square test, and the torch pass by ``gradcheck``.
"""

import itertools
import math
from collections import defaultdict

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pgm.errors import DataError
from pgm.grammar import Grammar, enumerate_trees
from pgm.models.segmentation import (backward_messages, log_partition, map_segmentation,
                                     sample_segmentations, segment_marginals)
from pgm.parse import compile_forests, earley
from pgm.segments import SegmentGraph
from pgm.semiring import COUNT, LOG, MAX, Hypergraph, KBest
from pgm.testing import assert_discrete_gof

F64 = torch.float64


# ---------------------------------------------------------------------------------------------
# Brute-force oracles
# ---------------------------------------------------------------------------------------------
def enumerate_segmentations(graph):
    """Every segmentation the graph allows, as tuples of segment indices in time order, found
    from the candidate subsets alone (boundary pairs looked up by a scan of the segments)."""
    index = {(int(i), int(j)): s for s, (i, j) in
             enumerate(zip(graph.start_boundary.tolist(), graph.end_boundary.tolist()))}
    M = graph.n_boundaries - 1
    out = []
    for mask in itertools.product([False, True], repeat=graph.n_candidates):
        bnd = [0] + [k + 1 for k, m in enumerate(mask) if m] + [M]
        segs = [index.get(p) for p in zip(bnd[:-1], bnd[1:])]
        if None not in segs:
            out.append(tuple(segs))
    return out


def logsumexp(xs):
    xs = list(xs)
    m = max(xs)
    return m + math.log(sum(math.exp(x - m) for x in xs))


def trees_by_sentence(grammar, max_productions):
    """{sentence: [(tree, log p)]} of every tree with at most ``max_productions`` nodes."""
    out = defaultdict(list)
    for t, lp in enumerate_trees(grammar, max_productions):
        out[t.leaves()].append((t, lp))
    return out


def tree_counts(grammar, tree):
    c = torch.zeros(len(grammar.productions), dtype=F64)
    for lhs, rhs in tree.productions():
        c[grammar.production_index[(lhs, rhs)]] += 1
    return c


# ---------------------------------------------------------------------------------------------
# Segment graphs
# ---------------------------------------------------------------------------------------------
GRAPHS = [
    dict(n_samples=30, candidates=[4, 9, 13, 20, 25]),
    dict(n_samples=30, candidates=[4, 9, 13, 20, 25], max_skip=1),
    dict(n_samples=30, candidates=[4, 9, 13, 20, 25], max_span=12),
    dict(n_samples=12, candidates=[]),
    dict(n_samples=20, candidates=[3, 6, 9, 12, 15, 17]),
]


def _factors(graph, seed):
    return 2.0 * torch.randn(graph.n_segments, dtype=F64, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("spec", GRAPHS)
def test_segment_graph_semirings_match_enumeration(spec):
    graph = SegmentGraph(**spec)
    logf = _factors(graph, 1)
    hg = Hypergraph.from_segment_graph(graph)
    segs = enumerate_segmentations(graph)
    scores = [float(logf[list(s)].sum()) for s in segs]
    M = graph.n_boundaries - 1
    # LOG: log Z, through the core and through the wrappers
    z = logsumexp(scores)
    assert float(hg.log_z(logf)[0]) == pytest.approx(z, abs=1e-12)
    assert float(log_partition(graph, logf)[-1]) == pytest.approx(z, abs=1e-12)
    assert float(backward_messages(graph, logf)[0]) == pytest.approx(z, abs=1e-12)
    # MAX: score and argmax derivation
    best, arg = hg.forward(MAX, logf)
    k = max(range(len(segs)), key=scores.__getitem__)
    assert float(best[M]) == pytest.approx(scores[k], abs=1e-12)
    map_segs, map_score = map_segmentation(graph, logf)
    assert tuple(map_segs.tolist()) == segs[k]
    assert float(map_score) == pytest.approx(scores[k], abs=1e-12)
    # COUNT
    assert float(hg.forward(COUNT, logf)[M]) == len(segs)
    assert hg.n_derivations(M) == len(segs)
    # k-best: order and values, each derivation a real segmentation with its score
    kb = hg.kbest(logf, KBest(len(segs) + 3), M)
    assert [s for _, s in kb] == pytest.approx(sorted(scores, reverse=True), abs=1e-12)
    by_set = {frozenset(s): sc for s, sc in zip(segs, scores)}
    assert len({frozenset(e) for e, _ in kb}) == len(segs)
    for edges, sc in kb:
        assert by_set[frozenset(edges)] == pytest.approx(sc, abs=1e-12)
    # marginals = gradient of log Z = brute force
    want = torch.zeros(graph.n_segments, dtype=F64)
    for s, sc in zip(segs, scores):
        want[list(s)] += math.exp(sc - z)
    w = logf.clone().requires_grad_()
    hg.log_z(w)[0].backward()
    torch.testing.assert_close(w.grad, want, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(hg.marginals(logf), want, rtol=1e-10, atol=1e-12)
    alpha, lz = segment_marginals(graph, logf)
    torch.testing.assert_close(alpha, want, rtol=1e-10, atol=1e-12)


def test_segment_graph_samples_follow_enumeration():
    graph = SegmentGraph(**GRAPHS[0])
    logf = 0.7 * _factors(graph, 2)
    segs = enumerate_segmentations(graph)
    scores = torch.tensor([float(logf[list(s)].sum()) for s in segs], dtype=F64)
    probs = torch.softmax(scores, 0)
    M = graph.n_boundaries - 1
    choice = Hypergraph.from_segment_graph(graph).sample(logf, 4000, torch.Generator().manual_seed(3), root=M)
    drawn = []
    for row in choice.tolist():  # follow the chosen segment back from the last boundary
        path, j = [], M
        while j > 0:
            path.append(row[j])
            j = int(graph.start_boundary[row[j]])
        drawn.append(tuple(reversed(path)))
    assert_discrete_gof(drawn, dict(zip(segs, probs.tolist())))
    # the wrapper returns the same draws as candidate masks
    active = sample_segmentations(graph, logf, 4000, torch.Generator().manual_seed(3))
    again = [tuple(graph.segmentation_from_active(a).tolist()) for a in active]
    assert again == drawn


@pytest.mark.parametrize("spec", GRAPHS[:3])
def test_segment_graph_gradcheck(spec):
    graph = SegmentGraph(**spec)
    hg = Hypergraph.from_segment_graph(graph)
    w = _factors(graph, 4).requires_grad_()
    assert torch.autograd.gradcheck(lambda x: hg.log_z(x), (w,))
    assert torch.autograd.gradgradcheck(lambda x: hg.log_z(x), (w,))


@settings(max_examples=25, deadline=None)
@given(n=st.integers(0, 6), seed=st.integers(0, 10_000), skip=st.sampled_from([None, 0, 1, 2]))
def test_segment_graph_random(n, seed, skip):
    g = torch.Generator().manual_seed(seed)
    T = 3 + 2 * n + int(torch.randint(0, 5, (1,), generator=g))
    cand = torch.sort(torch.randperm(T - 2, generator=g)[:n] + 1).values
    graph = SegmentGraph(T, cand, max_skip=skip)
    logf = 3.0 * torch.randn(graph.n_segments, dtype=F64, generator=g)
    hg = Hypergraph.from_segment_graph(graph)
    segs = enumerate_segmentations(graph)
    scores = [float(logf[list(s)].sum()) for s in segs]
    M = graph.n_boundaries - 1
    assert float(hg.log_z(logf)[0]) == pytest.approx(logsumexp(scores), abs=1e-10)
    assert float(hg.forward(MAX, logf)[0][M]) == pytest.approx(max(scores), abs=1e-12)
    assert hg.n_derivations(M) == len(segs)
    w = logf.clone().requires_grad_()
    hg.log_z(w)[0].backward()
    torch.testing.assert_close(w.grad, hg.marginals(logf), rtol=1e-10, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Earley forests
# ---------------------------------------------------------------------------------------------
# No unit cycle.  A tree of an n-word sentence has at most n "leaf" S nodes, each costing at
# most two nodes (S -> A -> a), and at most n - 1 branching nodes (S -> S S, S -> S S S), so
# at most 3n - 1 nonterminal nodes: a budget of 8 enumerates every tree of up to 3 words.
AMBIG = Grammar.from_text("""
S -> S S [0.35] | S S S [0.1] | a [0.3] | b S [0.1] | A [0.15]
A -> a b [0.6] | a [0.4]
""")
_TREES = {}


def _trees(grammar, budget):
    key = (id(grammar), budget)
    if key not in _TREES:
        _TREES[key] = trees_by_sentence(grammar, budget)
    return _TREES[key]


def _sentences(grammar, budget, max_len):
    full = _trees(grammar, budget)
    return sorted(s for s in full if len(s) <= max_len), full


def test_forest_semirings_match_enumeration():
    sents, trees = _sentences(AMBIG, 8, 3)
    assert len(sents) >= 10 and max(len(trees[s]) for s in sents) >= 10
    lp = torch.log(AMBIG.prob_tensor())
    for s in sents:
        ts = trees[s]
        f = earley(AMBIG, s)
        hg = f.hypergraph
        w = hg.edge_weights(lp)
        z = logsumexp(l for _, l in ts)
        # LOG, both paths
        assert float(f.log_inside(lp)) == pytest.approx(z, abs=1e-12)
        assert f.log_inside() == pytest.approx(z, abs=1e-12)
        # MAX + argmax
        (vt, vlp), best = f.viterbi(), max(l for _, l in ts)
        assert vlp == pytest.approx(best, abs=1e-12) and vt.log_prob(AMBIG) == pytest.approx(best, abs=1e-12)
        assert float(hg.forward(MAX, w)[0][1]) == pytest.approx(best, abs=1e-12)
        # COUNT (torch pass and exact integers)
        assert float(hg.forward(COUNT, w)[1]) == len(ts) == f.n_trees()
        # k-best: order and values, distinct real trees
        kb = f.kbest(len(ts) + 2)
        assert [l for _, l in kb] == pytest.approx(sorted((l for _, l in ts), reverse=True), abs=1e-12)
        known = {str(t): l for t, l in ts}
        assert len({str(t) for t, _ in kb}) == len(ts)
        for t, l in kb:
            assert known[str(t)] == pytest.approx(l, abs=1e-12)
        # marginals: gradient of log Z = expected counts = brute force
        want = sum(math.exp(l - z) * tree_counts(AMBIG, t) for t, l in ts)
        x = lp.clone().requires_grad_()
        f.log_inside(x).backward()
        torch.testing.assert_close(x.grad, want, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(f.expected_counts(), want, rtol=1e-10, atol=1e-12)


def test_forest_samples_follow_enumeration():
    _, trees = _sentences(AMBIG, 8, 3)
    s = max((s for s in trees if len(s) == 3), key=lambda s: len(trees[s]))
    z = logsumexp(l for _, l in trees[s])
    probs = {str(t): math.exp(l - z) for t, l in trees[s]}
    drawn = [str(t) for t in earley(AMBIG, s).samples(5000, torch.Generator().manual_seed(5))]
    assert_discrete_gof(drawn, probs)


def test_corpus_log_likelihoods_gradient_is_expected_counts():
    sents, trees = _sentences(AMBIG, 8, 3)
    corpus = [list(s) for s in sents] + [list(sents[0])] * 2 + [["b", "b"]]  # one unparsable
    assert ("b", "b") not in trees
    c = compile_forests(AMBIG, corpus)
    lp = torch.log(AMBIG.prob_tensor()).requires_grad_()
    ll = c.log_likelihoods(lp)
    assert ll.shape == (len(c.sentences),) and ll.dtype == F64
    for s, v in zip(c.sentences, ll.tolist()):
        if s in trees:
            assert v == pytest.approx(logsumexp(l for _, l in trees[s]), abs=1e-12)
        else:
            assert v == -math.inf
    torch.testing.assert_close(ll.detach().numpy(), c.log_likelihoods(lp.detach().numpy()), rtol=1e-13, atol=0)
    ok = torch.isfinite(ll)
    (ll[ok] * torch.as_tensor(c.counts)[ok]).sum().backward()
    want = torch.zeros(len(AMBIG.productions), dtype=F64)
    for s, n in zip(c.sentences, c.counts.tolist()):
        if s in trees:
            z = logsumexp(l for _, l in trees[s])
            want += n * sum(math.exp(l - z) * tree_counts(AMBIG, t) for t, l in trees[s])
    torch.testing.assert_close(lp.grad, want, rtol=1e-10, atol=1e-12)


def test_forest_gradcheck_with_and_without_unit_cycles():
    cyc = Grammar.from_text("S -> A B [0.4] | A [0.3] | a [0.3]\nA -> B [0.3] | S [0.2] | a A [0.2] | a [0.3]\n"
                            "B -> S [0.25] | b [0.5] | A b [0.25]")
    for g, sents in ((AMBIG, [["a", "b", "a"], ["b", "a"]]), (cyc, [["a", "b"], ["a", "a", "b"]])):
        c = compile_forests(g, sents)
        x = torch.log(g.prob_tensor()).requires_grad_()
        assert torch.autograd.gradcheck(lambda v: c.log_likelihoods(v), (x,))
        # the gradient of a cyclic forest's log Z is its expected counts (outside pass)
        f = earley(g, sents[1])
        y = x.detach().clone().requires_grad_()
        f.log_inside(y).backward()
        torch.testing.assert_close(y.grad, f.expected_counts(), rtol=1e-10, atol=1e-12)


def test_old_call_forms_and_errors():
    f = earley(AMBIG, ["a", "b", "a"])
    lp = torch.log(AMBIG.prob_tensor())
    assert f.log_inside(lp.numpy()) == pytest.approx(f.log_inside(), abs=1e-13)
    assert isinstance(f.log_inside(), float)
    assert float(f.log_inside(lp)) == pytest.approx(f.log_inside(), abs=1e-13)
    with pytest.raises(DataError, match="shape"):
        f.log_inside(lp[:-1])
    with pytest.raises(DataError, match="shape"):
        compile_forests(AMBIG, [["a"]]).log_likelihoods(lp[:3])
    # an unparsable sentence: -inf with a zero gradient
    x = lp.clone().requires_grad_()
    v = earley(AMBIG, ["b", "b"]).log_inside(x)  # b S needs an S after the b
    assert v.item() == -math.inf
    v.backward()
    assert torch.equal(x.grad, torch.zeros_like(x))


def test_keep_zero_forest_scores_other_probabilities():
    g = Grammar.from_text("S -> S S [0.0] | a [1.0]")
    f = earley(g, ["a", "a"], keep_zero=True)
    assert f.log_inside() == -math.inf  # S -> S S has probability 0 in the grammar
    x = torch.log(torch.tensor([0.25, 0.75], dtype=F64)).requires_grad_()
    v = f.log_inside(x)
    assert float(v.detach()) == pytest.approx(math.log(0.25 * 0.75 ** 2))
    v.backward()
    torch.testing.assert_close(x.grad, torch.tensor([1.0, 2.0], dtype=F64))


@st.composite
def small_grammars(draw):
    """Random ε-free grammars with two nonterminals and no unit cycle (unit S -> A only)."""
    prods = []
    for lhs, others in (("S", ["S", "A", "a", "b"]), ("A", ["A", "S", "a", "b"])):
        rhss = {(draw(st.sampled_from(["a", "b"])),)}
        for _ in range(draw(st.integers(1, 3))):
            length = draw(st.integers(1, 3))
            if length == 1:
                rhss.add(("A",) if lhs == "S" and draw(st.booleans()) else (draw(st.sampled_from(["a", "b"])),))
            else:
                rhss.add(tuple(draw(st.sampled_from(others)) for _ in range(length)))
        ws = [draw(st.floats(0.05, 1.0)) for _ in rhss]
        prods += [(lhs, r, w) for r, w in zip(sorted(rhss), ws)]
    return Grammar(prods, normalize=True)


@settings(max_examples=15, deadline=None)
@given(g=small_grammars(), data=st.data())
def test_forest_random_grammars(g, data):
    trees = trees_by_sentence(g, 6)
    more = trees_by_sentence(g, 8)  # keep the sentences whose trees are all enumerated
    sents = [s for s in trees if len(s) <= 2 and len(trees[s]) == len(more[s])]
    if not sents:
        return
    s = data.draw(st.sampled_from(sorted(sents)))
    ts = trees[s]
    f = earley(g, s)
    lp = torch.log(g.prob_tensor()).requires_grad_()
    v = f.log_inside(lp)
    z = logsumexp(l for _, l in ts)
    assert float(v) == pytest.approx(z, abs=1e-10)
    assert f.n_trees() == len(ts)
    assert f.viterbi()[1] == pytest.approx(max(l for _, l in ts), abs=1e-12)
    v.backward()
    want = sum(math.exp(l - z) * tree_counts(g, t) for t, l in ts)
    torch.testing.assert_close(lp.grad, want, rtol=1e-9, atol=1e-12)


def test_differentiable_max_pass_matches_fast_path():
    """MAX through the torch pass (weights that require grad) = the no-grad pass; the gradient
    of the Viterbi score counts the productions of the Viterbi tree."""
    cyc = Grammar.from_text("S -> A B [0.4] | A [0.3] | a [0.3]\nA -> B [0.3] | S [0.2] | a A [0.2] | a [0.3]\n"
                            "B -> S [0.25] | b [0.5] | A b [0.25]")
    graph = SegmentGraph(**GRAPHS[1])
    cases = [(Hypergraph.from_segment_graph(graph), _factors(graph, 7), graph.n_boundaries - 1, None)]
    for g, s in ((AMBIG, ["a", "a", "b", "a"]), (cyc, ["a", "a", "b"])):
        f = earley(g, s)
        cases.append((f.hypergraph, f.hypergraph.edge_weights(torch.log(g.prob_tensor())), 1, (g, f)))
    for hg, w, root, gf in cases:
        best0, arg0 = hg.forward(MAX, w)
        x = w.clone().requires_grad_()
        best, arg = hg.forward(MAX, x)
        torch.testing.assert_close(best.detach(), best0, rtol=0, atol=1e-12)
        assert torch.equal(arg, arg0)
        if gf is None:
            continue
        g, f = gf
        lp = torch.log(g.prob_tensor()).requires_grad_()
        hg.forward(MAX, hg.edge_weights(lp))[0][root].backward()
        tree, _ = f.viterbi()
        if g is AMBIG:  # no unit cycle: the gradient flows along the best tree
            torch.testing.assert_close(lp.grad, tree_counts(g, tree))
