"""Batched Viterbi (pgm.parse.viterbi_corpus, pgm.cky's max-plus charts) against its peers.

Oracles: NLTK's ViterbiParser (best-tree probability), the per-sentence Earley forest Viterbi
(score, and the tree where the best tree is unique), the tree's own probability under the
grammar, and the two chart implementations against each other (plain-Python sparse charts
and NumPy dense batches must give bit-identical scores and the same trees, ties included);
a batch gives every sentence the same answer as parsing it alone."""

from __future__ import annotations

import math

import nltk
import pytest
from hypothesis import given, settings, strategies as st

from pgm import cky
from pgm.errors import UnknownTerminalError
from pgm.grammar import Grammar
from pgm.parse import _binarized, _compiled, earley, viterbi_corpus

TERMS = ["a", "b", "c"]


@st.composite
def pcfgs(draw, cyclic=False):
    """Right-hand sides of 1-4 symbols mixing terminals and nonterminals, unit productions
    (towards later nonterminals only unless ``cyclic``), weights drawn as small integers (so
    exact ties between trees happen)."""
    n_nt = draw(st.integers(1, 3))
    nts = [f"N{i}" for i in range(n_nt)]
    prods = []
    for i, lhs in enumerate(nts):
        rhss = {(draw(st.sampled_from(TERMS)),)}
        for _ in range(draw(st.integers(0, 3))):
            length = draw(st.integers(1, 4))
            if length == 1:
                pool = [x for x in (nts if cyclic else nts[i + 1:]) if x != lhs] + TERMS
                rhss.add((draw(st.sampled_from(pool)),))
            else:
                rhss.add(tuple(draw(st.sampled_from(nts + TERMS)) for _ in range(length)))
        weights = [draw(st.integers(1, 4)) for _ in rhss]
        prods += [(lhs, r, w) for r, w in zip(sorted(rhss), weights)]
    return Grammar(prods, normalize=True)


def sentences(g, draw, n, max_len=6):
    return [draw(st.lists(st.sampled_from(list(g.terminals)), min_size=1, max_size=max_len)) for _ in range(n)]


@st.composite
def corpus(draw, cyclic=False):
    g = draw(pcfgs(cyclic=cyclic))
    return g, sentences(g, draw, draw(st.integers(1, 6)))


@settings(max_examples=60, deadline=None, derandomize=True)
@given(corpus())
def test_viterbi_corpus_agrees_with_nltk_and_earley(case):
    g, sents = case
    parser = nltk.ViterbiParser(g.to_nltk())
    got = viterbi_corpus(g, sents)
    assert len(got) == len(sents)
    for words, res in zip(sents, got):
        best = next(iter(parser.parse(words)), None)
        forest = earley(g, words)
        ref = forest.viterbi()
        assert (best is None) == (res is None) == (ref is None)
        if res is None:
            continue
        tree, lp = res
        assert math.exp(lp) == pytest.approx(best.prob(), rel=1e-9)
        assert lp == pytest.approx(ref[1], rel=1e-9, abs=1e-12)
        assert tree.leaves() == tuple(words)
        assert tree.log_prob(g) == pytest.approx(lp, rel=1e-9, abs=1e-12)
        two = forest.kbest(2)
        if len(two) < 2 or two[1][1] < two[0][1] - 1e-9:  # unique best tree: the same tree
            assert str(tree) == str(ref[0])


@settings(max_examples=40, deadline=None, derandomize=True)
@given(corpus(cyclic=True))
def test_unit_cycles_agree_with_earley(case):
    g, sents = case
    for words, res in zip(sents, viterbi_corpus(g, sents)):
        ref = earley(g, words).viterbi()
        assert (ref is None) == (res is None)
        if res is not None:
            assert res[1] == pytest.approx(ref[1], rel=1e-9, abs=1e-12)
            assert res[0].log_prob(g) == pytest.approx(res[1], rel=1e-9, abs=1e-12)


def _trees(vt, g, words, get, start):
    return str(cky.viterbi_tree(vt, g.nonterminals, tuple(words), get, start))


@settings(max_examples=60, deadline=None, derandomize=True)
@given(corpus(cyclic=True))
def test_sparse_and_dense_charts_are_identical(case):
    """Same scores bit for bit and the same trees, ties included (both try the candidates in
    the same order and keep the first best); the sparse rows' own tree builder gives the same
    trees as the general one."""
    g, sents = case
    cg = _compiled(g)
    bz = _binarized(cg)
    vt = cky.viterbi_tables(bz, cg.log_probs)
    if not (bz.usable and vt.usable):
        return
    toks = [cg.codes(s) for s in sents]
    sparse = cky.viterbi_sparse(vt, toks)
    memo_min = cky.VITERBI_MEMO_MIN
    cky.VITERBI_MEMO_MIN = 0  # cells of equal substrings shared in every sentence
    try:
        shared = cky.viterbi_sparse(vt, toks + toks[::-1])
    finally:
        cky.VITERBI_MEMO_MIN = memo_min
    for a, b in zip(sparse + sparse[::-1], shared):
        assert a == b  # the same cells, entries and back-pointers
    score, bp, L = cky.viterbi_batch(vt, cg.start, toks)
    for b, (words, cells) in enumerate(zip(sents, sparse)):
        assert cells is not None  # at most 7 words: never handed to the dense batch
        ent = cells[0].get(len(words), {}).get(cg.start)
        if ent is None:
            assert score[b] == -math.inf
            continue
        assert ent[0] == score[b]
        t_sparse = _trees(vt, g, words, lambda i, j, s, r=cells: r[i][j - i][s], cg.start)
        t_dense = _trees(vt, g, words, cky.dense_codes(vt, bp, b, L), cg.start)
        assert t_sparse == t_dense
        # the builder viterbi_corpus uses (subtrees shared over the batch), twice in one batch
        fast = cky.sparse_trees(vt, [tuple(words)] * 2, [cells] * 2, cg.start)
        assert [str(t) for t, _ in fast] == [t_sparse] * 2 and [v for _, v in fast] == [ent[0]] * 2


@settings(max_examples=40, deadline=None, derandomize=True)
@given(corpus(cyclic=True))
def test_batch_equals_one_by_one(case):
    g, sents = case
    together = viterbi_corpus(g, sents + sents[::-1])
    alone = [viterbi_corpus(g, [s])[0] for s in sents]
    for a, b in zip(together, alone + alone[::-1]):
        assert (a is None) == (b is None)
        if a is not None:
            assert a[1] == b[1] and str(a[0]) == str(b[0])


def test_ties_are_deterministic_and_dense_equals_sparse():
    g = Grammar.from_text("S -> A [0.5] | B [0.5] | S S [0.0]\nA -> a [1.0]\nB -> a [1.0]")
    g2 = Grammar.from_text("S -> S S [0.5] | a [0.5]")  # every bracketing ties
    first = [viterbi_corpus(g, [["a"]])[0], viterbi_corpus(g2, [["a"] * 5])[0]]
    for _ in range(3):
        again = [viterbi_corpus(g, [["a"], ["a"]])[0], viterbi_corpus(g2, [["a"] * 4, ["a"] * 5])[1]]
        assert [str(t) for t, _ in again] == [str(t) for t, _ in first]
    assert first[1][1] == pytest.approx(9 * math.log(0.5))


def test_dense_charts_go_to_the_numpy_batch():
    """``S -> S S | a`` fills every cell: past VITERBI_SPARSE_CHECK words the sparse chart
    hands the sentence to the dense batch; the answers still match Earley's."""
    g = Grammar.from_text("S -> S S [0.3] | S S S [0.2] | a [0.4] | b [0.1]")
    cg = _compiled(g)
    vt = cky.viterbi_tables(_binarized(cg), cg.log_probs)
    long = [["a", "b"] * 6, ["a"] * 11, ["b"] * 3]
    toks = [cg.codes(s) for s in long]
    charts = cky.viterbi_sparse(vt, toks)
    assert charts[0] is None and charts[1] is None and charts[2] is not None
    for words, (tree, lp) in zip(long, viterbi_corpus(g, long)):
        assert lp == pytest.approx(earley(g, words).viterbi()[1], rel=1e-9)
        assert tree.log_prob(g) == pytest.approx(lp, rel=1e-9)
    ours = viterbi_corpus(g, long, dense=False)
    assert [r[1] for r in ours] == pytest.approx([r[1] for r in viterbi_corpus(g, long)], rel=1e-9)


def test_long_and_unparsable_sentences():
    g = Grammar.from_text("S -> a S [0.5] | a [0.5]")
    words = ["a"] * (cky.VITERBI_MAX_LEN + 5)  # beyond the charts: the Earley forest
    got = viterbi_corpus(g, [words, ["a", "a"], ["a"] * 3])
    assert got[0][1] == pytest.approx(len(words) * math.log(0.5))
    assert got[1][1] == pytest.approx(2 * math.log(0.5))
    g2 = Grammar.from_text("S -> a b [1.0]\nT -> c [1.0]")
    assert viterbi_corpus(g2, [["b", "a"], ["a", "b"], ["c"]]) [0] is None
    assert viterbi_corpus(g2, [["c"]]) == [None]
    assert viterbi_corpus(g2, []) == []


@settings(max_examples=30, deadline=None, derandomize=True)
@given(st.lists(st.lists(st.sampled_from(TERMS), max_size=3), min_size=1, max_size=3),
       st.text(alphabet="xyz_", min_size=1, max_size=4), st.data())
def test_unknown_terminals_are_named(sents, bad, data):
    g = Grammar.from_text("S -> a S [0.5] | b [0.3] | c [0.2]")
    k = data.draw(st.integers(0, len(sents) - 1))
    sents[k] = sents[k] + [bad]
    with pytest.raises(UnknownTerminalError, match=repr(bad)):
        viterbi_corpus(g, sents)


def test_charts_leave_no_reference_cycles():
    """The charts and tree builders free everything by reference counting: a call leaves no
    cyclic garbage for the collector (which would otherwise keep every chart of a loop of calls
    alive until its next pass), on the sparse path and on the dense NumPy batch alike."""
    import gc

    sparse = Grammar.from_text("S -> a S b [0.4] | a b [0.3] | c [0.3]")
    dense = Grammar.from_text("S -> S S [0.3] | S S S [0.2] | a [0.4] | b [0.1]")
    cases = [(sparse, [["a", "c", "b"], ["a", "a", "b", "b"]]), (dense, [["a", "b"] * 6, ["a"] * 3])]
    for g, sents in cases:
        viterbi_corpus(g, sents)  # tables built outside the check
    gc.collect(0)  # only the youngest generation: a call's objects are all new (and it is quick)
    was = gc.isenabled()
    gc.disable()
    try:
        for g, sents in cases:
            assert all(r is not None for r in viterbi_corpus(g, sents))
            assert gc.collect(0) == 0
    finally:
        if was:
            gc.enable()

