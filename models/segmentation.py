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
    reduce = (lambda v: torch.logsumexp(v, 0)) if semiring == "log" else (lambda v: v.max())
    if not (logf.requires_grad and torch.is_grad_enabled()):
        beta = torch.zeros(graph.n_boundaries, dtype=logf.dtype)   # filled in place
        for j in range(1, graph.n_boundaries):
            beta[j] = reduce(beta[lo[j]:j] + logf[ptr[j]:ptr[j + 1]])
        return beta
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
        gamma = torch.zeros(M + 1, dtype=logf.dtype)   # filled in place
        for i in range(M - 1, -1, -1):
            gamma[i] = torch.logsumexp(by_start[sptr[i]:sptr[i + 1]] + gamma[i + 1:hi[i] + 1], 0)
        return gamma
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
    beta = torch.zeros(M + 1, dtype=logf.dtype)
    back = [0] * (M + 1)
    for j in range(1, M + 1):
        scores = beta[lo[j]:j] + logf[ptr[j]:ptr[j + 1]]
        best = torch.argmax(scores)
        beta[j] = scores[best]
        back[j] = int(best)
    segs = []
    j = M
    while j > 0:
        s = ptr[j] + back[j]
        segs.append(s)
        j = lo[j] + back[j]
    return torch.tensor(segs[::-1], dtype=torch.long), beta[M]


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

def _small_cholesky(cov: torch.Tensor):
    """Cholesky of a batch of small ``(..., D, D)`` matrices, vectorised over the batch with loops
    over the D(D+1)/2 entries; returns ``(L, ok)`` with ``ok`` False where not positive definite."""
    D = cov.shape[-1]
    cols: list[list[torch.Tensor]] = [[None] * D for _ in range(D)]  # cols[i][j] = L[i, j]
    ok = torch.ones(cov.shape[:-2], dtype=torch.bool)
    zero = torch.zeros(cov.shape[:-2], dtype=cov.dtype)
    for j in range(D):
        d = cov[..., j, j]
        for k in range(j):
            d = d - cols[j][k] ** 2
        ok = ok & (d > 0)
        ljj = torch.sqrt(torch.clamp(d, min=torch.finfo(cov.dtype).tiny))
        cols[j][j] = ljj
        for i in range(j + 1, D):
            v = cov[..., i, j]
            for k in range(j):
                v = v - cols[i][k] * cols[j][k]
            cols[i][j] = v / ljj
        for i in range(j):
            cols[i][j] = zero
    L = torch.stack([torch.stack(row, -1) for row in cols], -2)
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


def _phase_stats(promps, z: torch.Tensor, z_next: torch.Tensor | None = None):
    """Means ``(K, P, D)``, inverse Cholesky factors ``U = L^{-1}`` ``(K, P, D, D)`` and
    ``log det(L)`` ``(K, P)`` of the per-step marginals at phases ``z`` (eq. 3.2).

    Uses the weight layout of ``pgm.promp`` (DoF-major ``w``, ``Phi_t = kron(I_D, phi(z_t))``):
    ``C[d, e] = phi^T Sigma[dB:(d+1)B, eB:(e+1)B] phi + Sigma_obs[d, e]``, computed for all
    primitives sharing a basis as one matrix product of ``phi (x) phi`` with the stacked
    covariance blocks.  With ``z_next`` the statistics are those of the sample difference
    ``x(z_next) - x(z)``: features ``phi(z_next) - phi(z)`` and twice the observation noise.
    """
    D = promps[0].n_dof
    K = len(promps)
    groups: dict = {}
    for k, p in enumerate(promps):
        groups.setdefault(p.basis, []).append(k)
    means, covs, order = [], [], []
    for basis, ks in groups.items():
        phi = basis.basis(z) if z_next is None else basis.basis(z_next) - basis.basis(z)  # (P, B)
        P, B = phi.shape
        mw = torch.stack([promps[k].mean_w.reshape(D, B) for k in ks])       # (k, D, B)
        means.append((phi @ mw.permute(2, 0, 1).reshape(B, -1)).reshape(P, len(ks), D))
        blocks = torch.stack([promps[k].cov_w.reshape(D, B, D, B) for k in ks])  # (k, D, B, D, B)
        outer = (phi[:, :, None] * phi[:, None, :]).reshape(P, B * B)
        cb = blocks.permute(2, 4, 0, 1, 3).reshape(B * B, -1)       # [(b, c), (k, d, e)]
        obs = torch.stack([promps[k].obs_cov for k in ks]) * (1.0 if z_next is None else 2.0)
        covs.append((outer @ cb).reshape(P, len(ks), D, D) + obs)
        order += ks
    mean = torch.cat(means, 1).transpose(0, 1)                       # (K, P, D)
    cov = torch.cat(covs, 1).transpose(0, 1)                         # (K, P, D, D)
    if order != list(range(K)):
        inv = torch.empty(K, dtype=torch.long)
        inv[torch.tensor(order)] = torch.arange(K)
        mean, cov = mean[inv], cov[inv]
    L = _chol(cov)
    return mean, _tril_inverse(L), torch.log(L.diagonal(dim1=-2, dim2=-1)).sum(-1)


def _tril_inverse(L: torch.Tensor) -> torch.Tensor:
    """Inverse of a batch of lower-triangular ``(..., D, D)`` matrices by forward substitution.

    Vectorised over the batch with a loop over the D rows (D is small): much faster than a
    batched LAPACK triangular solve on millions of tiny matrices, and differentiable.
    """
    D = L.shape[-1]
    eye = torch.eye(D, dtype=L.dtype)
    rows = []
    for i in range(D):
        acc = eye[i].expand(L.shape[:-1])
        for k in range(i):
            acc = acc - L[..., i, k, None] * rows[k]
        rows.append(acc / L[..., i, i, None])
    return torch.stack(rows, -2)


class _Chunk:
    __slots__ = ("c_start", "c_len", "phase0", "table", "z", "z_next", "sid", "t", "ph")


class _PairPlan:
    """Index bookkeeping of the segment likelihood that depends only on the graph (cached)."""

    __slots__ = ("chunks", "inv_order")


_PLAN_CACHE_PAIRS = 1 << 21  # plans of graphs with more (segment, sample) pairs are not kept


def _pair_plan(graph: SegmentGraph, per_pair: int, chunk_elements: int, differences: bool = False) -> _PairPlan:
    """Sort segments by phase denominator, cut them into chunks of about ``chunk_elements``
    numbers, and precompute per chunk its distinct phases and the (segment, sample) gathers.
    Kept on the graph (it is immutable) so that EM iterations on the same graph reuse it.

    ``differences``: plan for the sample differences ``x_{t+1} - x_t`` instead, ``d = b_j - b_i``
    of them per segment (``t = b_i .. b_j - 1``), between phases ``m/d`` and ``(m+1)/d``."""
    key = (per_pair, chunk_elements, differences)
    cache = graph._cache
    if key in cache:
        return cache[key]
    A = graph.n_segments
    den_all = graph.ends - graph.starts  # >= 1
    order = torch.argsort(den_all, stable=True)
    starts, lengths, den = graph.starts[order], graph.lengths[order], den_all[order]
    if differences:
        lengths = den
    # chunk boundaries: cost of a segment = its pairs + the phase table of a new denominator
    new_den = torch.cat([torch.ones(1, dtype=torch.bool), den[1:] != den[:-1]])
    cost = (lengths + torch.where(new_den, den + 1, torch.zeros_like(den))) * per_pair
    cum = torch.cumsum(cost, 0)
    cut_at = torch.searchsorted(cum, torch.arange(1, int(cum[-1]) // chunk_elements + 1) * chunk_elements)
    cuts = sorted(set([0, A] + [int(c) + 1 for c in cut_at.tolist() if 0 <= int(c) + 1 < A]))
    chunks = []
    for a0, a1 in zip(cuts[:-1], cuts[1:]):
        ch = _Chunk()
        c_den, c_len, c_start = den[a0:a1], lengths[a0:a1], starts[a0:a1]
        # phase table of this chunk: m / d for m = 0..d for its distinct denominators
        uden, inv = torch.unique(c_den, return_inverse=True)
        per = uden + 1
        phase_off = torch.cumsum(per, 0) - per
        P = int(per.sum())
        m = torch.arange(P) - torch.repeat_interleave(phase_off, per)
        dd = torch.repeat_interleave(uden, per)
        if differences:  # phase pairs (m/d, (m+1)/d); m = d is never used
            ch.table = torch.arange(P)
            ch.z, ch.z_next = m.to(DTYPE) / dd.to(DTYPE), (m + 1).clamp(max=dd).to(DTYPE) / dd.to(DTYPE)
        else:
            # equal phases of different denominators (0, 1/2 = 2/4, ...) are evaluated once;
            # (m/g) / (d/g) is the same double as m / d
            g = torch.gcd(m, dd)
            base = int(uden.max()) + 1
            keys, table = torch.unique((m // g) * base + dd // g, return_inverse=True)
            ch.z, ch.z_next = (keys // base).to(DTYPE) / (keys % base).to(DTYPE), None
            ch.table = table
        table = ch.table
        ch.phase0 = phase_off[inv]
        n = int(c_len.sum())
        ch.sid = torch.repeat_interleave(torch.arange(a1 - a0), c_len)
        within = torch.arange(n) - (torch.cumsum(c_len, 0) - c_len)[ch.sid]
        ch.ph = table[ch.phase0[ch.sid] + within]
        ch.t = c_start[ch.sid] + within
        ch.c_start, ch.c_len = c_start, c_len
        chunks.append(ch)
    plan = _PairPlan()
    plan.chunks = chunks
    inv_order = torch.empty_like(order)
    inv_order[order] = torch.arange(A)
    plan.inv_order = inv_order
    if int(graph.lengths.sum()) <= _PLAN_CACHE_PAIRS:
        cache[key] = plan
    return plan


def segment_log_likelihood(x: torch.Tensor, graph: SegmentGraph, library, *,
                           translation_invariant=False, offset_scale=None,
                           chunk_elements: int = 1 << 21) -> torch.Tensor:
    """``log p(s | theta_k)`` for every segment of ``graph`` and every primitive (eq. 3.1-3.2).

    Sample ``t`` of segment ``s_ij`` has phase ``z = (t - b_i) / (b_j - b_i)`` and density
    ``N(x_t | mu_k(z), C_k(z))`` with ``C_k(z) = Phi_z Sigma_k Phi_z^T + Sigma_obs``.
    Segments are sorted by their phase denominator ``d = b_j - b_i`` and processed in chunks of
    about ``chunk_elements`` numbers: per chunk, the means and inverse Cholesky factors are
    computed once per distinct phase ``m / d`` of its denominators, every (segment, sample) pair
    is scored by gathering, and the pairs are summed into their segments — no Python loop over
    segments or time steps, and memory bounded by the chunk size.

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
    K, A = len(promps), graph.n_segments
    plan = _pair_plan(graph, K * D * (D + 2), chunk_elements, differences=mode == "velocity")
    const = 0.5 * D * _LOG_2PI
    source = x[1:] - x[:-1] if mode == "velocity" else x
    hs = []
    for ch in plan.chunks:
        mean, U, half_logdet = _phase_stats(promps, ch.z, ch.z_next)  # per distinct phase
        n_seg = ch.c_len.numel()
        xt = source[ch.t]
        if mode in ("offset", "first-sample"):  # per-segment reference: the naive method, or (offset) less cancellation
            xt = xt - x[ch.c_start][ch.sid]
        r = xt[None] - mean.index_select(1, ch.ph)                  # (K, n, D)
        Ug = U.index_select(1, ch.ph)                               # (K, n, D, D)
        y = torch.einsum("knde,kne->knd", Ug, r)                    # L^{-1} r
        q = -0.5 * (y * y).sum(-1) - half_logdet.index_select(1, ch.ph) - const  # (K, n)
        seg_q = torch.zeros(K, n_seg, dtype=DTYPE).index_add(1, ch.sid, q)
        if mode == "offset":
            pr = torch.einsum("knde,knd->kne", Ug, y)               # C^{-1} r
            h = torch.zeros(K, n_seg, D, dtype=DTYPE).index_add(1, ch.sid, pr)
            prec = (U.transpose(-1, -2) @ U)[:, ch.table]           # (K, P, D, D)
            cprec = torch.cat([torch.zeros(K, 1, D, D, dtype=DTYPE), torch.cumsum(prec, 1)], 1)
            H = cprec[:, ch.phase0 + ch.c_len] - cprec[:, ch.phase0]  # prefix sums over phases
            LH = _chol(H)
            v = torch.linalg.solve_triangular(LH, h[..., None], upper=False).squeeze(-1)
            seg_q = seg_q + 0.5 * (v * v).sum(-1) - torch.log(LH.diagonal(dim1=-2, dim2=-1)).sum(-1)
        hs.append(seg_q)
    ll = torch.cat(hs, 1)                                            # in den order
    if mode == "offset":
        if offset_scale is None:  # per-DoF range, floored at 1% of the largest (a DoF that never moves)
            rng = x.max(0).values - x.min(0).values
            top = float(rng.max())
            scale = rng.clamp(min=0.01 * top if top > 0 else 1.0)
        else:
            scale = torch.as_tensor(offset_scale, dtype=DTYPE).expand(D)
            if not bool((scale > 0).all()):
                raise ConfigError("offset_scale must be positive")
        ll = ll - torch.log(scale).sum()
    return ll.T[plan.inv_order]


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
