"""Weighted EM-GMM (eq. 3.25) and G-means (Hamerly & Elkan 2003) against oracles."""

import math

import pytest
import scipy.stats
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pgm.inference.gmeans import (ad_critical_value, ad_pvalue, anderson_darling, effective_sample_size, gmeans,
                              kmeans)
from pgm.inference.gmm import GaussianMixture, fit_weighted_gmm, gaussian_log_prob
from pgm.errors import DataError
from pgm.metrics import adjusted_rand_index

F64 = torch.float64


def _blobs(seed, n=80, d=3, k=3, sep=10.0):
    g = torch.Generator().manual_seed(seed)
    centres = sep * torch.randn(k, d, generator=g, dtype=F64)
    x = torch.cat([centres[i] + torch.randn(n, d, generator=g, dtype=F64) for i in range(k)])
    return x, torch.arange(k).repeat_interleave(n)


# --- Anderson-Darling ---------------------------------------------------------------------------

@pytest.mark.filterwarnings("ignore::FutureWarning")
@pytest.mark.parametrize("seed", range(5))
def test_anderson_darling_matches_scipy(seed):
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(40 + 10 * seed, generator=g, dtype=F64) ** (1 + seed % 2)  # some non-normal
    ours = anderson_darling(z)
    theirs = scipy.stats.anderson(z.numpy(), "norm").statistic
    assert ours == pytest.approx(theirs, rel=1e-10)


def test_equal_weights_give_the_unweighted_statistic():
    g = torch.Generator().manual_seed(1)
    z = torch.randn(30, generator=g, dtype=F64)
    assert anderson_darling(z, torch.full((30,), 0.37, dtype=F64)) == pytest.approx(anderson_darling(z), rel=1e-12)


def test_weighted_statistic_is_the_weighted_ecdf_integral():
    """Brute force: integrate n_eff (F_w - u)^2 / (u (1-u)) du numerically on a fine grid."""
    g = torch.Generator().manual_seed(2)
    z = torch.randn(12, generator=g, dtype=F64)
    w = torch.rand(12, generator=g, dtype=F64) + 0.1
    ours = anderson_darling(z, w, standardize=False)
    u = torch.linspace(1e-9, 1 - 1e-9, 2_000_001, dtype=F64)
    zu = torch.special.ndtri(u)
    F = ((z[None, :] <= zu[:, None]).to(F64) * (w / w.sum())[None, :]).sum(1)
    integrand = (F - u) ** 2 / (u * (1 - u))
    brute = effective_sample_size(w) * torch.trapezoid(integrand, u)
    assert ours == pytest.approx(float(brute), rel=2e-3)


def test_critical_values():
    assert ad_critical_value(1e-4) == pytest.approx(1.8692)
    for alpha in (0.05, 0.01, 1e-3, 3e-5):
        assert ad_pvalue(ad_critical_value(alpha)) == pytest.approx(alpha, rel=1e-6)
    # the p-value approximation agrees with the classical tabulated 5 % and 1 % points (0.752, 1.035)
    assert ad_critical_value(0.05) == pytest.approx(0.752, abs=0.01)
    assert ad_critical_value(0.01) == pytest.approx(1.035, abs=0.01)


def test_effective_sample_size():
    assert effective_sample_size(torch.ones(10, dtype=F64)) == pytest.approx(10)
    assert effective_sample_size(torch.tensor([1.0, 0, 0, 0], dtype=F64)) == pytest.approx(1)


# --- k-means and G-means --------------------------------------------------------------------------

def test_weighted_kmeans_equals_duplication():
    x, _ = _blobs(3, n=15)
    rep = torch.randint(1, 4, (x.shape[0],), generator=torch.Generator().manual_seed(0))
    init = x[[0, 20, 40]]
    c_w, l_w = kmeans(x, init, sample_weight=rep.to(F64))
    c_d, _ = kmeans(x.repeat_interleave(rep, 0), init)
    assert torch.allclose(c_w, c_d, atol=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_gmeans_finds_separated_clusters(seed):
    x, truth = _blobs(seed, k=3 + seed)
    r = gmeans(x)
    assert r.k == 3 + seed
    assert adjusted_rand_index(truth, r.labels) == pytest.approx(1.0)


def test_gmeans_does_not_split_a_gaussian():
    # alpha = 1e-4: over 20 Gaussian data sets a split would be a ~1e-3 event
    for seed in range(20):
        g = torch.Generator().manual_seed(100 + seed)
        cov_f = torch.randn(4, 4, generator=g, dtype=F64)
        x = torch.randn(200, 4, generator=g, dtype=F64) @ cov_f
        assert gmeans(x).k == 1


def test_gmeans_splits_along_a_minor_direction_with_more_directions():
    # a wide continuous direction and a small but clear bimodality in another
    g = torch.Generator().manual_seed(5)
    n = 150
    wide = 20.0 * torch.randn(n, 1, generator=g, dtype=F64)
    modes = torch.where(torch.rand(n, 1, generator=g) < 0.5, -4.0, 4.0).to(F64)
    x = torch.cat([wide, modes + 0.5 * torch.randn(n, 1, generator=g, dtype=F64)], 1)
    assert gmeans(x, n_directions=2).k == 2


def test_dip_split_keeps_a_continuous_variant_in_one_cluster():
    # one shape at a uniformly varying scale (a continuum of variants) beside a clearly
    # different shape: the normality test splits the continuum, the dip test does not, and
    # both keep the two shapes apart
    g = torch.Generator().manual_seed(3)
    n = 300  # AD needs a few hundred points to reject a uniform at alpha = 1e-4
    shape_a, shape_b = torch.tensor([1.0, 0.0, 0.5], dtype=F64), torch.tensor([-1.0, 1.0, 0.0], dtype=F64)
    scale = 0.5 + torch.rand(n, 1, generator=g, dtype=F64)  # uniform on [0.5, 1.5]
    a = 10.0 * scale * shape_a + 0.2 * torch.randn(n, 3, generator=g, dtype=F64)
    b = 10.0 * shape_b + 0.2 * torch.randn(n, 3, generator=g, dtype=F64)
    x, truth = torch.cat([a, b]), torch.arange(2).repeat_interleave(n)
    assert gmeans(x).k > 2
    r = gmeans(x, dip_alpha=0.05)
    assert r.k == 2 and adjusted_rand_index(truth, r.labels) == pytest.approx(1.0)


def test_dip_pvalue_separates_one_mode_from_two():
    from pgm.inference.gmeans import dip_pvalue

    g = torch.Generator().manual_seed(0)
    one = torch.randn(200, generator=g, dtype=F64)
    two = torch.cat([one[:100] - 4.0, one[100:] + 4.0])
    assert dip_pvalue(one) > 0.05 > 1e-3 > dip_pvalue(two)


def test_gmeans_warm_start_keeps_labels():
    x, truth = _blobs(7, k=3)
    r = gmeans(x, init_labels=truth)
    assert r.k == 3 and adjusted_rand_index(truth, r.labels) == pytest.approx(1.0)
    # an unused label is dropped, not kept as an empty cluster
    r2 = gmeans(x, init_labels=torch.where(truth == 2, 5, truth))
    assert r2.k == 3


def test_gmeans_rejects_bad_input():
    with pytest.raises(DataError):
        gmeans(torch.tensor([[float("nan"), 0.0]], dtype=F64))
    with pytest.raises(DataError):
        gmeans(torch.zeros(0, 2, dtype=F64))


# --- weighted EM-GMM ------------------------------------------------------------------------------

def test_gaussian_log_prob_matches_torch():
    x, _ = _blobs(0, n=5)
    g = torch.Generator().manual_seed(0)
    A = torch.randn(2, 3, 3, generator=g, dtype=F64)
    covs = A @ A.transpose(-1, -2) + 0.1 * torch.eye(3, dtype=F64)
    means = torch.randn(2, 3, generator=g, dtype=F64)
    ours = gaussian_log_prob(x, means, covs)
    ref = torch.stack([torch.distributions.MultivariateNormal(means[k], covs[k]).log_prob(x) for k in range(2)], 1)
    assert torch.allclose(ours, ref, atol=1e-10)


def test_integer_weights_equal_duplicated_samples():
    x, truth = _blobs(1, n=20)
    rep = torch.randint(1, 4, (x.shape[0],), generator=torch.Generator().manual_seed(1))
    a = fit_weighted_gmm(x, rep.to(F64), labels=truth, cov_reg=1e-3)
    b = fit_weighted_gmm(x.repeat_interleave(rep, 0), None, labels=truth.repeat_interleave(rep), cov_reg=1e-3)
    assert torch.allclose(a.mixture.means, b.mixture.means, atol=1e-9)
    assert torch.allclose(a.mixture.covs, b.mixture.covs, atol=1e-9)
    assert torch.allclose(a.mixture.weights, b.mixture.weights, atol=1e-9)
    assert a.log_likelihood == pytest.approx(b.log_likelihood, rel=1e-9)


def test_one_em_step_against_a_loop():
    x, truth = _blobs(2, n=10, k=2, sep=1.5)
    g = torch.Generator().manual_seed(2)
    w = torch.rand(x.shape[0], generator=g, dtype=F64)
    init = GaussianMixture(torch.tensor([0.3, 0.7], dtype=F64), x[[0, 15]].clone(),
                           torch.eye(3, dtype=F64).expand(2, 3, 3).clone())
    res = fit_weighted_gmm(x, w, init=init, cov_reg=0.0, max_iter=1)
    # straightforward per-sample loop of eq. 3.25's updates
    K = 2
    beta = torch.zeros(x.shape[0], K, dtype=F64)
    for n in range(x.shape[0]):
        p = [float(init.weights[k]) * math.exp(float(torch.distributions.MultivariateNormal(
            init.means[k], init.covs[k]).log_prob(x[n]))) for k in range(K)]
        for k in range(K):
            beta[n, k] = p[k] / sum(p)
    for k in range(K):
        ab = w * beta[:, k]
        lam = ab.sum() / w.sum()
        mu = sum(ab[n] * x[n] for n in range(x.shape[0])) / ab.sum()
        cov = sum(ab[n] * torch.outer(x[n] - mu, x[n] - mu) for n in range(x.shape[0])) / ab.sum()
        assert float(res.mixture.weights[k]) == pytest.approx(float(lam), rel=1e-10)
        assert torch.allclose(res.mixture.means[k], mu, atol=1e-10)
        assert torch.allclose(res.mixture.covs[k], cov, atol=1e-10)


def test_penalised_objective_never_decreases():
    x, _ = _blobs(4, n=40, k=3, sep=3.0)
    w = torch.rand(x.shape[0], generator=torch.Generator().manual_seed(4), dtype=F64)
    res = fit_weighted_gmm(x, w, n_components=4, cov_reg=1e-2, generator=torch.Generator().manual_seed(0))
    h = torch.tensor(res.history["log_likelihood"])
    assert bool((h[1:] - h[:-1] >= -1e-8 * h.abs().max()).all())


def test_regularisation_is_scale_aware():
    x, truth = _blobs(5, n=30)
    a = fit_weighted_gmm(x, labels=truth, cov_reg=1e-2)
    b = fit_weighted_gmm(1000.0 * x, labels=truth, cov_reg=1e-2)
    assert torch.allclose(b.mixture.covs, 1e6 * a.mixture.covs, rtol=1e-8)
    assert torch.allclose(a.responsibilities, b.responsibilities, atol=1e-10)


def test_gmm_rejects_bad_input():
    x, truth = _blobs(0, n=5)
    with pytest.raises(DataError):
        fit_weighted_gmm(x, -torch.ones(x.shape[0], dtype=F64), labels=truth)
    with pytest.raises(DataError):
        fit_weighted_gmm(x, labels=truth[:3])
    with pytest.raises(DataError):
        fit_weighted_gmm(x)


def _after_global_draws(seed, fn):
    """``fn()`` after something else seeded and drew from torch's global generator (restored after)."""
    state = torch.get_rng_state()
    try:
        torch.manual_seed(seed)
        torch.rand(1000)
        return fn()
    finally:
        torch.set_rng_state(state)


def test_kmeans_plus_plus_does_not_depend_on_the_global_rng():
    # structureless data: the k-means++ seeds decide the local optimum, so different seeds differ
    x = torch.randn(300, 2, generator=torch.Generator().manual_seed(8), dtype=F64)
    a = _after_global_draws(1, lambda: kmeans(x, 6, max_iter=1))
    b = _after_global_draws(2, lambda: kmeans(x, 6, max_iter=1))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    # an explicit generator: its seed alone decides the result
    c = _after_global_draws(1, lambda: kmeans(x, 6, max_iter=1, generator=torch.Generator().manual_seed(5)))
    d = _after_global_draws(2, lambda: kmeans(x, 6, max_iter=1, generator=torch.Generator().manual_seed(5)))
    e = kmeans(x, 6, max_iter=1, generator=torch.Generator().manual_seed(6))
    assert torch.equal(c[0], d[0]) and torch.equal(c[1], d[1])
    assert not torch.equal(c[0], e[0])  # the check can fail: another seed gives other centres


def test_gmm_from_n_components_does_not_depend_on_the_global_rng():
    x = torch.randn(300, 2, generator=torch.Generator().manual_seed(9), dtype=F64)
    a = _after_global_draws(1, lambda: fit_weighted_gmm(x, n_components=4, max_iter=2))
    b = _after_global_draws(2, lambda: fit_weighted_gmm(x, n_components=4, max_iter=2))
    assert torch.equal(a.mixture.means, b.mixture.means) and torch.equal(a.mixture.covs, b.mixture.covs)
    c = fit_weighted_gmm(x, n_components=4, max_iter=2, generator=torch.Generator().manual_seed(3))
    assert not torch.equal(a.mixture.means, c.mixture.means)


def _scatter_by_bmm(x, abT, means):
    """The reference: the weighted scatter as one batched product over all samples."""
    diff = x[None, :, :] - means[:, None, :]                        # (K, N, P)
    return torch.bmm((diff * abT[:, :, None]).transpose(1, 2), diff)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 40), k=st.integers(1, 5), p=st.integers(1, 6), zeros=st.floats(0.0, 1.0),
       seed=st.integers(0, 2**16))
def test_weighted_scatter_skipping_zero_weights_equals_the_batched_product(n, k, p, zeros, seed):
    """The M-step's scatter leaves out the (sample, component) pairs of weight exactly 0: the
    same sums as the batched product over all samples (also for a component with no weight)."""
    from pgm.inference.gmm import _weighted_scatter

    g = torch.Generator().manual_seed(seed)
    x = 5.0 * torch.randn(n, p, generator=g, dtype=F64) + 3.0
    abT = torch.rand(k, n, generator=g, dtype=F64)
    abT[torch.rand(k, n, generator=g) < zeros] = 0.0
    means = torch.randn(k, p, generator=g, dtype=F64)
    ref = _scatter_by_bmm(x, abT, means)
    assert torch.allclose(_weighted_scatter(x, abT, means), ref, rtol=1e-12, atol=1e-12 * float(ref.abs().max() + 1))
