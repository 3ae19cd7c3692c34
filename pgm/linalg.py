"""Cholesky factors for the whole project: one factorisation, with jitter where it is needed.

Every Cholesky factor pgm computes (ProMP weight and via-point covariances, ridge Gram
matrices, the per-step covariances of eq. 3.2, the offset integral of the segment table, the
weight-space Gaussians of the EM-GMM) comes from :func:`cholesky`.  Like LAPACK it reads
only the lower triangle of its input; a batch of small matrices (at most :data:`SMALL` rows) is
factorised in closed form one entry at a time (:func:`cholesky_entries`, vectorised over the
batch, much faster than one LAPACK call per matrix), larger ones by LAPACK.  Matrices that are
not numerically positive definite get ``jitter * mean|diag| * I`` added, the relative jitter
growing tenfold from ``jitter`` to ``max_jitter`` until they factorise; within a batch, every
matrix gets the same relative jitter (a matrix that passes with a pivot at rounding level is
no better conditioned than its neighbours that fail).
"""

from __future__ import annotations

import torch

from .errors import DataError

__all__ = ["cholesky", "cholesky_entries", "inverse_factor_entries", "SMALL"]

#: batches of matrices with at most this many rows use the closed-form entry-wise factorisation
SMALL = 4


def cholesky_entries(c: dict, D: int):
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


def inverse_factor_entries(c: dict, D: int, factor_full):
    """``(L, U)``: the Cholesky factor of a batch of small matrices given by their lower entries
    ``c[(i, j)]`` (as :func:`cholesky_entries`) and its inverse ``U = L^{-1}`` by forward
    substitution, both as dicts of lower entries.  Where some matrix is not numerically
    positive definite, the whole batch is factored by ``factor_full`` (a function of the stacked
    ``(..., D, D)`` matrices returning their factors, e.g. a jittered :func:`cholesky`)."""
    L, ok = cholesky_entries(c, D)
    if not bool(ok.all()):
        full = torch.stack([torch.stack([c[(max(i, j), min(i, j))] for j in range(D)], -1) for i in range(D)], -2)
        Lf = factor_full(full)
        L = {(i, j): Lf[..., i, j] for i, j in c}
    U: dict = {}
    for i in range(D):
        U[(i, i)] = 1.0 / L[(i, i)]
        for j in range(i):
            t = L[(i, j)] * U[(j, j)]
            for k in range(j + 1, i):
                t = t + L[(i, k)] * U[(k, j)]
            U[(i, j)] = -t * U[(i, i)]
    return L, U


def _entrywise(a: torch.Tensor):
    """:func:`cholesky_entries` of a ``(..., D, D)`` tensor: ``(L (..., D, D), ok (...))``."""
    D = a.shape[-1]
    entries, ok = cholesky_entries({(i, j): a[..., i, j] for i in range(D) for j in range(i + 1)}, D)
    zero = torch.zeros(a.shape[:-2], dtype=a.dtype)
    L = torch.stack([torch.stack([entries[(i, j)] if j <= i else zero for j in range(D)], -1)
                     for i in range(D)], -2)
    return L, ok


def _factor(a: torch.Tensor, small: bool):
    """``(L, bad)``: the factor and a mask of the matrices that are not numerically PD."""
    if small:
        L, ok = _entrywise(a)
        return L, ~ok
    L, info = torch.linalg.cholesky_ex(a)
    return L, info != 0


def cholesky(a: torch.Tensor, what: str = "matrix", *, jitter: float = 1e-12,
             max_jitter: float = 1e-4) -> torch.Tensor:
    """Lower Cholesky factor of a (batch of) symmetric positive semi-definite matrices.

    Args:
        a: ``(..., n, n)`` tensor; only its lower triangle is read (symmetrise a matrix that
            is symmetric only up to rounding first, ``(a + a^T) / 2``, to use both halves).
        what: names the matrix in the error message.
        jitter, max_jitter: a matrix that is not numerically positive definite gets
            ``j * mean|diag| * I`` added for ``j = jitter, 10 jitter, ...`` up to
            ``max_jitter``, the first ``j`` that factorises them; when one matrix of a batch
            needs jitter every matrix of the batch gets it (the jitter is a constant of the
            factorisation, not differentiated).

    Returns:
        ``(..., n, n)`` lower-triangular factor ``L`` with ``L L^T = a`` (plus jitter).

    Raises:
        DataError: a matrix does not factorise even with ``max_jitter``.
    """
    small = a.ndim > 2 and a.shape[-1] <= SMALL
    L, bad = _factor(a, small)
    if not bool(bad.any()):
        return L
    scale = a.diagonal(dim1=-2, dim2=-1).abs().mean(-1).clamp_min(1e-300).detach()[..., None, None]
    eye = torch.eye(a.shape[-1], dtype=a.dtype)
    level = 0
    while True:
        j = jitter * 10.0 ** level
        if j > max_jitter * (1.0 + 1e-9):
            raise DataError(f"{what} is not positive semi-definite (Cholesky failed even with "
                            f"jitter {max_jitter:g} x mean diagonal)")
        L, bad = _factor(a + j * scale * eye, small)
        if not bool(bad.any()):
            return L
        level += 1
