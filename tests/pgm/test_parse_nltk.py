"""pgm's Earley forests and `pgm parse` against NLTK's exhaustive probabilistic chart parser."""

import io
import json
import math
import random
from contextlib import redirect_stdout

import nltk
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pgm.cli import main
from pgm.grammar import Grammar
from pgm.parse import earley, log_probability
from pgm.tree import Tree


def random_pcfg(rng):
    """A random PCFG that is not in CNF: right-hand sides of length 1-4 mixing terminals and
    nonterminals, unit productions (acyclic: N_i -> N_j only for j > i), left recursion."""
    n_nt = rng.randint(2, 4)
    nts = [f"X{i}" for i in range(n_nt)]
    terms = ["a", "b", "c", "d"][: rng.randint(2, 4)]
    prods = []
    for i, a in enumerate(nts):
        rhss = {(rng.choice(terms),)}
        for _ in range(rng.randint(1, 4)):
            length = rng.choice([1, 2, 2, 3, 4])
            if length == 1 and i + 1 < n_nt:
                rhss.add((rng.choice(nts[i + 1:]),))
            elif length > 1:
                rhss.add(tuple(rng.choice(nts + terms) for _ in range(length)))
        w = [rng.random() + 0.05 for _ in rhss]
        prods += [(a, r, x / sum(w)) for r, x in zip(sorted(rhss), w)]
    return Grammar(prods, normalize=True)


def generate(grammar, rng, max_len):
    def gen(sym, budget):
        if grammar.is_terminal(sym):
            return [sym]
        if budget[0] <= 0:
            raise RecursionError
        budget[0] -= 1
        rules = grammar.rules[sym]
        p = rng.choices(rules, weights=[r.prob for r in rules])[0]
        return [w for x in p.rhs for w in gen(x, budget)]

    for _ in range(200):
        try:
            s = gen(grammar.start, [25])
        except RecursionError:
            continue
        if len(s) <= max_len:
            return s
    return [grammar.terminals[0]]


def nltk_parses(grammar, words):
    parser = nltk.InsideChartParser(grammar.to_nltk(), beam_size=0)
    return list(parser.parse_all(words))


def cases(seed, n_grammars, per_grammar=3, max_len=6):
    rng = random.Random(seed)
    out = []
    for _ in range(n_grammars):
        g = random_pcfg(rng)
        for _ in range(per_grammar):
            out.append((g, generate(g, rng, max_len)))
        out.append((g, [rng.choice(g.terminals) for _ in range(rng.randint(1, 4))]))
    return out


@pytest.mark.parametrize("grammar,words", cases(seed=11, n_grammars=30))
def test_forest_agrees_with_nltk(grammar, words):
    parses = nltk_parses(grammar, words)
    forest = earley(grammar, words)
    assert forest.n_trees() == len(parses)
    if not parses:
        assert forest.log_inside() == -math.inf
        return
    total = math.fsum(t.prob() for t in parses)
    assert math.exp(forest.log_inside()) == pytest.approx(total, rel=1e-10)
    best = max(t.prob() for t in parses)
    assert math.exp(forest.viterbi()[1]) == pytest.approx(best, rel=1e-10)
    # the very same set of trees
    ours = {str(t) for t, _ in forest.kbest(len(parses) + 1)}
    theirs = {str(Tree.from_nltk(t)) for t in parses}
    assert ours == theirs


@pytest.mark.parametrize("grammar,words", cases(seed=23, n_grammars=6, per_grammar=2))
def test_cli_parse_agrees_with_nltk(grammar, words, tmp_path):
    path = tmp_path / "g.txt"
    path.write_text(grammar.to_nltk_string())  # NLTK's own PCFG string as the grammar file
    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = main(["parse", str(path), *words, "--json"])
    assert rc == 0
    out = json.loads(buf.getvalue())
    parses = nltk_parses(grammar, words)
    total = math.fsum(t.prob() for t in parses)
    assert out["probability"] == pytest.approx(total, rel=1e-10)
    assert out["n_trees"] == len(parses)
    if parses:
        best = max(parses, key=lambda t: t.prob())
        assert out["log_probability"] == pytest.approx(math.log(total), rel=1e-10)
        assert out["viterbi"]["probability"] == pytest.approx(best.prob(), rel=1e-10)
        assert Tree.from_string(out["viterbi"]["tree"]).log_prob(grammar) == pytest.approx(math.log(best.prob()))
    else:
        assert out["log_probability"] is None and out["viterbi"] is None


def test_batch_agrees_with_nltk():
    rng = random.Random(5)
    g = random_pcfg(rng)
    sents = [generate(g, rng, 6) for _ in range(8)]
    got = log_probability(g, sents).tolist()
    for s, lp in zip(sents, got):
        total = math.fsum(t.prob() for t in nltk_parses(g, s))
        assert math.exp(lp) == pytest.approx(total, rel=1e-10)


# Hypothesis: grammars drawn symbol by symbol (any mix of terminals and nonterminals on the right,
# unit productions only towards later nonterminals so that NLTK's exhaustive parser terminates).
SYMBOLS_T = ["a", "b", "c"]


@st.composite
def pcfg_and_sentence(draw):
    n_nt = draw(st.integers(1, 3))
    nts = [f"N{i}" for i in range(n_nt)]
    prods = []
    for i, lhs in enumerate(nts):
        rhss = {(draw(st.sampled_from(SYMBOLS_T)),)}
        for _ in range(draw(st.integers(0, 3))):
            length = draw(st.integers(1, 4))
            if length == 1:
                pool = nts[i + 1:] + SYMBOLS_T
                rhss.add((draw(st.sampled_from(pool)),))
            else:
                rhss.add(tuple(draw(st.sampled_from(nts + SYMBOLS_T)) for _ in range(length)))
        weights = [draw(st.integers(1, 9)) for _ in rhss]
        prods += [(lhs, r, w) for r, w in zip(sorted(rhss), weights)]
    g = Grammar(prods, normalize=True)
    words = draw(st.lists(st.sampled_from(list(g.terminals)), min_size=1, max_size=5))
    return g, words


@settings(max_examples=40, deadline=None, derandomize=True)
@given(pcfg_and_sentence())
def test_hypothesis_grammars_agree_with_nltk(case):
    grammar, words = case
    parses = nltk_parses(grammar, words)
    forest = earley(grammar, words)
    assert forest.n_trees() == len(parses)
    total = math.fsum(t.prob() for t in parses)
    got = math.exp(forest.log_inside())
    assert got == pytest.approx(total, rel=1e-10, abs=1e-300)
