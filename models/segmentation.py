"""The segmented-trajectory distribution: exact inference over all segmentations (thesis §3.3.1).

A demonstration ``x`` (``(T, D)``) with a :class:`pgm.segments.SegmentGraph` and a primitive
library (``pgm.promp.Library``: ProMPs ``theta_k`` with mixing weights ``lambda_k``) has the
likelihood (eq. 3.5, with 3.3, 3.4, 3.8)::

    p(x | library) = sum_S p(S) prod_{s in S} sum_k lambda_k p(s | theta_k)
                   = p_c^{-1} sum_S prod_{s in S} f(s),      f(s) = p(c_s) sum_k lambda_k p(s | theta_k)

where ``p(s | theta_k)`` treats time steps as independent given the primitive (eq. 3.1-3.2):
``prod_t N(x_t | Phi_t mu_k, Phi_t Sigma_k Phi_t^T + Sigma_obs)`` with the segment phase
``z_t = (t - b_i) / (b_j - b_i)``.  The sum over the ``2^|C|`` segmentations is a forward
recursion over the boundaries of the graph (eq. 3.18-3.21) in log space; the backward
recursion gives the segment marginals ``alpha_s`` (eq. 3.15), which also equal the gradient of
``log Z`` with respect to the per-segment log-factors.  The max semiring gives the MAP
segmentation and forward-filter backward-sample draws exact posterior samples.

:class:`SegmentedTrajectory` wraps this as a Pyro ``TorchDistribution`` whose ``log_prob`` is
``log p(x | library)``, differentiable in the library's tensors, so it can be used as
``pyro.sample("demo_0", SegmentedTrajectory(graph, library), obs=x)`` (as Pyro's
``DiscreteHMM`` hides its forward algorithm).

The dynamic-program functions (:func:`log_partition`, :func:`backward_messages`,
:func:`segment_marginals`, :func:`map_segmentation`, :func:`sample_segmentations`) work on any
per-segment log-factor vector ``(|A|,)``; :func:`segment_log_factors` builds it from an
``(|A|, K)`` table of segment log-likelihoods, which :func:`segment_log_likelihood` computes
for a library.

Translation invariance (``translation_invariant``): ``"offset"`` (or ``True``) gives each
segment an unknown constant offset ``o ~ N(0, diag(offset_scale^2))`` added to every sample,
integrated out analytically in the broad-prior limit (a rank-D update per segment, see
:func:`segment_log_likelihood`); it is exactly invariant to shifting a segment and, unlike
subtracting a segment's first sample (``"first-sample"``, kept only for comparison — it
rewards extra cuts, THESIS-NOTES), it has no bias towards over-segmentation.  ``"velocity"``
compares the segments' sample differences instead.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from pyro.distributions import TorchDistribution, constraints

from pgm.errors import ConfigError, DataError
from pgm.segments import SegmentGraph

__all__ = [
    "SegmentedTrajectory",
    "SegmentationPosterior",
    "segment_log_likelihood",
    "segment_log_factors",
    "log_partition",
    "backward_messages",
    "segment_marginals",
    "map_segmentation",
    "sample_segmentations",
]

DTYPE = torch.float64
_LOG_2PI = math.log(2.0 * math.pi)
_TRANSLATION_MODES = {False: None, None: None, "none": None, True: "offset", "offset": "offset",
                      "first-sample": "first-sample", "velocity": "velocity"}


# --------------------------------------------------------------------------------------------
# the dynamic programs over a segment graph (generic per-segment log-factors)
# --------------------------------------------------------------------------------------------

def _check_factors(graph: SegmentGraph, log_factors: torch.Tensor) -> torch.Tensor:
    log_factors = torch.as_tensor(log_factors)
    if log_factors.shape != (graph.n_segments,):
        raise DataError(f"log_factors must have shape ({graph.n_segments},), got {tuple(log_factors.shape)}")
    return log_factors


def _np_logsumexp(v: np.ndarray) -> float:
    """``log sum exp(v)`` of a short float array (``-inf`` when empty or all ``-inf``)."""
    if v.size == 0:
        return -math.inf
    m = v.max()
    if not math.isfinite(m):
        return float(m)
    return float(m + math.log(np.exp(v - m).sum()))


def _np_max(v: np.ndarray) -> float:
    return float(v.max()) if v.size else -math.inf


# The recursions below run over the boundaries, vectorised over each boundary's predecessors
# (or successors).  Without autograd they run on NumPy views of the same float64 buffers, whose
# per-call overhead is several times smaller than torch's for these short slices; with autograd
# they build the messages out of place with torch.


def log_partition(graph: SegmentGraph, log_factors: torch.Tensor, semiring: str = "log") -> torch.Tensor:
    """Forward messages over the boundaries (eq. 3.20-3.21), log space.

    ``beta[j] = log sum_{S in D_{->j}} prod_{s in S} f(s)`` over all segmentations of the part
    before boundary ``j`` (``beta[0] = 0``), computed as ``beta[j] = logsumexp_i (beta[i] +
    log f(s_ij))`` vectorised over the predecessors ``i``; ``beta[M]`` is ``log Z``
    (eq. 3.14, without the prior constant).  ``semiring="max"`` gives Viterbi scores instead.
    Differentiable in ``log_factors``.

    Returns:
        ``beta`` of shape ``(M + 1,)``.
    """
    logf = _check_factors(graph, log_factors)
    if semiring not in ("log", "max"):
        raise ConfigError(f"semiring must be 'log' or 'max', got {semiring!r}")
    ptr = graph.end_ptr.tolist()
    lo = graph.pred_lo.tolist()
    if not (logf.requires_grad and torch.is_grad_enabled()):
        reduce = _np_logsumexp if semiring == "log" else _np_max
        lf = logf.detach().numpy()
        beta = np.zeros(graph.n_boundaries, dtype=lf.dtype)        # filled in place
        for j in range(1, graph.n_boundaries):
            beta[j] = reduce(beta[lo[j]:j] + lf[ptr[j]:ptr[j + 1]])
        return torch.from_numpy(beta)
    reduce = (lambda v: torch.logsumexp(v, 0)) if semiring == "log" else (lambda v: v.max())
    beta = torch.zeros(1, dtype=logf.dtype)  # autograd-friendly: grow out of place
    for j in range(1, graph.n_boundaries):
        new = reduce(beta[lo[j]:j] + logf[ptr[j]:ptr[j + 1]])
        beta = torch.cat([beta, new.reshape(1)])
    return beta


def backward_messages(graph: SegmentGraph, log_factors: torch.Tensor) -> torch.Tensor:
    """Backward messages (eq. 3.18-3.19): ``gamma[i] = log sum_{S in D_{i->}} prod f(s)``.

    ``gamma[M] = 0`` and ``gamma[0] = log Z``.  Vectorised over the successors of each boundary.

    Returns:
        ``gamma`` of shape ``(M + 1,)``.
    """
    logf = _check_factors(graph, log_factors)
    by_start = logf[graph.start_order]
    sptr = graph.start_ptr.tolist()
    hi = graph.succ_hi.tolist()
    M = graph.n_boundaries - 1
    if not (logf.requires_grad and torch.is_grad_enabled()):
        bs = by_start.detach().numpy()
        gamma = np.zeros(M + 1, dtype=bs.dtype)        # filled in place
        for i in range(M - 1, -1, -1):
            gamma[i] = _np_logsumexp(bs[sptr[i]:sptr[i + 1]] + gamma[i + 1:hi[i] + 1])
        return torch.from_numpy(gamma)
    gamma = torch.zeros(1, dtype=logf.dtype)  # gamma[k] holds boundary i + k after prepending
    for i in range(M - 1, -1, -1):
        # successors of boundary i end at i+1 .. hi[i], i.e. gamma positions 0 .. hi[i]-i-1
        scores = by_start[sptr[i]:sptr[i + 1]] + gamma[:hi[i] - i]
        gamma = torch.cat([torch.logsumexp(scores, 0).reshape(1), gamma])
    return gamma


def segment_marginals(graph: SegmentGraph, log_factors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Posterior probability ``alpha_s`` that each segment is part of the segmentation (eq. 3.15).

    ``alpha_s = exp(beta[i] + log f(s) + gamma[j] - log Z)``.

    Returns:
        ``(alpha (|A|,), log Z)``.
    """
    logf = _check_factors(graph, log_factors)
    beta = log_partition(graph, logf)
    gamma = backward_messages(graph, logf)
    log_z = beta[-1]
    alpha = torch.exp(beta[graph.start_boundary] + logf + gamma[graph.end_boundary] - log_z)
    return alpha, log_z


def map_segmentation(graph: SegmentGraph, log_factors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Most probable segmentation (max-product forward pass with back pointers).

    Returns:
        ``(segments, score)``: the segment indices of the MAP segmentation in time order (long)
        and its ``sum log f(s)``.
    """
    logf = _check_factors(graph, log_factors).detach()
    ptr = graph.end_ptr.tolist()
    lo = graph.pred_lo.tolist()
    M = graph.n_boundaries - 1
    lf = logf.numpy()
    beta = np.zeros(M + 1, dtype=lf.dtype)
    back = [0] * (M + 1)
    for j in range(1, M + 1):
        scores = beta[lo[j]:j] + lf[ptr[j]:ptr[j + 1]]
        best = int(np.argmax(scores))
        beta[j] = scores[best]
        back[j] = best
    segs = []
    j = M
    while j > 0:
        s = ptr[j] + back[j]
        segs.append(s)
        j = lo[j] + back[j]
    return torch.tensor(segs[::-1], dtype=torch.long), torch.from_numpy(beta)[M]


def sample_segmentations(graph: SegmentGraph, log_factors: torch.Tensor, n: int,
                         generator: torch.Generator | None = None) -> torch.Tensor:
    """Exact posterior samples of segmentations by forward-filter backward-sample.

    From the last boundary backwards, the predecessor ``i`` of boundary ``j`` is drawn with
    probability ``exp(beta[i] + log f(s_ij) - beta[j])``; all ``n`` samples move together.

    Returns:
        Bool tensor ``(n, |C|)``: which candidates are transitions in each sample.
    """
    logf = _check_factors(graph, log_factors).detach()
    beta = log_partition(graph, logf).detach()
    M = graph.n_boundaries - 1
    ib, jb = graph.start_boundary, graph.end_boundary
    col = ib - graph.pred_lo[jb]
    width = int(col.max()) + 1 if col.numel() else 1
    table = torch.full((M + 1, width), -math.inf, dtype=logf.dtype)
    table[jb, col] = beta[ib] + logf
    table[0, 0] = 0.0  # finished samples stay at boundary 0
    cur = torch.full((n,), M, dtype=torch.long)
    active = torch.zeros(n, M + 1, dtype=torch.bool)
    rows = torch.arange(n)
    while bool((cur > 0).any()):
        logits = table[cur]
        u = torch.rand(logits.shape, dtype=logits.dtype, generator=generator).clamp_(min=1e-300)
        r = torch.argmax(logits - torch.log(-torch.log(u)), dim=1)  # Gumbel-max
        prev = torch.where(cur > 0, graph.pred_lo[cur] + r, cur)
        active[rows, prev] = True
        cur = prev
    return active[:, 1:M]


# --------------------------------------------------------------------------------------------
# segment likelihoods for a ProMP library, all segments at once
# --------------------------------------------------------------------------------------------

def _cholesky_entries(c: dict, D: int):
    """Cholesky of a batch of small matrices given by their lower entries ``c[(i, j)]``
    (``j <= i``, tensors of one batch shape), vectorised over the batch with loops over the
    D(D+1)/2 entries.  Returns ``(L, ok)``: the entries ``L[(i, j)]`` of the factor and a mask
    that is False where a matrix is not positive definite (its entries are then meaningless)."""
    L: dict = {}
    ok = None
    for j in range(D):
        d = c[(j, j)]
        for k in range(j):
            d = d - L[(j, k)] ** 2
        ok = (d > 0) if ok is None else ok & (d > 0)
        L[(j, j)] = torch.sqrt(torch.clamp(d, min=torch.finfo(d.dtype).tiny))
        for i in range(j + 1, D):
            v = c[(i, j)]
            for k in range(j):
                v = v - L[(i, k)] * L[(j, k)]
            L[(i, j)] = v / L[(j, j)]
    return L, ok


def _small_cholesky(cov: torch.Tensor):
    """Cholesky of a batch of small ``(..., D, D)`` matrices (:func:`_cholesky_entries`);
    returns ``(L, ok)`` with ``ok`` False where not positive definite."""
    D = cov.shape[-1]
    entries, ok = _cholesky_entries({(i, j): cov[..., i, j] for i in range(D) for j in range(i + 1)}, D)
    zero = torch.zeros(cov.shape[:-2], dtype=cov.dtype)
    L = torch.stack([torch.stack([entries[(i, j)] if j <= i else zero for j in range(D)], -1)
                     for i in range(D)], -2)
    return L, ok


def _chol(cov: torch.Tensor) -> torch.Tensor:
    """Cholesky factor with jitter added only where a matrix is not numerically PD."""
    if cov.shape[-1] <= 4:
        L, ok = _small_cholesky(cov)
        if bool(ok.all()):
            return L
    L, info = torch.linalg.cholesky_ex(cov)
    if bool((info > 0).any()):
        eye = torch.eye(cov.shape[-1], dtype=cov.dtype)
        scale = cov.diagonal(dim1=-2, dim2=-1).abs().mean(-1).clamp(min=1e-12)[..., None, None]
        jitter = 1e-10
        while bool((info > 0).any()):
            if jitter > 1e-2:
                raise DataError("a per-step covariance of the library is not positive definite")
            L, info = torch.linalg.cholesky_ex(cov + (jitter * scale).detach() * eye)
            jitter *= 10
    return L


def _library_parts(library):
    promps = tuple(library.promps) if hasattr(library, "promps") else tuple(library)
    if not promps:
        raise DataError("the library is empty")
    weights = getattr(library, "weights", None)
    if weights is None:
        weights = torch.full((len(promps),), 1.0 / len(promps), dtype=DTYPE)
    weights = torch.as_tensor(weights, dtype=DTYPE)
    return promps, weights


def _translation_mode(translation_invariant) -> str | None:
    key = translation_invariant.lower() if isinstance(translation_invariant, str) else translation_invariant
    try:
        return _TRANSLATION_MODES[key]
    except (KeyError, TypeError):
        raise ConfigError(f"translation_invariant must be False, True, 'offset', 'velocity' or 'first-sample', "
                          f"got {translation_invariant!r}") from None


def _check_x(x, graph: SegmentGraph, n_dof: int) -> torch.Tensor:
    x = torch.as_tensor(x)
    if not x.is_floating_point():
        x = x.to(DTYPE)
    if x.shape != (graph.n_samples, n_dof):
        raise DataError(f"trajectory must have shape ({graph.n_samples}, {n_dof}) for this graph and "
                        f"library, got {tuple(x.shape)}")
    if not bool(torch.isfinite(x).all()):
        raise DataError("trajectory contains NaN or infinite values")
    return x.to(DTYPE)


def _tril_entries(D: int) -> list[tuple[int, int]]:
    """The lower-triangular positions ``(i, j)``, ``j <= i``, in row-major order."""
    return [(i, j) for i in range(D) for j in range(i + 1)]


def _features(basis, z: torch.Tensor) -> torch.Tensor:
    """Basis features ``phi(z)`` with the phase last, ``(B, P)``.

    For the normalised bases of ``pgm.promp`` (``phi = softmax(logits)``, a partition of unity)
    the normalisation runs along the first axis, which is several times faster than a softmax
    over a short last axis; other bases are evaluated by ``basis.basis``.
    """
    if getattr(basis, "partition_of_unity", False) and hasattr(basis, "_logits"):
        logits = basis._logits(z).T.contiguous()                      # (B, P)
        e = torch.exp(logits - logits.amax(0))
        return e / e.sum(0)
    return basis.basis(z).T.contiguous()


def _library_pack(promps, differences: bool = False) -> list:
    """The library's tensors arranged for :func:`_phase_stats`, once per call: per group of
    primitives sharing a basis, ``(basis, ks, mean weights (k D, B), covariance blocks
    (k E, B B), observation noise (k, E, 1))`` with ``E = D(D+1)/2`` entries ``(i, j), j <= i``."""
    D = promps[0].n_dof
    ent = _tril_entries(D)
    di = torch.tensor([i for i, _ in ent])
    dj = torch.tensor([j for _, j in ent])
    groups: dict = {}
    for k, p in enumerate(promps):
        groups.setdefault(p.basis, []).append(k)
    pack = []
    for basis, ks in groups.items():
        B = basis.n_basis
        mw = torch.stack([promps[k].mean_w.reshape(D, B) for k in ks]).reshape(-1, B)
        blocks = torch.stack([promps[k].cov_w.reshape(D, B, D, B) for k in ks])[:, di, :, dj]  # (E, k, B, B)
        cb = blocks.permute(1, 0, 2, 3).reshape(len(ks) * len(ent), B * B)
        obs = torch.stack([promps[k].obs_cov[di, dj] for k in ks]) * (2.0 if differences else 1.0)
        pack.append((basis, ks, mw, cb, obs[..., None]))
    return pack


def _phase_stats(pack, n_dof: int, z: torch.Tensor, z_next: torch.Tensor | None = None,
                 precision: bool = False) -> torch.Tensor:
    """Per-phase statistics of the per-step marginals ``N(mu_k(z), C_k(z))`` (eq. 3.2) as a
    table ``(P, F K)``: one row per phase, so that a sample gathers all it needs at once.

    Fields ``F`` (each ``K`` wide, one per primitive): the ``D`` mean entries, the ``D(D+1)/2``
    entries ``(i, j), j <= i`` of the inverse Cholesky factor ``U = L^{-1}`` (row-major),
    ``log det L + D log(2 pi) / 2`` and, with ``precision``, the entries ``(i, j), j <= i`` of
    ``C^{-1} = U^T U``.

    Uses the weight layout of ``pgm.promp`` (DoF-major ``w``, ``Phi_t = kron(I_D, phi(z_t))``):
    ``C[d, e] = phi^T Sigma[dB:(d+1)B, eB:(e+1)B] phi + Sigma_obs[d, e]``, computed for all
    primitives sharing a basis as one matrix product of ``phi (x) phi`` with the stacked
    covariance blocks (only the entries ``e <= d``; ``pack`` from :func:`_library_pack`).  The
    factorisation is closed-form per entry, vectorised over primitives and phases; where a
    matrix is not numerically positive definite it falls back to :func:`_chol` (jitter).  With
    ``z_next`` the statistics are those of the sample difference ``x(z_next) - x(z)``: features
    ``phi(z_next) - phi(z)`` (and the pack's doubled observation noise).
    """
    D = n_dof
    K = sum(len(ks) for _, ks, _, _, _ in pack)
    P = z.numel()
    ent = _tril_entries(D)
    means = [None] * K
    covs = [None] * K
    for basis, ks, mw, cb, obs in pack:
        phi = _features(basis, z) if z_next is None else _features(basis, z_next) - _features(basis, z)  # (B, P)
        B = phi.shape[0]
        mean = (mw @ phi).reshape(len(ks), D, P)
        outer = (phi[:, None] * phi[None, :]).reshape(B * B, P)
        cov = (cb @ outer).reshape(len(ks), len(ent), P) + obs
        for a, k in enumerate(ks):
            means[k], covs[k] = mean[a], cov[a]
    if len(pack) > 1:  # several bases: back to library order
        mean, cov = torch.stack(means), torch.stack(covs)             # (K, D, P), (K, E, P)
    c = {e: cov[:, n] for n, e in enumerate(ent)}
    L, ok = _cholesky_entries(c, D)  # closed form, one entry at a time
    if not bool(ok.all()):  # not numerically positive definite somewhere: jitter
        full = torch.stack([torch.stack([c[(max(i, j), min(i, j))] for j in range(D)], -1) for i in range(D)], -2)
        Lf = _chol(full)                                              # (K, P, D, D)
        L = {(i, j): Lf[..., i, j] for i, j in ent}
    U: dict = {}
    for i in range(D):  # U = L^{-1} by forward substitution
        U[(i, i)] = 1.0 / L[(i, i)]
        for j in range(i):
            v = L[(i, j)] * U[(j, j)]
            for k in range(j + 1, i):
                v = v + L[(i, k)] * U[(k, j)]
            U[(i, j)] = -v * U[(i, i)]
    rows = [mean[:, d] for d in range(D)] + [U[e] for e in ent]
    rows.append(sum(torch.log(L[(i, i)]) for i in range(D)) + 0.5 * D * _LOG_2PI)
    if precision:
        for i, j in ent:
            rows.append(sum(U[(m, i)] * U[(m, j)] for m in range(i, D)))
    return torch.stack(rows).permute(2, 0, 1).reshape(P, -1)


class _Chunk:
    __slots__ = ("lo", "hi", "lengths", "t", "ph", "sid")


class _PairPlan:
    """Index bookkeeping of the segment likelihood that depends only on the graph (cached)."""

    __slots__ = ("z", "z_next", "chunks", "starts", "lengths", "seg_phase", "phase_index")


_PLAN_CACHE_PAIRS = 1 << 21  # graphs with more (segment, sample) pairs rebuild the per-pair indices per call


def _pair_plan(graph: SegmentGraph, chunk_pairs: int, differences: bool = False) -> _PairPlan:
    """The phase tables of the whole graph and the segment chunks of about ``chunk_pairs``
    (segment, sample) pairs each, kept on the graph (it is immutable) so that EM iterations on
    the same graph reuse them.

    Sample ``b_i + m`` of a segment with denominator ``d = b_j - b_i`` has phase ``m / d``.  The
    statistics are computed once per distinct phase ``z`` (equal fractions of different
    denominators, ``0``, ``1/2 = 2/4``, ..., are one entry: ``(m/g) / (d/g)`` is the same double
    as ``m / d``), then laid out by ``phase_index`` as ``m = 0 ..`` (longest segment with
    denominator ``d``) - 1 for each distinct ``d`` in turn, so that the samples of a segment read
    consecutive rows ``seg_phase[s] + m`` and segments sharing a denominator share them.

    ``differences``: plan for the sample differences ``x_{t+1} - x_t`` instead, ``d`` of them per
    segment (``t = b_i .. b_j - 1``), between phases ``m/d`` and ``(m+1)/d``."""
    key = ("pairs", chunk_pairs, differences)
    cache = graph._cache
    if key in cache:
        return cache[key]
    den = graph.ends - graph.starts  # >= 1
    lengths = den if differences else graph.lengths
    uden, dinv = torch.unique(den, return_inverse=True)
    longest = torch.zeros_like(uden).scatter_reduce(0, dinv, lengths, "amax", include_self=False)
    off = torch.cumsum(longest, 0) - longest
    m = torch.arange(int(longest.sum())) - torch.repeat_interleave(off, longest)
    dd = torch.repeat_interleave(uden, longest)
    plan = _PairPlan()
    if differences:  # phase pairs (m/d, (m+1)/d) are distinct for distinct (m, d)
        plan.z, plan.z_next = m.to(DTYPE) / dd.to(DTYPE), (m + 1).to(DTYPE) / dd.to(DTYPE)
        plan.phase_index = None
    else:
        g = torch.gcd(m, dd)
        base = int(uden.max()) + 1
        keys, plan.phase_index = torch.unique((m // g) * base + dd // g, return_inverse=True)
        plan.z, plan.z_next = (keys // base).to(DTYPE) / (keys % base).to(DTYPE), None
    plan.seg_phase = off[dinv]          # first table row of each segment's denominator
    plan.starts, plan.lengths = graph.starts, lengths
    # chunks: consecutive segments with about chunk_pairs pairs in all
    cum = torch.cumsum(lengths, 0)
    cuts = torch.searchsorted(cum, torch.arange(1, int(cum[-1]) // chunk_pairs + 1) * chunk_pairs, right=True)
    cuts = torch.unique(torch.cat([torch.tensor([0]), cuts, torch.tensor([graph.n_segments])])).tolist()
    keep = int(cum[-1]) <= _PLAN_CACHE_PAIRS
    plan.chunks = []
    for lo, hi in zip(cuts[:-1], cuts[1:]):
        ch = _Chunk()
        ch.lo, ch.hi, ch.lengths = lo, hi, lengths[lo:hi]
        ch.t = ch.ph = ch.sid = None
        if keep:
            ch.t, ch.ph, ch.sid = _chunk_indices(plan, ch)
        plan.chunks.append(ch)
    if keep:
        cache[key] = plan
    return plan


def _chunk_indices(plan: _PairPlan, ch: _Chunk):
    """Per (segment, sample) pair of a chunk: its sample ``t``, phase-table row and segment."""
    if ch.t is not None:
        return ch.t, ch.ph, ch.sid
    lens = ch.lengths
    sid = torch.repeat_interleave(torch.arange(ch.hi - ch.lo), lens)
    within = torch.arange(sid.numel()) - (torch.cumsum(lens, 0) - lens)[sid]
    t = plan.starts[ch.lo:ch.hi][sid] + within
    return t, plan.seg_phase[ch.lo:ch.hi][sid] + within, sid


def segment_log_likelihood(x: torch.Tensor, graph: SegmentGraph, library, *,
                           translation_invariant=False, offset_scale=None,
                           chunk_elements: int = 1 << 18) -> torch.Tensor:
    """``log p(s | theta_k)`` for every segment of ``graph`` and every primitive (eq. 3.1-3.2).

    Sample ``t`` of segment ``s_ij`` has phase ``z = (t - b_i) / (b_j - b_i)`` and density
    ``N(x_t | mu_k(z), C_k(z))`` with ``C_k(z) = Phi_z Sigma_k Phi_z^T + Sigma_obs``.
    The means and inverse Cholesky factors are computed once per distinct phase ``m / d`` of
    the whole graph (:func:`_phase_stats`); the (segment, sample) pairs are then scored in
    chunks of about ``chunk_elements`` numbers by gathering those statistics, and summed into
    their segments — no Python loop over segments or time steps, and memory bounded by the
    chunk size (the default keeps a chunk in a CPU core's cache).

    ``translation_invariant="offset"`` (or ``True``): ``x_t = mu_k(z_t) + o + eps_t`` with one
    offset ``o`` per segment and prior ``N(0, S)``, ``S = diag(offset_scale^2)``, integrated out
    in the broad-prior limit ``S >> noise``:
    ``log p = sum_t log N(r_t | 0, C_t) + h^T H^{-1} h / 2 - log|H| / 2 - log|S| / 2`` with
    ``r_t = x_t - mu_k(z_t)``, ``H = sum_t C_t^{-1}``, ``h = sum_t C_t^{-1} r_t`` — exactly
    invariant to adding a constant to a segment.  The last term charges each segment for its
    free offset (the Occam factor); ``offset_scale`` (data units, scalar or ``(D,)``) is how far
    apart the same primitive may appear, default the per-DoF range of ``x`` (floored at 1% of the
    largest range, so a DoF that never moves does not make offsets free).
    ``"velocity"``: the segment is compared through its sample differences
    ``x_{t+1} - x_t`` for ``t = b_i .. b_j - 1`` (it spans the closed range ``[b_i, b_j]``; every
    segmentation scores the ``T - 1`` differences once), each ``N(Dphi^T mu_k, Dphi^T Sigma_k Dphi
    + 2 Sigma_obs)`` with ``Dphi = phi(z_{t+1}) - phi(z_t)`` — invariant to translation, no offset
    prior needed, but blind to where within the segment the noise sits.
    ``"first-sample"``: the naive alternative, ``x_t - x_{b_i}`` is scored (biased, see module doc).

    Args:
        x: ``(T, D)`` demonstration (float64).
        graph: its :class:`~pgm.segments.SegmentGraph`.
        library: a ``pgm.promp.Library`` (or a sequence of ProMPs).

    Returns:
        ``(|A|, K)`` float64 tensor, differentiable in the library's tensors.
    """
    promps, _ = _library_parts(library)
    D = promps[0].n_dof
    x = _check_x(x, graph, D)
    mode = _translation_mode(translation_invariant)
    offset = mode == "offset"
    K = len(promps)
    ent = _tril_entries(D)
    E = len(ent)
    n_sum = 1 + (D + E if offset else 0)        # per-pair quantities summed into segments
    chunk_pairs = max(1, chunk_elements // (K * (D + E + 1 + n_sum + 2 * D) + D + 3))
    plan = _pair_plan(graph, chunk_pairs, differences=mode == "velocity")
    # per-phase statistics, computed in blocks of phases (bounded memory)
    pack = _library_pack(promps, differences=mode == "velocity")
    step = 1 << 13
    tab = torch.cat([_phase_stats(pack, D, plan.z[a:a + step],
                                  None if plan.z_next is None else plan.z_next[a:a + step], precision=offset)
                     for a in range(0, plan.z.numel(), step)], 0)       # (P, F K): one row per phase
    F = tab.shape[1] // K
    if plan.phase_index is not None:  # distinct phases -> rows per denominator
        tab = tab.index_select(0, plan.phase_index)
    source = x[1:] - x[:-1] if mode == "velocity" else x              # (T', D)
    pieces = []
    for ch in plan.chunks:
        t, ph, sid = _chunk_indices(plan, ch)
        n_seg = ch.hi - ch.lo
        g = tab.index_select(0, ph)                                  # (n, F K)
        col = [g[:, f * K:(f + 1) * K] for f in range(F)]            # (n, K) each
        xt = source.index_select(0, t)                               # (n, D)
        if mode in ("offset", "first-sample"):  # per-segment reference: the naive method, or (offset) less cancellation
            xt = xt - x.index_select(0, plan.starts[ch.lo:ch.hi]).index_select(0, sid)
        r = [xt[:, d, None] - col[d] for d in range(D)]             # x - mu, (n, K) each
        y = []                                                       # L^{-1} r
        for i in range(D):
            v = col[D + ent.index((i, 0))] * r[0]
            for j in range(1, i + 1):
                v = torch.addcmul(v, col[D + ent.index((i, j))], r[j])
            y.append(v)
        nlp = col[D + E]                                             # -log N(x_t | mu, C)
        for i in range(D):
            nlp = torch.addcmul(nlp, y[i], y[i], value=0.5)
        if not offset:
            pieces.append(torch.zeros(n_seg, K, dtype=DTYPE).index_add_(0, sid, nlp).neg())
            continue
        parts = [nlp]
        for j in range(D):                                           # C^{-1} r = U^T y
            v = col[D + ent.index((j, j))] * y[j]
            for i in range(j + 1, D):
                v = torch.addcmul(v, col[D + ent.index((i, j))], y[i])
            parts.append(v)
        parts += [col[D + E + 1 + n] for n in range(E)]               # C^{-1} entries
        pieces.append(torch.zeros(n_seg, n_sum, K, dtype=DTYPE).index_add_(0, sid, torch.stack(parts, 1)))
    if not offset:
        ll = torch.cat(pieces, 0)                                    # (|A|, K)
    else:  # the offset integral, all segments at once
        summed = torch.cat(pieces, 0)                                # (|A|, n_sum, K)
        h = summed[:, 1:1 + D].transpose(1, 2)                       # (|A|, K, D)
        prec = {e: summed[:, 1 + D + n] for n, e in enumerate(ent)}
        H = torch.stack([torch.stack([prec[(max(i, j), min(i, j))] for j in range(D)], -1)
                         for i in range(D)], -2)                     # (|A|, K, D, D)
        LH = _chol(H)
        v = torch.linalg.solve_triangular(LH, h[..., None], upper=False).squeeze(-1)
        ll = 0.5 * (v * v).sum(-1) - torch.log(LH.diagonal(dim1=-2, dim2=-1)).sum(-1) - summed[:, 0]
        if offset_scale is None:  # per-DoF range, floored at 1% of the largest (a DoF that never moves)
            rng = x.max(0).values - x.min(0).values
            top = float(rng.max())
            scale = rng.clamp(min=0.01 * top if top > 0 else 1.0)
        else:
            scale = torch.as_tensor(offset_scale, dtype=DTYPE).expand(D)
            if not bool((scale > 0).all()):
                raise ConfigError("offset_scale must be positive")
        ll = ll - torch.log(scale).sum()
    return ll


def segment_log_factors(graph: SegmentGraph, seg_ll: torch.Tensor, log_weights: torch.Tensor) -> torch.Tensor:
    """``log f(s) = log p(c_s) + logsumexp_k (log lambda_k + log p(s | theta_k))`` (eq. 3.3, 3.14).

    Args:
        seg_ll: ``(|A|, K)`` segment log-likelihoods; log_weights: ``(K,)`` log mixing weights.
    """
    if seg_ll.shape[0] != graph.n_segments:
        raise DataError(f"segment table has {seg_ll.shape[0]} rows for {graph.n_segments} segments")
    return graph.log_prior.to(seg_ll.dtype) + torch.logsumexp(seg_ll + log_weights, dim=-1)


# --------------------------------------------------------------------------------------------
# posterior and distribution objects
# --------------------------------------------------------------------------------------------

class SegmentationPosterior:
    """Everything the E-step knows about one demonstration, computed once (immutable).

    Attributes:
        graph: the :class:`SegmentGraph`.
        segment_ll: ``(|A|, K)`` segment log-likelihoods ``log p(s | theta_k)``.
        log_weights: ``(K,)`` ``log lambda_k``.
        log_factors: ``(|A|,)`` ``log f(s)``.
        log_z: ``log p(x | library)`` — ``log Z`` of eq. 3.14 plus the prior constant
            ``-log p_c`` (see :class:`SegmentGraph`), a scalar tensor.
    """

    def __init__(self, graph: SegmentGraph, segment_ll: torch.Tensor, log_weights: torch.Tensor):
        self.graph = graph
        self.segment_ll = segment_ll
        self.log_weights = log_weights
        self.log_factors = segment_log_factors(graph, segment_ll, log_weights)
        self._alpha = None
        self._log_z = None

    def _ensure(self):
        if self._alpha is None:
            with torch.no_grad():
                self._alpha, self._log_z = segment_marginals(self.graph, self.log_factors.detach())

    @property
    def log_z(self) -> torch.Tensor:
        self._ensure()
        return self._log_z + self.graph.log_prior_constant

    @property
    def alpha(self) -> torch.Tensor:
        """``(|A|,)`` segment marginals ``alpha_s`` (eq. 3.15)."""
        self._ensure()
        return self._alpha

    @property
    def responsibilities(self) -> torch.Tensor:
        """``(|A|, K)``: ``p(k | s) = lambda_k p(s | theta_k) / sum_k' ...`` given s is a segment."""
        return torch.softmax((self.segment_ll + self.log_weights).detach(), dim=-1)

    def map(self) -> list[tuple[int, int, int]]:
        """MAP segmentation as ``[(start, stop, k), ...]``: half-open time ranges ``[start, stop)``
        (the last stop is ``T``) and the most responsible primitive of each segment."""
        segs, _ = map_segmentation(self.graph, self.log_factors)
        return self._describe(segs, torch.argmax(self.responsibilities[segs], dim=-1))

    def map_segments(self) -> torch.Tensor:
        """Segment indices of the MAP segmentation."""
        return map_segmentation(self.graph, self.log_factors)[0]

    def sample_active(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``(n, |C|)`` bool: exact posterior samples of which candidates are transitions."""
        return sample_segmentations(self.graph, self.log_factors, n, generator)

    def sample(self, n: int, generator: torch.Generator | None = None) -> list[list[tuple[int, int, int]]]:
        """``n`` posterior samples of (segmentation, primitive per segment), each as in :meth:`map`."""
        active = self.sample_active(n, generator)
        resp = self.responsibilities
        out = []
        for a in active:
            segs = self.graph.segmentation_from_active(a)
            ks = torch.multinomial(resp[segs], 1, generator=generator).flatten()
            out.append(self._describe(segs, ks))
        return out

    def _describe(self, segs, ks):
        g = self.graph
        return [(int(g.starts[s]), int(g.stops[s]), int(k)) for s, k in zip(segs.tolist(), ks.tolist())]


class SegmentedTrajectory(TorchDistribution):
    """A whole demonstration as a mixture over all segmentations and primitives (eq. 3.5).

    ``SegmentedTrajectory(graph, library)`` is a distribution over ``(T, D)`` trajectories with
    ``T = graph.n_samples``.  ``log_prob(x)`` is the exact ``log p(x | library)`` summed over
    every segmentation of the graph and every primitive of each segment, differentiable in the
    library's tensors (so SVI/MAP over the library works)::

        def model(demos, graphs):
            library = ...  # built from pyro.param / pyro.sample tensors
            for i, (x, g) in enumerate(zip(demos, graphs)):
                pyro.sample(f"demo_{i}", SegmentedTrajectory(g, library), obs=x)

    Args:
        graph: a :class:`pgm.segments.SegmentGraph` (prior ``p_c`` and maximum span included).
        library: a ``pgm.promp.Library`` (ProMPs and mixing weights) with ``D`` DoFs.
        translation_invariant: ``False``, ``True``/``"offset"`` (offset integrated out),
            ``"velocity"`` (sample differences) or ``"first-sample"`` (naive, for comparison) —
            see :func:`segment_log_likelihood`.
        offset_scale: prior scale of the offset in data units (see there).

    ``sample()`` draws a segmentation from the prior, a primitive per segment from
    ``lambda`` and independent samples per time step (the generative model of eq. 3.1-3.5).
    """

    arg_constraints = {}
    support = constraints.independent(constraints.real, 2)
    has_rsample = False

    def __init__(self, graph: SegmentGraph, library, translation_invariant=False, offset_scale=None,
                 validate_args=None):
        if not isinstance(graph, SegmentGraph):
            raise ConfigError("graph must be a pgm.segments.SegmentGraph")
        self.graph = graph
        self.library = library
        self.translation_invariant = _translation_mode(translation_invariant)
        self.offset_scale = offset_scale
        promps, weights = _library_parts(library)
        self._promps = promps
        self.n_dof = promps[0].n_dof
        self._log_weights = torch.log(weights)
        super().__init__(batch_shape=torch.Size(), event_shape=torch.Size((graph.n_samples, self.n_dof)),
                         validate_args=validate_args)

    def expand(self, batch_shape, _instance=None):
        if torch.Size(batch_shape) == torch.Size():
            return self
        return super().expand(batch_shape, _instance)

    # ---- exact inference ---------------------------------------------------------------------
    def segment_log_likelihood(self, x) -> torch.Tensor:
        """``(|A|, K)`` table of ``log p(s | theta_k)`` (eq. 3.1-3.2)."""
        return segment_log_likelihood(x, self.graph, self.library,
                                      translation_invariant=self.translation_invariant,
                                      offset_scale=self.offset_scale)

    def posterior(self, x) -> SegmentationPosterior:
        """The E-step for ``x``: segment table, factors, marginals, MAP, samples (computed lazily)."""
        return SegmentationPosterior(self.graph, self.segment_log_likelihood(x), self._log_weights)

    def log_prob(self, x) -> torch.Tensor:
        """``log p(x | library)`` (eq. 3.5 with the normalised prior); differentiable.

        ``x`` is ``(T, D)``; extra leading dimensions are scored one trajectory at a time.
        """
        x = torch.as_tensor(x)
        if x.dim() > 2:
            flat = x.reshape(-1, *x.shape[-2:])
            return torch.stack([self.log_prob(xi) for xi in flat]).reshape(x.shape[:-2])
        logf = segment_log_factors(self.graph, self.segment_log_likelihood(x), self._log_weights)
        return log_partition(self.graph, logf)[-1] + self.graph.log_prior_constant

    def marginals(self, x) -> tuple[torch.Tensor, torch.Tensor]:
        """``(alpha (|A|,), responsibilities (|A|, K))`` — segment marginals (eq. 3.15) and
        per-segment component posteriors."""
        post = self.posterior(x)
        return post.alpha, post.responsibilities

    def map(self, x) -> list[tuple[int, int, int]]:
        """MAP segmentation ``[(start, stop, k), ...]`` (half-open ``[start, stop)``, last stop ``T``)."""
        return self.posterior(x).map()

    def sample_segmentations(self, x, n: int, generator: torch.Generator | None = None):
        """``n`` exact posterior samples ``[(start, stop, k), ...]`` of segmentation and primitives."""
        return self.posterior(x).sample(n, generator)

    # ---- generative sampling -----------------------------------------------------------------
    def sample(self, sample_shape=torch.Size(), generator: torch.Generator | None = None) -> torch.Tensor:
        """Trajectories from the generative model (prior segmentation, ``k ~ lambda``, per-step noise)."""
        shape = torch.Size(sample_shape)
        n = int(torch.tensor(shape).prod()) if len(shape) else 1
        g = self.graph
        with torch.no_grad():
            active = sample_segmentations(g, g.log_prior, n, generator)
            weights = torch.exp(self._log_weights.detach())
            out = torch.empty(n, g.n_samples, self.n_dof, dtype=DTYPE)
            for i in range(n):  # one trajectory at a time; segments vectorised
                segs = g.segmentation_from_active(active[i])
                ks = torch.multinomial(weights, segs.numel(), replacement=True, generator=generator)
                lens = g.lengths[segs]
                sid = torch.repeat_interleave(torch.arange(segs.numel()), lens)
                t = torch.arange(g.n_samples)
                z = (t - g.starts[segs][sid]).to(DTYPE) / (g.ends - g.starts)[segs][sid].to(DTYPE)
                kk = ks[sid]
                for k in torch.unique(kk).tolist():
                    sel = kk == k
                    p = self._promps[k]
                    Lk = _chol(p.cov_at(z[sel]).detach())
                    eps = torch.randn(int(sel.sum()), self.n_dof, dtype=DTYPE, generator=generator)
                    out[i, sel] = p.mean_at(z[sel]).detach() + (Lk @ eps[..., None]).squeeze(-1)
                if self.translation_invariant == "offset":
                    scale = torch.ones(self.n_dof, dtype=DTYPE) if self.offset_scale is None else \
                        torch.as_tensor(self.offset_scale, dtype=DTYPE).expand(self.n_dof)
                    off = scale * torch.randn(segs.numel(), self.n_dof, dtype=DTYPE, generator=generator)
                    out[i] += off[sid]
        return out.reshape(shape + (g.n_samples, self.n_dof))
