"""Grammar priors of §4.5.1 and §4.7."""

import math
from collections import Counter

import pytest
import torch
from scipy import stats

from pgm.models.grammar_prior import (AvgPoissonPrior, GrammarPoissonPrior, MDLPrior, PoissonMDLPrior,
                                  description_length, dirichlet_log_density, make_prior, poisson_log_pmf)
from pgm.errors import ConfigError
from pgm.grammar import Grammar, least_general_grammar
from pgm.sim.demos import TICTACTOE_TURNS

# the thesis' 15 observations (GR 4.6: 5, 3, 4, 3), in that order
TTT = [turn for turn, count in TICTACTOE_TURNS for _ in range(count)]

GR47 = """
START -> MOVE [1.0]
MOVE -> pick_near TO [{near}] | pick_far TO [{far}]
TO -> LEFT home [{left}] | RIGHT home [{right}]
LEFT -> close place_left open [1.0]
RIGHT -> close place_right open [1.0]
"""


def mle_gr47():
    """GR 4.7 with its maximum-likelihood parameters from the 15 observations (by counting:
    the grammar is unambiguous, so inside-outside converges to relative frequencies)."""
    c = Counter(TTT)
    near = sum(v for s, v in c.items() if s[0] == "pick_near") / 15
    left = sum(v for s, v in c.items() if s[2] == "place_left") / 15
    return Grammar.from_text(GR47.format(near=near, far=1 - near, left=left, right=1 - left))


def test_poisson_log_pmf_matches_scipy():
    for k in range(0, 9):
        for rate in (0.5, 2.0, 3.0, 9.0):
            assert poisson_log_pmf(k, rate) == pytest.approx(stats.poisson.logpmf(k, rate), abs=1e-12)
    with pytest.raises(ConfigError):
        poisson_log_pmf(1, 0.0)


def test_grammar_poisson_by_hand_on_gr46():
    g = least_general_grammar(TTT)
    pois = stats.poisson.pmf
    # |R| = 5 (START and four DEMOs); START has 4 productions of length 1; each DEMO one of length 5
    gamma_start = pois(4, 2) * sum(p.prob for p in g.rules["START"]) * pois(1, 3)
    gamma_demo = pois(1, 2) * pois(5, 3)
    expected = pois(5, 5) / 5 * (gamma_start + 4 * gamma_demo)
    assert math.exp(GrammarPoissonPrior(5, 2, 3).log_prob(g)) == pytest.approx(expected, rel=1e-12)


def test_worked_check_gr47_has_about_2_3_times_the_posterior_of_gr46():
    """THESIS-NOTES: η_R = 5, η = 2, η_r = 3, inside-outside parameters, 15 observations."""
    prior = GrammarPoissonPrior(5, 2, 3)
    g46, g47 = least_general_grammar(TTT), mle_gr47()
    c = Counter(TTT)

    def loglik(g):
        total = 0.0
        for s, n in c.items():
            if g is g46:
                p = n / 15
            else:
                p = g.prob("MOVE", (s[0], "TO")) * g.prob("TO", ("LEFT" if s[2] == "place_left" else "RIGHT", "home"))
            total += n * math.log(p)
        return total

    ratio = math.exp(loglik(g47) + prior.log_prob(g47) - loglik(g46) - prior.log_prob(g46))
    assert ratio == pytest.approx(2.3, abs=0.1)


def test_grammar_poisson_is_a_mass_below_one_and_prefers_its_targets():
    prior = GrammarPoissonPrior(3, 2, 2)
    target = Grammar.from_text("S -> A B | B A\nA -> a b | b a\nB -> a a | b b")   # 3 rules, 2 prods, length 2
    other = Grammar.from_text("S -> a b a b a b a b | b a\nA -> a b b b b b b | b a\nB -> a a | b b | S A B b")
    assert prior.log_prob(target) < 0
    assert prior.log_prob(target) > prior.log_prob(other)


def test_dirichlet_log_density_matches_torch():
    g = Grammar.from_text("S -> A [0.2] | B [0.3] | a [0.5]\nA -> a [0.6] | b [0.4]\nB -> b")
    for conc in (1.0, 0.5, 2.0):
        expected = 0.0
        for lhs in g.nonterminals:
            probs = g.probs(lhs)
            if len(probs) > 1:
                expected += float(torch.distributions.Dirichlet(torch.full_like(probs, conc)).log_prob(probs))
        assert dirichlet_log_density(g, conc) == pytest.approx(expected, abs=1e-10)
    # uninformative: log((n - 1)!) whatever the parameters
    assert dirichlet_log_density(g) == pytest.approx(math.log(2) + 0.0)


def test_mdl_priors_by_hand():
    g = Grammar.from_text("S -> A b | a\nA -> a b c")
    bits = math.log2(3 + 2)
    mdl = (3 + 2 + 4) * bits
    assert description_length(g) == pytest.approx(mdl)
    dir_ = math.log(1.0)  # S has 2 productions: log(1!) = 0
    assert MDLPrior().log_prob(g) == pytest.approx(-mdl + dir_)
    pois = sum(stats.poisson.logpmf(k, 3) for k in (2, 1, 3))
    assert PoissonMDLPrior(3).log_prob(g) == pytest.approx(-mdl + pois + dir_)
    mean = 2.0
    assert AvgPoissonPrior(3).log_prob(g) == pytest.approx(stats.poisson.logpmf(2, 3) + dir_)
    assert AvgPoissonPrior(3).log_prob(g) == pytest.approx(poisson_log_pmf(mean, 3))


def test_make_prior_names():
    assert isinstance(make_prior("grammar-poisson", eta_rules=9, eta_productions=2, eta_length=2),
                      GrammarPoissonPrior)
    assert make_prior("mdl").name == "mdl"
    assert make_prior("poisson-mdl", eta_length=2).eta_length == 2
    assert make_prior("avg-poisson").name == "avg-poisson"
    with pytest.raises(ConfigError, match="unknown prior"):
        make_prior("uniform")
