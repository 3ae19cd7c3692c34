"""Priors over probabilistic context-free grammars (thesis §4.5.1 and §4.7).

Every prior is a small immutable object with ``log_prob(grammar) -> float`` (natural log),
evaluated on a grammar *with* its parameters (the MH search passes grammars whose parameters
were re-estimated by inside-outside):

* :class:`GrammarPoissonPrior` — the thesis' prior (eq. 4.8–4.10): a probability *mass*
  function built from three Poisson distributions (number of rule sets, productions per rule,
  production length), the production lengths weighted by the grammar parameters.
* :class:`MDLPrior` — exponential distribution with the description length (in bits) as its
  energy (Talton et al. 2012), times an uninformative Dirichlet density over the parameters.
* :class:`PoissonMDLPrior` — MDL plus a Poisson log-probability of every production's length
  (Kitani et al. 2008), times the Dirichlet density.
* :class:`AvgPoissonPrior` — a Poisson density over the *average* production length (Lee et
  al. 2013), times the Dirichlet density.

``|R|`` (the number of rule sets) counts one rule set per nonterminal, the start symbol
included (THESIS-NOTES).  :func:`make_prior` builds one by its CLI name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pgm.errors import ConfigError
from pgm.grammar import Grammar

PRIOR_NAMES = ("grammar-poisson", "mdl", "poisson-mdl", "avg-poisson")


def poisson_log_pmf(k: float, rate: float) -> float:
    """log Poisson(k | rate) = k log(rate) - rate - log Γ(k + 1); ``k`` may be non-integer
    (the usual continuous extension, used by the Avg. Poisson prior for a mean length)."""
    if rate <= 0.0:
        raise ConfigError(f"a Poisson rate must be positive, got {rate!r}")
    return k * math.log(rate) - rate - math.lgamma(k + 1.0)


_PMF: dict = {}
"""(k, rate) -> poisson_log_pmf(k, rate): the same few lengths and rates at every MH step."""


def _pmf(k, rate) -> float:
    v = _PMF.get((k, rate))
    if v is None:
        if len(_PMF) > 4096:
            _PMF.clear()
        v = _PMF[(k, rate)] = poisson_log_pmf(k, rate)
    return v


def _logsumexp(values) -> float:
    values = list(values)
    m = max(values)
    if m == -math.inf:
        return -math.inf
    return m + math.log(math.fsum(math.exp(v - m) for v in values))


def dirichlet_log_density(grammar: Grammar, concentration: float = 1.0) -> float:
    """Σ_A log Dir(ρ_A | concentration·1) (eq. 4.7 with a symmetric Dirichlet per nonterminal).

    With concentration 1 (uninformative) each nonterminal with n productions contributes
    log((n - 1)!), whatever its parameters — the factorial growth discussed in §4.5.1.
    A nonterminal with one production contributes 0 (a one-dimensional simplex is a point).
    """
    a = float(concentration)
    total = 0.0
    for lhs in grammar.nonterminals:
        rule = grammar.rules[lhs]
        n = len(rule)
        if n < 2:
            continue
        total += math.lgamma(n * a) - n * math.lgamma(a)
        if a != 1.0:
            for p in rule:
                total += (a - 1.0) * (math.log(p.prob) if p.prob > 0 else -math.inf)
    return total


def description_length(grammar: Grammar) -> float:
    """MDL(G_R) in bits: Σ_A Σ_{r ∈ R_A} (1 + |r|) log2(|terminals| + |nonterminals|) (§4.5.1)."""
    bits = math.log2(len(grammar.terminals) + len(grammar.nonterminals))
    return sum((1 + len(p.rhs)) * bits for p in grammar.productions)


@dataclass(frozen=True)
class GrammarPoissonPrior:
    """The Grammar Poisson prior (eq. 4.8–4.10).

    p(ρ, G_R) = Pois(|R| | η_R) / |R| · Σ_A Pois(|R_A| | η_A) · Σ_{r ∈ R_A} ρ_r Pois(|r| | η_r)

    ``eta_rules`` = η_R (desired number of rule sets), ``eta_productions`` = η_A (productions per
    rule), ``eta_length`` = η_r (symbols per production).  Always ≤ 1 (a mass function).
    """

    eta_rules: float = 5.0
    eta_productions: float = 2.0
    eta_length: float = 3.0
    name: str = "grammar-poisson"

    def rule_log_prob(self, grammar: Grammar, lhs: str) -> float:
        """log γ(A, R_A, ρ_A) (eq. 4.9–4.10) for one nonterminal."""
        return _rule_term(grammar.rules[lhs], self.eta_productions, self.eta_length)

    def log_prob(self, grammar: Grammar) -> float:
        n_rules = len(grammar.nonterminals)
        eta_p, eta_r = self.eta_productions, self.eta_length
        terms = [_rule_term(rule, eta_p, eta_r) for rule in grammar.rules.values()]
        return _pmf(n_rules, self.eta_rules) - math.log(n_rules) + _logsumexp(terms)


def _rule_term(rule, eta_productions: float, eta_length: float) -> float:
    """log γ of one rule set (its productions): Pois(|R_A| | η_A) + log Σ_r ρ_r Pois(|r| | η_r)."""
    log, inf = math.log, -math.inf
    if len(rule) == 1:
        # _logsumexp of one finite value m is m + log(fsum([exp(0)])) = m + 0.0
        p = rule[0]
        weighted = (log(p.prob) if p.prob > 0 else inf) + _pmf(len(p.rhs), eta_length)
        if weighted != inf:
            weighted = weighted + 0.0
    else:
        weighted = _logsumexp([(log(p.prob) if p.prob > 0 else inf) + _pmf(len(p.rhs), eta_length)
                               for p in rule])
    return _pmf(len(rule), eta_productions) + weighted


@dataclass(frozen=True)
class MDLPrior:
    """exp(-weight · MDL(G_R)) (MDL in bits) times the Dirichlet(concentration) parameter density."""

    weight: float = 1.0
    concentration: float = 1.0
    name: str = "mdl"

    def log_prob(self, grammar: Grammar) -> float:
        return -self.weight * description_length(grammar) + dirichlet_log_density(grammar, self.concentration)


@dataclass(frozen=True)
class PoissonMDLPrior:
    """exp(-weight · MDL) · Π_r Pois(|r| | η_r) times the Dirichlet parameter density (Kitani et al. 2008)."""

    eta_length: float = 3.0
    weight: float = 1.0
    concentration: float = 1.0
    name: str = "poisson-mdl"

    def log_prob(self, grammar: Grammar) -> float:
        lengths = sum(poisson_log_pmf(len(p.rhs), self.eta_length) for p in grammar.productions)
        return (-self.weight * description_length(grammar) + lengths
                + dirichlet_log_density(grammar, self.concentration))


@dataclass(frozen=True)
class AvgPoissonPrior:
    """Pois(mean production length | η_r) (continuous in the mean) times the Dirichlet density (Lee et al. 2013)."""

    eta_length: float = 3.0
    concentration: float = 1.0
    name: str = "avg-poisson"

    def log_prob(self, grammar: Grammar) -> float:
        mean = sum(len(p.rhs) for p in grammar.productions) / len(grammar.productions)
        return poisson_log_pmf(mean, self.eta_length) + dirichlet_log_density(grammar, self.concentration)


def make_prior(name: str, *, eta_rules: float = 5.0, eta_productions: float = 2.0, eta_length: float = 3.0):
    """The prior called ``name`` (one of :data:`PRIOR_NAMES`) with the task's hyper-parameters."""
    if name == "grammar-poisson":
        return GrammarPoissonPrior(eta_rules, eta_productions, eta_length)
    if name == "mdl":
        return MDLPrior()
    if name == "poisson-mdl":
        return PoissonMDLPrior(eta_length)
    if name == "avg-poisson":
        return AvgPoissonPrior(eta_length)
    raise ConfigError(f"unknown prior {name!r} (choose from {', '.join(PRIOR_NAMES)})")
