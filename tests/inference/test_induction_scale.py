"""Long sequences: the chunk domain is sampled, not enumerated (inference/operators.py)."""

import math
import random
from collections import Counter

import torch

import pgm.inference.operators as ops
from pgm.grammar import Grammar, least_general_grammar
from pgm.inference.induction import GrammarMH, prune_unused
from pgm.inference.operators import SampledChunks, SpanChoice, domains
from pgm.models.grammar_prior import MDLPrior
from pgm.sim.demos import TICTACTOE_TURNS

TTT = [turn for turn, count in TICTACTOE_TURNS for _ in range(count)]


def test_sampled_chunks_cover_the_enumerated_domain_with_span_frequencies():
    g = Grammar.from_text("S -> a b a b c | c a b\nA -> a b c a")
    sc = SampledChunks(g)
    spans = [sc.span(k) for k in range(sc.total)]
    # brute force: every (i, j) with j - i >= 2, minus the whole body of a one-production rule set
    brute = [p.rhs[i:j] for p in g.productions for i in range(len(p.rhs)) for j in range(i + 2, len(p.rhs) + 1)
             if not (len(g.rules[p.lhs]) == 1 and (i, j) == (0, len(p.rhs)))]
    assert Counter(spans) == Counter(brute)
    assert set(spans) == set(domains(g).chunk)
    site = SpanChoice(sc)
    for k, seq in enumerate(spans):
        assert sc.span(site.index(seq)) == seq
        assert float(site.log_prob(torch.tensor(k))) == math.log(spans.count(seq) / sc.total)
    assert site.index(("c", "c")) is None and ("c", "c") not in sc


def test_the_sampled_chunk_proposal_round_trips_in_the_chain(monkeypatch):
    monkeypatch.setattr(ops, "ENUMERATED_SPANS", 0)
    res = GrammarMH(MDLPrior(), steps=30, temperature=3.0, progress_bar=False).fit(TTT, seed=0, check=True)
    assert any(r.op == "chunk" and r.accepted for r in res.history)


def test_a_long_sequence_gets_a_sampled_domain_and_the_chain_runs():
    rng = random.Random(0)
    seqs = [tuple(rng.choice("abcdefgh") for _ in range(600))]
    d = domains(least_general_grammar(seqs))
    assert isinstance(d.chunk, SampledChunks) and d.size("chunk") == 600 * 599 // 2 - 1   # not the whole body
    res = GrammarMH(MDLPrior(), steps=3, progress_bar=False).fit(seqs, seed=1)
    assert res.steps == 3 and math.isfinite(res.log_posterior)


def test_prune_unused_drops_unreachable_and_zero_rules():
    g = Grammar.from_text("S -> A [0.5] | b [0.5]\nA -> a [1.0]\nB -> S [1.0]")
    assert {p.lhs for p in prune_unused(g).productions} == {"S", "A"}
    g0 = g.with_probs([1.0, 0.0, 1.0, 1.0], normalize=True)
    assert {p.key for p in prune_unused(g0).productions} == {("S", ("A",)), ("A", ("a",))}


def test_the_induction_memory_estimate_counts_each_distinct_sequence_once():
    from pgm.budget import induction_bytes

    a, b = tuple("abc" * 100), tuple("ab" * 10)
    assert induction_bytes([a] * 10 + [b]) == induction_bytes([a, b]) == induction_bytes([b, a, a])
    assert induction_bytes([a, b]) > induction_bytes([a]) > 0


from hypothesis import given, settings
from hypothesis import strategies as st


@settings(max_examples=6, deadline=None)
@given(st.integers(70, 160), st.integers(0, 2 ** 16))
def test_a_forest_too_large_for_the_budget_is_refused_before_it_is_built(n, seed):
    """An ambiguous proposal over a long sequence (S -> S S: ~n^3/6 forest edges) raises
    BudgetError from the probe charts, before the whole chart exists; the scorer then still
    scores a grammar whose forest fits (a right-linear one)."""
    import pytest

    from pgm.budget import budget_setting
    from pgm.errors import BudgetError
    from pgm.inference.incremental import IncrementalScorer

    rng = random.Random(seed)
    s = tuple(rng.choice("ab") for _ in range(n))
    sc = IncrementalScorer([s, s[:5]], MDLPrior())
    ambiguous = Grammar.from_text("S -> S S [0.4] | a [0.3] | b [0.3]")
    with budget_setting("1MB"):
        with pytest.raises(BudgetError, match=f"{n}-symbol sequence"):
            sc.score(ambiguous)
        right = Grammar.from_text("S -> a S [0.3] | b S [0.3] | a [0.2] | b [0.2]")   # linear chart
        assert math.isfinite(sc.score(right).log_likelihood)
