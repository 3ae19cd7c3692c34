"""SentenceDistribution: the inside probability as a Pyro distribution over sentences.

Oracles: the brute-force sum over parse trees (pgm.grammar.enumerate_trees) and NLTK's
exhaustive InsideChartParser for log_prob; brute-force posterior expected counts and finite
differences for its gradient; a fixed-seed chi-square test for the sampler; SVI on a Bayesian
PCFG recovering known probabilities; Predictive on that model.
"""

import math
from collections import defaultdict

import nltk
import pyro
import pyro.distributions as dist
import pytest
import torch
from pyro import poutine
from pyro.infer import SVI, Predictive, Trace_ELBO
from pyro.infer.autoguide import AutoDelta
from pyro.optim import Adam

from pgm.errors import DataError, RecursionLimitError, UnknownTerminalError
from pgm.grammar import Grammar, derivation_from_tree, enumerate_trees
from pgm.models.sentence import SentenceDistribution
from pgm.testing import assert_discrete_gof

# Ambiguous and recursive: a^n has Catalan(n - 1) trees, each with 2n - 1 productions.
CATALAN = Grammar.from_text("S -> S S [0.3] | a [0.7]")
# Not in CNF, left and right recursion, ambiguous ("a a b b"): every tree of a sentence of
# length n has exactly n + 1 productions (S emits nothing, every other production one terminal).
MIXED = Grammar.from_text("""
S -> NP VP [0.8] | VP [0.2]
NP -> a [0.5] | a NP [0.2] | NP b [0.3]
VP -> b [0.6] | b NP [0.4]
""")
# Long right-hand sides with terminals around a nonterminal; every production emits >= 1 terminal.
WRAP = Grammar.from_text("S -> a S b [0.3] | S c [0.2] | a [0.5]")

# (grammar, max_productions, longest sentence whose trees all fit in that budget)
CASES = [(CATALAN, 9, 5), (MIXED, 7, 6), (WRAP, 7, 7)]

# The recursive grammar whose probabilities SVI must recover.
TRUTH = Grammar.from_text("""
S -> S S [0.3] | A [0.7]
A -> a [0.5] | b [0.2] | c A [0.3]
""")


def brute_force(grammar, max_productions, max_len):
    """{sentence: (probability, expected production counts given the sentence)}."""
    mass = defaultdict(float)
    weighted = defaultdict(lambda: torch.zeros(len(grammar.productions), dtype=torch.float64))
    for tree, lp in enumerate_trees(grammar, max_productions):
        s = tree.leaves()
        if len(s) > max_len:
            continue
        p = math.exp(lp)
        mass[s] += p
        c = torch.bincount(torch.tensor(derivation_from_tree(grammar, tree)), minlength=len(grammar.productions))
        weighted[s] += p * c.double()
    return {s: (m, weighted[s] / m) for s, m in mass.items()}


def nltk_probability(grammar, words):
    parser = nltk.InsideChartParser(grammar.to_nltk(), beam_size=0)
    return math.fsum(t.prob() for t in parser.parse_all(list(words)))


def per_nonterminal_softmax(grammar, logits):
    """Production probabilities from unconstrained logits (a softmax within each nonterminal)."""
    parts = []
    for a in grammar.nonterminals:
        idx = [grammar.production_index[p.key] for p in grammar.rules[a]]
        parts.append(torch.softmax(logits[idx], 0))
    return torch.cat(parts)  # grammar.productions is grouped by nonterminal in this order


# ----------------------------------------------------------------------------------------------
# log_prob
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("grammar,budget,max_len", CASES)
def test_log_prob_is_the_sum_over_trees(grammar, budget, max_len):
    oracle = brute_force(grammar, budget, max_len)
    assert len(oracle) >= 5
    d = SentenceDistribution(grammar)
    sentences = sorted(oracle)
    lp = d.log_prob(d.encode(sentences))
    want = torch.tensor([math.log(oracle[s][0]) for s in sentences], dtype=torch.float64)
    torch.testing.assert_close(lp, want, rtol=1e-10, atol=1e-12)
    for s in sentences[:3]:  # one sentence as a list of terminal strings
        assert float(d.log_prob(list(s))) == pytest.approx(math.log(oracle[s][0]), rel=1e-10)


@pytest.mark.parametrize("grammar,budget,max_len", CASES)
def test_log_prob_agrees_with_nltk(grammar, budget, max_len):
    d = SentenceDistribution(grammar, validate_args=False)
    sentences = sorted(brute_force(grammar, budget, max_len))[:12] + [("a", "a", "b", "b"), ("b", "a"), ("a",)]
    sentences = [s for s in sentences if all(grammar.is_terminal(t) for t in s)]
    lp = d.log_prob(d.encode(sentences))
    for s, ours in zip(sentences, lp.tolist()):
        theirs = nltk_probability(grammar, s)
        if theirs == 0.0:
            assert ours == -math.inf
        else:
            assert math.exp(ours) == pytest.approx(theirs, rel=1e-10)


def test_the_catalan_count_of_trees_is_summed():
    d = SentenceDistribution(CATALAN)
    for n in range(1, 9):
        catalan = math.comb(2 * n - 2, n - 1) // n
        want = math.log(catalan) + (n - 1) * math.log(0.3) + n * math.log(0.7)
        assert float(d.log_prob(["a"] * n)) == pytest.approx(want, rel=1e-12)


@pytest.mark.parametrize("grammar,budget,max_len", CASES)
def test_gradient_times_probs_is_the_posterior_expected_counts(grammar, budget, max_len):
    oracle = brute_force(grammar, budget, max_len)
    for s in sorted(oracle)[:8]:
        probs = grammar.prob_tensor().requires_grad_(True)
        lp = SentenceDistribution(grammar, probs).log_prob(list(s))
        (grad,) = torch.autograd.grad(lp, probs)
        torch.testing.assert_close(grad * probs.detach(), oracle[s][1], rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("grammar,budget,max_len", CASES)
def test_gradient_matches_finite_differences(grammar, budget, max_len):
    sentences = sorted(brute_force(grammar, budget, max_len))[-4:]
    value = SentenceDistribution(grammar).encode(sentences)
    gen = torch.Generator().manual_seed(1)
    logits = torch.randn(len(grammar.productions), dtype=torch.float64, generator=gen).requires_grad_(True)

    def f(lg):
        return SentenceDistribution(grammar, per_nonterminal_softmax(grammar, lg)).log_prob(value)

    assert torch.autograd.gradcheck(f, (logits,), eps=1e-6, atol=1e-7, rtol=1e-5)


def test_batches_paddings_and_list_inputs_agree():
    d = SentenceDistribution(MIXED)
    sentences = [("a", "b"), ("b",), ("a", "a", "b", "b"), ("b", "a", "b")]
    single = torch.stack([d.log_prob(list(s)) for s in sentences])
    tight = d.encode(sentences)
    assert tight.shape == (4, 4) and tight.dtype == torch.long and int(tight[1, 1]) == -1
    torch.testing.assert_close(d.log_prob(tight), single)
    wide = d.encode(sentences, width=9)
    torch.testing.assert_close(d.log_prob(wide), single)
    torch.testing.assert_close(d.log_prob([list(s) for s in sentences]), single)
    as_index_lists = [[MIXED.terminal_index[t] for t in s] for s in sentences]
    torch.testing.assert_close(d.log_prob(as_index_lists), single)
    # Batch dimensions of the value are kept; a plate-style expand broadcasts.
    grid = tight[torch.tensor([[0, 1], [2, 3], [1, 0]])]
    assert grid.shape == (3, 2, 4)
    torch.testing.assert_close(d.log_prob(grid), single[torch.tensor([[0, 1], [2, 3], [1, 0]])])
    e = d.expand((5, 4))
    assert e.batch_shape == (5, 4) and e.event_shape == (d.max_length,)
    torch.testing.assert_close(e.log_prob(tight), single.expand(5, 4))
    assert d.decode(tight) == sentences
    assert d.decode(tight[2]) == sentences[2]
    torch.testing.assert_close(d.log_prob(tight.numpy()), single)      # a NumPy array of indices
    # degenerate batches: no sentence at all, and zero-width (empty) sentences
    assert d.log_prob(torch.zeros(0, 3, dtype=torch.long)).shape == (0,)
    lenient = SentenceDistribution(MIXED, validate_args=False)
    assert lenient.log_prob(torch.zeros(2, 0, dtype=torch.long)).tolist() == [-math.inf, -math.inf]


def test_batched_probs_score_each_row_with_its_own_grammar():
    other = MIXED.with_probs([0.5, 0.5, 0.2, 0.3, 0.5, 0.9, 0.1])
    probs = torch.stack([MIXED.prob_tensor(), other.prob_tensor()])
    d = SentenceDistribution(MIXED, probs)
    assert d.batch_shape == (2,)
    value = d.encode([("a", "b"), ("b", "a", "b"), ("a", "a", "b", "b")])
    lp = d.log_prob(value[:, None, :])   # (3, 1, W) against batch (2,) -> (3, 2)
    assert lp.shape == (3, 2)
    torch.testing.assert_close(lp[:, 0], SentenceDistribution(MIXED).log_prob(value))
    torch.testing.assert_close(lp[:, 1], SentenceDistribution(other).log_prob(value))


# ----------------------------------------------------------------------------------------------
# sampling
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("grammar", [CATALAN, MIXED, WRAP])
def test_sampled_sentences_follow_exp_log_prob(grammar):
    d = SentenceDistribution(grammar, max_length=400)
    x = d.sample((4000,), generator=torch.Generator().manual_seed(7))
    assert x.shape == (4000, 400) and x.dtype == torch.long
    assert bool(d.support.check(x).all())
    sampled = d.decode(x)
    distinct = sorted(set(sampled), key=len)[:60]
    probs = d.log_prob(d.encode(distinct)).exp().tolist()
    assert sum(probs) < 1 + 1e-9
    assert_discrete_gof(sampled, dict(zip(distinct, probs)))


def test_sampling_is_reproducible_and_batched():
    d = SentenceDistribution(TRUTH, max_length=50)
    a = d.sample((3, 7), generator=torch.Generator().manual_seed(3))
    b = SentenceDistribution(TRUTH, max_length=50, generator=torch.Generator().manual_seed(3)).sample((3, 7))
    assert a.shape == (3, 7, 50)
    assert torch.equal(a, b)
    e = d.expand((4,))
    assert e.sample((2,)).shape == (2, 4, 50)
    assert torch.isfinite(e.log_prob(e.sample((2,)))).all()
    # per-row probabilities: the second row never uses b
    probs = torch.stack([TRUTH.prob_tensor(), torch.tensor([0.3, 0.7, 0.6, 0.0, 0.4], dtype=torch.float64)])
    x = SentenceDistribution(TRUTH, probs, max_length=50).sample((500,), generator=torch.Generator().manual_seed(4))
    b_index = TRUTH.terminal_index["b"]
    assert bool((x[:, 0] == b_index).any()) and not bool((x[:, 1] == b_index).any())


def test_draws_beyond_max_length_are_marked_with_their_exact_mass():
    d = SentenceDistribution(CATALAN, max_length=2, validate_args=False)
    x = d.sample((4000,), generator=torch.Generator().manual_seed(0))
    lengths = (x >= 0).sum(-1)
    marked = lengths == 0
    assert x.shape == (4000, 2) and bool((x[marked] == -1).all())
    assert torch.isfinite(d.log_prob(x[~marked])).all() and bool((d.log_prob(x[marked]) == -math.inf).all())
    # P(marker) = P(length > 2) = 1 - P(a) - P(a a): a binomial count within 4.5 standard deviations
    p = 1.0 - float(d.log_prob(d.encode([["a"], ["a", "a"]])).exp().sum())
    assert abs(int(marked.sum()) - 4000 * p) < 4.5 * math.sqrt(4000 * p * (1 - p))
    with pytest.raises(RecursionLimitError, match="max_length=2"):
        SentenceDistribution(CATALAN, max_length=2, on_limit="raise").sample(
            (200,), generator=torch.Generator().manual_seed(0))
    with pytest.raises(DataError, match="on_limit"):
        SentenceDistribution(CATALAN, on_limit="truncate")


def test_an_inconsistent_grammar_still_samples():
    """S -> S S with probability 0.6: the trees are infinite with probability 1/3."""
    g = Grammar.from_text("S -> S S [0.6] | a [0.4]")
    d = SentenceDistribution(g, max_length=30, max_depth=60)
    x = d.sample((3000,), generator=torch.Generator().manual_seed(2))
    marked = float(((x >= 0).sum(-1) == 0).double().mean())
    short = float(d.log_prob(d.encode([["a"] * k for k in range(1, 31)])).exp().sum())
    assert short < 2 / 3 + 1e-9                       # P(finite) = 0.4 / 0.6
    assert abs(marked - (1 - short)) < 4.5 * math.sqrt(short * (1 - short) / 3000)


# ----------------------------------------------------------------------------------------------
# validation
# ----------------------------------------------------------------------------------------------
def test_exported_from_pgm():
    import pgm
    import pgm.models

    assert pgm.SentenceDistribution is SentenceDistribution is pgm.models.SentenceDistribution


def test_bad_values_are_named():
    d = SentenceDistribution(MIXED)
    with pytest.raises(UnknownTerminalError, match="'z'"):
        d.log_prob(["a", "z"])
    with pytest.raises(DataError, match="out of range"):
        d.log_prob(torch.tensor([0, 2]))
    with pytest.raises(DataError, match="out of range"):
        d.log_prob(torch.tensor([0, -2]))
    with pytest.raises(DataError, match="padding"):
        d.log_prob(torch.tensor([0, -1, 1]))
    with pytest.raises(DataError, match="integer"):
        d.log_prob(torch.tensor([0.0, 1.0]))
    with pytest.raises(DataError, match="split"):
        d.log_prob("a b")
    with pytest.raises(DataError, match="at least one dimension"):
        d.log_prob(torch.tensor(0))
    with pytest.raises(DataError, match="broadcast"):
        d.expand((3,)).log_prob(d.encode([["b"], ["b"]]))


def test_bad_probs_are_named():
    P = len(MIXED.productions)
    with pytest.raises(DataError, match=r"expected \(7,\)"):
        SentenceDistribution(MIXED, torch.ones(P - 1, dtype=torch.float64))
    with pytest.raises(DataError, match="'NP' sum to 1.1"):
        SentenceDistribution(MIXED, torch.tensor([0.8, 0.2, 0.5, 0.3, 0.3, 0.6, 0.4], dtype=torch.float64))
    with pytest.raises(DataError, match="non-negative"):
        SentenceDistribution(MIXED, torch.tensor([1.2, -0.2, 0.5, 0.2, 0.3, 0.6, 0.4], dtype=torch.float64))
    with pytest.raises(DataError, match="floating-point"):
        SentenceDistribution(MIXED, torch.ones(P, dtype=torch.long))
    with pytest.raises(DataError, match="Grammar"):
        SentenceDistribution("S -> a")


def test_validate_args_decides_between_raise_and_minus_inf():
    value = SentenceDistribution(MIXED).encode([("a", "b"), ("a",)])   # "a" has no tree
    with pytest.raises(DataError, match="'a' has no parse tree"):
        SentenceDistribution(MIXED, validate_args=True).log_prob(value)
    lp = SentenceDistribution(MIXED, validate_args=False).log_prob(value)
    assert math.isfinite(float(lp[0])) and float(lp[1]) == -math.inf
    with pytest.raises(DataError, match="empty sentence"):
        SentenceDistribution(MIXED, validate_args=True).log_prob(torch.tensor([-1, -1]))
    # In the support but only through a zero-probability production: -inf, no error.
    zero_b = MIXED.with_probs([0.8, 0.2, 0.7, 0.3, 0.0, 1.0, 0.0])
    assert float(SentenceDistribution(zero_b, validate_args=True).log_prob(["a", "b", "b"])) == -math.inf


def test_support_checks_the_encoding_only():
    d = SentenceDistribution(MIXED)
    check = d.support.check
    assert d.support.is_discrete and d.support.event_dim == 1
    assert check(torch.tensor([[0, 1, -1], [1, -1, -1]])).tolist() == [True, True]
    assert check(torch.tensor([[0, -1, 1], [-1, -1, -1], [0, 5, -1]])).tolist() == [False, False, False]
    assert bool(check(torch.tensor([0, 0])))   # well encoded though "a a" is not a sentence


# ----------------------------------------------------------------------------------------------
# Bayesian PCFG
# ----------------------------------------------------------------------------------------------
def bayesian_pcfg(grammar, n, data=None):
    """Dirichlet(1) priors on each nonterminal's production probabilities; n sentences."""
    probs = torch.cat([
        pyro.sample(f"probs_{a}", dist.Dirichlet(torch.ones(len(grammar.rules[a]), dtype=torch.float64)))
        for a in grammar.nonterminals], -1)    # grammar.productions is grouped in this order
    with pyro.plate("sentences", n):
        return pyro.sample("obs", SentenceDistribution(grammar, probs, max_length=64), obs=data)


@pytest.fixture(scope="module")
def svi_fit():
    """The SVI fit of the Bayesian PCFG to 300 sentences drawn from TRUTH (MAP, AutoDelta)."""
    data = SentenceDistribution(TRUTH, max_length=64).sample((300,), generator=torch.Generator().manual_seed(0))
    data = data[:, : int((data >= 0).sum(-1).max())]           # observed data: their own width
    pyro.set_rng_seed(0)
    pyro.clear_param_store()
    guide = AutoDelta(bayesian_pcfg)
    svi = SVI(bayesian_pcfg, guide, Adam({"lr": 0.1}), Trace_ELBO())
    losses = [svi.step(TRUTH, data.shape[0], data) for _ in range(150)]
    point = guide.median(TRUTH, data.shape[0], data)
    recovered = torch.cat([point[f"probs_{a}"] for a in TRUTH.nonterminals]).detach()
    return guide, recovered, losses


def test_svi_recovers_the_probabilities_of_a_recursive_grammar(svi_fit):
    _, recovered, losses = svi_fit
    assert losses[-1] < losses[0]
    err = (recovered - TRUTH.prob_tensor()).abs().max()
    assert float(err) < 0.05, (recovered, TRUTH.prob_tensor())


def test_predictive_draws_posterior_predictive_sentences(svi_fit):
    guide, recovered, _ = svi_fit
    pred = Predictive(bayesian_pcfg, guide=guide, num_samples=6, return_sites=["obs", "probs_S", "probs_A"])(TRUTH, 40)
    assert pred["obs"].shape == (6, 40, 64) and pred["obs"].dtype == torch.long
    for a in TRUTH.nonterminals:
        assert pred[f"probs_{a}"].shape == (6, 1, len(TRUTH.rules[a]))   # Pyro keeps a plate dim
    d = SentenceDistribution(TRUTH)
    assert torch.isfinite(d.log_prob(pred["obs"])).all()     # every draw is a sentence of the grammar
    # Posterior samples given as a dict (e.g. from MCMC): one predictive batch per draw.
    # (draw, 1, k): the layout Predictive itself returns, with a dimension for the plate
    draws = {f"probs_{a}": recovered[[TRUTH.production_index[r.key] for r in TRUTH.rules[a]]].expand(3, 1, -1)
             for a in TRUTH.nonterminals}
    pred = Predictive(bayesian_pcfg, posterior_samples=draws)(TRUTH, 25)
    assert set(pred) == {"obs"} and pred["obs"].shape == (3, 25, 64)
    assert torch.isfinite(d.log_prob(pred["obs"])).all()
    # Vectorised: the draws become a batch of probability vectors (batch_shape (3, 1)).
    pred = Predictive(bayesian_pcfg, posterior_samples=draws, parallel=True)(TRUTH, 25)
    assert pred["obs"].shape == (3, 25, 64)
    assert torch.isfinite(d.log_prob(pred["obs"])).all()


def test_the_tree_addressed_program_has_no_fixed_site_set():
    """Why docs/bayesian-pcfg.md says Predictive cannot stack grammar-program traces."""
    from pgm.models import grammar_program

    program = grammar_program(CATALAN)
    site_sets = set()
    for seed in range(10):
        pyro.set_rng_seed(seed)
        tr = poutine.trace(program).get_trace()
        site_sets.add(frozenset(n for n, s in tr.nodes.items() if s["type"] == "sample"))
    assert len(site_sets) > 1
    outcomes = []
    for seed in range(10):
        pyro.set_rng_seed(seed)
        try:
            out = Predictive(program, num_samples=10)()
            outcomes.append(set(out))
        except KeyError as exc:
            outcomes.append(exc)
    assert any(isinstance(o, KeyError) for o in outcomes)
