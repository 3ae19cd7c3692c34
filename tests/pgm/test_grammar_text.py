"""Grammar text format, thesis-style printing, isomorphism, GR 4.6 and derivations."""

from __future__ import annotations

import random
from fractions import Fraction

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pgm.errors import DataError, GrammarError, UnknownTerminalError
import torch

from pgm.grammar import (Grammar, Production, canonical_form, derivation_from_tree, least_general_grammar,
                         production_probs, tree_from_derivation)
from pgm.tree import Tree

GR_4_7 = """
START -> MOVE [1.0]
MOVE -> pick_near TO [0.4] | pick_far TO [0.6]
TO -> LEFT home [0.47] | RIGHT home [0.53]
LEFT -> close place_left open [1.0]
RIGHT -> close place_right open [1.0]
"""


# -- random grammars -----------------------------------------------------------------------------

@st.composite
def grammars(draw):
    n_nt = draw(st.integers(1, 4))
    nts = ["START"] + [f"N{i}" for i in range(1, n_nt)]
    terms = draw(st.lists(st.sampled_from(["a", "b", "c", "place left", "it's", "x#y", "→a", "1.5"]),
                          min_size=1, max_size=4, unique=True))
    symbols = nts + terms
    prods = []
    for a in nts:
        rhss = draw(st.lists(st.lists(st.sampled_from(symbols), min_size=1, max_size=3).map(tuple),
                             min_size=1, max_size=3, unique=True))
        weights = draw(st.lists(st.floats(0.01, 1.0), min_size=len(rhss), max_size=len(rhss)))
        total = sum(weights)
        prods += [Production(a, rhs, w / total) for rhs, w in zip(rhss, weights)]
    return Grammar(prods, "START", normalize=True)


def rename(grammar: Grammar, mapping: dict[str, str]) -> Grammar:
    """The same grammar with nonterminals renamed and productions listed in shuffled order."""
    prods = [Production(mapping.get(p.lhs, p.lhs), tuple(mapping.get(s, s) for s in p.rhs), p.prob)
             for p in grammar.productions]
    random.Random(len(prods)).shuffle(prods)
    return Grammar(prods, mapping.get(grammar.start, grammar.start))


@settings(max_examples=60, deadline=None)
@given(grammars())
def test_text_round_trip_is_exact(g):
    assert Grammar.from_text(g.to_text()) == g
    back = Grammar.from_text(g.to_text())
    assert back.productions == g.productions and back.start == g.start


@settings(max_examples=60, deadline=None)
@given(grammars(), st.randoms(use_true_random=False))
def test_isomorphic_up_to_renaming(g, rnd):
    others = [a for a in g.nonterminals if a != g.start]
    new_names = [f"R{i}" for i in range(len(others))]
    rnd.shuffle(new_names)
    mapping = dict(zip(others, new_names))
    h = rename(g, mapping)
    assert g.isomorphic(h) and h.isomorphic(g)
    found = g.isomorphism(h)
    assert found is not None
    # The renaming found really maps g onto h.
    assert rename(g, found) == h


@settings(max_examples=40, deadline=None)
@given(grammars())
def test_isomorphic_rejects_changed_probability_or_structure(g):
    i = max(range(len(g.productions)), key=lambda k: g.productions[k].prob)
    p = g.productions[i]
    siblings = [q for q in g.rules[p.lhs] if q is not p]
    if siblings:
        shift = 1e-3
        probs = [q.prob for q in g.productions]
        probs[i] -= shift
        probs[g.productions.index(siblings[0])] += shift
        h = g.with_probs(probs)
        assert not g.isomorphic(h, tol=1e-9)
        assert g.isomorphic(h, tol=2e-3)
    # Appending a terminal to one right-hand side changes the structure.
    prods = list(g.productions)
    extra = Production(p.lhs, p.rhs + ("zz_new",), p.prob)
    prods[i] = extra
    assert not g.isomorphic(Grammar(prods, g.start))


def test_isomorphic_keeps_start_fixed_and_terminals():
    g = Grammar.from_text("S -> A [0.5] | B [0.5]\nA -> a\nB -> b")
    assert g.isomorphic(Grammar.from_text("S -> Y [0.5] | X [0.5]\nX -> a\nY -> b"))
    # Swapping the start with another nonterminal is not a renaming the thesis allows.
    h = Grammar.from_text("S -> a S [0.5] | T [0.5]\nT -> b")
    k = Grammar.from_text("T -> b T [0.5] | S [0.5]\nS -> b")
    assert not h.isomorphic(k)
    # Different terminals are never isomorphic.
    assert not g.isomorphic(Grammar.from_text("S -> A [0.5] | B [0.5]\nA -> a\nB -> c"))
    # Same shape, different wiring: A -> a b vs A -> b a.
    assert not Grammar.from_text("S -> A\nA -> a b").isomorphic(Grammar.from_text("S -> A\nA -> b a"))


def test_isomorphism_needs_backtracking_on_symmetric_grammars():
    # Colour refinement cannot tell A from B here; only a consistent joint choice works.
    g = Grammar.from_text("S -> A B [0.5] | B A [0.5]\nA -> a A [0.5] | a [0.5]\nB -> a B [0.5] | a [0.5]")
    h = Grammar.from_text("S -> Q P [0.5] | P Q [0.5]\nP -> a P [0.5] | a [0.5]\nQ -> a Q [0.5] | a [0.5]")
    assert g.isomorphic(h)
    bad = Grammar.from_text("S -> A B [0.5] | B A [0.5]\nA -> a B [0.5] | a [0.5]\nB -> a A [0.5] | a [0.5]")
    assert not g.isomorphic(bad)


@settings(max_examples=60, deadline=None)
@given(grammars(), st.randoms(use_true_random=False))
def test_canonical_form_is_invariant_under_renaming_and_gives_the_renaming(g, rnd):
    others = [a for a in g.nonterminals if a != g.start]
    new_names = [f"R{i}" for i in range(len(others))]
    rnd.shuffle(new_names)
    h = rename(g, dict(zip(others, new_names)))
    (kg, lg), (kh, lh) = canonical_form(g), canonical_form(h)
    assert kg == kh and canonical_form(g, with_probs=True)[0] == canonical_form(h, with_probs=True)[0]
    assert g.canonical_form() == canonical_form(g)
    assert lg[g.start] == 0 and lh[h.start] == 0
    # Injective labels name the renaming: it maps g onto h's rule structure.
    if len(set(lg.values())) == len(lg):
        inv = {v: b for b, v in lh.items()}
        phi = {a: inv[lg[a]] for a in g.nonterminals}
        renamed = rename(g, phi)
        assert {p.key for p in renamed.productions} == {p.key for p in h.productions}


def test_canonical_form_separates_structure_and_probabilities():
    g = Grammar.from_text("S -> A [0.5] | B [0.5]\nA -> a b [0.3] | b [0.7]\nB -> b")
    h = g.with_probs([0.5, 0.5, 0.6, 0.4, 1.0])
    assert canonical_form(g)[0] == canonical_form(h)[0]
    assert canonical_form(g, with_probs=True)[0] != canonical_form(h, with_probs=True)[0]
    wired = Grammar.from_text("S -> A [0.5] | B [0.5]\nA -> b a [0.3] | b [0.7]\nB -> b")
    assert canonical_form(g)[0] != canonical_form(wired)[0]


# -- the shared parameter form -------------------------------------------------------------------

@settings(max_examples=60, deadline=None)
@given(grammars())
def test_index_matches_the_productions(g):
    ix = g.index
    assert ix is g.index  # built once
    T = len(g.terminals)
    code = {t: i for i, t in enumerate(g.terminals)} | {a: T + i for i, a in enumerate(g.nonterminals)}
    assert (ix.n_terminals, ix.n_nonterminals, ix.n_productions) == (T, len(g.nonterminals), len(g.productions))
    for i, p in enumerate(g.productions):
        a = g.nonterminal_index[p.lhs]
        assert int(ix.lhs[i]) == a
        assert g.rules[p.lhs][int(ix.position[i])] is p
        assert int(ix.first[a]) + int(ix.position[i]) == i
        assert ix.rhs[i, : int(ix.rhs_len[i])].tolist() == [code[s] for s in p.rhs]
        assert bool((ix.rhs[i, int(ix.rhs_len[i]):] == -1).all())
        assert int(ix.n_rhs_terminals[i]) == sum(g.is_terminal(s) for s in p.rhs)
    for a, lhs in enumerate(g.nonterminals):
        row = ix.prods[a]
        want = [g.production_index[p.key] for p in g.rules[lhs]]
        assert row[row >= 0].tolist() == want and int(ix.count[a]) == len(want)
    assert torch.equal(g.lhs_tensor(), ix.lhs)


def test_production_probs_normalises_per_left_side_and_checks():
    g = Grammar.from_text("S -> A [0.5] | B [0.5]\nA -> a [0.3] | b [0.7]\nB -> b")
    assert torch.equal(production_probs(g), g.prob_tensor())
    out = production_probs(g, [2, 6, 1, 3, 5])
    assert out.dtype == torch.float64
    assert out.tolist() == [0.25, 0.75, 0.25, 0.75, 1.0]
    rows = production_probs(g, torch.tensor([[1.0, 1, 1, 1, 2], [1, 3, 3, 1, 1]]), batch=2)
    assert rows.tolist() == [[0.5, 0.5, 0.5, 0.5, 1.0], [0.25, 0.75, 0.75, 0.25, 1.0]]
    assert production_probs(g, [2, 6, 1, 3, 5], normalize=False).tolist() == [2, 6, 1, 3, 5]
    x = torch.tensor([1.0, 1, 1, 3, 1], dtype=torch.float64, requires_grad=True)
    production_probs(g, x)[3].backward()  # 3 / (1 + 3): d/dx3 = 1/16
    assert x.grad.tolist() == [0.0, 0.0, -3 / 16, 1 / 16, 0.0]
    for bad, match in (([1, 1, 1, 1], "shape"), (torch.ones(3, 5), "shape"), ([1, -1, 1, 1, 1], "non-negative"),
                       ([1, float("nan"), 1, 1, 1], "non-negative"), ([1, 1, 0, 0, 1], "positive")):
        with pytest.raises(DataError, match=match):
            production_probs(g, bad, batch=2)
    with pytest.raises(DataError, match="shape"):
        production_probs(g, torch.ones(2, 5))  # a batch only when asked for


# -- thesis notation -------------------------------------------------------------------------------

def test_pretty_is_thesis_style_and_reads_back():
    g = Grammar.from_text(GR_4_7)
    text = g.pretty()
    lines = text.rstrip("\n").split("\n")
    assert len(lines) == len(g.productions)
    assert lines[0].startswith("START → MOVE")
    assert lines[1].startswith("MOVE  → pick_near TO")
    assert lines[2].lstrip().startswith("→ pick_far TO") and lines[2].startswith(" ")
    # Columns line up: every arrow and every opening parenthesis at the same position.
    assert len({ln.index("→") for ln in lines}) == 1
    assert len({ln.rindex("(") for ln in lines}) == 1
    assert lines[3].endswith("(0.47)") and lines[1].endswith("(0.40)")
    assert Grammar.from_text(text) == g
    assert g.pretty(digits=3).split("\n")[1].endswith("(0.400)")


def test_pretty_quotes_odd_terminals():
    g = Grammar.from_text("S -> 'place left' x [0.5] | y [0.5]")
    assert "'place left' x" in g.pretty()
    assert Grammar.from_text(g.pretty()) == g


# -- GR 4.6 ----------------------------------------------------------------------------------------

TTT = {
    ("pick_far", "close", "place_right", "open", "home"): 5,
    ("pick_near", "close", "place_right", "open", "home"): 3,
    ("pick_far", "close", "place_left", "open", "home"): 4,
    ("pick_near", "close", "place_left", "open", "home"): 3,
}


def test_least_general_grammar_is_gr_4_6():
    observations = [seq for seq, c in TTT.items() for _ in range(c)]
    random.Random(3).shuffle(observations)
    g = least_general_grammar(observations)
    assert g.start == "START"
    total = sum(TTT.values())
    assert total == 15
    expected = {seq: Fraction(c, total) for seq, c in TTT.items()}
    start_rules = g.rules["START"]
    assert len(start_rules) == len(TTT)
    for p in start_rules:
        (demo,) = p.rhs
        (inner,) = g.rules[demo]
        assert inner.prob == 1.0
        assert p.prob == pytest.approx(float(expected[inner.rhs]), abs=1e-15)
    # DEMO numbering follows first appearance.
    first = list(dict.fromkeys(observations))
    assert [g.rules[p.rhs[0]][0].rhs for p in start_rules] == first
    assert [p.rhs[0] for p in start_rules] == ["DEMO1", "DEMO2", "DEMO3", "DEMO4"]
    # Against the thesis' printed GR 4.6 (two decimals) up to renaming and rounding.
    thesis = Grammar.from_text("""
        START -> DEMO1 (0.33) | DEMO2 (0.20) | DEMO3 (0.27) | DEMO4 (0.20)
        DEMO1 -> pick_far close place_right open home (1.00)
        DEMO2 -> pick_near close place_right open home (1.00)
        DEMO3 -> pick_far close place_left open home (1.00)
        DEMO4 -> pick_near close place_left open home (1.00)
    """)
    assert g.isomorphic(thesis, tol=0.005)
    assert not g.isomorphic(thesis, tol=1e-9)


def test_least_general_grammar_avoids_name_clashes_and_rejects_empty():
    g = least_general_grammar([("DEMO1", "x"), ("y",)])
    assert "DEMO1" in g.terminals and g.is_nonterminal("DEMO1_")
    with pytest.raises(GrammarError, match="empty"):
        least_general_grammar([("a",), ()])
    with pytest.raises(GrammarError):
        least_general_grammar([])


# -- errors name the line --------------------------------------------------------------------------

@pytest.mark.parametrize("text, line, words", [
    ("S -> a [0.5] | b [0.6]\n", 1, "sum"),
    ("# comment\nS -> a A\nA -> b [0.3] | c [0.3]\n", 3, "sum"),
    ("S -> a\n\nA b c\n", 3, "expected"),
    ("S -> a [x]\n", 1, "probability"),
    ("S -> a [1.5]\n", 1, "out of"),
    ("S -> a\n| b [0.5] c\n", 2, "after a probability"),
    ("S -> a | b\nS -> a\n", 2, "duplicate"),
    ("S -> a | \n", 1, "epsilon"),
    ("| a\n", 1, "continuation"),
    ("S -> 'unterminated\n", 1, "cannot read"),
    ("S -> a -> b\n", 1, "->"),
])
def test_errors_name_the_line(text, line, words):
    with pytest.raises(GrammarError) as info:
        Grammar.from_text(text, source="g.txt")
    assert info.value.line == line
    assert str(info.value).startswith(f"g.txt:{line}: ")
    assert words in str(info.value)


# -- derivations -----------------------------------------------------------------------------------

def test_derivation_round_trip_on_gr_4_7():
    g = Grammar.from_text(GR_4_7)
    tree = Tree.from_string(
        "(START (MOVE pick_far (TO (LEFT close place_left open) home)))")
    d = derivation_from_tree(g, tree)
    assert [g.productions[i].key for i in d] == list(tree.productions())
    assert tree_from_derivation(g, d) == tree
    assert tree.leaves() == ("pick_far", "close", "place_left", "open", "home")


@settings(max_examples=30, deadline=None)
@given(grammars(), st.randoms(use_true_random=False))
def test_derivation_round_trip_on_random_trees(g, rnd):
    # Random leftmost derivation with a node budget; keep only complete ones.
    derivation, stack = [], [g.start]
    while stack and len(derivation) < 30:
        a = stack.pop()
        p = rnd.choice(g.rules[a])
        derivation.append(g.production_index[p.key])
        stack.extend(s for s in reversed(p.rhs) if g.is_nonterminal(s))
    if stack:
        partial = tree_from_derivation(g, derivation, partial=True)
        assert any(g.is_nonterminal(leaf) for leaf in partial.leaves())
        with pytest.raises(DataError, match="incomplete"):
            tree_from_derivation(g, derivation)
        return
    tree = tree_from_derivation(g, derivation + [-1, -1])  # padding is ignored
    assert derivation_from_tree(g, tree) == derivation
    assert tree.log_prob(g) == pytest.approx(sum(__import__("math").log(g.productions[i].prob)
                                                 for i in derivation))


def test_derivation_errors():
    g = Grammar.from_text("START -> A\nA -> a A [0.5] | b [0.5]")
    with pytest.raises(DataError, match="cannot expand"):
        tree_from_derivation(g, [1])
    with pytest.raises(DataError, match="after the tree is complete"):
        tree_from_derivation(g, [0, 2, 2])
    with pytest.raises(DataError, match="not a production index"):
        tree_from_derivation(g, [0, 7])
    with pytest.raises(DataError, match="not in the grammar"):
        derivation_from_tree(g, Tree.from_string("(START (A b b))"))
    with pytest.raises(UnknownTerminalError):
        derivation_from_tree(g, Tree.from_string("(START (A z))"))
    with pytest.raises(DataError, match="not complete"):
        derivation_from_tree(g, Tree("START", ("A",)))


def test_nltk_start_directive_sets_the_start_symbol_and_matches_nltk():
    import nltk

    text = "%start S\nNP -> 'a' [0.5] | 'b' [0.5]\nS -> NP VP [1.0]\nVP -> 'c' [1.0]\n"
    g = Grammar.from_text(text)
    assert g.start == str(nltk.PCFG.fromstring(text).start()) == "S"
    assert g.nonterminals[0] == "S"
    assert Grammar.from_text(g.to_text()) == g


@pytest.mark.parametrize("text, problem", [
    ("%start\nS -> a [1.0]", "directive"),
    ("%foo S\nS -> a [1.0]", "directive"),
    ("%start X\nS -> a [1.0]", "no production"),
    ("%start S\n%start S\nS -> a [1.0]", "second %start"),
])
def test_bad_directives_name_the_line(text, problem):
    with pytest.raises(GrammarError, match=problem):
        Grammar.from_text(text)


def test_lhs_tensor_equals_the_index_column_before_and_after_the_index_is_built():
    text = "S -> A B [0.5] | B [0.5]\nB -> b [0.3] | A S [0.7]\nA -> a [1.0]"
    fresh = Grammar.from_text(text)
    before = fresh.lhs_tensor()          # built without the index
    assert "_index" not in fresh.__dict__
    indexed = Grammar.from_text(text)
    assert torch.equal(before, indexed.index.lhs) and torch.equal(indexed.lhs_tensor(), indexed.index.lhs)
    assert before.tolist() == [fresh.nonterminal_index[p.lhs] for p in fresh.productions]
