"""Earley at scale: prediction filtered by FIRST sets (a start symbol with many alternatives),
long left-/right-recursive sentences (prefix probability in closed form), the batch corpus
parse.  Oracles are closed forms and the unfiltered definitions, never stored numbers."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from pgm import Grammar
from pgm.grammar import least_general_grammar
from pgm.parse import _Chart, _compiled, compile_forests, earley, log_probability, prefix_log_probability


def _corpus(n_distinct: int, seed: int = 0):
    rng = random.Random(seed)
    out: dict[tuple, int] = {}
    while len(out) < n_distinct:
        s = tuple(rng.choice("abcd") for _ in range(rng.randint(2, 6)))
        out[s] = out.get(s, 0) + rng.randint(1, 3)
    return [s for s, c in out.items() for _ in range(c)], out


def test_many_start_alternatives_predict_only_what_can_begin_with_the_next_word():
    seqs, counts = _corpus(300)
    g = least_general_grammar(seqs)
    cg = _compiled(g)
    total = sum(counts.values())
    # Exact probabilities: the least-general grammar gives each sequence its relative frequency.
    ll = log_probability(g, list(counts))
    np.testing.assert_allclose(ll.numpy(), [math.log(c / total) for c in counts.values()], rtol=1e-12)
    for s in list(counts)[:20]:
        chart = _Chart(cg, cg.codes(s))
        # Set 0 holds one START -> DEMOi item per sequence that begins with s[0], no others.
        begins = sum(1 for t in counts if t[0] == s[0])
        assert len(chart.items[0]) == begins
        assert len(chart.predicted[0]) == begins + 1
        assert not chart.predicted[len(s)]


def test_first_sets_match_their_definition():
    g = Grammar.from_text("""S -> A b [0.5] | B [0.5]
                             A -> A a [0.3] | c [0.7]
                             B -> S d [0.2] | C [0.8]
                             C -> e [1.0]""")
    cg = _compiled(g)
    name = {cg.V + i: t for t, i in g.terminal_index.items()}
    first = {g.nonterminals[a]: {name[t] for t in cg.first[a]} for a in range(cg.V)}
    assert first == {"S": {"c", "e"}, "A": {"c"}, "B": {"c", "e"}, "C": {"e"}}
    # and the parser still agrees with NLTK-free brute force: P("c b") = .5*.7, P("e") = .5*.8
    assert math.isclose(earley(g, ["c", "b"]).log_inside(), math.log(0.5 * 0.7), rel_tol=1e-12)
    assert math.isclose(earley(g, ["e"]).log_inside(), math.log(0.5 * 0.8), rel_tol=1e-12)


@pytest.mark.parametrize("text", ["S -> a S [0.4] | a [0.6]", "S -> S a [0.4] | a [0.6]",
                                  "S -> a B [0.4] | a [0.6]\nB -> b S [1.0]"])
def test_2000_word_recursive_sentence_parses_prints_and_prefix_scores_in_a_linear_chart(text):
    """P(w_1..w_n is a prefix) = 0.4^(#S - 1): the sentence holds at least that many S's, for
    left and right recursion (and a right-recursive chain through two nonterminals).  The chart
    stays linear in n (Leo's deterministic right-recursion chains: without them the
    right-recursive chart holds every span, n^2/2 = 2,000,000 complete items)."""
    n = 2000
    g = Grammar.from_text(text)
    words = (["a"] * n) if "B" not in text else (["a", "b"] * (n // 2))[:n - 1]
    n_s = sum(w == "a" for w in words)
    assert words[-1] == "a"
    lp = prefix_log_probability(g, words)
    assert math.isclose(lp, (n_s - 1) * math.log(0.4), rel_tol=1e-10)
    cg = _compiled(g)
    chart = _Chart(cg, cg.codes(words))
    size = sum(len(x) for x in chart.items) + sum(len(x) for x in chart.done)
    assert size <= 8 * len(words)
    f = earley(g, words)
    tree, vlp = f.viterbi()
    assert math.isclose(f.log_inside(), vlp, rel_tol=1e-12)  # unambiguous: one tree
    assert math.isclose(vlp, (n_s - 1) * math.log(0.4) + math.log(0.6), rel_tol=1e-10)
    assert tree.leaves() == tuple(words) and str(tree).count("(") == f.n_nodes


def test_corpus_compile_equals_one_forest_per_sentence():
    seqs, counts = _corpus(40, seed=3)
    g = Grammar.from_text("""S -> S S [0.3] | A [0.4] | B [0.3]
                             A -> a [0.5] | c [0.25] | A b [0.25]
                             B -> b [0.4] | d [0.3] | B A [0.3]""")
    corpus = compile_forests(g, seqs)
    ll = corpus.log_likelihoods(_compiled(g).log_probs)
    single = [earley(g, s).log_inside() for s in corpus.sentences]
    np.testing.assert_allclose(ll, single, rtol=1e-10)


def test_viterbi_corpus_equals_one_sentence_at_a_time():
    import torch

    from pgm.compiled import sample
    from pgm.parse import viterbi_corpus

    g = Grammar.from_text("""S -> S S [0.3] | A [0.4] | B [0.3]
                             A -> a [0.5] | c [0.25] | A b [0.25]
                             B -> b [0.4] | d [0.3] | B A [0.3]""")
    batch = sample(g, 40, generator=torch.Generator().manual_seed(4), max_length=8, on_limit="truncate")
    sents = [batch.sentence(i) for i in range(40) if not bool(batch.truncated[i])]
    sents += [("d", "a"), ("a",) * 9, ("b", "b")] + sents[:5]  # duplicates; one without a tree? no: all parse
    unparsable = Grammar.from_text("S -> a b [1.0]")
    assert viterbi_corpus(unparsable, [("a", "b"), ("b", "a"), ("a", "b")])[1] is None
    got = viterbi_corpus(g, sents)
    assert len(got) == len(sents)
    for s, res in zip(sents, got):
        ref = earley(g, s).viterbi()
        assert math.isclose(res[1], ref[1], rel_tol=1e-12)
        assert res[0].leaves() == tuple(s)
        assert math.isclose(res[0].log_prob(g), res[1], rel_tol=1e-12)  # the tree has that score


# ---------------------------------------------------------------- long unit / left-corner chains
from hypothesis import given, settings, strategies as st  # noqa: E402

from pgm.errors import GrammarError  # noqa: E402
from pgm.parse import _solve_left_corner, _spectral_radius  # noqa: E402


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 12), density=st.floats(0.0, 0.6), seed=st.integers(0, 2**31 - 1))
def test_spectral_radius_by_components_equals_dense(n, density, seed):
    rng = np.random.default_rng(seed)
    M = rng.random((n, n)) * (rng.random((n, n)) < density)
    assert _spectral_radius(M) == pytest.approx(float(np.max(np.abs(np.linalg.eigvals(M)))), abs=1e-9)


@pytest.mark.parametrize("n", [40, 300])  # dense and sparse branch
def test_left_corner_solve_equals_dense_solve(n):
    rng = np.random.default_rng(n)
    rows, cols = np.nonzero(rng.random((n, n)) < 3.0 / n)
    vals = rng.random(len(rows)) * 0.2
    L = np.zeros((n, n))
    np.add.at(L, (rows, cols), vals)
    rhs = rng.random(n)
    x = _solve_left_corner(n, list(rows), list(cols), list(vals), rhs)
    np.testing.assert_allclose(x, np.linalg.solve(np.eye(n) - L, rhs), rtol=1e-10, atol=1e-12)


def test_left_corner_solve_refuses_probability_one_left_recursion():
    for n in (3, 300):
        with pytest.raises(GrammarError):
            _solve_left_corner(n, [0], [0], [1.0], np.ones(n))


def test_long_unit_chain_prefix_and_parse():
    """A 3,000-rule unit chain predicts 3,001 nonterminals at position 0; the left-corner system
    and the termination check stay sparse, and the prefix probability is exactly 1."""
    n = 3000
    rules = "\n".join(f"N{i} -> N{i + 1} [1.0]" for i in range(n)) + f"\nN{n} -> a [0.5] | b [0.5]\n"
    g = Grammar.from_text(rules)
    assert prefix_log_probability(g, ["a"]) == pytest.approx(math.log(0.5), abs=1e-12)
    assert prefix_log_probability(g, ["a", "a"]) == -math.inf
    assert earley(g, ["b"]).log_inside() == pytest.approx(math.log(0.5), abs=1e-12)
