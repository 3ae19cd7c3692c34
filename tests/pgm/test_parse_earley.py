"""Earley forests against brute-force enumeration of parse trees on tiny grammars."""

import itertools
import math
import random
from collections import Counter

import pytest
import torch
from pyro.distributions.testing.gof import multinomial_goodness_of_fit

from pgm.grammar import Grammar
from pgm.tree import Tree
from pgm.errors import UnknownTerminalError
from pgm.parse import Forest, earley, log_probability, prefix_log_probability


# ---------------------------------------------------------------------------------------------
# Brute-force oracles (independent of pgm.parse)
# ---------------------------------------------------------------------------------------------
def enumerate_trees(grammar, sentence, max_nodes=None):
    """All (tree, log_prob) deriving ``sentence`` by plain recursion over splits.

    Without ``max_nodes`` the grammar must have no unit cycle; with it, trees with at most
    ``max_nodes`` nonterminal nodes (which terminates for any ε-free grammar)."""
    sent = tuple(sentence)
    memo = {}

    def trees(sym, i, j, budget):
        if grammar.is_terminal(sym):
            return [(sym, 0.0, 0)] if j == i + 1 and sent[i] == sym else []
        if budget is not None and budget <= 0:
            return []
        key = (sym, i, j, budget)
        if key in memo:
            if memo[key] is None:
                raise AssertionError("unit cycle: pass max_nodes")
            return memo[key]
        memo[key] = None
        out = []
        for p in grammar.rules[sym]:
            if p.prob <= 0:
                continue
            for kids in seqs(p.rhs, i, j, None if budget is None else budget - 1):
                size = 1 + sum(s for _, _, s in kids)
                if budget is not None and size > budget:
                    continue
                out.append((Tree(sym, tuple(k for k, _, _ in kids)),
                            math.log(p.prob) + sum(l for _, l, _ in kids), size))
        memo[key] = out
        return out

    def seqs(rhs, i, j, budget):
        if not rhs:
            return [[]] if i == j else []
        res = []
        for k in range(i + 1, j - len(rhs) + 2):
            for a in trees(rhs[0], i, k, budget):
                rest_budget = None if budget is None else budget - a[2]
                for tail in seqs(rhs[1:], k, j, rest_budget):
                    res.append([a] + tail)
        return res

    return [(t, lp) for t, lp, _ in trees(grammar.start, 0, len(sent), max_nodes)]


def tree_counts(grammar, tree):
    c = torch.zeros(len(grammar.productions), dtype=torch.float64)
    for lhs, rhs in tree.productions():
        c[grammar.production_index[(lhs, rhs)]] += 1
    return c


def tree_spans(tree):
    """Set of (label, i, j) nonterminal spans of a tree."""
    out = set()

    def walk(t, i):
        j = i
        for c in t.children:
            j = walk(c, j) if isinstance(c, Tree) else j + 1
        out.add((t.label, i, j))
        return j

    walk(tree, 0)
    return out


def logsumexp(xs):
    xs = list(xs)
    if not xs:
        return -math.inf
    m = max(xs)
    return m + math.log(sum(math.exp(x - m) for x in xs))


AMBIGUOUS = Grammar.from_text("""
S -> S S [0.3] | S S S [0.15] | a [0.3] | b S [0.1] | A [0.15]
A -> a b [0.5] | a [0.3] | B [0.2]
B -> b [0.6] | a A b [0.4]
""")

GR47 = Grammar.from_text("""
START -> MOVE (1.00)
MOVE -> pick_near TO (0.40) | pick_far TO (0.60)
TO -> LEFT home (0.47) | RIGHT home (0.53)
LEFT -> close place_left open (1.00)
RIGHT -> close place_right open (1.00)
""")


def random_grammar(rng, n_nt=3, terminals="abc"):
    """A random acyclic-unit PCFG: long right-hand sides, unit productions N_i -> N_j (j > i)."""
    nts = [f"N{i}" for i in range(n_nt)]
    prods = []
    for i, a in enumerate(nts):
        rhss = {(rng.choice(terminals),)}
        for _ in range(rng.randint(1, 4)):
            length = rng.choice([1, 1, 2, 2, 3, 4])
            if length == 1:
                if i + 1 < n_nt and rng.random() < 0.6:
                    rhss.add((rng.choice(nts[i + 1:]),))
                else:
                    rhss.add((rng.choice(terminals),))
            else:
                rhss.add(tuple(rng.choice(nts + list(terminals)) for _ in range(length)))
        w = [rng.random() + 0.05 for _ in rhss]
        prods += [(a, r, x / sum(w)) for r, x in zip(sorted(rhss), w)]
    return Grammar(prods, normalize=True)


def random_sentences(grammar, rng, count, max_len=5):
    """Sentences generated top-down (length <= max_len), and a few random strings."""
    def gen(sym, budget):
        if grammar.is_terminal(sym):
            return [sym]
        if budget[0] <= 0:
            raise RecursionError
        budget[0] -= 1
        rules = grammar.rules[sym]
        p = rng.choices(rules, weights=[r.prob for r in rules])[0]
        return [w for x in p.rhs for w in gen(x, budget)]

    out = []
    while len(out) < count - 2:
        try:
            s = gen(grammar.start, [30])
        except RecursionError:
            continue
        if len(s) <= max_len:
            out.append(tuple(s))
    terms = list(grammar.terminals)
    return out + [tuple(rng.choice(terms) for _ in range(rng.randint(1, max_len))) for _ in range(2)]


CASES = [(AMBIGUOUS, s) for s in ["a a a", "a b a", "b a a b", "a a b a", "a b a b a"]]
_rng = random.Random(3)
for _ in range(12):
    _g = random_grammar(_rng)
    for _s in random_sentences(_g, _rng, 6):
        CASES.append((_g, " ".join(_s)))


# ---------------------------------------------------------------------------------------------
# Semiring passes = brute force
# ---------------------------------------------------------------------------------------------
@pytest.fixture(params=["scalar", "vectorised"])
def mode(request, monkeypatch):
    """Run a test with the scalar passes of small forests and with the vectorised ones."""
    if request.param == "vectorised":
        monkeypatch.setattr(Forest, "VECTORISE_ABOVE", -1)
    return request.param


@pytest.mark.parametrize("grammar,sentence", CASES)
def test_passes_match_enumeration(grammar, sentence, mode):
    words = sentence.split()
    trees = enumerate_trees(grammar, words)
    forest = earley(grammar, words)
    assert forest.n_trees() == len(trees)
    if not trees:
        assert forest.log_inside() == -math.inf
        assert forest.viterbi() is None and forest.kbest(3) == []
        return
    assert forest.log_inside() == pytest.approx(logsumexp(lp for _, lp in trees), rel=1e-12, abs=1e-12)
    # Viterbi = max
    vt, vlp = forest.viterbi()
    best = max(lp for _, lp in trees)
    assert vlp == pytest.approx(best, abs=1e-12)
    assert vt.log_prob(grammar) == pytest.approx(best, abs=1e-12)
    assert vt.leaves() == tuple(words)
    # k-best in order, all distinct, exactly the top-k probabilities
    k = min(len(trees) + 2, 8)
    kb = forest.kbest(k)
    assert len(kb) == min(k, len(trees))
    want = sorted((lp for _, lp in trees), reverse=True)[:k]
    assert [lp for _, lp in kb] == pytest.approx(want, abs=1e-12)
    assert len({str(t) for t, _ in kb}) == len(kb)
    all_trees = {str(t): lp for t, lp in trees}
    for t, lp in kb:
        assert all_trees[str(t)] == pytest.approx(lp, abs=1e-12)
        assert t.log_prob(grammar) == pytest.approx(lp, abs=1e-12)
    # expected counts = posterior-weighted counts
    z = logsumexp(lp for _, lp in trees)
    expect = sum(math.exp(lp - z) * tree_counts(grammar, t) for t, lp in trees)
    torch.testing.assert_close(forest.expected_counts(), expect, rtol=1e-10, atol=1e-12)
    # outside: inside + outside - Z is the posterior probability that a span is used
    ins, out = forest.inside(), forest.outside()
    span_post = Counter()
    for t, lp in trees:
        for sp in tree_spans(t):
            span_post[sp] += math.exp(lp - z)
    assert set(ins) == set(span_post)  # the forest holds exactly the useful spans
    for sp, p in span_post.items():
        assert math.exp(ins[sp] + out[sp] - z) == pytest.approx(p, rel=1e-10)


def test_samples_follow_posterior(mode):
    words = "a a b a".split()
    trees = enumerate_trees(AMBIGUOUS, words)
    assert len(trees) >= 6
    forest = earley(AMBIGUOUS, words)
    gen = torch.Generator().manual_seed(1)
    samples = Counter(str(t) for t in forest.samples(4000, generator=gen))
    z = logsumexp(lp for _, lp in trees)
    keys = [str(t) for t, _ in trees]
    probs = torch.tensor([math.exp(lp - z) for _, lp in trees], dtype=torch.float64)
    counts = torch.tensor([samples[k] for k in keys], dtype=torch.float64)
    assert sum(samples.values()) == counts.sum()  # every sample is a valid tree
    # lump rare trees so the chi-square approximation holds
    order = torch.argsort(probs, descending=True)
    big = order[probs[order] * 4000 > 20]
    small = order[probs[order] * 4000 <= 20]
    p = torch.cat([probs[big], probs[small].sum().reshape(1)])
    c = torch.cat([counts[big], counts[small].sum().reshape(1)])
    assert multinomial_goodness_of_fit(p, c) > 1e-3
    single = forest.sample(generator=torch.Generator().manual_seed(2))
    assert str(single) in keys


GR47_THESIS = """
START → MOVE                  (1.00)
MOVE  → pick_near TO          (0.40)
      → pick_far TO           (0.60)
TO    → LEFT home             (0.47)
      → RIGHT home            (0.53)
LEFT  → close place_left open (1.00)
RIGHT → close place_right open (1.00)
"""


def test_gr47_thesis_layout_is_the_same_grammar():
    g = Grammar.from_text(GR47_THESIS)  # arrows and continuation lines as printed in the thesis
    assert g == GR47
    words = "pick_far close place_left open home".split()
    assert round(math.exp(earley(g, words).log_inside()), 3) == 0.282


def test_gr47_tictactoe_probability():
    words = "pick_far close place_left open home".split()
    expected = GR47.prob("MOVE", ("pick_far", "TO")) * GR47.prob("TO", ("LEFT", "home"))
    forest = earley(GR47, words)
    assert math.exp(forest.log_inside()) == pytest.approx(expected, rel=1e-12)
    assert round(math.exp(forest.log_inside()), 3) == 0.282
    tree, lp = forest.viterbi()
    assert str(tree) == "(START (MOVE pick_far (TO (LEFT close place_left open) home)))"
    assert forest.n_trees() == 1


def test_exponentially_many_trees_polynomial_forest():
    g = Grammar.from_text("S -> S S [0.4] | a [0.6]")
    n = 40
    forest = earley(g, ["a"] * n)
    catalan = math.comb(2 * (n - 1), n - 1) // n
    assert forest.n_trees() == catalan  # exact Python int (~6.8e20)
    assert forest.n_edges <= n ** 3
    # inside by the closed-form recursion over lengths
    ins = [None, math.log(0.6)]
    for m in range(2, n + 1):
        ins.append(math.log(0.4) + logsumexp(ins[k] + ins[m - k] for k in range(1, m)))
    assert forest.log_inside() == pytest.approx(ins[n], rel=1e-12)


def test_unit_cycle_exact(mode):
    g = Grammar.from_text("S -> A [0.5] | a [0.5]\nA -> S [0.5] | b [0.5]")
    forest = earley(g, ["a"])
    # P = 0.5 + 0.25 P  =>  P = 2/3 ; each loop S->A->S has probability 1/4
    assert math.exp(forest.log_inside()) == pytest.approx(2 / 3, rel=1e-13)
    assert forest.n_trees() == math.inf
    loops = 0.25 / 0.75  # expected number of loops, geometric
    counts = forest.expected_counts()
    idx = g.production_index
    assert counts[idx[("S", ("A",))]].item() == pytest.approx(loops, rel=1e-12)
    assert counts[idx[("A", ("S",))]].item() == pytest.approx(loops, rel=1e-12)
    assert counts[idx[("S", ("a",))]].item() == pytest.approx(1.0, rel=1e-12)
    kb = forest.kbest(4)
    assert [lp for _, lp in kb] == pytest.approx([math.log(0.5) + k * math.log(0.25) for k in range(4)])


CYCLIC = Grammar.from_text("""
S -> A B [0.4] | A [0.3] | a [0.3]
A -> B [0.3] | S [0.2] | a A [0.2] | a [0.3]
B -> S [0.25] | b [0.5] | A b [0.25]
""")
_TRUNCATED = {}


def truncated_trees(words, budget):
    key = (tuple(words), budget)
    if key not in _TRUNCATED:
        _TRUNCATED[key] = enumerate_trees(CYCLIC, words, max_nodes=budget)
    return _TRUNCATED[key]


def test_unit_cycles_against_truncated_enumeration(mode):
    g = CYCLIC
    for sentence in ["a b", "a a b", "a"]:
        words = sentence.split()
        forest = earley(g, words)
        prev = -math.inf
        for budget in (6, 10, 14):
            trees = truncated_trees(words, budget)
            total = logsumexp(lp for _, lp in trees)
            assert total >= prev - 1e-12
            prev = total
        assert forest.log_inside() >= prev - 1e-12
        assert math.exp(forest.log_inside()) - math.exp(prev) < 1e-3
        trees = sorted(truncated_trees(words, 14), key=lambda t: -t[1])
        kb = forest.kbest(5)
        assert [lp for _, lp in kb] == pytest.approx([lp for _, lp in trees[:5]], abs=1e-12)
        sampled = forest.samples(50, generator=torch.Generator().manual_seed(0))
        assert all(t.leaves() == tuple(words) and math.isfinite(t.log_prob(g)) for t in sampled)


def test_unit_cycle_without_exit_contributes_nothing():
    # A and B only rewrite to each other, so neither derives a string: only S -> a parses.
    g = Grammar.from_text("S -> A [0.5] | a [0.5]\nA -> B [1.0]\nB -> A [1.0]")
    f = earley(g, ["a"])
    assert math.exp(f.log_inside()) == pytest.approx(0.5, rel=1e-14)
    assert f.n_trees() == 1
    g2 = Grammar.from_text("S -> B [0.5] | a [0.5]\nB -> C [1.0]\nC -> B [0.5] | a [0.5]")
    # P(S => a) = 0.5 + 0.5 * P(B => a), P(B => a) = P(C => a) = 0.5 / (1 - 0.5) = 1
    assert math.exp(earley(g2, ["a"]).log_inside()) == pytest.approx(1.0, rel=1e-13)


def test_unknown_terminal_names_symbol():
    with pytest.raises(UnknownTerminalError, match="'zzz'"):
        earley(GR47, ["pick_far", "zzz"])
    with pytest.raises(UnknownTerminalError, match="'zzz'"):
        log_probability(GR47, [["pick_far"], ["zzz"]])
    with pytest.raises(UnknownTerminalError, match="'zzz'"):
        prefix_log_probability(GR47, ["zzz"])


def test_unparsable_and_empty():
    f = earley(GR47, "close open".split())
    assert not f.recognized and f.n_trees() == 0 and f.log_inside() == -math.inf
    assert f.expected_counts().sum() == 0
    assert earley(GR47, []).n_trees() == 0


def test_zero_probability_productions_are_not_trees():
    g = Grammar.from_text("S -> S S [0.0] | a [0.7] | a a [0.3]")
    f = earley(g, ["a", "a"])
    assert f.n_trees() == 1
    assert math.exp(f.log_inside()) == pytest.approx(0.3)


def test_log_probability_batch_matches_single():
    rng = random.Random(5)
    g = random_grammar(rng)
    sents = random_sentences(g, rng, 20) * 2
    batch = log_probability(AMBIGUOUS, [s.split() for _, s in CASES[:5]] * 2)
    single = torch.tensor([earley(AMBIGUOUS, s.split()).log_inside() for _, s in CASES[:5]] * 2,
                          dtype=torch.float64)
    torch.testing.assert_close(batch, single, rtol=1e-13, atol=0)
    lp = log_probability(g, sents)
    assert lp.dtype == torch.float64 and lp.shape == (len(sents),)
    for s, v in zip(sents, lp.tolist()):
        assert v == pytest.approx(earley(g, s).log_inside(), rel=1e-12, abs=1e-300) or v == -math.inf == earley(g, s).log_inside()


# ---------------------------------------------------------------------------------------------
# Prefix probabilities against brute force over completions
# ---------------------------------------------------------------------------------------------
def language(grammar, max_len, max_nodes=None):
    """{sentence: probability} of all sentences up to ``max_len`` (by enumerating trees; with
    ``max_nodes`` only trees up to that size, a lower bound)."""
    terms = grammar.terminals
    out = {}
    for n in range(1, max_len + 1):
        for words in itertools.product(terms, repeat=n):
            trees = enumerate_trees(grammar, words, max_nodes=max_nodes)
            if trees:
                out[words] = math.exp(logsumexp(lp for _, lp in trees))
    return out


FINITE = Grammar.from_text("""
S -> A B [0.4] | B a A [0.3] | a [0.3]
A -> a [0.5] | b b [0.2] | B [0.3]
B -> b [0.6] | a b [0.4]
""")


def test_prefix_finite_grammar_brute_force():
    lang = language(FINITE, 6)
    assert sum(lang.values()) == pytest.approx(1.0, abs=1e-12)  # the language is finite
    prefixes = {w[:k] for w in lang for k in range(1, len(w) + 1)}
    prefixes |= {("b", "b"), ("a", "a", "a"), ("b", "a", "b", "b", "b")}
    for pre in prefixes:
        want = sum(p for w, p in lang.items() if w[:len(pre)] == pre)
        got = prefix_log_probability(FINITE, pre)
        if want == 0:
            assert got == -math.inf
        else:
            assert math.exp(got) == pytest.approx(want, rel=1e-12)
    assert prefix_log_probability(FINITE, []) == 0.0


@pytest.mark.parametrize("text", [
    "S -> S a [0.3] | A b [0.4] | b [0.3]\nA -> A A [0.2] | S [0.3] | a [0.5]",   # left recursion
    "S -> A [0.3] | S b [0.3] | a [0.4]\nA -> S [0.5] | a b [0.5]",              # and a unit cycle
], ids=["left-recursive", "unit-cycle"])
def test_prefix_left_recursive_grammar_bounds(text):
    g = Grammar.from_text(text)
    L = 6
    lang = language(g, L, max_nodes=13)
    tail = 1.0 - sum(lang.values())  # mass of sentences longer than L
    assert 0 < tail < 0.25
    for pre in [("a",), ("b",), ("a", "b"), ("b", "a"), ("a", "a", "b"), ("b", "b")]:
        lower = sum(p for w, p in lang.items() if w[:len(pre)] == pre)
        got = math.exp(prefix_log_probability(g, pre))
        assert lower - 1e-12 <= got <= lower + tail + 1e-12
    # the exact identity P(w...) = P(w) + sum_t P(w t ...)
    for pre in [("a",), ("b",), ("a", "b"), ("b", "a", "b")]:
        whole = math.exp(earley(g, pre).log_inside())
        ext = sum(math.exp(prefix_log_probability(g, pre + (t,))) for t in g.terminals)
        assert math.exp(prefix_log_probability(g, pre)) == pytest.approx(whole + ext, rel=1e-10)
    # one-symbol prefixes partition the language
    total = sum(math.exp(prefix_log_probability(g, (t,))) for t in g.terminals)
    assert total == pytest.approx(1.0, abs=1e-12)


def test_prefix_inconsistent_grammar():
    # S -> S S [0.7] | a [0.3] terminates with probability q = 0.3 + 0.7 q^2, q = 3/7
    g = Grammar.from_text("S -> S S [0.7] | a [0.3]")
    assert math.exp(prefix_log_probability(g, ["a"])) == pytest.approx(3 / 7, rel=1e-10)
    assert math.exp(prefix_log_probability(g, ["a", "a"])) == pytest.approx(3 / 7 - 0.3, rel=1e-9)
    # critical (expected children exactly 1): consistent, every sentence starts with a
    critical = Grammar.from_text("S -> S S [0.5] | a [0.5]")
    assert prefix_log_probability(critical, ["a"]) == 0.0
    # a derivation that never ends: nothing can be completed
    assert prefix_log_probability(Grammar.from_text("S -> a S [1.0]"), ["a"]) == -math.inf


def test_prefix_gr47():
    p = math.exp(prefix_log_probability(GR47, ["pick_far", "close", "place_left"]))
    assert p == pytest.approx(0.6 * 0.47, rel=1e-12)
    assert prefix_log_probability(GR47, ["close"]) == -math.inf
