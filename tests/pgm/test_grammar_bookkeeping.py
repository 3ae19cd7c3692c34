"""The MH chain's cheap bookkeeping paths in pgm.grammar give what the general ones give:
``with_probs`` (re-weights without rebuilding the layout) against the constructor,
``canonical_production_keys`` against a direct labelling, the canonical form invariant under a
renaming of the nonterminals, and bad probabilities rejected by ``with_probs`` as by the
constructor."""

import math
import random

import pytest
from hypothesis import given, settings, strategies as st

from pgm.errors import GrammarError
from pgm.grammar import Grammar, Production, canonical_form, canonical_production_keys, least_general_grammar

ATTRS = ("start", "nonterminals", "terminals", "rules", "nonterminal_index", "terminal_index", "production_index")


def _grammar():
    return Grammar.from_text("S -> A B [0.5] | a A [0.5]\nA -> a [0.3] | B b [0.7]\nB -> b [1.0]\n")


def _rebuilt(g, values, normalize):
    return Grammar([Production(p.lhs, p.rhs, v) for p, v in zip(g.productions, values)], g.start,
                   normalize=normalize)


@pytest.mark.parametrize("normalize", [True, False])
def test_with_probs_equals_the_constructor(normalize):
    rng = random.Random(0)
    g = least_general_grammar([("a", "b"), ("a", "b", "b"), ("b", "a")] * 2 + [("a", "b")])
    g = _grammar() if not normalize else g
    for _ in range(20):
        if normalize:
            values = [rng.random() + 0.01 for _ in g.productions]
        else:
            values = [p.prob for p in g.productions]
        fast, slow = g.with_probs(values, normalize=normalize), _rebuilt(g, values, normalize)
        assert [(p.lhs, p.rhs, p.prob) for p in fast.productions] == [(p.lhs, p.rhs, p.prob) for p in slow.productions]
        for a in ATTRS:
            assert getattr(fast, a) == getattr(slow, a), a
        assert fast == slow and hash(fast) == hash(slow)
        assert fast.index.rhs.tolist() == slow.index.rhs.tolist()


def test_canonical_production_keys_label_each_production():
    g = _grammar()
    key, colour = canonical_form(g)
    want = [(colour[p.lhs], tuple(("N", colour[s]) if s in colour else ("T", s) for s in p.rhs))
            for p in g.productions]
    assert canonical_production_keys(g, colour) == want


def test_canonical_form_is_invariant_under_renaming():
    g = least_general_grammar([("a", "b", "c"), ("a", "c"), ("b", "b", "a", "c")])
    ren = {a: f"X{len(g.nonterminals) - i}" for i, a in enumerate(g.nonterminals)}
    ren[g.start] = g.start
    h = Grammar([Production(ren[p.lhs], tuple(ren.get(s, s) for s in p.rhs), p.prob)
                 for p in reversed(g.productions)], g.start)
    assert canonical_form(g)[0] == canonical_form(h)[0]
    assert canonical_form(g, with_probs=True)[0] == canonical_form(h, with_probs=True)[0]
    other = Grammar([Production(p.lhs, p.rhs[::-1], p.prob) for p in g.productions], g.start)
    assert canonical_form(other)[0] != canonical_form(g)[0]


BAD = st.sampled_from([-0.5, -1e-300, math.inf, -math.inf, math.nan])


@settings(max_examples=40, deadline=None)
@given(bad=BAD, where=st.integers(0, 4), normalize=st.booleans())
def test_with_probs_rejects_bad_probabilities_like_the_constructor(bad, where, normalize):
    g = _grammar()
    values = [p.prob for p in g.productions]
    values[where % len(values)] = bad
    with pytest.raises(GrammarError) as fast:
        g.with_probs(values, normalize=normalize)
    with pytest.raises(GrammarError) as slow:
        _rebuilt(g, values, normalize)
    assert str(fast.value) == str(slow.value)


@settings(max_examples=20, deadline=None)
@given(scale=st.floats(0.0, 10.0), normalize=st.booleans())
def test_with_probs_sums_like_the_constructor(scale, normalize):
    """Zero sums under ``normalize`` and sums away from 1 without it: the same error or none."""
    g = _grammar()
    values = [p.prob * scale for p in g.productions]
    outcomes = []
    for build in (lambda: g.with_probs(values, normalize=normalize), lambda: _rebuilt(g, values, normalize)):
        try:
            outcomes.append([p.prob for p in build().productions])
        except GrammarError as e:
            outcomes.append(str(e))
    assert outcomes[0] == outcomes[1]
