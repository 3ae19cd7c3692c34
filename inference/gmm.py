"""Weighted EM for Gaussian mixtures (eq. 3.25) with covariance regularisation.

ProbS fits its primitive library in weight space: every candidate segment ``s`` of every
demonstration is projected to ``w = v(s)`` (eq. 3.22) and carries the E-step weight ``α_w``.
The M-step maximises ``Q_W = Σ_w α_w Σ_k β_kw log λ_k N(w | μ_k, Σ_k)`` (eq. 3.25), which is an
EM for a Gaussian mixture whose sufficient statistics are weighted by ``α_w``:

    λ_k = Σ α β / Σ α,   μ_k = Σ α β w / Σ α β,   Σ_k = (Σ α β (w-μ)(w-μ)ᵀ + ρ I) / Σ α β.

The ``ρ I`` term is the covariance regularisation: it is the MAP estimate under the fixed prior
``p(Σ_k) ∝ exp(-½ ρ tr Σ_k⁻¹)``, so the iteration increases the *penalised* weighted
log-likelihood monotonically (that is what :attr:`GMMResult.history` records).  ``ρ`` is
scale-aware: ``cov_reg`` times the average per-dimension variance of the (weighted) data, so the
same default works for data in metres or millimetres.

Everything is float64 and batched over samples and components (no Python loop over samples).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from pgm.errors import DataError
from pgm.history import History
from pgm.linalg import cholesky

_LOG_2PI = math.log(2.0 * math.pi)


def _chol(cov: torch.Tensor) -> torch.Tensor:
    """Cholesky factors of the mixture's covariances (:func:`pgm.linalg.cholesky`, jitter from
    1e-12 up to 1 times the mean diagonal where one is not numerically PD)."""
    return cholesky(cov, "covariance matrix", jitter=1e-12, max_jitter=1.0)


#: numbers of one (K, n, P) block of the batched computations: memory stays bounded for any N
CHUNK_ELEMENTS = 1 << 22


def _row_chunks(n: int, k: int, p: int):
    step = max(1, CHUNK_ELEMENTS // max(1, k * p))
    return [(a, min(n, a + step)) for a in range(0, n, step)] or [(0, 0)]


def gaussian_log_prob(x: torch.Tensor, means: torch.Tensor, covs: torch.Tensor, chol=None) -> torch.Tensor:
    """``log N(x_n | μ_k, Σ_k)`` for x (N, P), means (K, P), covs (K, P, P) -> (N, K).

    Rows are processed in blocks of :data:`CHUNK_ELEMENTS` numbers per (K, n, P) block, so the
    memory does not grow with K·N·P.  ``chol``: the covariances' Cholesky factors if known."""
    L = _chol(covs) if chol is None else chol  # (K, P, P)
    logdet = 2.0 * torch.log(L.diagonal(dim1=-2, dim2=-1)).sum(-1)  # (K,)
    p = x.shape[-1]
    out = torch.empty(x.shape[0], means.shape[0], dtype=torch.promote_types(x.dtype, L.dtype))
    for a, b in _row_chunks(x.shape[0], means.shape[0], p):
        diff = x[None, a:b, :] - means[:, None, :]  # (K, n, P)
        sol = torch.linalg.solve_triangular(L, diff.transpose(-1, -2), upper=False)  # (K, P, n)
        maha = (sol * sol).sum(-2)  # (K, n)
        out[a:b] = (-0.5 * (maha + logdet[:, None] + p * _LOG_2PI)).T
    return out


@dataclass(frozen=True)
class GaussianMixture:
    """A Gaussian mixture in weight space: ``weights (K,)``, ``means (K, P)``, ``covs (K, P, P)``."""

    weights: torch.Tensor
    means: torch.Tensor
    covs: torch.Tensor

    @property
    def n_components(self) -> int:
        return int(self.weights.shape[0])

    def component_log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """``log λ_k + log N(x_n | μ_k, Σ_k)`` -> (N, K)."""
        return torch.log(self.weights)[None, :] + gaussian_log_prob(x, self.means, self.covs)

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """Mixture log density (eq. 3.24) of each row of x -> (N,)."""
        return torch.logsumexp(self.component_log_prob(x), dim=-1)

    def responsibilities(self, x: torch.Tensor) -> torch.Tensor:
        """``β_kw = p(k | w)`` -> (N, K)."""
        lp = self.component_log_prob(x)
        return torch.exp(lp - torch.logsumexp(lp, dim=-1, keepdim=True))

    def predict(self, x: torch.Tensor) -> torch.Tensor:
        """Most responsible component per row -> long (N,)."""
        return self.component_log_prob(x).argmax(-1)


@dataclass(frozen=True)
class GMMResult:
    """Result of :func:`fit_weighted_gmm`.

    ``mixture``: the fitted :class:`GaussianMixture`; ``responsibilities`` (N, K);
    ``log_likelihood``: the final weighted log-likelihood ``Σ_w α_w log p(w | Θ)``;
    ``history``: a :class:`pgm.history.History`, per iteration ``iteration`` and
    ``log_likelihood``, the penalised weighted log-likelihood (non-decreasing);
    ``n_iter``; ``converged``; ``kept``: indices (into the initial components) that survived.
    """

    mixture: GaussianMixture
    responsibilities: torch.Tensor
    log_likelihood: float
    history: History = field(default_factory=History)
    n_iter: int = 0
    converged: bool = False
    kept: torch.Tensor | None = None


def regularisation_scale(x: torch.Tensor, sample_weight: torch.Tensor | None = None) -> float:
    """Average per-dimension weighted variance of x (N, P): the unit of ``cov_reg``."""
    w = torch.ones(x.shape[0], dtype=x.dtype) if sample_weight is None else sample_weight
    w = w / w.sum()
    mean = (w[:, None] * x).sum(0)
    var = (w[:, None] * (x - mean) ** 2).sum(0).mean()
    return float(var) if float(var) > 0 else 1.0


def _check(x: torch.Tensor, sample_weight):
    if x.ndim != 2 or x.shape[0] == 0:
        raise DataError(f"expected a non-empty (N, P) array of samples, got shape {tuple(x.shape)}")
    x = x.to(torch.float64)
    if not bool(torch.isfinite(x).all()):
        raise DataError("samples contain NaN or infinite values")
    if sample_weight is None:
        w = torch.ones(x.shape[0], dtype=torch.float64)
    else:
        w = torch.as_tensor(sample_weight, dtype=torch.float64)
        if w.shape != (x.shape[0],):
            raise DataError(f"sample_weight has shape {tuple(w.shape)}, expected ({x.shape[0]},)")
        if not bool(torch.isfinite(w).all()) or bool((w < 0).any()) or float(w.sum()) <= 0:
            raise DataError("sample weights must be finite, non-negative and not all zero")
    return x, w


def m_step(x: torch.Tensor, sample_weight: torch.Tensor, resp: torch.Tensor, rho: float,
           min_weight: float = 1e-8) -> tuple[GaussianMixture, torch.Tensor]:
    """The weighted M-step of eq. 3.25 given responsibilities (N, K).

    Components whose total weight ``Σ α β`` falls below ``min_weight`` times the total are
    dropped; returns the mixture and the indices of the kept components.
    """
    ab = sample_weight[:, None] * resp  # (N, K)
    nk = ab.sum(0)  # (K,)
    keep = torch.nonzero(nk > min_weight * sample_weight.sum()).flatten()
    ab, nk = ab[:, keep], nk[keep]
    means = (ab.T @ x) / nk[:, None]
    scatter = _weighted_scatter(x, ab.T.contiguous(), means)
    eye = torch.eye(x.shape[1], dtype=x.dtype)
    covs = (scatter + rho * eye) / nk[:, None, None]
    covs = 0.5 * (covs + covs.transpose(-1, -2))
    weights = nk / nk.sum()
    return GaussianMixture(weights, means, covs), keep


def _weighted_scatter(x: torch.Tensor, abT: torch.Tensor, means: torch.Tensor) -> torch.Tensor:
    """``Σ_n αβ_kn (x_n - μ_k)(x_n - μ_k)ᵀ`` ``(K, P, P)`` from the weights ``abT`` ``(K, N)``.

    Per component, over the samples whose weight is not exactly zero (responsibilities
    underflow to 0 for most (sample, component) pairs of well-separated components: about
    half of them in ProbS's M-steps on the letters), as one matrix product each; a zero
    weight adds exactly nothing to the sum, so this is the batched product over all samples
    with the zero terms left out.  Memory: one ``(n_k, P)`` block per component."""
    P = x.shape[1]
    scatter = torch.empty(means.shape[0], P, P, dtype=x.dtype)
    nz = abT != 0
    for k in range(means.shape[0]):  # K <= a few dozen; each a (P, n_k) @ (n_k, P) product
        rows = torch.nonzero(nz[k]).flatten()
        diff = x.index_select(0, rows) - means[k]
        torch.mm((diff * abT[k].index_select(0, rows)[:, None]).T, diff, out=scatter[k])
    return scatter


def _penalised(mix: GaussianMixture, x, w, rho) -> tuple[float, float]:
    ll = float((w * mix.log_prob(x)).sum())
    # log prior of each Σ_k: -½ ρ tr Σ_k⁻¹
    inv_tr = torch.cholesky_inverse(_chol(mix.covs)).diagonal(dim1=-2, dim2=-1).sum(-1)
    return ll, ll - 0.5 * rho * float(inv_tr.sum())


def fit_weighted_gmm(
    x: torch.Tensor,
    sample_weight: torch.Tensor | None = None,
    *,
    labels: torch.Tensor | None = None,
    init: GaussianMixture | None = None,
    n_components: int | None = None,
    cov_reg: float = 1e-3,
    max_iter: int = 200,
    tol: float = 1e-8,
    generator: torch.Generator | None = None,
) -> GMMResult:
    """Weighted EM for a Gaussian mixture (eq. 3.25).

    Parameters
    ----------
    x: (N, P) samples (projected segments w).
    sample_weight: (N,) non-negative weights α_w (default all ones).
    labels: (N,) initial hard labels (e.g. from G-means); the first step is an M-step on them.
        Labels < 0 mark samples without a label (they get no weight in that first M-step).
    init: an initial mixture (the first step is then an E-step).  One of ``labels``, ``init``,
        ``n_components`` must be given; ``n_components`` initialises with k-means++ seeds drawn
        from ``generator`` (``None``: a fresh generator seeded 0, never torch's global state).
    cov_reg: covariance regularisation, relative to the average per-dimension variance of x.
    max_iter, tol: stop when the relative change of the penalised objective is below ``tol``.

    Returns a :class:`GMMResult`.  Components that lose all their weight are dropped.
    """
    x, w = _check(x, sample_weight)
    rho = cov_reg * regularisation_scale(x, w)
    kept = None
    if init is not None:
        mix = init
        kept = torch.arange(mix.n_components)
    elif labels is not None:
        labels = torch.as_tensor(labels, dtype=torch.long)
        if labels.shape != (x.shape[0],):
            raise DataError(f"labels have shape {tuple(labels.shape)}, expected ({x.shape[0]},)")
        k = int(labels.max()) + 1
        if k <= 0:
            raise DataError("no sample has a label")
        resp = torch.zeros(x.shape[0], k, dtype=torch.float64)
        lab = labels >= 0
        resp[lab, labels[lab]] = 1.0
        mix, kept = m_step(x, w, resp, rho)
    elif n_components is not None:
        from .gmeans import kmeans

        centers, lab = kmeans(x, n_components, sample_weight=w, generator=generator)
        resp = torch.nn.functional.one_hot(lab, centers.shape[0]).to(torch.float64)
        mix, kept = m_step(x, w, resp, rho)
    else:
        raise DataError("fit_weighted_gmm needs labels, init or n_components")

    history = []
    converged = False
    it = 0
    prev = -math.inf
    # one Cholesky factorisation and one density evaluation per iteration: the log densities
    # of the current mixture give both its (penalised) log-likelihood and the next E-step
    lp, lse, _ = _evaluate(mix, x, w, rho)
    for it in range(1, max_iter + 1):
        resp = torch.exp(lp - lse[:, None])
        mix, keep = m_step(x, w, resp, rho)
        kept = kept[keep]
        lp, lse, pen = _evaluate(mix, x, w, rho)
        history.append({"iteration": it, "log_likelihood": pen})
        if math.isfinite(prev) and abs(pen - prev) <= tol * max(1.0, abs(pen)):
            converged = True
            break
        prev = pen
    ll = float((w * lse).sum())
    return GMMResult(mix, torch.exp(lp - lse[:, None]), ll, History(history), it, converged, kept)


def _evaluate(mix: GaussianMixture, x, w, rho):
    """``(log λ_k N(x_n | θ_k) (N, K), their logsumexp (N,), penalised log-likelihood)``."""
    L = _chol(mix.covs)
    lp = torch.log(mix.weights)[None, :] + gaussian_log_prob(x, mix.means, mix.covs, chol=L)
    lse = torch.logsumexp(lp, dim=-1)
    inv_tr = torch.cholesky_inverse(L).diagonal(dim1=-2, dim2=-1).sum(-1)
    return lp, lse, float((w * lse).sum()) - 0.5 * rho * float(inv_tr.sum())
