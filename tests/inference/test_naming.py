"""Readable nonterminal names (inference/naming.py): unique, bounded, never a terminal, and a
renaming only: the same productions and probabilities, so every sentence keeps its probability."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pgm.grammar import Grammar, Production
from pgm.inference.naming import readable_names, shortest_yields
from pgm.parse import log_probability

# terminals that look like the names the namer makes, to provoke clashes
TERMS = ("a", "b", "c", "A", "B_OR_C", "LIKE_A", "a b", "x#y", "→", "A_REPEAT", "take_board_" * 4)


@st.composite
def grammars(draw):
    n_nt = draw(st.integers(1, 5))
    nts = ["START"] + [f"N{i}" for i in range(1, n_nt)]
    terms = draw(st.lists(st.sampled_from(TERMS), min_size=1, max_size=5, unique=True))
    symbols = nts + terms
    prods = []
    for a in nts:
        rhss = draw(st.lists(st.lists(st.sampled_from(symbols), min_size=1, max_size=4).map(tuple),
                             min_size=1, max_size=4, unique=True))
        weights = draw(st.lists(st.floats(0.01, 1.0), min_size=len(rhss), max_size=len(rhss)))
        prods += [Production(a, rhs, w / sum(weights)) for rhs, w in zip(rhss, weights)]
    return Grammar(prods, "START", normalize=True)


def _brute_shortest(g, a, limit=4):
    """Length of ``a``'s shortest yield if it is at most ``limit``, else None: every sentential form
    of at most ``limit`` symbols (the grammars have no empty right-hand sides, so forms never
    shrink), expanded leftmost, exhaustively."""
    frontier, seen, best = [(a,)], {(a,)}, None
    while frontier:
        f = frontier.pop()
        i = next((i for i, s in enumerate(f) if s in g.nonterminal_index), None)
        if i is None:
            best = len(f) if best is None else min(best, len(f))
            continue
        for p in g.rules[f[i]]:
            new = f[:i] + p.rhs + f[i + 1:]
            if len(new) <= limit and new not in seen:
                seen.add(new)
                frontier.append(new)
    return best


@settings(max_examples=40, deadline=None)
@given(grammars(), st.integers(8, 40))
def test_names_are_unique_bounded_and_only_rename(g, max_len):
    named = readable_names(g, max_len=max_len)
    new = [a for a in named.nonterminals if a != g.start]
    assert named.start == g.start and len(named.nonterminals) == len(g.nonterminals)
    assert len(set(named.nonterminals)) == len(named.nonterminals)            # unique
    assert not set(named.nonterminals) & set(g.terminals)                     # never a terminal
    assert set(named.terminals) == set(g.terminals)
    assert all(len(a) <= max_len and a.replace("_", "").isalnum() and a.isascii() for a in new)
    assert named.isomorphic(g)                                                # same rules and probabilities
    assert Grammar.from_text(named.to_text()) == named
    ys = shortest_yields(g)
    sentences = [y for y in ys.values() if y is not None and len(y) <= 12]
    if sentences:                                                              # same probability after renaming
        before, after = log_probability(g, sentences), log_probability(named, sentences)
        assert after.tolist() == pytest.approx(before.tolist(), abs=1e-12)
    y = ys[g.start]
    if y is not None and len(y) <= 12:
        assert float(log_probability(g, [y])[0]) > -math.inf                  # a real yield of the start


@settings(max_examples=40, deadline=None)
@given(grammars())
def test_shortest_yields_are_shortest(g):
    for a, y in shortest_yields(g).items():
        brute = _brute_shortest(g, a)
        assert brute == (len(y) if y is not None and len(y) <= 4 else None)


def test_bad_max_len_is_an_error():
    with pytest.raises(ValueError, match="max_len"):
        readable_names(Grammar.from_text("S -> A\nA -> a"), max_len=3)
