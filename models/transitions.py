"""Sequencing primitives by a first-order transition table (thesis §3.5, before grammars).

A :class:`TransitionTable` counts, over labelled primitive sequences (e.g. ProbS
segmentations), how often primitive ``b`` follows primitive ``a``, how often a sequence starts
with ``a`` and how often it ends after ``a``; normalised rows are a Markov chain over the
primitives with a start and a stop state.  :meth:`TransitionTable.sample` draws new sequences
(orders never demonstrated included, when the table allows them), :meth:`log_prob` scores one.

:func:`continuous_trajectory` turns a sequence into one movement: primitive ``k`` is its
library ProMP conditioned (:meth:`pgm.promp.ProMP.condition`) to start where primitive ``k-1``
ended (phase 0), so the produced trajectory has no jumps; its endpoint is the conditioned mean
at phase 1.  Layout as :func:`pgm.sim.demos.assemble`: consecutive pieces share one sample.

The table is the maximum-likelihood estimate of a first-order chain: ``P(b | a) =
n(a → b) / Σ_c n(a → c)`` with the stop state among the ``c`` (``pseudocount`` adds to every
count of a primitive that was seen).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch

from pgm.errors import ConfigError, DataError

DTYPE = torch.float64
START, STOP = "<start>", "<stop>"

__all__ = ["TransitionTable", "continuous_trajectory", "mean_durations"]


@dataclass(frozen=True)
class TransitionTable:
    """A first-order chain over ``names``: ``counts`` is ``(K + 1, K + 1)``, row ``0`` the start
    state and rows ``1..K`` the primitives, column ``0`` the stop state and columns ``1..K`` the
    primitives (so ``counts[0, 0]`` is always 0: no empty sequence)."""

    names: tuple
    counts: torch.Tensor
    pseudocount: float = 0.0

    @classmethod
    def fit(cls, sequences, names: Sequence[str] | None = None, pseudocount: float = 0.0) -> "TransitionTable":
        """Count starts, transitions and stops of ``sequences`` (iterables of primitive names);
        ``names`` fixes the order (default: sorted names seen); an unknown name is a DataError."""
        seqs = [tuple(str(s) for s in seq) for seq in sequences]
        if not seqs or any(len(s) == 0 for s in seqs):
            raise DataError("a transition table needs at least one non-empty sequence")
        if not (math.isfinite(pseudocount) and pseudocount >= 0):
            raise ConfigError(f"pseudocount must be >= 0, got {pseudocount}")
        names = tuple(sorted({a for s in seqs for a in s})) if names is None else tuple(str(n) for n in names)
        index = {n: i + 1 for i, n in enumerate(names)}
        rows, cols = [], []
        for k, s in enumerate(seqs):
            unknown = [a for a in s if a not in index]
            if unknown:
                raise DataError(f"sequence {k} uses {unknown[0]!r}, which is not a primitive of the table "
                                f"({', '.join(names)})")
            ids = [0] + [index[a] for a in s] + [0]
            rows += ids[:-1]
            cols += ids[1:]
        K = len(names)
        counts = torch.zeros(K + 1, K + 1, dtype=DTYPE)
        counts.index_put_((torch.tensor(rows), torch.tensor(cols)), torch.ones(len(rows), dtype=DTYPE), accumulate=True)
        return cls(names, counts, float(pseudocount))

    @property
    def probs(self) -> torch.Tensor:
        """Row-normalised ``(K + 1, K + 1)`` transition probabilities (a row never left is 0)."""
        c = self.counts.clone()
        if self.pseudocount > 0:
            seen = c.sum(1, keepdim=True) > 0
            add = torch.full_like(c, self.pseudocount)
            add[0, 0] = 0.0
            c = torch.where(seen, c + add, c)
        total = c.sum(1, keepdim=True)
        return torch.where(total > 0, c / total.clamp(min=1e-300), torch.zeros_like(c))

    def _ids(self, sequence) -> list[int]:
        index = {n: i + 1 for i, n in enumerate(self.names)}
        try:
            return [index[str(a)] for a in sequence]
        except KeyError as exc:
            raise DataError(f"{exc.args[0]!r} is not a primitive of the table ({', '.join(self.names)})") from None

    def log_prob(self, sequence) -> float:
        """``log P(sequence)`` under the chain (start, transitions, stop); ``-inf`` if impossible."""
        ids = [0] + self._ids(sequence) + [0]
        if len(ids) == 2:
            return float("-inf")
        P = self.probs
        p = P[torch.tensor(ids[:-1]), torch.tensor(ids[1:])]
        return float(p.log().sum())

    def sample(self, n: int, generator: torch.Generator | None = None, max_length: int = 50) -> list[tuple]:
        """``n`` sequences drawn from the chain (all ``n`` chains advanced together); a chain not
        stopped after ``max_length`` primitives is cut there."""
        if n < 1 or max_length < 1:
            raise ConfigError("n and max_length must be positive")
        P = self.probs
        state = torch.zeros(n, dtype=torch.long)
        alive = torch.ones(n, dtype=torch.bool)
        out = torch.zeros(n, max_length, dtype=torch.long)
        for t in range(max_length):  # over sequence positions (≤ max_length), not time steps
            rows = P[state]
            rows = torch.where(rows.sum(1, keepdim=True) > 0, rows, torch.eye(len(self.names) + 1, dtype=DTYPE)[0])
            nxt = torch.multinomial(rows, 1, generator=generator).squeeze(1)
            nxt = torch.where(alive, nxt, torch.zeros_like(nxt))
            out[:, t] = nxt
            alive = alive & (nxt != 0)
            state = nxt
            if not bool(alive.any()):
                break
        return [tuple(self.names[i - 1] for i in row.tolist() if i != 0) for row in out[:, :]]

    def sample_unseen(self, demonstrated, generator: torch.Generator | None = None, *, length: int | None = None,
                      draws: int = 512) -> tuple:
        """A sequence drawn from the chain that is none of ``demonstrated`` (and has ``length``
        primitives, if given): the first such of ``draws`` samples; DataError when none is."""
        seen = {tuple(str(a) for a in s) for s in demonstrated}
        for s in self.sample(draws, generator):
            if s not in seen and (length is None or len(s) == length):
                return s
        raise DataError(f"none of {draws} sampled sequences is new" + (f" with {length} primitives" if length else ""))

    def successors(self, name: str) -> dict:
        """``{next primitive or STOP: probability}`` with positive probability after ``name``."""
        i = self._ids([name])[0]
        row = self.probs[i]
        return {(STOP if j == 0 else self.names[j - 1]): float(row[j]) for j in range(row.numel()) if row[j] > 0}

    def to_dict(self) -> dict:
        return {"names": list(self.names), "counts": self.counts.tolist(), "pseudocount": self.pseudocount}


#: variance (units²) of an end-target entry left free (NaN): large enough that it does not pull
FREE_VARIANCE = 1e8


def continuous_trajectory(library, sequence, n_samples, start=None, y_cov=None, *, targets=None,
                          target_var: float = 0.0, cov_scale: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """One trajectory for ``sequence`` (names of ``library``'s primitives): primitive ``k`` is
    conditioned to start at primitive ``k-1``'s end (the first at ``start`` if given) and
    contributes its conditioned mean over ``n_samples`` samples (an int, or one per primitive,
    or a ``{name: samples}`` mapping).  Returns ``(x (T, D), boundaries (K-1,))``; consecutive
    pieces share their meeting sample.

    ``targets``: optional, one entry per primitive, ``None`` or a ``(D,)`` end point (phase 1)
    whose NaN entries are free (a point of interest such as a hole's position, the orientation
    left to the primitive); conditioned jointly with the start, with variance ``target_var`` on
    the given entries (0: exact up to a jitter) and :data:`FREE_VARIANCE` on the free ones.
    ``cov_scale`` multiplies every primitive's weight covariance before conditioning (the thesis
    widened primitives learned from six samples so that they could reach new targets, §3.4.2)."""
    seq = [str(a) for a in sequence]
    if not seq:
        raise DataError("an empty sequence has no trajectory")
    names = tuple(library.names or ())
    missing = [a for a in seq if a not in names]
    if missing:
        raise DataError(f"primitive {missing[0]!r} is not in the library ({', '.join(names)})")
    if isinstance(n_samples, int):
        counts = [n_samples] * len(seq)
    elif isinstance(n_samples, dict):
        counts = [int(n_samples[a]) for a in seq]
    else:
        counts = [int(c) for c in n_samples]
    if len(counts) != len(seq) or min(counts) < 2:
        raise ConfigError("need at least 2 samples for every primitive of the sequence")
    if not (math.isfinite(cov_scale) and cov_scale > 0) or not (math.isfinite(target_var) and target_var >= 0):
        raise ConfigError(f"cov_scale must be > 0 and target_var >= 0, got {cov_scale} and {target_var}")
    D = library[seq[0]].n_dof
    ends = _end_targets(targets, len(seq), D)
    current = None if start is None else torch.as_tensor(start, dtype=DTYPE)
    pieces = []
    for name, T, end in zip(seq, counts, ends):
        promp = library[name]
        if cov_scale != 1.0:
            from pgm.promp import ProMP

            promp = ProMP(promp.basis, promp.mean_w, promp.cov_w * cov_scale, promp.obs_cov)
        promp = _condition(promp, current, end, y_cov, target_var)
        piece = promp.mean(T)
        pieces.append(piece)
        current = piece[-1]
    parts = [pieces[0]] + [p[1:] for p in pieces[1:]]
    lengths = torch.tensor([p.shape[0] - 1 for p in pieces])
    return torch.cat(parts, 0), torch.cumsum(lengths, 0)[:-1].long()


def _end_targets(targets, n: int, D: int) -> list:
    if targets is None:
        return [None] * n
    targets = list(targets)
    if len(targets) != n:
        raise DataError(f"{len(targets)} end targets for a sequence of {n} primitives")
    out = []
    for k, t in enumerate(targets):
        if t is None:
            out.append(None)
            continue
        t = torch.as_tensor(t, dtype=DTYPE).reshape(-1)
        if t.numel() != D or bool(torch.isinf(t).any()):
            raise DataError(f"end target {k} must be {D} finite numbers or NaN (free), got {t.tolist()}")
        out.append(None if bool(torch.isnan(t).all()) else t)
    return out


def _condition(promp, start, end, y_cov, target_var: float):
    """``promp`` conditioned at phase 0 on ``start`` (all DoFs, noise ``y_cov``) and at phase 1 on
    ``end``'s non-NaN entries (either may be ``None``), in one joint solve."""
    if end is None:
        if start is None:
            return promp
        return promp.condition(torch.zeros(1, dtype=DTYPE), start.reshape(1, -1), y_cov=y_cov)
    D = promp.n_dof
    free = torch.isnan(end)
    y_end = torch.where(free, promp.mean_at(torch.ones(1, dtype=DTYPE)).reshape(-1), end)
    c_end = torch.diag(torch.where(free, torch.full((D,), FREE_VARIANCE, dtype=DTYPE),
                                   torch.full((D,), float(target_var), dtype=DTYPE)))
    if start is None:
        return promp.condition(torch.ones(1, dtype=DTYPE), y_end.reshape(1, -1), y_cov=c_end[None])
    c_start = torch.zeros(D, D, dtype=DTYPE) if y_cov is None else torch.as_tensor(y_cov, dtype=DTYPE)
    if c_start.ndim == 0:
        c_start = c_start * torch.eye(D, dtype=DTYPE)
    return promp.condition(torch.tensor([0.0, 1.0], dtype=DTYPE), torch.stack([start, y_end]),
                           y_cov=torch.stack([c_start, c_end]))


def mean_durations(segmentations, names) -> dict:
    """``{name: samples}``: the mean number of samples of each primitive's segments (``+ 1``,
    the shared end sample), from per-demonstration ``[(start, stop, k), ...]`` lists; the
    ``n_samples`` of :func:`continuous_trajectory` for the durations that were demonstrated."""
    total, count = [0] * len(names), [0] * len(names)
    for seg in segmentations:
        for s, e, k in seg:
            total[int(k)] += int(e) - int(s)
            count[int(k)] += 1
    return {n: max(2, round(t / c) + 1) for n, t, c in zip(names, total, count) if c}
