"""ProbS by stochastic variational inference: ``ProbS("svi")`` (the SVI swap of thesis §3.3).

The model is ProbS's: each demonstration is ``SegmentedTrajectory(graph, library,
temperature=κ)`` (the exact tempered evidence summed over all segmentations), and the library
(means, Cholesky factors of the weight-space covariances, per-DoF noise, mixing weights) is a
point estimate — Pyro's ``SVI`` with an empty guide over ``pyro.param`` s, which is Adam on the
tempered evidence Σ_τ log Z_κ(τ), the objective ProbS's tempered EM climbs, so the two compare
on one scale.  Adam moves the parameters Pyro's param store would hold (unconstrained means,
``LowerCholeskyTransform`` of the Cholesky factors, log noise variances, softmax weights).

The gradient is computed in closed form, not by autograd through the segment table and the
dynamic program (which made one step on the chair cost 4-7 s): by Fisher's identity it is the
posterior expectation of the complete-data gradient, so one exact E-step (segment marginals
from the DP, per-segment responsibilities, with offsets their posterior) gives expected
sufficient statistics per distinct segment phase, and the gradient with respect to each phase's
mean and covariance follows in closed form and is chained to the library by matrix products
(:func:`tempered_evidence_surrogate`; equal to autograd through ``SegmentedTrajectory`` to
~1e-13, tested).  Every step is full batch, so the objective in the history is exact.

Gradient steps alone cannot change the library's size, so the fit runs in *phases*, as ProbS
alternates E- and M-steps::

    start:  the first library of the chosen start (``init``: "prior", "annealed",
            "over-segmentation", "rests" or labelled segmentations; "auto" runs each of
            ProbS's AUTO_STARTS and keeps the highest objective)
    repeat: SVI phase: up to ``svi_steps`` evaluations of the tempered evidence and its
                gradient, an Adam step after each but the last; the phase
                returns its highest-objective library and ends early when that has not risen
                over :data:`PATIENCE` evaluations
            E-step: MAP segmentations under the phase's library
            until the MAP segmentations and K repeat (converged) or ``max_iter`` phases
            between phases: ProbS's M-step — G-means on the projections of the MAP segments,
            warm-started from the MAP labels (a primitive with fewer than ``min_support`` MAP
            segments is dropped), decides K, and the weighted EM-GMM from those labels gives
            the next phase's start

So K adapts between phases (G-means splits a primitive whose segments are not Gaussian and
drops an unused one), and within a phase SVI climbs the exact tempered evidence itself rather
than its EM lower bound.  (Restarting each phase from the moments of the MAP segments alone,
without the weighted EM-GMM, over-split the letters: K = 10, boundary F1 0.68.  Chair seed 2,
measured with this code: a phase that must run at least 11 steps (the previous rule, patience
10, last iterate) drifts away from the M-step's library and the run ends at K = 3, boundary
F1 0.20, tempered evidence 124.0; with patience 3 it ends at K = 4, F1 0.92, evidence 213.5
(best iterate; the last iterate gives K = 4, F1 0.94, evidence 75.6).  Adam's first steps from
an M-step's library can also overshoot, hence the phase's best iterate.)
The ``"annealed"`` start lowers the temperature over the first phases (ProbS's schedule, one
factor per phase).
"""

from __future__ import annotations

import dataclasses
import math

import torch

from pgm.progress import progress

DTYPE = torch.float64
#: relative rise of the objective over the last ``PATIENCE`` steps below which a phase ends
PHASE_TOL = 1e-4
PATIENCE = 3
#: (phase, primitive) pairs per block of :func:`_phase_gradients`
_BLOCK = 1 << 14


def fit_svi(algo, ctx):
    """``ProbS("svi").fit``'s work: the run from ``algo.init``; with ``"auto"`` one run from each
    of ProbS's AUTO_STARTS, and the highest objective is kept.

    The starts are not raced as ProbS's are (:func:`pgm.inference.probs_race.race`): an SVI run
    ends as soon as its MAP repeats after the temperature schedule, so no start ever reaches
    the race's settled state before it has finished, and a MAP that repeats during the schedule
    is at a different temperature from the other starts' objectives (comparing those stopped
    the annealed start while it was still annealing)."""
    from .probs import AUTO_STARTS

    if algo.svi_steps < 1:
        from pgm.errors import ConfigError

        raise ConfigError("svi_steps must be at least 1")
    from .tasks import single_thread

    starts = AUTO_STARTS if isinstance(algo.init, str) and algo.init == "auto" else (algo.init,)
    with single_thread():  # many mid-sized ops per step: extra threads mostly synchronise
        pairs = _PairGroups(ctx.demos, ctx.graphs, algo._ti_mode() == "offset", ctx.offset_scale)
        runs = [_svi_run(algo, ctx, s, pairs) for s in starts]
    best = max(runs, key=lambda r: r.objective)
    alternatives = tuple({"start": r.start, "objective": r.objective, "n_primitives": r.n_primitives,
                          "n_iter": r.n_iter, "converged": r.converged, "pruned": False}
                         for r in runs)
    return dataclasses.replace(best, alternatives=alternatives if len(runs) > 1 else ())


def _svi_run(algo, ctx, start, pairs):
    """SVI phases from one start, each followed by an E-step and, unless it ends the run, by
    G-means on its MAP segments; the run ends (``converged``) when the MAP segmentation repeats
    after the start's temperature schedule, or after ``max_iter`` phases."""
    from .probs import ProbSResult, _relabel_library

    generator = torch.Generator().manual_seed(algo.seed)
    library, schedule = algo._first_library(ctx, start, generator)
    name = start if isinstance(start, str) else "given"
    history, prev, converged = [], None, False
    maps, alphas, ll, obj, phase = [], [], float("nan"), float("nan"), 0
    for phase in range(1, algo.max_iter + 1):
        kappa = ctx.kappa * (schedule[phase - 1] if phase <= len(schedule) else 1.0)
        library = svi_phase(algo, ctx, library, kappa, history, phase, pairs)
        alphas, maps, ll, obj = algo._e_step(ctx.demos, ctx.graphs, library, ctx.offset_scale, kappa)
        keys = ([tuple(m[0].tolist()) for m in maps], len(library))
        if keys == prev and phase > len(schedule):
            converged = True
            break
        prev = keys
        if phase < algo.max_iter:
            library = _gmeans_library(algo, ctx, alphas, maps, generator)
    library, segs = _relabel_library(library, [m[1] for m in maps])
    return ProbSResult(library, segs, history, ll, alphas, "svi", converged, phase, obj, name)


def _gmeans_library(algo, ctx, alphas, maps, generator):
    """Between phases: ProbS's M-step from the phase's E-step — G-means on the MAP segments'
    projections (warm-started from the MAP labels, primitives with fewer than ``min_support``
    MAP segments dropped) decides K, and the weighted EM-GMM initialised from those labels gives
    the next phase's starting point."""
    data = ctx.data
    alpha = torch.cat(alphas)
    rows = torch.cat([data.offset[i] + m[0] for i, m in enumerate(maps)])
    labels = torch.cat([torch.tensor([k for (_, _, k) in m[1]], dtype=torch.long) for m in maps])
    library, _ = algo._m_step(data, alpha, rows, labels, ctx.basis, ctx.floor, generator)
    return library


# ---------------------------------------------------------------------------------------------
# the gradient of the tempered evidence in closed form (Fisher's identity)
# ---------------------------------------------------------------------------------------------

class _PairGroups:
    """Every (segment, sample) pair of the demonstrations as a sparse matrix from segments to the
    distinct segment phases, built once per fit.

    Sample ``b + m`` of a segment with denominator ``d = end - start`` has the phase ``m / d``
    (:func:`pgm.promp.pair_phase`); ``z`` are the distinct phases.  Per pair the features are
    ``[1, y, y_i y_j for (i, j), j <= i]`` (``F0 = 1 + D + E``) with ``y = x_t - x_b`` in the
    ``"offset"`` mode (``b`` the segment's first sample), else ``x_t``.  ``A`` is the
    ``(P F0, S)`` CSR matrix with the feature ``f`` of a pair of segment ``s`` at phase ``u`` in
    row ``u F0 + f``, column ``s`` (no two pairs of one segment share a phase), ``At`` its
    transpose: the expected statistics per phase are ``A @ weights`` and the segment tables
    ``At @ coefficients`` — one sparse product each, no loop over segments or phases.
    Segments are numbered in graph order, the graphs one after the other."""

    def __init__(self, demos, graphs, offset: bool, offset_scale=None):
        import warnings

        from pgm.likelihood import _tril_entries
        from pgm.promp import pair_phase, segment_pairs

        D = demos[0].shape[1]
        self.D, self.offset = D, offset
        self.ent = _tril_entries(D)
        E = len(self.ent)
        self.F0 = 1 + D + E
        self.ei = torch.tensor([i for i, _ in self.ent])
        self.ej = torch.tensor([j for _, j in self.ent])
        X = torch.cat([x.to(DTYPE) for x in demos])
        xoff = torch.tensor([0] + [x.shape[0] for x in demos[:-1]]).cumsum(0).tolist()
        start = torch.cat([g.starts + o for g, o in zip(graphs, xoff)])
        den = torch.cat([g.ends - g.starts for g in graphs])
        length = torch.cat([g.lengths for g in graphs])
        self.n_segments = [g.n_segments for g in graphs]
        S = int(length.numel())
        seg, m = segment_pairs(length)                           # every pair, segment order
        self.z, u = torch.unique(pair_phase(m, den[seg]), return_inverse=True)
        b = start[seg]
        y = X.index_select(0, b + m)
        if offset:
            y = y - X.index_select(0, b)
        feats = torch.cat([torch.ones(y.shape[0], 1, dtype=DTYPE), y, y[:, self.ei] * y[:, self.ej]], 1)
        P = self.z.numel()

        def csr(width, values):  # (P width, S) and its transpose: pair feature f at row u width + f
            rows = (u[:, None] * width + torch.arange(width)).reshape(-1)
            cols = seg[:, None].expand(-1, width).reshape(-1)
            coo = torch.sparse_coo_tensor(torch.stack([rows, cols]), values.reshape(-1), (P * width, S))
            return coo.coalesce().to_sparse_csr(), coo.t().coalesce().to_sparse_csr()

        with warnings.catch_warnings():  # "sparse CSR support is in beta"
            warnings.simplefilter("ignore")
            self.A, self.At = csr(self.F0, feats)                  # [1, y, yy] per pair
            if offset:
                self.Y, self.Yt = csr(D, y)                        # y per pair
                self.C, self.Ct = csr(1, torch.ones(y.shape[0], dtype=DTYPE))  # 1 per pair
        self._features = {}
        self.log_scale = None
        if offset:  # log|S| of the offset prior per segment (pgm.likelihood's)
            from pgm.likelihood import _log_offset_scale

            self.log_scale = torch.cat([_log_offset_scale(x, offset_scale, D).expand(g.n_segments)
                                        for x, g in zip(demos, graphs)])[:, None]

    def features(self, basis):
        """``(phi (P, B), phi_a phi_b for a <= b (P, B (B + 1) / 2), a, b)`` of the distinct
        phases (kept per basis)."""
        if basis not in self._features:
            phi = basis.basis(self.z).to(DTYPE).contiguous()
            iu, ju = torch.triu_indices(phi.shape[1], phi.shape[1])
            self._features[basis] = (phi, (phi[:, iu] * phi[:, ju]).contiguous(), iu, ju)
        return self._features[basis]

    def evidence_terms(self, tab):
        """The segment tables and, with offsets, the offset posteriors, from the ``(P, F, K)``
        phase statistics (with precisions) of :func:`pgm.likelihood._phase_stats` at ``z``:
        ``(tables, v, H^{-1})``.  ``tables``: per graph the ``(|A|, K)`` segment
        log-likelihoods of :func:`pgm.likelihood.segment_log_likelihood` (the Gaussian sums
        expanded into one sparse product of the pair features with per-phase coefficients;
        equal to it up to rounding, tested); ``v`` ``(S, K, D)`` and ``H^{-1}`` ``(S, K, E)``:
        the offset posterior ``N(v, H^{-1})`` of every segment and primitive in the broad-prior
        limit, ``H = sum_t C_t^{-1}``, ``v = H^{-1} sum_t C_t^{-1} (y_t - mu_t)`` (``None``
        without offsets)."""
        D, E, F0 = self.D, len(self.ent), self.F0
        P, K = tab.shape[0], tab.shape[2]
        mu, logdet, prec = tab[:, :D], tab[:, D + E], tab[:, D + E + 1:]   # (P, D, K), (P, K), (P, E, K)
        Pm = [[prec[:, self.ent.index((max(i, j), min(i, j)))] for j in range(D)] for i in range(D)]
        pmu = torch.stack([sum(Pm[i][j] * mu[:, j] for j in range(D)) for i in range(D)], 1)  # (P, D, K)
        half = torch.tensor([0.5 if i == j else 1.0 for i, j in self.ent], dtype=DTYPE)[:, None]
        # coefficients per phase and feature [1, y, yy] of the table
        table = torch.cat([-(logdet + 0.5 * (mu * pmu).sum(1))[:, None], pmu, -half * prec], 1)  # (P, F0, K)
        ll = self.At @ table.reshape(P * F0, K)                    # (S, K)
        v = Hinv = None
        if self.offset:
            HM = self.Ct @ torch.cat([prec.reshape(P, E * K), pmu.reshape(P, D * K)], 1)
            H = HM[:, :E * K].reshape(-1, E, K)                    # sum_t P_t
            Wy = torch.stack([torch.stack([Pm[i][j] for i in range(D)], 1) for j in range(D)], 1)  # (P, j, i, K)
            h = (self.Yt @ Wy.reshape(P * D, D * K)).reshape(-1, D, K) - HM[:, E * K:].reshape(-1, D, K)
            hk = h.transpose(1, 2)                                 # (S, K, D)
            v, Hinv, quad, logdet_h = _offset_posterior(H, hk, self.ent, D)
            ll = ll + 0.5 * quad - 0.5 * logdet_h - self.log_scale
        return list(torch.split(ll, self.n_segments)), v, Hinv

    def statistics(self, W, v=None, Hinv=None):
        """Expected sufficient statistics per distinct phase: ``(P, K, 1 + D + E)`` holding
        ``sum w``, ``sum w e`` and ``sum w (e e^T + H^{-1})`` (entries ``(i, j), j <= i``) over
        the pairs of that phase, ``w`` the pair's segment weight ``W`` ``(S, K)`` and
        ``e = y - v`` (``v = 0``, no ``H^{-1}`` term, without offsets)."""
        D, E, F0 = self.D, len(self.ent), self.F0
        P, K = self.z.numel(), W.shape[1]
        if v is None:
            return (self.A @ W).reshape(P, F0, K).transpose(1, 2)
        wv = W[:, :, None] * v                                     # (S, K, D)
        wc = W[:, :, None] * (v[..., self.ei] * v[..., self.ej] + Hinv)  # (S, K, E)
        base = (self.A @ W).reshape(P, F0, K).transpose(1, 2)      # (P, K, F0): [sum w, sum w y, sum w yy]
        cross = (self.Y @ wv.reshape(-1, K * D)).reshape(P, D, K, D)  # [u, i, k, j] = sum w v_j y_i
        sv = self.C @ torch.cat([wv.reshape(-1, K * D), wc.reshape(-1, K * E)], 1)
        s_wv = sv[:, :K * D].reshape(P, K, D)                      # sum w v
        s_wc = sv[:, K * D:].reshape(P, K, E)                      # sum w (v v^T + H^{-1})
        s1 = base[..., 1:1 + D] - s_wv
        s2 = base[..., 1 + D:] + s_wc - cross[:, self.ei, :, self.ej].permute(1, 2, 0) \
            - cross[:, self.ej, :, self.ei].permute(1, 2, 0)              # (E, P, K) -> (P, K, E)
        return torch.cat([base[..., :1], s1, s2], -1)


def _offset_posterior(H, hk, ent, D):
    """``(v = H^{-1} h (S, K, D), H^{-1} entries (S, K, E), h^T H^{-1} h, log|H|)`` of the
    offset precisions ``H`` (entries ``(S, E, K)``) and ``h`` ``(S, K, D)``: the closed-form
    Cholesky per entry (:func:`pgm.linalg.cholesky_entries`, as :mod:`pgm.likelihood` factors
    them), the jittered batched factor only where one is not numerically positive definite."""
    from pgm.linalg import cholesky, inverse_factor_entries

    c = {e: H[:, n] for n, e in enumerate(ent)}                   # (S, K) each
    L, U = inverse_factor_entries(c, D, lambda full: cholesky(full, "an offset precision", jitter=1e-12,
                                                              max_jitter=1e-2))
    h = [hk[..., d] for d in range(D)]
    w = [sum(U[(i, j)] * h[j] for j in range(i + 1)) for i in range(D)]          # L^{-1} h
    hinv = {(i, j): sum(U[(m, i)] * U[(m, j)] for m in range(i, D)) for i, j in ent}  # U^T U, j <= i
    full = [[hinv[(max(i, j), min(i, j))] for j in range(D)] for i in range(D)]
    v = torch.stack([sum(full[i][j] * h[j] for j in range(D)) for i in range(D)], -1)
    quad = sum(t * t for t in w)
    logdet = 2.0 * sum(torch.log(L[(i, i)]) for i in range(D))
    return v, torch.stack([hinv[e] for e in ent], -1), quad, logdet


def _phase_gradients(pairs, tab, stats):
    """The gradient of ``Q = sum_{phase, k} E[sum_t log N(e_t | mu_k(z), C_k(z))]`` (the
    expected complete log-likelihood under the statistics of :meth:`_PairGroups.statistics`)
    with respect to each phase's mean and covariance: ``(dQ/dmu (P, K, D), dQ/dC (P, K, E))``,
    the latter as the entries ``(i, j), j <= i`` of the symmetric matrix.

    Per phase and primitive, with ``M = sum w E[(e - mu)(e - mu)^T]`` and ``P = C^{-1}``:
    ``dQ/dmu = P (sum w e - (sum w) mu)`` and ``dQ/dC = (P M P - (sum w) P) / 2``, one entry
    at a time over all (phase, primitive) pairs.  ``tab``: the ``(P, F, K)`` phase statistics
    (with precisions) at the current library."""
    D, E = pairs.D, len(pairs.ent)
    ent = pairs.ent
    f = tab.permute(1, 0, 2).contiguous()                          # (F, P, K)
    st = stats.permute(2, 0, 1).contiguous()                       # (1 + D + E, P, K)

    def sym(i, j):
        return ent.index((max(i, j), min(i, j)))

    prec = [[f[D + E + 1 + sym(i, j)] for j in range(D)] for i in range(D)]
    mu = [f[d] for d in range(D)]
    W, s1 = st[0], [st[1 + d] for d in range(D)]
    c = [s1[d] - W * mu[d] for d in range(D)]                      # sum w (e - mu)
    M = {(i, j): st[1 + D + sym(i, j)] - s1[i] * mu[j] - mu[i] * c[j] for i, j in ent}
    M = [[M[(max(i, j), min(i, j))] for j in range(D)] for i in range(D)]
    A = [[sum(prec[i][m] * M[m][k] for m in range(D)) for k in range(D)] for i in range(D)]  # P M
    g_cov = torch.stack([0.5 * (sum(A[i][m] * prec[m][j] for m in range(D)) - W * prec[i][j]) for i, j in ent], -1)
    g_mu = torch.stack([sum(prec[i][j] * c[j] for j in range(D)) for i in range(D)], -1)
    return g_mu, g_cov


def _library_gradients(pairs, basis, g_mu, g_cov):
    """Chain :func:`_phase_gradients` to the library's tensors (``mu_k(z) = Phi_z w_k``,
    ``C_k(z) = Phi_z Sigma_k Phi_z^T + diag(obs_k)``, DoF-major weights):
    ``(dQ/dmean_w (K, D B), dQ/dcov_w (K, D B, D B), dQ/dobs (K, D))`` — matrix products with
    the basis features of the distinct phases (``phi_a phi_b``, ``a <= b``, for the covariance)."""
    D = pairs.D
    phi, outer, iu, ju = pairs.features(basis)
    P, B = phi.shape
    K = g_mu.shape[1]
    g_w = (phi.T @ g_mu.reshape(P, K * D)).reshape(B, K, D).permute(1, 2, 0).reshape(K, D * B)
    ge = g_cov.reshape(P, -1)                                     # (P, K E) symmetric entries
    half = (ge.T @ outer).reshape(K, len(pairs.ent), -1)          # (K, E, B (B + 1) / 2)
    T = torch.zeros(K, len(pairs.ent), B, B, dtype=DTYPE)
    T[..., iu, ju] = half
    T[..., ju, iu] = half
    full = torch.zeros(K, D, D, B, B, dtype=DTYPE)
    full[:, pairs.ei, pairs.ej] = T
    full[:, pairs.ej, pairs.ei] = T.transpose(-1, -2)
    g_sigma = full.permute(0, 1, 3, 2, 4).reshape(K, D * B, D * B)
    g_obs = g_cov[..., [pairs.ent.index((d, d)) for d in range(D)]].sum(0)
    return g_w, g_sigma, g_obs


#: the library's tensors, their constraints (Pyro's parameterisation: Adam moves the unconstrained values)
_PARAMS = ("mu", "scale_tril", "obs_var", "weights")


def _constraints():
    from torch.distributions import constraints

    return {"mu": constraints.real, "scale_tril": constraints.lower_cholesky,
            "obs_var": constraints.positive, "weights": constraints.simplex}


def _promps(basis, val):
    from pgm.promp import ProMP

    L = val["scale_tril"]
    return tuple(ProMP(basis, val["mu"][k], L[k] @ L[k].T, torch.diag(val["obs_var"][k])) for k in range(L.shape[0]))


def tempered_evidence_surrogate(pairs, ctx, basis, val, kappa):
    """``(objective, Q)`` at the library ``val`` (a dict of the tensors named in
    :data:`_PARAMS`, possibly requiring grad): the tempered evidence ``Σ_τ log Z_κ(τ)`` (a
    float) and a differentiable surrogate ``Q`` whose gradient equals the evidence's at ``val``.

    By Fisher's identity the gradient of ``log Z_κ`` is the posterior expectation of the
    gradient of the complete log-likelihood: with the segment marginals ``α_s`` and the
    per-segment responsibilities ``r_sk`` (both at ``val``, from the exact DP, no autograd
    through it), ``Q = Σ_s Σ_k α_s r_sk (ℓ̃_sk / κ + log λ_k)`` where ``ℓ̃_sk`` is the expected
    per-sample Gaussian log-likelihood of segment ``s`` under primitive ``k`` (the offset, with
    ``"offset"`` translation invariance, at its posterior ``N(v, H^{-1})``).  Summed by phase,
    ``Q`` depends on the library only through the per-phase statistics of the union of the
    segments' phases, so its gradient costs one differentiable pass over the distinct phases
    instead of one over every (segment, sample, primitive) triple and the DP.  Tested against
    autograd through :class:`pgm.models.segmentation.SegmentedTrajectory`."""
    from pgm.likelihood import _library_pack, _phase_stats
    from pgm.models.segmentation import segment_log_factors, segment_marginals
    from pgm.promp import Library

    with torch.no_grad():
        fixed = Library(_promps(basis, {n: t.detach() for n, t in val.items()}), val["weights"].detach())
        K = len(fixed)
        tab = _phase_stats(_library_pack(fixed.promps), pairs.D, pairs.z, precision=True).reshape(pairs.z.numel(), -1, K)
        tables, v, Hinv = pairs.evidence_terms(tab)
        log_w = torch.log(fixed.weights)
        objective, weights = 0.0, []
        for g, table in zip(ctx.graphs, tables):
            logits = table / kappa + log_w
            alpha, log_z = segment_marginals(g, segment_log_factors(g, table / kappa, log_w))
            objective += float(log_z + g.log_prior_constant)
            weights.append(alpha[:, None] * torch.softmax(logits, -1))
        weights = torch.cat(weights)
        counts = weights.sum(0)                                  # Σ_s α_s r_sk
        w = weights / kappa
        stats = pairs.statistics(w, v, Hinv)
        step = max(1, _BLOCK // K)  # blocks of phases: the entry-wise products stay in cache
        grads = [_phase_gradients(pairs, tab[a:a + step], stats[a:a + step]) for a in range(0, stats.shape[0], step)]
        g_w, g_sigma, g_obs = _library_gradients(pairs, basis, torch.cat([g for g, _ in grads]),
                                                 torch.cat([g for _, g in grads]))
    L = val["scale_tril"]
    q = (g_w * val["mu"]).sum() + (g_sigma * (L @ L.transpose(-1, -2))).sum() + (g_obs * val["obs_var"]).sum() \
        + (counts * torch.log(val["weights"])).sum()
    return objective, q


class _Adam:
    """Adam (Kingma & Ba) with ``torch.optim.Adam``'s defaults and update (betas 0.9, 0.999,
    eps 1e-8, bias-corrected; what ``pyro.optim.Adam`` runs), on plain tensors: constructing
    ``torch.optim.Adam`` imports ``torch._dynamo``, several seconds per process."""

    def __init__(self, params, lr, betas=(0.9, 0.999), eps=1e-8):
        self.params, self.lr, self.betas, self.eps, self.t = params, lr, betas, eps, 0
        self.m = [torch.zeros_like(p) for p in params]
        self.v = [torch.zeros_like(p) for p in params]

    @torch.no_grad()
    def step(self, grads):
        b1, b2 = self.betas
        self.t += 1
        for p, g, m, v in zip(self.params, grads, self.m, self.v):
            m.lerp_(g, 1 - b1)
            v.mul_(b2).addcmul_(g, g, value=1 - b2)
            denom = (v.sqrt() / math.sqrt(1 - b2 ** self.t)).add_(self.eps)
            p.addcdiv_(m, denom, value=-self.lr / (1 - b1 ** self.t))


def svi_phase(algo, ctx, library, kappa, history, phase, pairs=None):
    """Up to ``algo.svi_steps`` evaluations of Σ_τ log Z_κ(τ) and its gradient, with an Adam
    step (rate ``algo.svi_lr``) between consecutive ones, from
    ``library``, on the parameterisation of Pyro's ``pyro.param`` s (unconstrained means,
    Cholesky factors through ``LowerCholeskyTransform``, log noise variances, softmax mixing
    weights); every step is the exact full-batch gradient (:func:`tempered_evidence_surrogate`).
    Appends one history record per evaluation (the objective before each step, and after the
    last) and returns the library of the highest objective; the phase ends early when the
    highest objective has not risen by ``PHASE_TOL`` (relative) over the last ``PATIENCE``
    evaluations.  ``pairs``: the :class:`_PairGroups` of ``ctx`` (built when not given)."""
    from torch.distributions import transform_to

    from pgm.linalg import cholesky
    from pgm.promp import Library

    if pairs is None:
        pairs = _PairGroups(ctx.demos, ctx.graphs, algo._ti_mode() == "offset", ctx.offset_scale)
    basis = library[0].basis
    cons = _constraints()
    start = {"mu": torch.stack([p.mean_w for p in library.promps]),
             "scale_tril": cholesky(torch.stack([p.cov_w for p in library.promps]), "cov_w"),
             "obs_var": torch.stack([p.obs_cov.diagonal() for p in library.promps]),
             "weights": library.weights}
    raw = {n: transform_to(cons[n]).inv(start[n]).detach().clone().requires_grad_() for n in _PARAMS}
    opt = _Adam([raw[n] for n in _PARAMS], lr=algo.svi_lr)
    scale = float(sum(x.shape[0] for x in ctx.demos))

    def values():
        return {n: transform_to(cons[n])(raw[n]) for n in _PARAMS}

    objs, first, best = [], len(history), None
    for step in progress(range(1, algo.svi_steps + 1), desc=f"SVI phase {phase}"):
        objective, q = tempered_evidence_surrogate(pairs, ctx, basis, values(), kappa)
        if best is None or objective > best[0]:
            best = (objective, {n: t.detach().clone() for n, t in raw.items()})
        objs.append(objective)
        history.append({"iteration": first + step, "phase": phase, "n_primitives": len(library),
                        "objective": objective, "temperature": kappa, "log_likelihood": float("nan"),
                        "active_transitions": float("nan"), "changed": True})
        if len(objs) > PATIENCE and max(objs[-PATIENCE:]) - max(objs[:-PATIENCE]) <= PHASE_TOL * abs(best[0]):
            break  # no rise over the last PATIENCE steps
        if step == algo.svi_steps:
            break  # the last evaluation scores the last Adam step
        opt.step(torch.autograd.grad(-q / scale, [raw[n] for n in _PARAMS]))
    with torch.no_grad():
        val = {n: transform_to(cons[n])(best[1][n]) for n in _PARAMS}
        return Library(_promps(basis, val), val["weights"])
