"""ProbS by stochastic variational inference: ``ProbS("svi")`` (the SVI swap of thesis §3.3).

The same Pyro model as ProbS's E-step: the library (means, Cholesky factors of the weight-space
covariances, per-DoF noise, mixing weights) are ``pyro.param`` s and each demonstration is
``pyro.sample(f"demo_{i}", SegmentedTrajectory(graph, library, temperature=κ), obs=x)``: the
exact (tempered) evidence summed over all segmentations.  The guide is empty, so every unknown
is a point estimate and Adam climbs the tempered evidence Σ_τ log Z_κ(τ) — the objective ProbS's
tempered EM climbs, so the two compare on one scale.

Gradient steps alone cannot change the library's size, so the fit runs in *phases*, as ProbS
alternates E- and M-steps::

    start:  the first library of the chosen start (``init``: "prior", "annealed",
            "over-segmentation", "rests" or labelled segmentations; "auto" runs the
            starts of ProbS's AUTO_STARTS and keeps the highest objective)
    repeat: SVI phase: up to ``svi_steps`` Adam steps on the tempered evidence, each on a random
                batch of :data:`BATCH` demonstrations (scaled to all of them); the phase ends
                early when the objective has stopped rising
            E-step: MAP segmentations under the phase's library
            until the MAP segmentations and K repeat (converged) or ``max_iter`` phases
            between phases: ProbS's M-step — G-means on the projections of the MAP segments,
            warm-started from the MAP labels (a primitive with fewer than ``min_support`` MAP
            segments is dropped), decides K, and the weighted EM-GMM from those labels gives
            the next phase's start

So K adapts between phases (G-means splits a primitive whose segments are not Gaussian and
drops an unused one), and within a phase SVI climbs the exact tempered evidence itself rather
than its EM lower bound.  (Restarting each phase from the moments of the MAP segments alone,
without the weighted EM-GMM, over-split the letters: K = 10, boundary F1 0.68.)  The ``"annealed"`` start lowers the temperature over the first phases (ProbS's
schedule, one factor per phase).
"""

from __future__ import annotations

import dataclasses

import torch

from pgm.progress import progress

DTYPE = torch.float64
#: relative rise of the objective over the last ``PATIENCE`` steps below which a phase ends
PHASE_TOL = 1e-4
PATIENCE = 10
#: demonstrations per SVI step (a random subset, the objective scaled up by N / batch)
BATCH = 8


def fit_svi(algo, ctx):
    """``ProbS("svi").fit``'s work: the run from ``algo.init`` (all of ProbS's AUTO_STARTS
    with ``"auto"``, the highest objective kept)."""
    from .probs import AUTO_STARTS

    if algo.svi_steps < 1:
        from pgm.errors import ConfigError

        raise ConfigError("svi_steps must be at least 1")
    from .tasks import single_thread

    starts = AUTO_STARTS if isinstance(algo.init, str) and algo.init == "auto" else (algo.init,)
    with single_thread():  # many mid-sized ops per step: extra threads mostly synchronise
        runs = [_fit_from(algo, ctx, s) for s in starts]
    best = max(runs, key=lambda r: r.objective)
    alternatives = tuple({"start": r.start, "objective": r.objective, "n_primitives": r.n_primitives,
                          "n_iter": r.n_iter, "converged": r.converged} for r in runs)
    return dataclasses.replace(best, alternatives=alternatives if len(runs) > 1 else ())


def _fit_from(algo, ctx, start):
    from .probs import ProbSResult, _relabel_library

    generator = torch.Generator().manual_seed(algo.seed)
    library, schedule = algo._first_library(ctx, start, generator)
    name = start if isinstance(start, str) else "given"
    history, prev, converged = [], None, False
    maps, alphas, ll, obj, phase = [], [], float("nan"), float("nan"), 0
    for phase in range(1, algo.max_iter + 1):
        kappa = ctx.kappa * (schedule[phase - 1] if phase <= len(schedule) else 1.0)
        library = svi_phase(algo, ctx, library, kappa, history, phase)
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


def svi_phase(algo, ctx, library, kappa, history, phase):
    """Up to ``algo.svi_steps`` Adam steps (rate ``algo.svi_lr``) on Σ_τ log Z_κ(τ) from
    ``library``; appends one history record per step and returns the fitted library."""
    import pyro
    import pyro.optim
    from pyro.distributions import constraints
    from pyro.infer import SVI, Trace_ELBO

    from pgm.linalg import cholesky
    from pgm.models.segmentation import SegmentedTrajectory
    from pgm.promp import Library, ProMP

    demos, graphs = ctx.demos, ctx.graphs
    basis = library[0].basis
    K = len(library)
    mu0 = torch.stack([p.mean_w for p in library.promps])
    L0 = cholesky(torch.stack([p.cov_w for p in library.promps]), "cov_w")
    obs0 = torch.stack([p.obs_cov.diagonal() for p in library.promps])
    lam0 = library.weights
    ti = algo._ti_mode()
    scale = float(sum(x.shape[0] for x in demos))

    def build(mu, L, obs, lam):
        return Library(tuple(ProMP(basis, mu[k], L[k] @ L[k].T, torch.diag(obs[k])) for k in range(K)), lam)

    n = len(demos)
    batch = min(BATCH, n)

    def model(idx):
        lib = build(pyro.param("probs_mu", mu0.clone()),
                    pyro.param("probs_scale_tril", L0.clone(), constraint=constraints.lower_cholesky),
                    pyro.param("probs_obs_var", obs0.clone(), constraint=constraints.positive),
                    pyro.param("probs_weights", lam0.clone(), constraint=constraints.simplex))
        with pyro.poutine.scale(scale=1.0 / scale):
            for i in pyro.plate("demos", n, subsample=idx):  # one site per demonstration of the batch
                pyro.sample(f"demo_{i}", SegmentedTrajectory(graphs[i], lib, translation_invariant=ti,
                                                              offset_scale=ctx.offset_scale, temperature=kappa),
                            obs=demos[i])

    def guide(idx):
        pass

    gen = torch.Generator().manual_seed(algo.seed + 7919 * phase)

    with pyro.get_param_store().scope():  # the user's parameter store is left as it was
        svi = SVI(model, guide, pyro.optim.Adam({"lr": algo.svi_lr}), loss=Trace_ELBO())
        objs = []
        start = len(history)
        for step in progress(range(1, algo.svi_steps + 1), desc=f"SVI phase {phase}"):
            idx = torch.randperm(n, generator=gen)[:batch]
            objs.append(-svi.step(idx) * scale)
            history.append({"iteration": start + step, "phase": phase, "n_primitives": K, "objective": objs[-1],
                            "temperature": kappa, "log_likelihood": float("nan"),
                            "active_transitions": float("nan"), "changed": True})
            if len(objs) > PATIENCE and objs[-1] - objs[-1 - PATIENCE] <= PHASE_TOL * abs(objs[-1]):
                break
        store = pyro.get_param_store()
        return build(store["probs_mu"].detach(), store["probs_scale_tril"].detach(),
                     store["probs_obs_var"].detach(), store["probs_weights"].detach())
