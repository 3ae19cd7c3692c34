"""A mixture of ProMPs over segments, as a Pyro model with exactly enumerated components.

Every segment s_n (a (T_n, D) trajectory piece; lengths may differ) belongs to one of K
primitives: ``k_n ~ Categorical(lambda)``, and given k_n its weights w ~ N(mu_k, Sigma_k) are
integrated out analytically, so the segment's likelihood is the ProMP marginal
(eq. 2.5/2.6, :meth:`pgm.promp.ProMP.log_prob`; or the per-step product of eq. 3.1-3.2 with
``likelihood="steps"``).  The component site is enumerated exactly by Pyro::

    from pyro.infer import TraceEnum_ELBO
    from pgm.models.promp_mixture import promp_mixture_model, mixture_params, responsibilities

    params = mixture_params(library)                 # weights, means, covs, obs_cov, basis
    elbo = TraceEnum_ELBO(max_plate_nesting=1)
    loglik = -elbo.loss(promp_mixture_model, lambda *a, **k: None, segments, **params)
    r = responsibilities(segments, **params)         # (N, K) exact posterior
    labels = map_components(segments, **params)      # infer_discrete, temperature 0

With every latent site enumerated and an empty guide, the ELBO *is* the log marginal
likelihood sum_n log sum_k lambda_k p(s_n | theta_k) (tested).
"""

from __future__ import annotations

from dataclasses import dataclass

import pyro
import pyro.distributions as dist
import torch
from pyro.infer import TraceEnum_ELBO, config_enumerate, infer_discrete
from pyro.ops.indexing import Vindex

from pgm.errors import DataError
from pgm.likelihood import step_log_likelihood
from pgm.promp import DTYPE, Basis, Library, ProMP, _as_traj_list, _concat, _layout

__all__ = ["SegmentBatch", "mixture_params", "segment_log_likelihoods", "promp_mixture_model",
           "mixture_log_likelihood", "enumerated_log_likelihood", "responsibilities", "map_components",
           "sample_components"]


@dataclass(frozen=True, eq=False)
class SegmentBatch:
    """Segments of different lengths, concatenated once for repeated likelihood evaluations.

    ``SegmentBatch(segments, basis)`` with ``segments`` a list of (T_n, D) tensors.  Any function
    of this module accepts either the list or a SegmentBatch built for the same basis.
    """

    x: torch.Tensor
    starts: torch.Tensor
    lengths: torch.Tensor
    layout: object
    basis: Basis

    @classmethod
    def build(cls, segments, basis: Basis) -> "SegmentBatch":
        trajs = _as_traj_list(segments, "segments")
        x, starts, lengths = _concat(trajs)
        return cls(x, starts, lengths, _layout(starts, lengths, x.shape[0], basis), basis)

    def __len__(self) -> int:
        return int(self.lengths.shape[0])

    @property
    def n_dof(self) -> int:
        return int(self.x.shape[1])


def _batch(segments, basis: Basis) -> SegmentBatch:
    if isinstance(segments, SegmentBatch):
        if segments.basis != basis:
            raise DataError("the SegmentBatch was built for another basis")
        return segments
    return SegmentBatch.build(segments, basis)


def mixture_params(library: Library) -> dict:
    """The keyword arguments of :func:`promp_mixture_model` for a :class:`pgm.promp.Library`.

    All primitives must share one basis.  Returns ``weights (K,)``, ``means (K, D*B)``,
    ``covs (K, D*B, D*B)``, ``obs_cov (K, D, D)``, ``basis``.
    """
    basis = library.promps[0].basis
    if any(p.basis != basis for p in library.promps):
        raise DataError("mixture_params needs primitives that share one basis")
    return {
        "weights": library.weights,
        "means": torch.stack([p.mean_w for p in library.promps]),
        "covs": torch.stack([p.cov_w for p in library.promps]),
        "obs_cov": torch.stack([p.obs_cov for p in library.promps]),
        "basis": basis,
    }


def segment_log_likelihoods(segments, means, covs, obs_cov, basis: Basis, likelihood: str = "joint") -> torch.Tensor:
    """log p(s_n | theta_k) for every segment and component: (N, K), weights integrated out.

    ``means`` (K, D*B), ``covs`` (K, D*B, D*B), ``obs_cov`` (D, D) shared or (K, D, D).
    ``likelihood``: "joint" (exact marginal of vec(s), eq. 2.5; Woodbury, batched over
    segments) or "steps" (independent time steps, eq. 3.1-3.2, by
    :func:`pgm.likelihood.step_log_likelihood`).  Differentiable in the parameters.  "joint":
    one batched evaluation per component (K is small; segments are not looped); "steps": one
    evaluation for all components.
    """
    batch = _batch(segments, basis)
    means = torch.as_tensor(means, dtype=DTYPE)
    covs = torch.as_tensor(covs, dtype=DTYPE)
    obs_cov = torch.as_tensor(obs_cov, dtype=DTYPE)
    if means.ndim != 2 or covs.ndim != 3 or covs.shape[0] != means.shape[0]:
        raise DataError(f"means must be (K, D*B) and covs (K, D*B, D*B); got {tuple(means.shape)} and {tuple(covs.shape)}")
    k = means.shape[0]
    obs = obs_cov.expand(k, *obs_cov.shape[-2:]) if obs_cov.ndim == 2 else obs_cov
    if likelihood not in ("joint", "steps"):
        raise DataError(f"likelihood must be 'joint' or 'steps', got {likelihood!r}")
    if means.shape[1] != batch.n_dof * basis.n_basis:
        raise DataError(f"segments have D={batch.n_dof}, the means have {means.shape[1]} = D*B entries "
                        f"with B={basis.n_basis}")
    promps = [ProMP(basis, means[j], covs[j], obs[j]) for j in range(k)]
    if likelihood == "steps":  # the per-step likelihood of every sample under every component at once
        _, z = batch.layout.samples()
        steps = step_log_likelihood(batch.x, z, promps)                  # (sum T_n, K)
        return torch.segment_reduce(steps, "sum", lengths=batch.lengths, axis=0)
    return torch.stack([p._joint_log_prob(batch.x, batch.layout) for p in promps], -1)


def promp_mixture_model(segments, weights, means, covs, obs_cov, basis: Basis, likelihood: str = "joint"):
    """Pyro model: a component per segment (enumerable ``Categorical`` site "component"
    under ``pyro.plate("segments")``) and the segment's ProMP marginal likelihood.

    Args: ``segments`` list of (T_n, D) tensors (different lengths allowed) or a
    :class:`SegmentBatch`; ``weights`` (K,) mixing weights lambda; ``means`` (K, D*B);
    ``covs`` (K, D*B, D*B); ``obs_cov`` (D, D) or (K, D, D); ``basis`` shared by all components;
    ``likelihood`` "joint" (eq. 2.5) or "steps" (eq. 3.1-3.2).  The parameters may be
    ``pyro.param`` tensors (e.g. for MAP by SVI).  The likelihood enters as
    ``pyro.factor("obs", ...)`` because w is integrated out in closed form.
    Returns the component tensor (N,).  Decorated with ``config_enumerate``.
    """
    ll = segment_log_likelihoods(segments, means, covs, obs_cov, basis, likelihood)  # (N, K)
    n = ll.shape[0]
    with pyro.plate("segments", n):
        k = pyro.sample("component", dist.Categorical(probs=torch.as_tensor(weights, dtype=DTYPE)))
        pyro.factor("obs", Vindex(ll)[torch.arange(n), k])
    return k


promp_mixture_model = config_enumerate(promp_mixture_model)


def _empty_guide(*args, **kwargs):
    pass


def mixture_log_likelihood(segments, weights, means, covs, obs_cov, basis, likelihood="joint") -> torch.Tensor:
    """Closed form: sum_n log sum_k lambda_k p(s_n | theta_k) (a 0-dim tensor)."""
    ll = segment_log_likelihoods(segments, means, covs, obs_cov, basis, likelihood)
    logw = torch.as_tensor(weights, dtype=DTYPE).log()
    return torch.logsumexp(ll + logw, -1).sum()


def enumerated_log_likelihood(segments, weights, means, covs, obs_cov, basis, likelihood="joint") -> torch.Tensor:
    """The same quantity computed by Pyro: minus ``TraceEnum_ELBO`` with an empty guide.

    Every latent site is enumerated in the model, so the ELBO is exact.  Differentiable.
    """
    elbo = TraceEnum_ELBO(max_plate_nesting=1)
    args = (segments, weights, means, covs, obs_cov, basis, likelihood)
    needs_grad = torch.is_grad_enabled() and any(isinstance(t, torch.Tensor) and t.requires_grad
                                                 for t in (weights, means, covs, obs_cov))
    if needs_grad:
        return -elbo.differentiable_loss(promp_mixture_model, _empty_guide, *args)
    return torch.tensor(-elbo.loss(promp_mixture_model, _empty_guide, *args), dtype=DTYPE)


def responsibilities(segments, weights, means, covs, obs_cov, basis, likelihood="joint") -> torch.Tensor:
    """Exact posterior p(k_n = k | s_n): (N, K), from the enumerated log-probabilities."""
    ll = segment_log_likelihoods(segments, means, covs, obs_cov, basis, likelihood)
    return torch.softmax(ll + torch.as_tensor(weights, dtype=DTYPE).log(), -1)


def _discrete(segments, weights, means, covs, obs_cov, basis, likelihood, temperature):
    model = infer_discrete(promp_mixture_model, first_available_dim=-2, temperature=temperature)
    tr = pyro.poutine.trace(model).get_trace(segments, weights, means, covs, obs_cov, basis, likelihood)
    n = tr.nodes["segments"]["value"].shape[0] if "segments" in tr.nodes else None
    value = tr.nodes["component"]["value"]
    return value.reshape(n) if n is not None else value


def map_components(segments, weights, means, covs, obs_cov, basis, likelihood="joint") -> torch.Tensor:
    """Most probable component of every segment by ``infer_discrete`` (temperature 0): (N,) long."""
    return _discrete(segments, weights, means, covs, obs_cov, basis, likelihood, 0)


def sample_components(segments, weights, means, covs, obs_cov, basis, likelihood="joint") -> torch.Tensor:
    """One posterior sample of every segment's component by ``infer_discrete`` (temperature 1): (N,)."""
    return _discrete(segments, weights, means, covs, obs_cov, basis, likelihood, 1)
