import math

import pytest
import torch

from pgm.promp import ProMP, RBFBasis
from pgm.testing import assert_discrete_gof, assert_promp_moments, discrete_gof, promp_moment_zscores

F64 = torch.float64
PROBS = {"a": 0.5, "b": 0.3, "c": 0.15, "d": 0.05}


def _draw(probs, n, seed):
    keys = list(probs)
    g = torch.Generator().manual_seed(seed)
    idx = torch.multinomial(torch.tensor([probs[k] for k in keys], dtype=F64), n, replacement=True, generator=g)
    return [keys[i] for i in idx.tolist()]


def test_discrete_gof_passes_on_the_right_distribution():
    pvals = [discrete_gof(_draw(PROBS, 2000, seed), PROBS) for seed in range(20)]
    assert all(0.0 <= p <= 1.0 for p in pvals)
    # p-values of a correct sampler are roughly uniform: not all tiny, not all one
    assert min(pvals) > 1e-4 and sum(p < 0.5 for p in pvals) >= 3 and sum(p > 0.5 for p in pvals) >= 3
    assert_discrete_gof(_draw(PROBS, 2000, 0), PROBS)


def test_discrete_gof_fails_on_a_perturbed_distribution():
    wrong = {"a": 0.45, "b": 0.35, "c": 0.15, "d": 0.05}
    samples = _draw(PROBS, 5000, 1)
    assert discrete_gof(samples, wrong) < 1e-3
    with pytest.raises(AssertionError, match="do not follow"):
        assert_discrete_gof(samples, wrong)


def test_sampled_zero_probability_outcome_fails_clearly():
    samples = _draw(PROBS, 1000, 2) + ["e"]
    assert discrete_gof(samples, {**PROBS, "e": 0.0}) == 0.0
    with pytest.raises(AssertionError, match="probability zero: 'e'"):
        assert_discrete_gof(samples, {**PROBS, "e": 0.0})
    with pytest.raises(AssertionError, match="probability zero"):
        assert_discrete_gof(samples, PROBS)  # not listed, and the listed mass is already 1


def test_rare_outcomes_are_lumped_and_partial_support_is_allowed():
    # geometric distribution over sentences of a^k: infinite support, listed up to k = 30
    probs = {("a",) * k: 0.5 ** k for k in range(1, 31)}
    g = torch.Generator().manual_seed(3)
    ks = (torch.distributions.Geometric(probs=torch.tensor(0.5, dtype=F64)).sample((3000,)) + 1).long()
    samples = [("a",) * int(k) for k in ks]
    p = assert_discrete_gof(samples, probs)  # rare tail lumped, no "use more samples" error
    assert p > 1e-3
    # only the three most likely outcomes listed: the rest is one residual bin
    partial = {k: v for k, v in probs.items() if len(k) <= 3}
    assert discrete_gof(samples, partial) > 1e-3
    # a wrong geometric rate is detected
    wrong = {("a",) * k: 0.4 * 0.6 ** (k - 1) for k in range(1, 31)}
    assert discrete_gof(samples, wrong) < 1e-3


def test_discrete_gof_input_errors():
    with pytest.raises(ValueError, match="sum to"):
        discrete_gof(["a"], {"a": 0.7, "b": 0.6})
    with pytest.raises(ValueError, match="at least one sample"):
        discrete_gof([], PROBS)


def _promp(seed=0):
    g = torch.Generator().manual_seed(seed)
    b = RBFBasis(5)
    a = torch.randn(10, 10, dtype=F64, generator=g)
    return ProMP(b, torch.randn(10, dtype=F64, generator=g), 0.1 * a @ a.T, 0.02 * torch.eye(2, dtype=F64))


def test_promp_moments_pass_on_right_and_fail_on_perturbed():
    p = _promp()
    samples = p.sample(3000, 20, generator=torch.Generator().manual_seed(0))
    info = assert_promp_moments(p, samples)
    assert info["max_abs_z_mean"] < info["bound"] and info["max_abs_z_var"] < info["bound"]
    # the bound comes from the number of checks (Bonferroni), not from a hand-tuned tolerance
    from scipy.stats import norm
    assert math.isclose(info["bound"], norm.isf(1e-3 / (2 * 2 * 20 * 2)))
    # shift the mean by a quarter of the smallest std: detected
    std = p.std(20).min()
    shifted = ProMP(p.basis, p.mean_w + 0.25 * std, p.cov_w, p.obs_cov)
    with pytest.raises(AssertionError, match="sample mean"):
        assert_promp_moments(shifted, samples)
    # inflate the covariance by 30 %: detected by the variance check
    wider = ProMP(p.basis, p.mean_w, 1.3 * p.cov_w, 1.3 * p.obs_cov)
    with pytest.raises(AssertionError, match="sample variance"):
        assert_promp_moments(wider, samples)


def test_promp_moment_zscores_shapes_and_errors():
    p = _promp(1)
    zm, zv = promp_moment_zscores(p, p.sample(200, 7, generator=torch.Generator().manual_seed(1)))
    assert zm.shape == (7, 2) and zv.shape == (7, 2)
    with pytest.raises(ValueError, match="shape"):
        promp_moment_zscores(p, torch.zeros(100, 7, 3, dtype=F64))


def test_discrete_gof_equals_scipy_pearson_chisquare():
    from scipy.stats import chisquare

    samples = _draw(PROBS, 800, 5)
    counts = [samples.count(k) for k in PROBS]
    expected = [800 * PROBS[k] for k in PROBS]
    assert math.isclose(discrete_gof(samples, PROBS), chisquare(counts, expected).pvalue, rel_tol=1e-9)
    # a grossly wrong distribution gives a tiny p-value (not ~1, as a truncated series would)
    assert discrete_gof(samples, {"a": 0.05, "b": 0.15, "c": 0.3, "d": 0.5}) < 1e-50
