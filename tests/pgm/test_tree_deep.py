"""Deep trees: every Tree method and the tree plot work without recursion (issue 16 item 4,
issue 18 item 4), and agree with a straightforward recursive reference on shallow trees."""

from __future__ import annotations

import sys

import pytest
from hypothesis import given, settings, strategies as st

from pgm import Grammar
from pgm.errors import DataError
from pgm.parse import earley
from pgm.tree import Tree


def _chain(depth: int, right: bool) -> Tree:
    """A right- or left-recursive tree with ``depth`` levels, built bottom-up (no recursion)."""
    t = Tree("S", ("a",))
    for _ in range(depth - 1):
        t = Tree("S", ("a", t) if right else (t, "a"))
    return t


def _rec_str(t) -> str:  # the obvious recursive definition, for shallow trees
    if isinstance(t, str):
        return t
    return "(" + t.label + " " + " ".join(_rec_str(c) for c in t.children) + ")"


def _rec_json(t):
    return t if isinstance(t, str) else [t.label] + [_rec_json(c) for c in t.children]


labels = st.sampled_from(["S", "A", "B", "x1"])
leaves = st.sampled_from(["a", "b", "c"])
trees = st.recursive(st.builds(lambda l, k: Tree(l, tuple(k)), labels, st.lists(leaves, min_size=1, max_size=3)),
                     lambda kids: st.builds(lambda l, k: Tree(l, tuple(k)), labels,
                                            st.lists(st.one_of(kids, leaves), min_size=1, max_size=3)),
                     max_leaves=12)


@settings(max_examples=60, deadline=None)
@given(trees)
def test_iterative_methods_match_the_recursive_definitions(t):
    assert str(t) == _rec_str(t)
    assert t.to_json() == _rec_json(t)
    assert Tree.from_string(str(t)) == t
    assert Tree.from_json(t.to_json()) == t
    assert hash(Tree.from_json(t.to_json())) == hash(t)
    assert eval(repr(t), {"Tree": Tree}) == t
    assert Tree.from_nltk(t.to_nltk()) == t


def test_inequality_is_detected_anywhere():
    a, b = _chain(50, True), _chain(50, True)
    assert a == b and hash(a) == hash(b)
    c = Tree("S", ("a", Tree("S", ("b",))))
    assert c != Tree("S", ("a", Tree("S", ("a",))))
    assert c != Tree("S", ("a", "S"))
    assert _chain(50, True) != _chain(51, True)


@pytest.mark.parametrize("right", [True, False])
def test_every_method_works_far_beyond_the_recursion_limit(right):
    depth = 3 * sys.getrecursionlimit()
    t = _chain(depth, right)
    s = str(t)
    assert s.count("(") == depth and len(t.leaves()) == depth
    back = Tree.from_string(s)
    assert back == t and hash(back) == hash(t)
    assert Tree.from_json(t.to_json()) == t
    assert t.height == depth and len(t) == depth
    assert repr(t).startswith("Tree.from_string(")


def test_malformed_strings_and_json_are_clear_errors():
    for bad in ["(S a", "(S a))", "(S a) (T b)", "S a", "()", ""]:
        with pytest.raises(DataError):
            Tree.from_string(bad)
    for bad in [[], ["S"], ["S", 3], ["S", ["T"]], [1, "a"]]:
        with pytest.raises(DataError):
            Tree.from_json(bad)
    with pytest.raises(DataError) as e:
        Tree.from_string("(S " * 5000)
    assert len(str(e.value)) < 200  # one short line even for a huge input


@pytest.mark.parametrize("text", ["S -> a S [0.5] | a [0.5]", "S -> S a [0.5] | a [0.5]"])
def test_long_sentence_viterbi_tree_prints_and_plots(text, tmp_path):
    """A 1,200-word sentence of a left-/right-recursive grammar: Viterbi tree, printed and
    plotted (compact style), its log-probability equal to the closed form 1200 log 0.5."""
    import math

    from pgm.treeplot import plot_tree

    n = 1200
    g = Grammar.from_text(text)
    tree, lp = earley(g, ["a"] * n).viterbi()
    assert math.isclose(lp, n * math.log(0.5), rel_tol=1e-12)
    assert math.isclose(tree.log_prob(g), lp, rel_tol=1e-12)
    assert tree.leaves() == ("a",) * n and tree.height == n
    assert Tree.from_string(str(tree)) == tree
    fig = plot_tree(tree, g, path=tmp_path / "deep.png")
    assert (tmp_path / "deep.png").stat().st_size > 0
    w, h = fig.get_size_inches()
    assert max(w, h) <= 60
