"""Natural policy gradient for grammars (thesis chapter 5) and the plain REINFORCE baseline.

A grammar is a policy over parse trees, π_Θ(T) = Π_{α∈T} p_{θ_A}(α) (eq. 5.2, 5.4).  Everything
the gradient methods need is a function of *production counts*: a tree (or a path of H trees)
enters only through how often it used each production, so a batch of paths is a count matrix
``C`` of shape (K trials, n paths, P productions) and every quantity below is vectorised over
trials and paths.

Parametrisation (§5.1): per nonterminal A with |A| productions, θ_A ∈ R^{|A|−1} holds the
probabilities of all productions but the last, which takes 1 − Σθ_A.  :class:`Parametrisation`
maps between the full probability vector (P,) and θ (Q,) and lays θ out in per-nonterminal
blocks (B blocks of width at most m) for the block-diagonal Fisher matrix.

Closed forms, with c the counts of a tree (or path):

* log-policy gradient (5.9–5.10): ∂ log π/∂θ_{A,i} = c_{A,i}/θ_{A,i} − c_{A,|A|}/(1 − Σθ_A);
* Hessian (5.12–5.13): block A is −diag(c_{A,i}/θ_{A,i}²) − c_{A,|A|}/(1 − Σθ_A)² · 11ᵀ;
* Fisher (5.11): minus the sample average of the Hessians — by linearity the Hessian formula
  evaluated at the *mean* counts.

The same numbers come out of autograd through :func:`log_policy` (a differentiable count-based
log π) and through the Pyro trace of :func:`models.program.grammar_program`; the tests check all
three against finite differences.

Safe handling (the thesis' caveats, §5.1.2):

* **singular Fisher** — a nonterminal that always chose the same production (or was never
  visited) has a singular block.  Each block is solved as (F_A + λ_A I) x = g_A with relative
  Tikhonov damping λ_A = ``damping`` · max(diag F_A) (λ_A = 1 for an all-zero block, whose
  gradient is zero too, so its step is exactly zero).  With a tiny ``damping`` this is the
  pseudo-inverse solution on the well-determined directions and a vanishing step elsewhere.
* **leaving the simplex** — after every update each nonterminal's probability vector is
  Euclidean-projected onto the shrunken simplex {p : p ≥ ``min_prob``, Σp = 1}, so the policy
  stays in the interior (every production keeps probability ≥ ``min_prob``; log π stays finite).

The update (5.6–5.8) is Θ ← Θ + γ ⊙ F⁻¹∇J, with one learning rate γ_i per parameter adapted by
Rprop (Riedmiller & Braun 1992) from sign changes of the natural-gradient component
(:class:`Rprop`); ∇J is the likelihood-ratio estimate (5.7) with the average-return baseline.
:class:`Reinforce` is the same loop with the vanilla gradient and a constant learning rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch

from pgm.errors import ConfigError
from pgm.grammar import Grammar, production_probs
from pgm.history import History, Record
from pgm.progress import progress
# The task protocol lives with the task models; re-exported here for existing importers.
from pgm.models.task import Rollout, Task, counts_from_derivations, discounted_return  # noqa: F401

__all__ = [
    "Parametrisation", "log_policy", "log_policy_gradient", "log_policy_hessian", "fisher_information",
    "natural_gradient", "natural_gradient_counts", "project_to_simplex", "curriculum", "policy_gradient", "Rprop", "RpropState", "Rollout", "NPG", "Reinforce",
    "NPGResult", "discounted_return", "counts_from_derivations",
]

DTYPE = torch.float64


# ---------------------------------------------------------------------------------------------
# parametrisation
# ---------------------------------------------------------------------------------------------
class Parametrisation:
    """Index structure of the §5.1 parametrisation of a grammar's production probabilities.

    The probabilities themselves are the shared form of :mod:`pgm.grammar` (float64 ``(..., P)``
    in ``grammar.productions`` order); θ is the thesis' different coordinate system on them, and
    its index tensors are derived from the grammar's :class:`~pgm.grammar.GrammarIndex`.

    Attributes (all long tensors):

    * ``free (Q,)`` — production index of each free parameter θ_q (every production except the
      last of its nonterminal);
    * ``last (N,)`` — production index of each nonterminal's implicit last production;
    * ``param_nt (Q,)`` — nonterminal index of θ_q; ``param_last (Q,)`` = ``last[param_nt]``;
    * ``blocks (B, m)`` — θ indices of each nonterminal with ≥ 2 productions, padded with −1;
      ``block_nt (B,)`` its nonterminal;
    * ``nt_prods (N, M)`` — production indices of each nonterminal, padded with −1.
    """

    def __init__(self, grammar: Grammar):
        self.grammar = grammar
        ix = grammar.index  # the grammar's shared layout (pgm.grammar.GrammarIndex)
        count, first = ix.count, ix.first
        last = first + count - 1
        free = (ix.position < (count - 1)[ix.lhs]).nonzero().squeeze(1)  # all but each nonterminal's last
        Q = int(free.numel())
        self.n_productions = ix.n_productions
        self.n_params = Q
        self.free = free
        self.last = last
        self.param_nt = ix.lhs[free]
        self.param_last = last[self.param_nt]
        multi = count >= 2
        self.block_nt = multi.nonzero().squeeze(1)
        width = count[self.block_nt] - 1
        m = int(width.max()) if width.numel() else 1
        offset = torch.cumsum(count - 1, 0) - (count - 1)  # θ index of each nonterminal's first parameter
        k = torch.arange(m)
        self.blocks = torch.where(k < width[:, None], offset[self.block_nt][:, None] + k, torch.full((), -1))
        self.nt_prods = ix.prods
        # production indices of the nonterminals with a choice (the only ones projected)
        mm = int(count[multi].max()) if bool(multi.any()) else 1
        self.choice_prods = ix.prods[multi][:, :mm]
        self.production_nt = ix.lhs
        # θ index of every production (−1 for implicit ones)
        pp = torch.full((ix.n_productions,), -1, dtype=torch.long)
        pp[free] = torch.arange(Q)
        self.production_param = pp

    # -- maps ----------------------------------------------------------------------------------
    def theta(self, probs: torch.Tensor) -> torch.Tensor:
        """θ (..., Q) from full production probabilities (..., P)."""
        return probs[..., self.free]

    def probs(self, theta: torch.Tensor) -> torch.Tensor:
        """Full probabilities (..., P) from θ (..., Q): the last production of each nonterminal
        gets 1 − Σθ_A (§5.1).  Differentiable in θ."""
        batch = theta.shape[:-1]
        N = self.last.numel()
        sums = torch.zeros(*batch, N, dtype=theta.dtype).index_add(-1, self.param_nt, theta)
        out = torch.zeros(*batch, self.n_productions, dtype=theta.dtype)
        out = out.index_copy(-1, self.free, theta)
        return out.index_copy(-1, self.last, 1.0 - sums)

    def block_gather(self, x: torch.Tensor) -> torch.Tensor:
        """(..., Q) → (..., B, m) with zeros in the padding."""
        idx = self.blocks.clamp(min=0)
        out = x[..., idx]
        return out * (self.blocks >= 0).to(x.dtype)

    def block_scatter(self, xb: torch.Tensor) -> torch.Tensor:
        """(..., B, m) → (..., Q) (padding dropped)."""
        mask = self.blocks >= 0
        out = torch.zeros(*xb.shape[:-2], self.n_params, dtype=xb.dtype)
        return out.index_copy(-1, self.blocks[mask], xb[..., mask])

    def dense(self, blocks: torch.Tensor) -> torch.Tensor:
        """Block-diagonal (..., B, m, m) → dense (..., Q, Q) (for tests and small grammars)."""
        Q = self.n_params
        out = torch.zeros(*blocks.shape[:-3], Q, Q, dtype=blocks.dtype)
        for b in range(self.blocks.shape[0]):
            ix = self.blocks[b][self.blocks[b] >= 0]
            k = ix.numel()
            out[..., ix[:, None], ix[None, :]] = blocks[..., b, :k, :k]
        return out


# ---------------------------------------------------------------------------------------------
# closed forms (5.9–5.13) and the autograd reference
# ---------------------------------------------------------------------------------------------
def log_policy(par: Parametrisation, theta: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    """log π_Θ(T) = Σ_α c_α log p_α(θ) (eq. 5.2) for counts (..., P); differentiable in θ (..., Q)."""
    p = par.probs(theta)
    return torch.xlogy(counts.to(theta.dtype), p).sum(-1)


def log_policy_gradient(par: Parametrisation, probs: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    """∇_θ log π(T) in closed form (eq. 5.9–5.10): counts (..., P), probs broadcastable → (..., Q)."""
    probs = probs.to(DTYPE)
    counts = counts.to(DTYPE)
    return counts[..., par.free] / probs[..., par.free] - counts[..., par.param_last] / probs[..., par.param_last]


def log_policy_hessian(par: Parametrisation, probs: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    """Block-diagonal Hessian of log π(T) (eq. 5.12–5.13) → (..., B, m, m); padding is zero.

    Block A: −diag(c_{A,i}/θ_{A,i}²) − c_{A,|A|}/θ_{A,|A|}² · 11ᵀ (the second term of 5.13 applies
    to every (i, j) of the block)."""
    probs = probs.to(DTYPE)
    counts = counts.to(DTYPE)
    diag = par.block_gather(counts[..., par.free] / probs[..., par.free] ** 2)  # (..., B, m)
    mask = (par.blocks >= 0).to(DTYPE)
    last = par.last[par.block_nt]
    lastw = counts[..., last] / probs[..., last] ** 2  # (..., B)
    outer = mask[:, :, None] * mask[:, None, :]
    return -(torch.diag_embed(diag) + lastw[..., None, None] * outer)


def fisher_information(par: Parametrisation, probs: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    """Fisher matrix (eq. 5.11) as minus the sample average of the Hessians over the path axis.

    ``counts (..., n, P)`` (path counts: Σ_t of the H trees' counts) and ``probs (..., P)`` →
    blocks (..., B, m, m).  The Hessian is linear in the counts, so this is the Hessian formula at
    the mean counts."""
    return -log_policy_hessian(par, probs, counts.to(DTYPE).mean(-2))


def natural_gradient(par: Parametrisation, grad: torch.Tensor, fisher: torch.Tensor, damping: float = 1e-8) -> torch.Tensor:
    """F⁻¹ ∇J (eq. 5.8), block by block, with relative damping for singular blocks.

    ``grad (..., Q)``, ``fisher (..., B, m, m)`` → (..., Q).  Each block solves
    (F_A + λ_A I) x = g_A, λ_A = damping · max(diag F_A), or 1 when F_A = 0 (never visited)."""
    if par.n_params == 0:
        return grad.clone()
    g = par.block_gather(grad)
    mask = (par.blocks >= 0).to(DTYPE)
    d = torch.diagonal(fisher, dim1=-2, dim2=-1)
    scale = d.amax(-1)
    lam = torch.where(scale > 0, damping * scale, torch.ones_like(scale))
    eye = torch.diag_embed(lam[..., None] * mask + (1.0 - mask))  # identity on padding
    x = torch.linalg.solve(fisher + eye, g[..., None])[..., 0]
    return par.block_scatter(x * mask)


def natural_gradient_counts(par: Parametrisation, probs: torch.Tensor, mean_counts: torch.Tensor,
                            grad: torch.Tensor, damping: float = 1e-8) -> torch.Tensor:
    """F⁻¹ ∇J for the Fisher of eq. 5.11 given by the mean counts, without forming the blocks.

    Each block is F_A = D + u 11ᵀ with D = diag(c̄_{A,i}/θ_{A,i}²), u = c̄_{A,|A|}/θ_{A,|A|}²,
    so (with the same damping as :func:`natural_gradient`, D' = D + λ_A) Sherman–Morrison gives
    x = D'⁻¹g − D'⁻¹1 · u 1ᵀD'⁻¹g / (1 + u 1ᵀD'⁻¹1): O(Q) time and memory for any grammar size.
    ``probs (K, P)``, ``mean_counts (K, P)``, ``grad (K, Q)`` → (K, Q)."""
    if par.n_params == 0:
        return grad.clone()
    probs = probs.to(DTYPE)
    c = mean_counts.to(DTYPE)
    N = par.last.numel()
    batch = grad.shape[:-1]
    D = c[..., par.free] / probs[..., par.free] ** 2
    u_nt = c[..., par.last] / probs[..., par.last] ** 2
    u = u_nt[..., par.param_nt]
    mx = torch.zeros(*batch, N, dtype=DTYPE).scatter_reduce(
        -1, par.param_nt.expand(*batch, -1), D + u, "amax", include_self=True)
    lam_nt = torch.where(mx > 0, damping * mx, torch.ones_like(mx))
    Dp = D + lam_nt[..., par.param_nt]
    a = grad.to(DTYPE) / Dp
    b = 1.0 / Dp
    sa = torch.zeros(*batch, N, dtype=DTYPE).index_add(-1, par.param_nt, a)
    sb = torch.zeros(*batch, N, dtype=DTYPE).index_add(-1, par.param_nt, b)
    coef = u_nt * sa / (1.0 + u_nt * sb)
    return a - b * coef[..., par.param_nt]


def _parametrisation(grammar: Grammar) -> Parametrisation:
    """The grammar's :class:`Parametrisation`, built once per grammar (a curriculum fits the
    same grammar once per stage)."""
    cached = grammar.__dict__.get("_npg_parametrisation")
    if cached is None:
        cached = Parametrisation(grammar)
        grammar.__dict__["_npg_parametrisation"] = cached
    return cached


def project_to_simplex(par: Parametrisation, probs: torch.Tensor, min_prob: float = 1e-6,
                       rows: torch.Tensor | None = None) -> torch.Tensor:
    """Euclidean projection of each nonterminal's probabilities onto {p ≥ min_prob, Σp = 1}.

    ``probs (..., P)`` → (..., P).  Nonterminals with a single production get probability 1.
    Vectorised over nonterminals (sort-based simplex projection).  ``rows``: bool over the
    nonterminals with a choice (``par.block_nt`` order) — only those are projected, the others
    are copied (for entries already in the set, e.g. the ones a step did not move)."""
    out = probs.to(DTYPE).clone()
    out[..., par.last[(par.nt_prods >= 0).sum(-1) == 1]] = 1.0  # single-production nonterminals
    idx = par.choice_prods if rows is None else par.choice_prods[rows]
    if idx.numel() == 0:
        return out
    mask = idx >= 0
    n = mask.sum(-1).to(DTYPE)  # (N,)
    eps = torch.as_tensor(min_prob, dtype=DTYPE)
    if bool((n * eps >= 1).any()):
        raise ConfigError(f"min_prob={min_prob} is too large for a nonterminal with {int(n.max())} productions")
    y = probs.to(DTYPE)[..., idx.clamp(min=0)] - eps
    y = torch.where(mask, y, torch.full_like(y, -1e300))
    s = 1.0 - n * eps  # target sum of y
    ys, _ = torch.sort(y, dim=-1, descending=True)
    cs = torch.cumsum(torch.where(ys > -1e299, ys, torch.zeros_like(ys)), -1)
    j = torch.arange(1, idx.shape[1] + 1, dtype=DTYPE)
    cond = (ys - (cs - s[:, None]) / j > 0) & (ys > -1e299)
    rho = (cond.to(DTYPE) * j).amax(-1).clamp(min=1)  # number of positive entries
    csr = torch.gather(cs, -1, (rho.long() - 1)[..., None])[..., 0]
    tau = (csr - s) / rho
    q = torch.clamp(y - tau[..., None], min=0.0) + eps
    out[..., idx[mask]] = q[..., mask]
    return out


# ---------------------------------------------------------------------------------------------
# Rprop step sizes
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RpropState:
    """Per-parameter learning rates ``rates (..., Q)`` and the previous gradient signs ``sign``."""

    rates: torch.Tensor
    sign: torch.Tensor


@dataclass(frozen=True)
class Rprop:
    """Rprop adaptation of one learning rate per parameter (Riedmiller & Braun 1992).

    If the (natural-)gradient component keeps its sign, its rate grows by ``eta_plus``; if the
    sign flips, the rate shrinks by ``eta_minus`` and that component is not moved this iteration
    (the Rprop⁻ rule), bounded to [``rate_min``, ``rate_max``].  ``mode="scaled"`` (default, the
    thesis' eq. 5.6) moves θ_i by γ_i·g_i; ``mode="sign"`` is classic Rprop, moving by γ_i·sign(g_i).
    """

    rate_init: float = 0.1
    eta_plus: float = 1.2
    eta_minus: float = 0.5
    rate_min: float = 1e-6
    rate_max: float = 10.0
    mode: str = "scaled"

    def init(self, like: torch.Tensor) -> RpropState:
        return RpropState(torch.full_like(like, self.rate_init, dtype=DTYPE), torch.zeros_like(like, dtype=DTYPE))

    def step(self, state: RpropState, grad: torch.Tensor) -> tuple[torch.Tensor, RpropState]:
        """(Δθ, new state) for the gradient ``grad`` (same shape as the state)."""
        s = torch.sign(grad)
        prod = s * state.sign
        rates = torch.where(prod > 0, state.rates * self.eta_plus,
                            torch.where(prod < 0, state.rates * self.eta_minus, state.rates))
        rates = rates.clamp(self.rate_min, self.rate_max)
        move = torch.where(prod < 0, torch.zeros_like(grad), grad if self.mode == "scaled" else s)
        new_sign = torch.where(prod < 0, torch.zeros_like(s), s)
        return rates * move, RpropState(rates, new_sign)


# ---------------------------------------------------------------------------------------------
# rollouts and the learning loop
# ---------------------------------------------------------------------------------------------
def policy_gradient(par: Parametrisation, probs: torch.Tensor, rollout: Rollout, baseline: bool = True) -> torch.Tensor:
    """Likelihood-ratio gradient (eq. 5.7) ⟨Σ_entries ∇ log p(α) (G − b)⟩ → (K, Q), accumulated
    from the derivations without forming per-path gradients (with the default credit and
    baseline this is exactly ⟨∇ log π(τ) (R(τ) − b)⟩)."""
    adv = rollout.advantages(baseline)
    der = rollout.derivations
    n = der.shape[1]
    w = torch.zeros(der.shape[0], par.n_productions, dtype=DTYPE)
    w.scatter_add_(1, der.reshape(der.shape[0], -1).clamp(min=0), adv.reshape(der.shape[0], -1))
    return log_policy_gradient(par, probs, w / n)


def _kl_clip(par: Parametrisation, probs: torch.Tensor, delta: torch.Tensor, max_kl: float) -> torch.Tensor:
    """Scale each nonterminal's step so that ½ Δθᵀ F_cat Δθ ≤ max_kl, with
    Δθᵀ F_cat Δθ = Σ_i Δθ_i²/θ_i + (Σ_i Δθ_i)²/θ_last (the categorical Fisher, §5.1 coordinates)."""
    N = par.last.numel()
    batch = delta.shape[:-1]
    quad = torch.zeros(*batch, N, dtype=DTYPE).index_add(-1, par.param_nt, delta ** 2 / probs[..., par.free])
    tot = torch.zeros(*batch, N, dtype=DTYPE).index_add(-1, par.param_nt, delta)
    kl = 0.5 * (quad + tot ** 2 / probs[..., par.last])
    scale = torch.where(kl > max_kl, torch.sqrt(max_kl / kl.clamp(min=1e-300)), torch.ones_like(kl))
    return delta * scale[..., par.param_nt]


@dataclass(frozen=True)
class NPGResult:
    """Learned probabilities ``probs (K, P)`` (one row per trial) and the per-iteration history
    (a :class:`pgm.history.History`, one record per iteration whose figures are lists over the
    trials): the column ``history[key]`` is a list (iterations) of lists (trials); keys ``return`` (mean return),
    ``return_std`` and every rollout stat; ``params`` when recorded: the probabilities at the
    start of every iteration and, from ``history.final``, the learned ones ((iterations + 1) × K × P)."""

    grammar: Grammar
    probs: torch.Tensor
    history: History

    def grammars(self) -> list[Grammar]:
        """One learned grammar per trial."""
        return [self.grammar.with_probs(p, normalize=True) for p in self.probs]


@dataclass(frozen=True)
class NPG:
    """Natural policy gradient for grammars (eq. 5.6–5.8) with Rprop learning rates.

    ``fit(task)`` runs ``iterations`` updates, each from ``samples`` paths per trial; ``trials``
    independent learners run as one batch.  ``damping``: relative Fisher damping; ``min_prob``:
    the simplex interior kept after each step; ``record_params``: store the probabilities of
    every iteration (and the final ones) in ``history["params"]`` (for small grammars).

    ``prior_visits`` κ ≥ 0 regularises the sample Fisher with κ/n pseudo-visits of every
    nonterminal at the current probabilities, F_A + (κ/n)·F_cat(θ_A) (= the count formula at
    c̄ + (κ/n)·p): a nonterminal seen v times in the batch then moves v/(v + κ) of its natural
    gradient step, so one noisy visit cannot make a rare state's choice deterministic, and every
    block is invertible.  ``normalize`` divides the advantages by the trial's return standard
    deviation (scale-free learning rates).  ``max_kl`` caps, per nonterminal and iteration, the
    KL divergence between its old and new production distribution (to second order,
    ½ Δθᵀ F_cat Δθ) by shrinking that nonterminal's step — a trust region that keeps a
    frequently visited early choice (e.g. tic-tac-toe's opening) from committing before the
    later choices it depends on have been learned.  Defaults reproduce the thesis' estimator."""

    iterations: int = 100
    samples: int = 500
    trials: int = 1
    rprop: Rprop = Rprop()
    damping: float = 1e-8
    min_prob: float = 1e-6
    baseline: bool = True
    record_params: bool = False
    natural: bool = True
    learning_rate: float | None = None  # constant rate instead of Rprop (REINFORCE)
    prior_visits: float = 0.0
    normalize: bool = False
    max_kl: float | None = None

    def _check(self):
        for name in ("iterations", "samples", "trials"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ConfigError(f"{name} must be a positive integer, got {v!r}")

    def direction(self, par: Parametrisation, probs: torch.Tensor, rollout: Rollout) -> torch.Tensor:
        """The ascent direction (K, Q): F⁻¹∇J (NPG) or ∇J (REINFORCE)."""
        grad = policy_gradient(par, probs, rollout, self.baseline)
        if self.normalize:
            sd = rollout.returns.to(DTYPE).std(-1, keepdim=True)
            grad = grad / torch.where(sd > 0, sd, torch.ones_like(sd))
        if not self.natural:
            return grad
        K, n = rollout.returns.shape
        der = rollout.derivations.reshape(K, -1)
        mean_counts = counts_from_derivations(der, par.n_productions) / n
        if self.prior_visits:
            mean_counts = mean_counts + (self.prior_visits / n) * probs
        return natural_gradient_counts(par, probs, mean_counts, grad, self.damping)

    def fit(self, task: Task, *, probs: torch.Tensor | None = None, seed: int | None = 0,
            generator: torch.Generator | None = None, desc: str | None = None) -> NPGResult:
        """Learn the production probabilities of ``task.grammar`` for ``task``'s return.

        ``probs``: start (P,) or (K, P); default the grammar's own probabilities."""
        self._check()
        grammar = task.grammar
        par = _parametrisation(grammar)
        if generator is None:
            generator = torch.Generator().manual_seed(0 if seed is None else int(seed))
        K = self.trials
        # checked (shape (P,) or (K, P), finite, non-negative); the projection below normalises
        p0 = production_probs(grammar, probs, batch=K, normalize=False)
        p = project_to_simplex(par, p0.expand(K, -1).clone(), self.min_prob)
        state = self.rprop.init(par.theta(p))
        records = []
        for _ in progress(range(self.iterations), total=self.iterations, desc=desc or type(self).__name__):
            ro = task.rollout(p, self.samples, generator)
            R = ro.returns.to(DTYPE)
            rec = {"return": R.mean(-1).tolist(),
                   "return_std": R.std(-1).tolist() if R.shape[-1] > 1 else [0.0] * K}
            if self.record_params:
                rec["params"] = p.tolist()
            for key, v in ro.stats.items():
                rec[key] = v.to(DTYPE).mean(-1).tolist()
            records.append(Record(rec))
            d = self.direction(par, p, ro)
            if self.learning_rate is not None:
                delta = self.learning_rate * d
            else:
                delta, state = self.rprop.step(state, d)
            if self.max_kl is not None:
                delta = _kl_clip(par, p, delta, self.max_kl)
            theta = par.theta(p) + delta
            # Only the nonterminals this step moved can leave the simplex (e.g. a cleaning stage
            # visits a few hundred of the grammar's 15,000 boards).
            moved = (delta != 0).reshape(-1, delta.shape[-1]).any(0)
            rows = (moved[par.blocks.clamp(min=0)] & (par.blocks >= 0)).any(-1)
            p = project_to_simplex(par, par.probs(theta), self.min_prob, rows=rows)
        history = History(records, final={"params": p.tolist()} if self.record_params else None)
        return NPGResult(grammar, p, history)


@dataclass(frozen=True)
class Reinforce(NPG):
    """Plain REINFORCE (Williams 1992): the vanilla likelihood-ratio gradient (eq. 5.7, average
    return baseline) with a constant ``learning_rate``, projected back into the simplex."""

    natural: bool = False
    learning_rate: float | None = 1e-3


def curriculum(method: NPG, tasks, *, probs: torch.Tensor | None = None, seed: int | None = 0) -> list[NPGResult]:
    """Run ``method.fit`` on each task in turn (a curriculum, e.g. the cleaning stages by number
    of markers), each stage starting from the previous stage's probabilities; one random stream
    for all stages.  Returns one :class:`NPGResult` per stage (the last holds the final policy)."""
    generator = torch.Generator().manual_seed(0 if seed is None else int(seed))
    out = []
    for i, task in enumerate(tasks):
        res = method.fit(task, probs=probs, generator=generator, desc=f"stage {i + 1}/{len(tasks)}")
        probs = res.probs
        out.append(res)
    return out
