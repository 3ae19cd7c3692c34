"""BP-AR-HMM: the beta-process autoregressive HMM of Fox et al. (2009), the thesis' comparator
(§3.4, Figs. 3.9-3.11).

Model.  A library of ``K`` *behaviours* is shared by all demonstrations (a truncation of the
beta process to at most ``K = max_behaviours``).  Behaviour ``k`` is a vector autoregression of
order ``r`` with an intercept::

    y_t = A_k x_t + e_t,   x_t = [y_{t-1}; ...; y_{t-r}; 1],   e_t ~ N(0, Σ_k)

with a matrix-normal inverse-Wishart prior ``Σ_k ~ IW(n0, S0)``, ``A_k | Σ_k ~ MN(M0, Σ_k, K0^-1)``.
A binary feature matrix ``F`` (demonstrations × behaviours) says which behaviours each
demonstration uses; its truncated beta-Bernoulli prior is ``π_k ~ Beta(α/K, 1)``,
``f_ik ~ Bernoulli(π_k)`` (collapsed over π when ``F`` is sampled).  Demonstration ``i`` is an HMM
over its own behaviours: unnormalised transition weights ``η_jk^(i) ~ Gamma(γ + κ δ_jk, 1)``
(``κ`` makes it *sticky*), ``p(z_t = k | z_{t-1} = j) ∝ η_jk^(i) f_ik``, the first modelled state
uniform over the demonstration's behaviours.

Sampler (blocked Gibbs, one sweep):

1. ``F`` by random-scan Gibbs: per demonstration one (or ``feature_moves``) behaviour ``k`` is drawn
   and ``f_ik`` is sampled from ``p(f_ik | F_-ik) p(y_i | F_i, η_i, θ)`` with the states summed
   out by the forward pass (both values of ``f_ik`` for every demonstration in one batch);
2. the states ``z_i`` by forward-filter backward-sample;
3. ``η_i`` exactly: for each active row, the normalised active part is Dirichlet(γ + κδ + counts),
   its total Gamma(Σ shapes) (a Gamma vector's sum is independent of its direction), every
   other entry from its prior;
4. ``(A_k, Σ_k)`` from their MNIW posterior given the samples labelled ``k`` (a behaviour nobody
   uses is drawn from the prior).

The sample with the highest joint ``log p(y, z | F, η, θ)`` after burn-in is returned; its
segmentation is where the state changes (the first ``r`` samples, which the autoregression
conditions on, take the first modelled state; a last run of a single sample joins the run
before it, so that every boundary is an interior candidate ``0 < c < T-1``).  The behaviours are started from the MNIW
posteriors of ``K`` random windows of the data (a data-driven start; every behaviour on in every
demonstration).

The chain dynamic program.  A chain of ``n`` steps and ``K`` states is a hypergraph (node
``(t, k)``, edge ``(t, k) <- (t-1, j)``), and :func:`chain_hypergraph` builds it for
:mod:`pgm.semiring`; the tests check that its log Z and marginals equal this module's.  The
sampler does not use the core for its hot path: the core's pass works level by level, and a
chain has one level per time step, so every forward pass would be a Python loop over time.
Here the forward messages are a prefix *scan* of the ``K × K`` step matrices in log space
(:func:`log_matmul`, associative; ``⌈log2 n⌉`` batched products, as Pyro's ``DiscreteHMM`` does
for its log-likelihood), the backward messages the same scan of the reversed, transposed
matrices, and backward sampling draws ``z_t`` for every possible ``z_{t+1}`` at once (Gumbel-max)
and composes those maps by pointer doubling — no loop over time steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from pgm.errors import ConfigError, DataError
from pgm.history import History
from pgm.progress import progress

from .probs import SegmentationResultMethods

DTYPE = torch.float64
NEG_INF = -math.inf


# ---------------------------------------------------------------------------------------------
# the chain dynamic program (batched, log space, scans instead of a loop over time)


def log_matmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``log(exp(a) @ exp(b))`` for batches of log-matrices, by shifting each row of ``a`` and
    each column of ``b`` by its maximum and one ``matmul`` (entries of ``-inf`` are zeros)."""
    ma = a.amax(-1, keepdim=True)
    ma = torch.where(torch.isfinite(ma), ma, torch.zeros_like(ma))
    mb = b.amax(-2, keepdim=True)
    mb = torch.where(torch.isfinite(mb), mb, torch.zeros_like(mb))
    prod = torch.exp(a - ma) @ torch.exp(b - mb)
    return torch.log(prod) + ma + mb


def _identity_like(m: torch.Tensor) -> torch.Tensor:
    K = m.shape[-1]
    eye = torch.full((K, K), NEG_INF, dtype=m.dtype).fill_diagonal_(0.0)
    return eye.expand(*m.shape[:-3], 1, K, K)


def _pad_even(m: torch.Tensor) -> torch.Tensor:
    return torch.cat([m, _identity_like(m)], dim=-3) if m.shape[-3] % 2 else m


def _prefix_scan(m: torch.Tensor) -> torch.Tensor:
    """Inclusive prefix products ``m_0 ⊗ m_1 ⊗ ... ⊗ m_t`` along dim -3, work-efficient
    (Blelloch): multiply neighbouring pairs, scan the ``n/2`` pair products recursively, fill in
    the even positions — about ``2n`` products in ``2⌈log2 n⌉`` batched steps."""
    n = m.shape[-3]
    if n == 1:
        return m
    mp = _pad_even(m)
    pairs = _prefix_scan(log_matmul(mp[..., 0::2, :, :], mp[..., 1::2, :, :]))  # through 2i+1
    out = torch.empty_like(mp)
    out[..., 1::2, :, :] = pairs
    out[..., 0, :, :] = mp[..., 0, :, :]
    out[..., 2::2, :, :] = log_matmul(pairs[..., :-1, :, :], mp[..., 2::2, :, :])
    return out[..., :n, :, :]


def _total_product(m: torch.Tensor) -> torch.Tensor:
    """``m_0 ⊗ ... ⊗ m_{n-1}`` by a tree of pairwise products (``n`` products, ``⌈log2 n⌉`` steps)."""
    while m.shape[-3] > 1:
        mp = _pad_even(m)
        m = log_matmul(mp[..., 0::2, :, :], mp[..., 1::2, :, :])
    return m[..., 0, :, :]


def _step_matrices(log_init, log_trans, log_emit):
    """Step matrices ``(B, n, K, K)``: step 0 has the initial log-weights in every row, step t
    ``log A[j, k] + log e_t[k]``."""
    B, n, K = log_emit.shape
    first = (log_init + log_emit[:, 0])[:, None, None, :].expand(B, 1, K, K)
    rest = log_trans[:, None] + log_emit[:, 1:, None, :]
    return torch.cat([first, rest], dim=1)


def forward_messages(log_init, log_trans, log_emit) -> torch.Tensor:
    """Filtering messages ``log α_t(k) = log p(y_0..y_t, z_t = k)``, ``(B, n, K)``.

    ``log_init`` ``(B, K)``, ``log_trans`` ``(B, K, K)`` (row ``j`` to column ``k``), ``log_emit``
    ``(B, n, K)``; ``-inf`` marks impossible states."""
    return _prefix_scan(_step_matrices(log_init, log_trans, log_emit))[:, :, 0, :]


def backward_messages(log_trans, log_emit) -> torch.Tensor:
    """``log β_t(j) = log p(y_{t+1}..y_{n-1} | z_t = j)``, ``(B, n, K)`` (``β_{n-1} = 0``)."""
    B, n, K = log_emit.shape
    out = torch.zeros(B, n, K, dtype=log_emit.dtype)
    if n > 1:
        steps = log_trans[:, None] + log_emit[:, 1:, None, :]          # (B, n-1, K, K): step t+1
        rev = _prefix_scan(steps.flip(1).transpose(-1, -2))            # suffix products, transposed
        out[:, :-1] = torch.logsumexp(rev, dim=-2).flip(1)
    return out


def chain_log_z(log_init, log_trans, log_emit) -> torch.Tensor:
    """``log p(y)`` of every chain of the batch, ``(B,)`` (a tree reduction, no prefixes)."""
    return torch.logsumexp(_total_product(_step_matrices(log_init, log_trans, log_emit))[:, 0, :], -1)


def state_marginals(log_init, log_trans, log_emit) -> tuple[torch.Tensor, torch.Tensor]:
    """Forward-backward: ``(p(z_t = k | y) (B, n, K), log p(y) (B,))``."""
    alpha = forward_messages(log_init, log_trans, log_emit)
    beta = backward_messages(log_trans, log_emit)
    log_z = torch.logsumexp(alpha[:, -1], -1)
    return torch.exp(alpha + beta - log_z[:, None, None]), log_z


def sample_states(log_init, log_trans, log_emit, generator=None, alpha=None) -> torch.Tensor:
    """Forward-filter backward-sample: one exact posterior draw of the states, ``(B, n)`` long.

    ``z_{n-1} ~ α_{n-1}``; for every step and every value ``k`` of ``z_{t+1}`` a draw of ``z_t`` from
    ``α_t(j) A[j, k]`` (Gumbel-max, all at once), then the maps ``k -> z_t`` are composed from the
    end by pointer doubling."""
    if alpha is None:
        alpha = forward_messages(log_init, log_trans, log_emit)
    B, n, K = alpha.shape
    u = torch.rand(B, n, K, K, dtype=DTYPE, generator=generator).clamp_min(1e-300)
    gumbel = -torch.log(-torch.log(u))
    last = torch.argmax(alpha[:, -1] + gumbel[:, -1, 0], dim=-1)        # (B,)
    if n == 1:
        return last[:, None]
    # choice[b, t, k]: z_t given z_{t+1} = k, t = 0..n-2
    scores = alpha[:, :-1, :, None] + log_trans[:, None] + gumbel[:, :-1]
    comp = torch.argmax(scores, dim=-2)                                 # (B, n-1, K)
    m = n - 1
    d = 1
    while d < m:  # comp[t] <- comp[t] ∘ comp[t + d]
        head = torch.gather(comp[:, :-d], 2, comp[:, d:])
        comp = torch.cat([head, comp[:, m - d:]], dim=1)
        d *= 2
    z = torch.gather(comp, 2, last[:, None, None].expand(B, m, 1)).squeeze(-1)
    return torch.cat([z, last[:, None]], dim=1)


def chain_hypergraph(n: int, K: int):
    """The trellis of a chain as a :class:`pgm.semiring.Hypergraph`: node ``1 + t*K + k`` is
    state ``k`` at step ``t``, the root ``1 + n*K`` sums the last step.  Edge order: the ``K``
    start edges, then for ``t = 1..n-1`` the ``K*K`` edges ``(t, k) <- (t-1, j)`` (``j`` major),
    then the ``K`` root edges; :func:`chain_edge_weights` gives their weights."""
    import numpy as np

    from pgm.semiring import Hypergraph

    node = lambda t, k: 1 + t * K + k  # noqa: E731
    head, c1 = [node(0, k) for k in range(K)], [0] * K
    for t in range(1, n):
        for j in range(K):
            for k in range(K):
                head.append(node(t, k))
                c1.append(node(t - 1, j))
    root = 1 + n * K
    head += [root] * K
    c1 += [node(n - 1, k) for k in range(K)]
    head, c1 = np.asarray(head, dtype=np.int64), np.asarray(c1, dtype=np.int64)
    level = np.concatenate([[0], np.repeat(np.arange(1, n + 1), K), [n + 1]]).astype(np.int64)
    return Hypergraph(root + 1, head, c1, np.zeros_like(c1), None, [root], None, acyclic=True, level=level)


def chain_edge_weights(log_init, log_trans, log_emit) -> torch.Tensor:
    """Edge weights of :func:`chain_hypergraph` for one chain (``log_init (K,)``, ``log_trans
    (K, K)``, ``log_emit (n, K)``)."""
    n, K = log_emit.shape
    parts = [log_init + log_emit[0]]
    if n > 1:
        parts.append((log_trans[None] + log_emit[1:, None, :]).reshape(-1))
    parts.append(torch.zeros(K, dtype=log_emit.dtype))
    return torch.cat(parts)


# ---------------------------------------------------------------------------------------------
# random draws with a generator (torch's Gamma has none: it runs on a forked global RNG seeded
# from the caller's generator, which is restored afterwards)


def _gamma(shape: torch.Tensor, generator) -> torch.Tensor:
    seed = int(torch.randint(0, 2 ** 62, (1,), generator=generator))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return torch._standard_gamma(shape.to(DTYPE)).clamp_min(1e-300)


def _sample_inv_wishart(df: torch.Tensor, scale: torch.Tensor, generator) -> torch.Tensor:
    """Σ ~ IW(df, scale) for a batch ``(K, D, D)`` by Bartlett's decomposition of Σ^-1."""
    K, D, _ = scale.shape
    c = torch.linalg.cholesky(torch.cholesky_inverse(torch.linalg.cholesky(scale)))  # chol(scale^-1)
    dof = df[:, None] - torch.arange(D, dtype=DTYPE)[None]                          # (K, D)
    diag = torch.sqrt(2.0 * _gamma(dof / 2.0, generator))
    low = torch.tril(torch.randn(K, D, D, dtype=DTYPE, generator=generator), -1)
    bart = low + torch.diag_embed(diag)
    la = c @ bart                                       # Λ = la laᵀ ~ W(df, scale^-1)
    inv = torch.linalg.solve_triangular(la, torch.eye(D, dtype=DTYPE).expand(K, D, D), upper=False)
    sigma = inv.transpose(-1, -2) @ inv
    return 0.5 * (sigma + sigma.transpose(-1, -2))


# ---------------------------------------------------------------------------------------------
# the model's parts


@dataclass(frozen=True)
class ARBehaviours:
    """``K`` vector-AR behaviours: ``coef (K, D, p)`` (``p = r*D + 1``: lags, then intercept) and
    noise covariances ``cov (K, D, D)``."""

    coef: torch.Tensor
    cov: torch.Tensor

    @property
    def n_behaviours(self) -> int:
        return self.coef.shape[0]

    def log_emissions(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """``log N(y_t | A_k x_t, Σ_k)`` for regressors ``x (n, p)`` and targets ``y (n, D)``: ``(n, K)``."""
        D = y.shape[-1]
        L = torch.linalg.cholesky(self.cov)                                     # (K, D, D)
        res = y[:, None, :] - torch.einsum("kdp,np->nkd", self.coef, x)         # (n, K, D)
        sol = torch.linalg.solve_triangular(L[None], res[..., None], upper=False).squeeze(-1)
        logdet = torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
        return -0.5 * (sol ** 2).sum(-1) - logdet[None] - 0.5 * D * math.log(2 * math.pi)


@dataclass(frozen=True)
class MNIWPrior:
    """Matrix-normal inverse-Wishart prior of one behaviour: ``Σ ~ IW(df, scale)``,
    ``A | Σ ~ MN(mean, Σ, precision^-1)``."""

    mean: torch.Tensor       # (D, p)
    precision: torch.Tensor  # (p, p)
    df: float
    scale: torch.Tensor      # (D, D)

    def posterior_sample(self, sxx, syx, syy, counts, generator) -> ARBehaviours:
        """Draw ``(A_k, Σ_k)`` for every behaviour from the posterior given its sufficient
        statistics ``Σ x xᵀ (K, p, p)``, ``Σ y xᵀ (K, D, p)``, ``Σ y yᵀ (K, D, D)``, counts ``(K,)``."""
        K, D, p = syx.shape
        M, P = self.mean, self.precision
        sxx = sxx + P
        syx = syx + M @ P
        syy = syy + M @ P @ M.T
        lx = torch.linalg.cholesky(sxx)
        mn = torch.cholesky_solve(syx.transpose(-1, -2), lx).transpose(-1, -2)   # syx sxx^-1
        s = self.scale + syy - mn @ syx.transpose(-1, -2)
        s = 0.5 * (s + s.transpose(-1, -2)) + 1e-10 * torch.eye(D, dtype=DTYPE) * self.scale.diagonal().mean()
        sigma = _sample_inv_wishart(self.df + counts.to(DTYPE), s, generator)
        z = torch.randn(K, D, p, dtype=DTYPE, generator=generator)
        # A = mn + chol(Σ) Z chol(sxx^-1)ᵀ, with chol(sxx^-1)ᵀ = lx^-1 up to an orthogonal factor
        right = torch.linalg.solve_triangular(lx.transpose(-1, -2), z.transpose(-1, -2), upper=True)
        coef = mn + torch.linalg.cholesky(sigma) @ right.transpose(-1, -2)
        return ARBehaviours(coef, sigma)


def _regressors(y: torch.Tensor, order: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(x (T-r, r*D+1), targets (T-r, D))`` of a VAR(r) with intercept."""
    T = y.shape[0]
    lags = [y[order - l - 1:T - l - 1] for l in range(order)]
    x = torch.cat(lags + [torch.ones(T - order, 1, dtype=DTYPE)], dim=1)
    return x, y[order:]


def default_prior(demos, order: int, prior_strength: float = 0.01) -> MNIWPrior:
    """A scale-free MNIW prior: mean = persistence (``A = [I, 0, ..., 0 | 0]``), precision
    ``prior_strength`` times the data's mean regressor second moment (that many pseudo-samples),
    ``df = D + 2`` and the noise scale 0.75 × the covariance of first differences (Fox et al.)."""
    D = demos[0].shape[1]
    p = order * D + 1
    xs = torch.cat([_regressors(y, order)[0] for y in demos])
    m2 = xs.T @ xs / xs.shape[0]
    precision = prior_strength * (m2 + 1e-9 * m2.diagonal().mean() * torch.eye(p, dtype=DTYPE))
    mean = torch.zeros(D, p, dtype=DTYPE)
    mean[:, :D] = torch.eye(D, dtype=DTYPE)
    diffs = torch.cat([torch.diff(y, dim=0) for y in demos])
    cov = torch.cov(diffs.T).reshape(D, D) if diffs.shape[0] > 1 else torch.eye(D, dtype=DTYPE)
    cov = cov + 1e-9 * max(float(cov.diagonal().mean()), 1e-300) * torch.eye(D, dtype=DTYPE)
    df = float(D + 2)
    return MNIWPrior(mean, precision, df, 0.75 * cov * (df - D - 1))


# ---------------------------------------------------------------------------------------------
# result


@dataclass(frozen=True)
class BPARHMMResult(SegmentationResultMethods):
    """What :meth:`BPARHMM.fit` returns (the fields a :class:`pgm.inference.probs.ProbSResult`
    has, so scores, plots and the CLI take either).

    Attributes:
        segmentations: per demonstration ``[(start, stop, k), ...]`` (half-open, tiling
            ``[0, T)``), behaviours renumbered ``0..K'-1`` by first use.
        states: per demonstration the ``(T,)`` behaviour of every sample (same numbering).
        behaviours: the :class:`ARBehaviours` of the used behaviours.
        features: ``(N, K')`` bool: which behaviour each demonstration may use.
        library: a ProMP library fitted to the labelled segments (for plots and the pipeline),
            or ``None``.
        history: one record per sweep: ``iteration``, ``n_primitives`` (behaviours in use),
            ``log_likelihood`` (Σ_i log p(y_i | F_i, η_i, θ), states summed out),
            ``log_joint`` (with the sampled states), ``active_transitions``.
        log_likelihood: the returned sample's Σ_i log p(y_i | F_i, η_i, θ).
    """

    segmentations: list
    states: list
    behaviours: ARBehaviours
    features: torch.Tensor
    library: object = None
    history: History = field(default_factory=History)
    log_likelihood: float = float("nan")
    method: str = "bp-ar-hmm"
    converged: bool = True
    n_iter: int = 0
    objective: float = float("nan")
    start: str = "windows"
    alternatives: tuple = ()
    log_transitions: tuple = ()

    @property
    def n_primitives(self) -> int:
        return int(self.behaviours.n_behaviours)


def runs_of(states: torch.Tensor) -> list[tuple[int, int, int]]:
    """The half-open runs ``[(start, stop, state), ...]`` of a label sequence."""
    states = torch.as_tensor(states)
    T = states.shape[0]
    change = torch.nonzero(states[1:] != states[:-1]).flatten() + 1
    starts = [0] + change.tolist()
    stops = change.tolist() + [T]
    return [(a, b, int(states[a])) for a, b in zip(starts, stops)]


# ---------------------------------------------------------------------------------------------
# the sampler


class BPARHMM:
    """Beta-process AR-HMM (Fox et al. 2009), truncated, by blocked Gibbs (see the module docstring).

    Args:
        max_behaviours: truncation level K of the beta process (default 10).
        ar_order: the autoregression's order r (default 1; an intercept is always included).
        alpha: mass of the beta process (``π_k ~ Beta(alpha/K, 1)``; default 1).
        gamma, kappa: transition weights ``η_jk ~ Gamma(gamma + kappa δ_jk, 1)`` (kappa: stickiness;
            defaults 1 and 25).
        n_sweeps, burn_in: Gibbs sweeps and how many of them are discarded (default 100, half).
        feature_moves: random-scan feature updates per demonstration and sweep (default 1).
        window: length of the data windows that start the behaviours (default ``max(4 p, 20)``).
        prior, prior_strength: the MNIW prior (default :func:`default_prior` with that strength).
        velocity: model the first differences instead of the positions (the thesis' setting for
            letters, where a primitive recurs at different places); the first sample takes the
            state of the first difference.
        n_basis: basis functions of the ProMP library fitted to the result's segments (``None``:
            none is fitted).
        seed: the sampler's seed.
    """

    def __init__(self, *, max_behaviours: int = 10, ar_order: int = 1, alpha: float = 1.0, gamma: float = 1.0,
                 kappa: float = 25.0, n_sweeps: int = 100, burn_in: int | None = None, feature_moves: int = 1,
                 window: int | None = None, prior: MNIWPrior | None = None, prior_strength: float = 0.01,
                 n_basis: int | None = 15, translation_invariant: bool = False, velocity: bool = False,
                 seed: int = 0):
        if int(max_behaviours) < 1:
            raise ConfigError("max_behaviours must be at least 1")
        if int(ar_order) < 1:
            raise ConfigError("ar_order must be at least 1")
        if int(n_sweeps) < 1:
            raise ConfigError("n_sweeps must be at least 1")
        for name, v in (("alpha", alpha), ("gamma", gamma), ("prior_strength", prior_strength)):
            if not float(v) > 0:
                raise ConfigError(f"{name} must be positive, got {v}")
        if not float(kappa) >= 0:
            raise ConfigError(f"kappa must be non-negative, got {kappa}")
        self.K = int(max_behaviours)
        self.order = int(ar_order)
        self.alpha, self.gamma, self.kappa = float(alpha), float(gamma), float(kappa)
        self.n_sweeps = int(n_sweeps)
        self.burn_in = self.n_sweeps // 2 if burn_in is None else int(burn_in)
        if not 0 <= self.burn_in < self.n_sweeps:
            raise ConfigError("burn_in must lie in [0, n_sweeps)")
        self.feature_moves = int(feature_moves)
        self.window = window
        self.prior = prior
        self.prior_strength = float(prior_strength)
        self.n_basis = n_basis
        self.translation_invariant = bool(translation_invariant)
        self.velocity = bool(velocity)
        self.seed = int(seed)

    # ---- pieces -------------------------------------------------------------------------------
    def _log_trans(self, eta: torch.Tensor, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(log_init (B, K), log_trans (B, K, K))`` from weights ``eta (B, K, K)`` and features ``(B, K)``."""
        f = feats.to(DTYPE)
        w = eta * f[:, None, :]
        with torch.no_grad():
            log_trans = torch.log(w) - torch.log(w.sum(-1, keepdim=True).clamp_min(1e-300))
            n_on = f.sum(-1, keepdim=True)
            log_init = torch.where(feats, -torch.log(n_on.clamp_min(1.0)), torch.full_like(f, NEG_INF))
        return log_init, log_trans

    def _prior_shapes(self) -> torch.Tensor:
        return self.gamma + self.kappa * torch.eye(self.K, dtype=DTYPE)

    def _sample_eta(self, z, lengths, feats, generator) -> torch.Tensor:
        """Exact conditional of the transition weights given the states and features."""
        B, n = z.shape
        K = self.K
        valid = torch.arange(n)[None, :] < lengths[:, None]
        pair = valid[:, 1:] & valid[:, :-1]
        idx = (z[:, :-1] * K + z[:, 1:])[pair]
        bid = torch.arange(B)[:, None].expand(B, n - 1)[pair]
        counts = torch.zeros(B, K * K, dtype=DTYPE).index_put_((bid, idx), torch.ones_like(idx, dtype=DTYPE),
                                                               accumulate=True).reshape(B, K, K)
        shapes = self._prior_shapes().expand(B, K, K)
        on = (feats[:, :, None] & feats[:, None, :])
        g = _gamma(shapes + counts * on, generator)
        total = _gamma((shapes * feats[:, None, :]).sum(-1), generator)        # (B, K) active-row totals
        direction = g * feats[:, None, :] / (g * feats[:, None, :]).sum(-1, keepdim=True).clamp_min(1e-300)
        active = direction * total[..., None]
        return torch.where(on, active, g)

    def _stats(self, xs, ys, z_flat):
        oh = torch.nn.functional.one_hot(z_flat, self.K).to(DTYPE)               # (N, K)
        wx = oh.T[:, :, None] * xs[None]                                       # (K, N, p)
        sxx = wx.transpose(1, 2) @ xs
        syx = (oh.T[:, :, None] * ys[None]).transpose(1, 2) @ xs
        syy = (oh.T[:, :, None] * ys[None]).transpose(1, 2) @ ys
        return sxx, syx, syy, oh.sum(0)

    def _emissions(self, beh, xs_pad, ys_pad, lengths):
        B, n, _ = ys_pad.shape
        le = beh.log_emissions(xs_pad.reshape(B * n, -1), ys_pad.reshape(B * n, -1)).reshape(B, n, -1)
        valid = torch.arange(n)[None, :, None] < lengths[:, None, None]
        return torch.where(valid, le, torch.zeros_like(le))   # padding explains nothing: log 1

    # ---- fit ----------------------------------------------------------------------------------
    def fit(self, demos, graphs=None) -> BPARHMMResult:
        """Sample the model's posterior for ``demos`` (list of ``(T_i, D)``); ``graphs`` is
        accepted for a uniform interface and not used (the BP-AR-HMM has no candidates)."""
        demos = _check_demos(demos, self.order + int(self.velocity))
        series = [torch.diff(x, dim=0) for x in demos] if self.velocity else demos
        gen = torch.Generator().manual_seed(self.seed)
        N, D, K, r = len(demos), demos[0].shape[1], self.K, self.order
        prior = self.prior or default_prior(series, r, self.prior_strength)
        regs = [_regressors(y, r) for y in series]
        lengths = torch.tensor([x.shape[0] for x, _ in regs])
        n = int(lengths.max())
        p = regs[0][0].shape[1]
        xs_pad = torch.zeros(N, n, p, dtype=DTYPE)
        ys_pad = torch.zeros(N, n, D, dtype=DTYPE)
        for i, (x, y) in enumerate(regs):  # one copy per demonstration
            xs_pad[i, :x.shape[0]], ys_pad[i, :x.shape[0]] = x, y
        valid = torch.arange(n)[None, :] < lengths[:, None]
        xs_all, ys_all = xs_pad[valid], ys_pad[valid]

        beh = self._start(regs, prior, gen)
        feats = torch.ones(N, K, dtype=torch.bool)
        eta = _gamma(self._prior_shapes().expand(N, K, K), gen)
        best, history = None, []
        from .tasks import single_thread

        with torch.no_grad(), single_thread():  # many small batched ops: threads only synchronise
            for sweep in progress(range(1, self.n_sweeps + 1), desc="BP-AR-HMM"):
                log_emit = self._emissions(beh, xs_pad, ys_pad, lengths)
                feats = self._sample_features(feats, eta, log_emit, gen)
                log_init, log_trans = self._log_trans(eta, feats)
                alpha = forward_messages(log_init, log_trans, log_emit)
                log_lik = torch.logsumexp(alpha[:, -1], -1)
                z = sample_states(log_init, log_trans, log_emit, gen, alpha=alpha)
                z = torch.where(valid, z, torch.zeros_like(z))
                joint = self._log_joint(z, valid, log_init, log_trans, log_emit)
                used = torch.unique(z[valid])
                history.append({"iteration": sweep, "n_primitives": int(used.numel()),
                                "log_likelihood": float(log_lik.sum()), "log_joint": joint,
                                "active_transitions": float(((z[:, 1:] != z[:, :-1]) & valid[:, 1:]).sum()) / N})
                if sweep > self.burn_in and (best is None or joint > best[0]):
                    best = (joint, z.clone(), beh, feats.clone(), float(log_lik.sum()), log_trans.clone())
                eta = self._sample_eta(z, lengths, feats, gen)
                beh = prior.posterior_sample(*self._stats(xs_all, ys_all, z[valid]), gen)
        return self._result(demos, best, lengths, history)

    def _start(self, regs, prior, gen) -> ARBehaviours:
        """Behaviours from the MNIW posteriors of ``K`` random windows of the data."""
        p = regs[0][0].shape[1]
        w = self.window or max(4 * p, 20)
        z_parts, xs, ys = [], [], []
        for k in range(self.K):  # K windows, a few samples each
            i = int(torch.randint(len(regs), (1,), generator=gen))
            x, y = regs[i]
            L = min(w, x.shape[0])
            a = int(torch.randint(x.shape[0] - L + 1, (1,), generator=gen))
            xs.append(x[a:a + L])
            ys.append(y[a:a + L])
            z_parts.append(torch.full((L,), k, dtype=torch.long))
        return prior.posterior_sample(*self._stats(torch.cat(xs), torch.cat(ys), torch.cat(z_parts)), gen)

    def _sample_features(self, feats, eta, log_emit, gen):
        """Random-scan Gibbs on the features, states summed out (both values of each flipped
        entry for every demonstration in one batched forward pass)."""
        N, K = feats.shape
        for _ in range(self.feature_moves):
            k = torch.randint(K, (N,), generator=gen)
            rows = torch.arange(N)
            cand = feats[None].repeat(2, 1, 1)
            cand[0, rows, k] = False
            cand[1, rows, k] = True
            cand = cand.reshape(2 * N, K)
            log_init, log_trans = self._log_trans(eta.repeat(2, 1, 1), cand)
            lz = chain_log_z(log_init, log_trans, log_emit.repeat(2, 1, 1)).reshape(2, N)
            # collapsed truncated beta-Bernoulli prior: p(f_ik = 1 | others) = (m + α/K) / (N + α/K)
            m = feats.sum(0)[k].to(DTYPE) - feats[rows, k].to(DTYPE)
            a = self.alpha / K
            log_on = torch.log(m + a) - math.log(N + a)
            log_off = torch.log(N - m) - math.log(N + a)
            logits = torch.stack([log_off + lz[0], log_on + lz[1]])
            p_on = torch.softmax(logits, 0)[1].nan_to_num(0.0)
            on = torch.rand(N, dtype=DTYPE, generator=gen) < p_on
            feats = feats.clone()
            feats[rows, k] = on
        return feats

    @staticmethod
    def _log_joint(z, valid, log_init, log_trans, log_emit) -> float:
        B, n = z.shape
        e = torch.gather(log_emit, 2, z[..., None]).squeeze(-1)
        e = torch.where(valid, e, torch.zeros_like(e)).sum()
        first = torch.gather(log_init, 1, z[:, :1]).sum()
        tr = log_trans[torch.arange(B)[:, None], z[:, :-1], z[:, 1:]]
        tr = torch.where(valid[:, 1:], tr, torch.zeros_like(tr)).sum()
        return float(e + first + tr)

    def _result(self, demos, best, lengths, history) -> BPARHMMResult:
        _, z, beh, feats, log_lik, log_trans = best
        r = self.order + int(self.velocity)  # samples before the first modelled state
        order = []
        for i in range(len(demos)):
            for k in z[i, :int(lengths[i])].tolist():
                if k not in order:
                    order.append(k)
        remap = torch.full((self.K,), -1, dtype=torch.long)
        remap[torch.tensor(order)] = torch.arange(len(order))
        states, segs = [], []
        for i in range(len(demos)):
            zi = remap[z[i, :int(lengths[i])]]
            zi = torch.cat([zi[:1].expand(r), zi])
            if zi.shape[0] > 2 and zi[-1] != zi[-2]:
                # a last run of one sample would put a boundary at T-1, which no segment graph
                # (candidates 0 < c < T-1) can hold: it joins the run before it
                zi = torch.cat([zi[:-1], zi[-2:-1]])
            states.append(zi)
            segs.append(runs_of(zi))
        idx = torch.tensor(order)
        used = ARBehaviours(beh.coef[idx], beh.cov[idx])
        library = None
        if self.n_basis is not None:
            from .probs import library_from_segments
            from pgm.promp import RBFBasis

            library, _ = library_from_segments(demos, segs, RBFBasis(int(self.n_basis)),
                                               translation_invariant=self.translation_invariant)
        lt = tuple(log_trans[i][idx][:, idx] for i in range(len(demos)))
        return BPARHMMResult(segs, states, used, feats[:, idx], library, History(history), log_lik,
                             n_iter=len(history), objective=log_lik, log_transitions=lt)


def _check_demos(demos, order: int):
    if len(demos) == 0:
        raise DataError("no demonstrations given")
    out, D = [], None
    for i, x in enumerate(demos):
        x = torch.as_tensor(x, dtype=DTYPE)
        if x.ndim != 2:
            raise DataError(f"demonstration {i} must be a (T, D) array, got shape {tuple(x.shape)}")
        if not bool(torch.isfinite(x).all()):
            raise DataError(f"demonstration {i} contains NaN or infinite values")
        if D is None:
            D = x.shape[1]
        elif x.shape[1] != D:
            raise DataError(f"demonstration {i} has {x.shape[1]} DoFs, expected {D}")
        if x.shape[0] < order + 2:
            raise DataError(f"demonstration {i} has {x.shape[0]} samples; the autoregression needs at least {order + 2}")
        out.append(x)
    return out


# ---------------------------------------------------------------------------------------------
# data from a known AR-HMM (tests and docs)


def simulate_ar_hmm(behaviours: ARBehaviours, features, lengths, *, stay: float = 0.98, seed: int = 0):
    """Demonstrations from a known sticky AR-HMM: demonstration ``i`` switches among the
    behaviours ``features[i]`` (stays with probability ``stay``, else moves to another of its own
    uniformly), starting from zeros.  Returns ``(demos, states)`` (per demo ``(T, D)`` and ``(T,)``;
    the first ``r`` samples take the first state).  Sequential by nature (a generator, not a
    hot path)."""
    gen = torch.Generator().manual_seed(int(seed))
    K, D, p = behaviours.coef.shape
    r = (p - 1) // D
    L = torch.linalg.cholesky(behaviours.cov)
    demos, states = [], []
    for own, T in zip(features, lengths):
        own = list(own)
        z = [own[int(torch.randint(len(own), (1,), generator=gen))]]
        for _ in range(T - r - 1):
            if len(own) > 1 and float(torch.rand(1, generator=gen, dtype=DTYPE)) > stay:
                others = [k for k in own if k != z[-1]]
                z.append(others[int(torch.randint(len(others), (1,), generator=gen))])
            else:
                z.append(z[-1])
        y = torch.zeros(T, D, dtype=DTYPE)
        for t in range(r, T):
            k = z[t - r]
            x = torch.cat([y[t - l - 1] for l in range(r)] + [torch.ones(1, dtype=DTYPE)])
            y[t] = behaviours.coef[k] @ x + L[k] @ torch.randn(D, dtype=DTYPE, generator=gen)
        demos.append(y)
        states.append(torch.tensor([z[0]] * r + z, dtype=torch.long))
    return demos, states
