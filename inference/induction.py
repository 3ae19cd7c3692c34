"""Grammar induction by Metropolis-Hastings over grammar space (thesis §4.5), and a beam-search
baseline (Stolcke 1994; Lee et al. 2013) with the same score.

::

    from pgm.grammar import least_general_grammar
    from pgm.models.grammar_prior import GrammarPoissonPrior
    from pgm.inference import GrammarMH

    seqs = [("pick_far", "close", "place_right", "open", "home"), ...]
    result = GrammarMH(GrammarPoissonPrior(5, 2, 3), steps=400).fit(seqs, seed=0)
    print(result.grammar.pretty())

The score of a grammar is log p(D | G) + log p(G) (eq. 4.4–4.5) with its parameters re-estimated
by inside-outside from uniform starting values (so the score is a function of the rule structure
alone); scores are cached per structure up to renaming of nonterminals.  Proposals are the
Pyro programs of :mod:`inference.operators`, run compiled
(:func:`inference.operators.propose_compiled`: the traced program's draws and log q without the
trace); acceptance is eq. 4.16 with a decaying temperature.  One move of the chain is
:func:`mh_step`; :meth:`GrammarMH.fit` is a loop over it.

Randomness comes from a ``torch.Generator`` (``fit(seed=...)`` builds one): the proposal's draws
and the acceptance draw are taken from it directly, so a seed gives the same chain whatever ran
before, and a run leaves torch's global random state alone.  The traced program, run under
:func:`inference.operators.generator_as_global_rng` with the same generator, makes the same
draws (a test runs the chain both ways).
"""

from __future__ import annotations

import gc
import math
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import torch

from pgm.errors import ConfigError, DataError
from pgm.grammar import Grammar, Production, StructureTable, canonical_form, least_general_grammar
from pgm.history import History, Record
from pgm.progress import progress

from .operators import (OPERATORS, UNRESTRICTED, Connectivity, Move, ProposalSpace, chunk, domains,
                        inverse_choice, log_prob_of_choice, merge, propose_compiled,
                        reverse_log_prob)


PAUSE_COLLECTOR = True
"""Whether :meth:`GrammarMH.fit` pauses Python's cyclic garbage collector while its chain runs
(:func:`collector_paused`)."""


@contextmanager
def collector_paused(pause: bool = True):
    """Run a block with Python's cyclic garbage collector paused (``gc.disable``), and restore
    its state after (also on an exception).

    An MH chain allocates many small objects that live on (grammars, productions, cache entries,
    history records), so the collector's allocation thresholds are crossed again and again, and
    a full collection walks every tracked object of the process (about a quarter of a million
    once torch and Pyro are loaded): measured with ``gc.callbacks``, the collections took about a
    quarter of a 100-step toolbox chain's time and 40 to 50 % of 400-step chains'.  The chain
    makes no reference cycles (a test runs chains of both scorers with the collector off and
    finds nothing unreachable after), so the pause leaves no garbage behind: what the chain
    drops is freed by reference counting as before.  A caller that paused the collector keeps it
    paused; :data:`PAUSE_COLLECTOR` switches the pause off."""
    if not pause or not gc.isenabled():
        yield
        return
    gc.disable()
    try:
        yield
    finally:
        gc.enable()


# ---------------------------------------------------------------------------------------------
# Scoring
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Score:
    """A grammar with estimated parameters and its log likelihood, log prior and log posterior."""

    grammar: Grammar
    log_likelihood: float
    log_prior: float

    @property
    def log_posterior(self) -> float:
        return self.log_likelihood + self.log_prior


_SHARED_FITS: dict[tuple, dict] = {}
"""Fitted structures shared by every :class:`GrammarScorer` of one corpus and fit setting:
``(corpus, likelihood, parameters, io_iterations, io_tol) -> {canonical key: (probs, ll)}``.
The fit of a structure does not depend on the prior, the seed or the search, so chains, seeds
and searches over the same corpus in one process reuse each other's inside-outside fits.
Bounded: at most :data:`SHARED_CORPORA` corpora and :data:`SHARED_ENTRIES` structures each
(the oldest corpus, or a full table, is dropped)."""
SHARED_CORPORA = 8
SHARED_ENTRIES = 50_000
SCORE_MEMO = 256
"""How many grammar objects a scorer remembers the :class:`Score` of (:meth:`GrammarScorer.score`)."""


def clear_shared_fits() -> None:
    """Forget every shared inside-outside fit (a benchmark measuring cold fits calls this)."""
    _SHARED_FITS.clear()


class GrammarScorer:
    """log p(D | G) + log p(G) with inside-outside parameters, cached per structure.

    ``corpus``: the observed sequences (duplicates count).  ``parameters``: ``"inside-outside"``
    (re-estimate, eq. 4.5 likelihood) or ``"uniform"`` (uniform parameters; no data needed).
    ``likelihood=False`` drops the likelihood term (the chain then targets the prior).
    ``cache=False`` re-estimates every time (the benchmark's baseline).  With the cache on, fits
    are also shared with the other scorers of the same corpus in this process
    (:data:`_SHARED_FITS`); ``evaluations`` still counts the structures *this* scorer has not
    seen before (a search budget), whether or not another scorer had fitted them.
    """

    def __init__(self, corpus: Sequence[Sequence[str]], prior, *, likelihood: bool = True,
                 parameters: str = "inside-outside", io_iterations: int = 60, io_tol: float = 1e-8,
                 cache: bool = True):
        if parameters not in ("inside-outside", "uniform"):
            raise ConfigError(f"unknown parameter estimate {parameters!r}")
        self.corpus = [tuple(s) for s in corpus]
        self.prior = prior
        self.likelihood = likelihood
        self.parameters = parameters
        self.io_iterations, self.io_tol = io_iterations, io_tol
        self._cache = StructureTable()
        self._scores: dict = {}     # id(grammar) -> (grammar, Score): see score()
        self._pruned: dict = {}     # id(Score) -> (Score, pruned Score): see pruned()
        self.cache = cache
        self.evaluations = 0
        self._terminals = frozenset(t for s in self.corpus for t in s)
        self._shared = self._shared_table() if cache else None

    def _shared_table(self) -> dict:
        key = (tuple(self.corpus), self.likelihood, self.parameters, self.io_iterations, self.io_tol)
        table = _SHARED_FITS.get(key)
        if table is None:
            while len(_SHARED_FITS) >= SHARED_CORPORA:
                del _SHARED_FITS[next(iter(_SHARED_FITS))]
            table = _SHARED_FITS[key] = StructureTable()
        return table

    def _fit(self, grammar: Grammar) -> tuple[Grammar, float]:
        uniform = Grammar([Production(p.lhs, p.rhs, 1.0) for p in grammar.productions], grammar.start,
                          normalize=True)
        if self.likelihood and not self._terminals <= grammar.terminal_index.keys():
            # a grammar without some observed terminal (e.g. a pruned proposal that could not
            # parse the data) gives the corpus probability 0; no parse is attempted
            return uniform, -math.inf
        if self.parameters == "uniform":
            if not self.likelihood:
                return uniform, 0.0
            from pgm.parse import log_probability

            return uniform, float(log_probability(uniform, self.corpus).sum())
        from pgm.inference.inside_outside import InsideOutside

        res = InsideOutside(max_iterations=self.io_iterations, tol=self.io_tol).fit(uniform, self.corpus)
        return res.grammar, float(res.log_likelihood)

    def fitted(self, grammar: Grammar) -> tuple[Grammar, float]:
        """``(grammar with estimated parameters, log p(D | G))``, cached up to renaming.

        The cache holds, per canonical structure, the estimated production probabilities in
        canonical production order (the shared parameter vector, permuted; kept as a tuple of
        floats, since a cache hit is on the MH hot path and these vectors are short) and the
        log-likelihood; a grammar of that structure reads its probabilities through its own
        canonical order."""
        # the tables find a grammar's structure without canonicalising it unless a stored
        # grammar has its invariant (pgm.grammar.StructureTable); values: (probabilities in the
        # stored grammar's production order, ll)
        hit = self._cache.find(grammar)
        if hit is None:
            self.evaluations += 1
            hit = self._shared.find(grammar) if self._shared is not None else None
            if hit is None:
                g, ll = self._fit(grammar)
                # the fitted probabilities as floats (a tensor's float64 values are the same)
                probs = g.prob_list() if hasattr(g, "prob_list") else [p.prob for p in g.productions]
                if g.productions is not grammar.productions and \
                        [p.key for p in g.productions] != [p.key for p in grammar.productions]:
                    probs = [probs[g.production_index[p.key]] for p in grammar.productions]
                hit = (grammar, (tuple(probs), ll))
                if self._shared is not None:
                    if len(self._shared) >= SHARED_ENTRIES:
                        self._shared.clear()
                    self._shared.add(*hit)
            if self.cache:
                self._cache.add(*hit)
        source, (source_probs, ll) = hit
        if source is grammar:
            probs = list(source_probs)
        else:       # through the canonical production order of both (the structures are equal)
            order = _canonical_order(source, canonical_form(source)[1])
            canonical_probs = [source_probs[i] for i in order]
            order = _canonical_order(grammar, canonical_form(grammar)[1])
            probs = [0.0] * len(order)
            for position, index in enumerate(order):
                probs[index] = canonical_probs[position]
        fitted = grammar.with_probs(probs, normalize=True)
        # same productions in the same order: the structure's memos carry over
        for memo in ("_canonical_form", "_invariant", "_symbol_sets"):
            if memo in grammar.__dict__:
                fitted.__dict__[memo] = grammar.__dict__[memo]
        return fitted, ll

    def score(self, grammar: Grammar, prior=None) -> Score:
        """The :class:`Score` of ``grammar`` (under ``prior``, default the scorer's).  With the
        cache on, the score of a grammar *object* scored before under the scorer's prior is
        returned as it is (:data:`SCORE_MEMO` objects): an MH chain proposes the same move,
        and so the same grammar object (:func:`inference.operators.propose_compiled`), again
        and again while it rejects."""
        own = prior is None or prior is self.prior
        if own and self.cache:
            hit = self._scores.get(id(grammar))
            if hit is not None and hit[0] is grammar:
                return hit[1]
        g, ll = self.fitted(grammar)
        prior = self.prior if prior is None else prior
        sc = Score(g, ll if self.likelihood else 0.0, float(prior.log_prob(g)))
        if own and self.cache:
            if len(self._scores) >= SCORE_MEMO:
                self._scores.clear()
            self._scores[id(grammar)] = (grammar, sc)
        return sc

    def pruned(self, sc: Score) -> Score:
        """``sc`` with its unused productions dropped (:func:`prune_unused`) and re-scored;
        remembered per :class:`Score` object like :meth:`score`.  A grammar of posterior −inf is
        returned as it is: its zero-probability productions may be the ones some sequence
        needs, so pruning means nothing there."""
        if not sc.log_posterior > -math.inf:
            return sc
        hit = self._pruned.get(id(sc)) if self.cache else None
        if hit is not None and hit[0] is sc:
            return hit[1]
        g = prune_unused(sc.grammar)
        out = sc if g is sc.grammar else self.score(g)
        if self.cache:
            if len(self._pruned) >= SCORE_MEMO:
                self._pruned.clear()
            self._pruned[id(sc)] = (sc, out)
        return out


def prune_unused(grammar: Grammar, tol: float = 1e-10) -> Grammar:
    """Drop productions whose (re-estimated) probability is at most ``tol``, then the
    nonterminals left without productions or unreachable from the start symbol.

    After inside-outside, a production with probability 0 is used by no parse of the data; the
    pruned grammar has the same likelihood and produces only what the data supports.
    """
    nti = grammar.nonterminal_index
    if all(p.prob > tol for p in grammar.productions):
        # every production kept, so every nonterminal alive: the grammar comes back unchanged
        # when every nonterminal is reachable (what the fixed point below finds then)
        rules, reach, stack = grammar.rules, {grammar.start}, [grammar.start]
        while stack:
            found = {s for p in rules[stack.pop()] for s in p.rhs if s in nti and s not in reach}
            reach |= found
            stack.extend(found)
        if len(reach) == len(nti):
            return grammar
    disjoint = nti.keys().isdisjoint
    no_nts = frozenset()
    # the nonterminals on each kept right-hand side (a terminal is always available)
    need = {p.key: (no_nts if disjoint(p.rhs) else frozenset([s for s in p.rhs if s in nti]))
            for p in grammar.productions if p.prob > tol}
    keep = set(need)
    while True:
        alive = {lhs for lhs, _ in keep}
        new = {k for k in keep if need[k] <= alive}
        by_lhs: dict[str, list[frozenset]] = {}
        for k in new:
            by_lhs.setdefault(k[0], []).append(need[k])
        reach, stack = {grammar.start}, [grammar.start]
        while stack:
            for syms in by_lhs.get(stack.pop(), ()):
                for s in syms:
                    if s not in reach:      # every symbol of ``syms`` is alive (``new``)
                        reach.add(s)
                        stack.append(s)
        new = {k for k in new if k[0] in reach}
        if new == keep:
            break
        keep = new
    if not any(lhs == grammar.start for lhs, _ in keep):
        return grammar
    if len(keep) == len(grammar.productions):
        return grammar
    return Grammar([p for p in grammar.productions if p.key in keep], grammar.start, normalize=True)


def _pruned_score(scorer, sc: Score) -> Score:
    """:meth:`GrammarScorer.pruned` for a scorer of another class (anything with ``score``)."""
    if not sc.log_posterior > -math.inf:
        return sc
    g = prune_unused(sc.grammar)
    return sc if g is sc.grammar else scorer.score(g)


def occam_select(scores: Sequence[Score], window: float) -> Score:
    """The grammar of minimum description length among ``scores`` whose log posterior lies within
    ``window`` nats of the best one (Occam's window, Madigan & Raftery 1994).

    ``window = 0`` returns the maximum-a-posteriori grammar.  Ties in description length go to
    the higher posterior.  The description length is §4.5.1's MDL in bits
    (:func:`models.grammar_prior.description_length`).  A posterior ratio below e (``window = 1``,
    Kass & Raftery 1995's "not worth more than a bare mention") does not distinguish two
    grammars; the smallest of them is the most readable one of equal fit.
    """
    from pgm.models.grammar_prior import description_length

    if not scores:
        raise ConfigError("occam_select needs at least one scored grammar")
    if not window >= 0:
        raise ConfigError(f"the Occam window must be >= 0 nats, got {window!r}")
    top = max(s.log_posterior for s in scores)
    inside = [s for s in scores if s.log_posterior >= top - window]
    return min(inside, key=lambda s: (round(description_length(s.grammar), 9), -s.log_posterior))


def _canon_prod(colour, p: Production):
    return (colour[p.lhs], tuple(("N", colour[s]) if s in colour else ("T", s) for s in p.rhs))


def _canonical_order(grammar: Grammar, colour) -> list[int]:
    """The production indices of ``grammar`` sorted by their canonical form (``colour``: the
    labels of :func:`pgm.grammar.canonical_form`)."""
    from pgm.grammar import canonical_production_keys

    keys = canonical_production_keys(grammar, colour)      # == [_canon_prod(colour, p) for p in ...]
    return sorted(range(len(keys)), key=keys.__getitem__)


# ---------------------------------------------------------------------------------------------
# Temperature schedules
# ---------------------------------------------------------------------------------------------
def geometric_schedule(t0: float = 1.0, t_end: float = 0.1, steps: int = 400) -> Callable[[int], float]:
    """T_i = t0 · (t_end / t0)^(i / (steps - 1)): decays from ``t0`` to ``t_end`` over ``steps``."""
    if t0 <= 0 or t_end <= 0:
        raise ConfigError("temperatures must be positive")
    rate = (t_end / t0) ** (1.0 / max(steps - 1, 1))
    return lambda i: t0 * rate ** i


def _schedule(temperature, steps):
    if temperature is None:
        return geometric_schedule(0.3, 0.02, steps)
    if callable(temperature):
        return temperature
    t = float(temperature)
    if not t > 0:
        raise ConfigError("the temperature must be positive")
    return lambda i: t


# ---------------------------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------------------------
STEP_FIGURES = ("step", "op", "accepted", "log_posterior", "log_likelihood", "log_prior", "log_q_forward",
                "log_q_reverse", "temperature", "grammar", "current_log_posterior")


def step_record(step: int, op: str | None, accepted: bool, log_posterior: float, log_likelihood: float,
                log_prior: float, log_q_forward: float, log_q_reverse: float, temperature: float,
                grammar: Grammar | None, current_log_posterior: float) -> Record:
    """One iteration of a grammar search as a :class:`pgm.history.Record`: the proposed grammar's
    scores (``grammar``: the proposed grammar with estimated parameters, or ``None``), the
    operator, whether it was accepted, the proposal log-probabilities, the temperature and the
    chain's log posterior after the step."""
    return Record(step=step, op=op, accepted=accepted, log_posterior=log_posterior,
                  log_likelihood=log_likelihood, log_prior=log_prior, log_q_forward=log_q_forward,
                  log_q_reverse=log_q_reverse, temperature=temperature, grammar=grammar,
                  current_log_posterior=current_log_posterior)


@dataclass(frozen=True)
class InductionResult:
    """The reported grammar (readable nonterminal names; see :func:`occam_select`), its scores and
    the search history (a :class:`pgm.history.History` of :func:`step_record` records, one per
    step).  ``best_step`` is the step at which the reported grammar was first scored;
    ``map`` / ``map_step`` the maximum-a-posteriori grammar over the run."""

    grammar: Grammar
    log_posterior: float
    log_likelihood: float
    log_prior: float
    best_step: int
    accepted: int
    steps: int
    history: History = field(default_factory=History)
    initial: Score | None = None
    method: str = "mh"
    map: Score | None = None          # the maximum-a-posteriori grammar among all scored ones
    map_step: int = 0
    occam_window: float = 0.0         # nats; the reported grammar is occam_select(visited, window)


def _prepare(sequences) -> list[tuple[str, ...]]:
    seqs, checked = [], set()
    for i, s in enumerate(sequences):
        s = tuple(s)
        if s in checked:          # a repeated sequence is checked once
            seqs.append(s)
            continue
        if not s:
            raise DataError(f"sequence {i} is empty")
        for sym in s:
            if not isinstance(sym, str) or not sym.strip() or any(c.isspace() for c in sym):
                raise DataError(f"sequence {i} contains {sym!r}, not a terminal name")
        checked.add(s)
        seqs.append(s)
    if not seqs:
        raise DataError("grammar induction needs at least one sequence")
    return seqs


# ---------------------------------------------------------------------------------------------
# Metropolis-Hastings
# ---------------------------------------------------------------------------------------------
class InvolutionCheckError(RuntimeError):
    """Raised by ``mh_step(..., check=True)`` when a move and its inverse do not round-trip (a bug
    in an operator or its inverse, not bad input)."""


@dataclass(frozen=True)
class MHStep:
    """What one :func:`mh_step` did.

    ``move``: the proposal (:class:`inference.operators.Move`, ``None`` if no operator applies);
    ``proposed``: its grammar scored (:class:`Score`, estimated parameters); ``log_q_forward`` /
    ``log_q_reverse``: log q(G', op | G) and log q(G, op̄ | G'); ``log_alpha``: the log acceptance
    ratio of eq. 4.16 (before the min with 0); ``accepted``; ``temperature``; ``choices``: the
    forward trace's site values."""

    move: Move | None
    proposed: Score | None
    log_q_forward: float
    log_q_reverse: float
    log_alpha: float
    accepted: bool
    temperature: float
    choices: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def op(self) -> str | None:
        return None if self.move is None else self.move.op


def mh_step(state: Score, scorer: GrammarScorer, space: ProposalSpace, generator: torch.Generator | None, *,
            temperature: float = 1.0, exact: bool = False, check: bool = False,
            inverse=None) -> tuple[Score, MHStep]:
    """One Metropolis-Hastings move over grammar space (§4.5.3).

    ``state`` is the chain's current grammar with its scores (a :class:`Score`, e.g.
    ``scorer.score(grammar)``).  The move: run the proposal program of
    :mod:`inference.operators` (compiled, :func:`inference.operators.propose_compiled`;
    eq. 4.11–4.15), score the proposed grammar with
    ``scorer``, score the way back by conditioning the inverse operator's program on G'
    (:func:`inference.operators.reverse_log_prob`, with ``exact`` as there), and accept with
    probability min(1, exp(log α)),
    log α = (log p(G' | D) − log p(G | D)) / T + log q(G, op̄ | G') − log q(G', op | G) (eq. 4.16).
    Returns ``(new state, MHStep)``; the new state is the proposal if accepted, else ``state``.

    ``generator``: the random stream (``None``: torch's global one).  The proposal's draws and
    the acceptance draw come from it.

    ``check=True`` verifies the move at run time, as Gen's involutive MH does, and raises
    :class:`InvolutionCheckError` if it fails: replaying the forward choices gives the same
    grammar and log q; the inverse choice (``inverse``, default
    :func:`inference.operators.inverse_choice`), conditioned on G', gives back the original
    grammar (up to renaming; not required for the moves that joined identical productions, which
    have no exact inverse) with exactly the log-probability used in log α; a move with no inverse
    choice has log q = −inf, or is a merge charged the thesis' closed form (``exact=False``).
    """
    t = float(temperature)
    cur = state
    move, lq_f, choices = propose_compiled(cur.grammar, space, generator)
    if move is None:
        return cur, MHStep(None, None, -math.inf, -math.inf, -math.inf, False, t)
    new = scorer.score(move.grammar)
    # a repeated proposal is the same Move object (propose_compiled's memo), from the same
    # grammar: its reverse log-probability is remembered with it
    memo = space._reverse if inverse is None else {}
    hit = memo.get((id(move), exact))
    if hit is not None and hit[0] is move:
        lq_r = hit[1]
    else:
        lq_r = reverse_log_prob(cur.grammar, move, space, exact=exact, inverse=inverse)
        if len(memo) >= 4096:
            memo.clear()
        memo[(id(move), exact)] = (move, lq_r)
    log_a = (new.log_posterior - cur.log_posterior) / t + lq_r - lq_f
    accepted = lq_r > -math.inf and new.log_posterior > -math.inf and (
        log_a >= 0 or math.log(float(torch.rand((), dtype=torch.float64, generator=generator)) + 1e-300) < log_a)
    if check:
        _check_round_trip(cur.grammar, move, choices, lq_f, lq_r, space, exact, inverse or inverse_choice)
    step = MHStep(move, new, lq_f, lq_r, log_a, bool(accepted), t, choices)
    return (new if accepted else cur), step


def _check_round_trip(old: Grammar, move: Move, choices: dict, lq_f: float, lq_r: float, space: ProposalSpace,
                      exact: bool, inverse) -> None:
    """The run-time verification of ``mh_step(check=True)`` (see there)."""
    def fail(what: str):
        raise InvolutionCheckError(f"{move.op} move {move.choice!r}: {what}")

    lp, again = log_prob_of_choice(old, space, choices)
    if again is None or again.grammar != move.grammar or not math.isclose(lp, lq_f, rel_tol=0, abs_tol=1e-9):
        fail(f"replaying the forward choices gives log q {lp!r} instead of {lq_f!r} or another grammar")
    data = inverse(old, move, space)
    if data is None:
        if lq_r > -math.inf and (exact or move.op != "merge"):
            fail(f"no inverse choice, yet the reverse log-probability is {lq_r!r}")
        return
    lp_back, back = log_prob_of_choice(move.grammar, space, data)
    if back is None:
        fail("the inverse choice is not a move of the inverse operator at the proposed grammar")
    round_trip = canonical_form(back.grammar)[0] == canonical_form(old)[0]
    if move.exact_inverse and not round_trip:
        fail(f"the inverse {back.op} {back.choice!r} does not give the original grammar back")
    used = lp_back if (round_trip or not exact) else -math.inf
    if not (used == lq_r or math.isclose(used, lq_r, rel_tol=0, abs_tol=1e-9)):
        fail(f"the acceptance ratio used log q(G | G') = {lq_r!r}, the conditioned inverse gives {used!r}")


class GrammarMH:
    """Metropolis-Hastings over grammar space (§4.5.3, eq. 4.11–4.16).

    Parameters
    ----------
    prior:
        An object with ``log_prob(grammar)`` (see :mod:`models.grammar_prior`).
    steps:
        Number of MH iterations.
    weights:
        Operator weights η_op (mapping op -> weight; default all 1).
    connectivity:
        A :class:`inference.operators.Connectivity` (default unrestricted).
    temperature:
        A float, a callable ``step -> T`` or ``None`` (geometric decay from 0.3 to 0.02 over ``steps``).
    likelihood, parameters:
        Passed to :class:`GrammarScorer` (``likelihood=False`` samples the prior).
    exact:
        Reject moves without an exact inverse (exact detailed balance; see
        :func:`inference.operators.reverse_log_prob`).  Default ``False`` (the thesis' scoring).
    keep_grammars:
        Store each proposed grammar in the history (needed for plots under other priors).
    chains:
        Independent chains of ``steps`` steps each, run one after the other from the initial
        grammar with one shared score cache; the reported grammar is selected over all of them and
        the history holds their steps in order (``chains * steps`` records).  Default 1 (the thesis).
    occam_window:
        The reported grammar is the one of minimum description length among all scored grammars
        whose log posterior is within this many nats of the best (:func:`occam_select`); ``0``
        reports the maximum-a-posteriori grammar.  The MAP grammar is always in
        ``InductionResult.map``.  Default 1 nat (posterior ratio e).
    """

    def __init__(self, prior, *, steps: int = 400, weights: Mapping[str, float] | None = None,
                 connectivity: Connectivity = UNRESTRICTED, temperature=None, likelihood: bool = True,
                 parameters: str = "inside-outside", exact: bool = False, keep_grammars: bool = True,
                 progress_bar: bool = True, occam_window: float = 1.0, chains: int = 1):
        if int(steps) < 0:
            raise ConfigError("steps must be >= 0")
        if int(chains) < 1:
            raise ConfigError("chains must be >= 1")
        self.chains = int(chains)
        if not float(occam_window) >= 0:
            raise ConfigError(f"the Occam window must be >= 0 nats, got {occam_window!r}")
        self.occam_window = float(occam_window)
        self.prior = prior
        self.steps = int(steps)
        self.weights = dict(weights) if weights is not None else {op: 1.0 for op in OPERATORS}
        self.connectivity = connectivity
        self.temperature = _schedule(temperature, self.steps)
        self.likelihood = likelihood
        self.parameters = parameters
        self.exact = exact
        self.keep_grammars = keep_grammars
        self.progress_bar = progress_bar

    def scorer(self, sequences) -> GrammarScorer:
        """The chain's default scorer: :class:`inference.incremental.IncrementalScorer` (the same
        scores as :class:`GrammarScorer`, re-parsing only the sequences a move can reach)."""
        from pgm.inference.incremental import IncrementalScorer

        return IncrementalScorer(sequences, self.prior, likelihood=self.likelihood, parameters=self.parameters)

    @staticmethod
    def _pruned(scorer: GrammarScorer, sc: Score) -> Score:
        """``sc`` with its unused productions dropped (:func:`prune_unused`) and re-scored.  A
        grammar of posterior −inf is returned as it is: its zero-probability productions may be
        the ones some sequence needs, so pruning means nothing there."""
        return scorer.pruned(sc) if isinstance(scorer, GrammarScorer) else _pruned_score(scorer, sc)

    def fit(self, sequences: Sequence[Sequence[str]], init: Grammar | None = None, *, seed: int | None = None,
            generator: torch.Generator | None = None, scorer: GrammarScorer | None = None,
            check: bool = False) -> InductionResult:
        """Run the chain from ``init`` (default: the least-general grammar, GR 4.6): a loop over
        :func:`mh_step`.

        ``sequences``: the observed primitive sequences (duplicates count).  Randomness:
        ``generator`` (a ``torch.Generator``, advanced by the run), or ``seed`` (a fresh generator
        seeded with it), or neither (torch's global random state).  ``scorer`` lets several runs
        share one score cache.  ``check``: verify every move's round trip (:func:`mh_step`).
        """
        seqs = _prepare(sequences)
        if generator is None and seed is not None:
            generator = torch.Generator().manual_seed(int(seed))
        scorer = scorer or self.scorer(seqs)
        with collector_paused(PAUSE_COLLECTOR):
            return self._run(seqs, init, generator, scorer, check)

    def _run(self, seqs, init, generator, scorer, check) -> InductionResult:
        """The chain loop of :meth:`fit`."""
        space = ProposalSpace(self.weights, self.connectivity)
        current = init if init is not None else least_general_grammar(seqs)
        cur = scorer.score(current)
        initial = cur
        best, best_step = self._pruned(scorer, cur), 0
        visited = StructureTable()       # per structure: (Score, step), canonicalised lazily
        visited.add(best.grammar, (best, 0))
        history: list[Record] = []
        n_acc = 0
        total = self.steps * self.chains
        steps = progress(range(total), total=total, desc="grammar MH") if self.progress_bar else range(total)
        for j in steps:
            i = j % self.steps
            if i == 0:
                cur = initial          # every chain starts from the initial grammar
            cur, st = mh_step(cur, scorer, space, generator, temperature=float(self.temperature(i)),
                              exact=self.exact, check=check)
            if st.move is None:
                history.append(step_record(j + 1, None, False, cur.log_posterior, cur.log_likelihood,
                                           cur.log_prior, -math.inf, -math.inf, st.temperature, None,
                                           cur.log_posterior))
                continue
            new = st.proposed
            cand = self._pruned(scorer, new)
            if cand.log_posterior > -math.inf:
                visited.setdefault(cand.grammar, (cand, j + 1))
            if cand.log_posterior > best.log_posterior:
                best, best_step = cand, j + 1
            n_acc += st.accepted
            history.append(step_record(j + 1, st.op, st.accepted, new.log_posterior, new.log_likelihood,
                                       new.log_prior, st.log_q_forward, st.log_q_reverse, st.temperature,
                                       new.grammar if self.keep_grammars else None, cur.log_posterior))
        chosen = occam_select([sc for sc, _ in visited.values()], self.occam_window)
        named = readable_names(chosen.grammar)
        return InductionResult(named, chosen.log_posterior, chosen.log_likelihood, chosen.log_prior,
                               visited.find(chosen.grammar)[1][1], n_acc,
                               total, History(history), initial, "mh",
                               Score(readable_names(best.grammar), best.log_likelihood, best.log_prior), best_step,
                               self.occam_window)


def acceptance_summary(history) -> dict:
    """Where a chain's proposals were accepted or rejected, per operator and overall.

    ``history``: the records of :meth:`GrammarMH.fit`.  Each proposal falls in one class:
    ``accepted``; ``no_move`` (no operator applied); ``zero_likelihood`` (the proposed grammar
    cannot produce some sequence); ``no_reverse`` (log q(G | G') = −inf: the move has no inverse
    at G'); ``uphill_rejected`` (a posterior at least the current one, rejected because the
    proposal ratio q(G | G') / q(G' | G) outweighs the gain); ``downhill_rejected`` (a lower
    posterior, rejected by the Metropolis–Hastings draw).  Returns ``{"total": {...}, "by_op": {op: {...}}}``."""
    classes = ("accepted", "no_move", "zero_likelihood", "no_reverse", "uphill_rejected", "downhill_rejected")

    def empty():
        return dict.fromkeys(("proposed",) + classes, 0)

    total, by_op = empty(), {}
    for r in history:
        op = r.op or "none"
        row = by_op.setdefault(op, empty())
        if r.op is None:
            kind = "no_move"
        elif r.accepted:
            kind = "accepted"
        elif not r.log_posterior > -math.inf:
            kind = "zero_likelihood"
        elif not r.log_q_reverse > -math.inf:
            kind = "no_reverse"
        elif r.log_posterior >= r.current_log_posterior:
            kind = "uphill_rejected"
        else:
            kind = "downhill_rejected"
        for d in (total, row):
            d["proposed"] += 1
            d[kind] += 1
    return {"total": total, "by_op": by_op}


# ---------------------------------------------------------------------------------------------
# Beam search baseline
# ---------------------------------------------------------------------------------------------
class BeamSearch:
    """Beam search over merge and chunk moves with the MH score (Stolcke 1994; Lee et al. 2013).

    Every grammar in the beam is expanded by all its merges (same compatibility restriction) and
    all chunks of subsequences that occur at least twice; the ``width`` best distinct grammars
    form the next beam.  Stops after ``patience`` iterations without improvement, after
    ``max_iterations`` or after ``max_evaluations`` new score evaluations.
    """

    def __init__(self, prior, *, width: int = 3, max_iterations: int = 50, patience: int = 2,
                 max_evaluations: int = 2000, connectivity: Connectivity = UNRESTRICTED,
                 parameters: str = "inside-outside"):
        if width < 1:
            raise ConfigError("beam width must be >= 1")
        self.prior = prior
        self.width, self.max_iterations, self.patience = int(width), int(max_iterations), int(patience)
        self.max_evaluations = int(max_evaluations)
        self.connectivity = connectivity
        self.parameters = parameters

    def fit(self, sequences, init: Grammar | None = None, *, seed: int | None = None,
            scorer: GrammarScorer | None = None) -> InductionResult:
        seqs = _prepare(sequences)
        scorer = scorer or GrammarScorer(seqs, self.prior, parameters=self.parameters)
        start = init if init is not None else least_general_grammar(seqs)
        s0 = scorer.score(start)
        from .search import beam_rounds  # the beam loop shared with the data-driven search

        best, best_it, history, _ = beam_rounds(
            scorer, s0, lambda g: _beam_neighbours(g, self.connectivity), width=self.width,
            patience=self.patience, max_rounds=self.max_iterations, max_evaluations=self.max_evaluations,
            label="beam", desc="beam search", prune=False)
        it = len(history)
        return InductionResult(readable_names(best.grammar), best.log_posterior, best.log_likelihood,
                               best.log_prior, best_it, len(history), it, History(history), s0, "beam",
                               Score(readable_names(best.grammar), best.log_likelihood, best.log_prior), best_it)


def _beam_neighbours(grammar: Grammar, connectivity: Connectivity):
    d = domains(grammar, connectivity)
    for a, b in d.merge:
        yield merge(grammar, a, b)[0]
    counts: dict[tuple, int] = {}
    for p in grammar.productions:
        r = p.rhs
        for n in range(2, len(r) + 1):
            for i in range(len(r) - n + 1):
                counts[r[i:i + n]] = counts.get(r[i:i + n], 0) + 1
    for seq in d.chunk:
        if counts.get(seq, 0) >= 2:
            yield chunk(grammar, seq)


# Readable nonterminal names live in inference/naming.py (imported here for the results above)
from .naming import readable_names  # noqa: E402
