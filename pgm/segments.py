"""Candidate transition points and segment graphs (thesis §3.1, §3.3, eq. 3.8).

Two steps turn a demonstration ``x`` of shape ``(T, D)`` into the structure the segmentation
E-step works on:

1. **Candidate transition points** ``C``: heuristics that each return a sorted long tensor of
   *interior* time indices (``0 < c < T - 1``).  They are meant to over-segment (the thesis
   assumes the true transitions are a subset of ``C``) and can be combined::

       from pgm import segments
       c = segments.combine(segments.curvature(x, threshold=20.0, dt=0.01, smooth=0.02),
                            segments.low_velocity(x, threshold=0.05, dt=0.01),
                            min_gap=0.05, dt=0.01)
       c = segments.find_candidates(x, "velocity-extrema", dt=0.01, min_gap=0.1)

   Times (``smooth``, ``min_gap``) are in seconds and velocities in data units per second, given
   the sampling interval ``dt`` in seconds.  With the default ``dt=1.0`` times are in samples
   and velocities in units per sample.

2. A :class:`SegmentGraph`: the boundaries ``b_0 = 0 < c_1 < ... < c_|C| < b_M = T - 1`` and
   all segments ``s_ij`` between two boundaries ``i < j`` (``|A| = (|C|+1)(|C|+2)/2`` without a
   maximum span), their spans ``c_s = j - i - 1`` (candidates skipped), the prior ``p(c_s)`` of
   eq. 3.8 and the predecessor/successor structure the forward-backward recursion runs on.

Segment convention (THESIS-NOTES): segment ``s_ij`` scores the samples ``[b_i, b_j)`` — the
boundary sample belongs to the segment that *starts* there — except a segment ending at the
last boundary, which also scores the final sample ``T - 1``.  Every segmentation therefore
scores every sample exactly once, so likelihoods of different segmentations compare.  The
phase of sample ``t`` in ``s_ij`` is ``z_t = (t - b_i) / (b_j - b_i)`` (the ProMP of the segment
spans the closed interval ``[b_i, b_j]``, as in ridge projections of the segment).
"""

from __future__ import annotations

import math
from typing import Callable

import torch

from .errors import ConfigError, DataError

__all__ = [
    "curvature",
    "velocity_extrema",
    "low_velocity",
    "zero_velocity_crossings",
    "combine",
    "find_candidates",
    "HEURISTICS",
    "SegmentGraph",
]


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------

def _as_trajectory(x, min_samples: int = 3) -> torch.Tensor:
    """Validate a demonstration and return it as a ``(T, D)`` float64 tensor."""
    x = torch.as_tensor(x)
    if x.dim() == 1:
        x = x[:, None]
    if x.dim() != 2:
        raise DataError(f"a trajectory must have shape (T, D), got {tuple(x.shape)}")
    if not (x.is_floating_point() or x.dtype in (torch.int32, torch.int64)):
        raise DataError(f"a trajectory must hold real numbers, got dtype {x.dtype}")
    x = x.to(torch.float64)
    if x.shape[0] < min_samples:
        raise DataError(f"trajectory too short: {x.shape[0]} samples, need at least {min_samples}")
    if not torch.isfinite(x).all():
        raise DataError("trajectory contains NaN or infinite values")
    return x


def _samples(seconds: float, dt: float, name: str) -> int:
    if dt <= 0 or not math.isfinite(dt):
        raise ConfigError(f"dt must be a positive number of seconds, got {dt}")
    if seconds < 0 or not math.isfinite(seconds):
        raise ConfigError(f"{name} must be a non-negative number of seconds, got {seconds}")
    return int(round(seconds / dt))


def _smooth(x: torch.Tensor, window: float, dt: float) -> torch.Tensor:
    """Gaussian smoothing along time with standard deviation ``window`` seconds (0: none)."""
    sigma = _samples(window, dt, "smooth") if window else 0
    if sigma <= 0:
        return x
    half = min(3 * sigma, x.shape[0] - 1)
    k = torch.arange(-half, half + 1, dtype=torch.float64)
    kernel = torch.exp(-0.5 * (k / sigma) ** 2)
    kernel = kernel / kernel.sum()
    padded = torch.nn.functional.pad(x.T[:, None, :], (half, half), mode="replicate")
    return torch.nn.functional.conv1d(padded, kernel[None, None, :])[:, 0, :].T


def _derivative(x: torch.Tensor, dt: float) -> torch.Tensor:
    """Central finite differences along time (one-sided at the ends), units per second."""
    return torch.gradient(x, spacing=dt, dim=0)[0]



def _velocity(x, dims, smooth: float, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The validated trajectory (restricted to ``dims``) and its velocity after smoothing."""
    x = _as_trajectory(x)
    if dims is not None:
        x = x[:, list(dims)]
    return x, _derivative(_smooth(x, smooth, dt), dt)

def _interior(idx: torch.Tensor, T: int) -> torch.Tensor:
    idx = torch.unique(idx.to(torch.long))
    return idx[(idx > 0) & (idx < T - 1)]


def _thin(idx: torch.Tensor, score: torch.Tensor | None, gap: int) -> torch.Tensor:
    """Keep candidates at least ``gap`` samples apart; higher ``score`` wins (earlier if None)."""
    idx = torch.unique(idx)
    if gap <= 1 or idx.numel() < 2:
        return idx
    order = torch.argsort(score[idx], descending=True, stable=True) if score is not None else \
        torch.arange(idx.numel())
    kept: list[int] = []
    for i in idx[order].tolist():  # candidate lists are short; not a per-sample loop
        if all(abs(i - k) >= gap for k in kept):
            kept.append(i)
    return torch.tensor(sorted(kept), dtype=torch.long)


def _run_bounds(mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Start and (exclusive) stop indices of the runs of True in a 1-D bool tensor."""
    m = torch.cat([torch.zeros(1, dtype=torch.int8), mask.to(torch.int8), torch.zeros(1, dtype=torch.int8)])
    d = m[1:] - m[:-1]
    return torch.nonzero(d == 1).flatten(), torch.nonzero(d == -1).flatten()


def _local_extrema(y: torch.Tensor, kind: str) -> torch.Tensor:
    """Indices of local maxima / minima of a 1-D signal; a flat extremum counts once, at its first sample."""
    keep = torch.cat([torch.ones(1, dtype=torch.bool), y[1:] != y[:-1]])
    first = torch.nonzero(keep).flatten()          # first sample of each run of equal values
    u = y[first]
    if u.numel() < 3:
        return torch.zeros(0, dtype=torch.long)
    left, mid, right = u[:-2], u[1:-1], u[2:]
    out = []
    if kind in ("max", "both"):
        out.append(first[1:-1][(mid > left) & (mid > right)])
    if kind in ("min", "both"):
        out.append(first[1:-1][(mid < left) & (mid < right)])
    return torch.sort(torch.cat(out)).values


# --------------------------------------------------------------------------------------------
# heuristics
# --------------------------------------------------------------------------------------------

def curvature(x, threshold: float, *, dt: float = 1.0, smooth: float = 0.0, min_gap: float = 0.0,
              dims=None) -> torch.Tensor:
    """Candidates where the path curvature exceeds ``threshold`` (the letters heuristic, §3.4.1).

    The curvature of the (smoothed) path in the selected dimensions is
    ``kappa = sqrt(|v|^2 |a|^2 - (v.a)^2) / |v|^3`` (1 / data units: the inverse radius of the
    osculating circle; it does not depend on the speed, so ``dt`` only sets the units of
    ``smooth`` and ``min_gap``).  Each run of samples with ``kappa > threshold`` yields one
    candidate at its curvature maximum; a stop (``|v| = 0``) has infinite curvature.

    Args:
        x: ``(T, D)`` demonstration.
        threshold: curvature threshold in 1 / data units (e.g. 20 for corners sharper than a
            5 cm radius when the data are in metres).
        dt: sampling interval in seconds.
        smooth: standard deviation in seconds of a Gaussian smoothing of ``x`` before
            differentiating (0: none).
        min_gap: candidates closer than this many seconds are thinned, the sharper one kept.
        dims: optional column indices to use (default all).

    Returns:
        Sorted long tensor of interior candidate indices.
    """
    x, v = _velocity(x, dims, smooth, dt)
    a = _derivative(v, dt)
    vv = (v * v).sum(-1)
    aa = (a * a).sum(-1)
    va = (v * a).sum(-1)
    num = torch.sqrt(torch.clamp(vv * aa - va * va, min=0.0))
    tiny = torch.finfo(torch.float64).tiny
    kappa = torch.where(vv > tiny, num / torch.clamp(vv, min=tiny) ** 1.5,
                        torch.full_like(vv, math.inf))
    starts, stops = _run_bounds(kappa > threshold)
    T = x.shape[0]
    if starts.numel() == 0:
        return torch.zeros(0, dtype=torch.long)
    # argmax of kappa within each run, vectorised with a segment-wise max
    run = torch.full((T,), -1, dtype=torch.long)
    lengths = stops - starts
    run_ids = torch.repeat_interleave(torch.arange(starts.numel()), lengths)
    pos = torch.cat([torch.arange(s, e) for s, e in zip(starts.tolist(), stops.tolist())]) \
        if starts.numel() else torch.zeros(0, dtype=torch.long)
    run[pos] = run_ids
    score = torch.where(torch.isinf(kappa), torch.full_like(kappa, torch.finfo(torch.float64).max), kappa)
    best = torch.full((starts.numel(),), -math.inf, dtype=torch.float64).scatter_reduce(
        0, run_ids, score[pos], "amax", include_self=True)
    is_best = score[pos] == best[run_ids]
    # first maximiser of each run
    first = torch.full((starts.numel(),), T, dtype=torch.long).scatter_reduce(
        0, run_ids[is_best], pos[is_best], "amin", include_self=True)
    idx = _interior(first, T)
    return _thin(idx, score, _samples(min_gap, dt, "min_gap"))


def velocity_extrema(x, *, dt: float = 1.0, smooth: float = 0.0, min_gap: float = 0.0,
                     kind: str = "both", min_speed: float = 0.0, dims=None) -> torch.Tensor:
    """Candidates at the local extrema of the speed profile (the chair heuristic, §3.4.2).

    The speed is the Euclidean norm of the velocity over the selected dimensions (units/s).

    Args:
        x: ``(T, D)`` demonstration.
        dt: sampling interval in seconds.
        smooth: Gaussian smoothing (std, seconds) of ``x`` before differentiating.
        min_gap: minimum distance between candidates in seconds (the more extreme kept).
        kind: ``"max"``, ``"min"`` or ``"both"`` extrema.
        min_speed: ignore maxima whose speed is below this (units/s) — removes ripples of a
            resting signal.
        dims: optional column indices (default all).

    Returns:
        Sorted long tensor of interior candidate indices.
    """
    if kind not in ("max", "min", "both"):
        raise ConfigError(f"kind must be 'max', 'min' or 'both', got {kind!r}")
    x, v = _velocity(x, dims, smooth, dt)
    speed = v.norm(dim=-1)
    T = x.shape[0]
    parts = []
    if kind in ("max", "both"):
        mx = _local_extrema(speed, "max")
        parts.append(mx[speed[mx] >= min_speed])
    if kind in ("min", "both"):
        parts.append(_local_extrema(speed, "min"))
    idx = _interior(torch.cat(parts), T)
    # prominence proxy for thinning: distance from the median speed
    score = (speed - speed.median()).abs()
    return _thin(idx, score, _samples(min_gap, dt, "min_gap"))


def low_velocity(x, threshold: float, *, dt: float = 1.0, smooth: float = 0.0, min_gap: float = 0.0,
                 mode: str = "edges", min_duration: float = 0.0, dims=None) -> torch.Tensor:
    """Candidates where *all* degrees of freedom move slower than ``threshold`` (table tennis, §3.4.3).

    A run of samples with ``|v_d| < threshold`` for every selected DoF ``d`` is a rest.  With
    ``mode="edges"`` (default) a rest gives two candidates, where it begins and where it ends, so
    the rest itself can become a (waiting) segment; ``"center"`` gives one candidate in its
    middle; ``"both"`` gives all three.

    Args:
        x: ``(T, D)`` demonstration.
        threshold: speed threshold in data units per second (per DoF).
        dt: sampling interval in seconds.
        smooth: Gaussian smoothing (std, seconds) before differentiating.
        min_gap: minimum distance between candidates in seconds (the earlier kept).
        mode: ``"edges"``, ``"center"`` or ``"both"``.
        min_duration: rests shorter than this (seconds) are ignored.
        dims: optional column indices (default all).

    Returns:
        Sorted long tensor of interior candidate indices.
    """
    if mode not in ("edges", "center", "both"):
        raise ConfigError(f"mode must be 'edges', 'center' or 'both', got {mode!r}")
    x, v = _velocity(x, dims, smooth, dt)
    rest = (v.abs() < threshold).all(dim=-1)
    starts, stops = _run_bounds(rest)
    keep = (stops - starts) >= max(1, _samples(min_duration, dt, "min_duration"))
    starts, stops = starts[keep], stops[keep]
    parts = []
    if mode in ("edges", "both"):
        parts += [starts, stops - 1]
    if mode in ("center", "both"):
        parts.append((starts + stops - 1) // 2)
    idx = _interior(torch.cat(parts) if parts else torch.zeros(0, dtype=torch.long), x.shape[0])
    return _thin(idx, None, _samples(min_gap, dt, "min_gap"))


def zero_velocity_crossings(x, *, dt: float = 1.0, smooth: float = 0.0, min_gap: float = 0.0,
                            deadband: float = 0.0, dims=None) -> torch.Tensor:
    """Candidates where the velocity of any degree of freedom changes sign (ZCV, §3.2).

    A crossing of DoF ``d`` between samples ``t-1`` and ``t`` is reported at ``t``.  Velocities
    with ``|v_d| <= deadband`` (units/s) count as zero and are skipped, so noise around a rest
    does not produce a crossing per sample.

    Args:
        x: ``(T, D)`` demonstration.
        dt: sampling interval in seconds.
        smooth: Gaussian smoothing (std, seconds) before differentiating.
        min_gap: minimum distance between candidates in seconds (the earlier kept).
        deadband: velocities at most this large (units/s) are treated as zero.
        dims: optional column indices (default all).

    Returns:
        Sorted long tensor of interior candidate indices.
    """
    x, v = _velocity(x, dims, smooth, dt)
    s = torch.sign(v) * (v.abs() > deadband)
    T, D = s.shape
    # carry the last non-zero sign forward per DoF, then report where it flips
    pos = torch.arange(T)[:, None].expand(T, D)
    last = torch.cummax(torch.where(s != 0, pos, torch.full_like(pos, -1)), 0).values
    filled = torch.where(last >= 0, torch.gather(s, 0, last.clamp(min=0)), torch.zeros_like(s))
    flip = (filled[1:] * filled[:-1] < 0).any(dim=-1)
    idx = _interior(torch.nonzero(flip).flatten() + 1, T)
    return _thin(idx, None, _samples(min_gap, dt, "min_gap"))


def combine(*candidate_sets, min_gap: float = 0.0, dt: float = 1.0, n_samples: int | None = None) -> torch.Tensor:
    """Union of candidate sets; candidates closer than ``min_gap`` seconds are merged.

    A cluster of candidates whose consecutive gaps are below ``min_gap`` is replaced by its
    earliest member (so the result is still a subset of the inputs).  With ``n_samples`` the
    result is also restricted to interior indices ``0 < c < n_samples - 1``.

    Returns:
        Sorted long tensor of unique candidate indices.
    """
    parts = [torch.as_tensor(c, dtype=torch.long).flatten() for c in candidate_sets]
    idx = torch.unique(torch.cat(parts)) if parts else torch.zeros(0, dtype=torch.long)
    if n_samples is not None:
        idx = _interior(idx, n_samples)
    gap = _samples(min_gap, dt, "min_gap")
    if gap > 1 and idx.numel() > 1:
        new_cluster = torch.cat([torch.ones(1, dtype=torch.bool), (idx[1:] - idx[:-1]) >= gap])
        idx = idx[new_cluster]
    return idx


HEURISTICS: dict[str, Callable[..., torch.Tensor]] = {
    "curvature": curvature,
    "velocity-extrema": velocity_extrema,
    "low-velocity": low_velocity,
    "zero-velocity-crossings": zero_velocity_crossings,
}
_ALIASES = {"zvc": "zero-velocity-crossings", "velocity": "velocity-extrema"}


def find_candidates(x, heuristic: str, **params) -> torch.Tensor:
    """Run the heuristic named ``heuristic`` on ``x`` with keyword ``params``.

    Names: ``curvature``, ``velocity-extrema``, ``low-velocity``, ``zero-velocity-crossings``
    (underscores are accepted for hyphens; ``zvc`` is an alias).  Unknown names and unknown
    parameters raise :class:`~pgm.errors.ConfigError`.
    """
    key = str(heuristic).strip().lower().replace("_", "-")
    key = _ALIASES.get(key, key)
    try:
        fn = HEURISTICS[key]
    except KeyError:
        raise ConfigError(f"unknown candidate heuristic {heuristic!r} (known: {', '.join(sorted(HEURISTICS))})") from None
    import inspect

    accepted = set(inspect.signature(fn).parameters) - {"x"}
    unknown = set(params) - accepted
    if unknown:
        raise ConfigError(f"heuristic {key!r} does not take {', '.join(sorted(unknown))} "
                          f"(it takes: {', '.join(sorted(accepted))})")
    try:
        return fn(x, **params)
    except TypeError as exc:  # e.g. a missing threshold
        raise ConfigError(f"heuristic {key!r}: {exc}") from None


# --------------------------------------------------------------------------------------------
# segment graph
# --------------------------------------------------------------------------------------------

class SegmentGraph:
    """All segments between the candidate transition points of one demonstration (§3.1, §3.3.1).

    Boundaries are ``b = [0, c_1, ..., c_|C|, T - 1]`` (``M + 1 = |C| + 2`` of them).  Segment
    ``s_ij`` (``0 <= i < j <= M``) scores samples ``[b_i, b_j)``; if ``j = M`` it also scores the
    final sample.  Segments are ordered by end boundary, then start boundary, so the segments
    ending at boundary ``j`` are the contiguous slice ``end_ptr[j]:end_ptr[j+1]`` and start at
    the consecutive boundaries ``pred_lo[j], ..., j - 1``.

    Args:
        n_samples: ``T``, the number of samples of the demonstration (``T >= 2``).
        candidates: sorted, unique interior time indices ``0 < c < T - 1`` (list or tensor).
        max_span: optional maximum segment duration in samples (``b_j - b_i <= max_span``).
        max_skip: optional maximum number of candidates a segment may skip (``c_s <= max_skip``;
            ``0`` leaves only the over-segmentation).
        transition_prob: ``p_c`` of eq. 3.8, the prior probability that a candidate is a true
            transition (``0 < p_c < 1``; below 0.5 favours longer segments).

    A maximum span never removes the segments between *adjacent* boundaries, so the
    over-segmentation stays feasible.  With either limit the E-step costs ``O(|C|)`` instead of
    ``O(|C|^2)``.

    Prior (eq. 3.8): ``p(c_s) = (1 - p_c)^{c_s} p_c`` per segment.  The thesis puts a further
    ``p_c`` in front of the product; pgm instead uses the constant that makes the prior the
    normalised Bernoulli prior over candidates, ``p(S) = p_c^{-1} prod_s p(c_s)
    = p_c^{|S|-1} (1 - p_c)^{|C| - |S| + 1}``, which sums to one over all ``2^|C|``
    segmentations, so ``log Z`` is a proper log-likelihood ``log p(x | library)``.  The constant
    is :attr:`log_prior_constant` (``-log p_c``).  With a maximum span the excluded
    segmentations' prior mass is simply missing (the prior is not renormalised).

    Attributes (all long tensors of shape ``(|A|,)`` unless noted):
        n_samples, candidates (``(|C|,)``), boundaries (``(M+1,)``), n_boundaries (``M + 1``),
        start_boundary / end_boundary (``i`` / ``j``), starts / ends (``b_i`` / ``b_j``: time
        indices; ``ends`` is the inclusive end used for phases and projections), stops
        (exclusive stop of the scored samples: ``b_j``, or ``T`` for segments ending at the last
        boundary — ``x[starts[s]:stops[s]]`` is what segment ``s`` scores), lengths
        (``stops - starts``), spans (``c_s``), log_prior (float64, ``log p(c_s)``),
        end_ptr (``(M+2,)``), pred_lo (``(M+1,)``), start_order / start_ptr (segments grouped
        by start boundary: ``start_order[start_ptr[i]:start_ptr[i+1]]`` start at ``i``, with
        increasing end), succ_hi (``(M+1,)``: the last end boundary reachable from ``i``).
    """

    __slots__ = ("n_samples", "candidates", "boundaries", "n_boundaries", "max_span", "max_skip",
                 "transition_prob", "start_boundary", "end_boundary", "starts", "ends", "stops",
                 "lengths", "spans", "log_prior", "log_prior_constant", "end_ptr", "pred_lo",
                 "start_order", "start_ptr", "succ_hi", "_cache", "_frozen")

    def __init__(self, n_samples: int, candidates=(), max_span: int | None = None,
                 max_skip: int | None = None, transition_prob: float = 0.5):
        if isinstance(n_samples, bool) or not isinstance(n_samples, (int, torch.Tensor)) and int(n_samples) != n_samples:
            raise DataError(f"n_samples must be an integer number of samples, got {n_samples!r}")  # 2.5 was read as 2
        T = int(n_samples)
        if T < 2:
            raise DataError(f"trajectory too short for segmentation: {T} samples, need at least 2")
        c = torch.as_tensor(candidates if candidates is not None else [])
        if c.numel() and (c.is_floating_point() and not torch.equal(c, c.round())):
            raise DataError("candidates must be integer time indices")
        c = c.to(torch.long).flatten()
        if c.numel():
            if (c[1:] <= c[:-1]).any():
                raise DataError("candidates must be sorted and unique")
            if c[0] <= 0 or c[-1] >= T - 1:
                raise DataError(f"candidates must be interior time indices 0 < c < {T - 1}; "
                                f"got range [{int(c[0])}, {int(c[-1])}] for T={T}")
        if not (0.0 < float(transition_prob) < 1.0):
            raise ConfigError(f"transition_prob must be in (0, 1), got {transition_prob}")
        if max_span is not None and int(max_span) < 1:
            raise ConfigError(f"max_span must be a positive number of samples, got {max_span}")
        if max_skip is not None and int(max_skip) < 0:
            raise ConfigError(f"max_skip must be a non-negative number of candidates, got {max_skip}")
        b = torch.cat([torch.zeros(1, dtype=torch.long), c, torch.full((1,), T - 1, dtype=torch.long)])
        M = b.numel() - 1
        j = torch.arange(M + 1)
        # first allowed start boundary for each end boundary (contiguous range lo_j .. j-1)
        lo = torch.zeros(M + 1, dtype=torch.long)
        if max_span is not None:
            lo = torch.searchsorted(b, b - int(max_span), side="left")
        if max_skip is not None:
            lo = torch.maximum(lo, j - 1 - int(max_skip))
        lo = torch.minimum(lo.clamp(min=0), (j - 1).clamp(min=0))
        lo[0] = 0
        counts = (j - lo).clamp(min=0)
        counts[0] = 0
        end_ptr = torch.cat([torch.zeros(1, dtype=torch.long), torch.cumsum(counts, 0)])
        A = int(end_ptr[-1])
        end_b = torch.repeat_interleave(j, counts)
        start_b = lo[end_b] + (torch.arange(A) - end_ptr[end_b])
        # segments grouped by start boundary (stable sort keeps increasing end)
        start_order = torch.argsort(start_b, stable=True)
        start_counts = torch.bincount(start_b, minlength=M + 1)
        start_ptr = torch.cat([torch.zeros(1, dtype=torch.long), torch.cumsum(start_counts, 0)])
        succ_hi = torch.full((M + 1,), -1, dtype=torch.long).scatter_reduce(
            0, start_b, end_b, "amax", include_self=True)
        starts, ends = b[start_b], b[end_b]
        stops = torch.where(end_b == M, ends + 1, ends)
        spans = end_b - start_b - 1
        pc = float(transition_prob)
        log_prior = spans.to(torch.float64) * math.log1p(-pc) + math.log(pc)

        self.n_samples = T
        self.candidates = c
        self.boundaries = b
        self.n_boundaries = M + 1
        self.max_span = None if max_span is None else int(max_span)
        self.max_skip = None if max_skip is None else int(max_skip)
        self.transition_prob = pc
        self.start_boundary = start_b
        self.end_boundary = end_b
        self.starts = starts
        self.ends = ends
        self.stops = stops
        self.lengths = stops - starts
        self.spans = spans
        self.log_prior = log_prior
        self.log_prior_constant = -math.log(pc)
        self.end_ptr = end_ptr
        self.pred_lo = lo
        self.start_order = start_order
        self.start_ptr = start_ptr
        self.succ_hi = succ_hi
        self._cache = {}  # memo for derived index plans (models.segmentation); not part of the value
        self._frozen = True

    def __setattr__(self, name, value):
        if getattr(self, "_frozen", False):
            raise AttributeError(f"SegmentGraph is immutable (cannot set {name!r})")
        object.__setattr__(self, name, value)

    # ---- sizes -------------------------------------------------------------------------------
    @property
    def n_segments(self) -> int:
        """``|A|``, the number of segments (``(|C|+1)(|C|+2)/2`` without a maximum span)."""
        return int(self.starts.numel())

    @property
    def n_candidates(self) -> int:
        """``|C|``, the number of interior candidate transition points."""
        return int(self.candidates.numel())

    def __len__(self) -> int:
        return self.n_segments

    def __repr__(self) -> str:
        extra = "".join(f", {k}={getattr(self, k)}" for k in ("max_span", "max_skip") if getattr(self, k) is not None)
        return (f"SegmentGraph(n_samples={self.n_samples}, n_candidates={self.n_candidates}, "
                f"n_segments={self.n_segments}{extra}, transition_prob={self.transition_prob})")

    # ---- structure ---------------------------------------------------------------------------
    def segment_index(self, i: int, j: int) -> int:
        """Index of segment ``s_ij`` (boundary indices); ``KeyError`` if it is not in the graph."""
        i, j = int(i), int(j)
        if not (0 <= i < j < self.n_boundaries) or i < int(self.pred_lo[j]):
            raise KeyError(f"no segment between boundaries {i} and {j}")
        return int(self.end_ptr[j]) + i - int(self.pred_lo[j])

    def predecessors(self, s: int) -> torch.Tensor:
        """Indices of the segments ending where segment ``s`` starts (``A_s^pred``)."""
        i = int(self.start_boundary[s])
        return torch.arange(int(self.end_ptr[i]), int(self.end_ptr[i + 1]))

    def successors(self, s: int) -> torch.Tensor:
        """Indices of the segments starting where segment ``s`` ends (``A_s^succ``)."""
        j = int(self.end_boundary[s])
        return self.start_order[int(self.start_ptr[j]):int(self.start_ptr[j + 1])]

    @property
    def first_segments(self) -> torch.Tensor:
        """``A^start``: indices of the segments that start at the beginning of the trajectory."""
        return self.start_order[int(self.start_ptr[0]):int(self.start_ptr[1])]

    @property
    def last_segments(self) -> torch.Tensor:
        """``A^end``: indices of the segments that end at the end of the trajectory."""
        M = self.n_boundaries - 1
        return torch.arange(int(self.end_ptr[M]), int(self.end_ptr[M + 1]))

    def segmentation_from_active(self, active) -> torch.Tensor:
        """Segment indices of the segmentation whose true transitions are ``active``.

        ``active`` is a bool vector over the candidates (``(|C|,)``) or an iterable of candidate
        time indices.  Raises :class:`DataError` if a segment it needs is not in the graph.
        """
        active = torch.as_tensor(active)
        if active.dtype == torch.bool:
            if active.shape != (self.n_candidates,):
                raise DataError(f"active mask must have shape ({self.n_candidates},), got {tuple(active.shape)}")
            inner = torch.nonzero(active).flatten() + 1
        else:
            pos = torch.searchsorted(self.candidates, active.to(torch.long).flatten())
            if pos.numel() and ((pos >= self.n_candidates).any()
                                or not torch.equal(self.candidates[pos.clamp(max=self.n_candidates - 1)],
                                                   active.to(torch.long).flatten())):
                raise DataError("active transitions must be candidates of this graph")
            inner = torch.unique(pos) + 1
        bnd = torch.cat([torch.zeros(1, dtype=torch.long), inner,
                         torch.full((1,), self.n_boundaries - 1, dtype=torch.long)])
        i, j = bnd[:-1], bnd[1:]
        if (i < self.pred_lo[j]).any():
            raise DataError("this segmentation uses a segment longer than the graph's maximum span")
        return self.end_ptr[j] + i - self.pred_lo[j]

    def active_from_segments(self, segments) -> torch.Tensor:
        """Bool ``(|C|,)`` mask of the candidates at which the given segments (indices) start."""
        seg = torch.as_tensor(segments, dtype=torch.long)
        mask = torch.zeros(self.n_boundaries, dtype=torch.bool)
        mask[self.start_boundary[seg]] = True
        return mask[1:-1]

    def log_prior_of(self, segments) -> torch.Tensor:
        """``log p(S)`` of a segmentation given by segment indices (normalised prior, see class doc)."""
        seg = torch.as_tensor(segments, dtype=torch.long)
        return self.log_prior[seg].sum() + self.log_prior_constant
