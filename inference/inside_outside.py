"""Inside-outside: EM re-estimation of a PCFG's production probabilities from a corpus.

Works for grammars in any form (no CNF): the E-step takes expected production counts from the
semiring core (:mod:`pgm.semiring`) over the packed Earley forests (:mod:`pgm.parse`) — the
gradient of the corpus log-likelihood with respect to the production log-probabilities, computed
on the core's no-grad path by its outside pass —, the M-step normalises them per left-hand side,

    θ_{A→β} ← (E[c(A→β)] + α) / Σ_{β'} (E[c(A→β')] + α),

with an optional pseudocount α (a symmetric Dirichlet(α + 1) MAP estimate).  Every distinct
sentence is parsed once (:func:`pgm.parse.compile_forests`: length buckets of many short
sentences in one batched chart pass, :mod:`pgm.cky`, the others by Earley); the forests are
compiled into one hypergraph, so an EM iteration is two vectorised passes (inside, outside)
whatever the corpus size.  The log-likelihood of the
corpus (eq. 4.5, duplicates counted) never decreases from one iteration to the next.

Example::

    >>> from pgm import Grammar
    >>> from pgm.inference import InsideOutside
    >>> g = Grammar.from_text("S -> S S [0.5] | a [0.5]")
    >>> res = InsideOutside().fit(g, [["a"], ["a", "a"], ["a"]])
    >>> res.grammar.prob("S", ("a",))  # 4 uses of S -> a, 1 of S -> S S
    0.8
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from pgm.errors import ConfigError
from pgm.grammar import Grammar
from pgm.history import History
from pgm.parse import compile_forests
from pgm.progress import progress


def _history(lls) -> History:
    return History({"iteration": t, "log_likelihood": float(ll)} for t, ll in enumerate(lls))


@dataclass(frozen=True)
class InsideOutsideResult:
    """The re-estimated grammar, its corpus log-likelihood and the per-iteration history.

    ``history`` is a :class:`pgm.history.History` with one record per parameter set:
    ``iteration`` t and ``log_likelihood`` after t EM updates (record 0: the input grammar;
    ``history["log_likelihood"][-1] == log_likelihood``).  ``converged``
    tells whether the improvement fell below the tolerance before ``max_iterations``.
    ``log_likelihood`` is ``-inf`` (and the grammar returned unchanged) when some sentence has
    no parse tree.
    """

    grammar: Grammar
    log_likelihood: float
    history: History = field(default_factory=History)
    iterations: int = 0
    converged: bool = False


class InsideOutside:
    """EM for production probabilities (inside-outside on Earley forests).

    Parameters
    ----------
    max_iterations:
        Most EM updates.
    tol:
        Stop when an update raises the log-likelihood by less than ``tol · max(1, |LL|)``.
    pseudocount:
        α ≥ 0 added to every expected count before normalising (0: maximum likelihood).
        Left-hand sides with no expected use (and α = 0) keep their probabilities.
    show_progress:
        Show a progress bar over iterations (off by default: this runs inside MCMC loops).
    """

    def __init__(self, max_iterations: int = 100, tol: float = 1e-9, pseudocount: float = 0.0,
                 show_progress: bool = False):
        if max_iterations < 0:
            raise ConfigError(f"max_iterations must be >= 0, got {max_iterations}")
        if not (pseudocount >= 0.0 and math.isfinite(pseudocount)):
            raise ConfigError(f"pseudocount must be a finite number >= 0, got {pseudocount}")
        self.max_iterations = int(max_iterations)
        self.tol = float(tol)
        self.pseudocount = float(pseudocount)
        self.show_progress = show_progress

    def fit(self, grammar: Grammar, corpus: Sequence[Sequence[str]]) -> InsideOutsideResult:
        """Re-estimate ``grammar``'s probabilities on ``corpus`` (a list of sentences; repeated
        sentences count as often as they occur).  Returns a new grammar; the input is unchanged.
        Raises :class:`~pgm.errors.UnknownTerminalError` for a symbol not in the grammar."""
        corpus = [tuple(s) for s in corpus]
        compiled = compile_forests(grammar, corpus, keep_zero=self.pseudocount > 0.0)
        return em(grammar, compiled.e_step, max_iterations=self.max_iterations, tol=self.tol,
                  pseudocount=self.pseudocount, show_progress=self.show_progress)


def em(grammar: Grammar, e_step, *, max_iterations: int = 100, tol: float = 1e-9, pseudocount: float = 0.0,
       show_progress: bool = False) -> InsideOutsideResult:
    """The EM loop of :class:`InsideOutside` for any E-step: ``e_step(log θ)`` returns the corpus
    log-likelihood and the (P,) expected production counts (``grammar.productions`` order), e.g.
    :meth:`pgm.parse.CompiledCorpus.e_step` or the kept forests of
    :class:`inference.incremental.IncrementalScorer`.  Starts from ``grammar``'s probabilities."""
    alpha = float(pseudocount)
    lhs = grammar.lhs_tensor().numpy()
    n_lhs = len(grammar.nonterminals)
    theta = grammar.prob_tensor().numpy().copy()
    with np.errstate(divide="ignore"):
        log_theta = np.log(theta)
    ll, counts = e_step(log_theta)
    history = [ll]
    if not math.isfinite(ll):
        return InsideOutsideResult(grammar, ll, _history(history), 0, False)
    converged = False
    it = 0
    steps = range(max_iterations)
    if show_progress:
        steps = progress(steps, total=max_iterations, desc="inside-outside")
    for it in steps:
        c = counts + alpha
        totals = np.bincount(lhs, weights=c, minlength=n_lhs)
        used = totals[lhs] > 0.0
        new_theta = np.where(used, c / np.where(used, totals[lhs], 1.0), theta)
        with np.errstate(divide="ignore"):
            new_log = np.log(new_theta)
        new_ll, new_counts = e_step(new_log)
        gain = new_ll - ll
        theta, log_theta, ll, counts = new_theta, new_log, new_ll, new_counts
        history.append(ll)
        if gain < tol * max(1.0, abs(ll)):
            converged = True
            it += 1
            break
    else:
        it = max_iterations
    new_grammar = grammar.with_probs(theta.tolist(), normalize=True) if it else grammar
    return InsideOutsideResult(new_grammar, float(ll), _history(history), it, converged)
