"""The a^n b^n toy task of §5.2.1: GR 5.1, the length reward and its exact optimum.

GR 5.1::

    START -> A [1.0]
    A -> a A b [0.25] | c A b [0.25] | a A c [0.25] | a b [0.25]

Every tree is a chain: N recursive expansions (N ~ Geometric, P(N = k) = p_ab (1 − p_ab)^k)
then ``a b``, so |T| = 2N + 2, and every c-production adds exactly one c.  The reward (§5.2.1)

    r(T) = exp(−(|T| − d)²/2) − 0.1·|T|_c − 1

therefore has the exact expectation

    E r = Σ_k p_ab (1 − p_ab)^k exp(−(2k + 2 − d)²/2) − 0.1 (p_cAb + p_aAc)/p_ab − 1,

which :func:`expected_reward` evaluates (the series truncated where its tail bound
(1 − p_ab)^{k+1} drops below ``tol``) and :func:`optimum` maximises: the c-term only decreases
in p_cAb + p_aAc and the length term depends on p_ab alone, so the optimum has the
c-productions at 0 and p_ab found by a bounded 1-d search.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import torch

from pgm.errors import ConfigError
from pgm.grammar import Grammar

GRAMMAR_TEXT = """\
START -> A [1.0]
A -> a A b [0.25] | c A b [0.25] | a A c [0.25] | a b [0.25]
"""

DTYPE = torch.float64


@lru_cache(maxsize=1)
def anbn_grammar() -> Grammar:
    """GR 5.1 (the c-productions are ``c A b`` and ``a A c``)."""
    return Grammar.from_text(GRAMMAR_TEXT)


def reward(length: torch.Tensor, n_c: torch.Tensor, desired_length: float = 10.0) -> torch.Tensor:
    """r(T) = exp(−(|T| − d)²/2) − 0.1·|T|_c − 1 (§5.2.1), elementwise."""
    length = length.to(DTYPE)
    return torch.exp(-(length - desired_length) ** 2 / 2) - 0.1 * n_c.to(DTYPE) - 1.0


def _split(probs) -> tuple[float, float, float, float]:
    p = torch.as_tensor(probs, dtype=DTYPE)
    if p.shape[-1] == 5:
        p = p[..., 1:]
    return tuple(float(v) for v in p)  # aAb, cAb, aAc, ab


def length_distribution(p_ab: float, tol: float = 1e-15) -> tuple[torch.Tensor, torch.Tensor]:
    """(lengths, probabilities) of |T| = 2k + 2, k = 0..K with tail mass (1 − p_ab)^{K+1} < tol."""
    if not 0 < p_ab <= 1:
        raise ConfigError(f"p(A -> a b) must be in (0, 1], got {p_ab}")
    q = 1.0 - p_ab
    K = 0 if q == 0 else max(0, int(math.ceil(math.log(tol) / math.log(q))))
    k = torch.arange(K + 1, dtype=DTYPE)
    return 2 * k + 2, p_ab * torch.as_tensor(q, dtype=DTYPE) ** k


def expected_reward(probs, desired_length: float = 10.0, tol: float = 1e-15) -> float:
    """Exact E r(T) under GR 5.1 with ``probs`` — either the grammar's 5 production
    probabilities or the 4 of A (order aAb, cAb, aAc, ab); error below ``tol``."""
    _, p_cab, p_aac, p_ab = _split(probs)
    lengths, w = length_distribution(p_ab, tol)
    return float((w * torch.exp(-(lengths - desired_length) ** 2 / 2)).sum()) - 0.1 * (p_cab + p_aac) / p_ab - 1.0


def expected_length(probs) -> float:
    """E|T| = 2/p_ab (= 2 E N + 2)."""
    return 2.0 / _split(probs)[3]


def expected_c(probs) -> float:
    """E|T|_c = (p_cAb + p_aAc)/p_ab."""
    _, a, b, p_ab = _split(probs)
    return (a + b) / p_ab


@dataclass(frozen=True)
class AnbnOptimum:
    """The exact optimum: A's probabilities (aAb, cAb, aAc, ab), E r, E|T|."""

    probs: tuple[float, float, float, float]
    expected_reward: float
    expected_length: float


def optimum(desired_length: float = 10.0) -> AnbnOptimum:
    """Maximise :func:`expected_reward` exactly (c-productions 0, bounded search over p_ab)."""
    from scipy.optimize import minimize_scalar

    f = lambda pab: -expected_reward((1 - pab, 0.0, 0.0, pab), desired_length)
    # coarse grid then a bounded refinement (the function is smooth and unimodal in practice)
    grid = torch.linspace(1e-3, 1.0, 200, dtype=DTYPE)
    vals = torch.tensor([f(float(x)) for x in grid])
    i = int(vals.argmin())
    lo, hi = float(grid[max(i - 1, 0)]), float(grid[min(i + 1, len(grid) - 1)])
    res = minimize_scalar(f, bounds=(lo, hi), method="bounded", options={"xatol": 1e-12})
    pab = float(res.x)
    probs = (1 - pab, 0.0, 0.0, pab)
    return AnbnOptimum(probs, expected_reward(probs, desired_length), 2.0 / pab)


@dataclass(frozen=True)
class AnbnTask:
    """The §5.2.1 learning task: paths of ``horizon`` trees from GR 5.1, return
    Σ_t discount^t r(T_t).  Sampling uses :func:`pgm.compiled.sample` with per-sample
    probabilities, so all trials are one batch."""

    desired_length: float = 10.0
    horizon: int = 1
    discount: float = 1.0
    max_depth: int = 400

    @property
    def grammar(self) -> Grammar:
        return anbn_grammar()

    def rollout(self, probs: torch.Tensor, n: int, generator: torch.Generator):
        """Sample n paths per trial for ``probs (K, P)`` → :class:`pgm.models.task.Rollout`
        object (derivations (K, n, H·D), returns (K, n), stats length / n_c)."""
        from pgm.models.task import Rollout, discounted_return
        from pgm.compiled import sample

        g = self.grammar
        K = probs.shape[0]
        H = self.horizon
        per = probs.to(DTYPE).repeat_interleave(n * H, dim=0)
        batch = sample(g, K * n * H, probs=per, generator=generator, max_depth=self.max_depth, on_limit="truncate")
        c = g.terminal_index["c"]
        sent = batch.sentences
        n_c = ((sent == c) & (sent >= 0)).sum(-1)
        lengths = batch.lengths
        r = reward(lengths, n_c, self.desired_length).reshape(K, n, H)
        der = batch.derivations.reshape(K, n, -1)
        stats = {"length": lengths.to(DTYPE).reshape(K, n, H).mean(-1),
                 "n_c": n_c.to(DTYPE).reshape(K, n, H).mean(-1)}
        if bool(batch.truncated.any()):
            stats["truncated"] = batch.truncated.to(DTYPE).reshape(K, n, H).mean(-1)
        return Rollout(der, discounted_return(r, self.discount), stats)
