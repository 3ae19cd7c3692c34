"""Statistical test helpers for users' own tests (and ours).

Two questions come up again and again when testing probabilistic code:

* *Do sampled discrete outcomes follow the exact probabilities?* -- sentences of a grammar,
  segment labels, parse trees.  :func:`discrete_gof` returns Pearson's chi-square p-value
  after lumping rare outcomes so that the chi-square approximation holds;
  :func:`assert_discrete_gof` raises an ``AssertionError`` with a readable table when the fit
  is bad.  It follows :func:`pyro.distributions.testing.gof.multinomial_goodness_of_fit` (same
  use: a p-value compared with a failure rate) but fixes three traps of that helper, which is
  why the statistic is computed here: (1) a sampled outcome of probability zero makes Pyro's
  helper return ``inf``, i.e. *pass* -- here it fails at once; (2) Pyro's ``chi2sf`` sums a
  truncated series and returns p ~ 1 for large statistics (chi^2 = 500 on 11 degrees of
  freedom gives 1.0 instead of 3e-100), so a grossly wrong sampler passes -- here the survival
  function is scipy's; (3) Pyro divides by the binomial variance n p (1 - p) but uses the
  chi^2_{k-1} reference of Pearson's n p form -- here it is Pearson's statistic throughout.
* *Do ProMP samples have the analytic moments?* -- :func:`assert_promp_moments` compares the
  per-step sample mean and standard deviation with :meth:`pgm.promp.ProMP.mean` and
  :meth:`~pgm.promp.ProMP.std`; the tolerances follow from the sample size (z-scores with a
  Bonferroni correction over all T*D checks), so nothing is hand-tuned.

Example (pytest)::

    from pgm.testing import assert_discrete_gof, assert_promp_moments

    def test_labels():
        samples = [sample_label(rng) for _ in range(5000)]
        assert_discrete_gof(samples, {"a": 0.2, "b": 0.5, "c": 0.3})

    def test_promp_sampler():
        assert_promp_moments(promp, promp.sample(4000, 50, generator=g))

Each check fails spuriously with probability about ``threshold`` / ``failure_rate``
(1e-3 by default); use fixed seeds in tests.
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Hashable, Iterable, Mapping

import torch

__all__ = ["discrete_gof", "assert_discrete_gof", "promp_moment_zscores", "assert_promp_moments"]

_OTHER = "<other outcomes>"


def _bins(samples: Iterable[Hashable], probs: Mapping[Hashable, float], min_expected: float):
    """Counts and probabilities after lumping; also the sampled impossible outcomes."""
    counts = Counter(samples)
    n = sum(counts.values())
    if n == 0:
        raise ValueError("discrete_gof needs at least one sample")
    p = {}
    for k, v in probs.items():
        v = float(v)
        if not (v >= 0 and math.isfinite(v)):
            raise ValueError(f"probability of {k!r} is {v!r}; probabilities must be finite and >= 0")
        p[k] = v
    total = sum(p.values())
    if total > 1 + 1e-6:
        raise ValueError(f"probabilities sum to {total:.9g} > 1")
    residual = max(0.0, 1.0 - total)
    if residual <= 1e-9:
        residual = 0.0
    unknown = {k: c for k, c in counts.items() if k not in p}
    impossible = {k: c for k, c in counts.items() if k in p and p[k] == 0.0}
    if residual == 0.0:
        impossible.update(unknown)
    # bins: listed outcomes with p > 0, plus one lumped bin for the residual mass / unknowns
    bins = [(k, v, counts.get(k, 0)) for k, v in p.items() if v > 0]
    other_p = residual
    other_c = sum(unknown.values()) if residual > 0 else 0
    bins.sort(key=lambda b: b[1])
    # lump rare outcomes (expected count below min_expected) into the "other" bin
    while bins and (bins[0][1] * n < min_expected or (other_p > 0 and other_p * n < min_expected)):
        if len(bins) == 1 and other_p == 0:
            break
        _, bp, bc = bins.pop(0)
        other_p += bp
        other_c += bc
    keys = [b[0] for b in bins]
    ps = [b[1] for b in bins]
    cs = [b[2] for b in bins]
    if other_p > 0:
        keys.append(_OTHER)
        ps.append(other_p)
        cs.append(other_c)
    return keys, ps, cs, n, impossible


def discrete_gof(samples: Iterable[Hashable], probs: Mapping[Hashable, float], *,
                 min_expected: float = 5.0) -> float:
    """Goodness of fit of sampled discrete outcomes to exact probabilities: a p-value in [0, 1].

    Args:
        samples: sampled outcomes (any hashables: strings, tuples of terminals, label ids).
        probs: ``{outcome: probability}``.  It may list only part of the support: the missing
            mass (1 - sum) becomes one bin that also receives every sampled outcome not listed.
            If the probabilities sum to one, an unlisted sampled outcome is impossible.
        min_expected: outcomes with an expected count ``n * p`` below this are lumped together
            (smallest first) so that the chi-square approximation is valid.

    Returns Pearson's chi-square p-value (Pyro's ``multinomial_goodness_of_fit``): uniform on
    [0, 1] when the samples follow ``probs``, close to 0 otherwise.  A sampled outcome with
    probability zero gives 0.0.
    """
    from scipy.stats import chi2

    keys, ps, cs, n, impossible = _bins(samples, probs, min_expected)
    if impossible:
        return 0.0
    if len(keys) < 2:
        return 1.0  # one bin holds all the mass (and, with no impossible outcome, all samples)
    total = sum(ps)
    stat = sum((c - n * p / total) ** 2 / (n * p / total) for p, c in zip(ps, cs))
    return float(chi2.sf(stat, len(keys) - 1))


def assert_discrete_gof(samples: Iterable[Hashable], probs: Mapping[Hashable, float], threshold: float = 1e-3,
                        *, min_expected: float = 5.0) -> float:
    """Assert that sampled outcomes follow ``probs`` (p-value of :func:`discrete_gof` > threshold).

    Raises ``AssertionError`` naming impossible sampled outcomes, or showing the bins with the
    largest standardised deviations.  Returns the p-value.
    """
    samples = list(samples)
    keys, ps, cs, n, impossible = _bins(samples, probs, min_expected)
    if impossible:
        shown = ", ".join(f"{k!r} ({c}x)" for k, c in list(impossible.items())[:5])
        raise AssertionError(f"sampled outcomes with probability zero: {shown}")
    pval = discrete_gof(samples, probs, min_expected=min_expected)
    if not pval > threshold:
        total = sum(ps)
        rows = sorted(zip(keys, ps, cs), key=lambda r: -abs(r[2] - n * r[1] / total) / math.sqrt(n * r[1] / total))
        table = "; ".join(f"{k!r}: expected {n * p / total:.1f}, observed {c}" for k, p, c in rows[:5])
        raise AssertionError(f"samples do not follow the probabilities (chi-square p = {pval:.3g} <= "
                             f"{threshold:g}, n = {n}); largest deviations: {table}")
    return pval


def promp_moment_zscores(promp, samples: torch.Tensor, observation_noise: bool = False):
    """z-scores of the per-step sample mean and variance of ProMP samples.

    ``samples`` (n, T, D) are supposed to come from ``promp`` on linspace(0, 1, T).  Returns
    ``(z_mean, z_var)``, both (T, D): ``z_mean = (mean - mu) / (sigma / sqrt(n))`` and
    ``z_var = (s^2 / sigma^2 - 1) / sqrt(2 / (n - 1))`` (the standardised chi-square of a
    Gaussian sample variance).  sigma is :meth:`ProMP.std` with the same ``observation_noise``
    as the sampler (default False, like :meth:`ProMP.sample`).
    """
    x = torch.as_tensor(samples, dtype=torch.float64)
    if x.ndim != 3 or x.shape[-1] != promp.n_dof:
        raise ValueError(f"samples must have shape (n, T, {promp.n_dof}), got {tuple(x.shape)}")
    n, T, _ = x.shape
    if n < 10:
        raise ValueError("moment checks need at least 10 samples")
    mu = promp.mean(T)
    var = promp.std(T, observation_noise=observation_noise) ** 2
    if not float(var.max()) > 0:
        raise ValueError("the ProMP has zero variance everywhere; moment z-scores are undefined")
    # steps pinned by a via-point have (numerically) zero variance: no variance test there,
    # and the mean is compared on the scale of 1e-5 of the largest standard deviation
    floor = 1e-10 * var.max()
    pinned = var < floor
    z_mean = (x.mean(0) - mu) / (var.clamp_min(floor) / n).sqrt()
    s2 = x.var(0, unbiased=True)
    z_var = torch.where(pinned, torch.zeros_like(s2), (s2 / var.clamp_min(floor) - 1.0) / math.sqrt(2.0 / (n - 1)))
    return z_mean, z_var


def assert_promp_moments(promp, samples: torch.Tensor, failure_rate: float = 1e-3,
                         observation_noise: bool = False) -> dict:
    """Assert that ProMP samples (n, T, D) have the analytic per-step mean and std.

    Each of the 2*T*D z-scores of :func:`promp_moment_zscores` must stay below the two-sided
    Gaussian quantile at ``failure_rate / (2 T D)`` (Bonferroni), so the whole check fails
    spuriously with probability about ``failure_rate`` whatever n, T and D are.  (The variance
    z-score uses the normal approximation of the chi-square, accurate for n >= 100 or so.)
    Returns ``{"max_abs_z_mean", "max_abs_z_var", "bound"}``.
    """
    from scipy.stats import norm

    z_mean, z_var = promp_moment_zscores(promp, samples, observation_noise)
    m = 2 * z_mean.numel()
    bound = float(norm.isf(failure_rate / (2.0 * m)))
    zm = float(z_mean.abs().max())
    zv = float(z_var.abs().max())
    out = {"max_abs_z_mean": zm, "max_abs_z_var": zv, "bound": bound}
    if zm > bound:
        t, d = divmod(int(z_mean.abs().argmax()), z_mean.shape[1])
        raise AssertionError(f"sample mean differs from the ProMP mean: |z| = {zm:.2f} > {bound:.2f} "
                             f"at step {t}, DoF {d}")
    if zv > bound:
        t, d = divmod(int(z_var.abs().argmax()), z_var.shape[1])
        raise AssertionError(f"sample variance differs from the ProMP variance: |z| = {zv:.2f} > {bound:.2f} "
                             f"at step {t}, DoF {d}")
    return out
