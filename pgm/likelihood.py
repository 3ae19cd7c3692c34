"""Segment likelihoods of a ProMP library, all segments of a segment graph at once (eq. 3.1-3.2).

``p(s | theta_k)`` treats time steps as independent given the primitive:
``prod_t N(x_t | Phi_t mu_k, Phi_t Sigma_k Phi_t^T + Sigma_obs)`` with the segment phase
``z_t = (t - b_i) / (b_j - b_i)``.  :func:`segment_log_likelihood` returns the ``(|A|, K)``
table of these log-likelihoods for every segment of a :class:`pgm.segments.SegmentGraph` and
every primitive, vectorised over (segment, sample) pairs in cache-sized chunks;
:func:`step_log_likelihood` is the same per-step density at given phases (what
``ProMP.step_log_prob`` and the ProMP mixture evaluate).

Translation invariance (``translation_invariant``): ``"offset"`` (or ``True``) gives each
segment an unknown constant offset ``o ~ N(0, diag(offset_scale^2))`` added to every sample,
integrated out analytically in the broad-prior limit (a rank-D update per segment); it is
exactly invariant to shifting a segment and, unlike subtracting a segment's first sample
(``"first-sample"``, kept only for comparison: it rewards extra cuts), it has no bias towards
over-segmentation.  ``"velocity"`` compares the segments' sample differences instead.
"""

from __future__ import annotations

import math

import torch

from .errors import ConfigError, DataError
from .linalg import cholesky, cholesky_entries, inverse_factor_entries
from .promp import pair_chunks, pair_phase, segment_pairs
from .segments import SegmentGraph

__all__ = ["segment_log_likelihood", "segment_log_likelihoods", "step_log_likelihood"]

DTYPE = torch.float64
_LOG_2PI = math.log(2.0 * math.pi)
_TRANSLATION_MODES = {False: None, None: None, "none": None, True: "offset", "offset": "offset",
                      "first-sample": "first-sample", "velocity": "velocity"}

# --------------------------------------------------------------------------------------------
# segment likelihoods for a ProMP library, all segments at once
# --------------------------------------------------------------------------------------------

#: first relative jitter of a per-step covariance that is not numerically PD (grows tenfold to 1e-2)
_STEP_JITTER = 1e-10


def _chol(cov: torch.Tensor) -> torch.Tensor:
    """Cholesky factors of per-step covariances (and offset precisions) of the library:
    :func:`pgm.linalg.cholesky` with jitter from ``1e-10`` to ``1e-2`` times the mean diagonal
    where a matrix is not numerically PD."""
    return cholesky(cov, "a per-step covariance of the library", jitter=_STEP_JITTER, max_jitter=1e-2)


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
    (k E, B (B + 1) / 2), observation noise (k, E, 1))`` with ``E = D(D+1)/2`` entries
    ``(i, j), j <= i``; a block ``M`` is kept as ``M_ab + M_ba`` (``a < b``) and ``M_aa``, the
    coefficients of ``phi_a phi_b``, ``a <= b``."""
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
        # phi^T M phi = sum_{a <= b} (M_ab + M_ba [a < b]) phi_a phi_b: the pairs a <= b only
        iu, ju = torch.triu_indices(B, B)
        sym = blocks[..., iu, ju] + torch.where(iu < ju, blocks[..., ju, iu], torch.zeros((), dtype=DTYPE))
        cb = sym.permute(1, 0, 2).reshape(len(ks) * len(ent), iu.numel())
        obs = torch.stack([promps[k].obs_cov[di, dj] for k in ks]) * (2.0 if differences else 1.0)
        pack.append((basis, ks, mw, cb, obs[..., None]))
    return pack


def _phase_stats(pack, n_dof: int, z: torch.Tensor, z_next: torch.Tensor | None = None,
                 precision: bool = False, features: dict | None = None, out: torch.Tensor | None = None,
                 fields_first: bool = False) -> torch.Tensor:
    """Per-phase statistics of the per-step marginals ``N(mu_k(z), C_k(z))`` (eq. 3.2) as a
    table ``(P, F K)``: one row per phase, so that a sample gathers all it needs at once.

    Fields ``F`` (each ``K`` wide, one per primitive): the ``D`` mean entries, the ``D(D+1)/2``
    entries ``(i, j), j <= i`` of the inverse Cholesky factor ``U = L^{-1}`` (row-major),
    ``log det L + D log(2 pi) / 2`` and, with ``precision``, the entries ``(i, j), j <= i`` of
    ``C^{-1} = U^T U``.

    Uses the weight layout of ``pgm.promp`` (DoF-major ``w``, ``Phi_t = kron(I_D, phi(z_t))``):
    ``C[d, e] = phi^T Sigma[dB:(d+1)B, eB:(e+1)B] phi + Sigma_obs[d, e]``, computed for all
    primitives sharing a basis as one matrix product of ``phi_a phi_b`` (``a <= b``) with the stacked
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
        if features is not None and basis in features:  # phi and phi_a phi_b of these phases, cached
            phi, outer = features[basis]
        else:
            phi = _features(basis, z) if z_next is None else _features(basis, z_next) - _features(basis, z)  # (B, P)
            iu, ju = torch.triu_indices(phi.shape[0], phi.shape[0])
            outer = phi.index_select(0, iu) * phi.index_select(0, ju)    # (B (B + 1) / 2, P)
            if features is not None:
                features[basis] = phi, outer
        mean = (mw @ phi).reshape(len(ks), D, P)
        cov = (cb @ outer).reshape(len(ks), len(ent), P) + obs
        for a, k in enumerate(ks):
            means[k], covs[k] = mean[a], cov[a]
    if len(pack) > 1:  # several bases: back to library order
        mean, cov = torch.stack(means), torch.stack(covs)             # (K, D, P), (K, E, P)
    c = {e: cov[:, n] for n, e in enumerate(ent)}
    # closed form, one entry at a time (jittered where not numerically positive definite)
    L, U = inverse_factor_entries(c, D, _chol)
    rows = [mean[:, d] for d in range(D)] + [U[e] for e in ent]
    rows.append(sum(torch.log(L[(i, i)]) for i in range(D)) + 0.5 * D * _LOG_2PI)
    if precision:
        for i, j in ent:
            rows.append(sum(U[(m, i)] * U[(m, j)] for m in range(i, D)))
    if fields_first:  # (F, P, K): each field a contiguous (P, K) block (the grouped offset scorer)
        res = torch.empty(len(rows), P, K, dtype=rows[0].dtype) if out is None else out
        fields = res
    else:  # out: a (P, F K) block
        res = torch.empty(P, len(rows) * K, dtype=rows[0].dtype) if out is None else out
        fields = res.view(P, len(rows), K).transpose(0, 1)
    for f, r in enumerate(rows):  # (K, P) each, written transposed into its field
        fields[f].copy_(r.T)
    return res


def _step_terms(col: list, xt: torch.Tensor, D: int):
    """The per-step likelihood of eq. 3.1-3.2 from gathered per-phase statistics.

    ``col``: the fields of :func:`_phase_stats` for each of ``n`` samples, ``(n, K)`` each (a
    sample's phase row, gathered); ``xt`` ``(n, D)`` the samples.  Returns ``(nlp, y)``:
    ``nlp = -log N(x_t | mu_k(z_t), C_k(z_t))`` ``(n, K)`` and the whitened residuals
    ``y = L^{-1} (x_t - mu_k(z_t))`` (D tensors ``(n, K)``)."""
    ent = _tril_entries(D)
    E = len(ent)
    r = [xt[:, d, None] - col[d] for d in range(D)]                 # x - mu, (n, K) each
    y = []                                                           # L^{-1} r
    for i in range(D):
        v = col[D + ent.index((i, 0))] * r[0]
        for j in range(1, i + 1):
            v = torch.addcmul(v, col[D + ent.index((i, j))], r[j])
        y.append(v)
    nlp = col[D + E]
    for i in range(D):
        nlp = torch.addcmul(nlp, y[i], y[i], value=0.5)
    return nlp, y


_STEP_PHASES = 1 << 13  # phases per block of per-phase statistics (bounded memory)


def step_log_likelihood(x: torch.Tensor, z: torch.Tensor, library) -> torch.Tensor:
    """Per-step log-likelihoods ``log N(x_t | Phi_t mu_k, Phi_t Sigma_k Phi_t^T + Sigma_obs,k)``
    (eq. 3.1-3.2) of samples at given phases, under every primitive of ``library``.

    The one implementation of the per-step likelihood: :meth:`pgm.promp.ProMP.step_log_prob`,
    the segment table (:func:`segment_log_likelihood`, which gathers the same statistics once
    per distinct phase) and the ProMP mixture's ``likelihood="steps"`` all evaluate it.

    Args:
        x: ``(..., D)`` samples (float64).
        z: ``(...)`` their phases.
        library: a ``pgm.promp.Library`` or a sequence of ProMPs with ``D`` DoFs.

    Returns:
        ``(..., K)`` float64 tensor, differentiable in the library's tensors and in ``x``.
    """
    promps, _ = _library_parts(library)
    D = promps[0].n_dof
    K = len(promps)
    z, x = torch.as_tensor(z), torch.as_tensor(x)
    shape = z.shape
    if x.shape != shape + (D,):
        raise DataError(f"samples must have shape {tuple(shape) + (D,)} for phases of shape {tuple(shape)} "
                        f"and a library with D={D}, got {tuple(x.shape)}")
    zf = z.reshape(-1).to(DTYPE)
    xf = x.reshape(-1, D)
    pack = _library_pack(promps)
    out = []
    for a in range(0, zf.numel(), _STEP_PHASES):
        tab = _phase_stats(pack, D, zf[a:a + _STEP_PHASES])           # (n, F K): one row per sample
        F = tab.shape[1] // K
        col = [tab[:, f * K:(f + 1) * K] for f in range(F)]
        nlp, _ = _step_terms(col, xf[a:a + _STEP_PHASES], D)
        out.append(nlp.neg())
    ll = torch.cat(out, 0) if out else torch.zeros(0, K, dtype=DTYPE)
    return ll.reshape(shape + (K,))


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
    row_den, m = segment_pairs(longest)  # the samples of the longest segment of each denominator
    dd = uden[row_den]
    plan = _PairPlan()
    if differences:  # phase pairs (m/d, (m+1)/d) are distinct for distinct (m, d)
        plan.z, plan.z_next = pair_phase(m, dd), pair_phase(m + 1, dd)
        plan.phase_index = None
    else:
        g = torch.gcd(m, dd)
        base = int(uden.max()) + 1
        keys, plan.phase_index = torch.unique((m // g) * base + dd // g, return_inverse=True)
        plan.z, plan.z_next = (keys // base).to(DTYPE) / (keys % base).to(DTYPE), None
    plan.seg_phase = off[dinv]          # first table row of each segment's denominator
    plan.starts, plan.lengths = graph.starts, lengths
    # chunks: consecutive segments with about chunk_pairs pairs in all
    cuts = pair_chunks(lengths, chunk_pairs)
    keep = int(lengths.sum()) <= _PLAN_CACHE_PAIRS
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
    sid, within = segment_pairs(ch.lengths)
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
    return segment_log_likelihoods([x], [graph], library, translation_invariant=translation_invariant,
                                   offset_scale=offset_scale, chunk_elements=chunk_elements)[0]


#: at most this many bytes of basis features phi and their products phi_a phi_b (a <= b) are
#: kept between E-steps per graph set (the letters' 37,000 phases at B = 15: 40 MB)
_FEATURE_CACHE_BYTES = 64 << 20


def _phase_table(pack, D: int, z: torch.Tensor, z_next, offset: bool, features: list | None = None,
                 fields_first: bool = False) -> torch.Tensor:
    """:func:`_phase_stats` of phases ``z`` in blocks of phases (bounded memory), ``(P, F K)``
    (``fields_first``: ``(F, P, K)``).

    ``features``: a list with one dict per block (filled on the first call) that keeps each
    basis' features of the block for later calls with the same phases."""
    step = 1 << 13
    blocks = range(0, z.numel(), step)
    if features is not None and not features:
        features.extend([{} for _ in blocks])  # one call: a thread sharing the list sees all or none
    E = D * (D + 1) // 2
    K = sum(len(ks) for _, ks, _, _, _ in pack)
    F = D + E + 1 + (E if offset else 0)
    out = torch.empty(F, z.numel(), K, dtype=DTYPE) if fields_first else torch.empty(z.numel(), F * K, dtype=DTYPE)
    for n, a in enumerate(blocks):  # blocks written in place
        _phase_stats(pack, D, z[a:a + step], None if z_next is None else z_next[a:a + step], precision=offset,
                     features=None if features is None else features[n],
                     out=out[:, a:a + step] if fields_first else out[a:a + step], fields_first=fields_first)
    return out


def _phase_union(graphs, plans):
    """The union of the graphs' distinct phases, the inverse index per graph and a feature
    cache, kept on the first graph for the same list of graphs (EM calls again and again)."""
    key = ("phase-union", len(graphs), plans[0].z.numel())
    hit = graphs[0]._cache.get(key)
    if hit is not None and len(hit[0]) == len(graphs) and all(a is b for a, b in zip(hit[0], graphs)):
        return hit[1:]
    z_all, inverse = torch.unique(torch.cat([p.z for p in plans]), return_inverse=True)
    inverses = torch.split(inverse, [p.z.numel() for p in plans])
    inverses = [inv[p.phase_index] for p, inv in zip(plans, inverses)]  # rows per denominator
    entry = (tuple(graphs), z_all, inverses, [])
    graphs[0]._cache[key] = entry
    return entry[1:]


def segment_log_likelihoods(demos, graphs, library, *, translation_invariant=False, offset_scale=None,
                            chunk_elements: int = 1 << 18) -> list:
    """:func:`segment_log_likelihood` of several demonstrations (one graph each) under one
    library: a list of ``(|A_i|, K)`` tables.

    The per-phase statistics are computed once for the union of the graphs' distinct phases
    (graphs of similar demonstrations share most fractions ``m / d``), so an E-step over many
    demonstrations evaluates the library's per-step marginals once instead of once per graph.
    Equal to calling :func:`segment_log_likelihood` per demonstration (tested).  The
    ``"offset"`` tables of graphs up to ``2**21`` pairs in all come from
    :func:`_score_offset_grouped` (matrix products per segment denominator over all graphs)
    unless a gradient is wanted; the rest are scored per pair."""
    promps, _ = _library_parts(library)
    D = promps[0].n_dof
    if len(demos) != len(graphs):
        raise DataError(f"{len(demos)} demonstrations but {len(graphs)} segment graphs")
    xs = [_check_x(x, g, D) for x, g in zip(demos, graphs)]
    mode = _translation_mode(translation_invariant)
    offset = mode == "offset"
    K = len(promps)
    ent = _tril_entries(D)
    E = len(ent)
    n_sum = 1 + (D + E if offset else 0)        # per-pair quantities summed into segments
    chunk_pairs = max(1, chunk_elements // (K * (D + E + 1 + n_sum + 2 * D) + D + 3))
    chunk_pairs = 1 << (chunk_pairs.bit_length() - 1)  # a power of two: fewer cached plans as K changes
    plans = [_pair_plan(g, chunk_pairs, differences=mode == "velocity") for g in graphs]
    pack = _library_pack(promps, differences=mode == "velocity")
    grouped = offset and _GROUPED and sum(int(p.lengths.sum()) for p in plans) <= _PLAN_CACHE_PAIRS
    if not grouped and (mode == "velocity" or len(plans) == 1):  # phase pairs: one table per graph
        tabs = [_phase_table(pack, D, p.z, p.z_next, offset) for p in plans]
    else:  # one table for the union of the graphs' distinct phases
        z_all, inverses, features = _phase_union(graphs, plans)
        B1 = sum(b.n_basis for b, *_ in pack)
        tab = _phase_table(pack, D, z_all, None, offset,
                           features if z_all.numel() * B1 * (B1 + 3) * 4 <= _FEATURE_CACHE_BYTES else None,
                           fields_first=grouped)
        if grouped and not tab.requires_grad:  # (the sparse products: no autograd)
            return _score_offset_grouped(xs, graphs, plans, tab, z_all, K, D, offset_scale)
        if grouped:  # a gradient is wanted: the per-pair path, on the (P, F K) layout
            tab = tab.transpose(0, 1).reshape(z_all.numel(), -1)
        # each pair gathers its row of the shared table directly (rows per denominator -> union rows)
        return [_score_segments(x, p, tab, mode, K, D, offset_scale, rows=inv)
                for x, p, inv in zip(xs, plans, inverses)]
    out = []
    for x, plan, tab in zip(xs, plans, tabs):
        if plan.phase_index is not None:  # distinct phases -> rows per denominator
            tab = tab.index_select(0, plan.phase_index)
        out.append(_score_segments(x, plan, tab, mode, K, D, offset_scale))
    return out


#: ``"offset"`` tables by :func:`_score_offset_grouped` (False: per pair, the reference path)
_GROUPED = True


class _Groups:
    """The segments of a list of graphs grouped by denominator ``d`` (kept on the first graph)."""

    __slots__ = ("graphs", "gid", "inner", "last", "has_last", "full", "n_groups", "xs", "quad", "lin")


def _csr(crow: torch.Tensor, col: torch.Tensor, val: torch.Tensor, shape) -> torch.Tensor:
    """A CSR matrix, with 32-bit indices where they fit (its products with dense matrices took less CPU so)."""
    import warnings

    if max(int(crow[-1]), *shape) < 2**31 - 1:
        crow, col = crow.to(torch.int32), col.to(torch.int32)
    with warnings.catch_warnings():  # "sparse CSR support is in beta": products with dense matrices are all we use
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(crow, col, val, shape, dtype=DTYPE)


def _offset_groups(xs, graphs, plans, z_all: torch.Tensor, D: int) -> _Groups:
    """All segments of ``graphs`` grouped by denominator ``d = end - start``: group ``d`` sums
    the phase rows ``m / d``, ``m = 0 .. d - 1`` (``inner``: a ``(groups, phases)`` 0/1 sparse
    matrix over the rows of the union table ``z_all``) and, for the segments that hold ``m = d``
    (``full``), row ``d / d`` too (``last``).  The per-pair features of the samples, ``y = x_t -
    x_b`` (``b`` the segment's first sample), are two sparse ``(segments, phases x features)``
    matrices whose row ``s`` holds at the columns of its phase rows the features
    ``[y_i y_j / (2 if i == j else 1), (i, j), j <= i; y_i]`` (``quad``, ``E + D`` per pair) and
    ``y_i`` (``lin``, ``D``).  The groups depend only on the graphs; the features are kept with
    copies of the trajectories and rebuilt when other trajectories come."""
    key = ("offset-groups", len(graphs))
    grp = graphs[0]._cache.get(key)
    lengths = torch.cat([p.lengths for p in plans])
    if grp is None or len(grp.graphs) != len(graphs) or not all(a is b for a, b in zip(grp.graphs, graphs)):
        grp = _Groups()
        grp.graphs = tuple(graphs)
        den = torch.cat([g.ends - g.starts for g in graphs])
        ud, grp.gid = torch.unique(den, return_inverse=True)
        G = grp.n_groups = ud.numel()
        glen = torch.zeros_like(ud).scatter_reduce(0, grp.gid, lengths, "amax", include_self=False)
        gseg, m = segment_pairs(glen)
        z = pair_phase(m, ud[gseg])
        rows = torch.searchsorted(z_all, z).clamp(max=z_all.numel() - 1)
        if not bool((z_all[rows] == z).all()):  # every phase of a segment is in the union
            raise RuntimeError("segment phases missing from the phase table")
        inner = m < ud[gseg]                                       # rows m < d, by group (sorted)
        crow = torch.zeros(G + 1, dtype=torch.long)
        crow[1:] = torch.cumsum(torch.bincount(gseg[inner], minlength=G), 0)
        grp.inner = _csr(crow, rows[inner], torch.ones(int(inner.sum()), dtype=DTYPE), (G, z_all.numel()))
        grp.has_last = glen > ud                                   # groups with a row m = d
        grp.last = rows[(torch.cumsum(glen, 0) - 1)[grp.has_last]]  # its union row
        grp.full = lengths > den                                   # segments that include m = d
        grp.xs = None
        graphs[0]._cache[key] = grp
    if grp.xs is None or not all(torch.equal(a, b) for a, b in zip(grp.xs, xs)):
        X = torch.cat(xs, 0)
        xoff = torch.tensor([0] + [x.shape[0] for x in xs[:-1]]).cumsum(0)
        start = torch.cat([p.starts + o for p, o in zip(plans, xoff.tolist())])
        sid, m = segment_pairs(lengths)                            # all pairs, segments in order
        den = torch.cat([g.ends - g.starts for g in graphs])
        b = start[sid]
        y = X.index_select(0, b + m) - X.index_select(0, b)
        # the union row of phase m / d: the rows are sorted, so a row's columns are increasing
        zp = pair_phase(m, den[sid])
        row = torch.searchsorted(z_all, zp).clamp(max=z_all.numel() - 1)
        if not bool((z_all[row] == zp).all()):
            raise RuntimeError("segment phases missing from the phase table")
        ent = _tril_entries(D)
        quad = torch.stack([y[:, i] * y[:, j] * (0.5 if i == j else 1.0) for i, j in ent]
                           + [y[:, i] for i in range(D)], 1)       # (pairs, E + D)
        n_seg, P = lengths.numel(), z_all.numel()
        crow = torch.zeros(n_seg + 1, dtype=torch.long)
        crow[1:] = torch.cumsum(lengths, 0)
        nq = quad.shape[1]
        grp.quad = _csr(crow * nq, (row[:, None] * nq + torch.arange(nq)).reshape(-1), quad.reshape(-1),
                        (n_seg, P * nq))
        grp.lin = _csr(crow * D, (row[:, None] * D + torch.arange(D)).reshape(-1), y.reshape(-1), (n_seg, P * D))
        grp.xs = [x.clone() for x in xs]
    return grp


def _score_offset_grouped(xs, graphs, plans, tab, z_all, K: int, D: int, offset_scale) -> list:
    """The ``"offset"`` tables of :func:`segment_log_likelihood` for all graphs by sparse-dense
    matrix products over the union phase table instead of arithmetic per (segment, sample,
    primitive).

    With ``y_t = x_t - x_b``, ``P = C^{-1}`` and ``a = P mu`` at each phase,
    ``sum_t -log N(y_t | mu, C) = sum_t (log det L + D log(2 pi) / 2 + mu^T a / 2)
    + sum_t (y_t^T P y_t / 2 - y_t^T a)``, ``h = sum_t P y_t - sum_t a`` and ``H = sum_t P``.
    The first sum, ``sum_t a`` and ``H`` depend only on the segment's phases (its denominator
    and whether it holds ``m = d``: one sparse 0/1 product per call); the rest is linear in the
    per-pair features of :func:`_offset_groups` (fixed over EM) with per-phase coefficients:
    ``quad (|A|, phases (E + D)) @ [P, -a] (phases (E + D), K)`` and ``lin (|A|, phases D) @ P
    (phases D, D K)``, the coefficients computed once per distinct phase.  Equal to
    :func:`_score_segments` up to rounding of the expanded quadratic form (tested against it on
    random inputs).  ``tab``: the phase table of ``z_all``, fields first ``(F, phases, K)``."""
    ent = _tril_entries(D)
    E = len(ent)
    grp = _offset_groups(xs, graphs, plans, z_all, D)
    Pn = z_all.numel()
    g = tab                                                        # (F, phases, K): contiguous fields
    mu = [g[d] for d in range(D)]
    pe = [g[D + E + 1 + n] for n in range(E)]
    P = [[pe[ent.index((max(i, j), min(i, j)))] for j in range(D)] for i in range(D)]
    a = [sum(P[i][j] * mu[j] for j in range(D)) for i in range(D)]
    c = g[D + E] + 0.5 * sum(mu[i] * a[i] for i in range(D))
    # per phase: [P entries, -a] for the quadratic features, the columns of P for y, the phase terms
    Wq = torch.stack(pe + [-v for v in a], 1).reshape(Pn * (E + D), K)
    Wy = torch.stack([torch.stack([P[d][i] for d in range(D)], 1) for i in range(D)], 1).reshape(Pn * D, D * K)
    vals = torch.stack([c] + a + pe, 1).reshape(Pn, -1)           # (phases, (1 + D + E) K)
    quad = grp.quad @ Wq                                           # (|A|, K)
    py = (grp.lin @ Wy).reshape(-1, D, K)                          # sum_t P y, (|A|, D, K)
    G = grp.n_groups
    last = torch.zeros(G, vals.shape[1], dtype=DTYPE)
    last[grp.has_last] = vals.index_select(0, grp.last)
    sums = ((grp.inner @ vals).index_select(0, grp.gid)
            + last.index_select(0, grp.gid) * grp.full[:, None]).reshape(-1, 1 + D + E, K)
    counts = [gr.n_segments for gr in graphs]
    log_scale = torch.cat([_log_offset_scale(x, offset_scale, D).expand(n) for x, n in zip(xs, counts)])
    prec = {e: sums[:, 1 + D + n] for n, e in enumerate(ent)}
    ll = _offset_integral(None, sums[:, 0] + quad, (py - sums[:, 1:1 + D]).transpose(1, 2), prec, D, None,
                          log_scale=log_scale[:, None])
    return list(torch.split(ll, counts))


def _score_segments(x, plan, tab, mode, K: int, D: int, offset_scale, rows=None) -> torch.Tensor:
    """The ``(|A|, K)`` table of one graph from its phase rows ``tab`` (see
    :func:`segment_log_likelihood`); with ``rows``, ``tab`` is a shared table and ``rows`` maps
    the graph's phase rows to its rows."""
    offset = mode == "offset"
    ent = _tril_entries(D)
    E = len(ent)
    n_sum = 1 + (D + E if offset else 0)
    F = tab.shape[1] // K
    source = x[1:] - x[:-1] if mode == "velocity" else x              # (T', D)
    pieces = []
    for ch in plan.chunks:
        t, ph, sid = _chunk_indices(plan, ch)
        if rows is not None:
            ph = rows.index_select(0, ph)
        n_seg = ch.hi - ch.lo
        g = tab.index_select(0, ph)                                  # (n, F K)
        col = [g[:, f * K:(f + 1) * K] for f in range(F)]            # (n, K) each
        xt = source.index_select(0, t)                               # (n, D)
        if mode in ("offset", "first-sample"):  # per-segment reference: the naive method, or (offset) less cancellation
            xt = xt - x.index_select(0, plan.starts[ch.lo:ch.hi]).index_select(0, sid)
        nlp, y = _step_terms(col, xt, D)                             # -log N(x_t | mu, C), L^{-1} r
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
        ll = _offset_integral(x, summed[:, 0], h, prec, D, offset_scale)
    return ll


def _offset_integral(x, nll, h, prec: dict, D: int, offset_scale, log_scale=None) -> torch.Tensor:
    """``h^T H^{-1} h / 2 - log|H| / 2 - sum_t (-log N) - log|S| / 2`` per segment and primitive
    (see :func:`segment_log_likelihood`) from ``nll`` ``(|A|, K)``, ``h`` ``(|A|, K, D)`` and the
    entries of ``H`` ``(|A|, K)`` each; ``log_scale``: ``log|S| / 2`` per segment ``(|A|, 1)``
    (segments of several trajectories at once), else that of ``x`` and ``offset_scale``."""
    LH, ok = cholesky_entries(prec, D)  # closed form, one entry at a time
    if bool(ok.all()):  # v = L^{-1} h by forward substitution
        v = []
        for i in range(D):
            r = h[..., i]
            for k in range(i):
                r = r - LH[(i, k)] * v[k]
            v.append(r / LH[(i, i)])
        ll = 0.5 * sum(u * u for u in v) - sum(torch.log(LH[(i, i)]) for i in range(D)) - nll
    else:  # not numerically positive definite somewhere: jitter
        H = torch.stack([torch.stack([prec[(max(i, j), min(i, j))] for j in range(D)], -1)
                         for i in range(D)], -2)                     # (|A|, K, D, D)
        LH = _chol(H)
        v = torch.linalg.solve_triangular(LH, h[..., None], upper=False).squeeze(-1)
        ll = 0.5 * (v * v).sum(-1) - torch.log(LH.diagonal(dim1=-2, dim2=-1)).sum(-1) - nll
    return ll - (_log_offset_scale(x, offset_scale, D) if log_scale is None else log_scale)


def _log_offset_scale(x, offset_scale, D: int) -> torch.Tensor:
    """``log|S| / 2 = sum_d log s_d`` of the offset prior of trajectory ``x`` (a scalar tensor)."""
    if offset_scale is None:  # per-DoF range, floored at 1% of the largest (a DoF that never moves)
        rng = x.max(0).values - x.min(0).values
        top = float(rng.max())
        scale = rng.clamp(min=0.01 * top if top > 0 else 1.0)
    else:
        scale = torch.as_tensor(offset_scale, dtype=DTYPE).expand(D)
        if not bool((scale > 0).all()):
            raise ConfigError("offset_scale must be positive")
    return torch.log(scale).sum()


