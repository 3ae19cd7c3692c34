"""Inside-outside EM: monotone likelihood, exact E-steps, recovery of known probabilities."""

import math
import random

import pytest
import torch

from pgm.inference.inside_outside import InsideOutside
from pgm.compiled import sample
from pgm.errors import ConfigError, UnknownTerminalError
from pgm.grammar import Grammar
from pgm.parse import earley, log_probability
from pgm.tree import Tree

AMBIGUOUS = Grammar.from_text("""
S -> S S (0.2) | a S b (0.15) | a (0.35) | b (0.3)
""")

LONG = Grammar.from_text("""
S -> A B C (0.3) | A S (0.2) | B (0.2) | a b (0.3)
A -> a (0.6) | A b (0.25) | B a (0.15)
B -> b (0.5) | a B b (0.2) | A (0.3)
C -> c (0.7) | C c (0.3)
""")


def random_grammar(rng):
    """Random ambiguous PCFG, not in CNF (long rhs, acyclic unit productions)."""
    nts = ["S", "A", "B"]
    terms = ["a", "b"]
    prods = []
    for i, lhs in enumerate(nts):
        rhss = {(rng.choice(terms),)}
        for _ in range(rng.randint(2, 4)):
            n = rng.choice([1, 2, 2, 3])
            if n == 1 and i + 1 < len(nts):
                rhss.add((rng.choice(nts[i + 1:]),))
            elif n > 1:
                rhss.add(tuple(rng.choice(nts + terms) for _ in range(n)))
        w = [rng.random() + 0.1 for _ in rhss]
        prods += [(lhs, r, x) for r, x in zip(sorted(rhss), w)]
    return Grammar(prods, normalize=True)


def sampled_corpus(grammar, n, seed, max_length=40):
    """Sentences sampled by the compiled sampler; the rare samples hitting ``max_length`` are
    dropped (keep that rare: dropping long sentences biases the corpus)."""
    b = sample(grammar, n, generator=torch.Generator().manual_seed(seed), max_length=max_length,
               on_limit="truncate")
    keep = [i for i in range(n) if not bool(b.truncated[i])]
    return [b.sentence(i) for i in keep], b.counts[keep]


def perturbed(grammar, rng):
    return grammar.with_probs([p.prob * (0.3 + rng.random()) for p in grammar.productions], normalize=True)


def test_likelihood_never_decreases_on_random_grammars():
    rng = random.Random(0)
    checked = 0
    for trial in range(25):
        g = random_grammar(rng)
        corpus, _ = sampled_corpus(g, 40, seed=trial, max_length=8)
        start = perturbed(g, rng)
        res = InsideOutside(max_iterations=30, tol=0.0).fit(start, corpus)
        h = res.history["log_likelihood"]
        assert all(math.isfinite(x) for x in h)
        for a, b in zip(h, h[1:]):
            assert b >= a - 1e-9 * abs(a)
        checked += len(h) > 2 and h[-1] > h[0] + 1e-6
        # the reported likelihood is the returned grammar's, computed independently
        assert res.log_likelihood == pytest.approx(float(log_probability(res.grammar, corpus).sum()), rel=1e-10)
    assert checked >= 15  # most runs actually moved


CYCLIC = Grammar.from_text("""
S -> A B (0.4) | A (0.3) | a (0.3)
A -> B (0.3) | S (0.2) | a A (0.2) | a (0.3)
B -> S (0.25) | b (0.5) | A b (0.25)
""")


@pytest.mark.parametrize("truth", [LONG, CYCLIC], ids=["long-rhs", "unit-cycles"])
def test_one_em_step_equals_normalised_expected_counts(truth):
    rng = random.Random(1)
    corpus, _ = sampled_corpus(truth, 30, seed=3)
    start = perturbed(truth, rng)
    counts = sum(earley(start, s).expected_counts() for s in corpus)
    lhs = start.lhs_tensor()
    totals = torch.zeros(len(start.nonterminals), dtype=torch.float64).index_add_(0, lhs, counts)
    want = counts / totals[lhs]
    res = InsideOutside(max_iterations=1).fit(start, corpus)
    torch.testing.assert_close(res.grammar.prob_tensor(), want, rtol=1e-12, atol=1e-14)
    assert res.history[0].log_likelihood == pytest.approx(float(log_probability(start, corpus).sum()), rel=1e-12)


def test_unambiguous_grammar_gives_relative_frequencies():
    g = Grammar.from_text("""
    START -> MOVE (1.00)
    MOVE -> pick_near TO (0.40) | pick_far TO (0.60)
    TO -> LEFT home (0.47) | RIGHT home (0.53)
    LEFT -> close place_left open (1.00)
    RIGHT -> close place_right open (1.00)
    """)
    corpus, counts = sampled_corpus(g, 500, seed=4)
    start = g.with_probs([1.0] * len(g.productions), normalize=True)
    res = InsideOutside().fit(start, corpus)
    c = counts.sum(0).to(torch.float64)
    lhs = g.lhs_tensor()
    totals = torch.zeros(len(g.nonterminals), dtype=torch.float64).index_add_(0, lhs, c)
    torch.testing.assert_close(res.grammar.prob_tensor(), c / totals[lhs], rtol=1e-12, atol=1e-14)
    assert res.converged


@pytest.mark.parametrize("truth", [AMBIGUOUS, LONG], ids=["ambiguous", "long-rhs"])
def test_recovers_known_probabilities(truth):
    corpus, _ = sampled_corpus(truth, 3000, seed=7)
    assert len(corpus) >= 2990
    rng = random.Random(2)
    res = InsideOutside(max_iterations=300, tol=1e-10).fit(perturbed(truth, rng), corpus)
    err = (res.grammar.prob_tensor() - truth.prob_tensor()).abs().max().item()
    assert err < 0.05  # ~3 standard errors at this sample size
    # The MLE beats the truth on the truth's own sample, by about chi2(k)/2 (k free parameters).
    ll_true = float(log_probability(truth, corpus).sum())
    k = len(truth.productions) - len(truth.nonterminals)
    assert ll_true - 1e-6 <= res.log_likelihood <= ll_true + 3.0 * k


def test_unit_cycles_and_pseudocount():
    g = Grammar.from_text("S -> A (0.3) | S a (0.3) | a (0.4)\nA -> S (0.5) | b (0.5)")
    corpus = [("a", "a"), ("b",), ("b", "a"), ("a",)]
    res = InsideOutside(max_iterations=50, tol=0.0).fit(g, corpus)
    for a, b in zip(res.history["log_likelihood"], res.history["log_likelihood"][1:]):
        assert b >= a - 1e-9 * abs(a)
    # a corpus the grammar cannot produce has likelihood zero: nothing to re-estimate
    z = g.with_probs([0.3, 0.7, 0.0, 0.5, 0.5])
    assert InsideOutside(max_iterations=5).fit(z, [("a",)]).log_likelihood == -math.inf
    # the pseudocount is a Dirichlet MAP estimate and revives unused productions
    h = Grammar.from_text("S -> a (0.5) | b (0.5) | c (0.0)")
    r = InsideOutside(pseudocount=0.5).fit(h, [("a",), ("a",), ("b",)])
    assert [r.grammar.prob("S", (t,)) for t in "abc"] == pytest.approx([2.5 / 4.5, 1.5 / 4.5, 0.5 / 4.5])
    assert InsideOutside().fit(h, [("a",), ("a",), ("b",)]).grammar.prob("S", ("c",)) == 0.0


def test_bad_input_and_immutability():
    g = AMBIGUOUS
    before = g.to_text()
    res = InsideOutside().fit(g, [("a", "b")])
    assert g.to_text() == before and res.grammar is not g
    with pytest.raises(UnknownTerminalError, match="'zz'"):
        InsideOutside().fit(g, [("a", "zz")])
    unparsable = Grammar.from_text("S -> a b (1.0)")
    r = InsideOutside().fit(unparsable, [("a", "b"), ("b",)])
    assert r.log_likelihood == -math.inf and r.grammar is unparsable
    with pytest.raises(ConfigError):
        InsideOutside(pseudocount=-1.0)


def test_expected_counts_match_sampled_posterior_counts():
    # The E-step's expected counts agree with trees sampled from the forest's posterior.
    words = tuple("a a b a b".split())
    f = earley(AMBIGUOUS, words)
    trees = f.samples(3000, generator=torch.Generator().manual_seed(0))
    idx = AMBIGUOUS.production_index
    mean = torch.zeros(len(AMBIGUOUS.productions), dtype=torch.float64)
    for t in trees:
        assert isinstance(t, Tree)
        for key in t.productions():
            mean[idx[key]] += 1.0 / len(trees)
    torch.testing.assert_close(mean, f.expected_counts(), atol=0.05, rtol=0.0)


@pytest.mark.parametrize("grammar", [AMBIGUOUS, LONG], ids=["ambiguous", "long"])
def test_e_step_counts_are_the_gradient_of_the_corpus_log_likelihood(grammar):
    """The E-step's expected counts (outside pass) = d/d log θ of Σ_s c_s log P(s) (autograd
    through the semiring core's differentiable pass)."""
    from pgm.parse import compile_forests

    batch = sample(grammar, 40, generator=torch.Generator().manual_seed(8), max_length=8, on_limit="truncate")
    corpus = [list(batch.sentence(i)) for i in range(40) if not bool(batch.truncated[i])]
    compiled = compile_forests(grammar, corpus)
    log_theta = torch.log(grammar.prob_tensor()).requires_grad_()
    ll, counts = compiled.e_step(log_theta.detach().numpy())
    total = (compiled.log_likelihoods(log_theta) * torch.as_tensor(compiled.counts)).sum()
    total.backward()
    assert total.item() == pytest.approx(ll, rel=1e-12)
    torch.testing.assert_close(log_theta.grad, torch.as_tensor(counts), rtol=1e-10, atol=1e-10)
