"""Probabilistic movement primitives (ProMPs) over a phase z in [0, 1] (thesis ch. 2.1).

A ProMP is a Gaussian over basis-function weights, ``w ~ N(mean_w, cov_w)`` (eq. 2.4), with a
trajectory model ``tau_t = Phi_t w + eps_t``, ``eps_t ~ N(0, obs_cov)`` (eq. 2.1).  A
trajectory with T samples is placed on the phase grid ``z = linspace(0, 1, T)``, so one
primitive describes demonstrations of any duration.

Conventions (shared by the whole project):

* Everything is float64.
* Weights are DoF-major: ``w[d*B:(d+1)*B]`` are the B weights of DoF d, so
  ``Phi_t = kron(I_D, phi(z_t))`` has shape (D, D*B).
* Segments of a longer trajectory ``x`` are ``x[start..end]`` with an *inclusive* end index
  and phase ``z_t = (t - start) / (end - start)``.

Main entry points::

    promp = ProMP.fit(demos, n_basis=10)            # list of (T_i, D) tensors
    promp.mean(100), promp.std(100)                 # (100, D) each
    promp.sample(5, 100)                            # (5, 100, D)
    promp.log_prob(demo)                            # exact marginal of vec(tau) (eq. 2.5)
    promp.step_log_prob(demo)                       # per-step likelihoods (eq. 3.1-3.2)
    promp.condition([0.0, 1.0], y)                  # via-points, one joint solve
    W = project(demos, promp.basis)                 # ridge projections (eq. 2.3), batched
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import torch

from .errors import DataError
from .linalg import cholesky

DTYPE = torch.float64
_LOG_2PI = math.log(2.0 * math.pi)

__all__ = [
    "Basis",
    "RBFBasis",
    "VonMisesBasis",
    "basis_from_dict",
    "make_basis",
    "project",
    "project_segments",
    "ProMP",
    "Library",
]


# --------------------------------------------------------------------------------------------
# small numerical helpers
# --------------------------------------------------------------------------------------------

def _as_tensor(x, name: str) -> torch.Tensor:
    if isinstance(x, complex) or getattr(x, "is_complex", lambda: False)() or getattr(getattr(x, "dtype", None), "kind", "") == "c":
        raise DataError(f"{name} is complex; ProMPs need real numbers")  # never cast silently
    try:
        t = torch.as_tensor(x, dtype=DTYPE)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise DataError(f"{name} is not numeric: {exc}") from None
    return t


def _check_finite(t: torch.Tensor, name: str) -> None:
    if not bool(torch.isfinite(t).all()):
        bad = "NaN" if bool(torch.isnan(t).any()) else "infinite"
        raise DataError(f"{name} contains {bad} values")


def _as_traj(x, name: str = "trajectory", n_dof: int | None = None) -> torch.Tensor:
    """A (T, D) float64 trajectory (a 1-D input is read as (T, 1)), validated."""
    t = _as_tensor(x, name)
    if t.ndim == 1:
        t = t[:, None]
    if t.ndim != 2:
        raise DataError(f"{name} must have shape (T, D), got {tuple(t.shape)}")
    _check_finite(t, name)
    if t.numel() and float(t.abs().max()) > 1e150:  # squares would overflow float64 (log_prob was NaN)
        raise DataError(f"{name} has values beyond 1e150 in magnitude")
    if t.shape[0] < 2:
        raise DataError(f"{name} has {t.shape[0]} sample(s); at least 2 are needed for a phase in [0, 1]")
    if n_dof is not None and t.shape[1] != n_dof:
        raise DataError(f"{name} has D={t.shape[1]} degrees of freedom, expected {n_dof}")
    return t


def _as_traj_list(trajectories, name: str = "trajectories") -> list[torch.Tensor]:
    if isinstance(trajectories, torch.Tensor) and trajectories.ndim == 2:
        raise DataError(f"{name} must be a list of (T, D) tensors (or an (N, T, D) tensor), got one (T, D) tensor")
    try:
        items = list(trajectories)
    except TypeError:
        raise DataError(f"{name} must be a list of (T, D) tensors") from None
    if not items:
        raise DataError(f"{name} is empty")
    out = [_as_traj(x, f"{name}[{i}]") for i, x in enumerate(items)]
    d = out[0].shape[1]
    for i, x in enumerate(out):
        if x.shape[1] != d:
            raise DataError(f"{name}[{i}] has D={x.shape[1]} degrees of freedom, {name}[0] has D={d}")
    return out


def _phase(z) -> torch.Tensor:
    z = _as_tensor(z, "phase z")
    _check_finite(z, "phase z")
    return z


# --------------------------------------------------------------------------------------------
# bases
# --------------------------------------------------------------------------------------------

class Basis:
    """Normalised basis functions over the phase z.

    Subclasses define unnormalised log-features ``_logits(z) -> (..., B)`` and their
    z-derivatives ``_dlogits(z)``; the features are ``phi = softmax(logits)``, so they sum to one
    at every phase (a partition of unity).
    """

    n_basis: int
    partition_of_unity = True

    def basis(self, z) -> torch.Tensor:
        """Features phi(z) of shape (..., B) for a phase tensor z of shape (...)."""
        return torch.softmax(self._logits(_phase(z)), dim=-1)

    __call__ = basis

    def derivative(self, z) -> torch.Tensor:
        """d phi / dz of shape (..., B): phi_i * (g_i - sum_j phi_j g_j), g = d logits / dz."""
        z = _phase(z)
        phi = torch.softmax(self._logits(z), dim=-1)
        g = self._dlogits(z)
        return phi * (g - (phi * g).sum(-1, keepdim=True))

    def to_dict(self) -> dict:  # pragma: no cover - overridden
        raise NotImplementedError


@dataclass(frozen=True)
class RBFBasis(Basis):
    """Normalised Gaussian radial basis functions (stroke-like movements).

    ``n_basis`` centres equally spaced on [0, 1]; ``width`` is the standard deviation of each
    Gaussian in phase units (default ``0.7 / (n_basis - 1)``, 0.7 centre spacings: smooth
    overlap while the Gram matrix stays well conditioned).
    """

    n_basis: int
    width: float | None = None

    def __post_init__(self):
        if isinstance(self.n_basis, bool) or int(self.n_basis) != self.n_basis or self.n_basis < 1:
            raise DataError(f"n_basis must be a positive integer, got {self.n_basis!r}")
        object.__setattr__(self, "n_basis", int(self.n_basis))
        if self.width is not None:
            if not (math.isfinite(float(self.width)) and float(self.width) > 0):
                raise DataError(f"RBF width must be positive and finite, got {self.width!r}")
            object.__setattr__(self, "width", float(self.width))

    @property
    def sigma(self) -> float:
        """The width actually used (standard deviation in phase units)."""
        if self.width is not None:
            return self.width
        return 0.7 / max(self.n_basis - 1, 1)

    @property
    def centres(self) -> torch.Tensor:
        if self.n_basis == 1:
            return torch.full((1,), 0.5, dtype=DTYPE)
        return torch.linspace(0.0, 1.0, self.n_basis, dtype=DTYPE)

    def _logits(self, z):
        return -0.5 * ((z[..., None] - self.centres) / self.sigma) ** 2

    def _dlogits(self, z):
        return -(z[..., None] - self.centres) / self.sigma ** 2

    def to_dict(self) -> dict:
        return {"type": "rbf", "n_basis": self.n_basis, "width": self.width}


@dataclass(frozen=True)
class VonMisesBasis(Basis):
    """Normalised von Mises basis functions (rhythmic movements, period 1 in phase).

    Centres ``i / n_basis``; ``kappa`` is the concentration (default
    ``(n_basis / (2 pi 0.7))**2``, which matches a Gaussian of standard deviation
    ``0.7 / n_basis`` -- 0.7 centre spacings, as for :class:`RBFBasis` -- near each centre).
    """

    n_basis: int
    kappa: float | None = None

    def __post_init__(self):
        if isinstance(self.n_basis, bool) or int(self.n_basis) != self.n_basis or self.n_basis < 1:
            raise DataError(f"n_basis must be a positive integer, got {self.n_basis!r}")
        object.__setattr__(self, "n_basis", int(self.n_basis))
        if self.kappa is not None:
            if not (math.isfinite(float(self.kappa)) and float(self.kappa) > 0):
                raise DataError(f"von Mises kappa must be positive and finite, got {self.kappa!r}")
            object.__setattr__(self, "kappa", float(self.kappa))

    @property
    def concentration(self) -> float:
        if self.kappa is not None:
            return self.kappa
        return (self.n_basis / (2.0 * math.pi * 0.7)) ** 2

    @property
    def centres(self) -> torch.Tensor:
        return torch.arange(self.n_basis, dtype=DTYPE) / self.n_basis

    def _logits(self, z):
        return self.concentration * torch.cos(2.0 * math.pi * (z[..., None] - self.centres))

    def _dlogits(self, z):
        return -2.0 * math.pi * self.concentration * torch.sin(2.0 * math.pi * (z[..., None] - self.centres))

    def to_dict(self) -> dict:
        return {"type": "vonmises", "n_basis": self.n_basis, "kappa": self.kappa}


def basis_from_dict(d: dict) -> Basis:
    """Inverse of ``Basis.to_dict()``."""
    kind = d.get("type")
    if kind == "rbf":
        return RBFBasis(d["n_basis"], d.get("width"))
    if kind == "vonmises":
        return VonMisesBasis(d["n_basis"], d.get("kappa"))
    raise DataError(f"unknown basis type {kind!r} (expected 'rbf' or 'vonmises')")


def make_basis(basis, n_basis: int | None = None) -> Basis:
    """A Basis from a Basis object or a name ('rbf' or 'vonmises') and ``n_basis``."""
    if isinstance(basis, Basis):
        if n_basis is not None and n_basis != basis.n_basis:
            raise DataError(f"n_basis={n_basis} disagrees with the given basis ({basis.n_basis} functions)")
        return basis
    if n_basis is None:
        raise DataError("n_basis is required when the basis is given by name")
    if basis in ("rbf", "RBF", "gaussian"):
        return RBFBasis(n_basis)
    if basis in ("vonmises", "von_mises", "von-mises"):
        return VonMisesBasis(n_basis)
    raise DataError(f"unknown basis {basis!r} (expected 'rbf', 'vonmises' or a Basis object)")


# --------------------------------------------------------------------------------------------
# batched sufficient statistics and ridge projection (eq. 2.3)
# --------------------------------------------------------------------------------------------

def segment_pairs(lengths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The (segment, sample) pairs of segments with ``lengths`` (N,) samples each.

    The one phase layout of the project: the pairs of all segments in segment order, the
    samples of a segment consecutive.  Returns ``(seg, m)``, both ``(sum lengths,)`` long:
    each pair's segment index and its position ``m = 0 .. L - 1`` within the segment.  A
    segment starting at sample ``b`` has the pair's sample at ``b + m`` and phase
    ``m / (L - 1)`` (:func:`pair_phase`); no Python loop over segments.
    """
    seg = torch.repeat_interleave(torch.arange(lengths.shape[0]), lengths)
    m = torch.arange(seg.shape[0]) - (torch.cumsum(lengths, 0) - lengths)[seg]
    return seg, m


def pair_phase(m: torch.Tensor, denominators: torch.Tensor) -> torch.Tensor:
    """Phase ``z = m / d`` (float64) of the pairs of :func:`segment_pairs`, ``d`` the segment's
    ``end - start`` (its length minus one) per pair."""
    return m.to(DTYPE) / denominators.to(DTYPE)


def pair_chunks(lengths: torch.Tensor, chunk_pairs: int) -> list[int]:
    """Cut consecutive segments with ``lengths`` (N,) into chunks of about ``chunk_pairs``
    (segment, sample) pairs each, never splitting a segment: a chunk holds the segments whose
    last pair falls in one window ``(c n, (c + 1) n]`` of the running pair count, so fewer than
    ``n = chunk_pairs`` pairs besides its first segment.  Returns the chunk boundaries
    ``[0, ..., N]`` (chunk ``c`` holds segments ``cuts[c] .. cuts[c + 1] - 1``)."""
    cum = torch.cumsum(lengths, 0)
    cuts = torch.searchsorted(cum, torch.arange(1, int(cum[-1]) // chunk_pairs + 1) * chunk_pairs, right=True)
    return torch.unique(torch.cat([torch.tensor([0]), cuts, torch.tensor([lengths.shape[0]])])).tolist()


_CHUNK_ELEMENTS = 250_000  # padded samples x basis functions per chunk in _Layout.phi_sum (cache-sized)
_GROUP_MIN = 16  # a length shared by at least this many segments gets exact-length chunks


@dataclass(frozen=True)
class _Layout:
    """Where N segments x[s_n : s_n + L_n] lie in a sample array, and their features.

    ``gram_unique`` (U, B, B) are the Gram matrices sum_t phi_t phi_t^T of the U distinct
    lengths (they depend only on the length); ``gram_index`` (N,) picks each segment's one.
    :meth:`phi_sum` computes sum_t phi_t v_t^T for every segment in a few batched matrix
    products -- never a loop over segments.  Segments are cut into chunks of bounded size:
    a length shared by many segments gets chunks of exactly that length (one features matrix
    broadcast over the chunk); the remaining segments are sorted by length and padded with
    zero features within their chunk.
    """

    starts: torch.Tensor
    lengths: torch.Tensor
    gram_unique: torch.Tensor
    gram_index: torch.Tensor
    basis: Basis
    chunks: tuple  # of (segment indices (c,), padded length Lc, exact: bool)
    phi_unique: torch.Tensor  # (sum_u L_u, B) features of the distinct lengths, concatenated
    unique_offsets: dict  # length -> row offset in phi_unique

    def _features(self, lengths: torch.Tensor, lc: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Zero-padded transposed features (Uc, B, Lc) of the distinct lengths, and the index."""
        uniq, inv = torch.unique(lengths, return_inverse=True)
        t = torch.arange(lc, dtype=DTYPE)
        z = (t / (uniq[:, None] - 1).to(DTYPE)).clamp(max=1.0)
        phi = self.basis.basis(z) * (t < uniq[:, None])[:, :, None]  # (Uc, Lc, B)
        return phi.transpose(1, 2).contiguous(), inv

    def phi_sum(self, v: torch.Tensor) -> torch.Tensor:
        """sum_t phi(z_t) v_t^T per segment for v (Tx, D') indexed like x: (N, B, D')."""
        n, b, d = self.lengths.shape[0], self.basis.n_basis, v.shape[-1]
        lmax = max(lc for _, lc, _ in self.chunks)
        vp = torch.cat([v, v.new_zeros(lmax, d)])  # contiguous, padded so every window fits
        idxs, results = [], []
        for idx, lc, exact in self.chunks:
            if vp.requires_grad:
                win = vp[self.starts[idx, None] + torch.arange(lc)]  # (c, Lc, D')
            else:  # the same windows as a strided view, copied once (faster)
                win = torch.as_strided(vp, (vp.shape[0] - lc + 1, lc, d), (d, d, 1)).index_select(0, self.starts[idx])
            if exact:
                off = self.unique_offsets[lc]
                res = torch.matmul(self.phi_unique[off:off + lc].T, win)  # (B, L) broadcast over the chunk
            else:
                phi_t, inv = self._features(self.lengths[idx], lc)
                res = torch.bmm(phi_t.index_select(0, inv), win)
            idxs.append(idx)
            results.append(res)
        if len(results) == 1:
            res_all, idx_all = results[0], idxs[0]
        else:
            res_all, idx_all = torch.cat(results), torch.cat(idxs)
        return torch.zeros(n, b, d, dtype=res_all.dtype).index_copy(0, idx_all, res_all)

    def samples(self):
        """(seg, z) for the concatenated samples of all segments: segment id and phase, (sum L,)."""
        seg, m = segment_pairs(self.lengths)
        return seg, pair_phase(m, self.lengths[seg] - 1)


def _cut(order: torch.Tensor, sorted_lengths: torch.Tensor, b: int, exact: bool) -> list:
    """Cut length-sorted segments into chunks of about _CHUNK_ELEMENTS padded elements."""
    if order.numel() == 0:
        return []
    cost = torch.cumsum(sorted_lengths, 0) * b
    cid = torch.div(cost - 1, _CHUNK_ELEMENTS, rounding_mode="floor")
    if exact:  # never mix two lengths in an exact chunk
        cid = cid + torch.cumsum(torch.cat([torch.zeros(1, dtype=torch.long),
                                            (sorted_lengths[1:] != sorted_lengths[:-1]).long()]), 0) * (cost[-1] + 1)
    _, counts = torch.unique_consecutive(cid, return_counts=True)
    chunks, pos = [], 0
    for c in counts.tolist():  # a handful of chunks, not one per segment
        chunks.append((order[pos:pos + c], int(sorted_lengths[pos + c - 1]), exact))
        pos += c
    return chunks


def _layout(starts: torch.Tensor, lengths: torch.Tensor, n_samples: int, basis: Basis) -> _Layout:
    """Build the :class:`_Layout` of segments (vectorised; no Python loop over segments)."""
    b = basis.n_basis
    uniq, inv, counts = torch.unique(lengths, return_inverse=True, return_counts=True)
    u_off = torch.cumsum(uniq, 0) - uniq
    u_id, u_t = segment_pairs(uniq)  # the samples of one segment of each distinct length
    phi_u = basis.basis(pair_phase(u_t, uniq[u_id] - 1))  # (sum_u L_u, B)
    gram_u = torch.segment_reduce(phi_u[:, :, None] * phi_u[:, None, :], "sum", lengths=uniq, axis=0)
    order = torch.argsort(lengths, stable=True)
    common = (counts >= _GROUP_MIN)[inv][order]
    chunks = (_cut(order[common], lengths[order][common], b, True)
              + _cut(order[~common], lengths[order][~common], b, False))
    offsets = dict(zip(uniq.tolist(), u_off.tolist()))
    return _Layout(starts, lengths, gram_u, inv, basis, tuple(chunks), phi_u, offsets)


def _concat(trajs: list[torch.Tensor]):
    lengths = torch.tensor([t.shape[0] for t in trajs], dtype=torch.long)
    starts = torch.cumsum(lengths, 0) - lengths
    return torch.cat(trajs, 0), starts, lengths


def _ridge_solve(x: torch.Tensor, lay: _Layout, ridge: float) -> torch.Tensor:
    """W (N, D*B): (G_n + ridge I)^-1 sum_t phi_t x_t^T per segment, DoF-major."""
    if not (math.isfinite(ridge) and ridge >= 0):
        raise DataError(f"ridge must be a non-negative number, got {ridge!r}")
    b = lay.gram_unique.shape[-1]
    chol_u = cholesky(lay.gram_unique + ridge * torch.eye(b, dtype=DTYPE), "ridge Gram matrix")
    inv_u = torch.cholesky_inverse(chol_u)  # one small inverse per distinct length
    w = torch.bmm(inv_u[lay.gram_index], lay.phi_sum(x))  # (N, B, D)
    return w.transpose(1, 2).reshape(w.shape[0], -1)


def project(trajectories, basis: Basis, ridge: float = 1e-6) -> torch.Tensor:
    """Ridge projections of trajectories of different lengths, all at once (eq. 2.3).

    ``w = (Phi^T Phi + ridge I)^-1 Phi^T tau`` per DoF, with Phi the (T_i, B) features on
    ``linspace(0, 1, T_i)``.  Args: ``trajectories`` a list of (T_i, D) tensors (or an
    (N, T, D) tensor), ``basis`` a :class:`Basis`, ``ridge`` >= 0.  Returns (N, D*B), DoF-major.
    """
    if isinstance(trajectories, torch.Tensor) and trajectories.ndim == 3:
        trajectories = list(trajectories)
    trajs = _as_traj_list(trajectories)
    x, starts, lengths = _concat(trajs)
    return _ridge_solve(x, _layout(starts, lengths, x.shape[0], basis), float(ridge))


def _check_segments(x, starts, ends, name="x"):
    x = _as_traj(x, name)
    starts = torch.as_tensor(starts).reshape(-1)
    ends = torch.as_tensor(ends).reshape(-1)
    if starts.dtype.is_floating_point or ends.dtype.is_floating_point:
        if not (bool((starts == starts.round()).all()) and bool((ends == ends.round()).all())):
            raise DataError("segment starts/ends must be integer indices")
    starts = starts.long()
    ends = ends.long()
    if starts.shape != ends.shape:
        raise DataError(f"starts has {starts.shape[0]} entries but ends has {ends.shape[0]}")
    if starts.numel() == 0:
        raise DataError("no segments given")
    if bool((starts < 0).any()) or bool((ends >= x.shape[0]).any()):
        raise DataError(f"segment indices out of range for a trajectory of {x.shape[0]} samples")
    if bool((ends <= starts).any()):
        raise DataError("every segment needs end > start (at least 2 samples, inclusive end)")
    return x, starts, ends


def project_segments(x, starts, ends, basis: Basis, ridge: float = 1e-6) -> torch.Tensor:
    """Ridge projections of the segments ``x[start..end]`` (inclusive end) of one trajectory.

    Phase ``z_t = (t - start) / (end - start)``.  Args: ``x`` (T, D), ``starts``/``ends`` (N,)
    integer indices.  Batched (one sparse product, no loop over segments).  Returns (N, D*B).
    """
    x, starts, ends = _check_segments(x, starts, ends)
    return _ridge_solve(x, _layout(starts, ends - starts + 1, x.shape[0], basis), float(ridge))


# --------------------------------------------------------------------------------------------
# ProMP
# --------------------------------------------------------------------------------------------

def _as_cov(c, d: int, name: str) -> torch.Tensor:
    """A (D, D) covariance from None (zero), a float (variance on each DoF) or a (D,)/(D, D) tensor."""
    if c is None:
        return torch.zeros(d, d, dtype=DTYPE)
    t = _as_tensor(c, name)
    if t.ndim == 0:
        t = t * torch.eye(d, dtype=DTYPE)
    elif t.ndim == 1:
        if t.shape[0] != d:
            raise DataError(f"{name} has {t.shape[0]} entries, expected D={d}")
        t = torch.diag(t)
    if t.shape != (d, d):
        raise DataError(f"{name} must be a float or a ({d}, {d}) matrix, got shape {tuple(t.shape)}")
    _check_finite(t, name)
    if bool((t.diagonal() < 0).any()):
        raise DataError(f"{name} has negative variances")
    return 0.5 * (t + t.T)


@dataclass(frozen=True, eq=False)
class ProMP:
    """A probabilistic movement primitive: weight Gaussian (eq. 2.4) plus observation noise.

    Fields: ``basis`` (a :class:`Basis` with B functions), ``mean_w`` (D*B,), ``cov_w``
    (D*B, D*B) DoF-major, ``obs_cov`` (D, D) observation noise of eq. 2.1, ``n_dof`` = D.
    Immutable: :meth:`condition` returns a new ProMP.
    """

    basis: Basis
    mean_w: torch.Tensor
    cov_w: torch.Tensor
    obs_cov: torch.Tensor
    n_dof: int = field(default=None)

    def __post_init__(self):
        b = self.basis.n_basis
        mean_w = _as_tensor(self.mean_w, "mean_w").reshape(-1)
        if mean_w.shape[0] % b:
            raise DataError(f"mean_w has {mean_w.shape[0]} entries, not a multiple of n_basis={b}")
        d = mean_w.shape[0] // b
        if self.n_dof is not None and self.n_dof != d:
            raise DataError(f"n_dof={self.n_dof} but mean_w has {d} DoFs of {b} weights")
        cov_w = _as_tensor(self.cov_w, "cov_w")
        if cov_w.shape != (d * b, d * b):
            raise DataError(f"cov_w must have shape ({d * b}, {d * b}), got {tuple(cov_w.shape)}")
        _check_finite(mean_w, "mean_w")
        _check_finite(cov_w, "cov_w")
        object.__setattr__(self, "mean_w", mean_w)
        object.__setattr__(self, "cov_w", 0.5 * (cov_w + cov_w.T))
        object.__setattr__(self, "obs_cov", _as_cov(self.obs_cov, d, "obs_cov"))
        object.__setattr__(self, "n_dof", d)

    # ---- construction ------------------------------------------------------------------------

    @classmethod
    def from_weights(cls, W, basis: Basis, weights=None, cov_reg: float = 1e-6, obs_cov=None) -> "ProMP":
        """Maximum-likelihood weight Gaussian from projections W (N, D*B) (eq. 2.4).

        ``weights`` (N,) optional non-negative per-row weights (e.g. responsibilities of a
        weighted EM-GMM); the covariance is the weighted ML estimate plus ``cov_reg * I``.
        ``obs_cov``: None (1e-6 on each DoF), a float variance, or a (D, D) matrix.
        """
        W = _as_tensor(W, "W")
        if W.ndim != 2 or W.shape[1] % basis.n_basis:
            raise DataError(f"W must have shape (N, D*{basis.n_basis}), got {tuple(W.shape)}")
        _check_finite(W, "W")
        n = W.shape[0]
        if weights is None:
            p = torch.full((n,), 1.0 / n, dtype=DTYPE)
        else:
            p = _as_tensor(weights, "weights").reshape(-1)
            if p.shape[0] != n:
                raise DataError(f"weights has {p.shape[0]} entries for {n} trajectories")
            _check_finite(p, "weights")
            if bool((p < 0).any()) or float(p.sum()) <= 0:
                raise DataError("weights must be non-negative with a positive sum")
            p = p / p.sum()
        if not (math.isfinite(cov_reg) and cov_reg >= 0):
            raise DataError(f"cov_reg must be a non-negative number, got {cov_reg!r}")
        mean = p @ W
        r = W - mean
        cov = (r * p[:, None]).T @ r + cov_reg * torch.eye(W.shape[1], dtype=DTYPE)
        d = W.shape[1] // basis.n_basis
        if obs_cov is None:
            obs_cov = 1e-6
        return cls(basis, mean, cov, _as_cov(obs_cov, d, "obs_cov"))

    @classmethod
    def fit(cls, trajectories, n_basis: int | None = None, basis="rbf", ridge: float = 1e-6,
            cov_reg: float = 1e-6, obs_noise=None, weights=None) -> "ProMP":
        """Fit a ProMP to demonstrations of any durations.

        Args: ``trajectories`` list of (T_i, D) tensors; ``n_basis`` B (default 10 for a named
        basis, or the given Basis object's); ``basis`` 'rbf', 'vonmises' or a :class:`Basis`; ``ridge`` of the projection (eq. 2.3); ``cov_reg``
        added to the weight covariance; ``obs_noise`` None (estimated: the weighted mean
        squared ridge residual per DoF, diagonal), a float variance or a (D, D) matrix;
        ``weights`` optional (N,) per-trajectory weights.
        """
        if n_basis is None and not isinstance(basis, Basis):
            n_basis = 10
        bas = make_basis(basis, n_basis)
        if isinstance(trajectories, torch.Tensor) and trajectories.ndim == 3:
            trajectories = list(trajectories)
        trajs = _as_traj_list(trajectories)
        W = project(trajs, bas, ridge)
        d = trajs[0].shape[1]
        if obs_noise is None:
            x, starts, lengths = _concat(trajs)
            lay = _layout(starts, lengths, x.shape[0], bas)
            seg, z = lay.samples()
            fitted = torch.einsum("tdb,tb->td", W.reshape(-1, d, bas.n_basis)[seg], bas.basis(z))
            sq = torch.segment_reduce((x - fitted) ** 2, "sum", lengths=lengths, axis=0)
            per_traj = sq / lengths[:, None].to(DTYPE)
            if weights is None:
                var = per_traj.mean(0)
            else:
                p = _as_tensor(weights, "weights").reshape(-1)
                if p.shape[0] != len(trajs):
                    raise DataError(f"weights has {p.shape[0]} entries for {len(trajs)} trajectories")
                var = (p[:, None] * per_traj).sum(0) / p.sum()
            scale = torch.cat([t.reshape(-1) for t in trajs]).abs().max().clamp_min(1.0)
            obs = torch.diag(var.clamp_min(float(1e-12 * scale ** 2)))
        else:
            obs = _as_cov(obs_noise, d, "obs_noise")
            if int(torch.linalg.cholesky_ex(obs)[1]) != 0:
                raise DataError("obs_noise must be a positive-definite covariance")
        return cls.from_weights(W, bas, weights=weights, cov_reg=cov_reg, obs_cov=obs)

    # ---- basic properties --------------------------------------------------------------------

    @property
    def n_basis(self) -> int:
        return self.basis.n_basis

    def _mean_matrix(self) -> torch.Tensor:
        return self.mean_w.reshape(self.n_dof, self.n_basis)

    def _cov_blocks(self) -> torch.Tensor:
        d, b = self.n_dof, self.n_basis
        return self.cov_w.reshape(d, b, d, b)

    def _features_cov(self, phi: torch.Tensor) -> torch.Tensor:
        """Phi_t Sigma_w Phi_t^T for features phi (..., B) -> (..., D, D)."""
        return torch.einsum("...b,dbec,...c->...de", phi, self._cov_blocks(), phi)

    # ---- per-step marginals ------------------------------------------------------------------

    def mean_at(self, z) -> torch.Tensor:
        """Mean trajectory Phi_t mu_w at phases z (...) -> (..., D)."""
        return self.basis.basis(z) @ self._mean_matrix().T

    def cov_at(self, z) -> torch.Tensor:
        """Per-step marginal covariance Phi_t Sigma_w Phi_t^T + obs_cov at phases z -> (..., D, D)."""
        return self._features_cov(self.basis.basis(z)) + self.obs_cov

    @staticmethod
    def _grid(T) -> torch.Tensor:
        if isinstance(T, bool) or int(T) != T or T < 2:
            raise DataError(f"T must be an integer >= 2, got {T!r}")
        return torch.linspace(0.0, 1.0, int(T), dtype=DTYPE)

    def mean(self, T: int) -> torch.Tensor:
        """Mean trajectory on linspace(0, 1, T): (T, D)."""
        return self.mean_at(self._grid(T))

    def std(self, T: int, observation_noise: bool = False) -> torch.Tensor:
        """Per-step standard deviation of the trajectory on linspace(0, 1, T): (T, D).

        By default that of the movement Phi_t w itself, sqrt(diag(Phi_t Sigma_w Phi_t^T)) --
        the spread of the demonstrations the ProMP describes, which a via-point collapses to
        zero (:meth:`condition`).  With ``observation_noise=True`` the noise obs_cov of eq. 2.1
        is added (the marginal :meth:`cov_at` uses for the likelihoods).  Matches
        :meth:`sample` with the same ``observation_noise``.
        """
        cov = self._features_cov(self.basis.basis(self._grid(T)))
        if observation_noise:
            cov = cov + self.obs_cov
        return cov.diagonal(dim1=-2, dim2=-1).clamp_min(0).sqrt()

    # ---- sampling ----------------------------------------------------------------------------

    def sample_weights(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """n weight vectors w ~ N(mean_w, cov_w): (n, D*B)."""
        if isinstance(n, bool) or not hasattr(n, "__index__") or int(n) < 0:
            raise DataError(f"n must be an integer >= 0, got {n!r}")  # n=-1 was a raw RuntimeError
        L = cholesky(self.cov_w, "cov_w")
        eps = torch.randn(int(n), L.shape[0], dtype=DTYPE, generator=generator)
        return self.mean_w + eps @ L.T

    def sample(self, n: int, T: int, generator: torch.Generator | None = None,
               observation_noise: bool = False) -> torch.Tensor:
        """n trajectories of T samples, tau = Phi w with w ~ N(mean_w, cov_w) (eq. 2.4): (n, T, D).

        With ``observation_noise=True`` the noise eps_t ~ N(0, obs_cov) of eq. 2.1 is added.
        Their moments match :meth:`mean` and :meth:`std` with the same ``observation_noise``.
        """
        z = self._grid(T)
        w = self.sample_weights(n, generator).reshape(int(n), self.n_dof, self.n_basis)
        x = torch.einsum("tb,ndb->ntd", self.basis.basis(z), w)
        if observation_noise:
            Lo = cholesky(self.obs_cov, "obs_cov") if bool((self.obs_cov != 0).any()) else None
            if Lo is not None:
                x = x + torch.randn(x.shape, dtype=DTYPE, generator=generator) @ Lo.T
        return x

    # ---- likelihoods -------------------------------------------------------------------------

    def _joint_log_prob(self, x: torch.Tensor, lay: _Layout) -> torch.Tensor:
        """Exact log N(vec(s) | Phi mu_w, Phi Sigma_w Phi^T + I (x) obs_cov) of every segment: (N,).

        Woodbury / matrix determinant lemma with Sigma_w = L L^T (no inverse of Sigma_w, no
        TD x TD matrix): with P = obs_cov^-1, G = sum_t phi_t phi_t^T and residuals
        r_t = s_t - Phi_t mu_w, the capacitance is M = I + L^T (P (x) G) L,
        log det = T log det obs_cov + log det M and the quadratic form is
        sum_t r_t^T P r_t - |L_M^-1 L^T vec(P sum_t r_t phi_t^T)|^2.
        """
        d, b = self.n_dof, self.n_basis
        Lo, info = torch.linalg.cholesky_ex(self.obs_cov)
        if bool(info):
            raise DataError("log_prob needs a positive-definite obs_cov (the joint Gaussian is degenerate)")
        P = torch.cholesky_inverse(Lo)
        logdet_obs = 2.0 * Lo.diagonal().log().sum()
        Lw = cholesky(self.cov_w, "cov_w")
        n = lay.lengths.shape[0]
        T = lay.lengths.to(DTYPE)
        # residuals of every sample (x is the concatenation of the segments, in order)
        seg, z = lay.samples()
        r = x - self.mean_at(z)
        q = torch.segment_reduce(((r @ P) * r).sum(-1), "sum", lengths=lay.lengths)
        R = lay.phi_sum(r).transpose(1, 2)  # (N, D, B) = sum_t r_t phi_t^T
        u = (P @ R).reshape(n, d * b)  # Phi^T (I (x) P) r, DoF-major
        G = lay.gram_unique[lay.gram_index]
        K = torch.einsum("de,nbc->ndbec", P, G).reshape(n, d * b, d * b)
        M = torch.eye(d * b, dtype=DTYPE) + Lw.T @ K @ Lw
        LM = cholesky(0.5 * (M + M.transpose(1, 2)), "Woodbury capacitance matrix")
        a = torch.linalg.solve_triangular(LM, (u @ Lw)[:, :, None], upper=False).squeeze(-1)
        quad = q - (a * a).sum(-1)
        logdet = T * logdet_obs + 2.0 * LM.diagonal(dim1=-2, dim2=-1).log().sum(-1)
        return -0.5 * (T * d * _LOG_2PI + logdet + quad)

    def log_prob(self, trajectory) -> torch.Tensor:
        """Exact marginal log-likelihood of one trajectory with w integrated out (eq. 2.5).

        ``trajectory`` (T, D) on linspace(0, 1, T); vec(tau) ~ N(Phi mu_w,
        Phi Sigma_w Phi^T + I_T (x) obs_cov), the full TD x TD covariance, evaluated in
        O(T (DB)^2 + (DB)^3) via Woodbury.  Needs a positive-definite ``obs_cov``.
        Returns a 0-dim tensor.
        """
        x = _as_traj(trajectory, "trajectory", self.n_dof)
        return self._single_log_prob(x)

    def _single_log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """:meth:`_joint_log_prob` of one whole trajectory (the same Woodbury algebra) in a
        dozen dense ops: one features matrix, no segment layout.  For a single trajectory the
        layout's bookkeeping (distinct lengths, chunks, padded windows) cost more than the
        algebra itself (measured at T = 300, D = 3, B = 12: 10 ms against under 1 ms)."""
        d, b = self.n_dof, self.n_basis
        T = x.shape[0]
        Lo, info = torch.linalg.cholesky_ex(self.obs_cov)
        if bool(info):
            raise DataError("log_prob needs a positive-definite obs_cov (the joint Gaussian is degenerate)")
        P = torch.cholesky_inverse(Lo)
        Lw = cholesky(self.cov_w, "cov_w")
        phi = self.basis.basis(self._grid(T))  # (T, B)
        r = x - phi @ self._mean_matrix().T  # (T, D) residuals
        q = ((r @ P) * r).sum()
        u = (P @ (r.T @ phi)).reshape(d * b)  # Phi^T (I (x) P) r, DoF-major
        K = (P[:, None, :, None] * (phi.T @ phi)[None, :, None, :]).reshape(d * b, d * b)  # P (x) G, DoF-major
        M = torch.eye(d * b, dtype=DTYPE) + Lw.T @ K @ Lw
        LM = cholesky(0.5 * (M + M.T), "Woodbury capacitance matrix")
        a = torch.linalg.solve_triangular(LM, (u @ Lw)[:, None], upper=False).squeeze(-1)
        logdet = 2.0 * (T * Lo.diagonal().log().sum() + LM.diagonal().log().sum())
        return -0.5 * (T * d * _LOG_2PI + logdet + q - (a * a).sum())

    def log_prob_many(self, trajectories) -> torch.Tensor:
        """:meth:`log_prob` of many trajectories of different lengths at once: (N,)."""
        trajs = _as_traj_list(trajectories)
        for i, t in enumerate(trajs):
            if t.shape[1] != self.n_dof:
                raise DataError(f"trajectories[{i}] has D={t.shape[1]}, expected {self.n_dof}")
        x, starts, lengths = _concat(trajs)
        return self._joint_log_prob(x, _layout(starts, lengths, x.shape[0], self.basis))

    def step_log_prob(self, trajectory, z=None) -> torch.Tensor:
        """Per-time-step log-likelihoods, time steps independent (eq. 3.1-3.2): (T,).

        log N(x_t | Phi_t mu_w, Phi_t Sigma_w Phi_t^T + obs_cov), evaluated by
        :func:`pgm.likelihood.step_log_likelihood` (the kernel of the segment table).  ``z``
        defaults to linspace(0, 1, T).  With an explicit ``z`` of shape (...), ``trajectory`` may have any
        shape (..., D) -- e.g. the samples of many segments concatenated, each with its phase.
        """
        if z is None:
            x = _as_traj(trajectory, "trajectory", self.n_dof)
            z = self._grid(x.shape[0])
        else:
            z = _phase(z)
            if bool(((z < 0) | (z > 1)).any()):
                raise DataError("phase z must lie in [0, 1]")
            x = _as_tensor(trajectory, "trajectory")
            if x.shape != z.shape + (self.n_dof,):
                raise DataError(f"trajectory must have shape {tuple(z.shape) + (self.n_dof,)} for z of shape "
                                f"{tuple(z.shape)}, got {tuple(x.shape)}")
            _check_finite(x, "trajectory")
        from .likelihood import step_log_likelihood  # the one per-step likelihood (imports this module)

        return step_log_likelihood(x, z, (self,))[..., 0]

    # ---- velocities (eq. 4.1, 4.2) -----------------------------------------------------------

    def velocity_at(self, z, duration: float = 1.0, obs_cov=None):
        """Velocity distribution at phases z (eq. 4.1): (mean (..., D), cov (..., D, D)).

        d tau / dt = (d phi / dz) w / duration for a movement lasting ``duration`` (time units).
        ``obs_cov`` is the velocity observation noise of eq. 4.1 (default: none).
        """
        if not (math.isfinite(duration) and duration > 0):
            raise DataError(f"duration must be positive, got {duration!r}")
        dphi = self.basis.derivative(z) / duration
        mean = dphi @ self._mean_matrix().T
        cov = self._features_cov(dphi) + _as_cov(obs_cov, self.n_dof, "obs_cov")
        return mean, cov

    def max_velocity(self, n_std: float = 2.0, duration: float = 1.0, n_points: int = 200,
                     obs_cov=None) -> torch.Tensor:
        """Maximum-velocity feature (eq. 4.2): max_t |mean_t| + n_std * std_t per DoF, (D,).

        Evaluated on ``n_points`` equally spaced phases.
        """
        mean, cov = self.velocity_at(self._grid(n_points), duration, obs_cov)
        std = cov.diagonal(dim1=-2, dim2=-1).clamp_min(0).sqrt()
        return (mean.abs() + n_std * std).max(0).values

    # ---- conditioning ------------------------------------------------------------------------

    def condition(self, t, y, y_cov=None) -> "ProMP":
        """Condition on via-points: Phi_{t_m} w = y_m (+ noise y_cov), all in one joint solve.

        ``t`` a phase or (M,) phases in [0, 1]; ``y`` (D,) or (M, D); ``y_cov`` None (exact
        via-points, a tiny jitter keeps the solve stable), a float variance, (D, D) shared or
        (M, D, D) per via-point.  The observation noise ``obs_cov`` is kept.  Returns a new ProMP.
        """
        d, b = self.n_dof, self.n_basis
        t = _phase(t).reshape(-1)
        if bool(((t < 0) | (t > 1)).any()):
            raise DataError("via-point phases must lie in [0, 1]")
        m = t.shape[0]
        y = _as_tensor(y, "y").reshape(-1, d) if _as_tensor(y, "y").numel() == m * d else None
        if y is None:
            raise DataError(f"y must have shape ({d},) or ({m}, {d}) for {m} via-point(s)")
        _check_finite(y, "y")
        if y_cov is None:
            cov_y = torch.zeros(m, d, d, dtype=DTYPE)
        else:
            c = _as_tensor(y_cov, "y_cov")
            if c.ndim == 3:
                if c.shape != (m, d, d):
                    raise DataError(f"y_cov must have shape ({m}, {d}, {d}), got {tuple(c.shape)}")
                _check_finite(c, "y_cov")
                cov_y = 0.5 * (c + c.transpose(1, 2))
            else:
                cov_y = _as_cov(c, d, "y_cov").expand(m, d, d)
        phi = self.basis.basis(t)  # (M, B)
        H = torch.einsum("de,mb->mdeb", torch.eye(d, dtype=DTYPE), phi).reshape(m * d, d * b)
        S = H @ self.cov_w @ H.T + torch.block_diag(*cov_y)
        LS = cholesky(0.5 * (S + S.T), "via-point covariance")
        V = torch.linalg.solve_triangular(LS, H @ self.cov_w, upper=False)  # (MD, DB)
        innov = torch.linalg.solve_triangular(LS, (y.reshape(-1) - H @ self.mean_w)[:, None], upper=False)
        mean = self.mean_w + (V.T @ innov).squeeze(-1)
        cov = self.cov_w - V.T @ V
        return ProMP(self.basis, mean, 0.5 * (cov + cov.T), self.obs_cov)

    def __repr__(self) -> str:
        return f"ProMP(n_dof={self.n_dof}, basis={self.basis!r})"


# --------------------------------------------------------------------------------------------
# Library
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Library:
    """A library of K primitives with mixing weights lambda_k (a ProMP mixture).

    ``promps`` tuple of ProMPs with the same n_dof; ``weights`` (K,) non-negative (normalised to
    sum to one); ``names`` optional tuple of K distinct strings.  Supports ``len(lib)``,
    ``lib[k]`` (the k-th ProMP) and iteration.
    """

    promps: tuple
    weights: torch.Tensor | None = None
    names: tuple | None = None

    def __post_init__(self):
        promps = tuple(self.promps)
        if not promps:
            raise DataError("a Library needs at least one ProMP")
        if not all(isinstance(p, ProMP) for p in promps):
            raise DataError("Library.promps must all be ProMP objects")
        d = promps[0].n_dof
        if any(p.n_dof != d for p in promps):
            raise DataError("all ProMPs of a Library must have the same number of DoFs")
        k = len(promps)
        if self.weights is None:
            w = torch.full((k,), 1.0 / k, dtype=DTYPE)
        else:
            w = _as_tensor(self.weights, "library weights").reshape(-1)
            if w.shape[0] != k:
                raise DataError(f"library weights has {w.shape[0]} entries for {k} ProMPs")
            _check_finite(w, "library weights")
            if bool((w < 0).any()) or float(w.sum()) <= 0:
                raise DataError("library weights must be non-negative with a positive sum")
            w = w / w.sum()
        names = self.names
        if names is not None:
            names = tuple(str(n) for n in names)
            if len(names) != k:
                raise DataError(f"library has {len(names)} names for {k} ProMPs")
            if len(set(names)) != k:
                raise DataError("library names must be distinct")
        object.__setattr__(self, "promps", promps)
        object.__setattr__(self, "weights", w)
        object.__setattr__(self, "names", names)

    def __len__(self) -> int:
        return len(self.promps)

    def __getitem__(self, k) -> ProMP:
        if isinstance(k, str):
            if self.names is None or k not in self.names:
                raise KeyError(k)
            k = self.names.index(k)
        return self.promps[k]

    def __iter__(self):
        return iter(self.promps)

    @property
    def n_dof(self) -> int:
        return self.promps[0].n_dof

    def name(self, k: int) -> str:
        """The name of primitive k (``str(k)`` when the library has no names)."""
        return self.names[k] if self.names is not None else str(k)

    def __repr__(self) -> str:
        return f"Library(K={len(self)}, n_dof={self.n_dof})"
