"""The task protocol of grammar reinforcement learning (thesis chapter 5).

A task is a model: its rules, grammar, reward and rollout live together in ``pgm.models``
(:mod:`pgm.models.anbn`, :mod:`pgm.models.tictactoe`, :mod:`pgm.models.cleaning`).  What a
learner such as :class:`pgm.inference.npg.NPG` needs of a task is only

* ``task.grammar`` — the :class:`pgm.grammar.Grammar` whose production probabilities are the
  policy, and
* ``task.rollout(probs, n, generator)`` — n sampled paths per trial for probabilities
  ``probs (K, P)`` as a :class:`Rollout`: which productions each path used and what it returned.

This module holds that protocol (:class:`Task`, :class:`Rollout`) and the two small functions a
rollout is built from (:func:`counts_from_derivations`, :func:`discounted_return`), so a task
model depends on nothing but ``pgm``::

    from pgm.models.task import Rollout, Task, discounted_return
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import torch

from pgm.grammar import Grammar

__all__ = ["Task", "Rollout", "counts_from_derivations", "discounted_return"]

DTYPE = torch.float64


def counts_from_derivations(derivations: torch.Tensor, n_productions: int, weights: torch.Tensor | None = None) -> torch.Tensor:
    """Production counts (..., P) from padded derivations (..., L) (−1 = padding); with
    ``weights (...)`` each derivation's counts are scaled by its weight."""
    mask = derivations >= 0
    w = mask.to(DTYPE)
    if weights is not None:
        w = w * weights.to(DTYPE)[..., None]
    out = torch.zeros(*derivations.shape[:-1], n_productions, dtype=DTYPE)
    return out.scatter_add_(-1, derivations.clamp(min=0), w)


def discounted_return(rewards: torch.Tensor, discount: float = 1.0) -> torch.Tensor:
    """Σ_t β_t r_t with β_t = discount^t over the last axis (H) of ``rewards`` (eq. 5.5)."""
    H = rewards.shape[-1]
    beta = torch.as_tensor(discount, dtype=DTYPE) ** torch.arange(H, dtype=DTYPE)
    return (rewards.to(DTYPE) * beta).sum(-1)


@dataclass(frozen=True)
class Rollout:
    """A batch of sampled paths for K trials × n paths.

    ``derivations (K, n, L)`` — production indices used by each path (all its trees; order does
    not matter; −1 pads), ``returns (K, n)`` — Σ_t β_t r(T_t) (eq. 5.5), ``stats`` — extra
    per-path figures (K, n) averaged into the history.

    Optional variance reduction (both keep the estimator unbiased):

    * ``credit (K, n, L)`` — the return credited to each derivation entry instead of the path
      return, e.g. the reward-to-go from that node (causality: choices cannot affect earlier
      rewards);
    * ``groups`` (K, n) or (K, n, L) — integer ids; the baseline of an entry is the average
      credit of the entries (of the same trial) in its group, e.g. the start board or the
      state in which the choice was made (a state-dependent average-reward baseline).  Without
      groups the baseline is the trial's average return (the thesis' choice)."""

    derivations: torch.Tensor
    returns: torch.Tensor
    stats: dict = field(default_factory=dict)
    groups: torch.Tensor | None = None
    credit: torch.Tensor | None = None

    def counts(self, n_productions: int) -> torch.Tensor:
        """Dense path counts (K, n, P)."""
        return counts_from_derivations(self.derivations, n_productions)

    def advantages(self, baseline: bool = True) -> torch.Tensor:
        """Per-entry advantages (K, n, L): credit minus its baseline (zero on padding)."""
        der = self.derivations
        mask = der >= 0
        R = self.returns.to(DTYPE)
        credit = R[..., None].expand(der.shape) if self.credit is None else self.credit.to(DTYPE)
        if not baseline:
            return torch.where(mask, credit, torch.zeros_like(credit))
        if self.groups is None:
            b = R.mean(-1)[:, None, None]
            if self.credit is not None:
                m = mask.to(DTYPE)
                b = ((credit * m).sum((1, 2)) / m.sum((1, 2)).clamp(min=1))[:, None, None]
            adv = credit - b
        else:
            grp = self.groups if self.groups.dim() == 3 else self.groups[..., None].expand(der.shape)
            K = der.shape[0]
            G = int(grp.max()) + 1
            m = mask.to(DTYPE)
            flat_g = grp.reshape(K, -1).clamp(min=0)
            s = torch.zeros(K, G, dtype=DTYPE).scatter_add_(1, flat_g, (credit * m).reshape(K, -1))
            c = torch.zeros(K, G, dtype=DTYPE).scatter_add_(1, flat_g, m.reshape(K, -1))
            b = torch.gather(s / c.clamp(min=1), 1, flat_g).reshape(der.shape)
            adv = credit - b
        return torch.where(mask, adv, torch.zeros_like(adv))


class Task(Protocol):
    """What :meth:`pgm.inference.npg.NPG.fit` learns on: a grammar and a sampler of paths with
    their returns."""

    grammar: Grammar

    def rollout(self, probs: torch.Tensor, n: int, generator: torch.Generator) -> Rollout: ...
