import math

import pytest
import torch

from pgm.datasets import lasa_shape
from pgm.errors import DataError
from pgm.promp import Library, ProMP, RBFBasis, VonMisesBasis, make_basis, project, project_segments
from pgm.testing import assert_promp_moments

F64 = torch.float64


def _random_promp(d=2, b=5, seed=0, basis=None, obs=0.05):
    g = torch.Generator().manual_seed(seed)
    basis = basis or RBFBasis(b)
    n = d * basis.n_basis
    a = torch.randn(n, n, dtype=F64, generator=g)
    obs_cov = obs * torch.eye(d, dtype=F64) + 0.01 * torch.ones(d, d, dtype=F64)
    return ProMP(basis, torch.randn(n, dtype=F64, generator=g), 0.2 * a @ a.T / n, obs_cov)


def _dense_features(basis, T, d):
    phi = basis.basis(torch.linspace(0, 1, T, dtype=F64))
    # rows ordered (t, d), columns DoF-major (d, b): Phi_t = kron(I_D, phi_t)
    return torch.einsum("de,tb->tdeb", torch.eye(d, dtype=F64), phi).reshape(T * d, d * basis.n_basis)


# ---------------------------------------------------------------------------------- bases

@pytest.mark.parametrize("basis", [RBFBasis(7), RBFBasis(4, width=0.3), VonMisesBasis(6), VonMisesBasis(5, kappa=3.0)])
def test_basis_partition_of_unity_and_derivative(basis):
    z = torch.linspace(0, 1, 37, dtype=F64)
    phi = basis.basis(z)
    assert phi.shape == (37, basis.n_basis) and phi.dtype == F64
    assert torch.allclose(phi.sum(-1), torch.ones(37, dtype=F64), atol=1e-14)
    h = 1e-6
    numeric = (basis.basis(z + h) - basis.basis(z - h)) / (2 * h)
    assert torch.allclose(basis.derivative(z), numeric, atol=1e-6, rtol=1e-6)
    assert basis.basis(torch.zeros(3, 4, dtype=F64)).shape == (3, 4, basis.n_basis)


def test_vonmises_is_periodic_and_rbf_is_not():
    vm, rbf = VonMisesBasis(6), RBFBasis(6)
    assert torch.allclose(vm.basis(torch.tensor(0.0)), vm.basis(torch.tensor(1.0)), atol=1e-12)
    assert not torch.allclose(rbf.basis(torch.tensor(0.0)), rbf.basis(torch.tensor(1.0)), atol=1e-3)


def test_make_basis_and_bad_basis():
    assert make_basis("vonmises", 4) == VonMisesBasis(4)
    with pytest.raises(DataError, match="unknown basis"):
        make_basis("fourier", 4)
    with pytest.raises(DataError, match="n_basis"):
        RBFBasis(0)


# ---------------------------------------------------------------------------------- projection

def test_project_matches_per_trajectory_ridge_regression():
    g = torch.Generator().manual_seed(1)
    basis = RBFBasis(6)
    trajs = [torch.randn(T, 3, dtype=F64, generator=g) for T in (2, 5, 9, 9, 40, 3)]
    W = project(trajs, basis, ridge=1e-3)
    assert W.shape == (6, 18)
    for i, x in enumerate(trajs):
        phi = basis.basis(torch.linspace(0, 1, x.shape[0], dtype=F64))
        w = torch.linalg.solve(phi.T @ phi + 1e-3 * torch.eye(6, dtype=F64), phi.T @ x)  # (B, D)
        assert torch.allclose(W[i], w.T.reshape(-1), atol=1e-10)  # DoF-major layout


def test_project_segments_inclusive_end_matches_project():
    g = torch.Generator().manual_seed(2)
    x = torch.randn(60, 2, dtype=F64, generator=g)
    starts = torch.tensor([0, 5, 5, 30, 58])
    ends = torch.tensor([10, 6, 40, 59, 59])
    basis = RBFBasis(5)
    W = project_segments(x, starts, ends, basis)
    ref = project([x[s:e + 1] for s, e in zip(starts.tolist(), ends.tolist())], basis)
    assert torch.allclose(W, ref, atol=1e-10)


def test_same_shape_at_two_durations_gives_same_weights():
    basis = RBFBasis(8)
    g = torch.Generator().manual_seed(3)
    w_true = torch.randn(2 * 8, dtype=F64, generator=g)
    # a shape inside the span of the basis is recovered exactly at any duration
    shapes = [basis.basis(torch.linspace(0, 1, T, dtype=F64)) @ w_true.reshape(2, 8).T for T in (50, 731)]
    W = project(shapes, basis, ridge=1e-10)
    assert torch.allclose(W[0], w_true, atol=1e-6) and torch.allclose(W[1], w_true, atol=1e-6)
    # a real handwriting shape resampled to two durations projects to (nearly) the same weights
    demo = lasa_shape("GShape")[0]
    src = torch.linspace(0, 1, demo.shape[0], dtype=F64)

    def resample(T):
        z = torch.linspace(0, 1, T, dtype=F64)
        idx = torch.searchsorted(src, z).clamp(1, demo.shape[0] - 1)
        a = (z - src[idx - 1]) / (src[idx] - src[idx - 1])
        return demo[idx - 1] + a[:, None] * (demo[idx] - demo[idx - 1])

    W = project([resample(400), resample(1200)], basis)
    scale = W.abs().max()
    assert (W[0] - W[1]).abs().max() < 1e-2 * scale


def test_projection_validates_input():
    basis = RBFBasis(4)
    bad = torch.zeros(10, 2, dtype=F64)
    bad[3, 1] = float("nan")
    with pytest.raises(DataError, match="NaN"):
        project([torch.zeros(10, 2, dtype=F64), bad], basis)
    with pytest.raises(DataError, match="at least 2"):
        project([torch.zeros(1, 2, dtype=F64)], basis)
    with pytest.raises(DataError, match="degrees of freedom"):
        project([torch.zeros(5, 2, dtype=F64), torch.zeros(5, 3, dtype=F64)], basis)
    with pytest.raises(DataError, match="empty"):
        project([], basis)
    with pytest.raises(DataError, match="end > start"):
        project_segments(torch.zeros(10, 2, dtype=F64), [3], [3], basis)
    with pytest.raises(DataError, match="out of range"):
        project_segments(torch.zeros(10, 2, dtype=F64), [3], [10], basis)


# ---------------------------------------------------------------------------------- likelihoods

@pytest.mark.parametrize("d,T,basis", [(1, 4, RBFBasis(3)), (2, 7, RBFBasis(5)), (3, 5, VonMisesBasis(4)),
                                       (2, 30, RBFBasis(10))])
def test_log_prob_equals_dense_multivariate_normal(d, T, basis):
    p = _random_promp(d=d, basis=basis, seed=T)
    g = torch.Generator().manual_seed(T)
    x = p.sample(1, T, generator=g)[0] + 0.3 * torch.randn(T, d, dtype=F64, generator=g)
    phi = _dense_features(basis, T, d)
    cov = phi @ p.cov_w @ phi.T + torch.kron(torch.eye(T, dtype=F64), p.obs_cov)
    ref = torch.distributions.MultivariateNormal(phi @ p.mean_w, covariance_matrix=cov).log_prob(x.reshape(-1))
    assert torch.allclose(p.log_prob(x), ref, rtol=1e-10, atol=1e-9)
    # far from the origin too (no loss of digits)
    shifted = ProMP(basis, p.mean_w + 500.0, p.cov_w, p.obs_cov)
    assert torch.allclose(shifted.log_prob(x + 500.0), ref, rtol=1e-10, atol=1e-8)


def test_log_prob_gradients_equal_the_dense_multivariate_normal():
    """The one-trajectory Woodbury path is differentiable and its gradients in the weight mean,
    the weight covariance's factor and the noise are those of the dense TD x TD Gaussian."""
    d, T, basis = 2, 9, RBFBasis(4)
    p0 = _random_promp(d=d, basis=basis, seed=11)
    x = p0.sample(1, T, generator=torch.Generator().manual_seed(11))[0]
    phi = _dense_features(basis, T, d)
    grads = []
    for dense in (False, True):
        mu = p0.mean_w.clone().requires_grad_()
        A = torch.linalg.cholesky(p0.cov_w).clone().requires_grad_()
        s = torch.tensor(0.07, dtype=F64, requires_grad=True)
        obs = s * torch.eye(d, dtype=F64) + 0.01 * torch.ones(d, d, dtype=F64)
        if dense:
            cov = phi @ (A @ A.T) @ phi.T + torch.kron(torch.eye(T, dtype=F64), obs)
            lp = torch.distributions.MultivariateNormal(phi @ mu, covariance_matrix=cov).log_prob(x.reshape(-1))
        else:
            lp = ProMP(basis, mu, A @ A.T, obs).log_prob(x)
        grads.append(torch.autograd.grad(lp, (mu, A, s)))
    for a, b in zip(*grads):
        assert torch.allclose(a, b, rtol=1e-8, atol=1e-9)


def test_log_prob_many_matches_log_prob():
    p = _random_promp(d=2, b=6, seed=5)
    g = torch.Generator().manual_seed(5)
    trajs = [p.sample(1, T, generator=g)[0] for T in (3, 17, 17, 60)]
    many = p.log_prob_many(trajs)
    assert torch.allclose(many, torch.stack([p.log_prob(x) for x in trajs]), rtol=1e-12, atol=1e-10)


def test_step_log_prob_equals_per_step_normal():
    p = _random_promp(d=3, b=5, seed=6)
    x = p.sample(1, 12, generator=torch.Generator().manual_seed(6))[0]
    z = torch.linspace(0, 1, 12, dtype=F64)
    ref = torch.distributions.MultivariateNormal(p.mean_at(z), covariance_matrix=p.cov_at(z)).log_prob(x)
    assert torch.allclose(p.step_log_prob(x), ref, atol=1e-10)
    # explicit phases, arbitrary batch shape
    zz = torch.rand(4, 5, dtype=F64, generator=torch.Generator().manual_seed(0))
    xx = torch.randn(4, 5, 3, dtype=F64, generator=torch.Generator().manual_seed(1))
    ref = torch.distributions.MultivariateNormal(p.mean_at(zz), covariance_matrix=p.cov_at(zz)).log_prob(xx)
    assert torch.allclose(p.step_log_prob(xx, zz), ref, atol=1e-10)


def test_likelihoods_validate_input():
    p = _random_promp(d=2)
    with pytest.raises(DataError, match="D=3"):
        p.log_prob(torch.zeros(10, 3, dtype=F64))
    with pytest.raises(DataError, match="infinite"):
        p.step_log_prob(torch.full((10, 2), float("inf"), dtype=F64))
    with pytest.raises(DataError, match="at least 2"):
        p.log_prob(torch.zeros(1, 2, dtype=F64))


# ---------------------------------------------------------------------------------- sampling

def test_sample_moments_match_analytic_mean_and_std():
    p = _random_promp(d=2, b=6, seed=7)
    samples = p.sample(4000, 25, generator=torch.Generator().manual_seed(7))
    assert samples.shape == (4000, 25, 2) and samples.dtype == F64
    assert_promp_moments(p, samples)
    assert torch.allclose(p.std(25), (p.cov_at(torch.linspace(0, 1, 25, dtype=F64)) - p.obs_cov)
                          .diagonal(dim1=-2, dim2=-1).sqrt(), atol=1e-12)
    # with observation noise (eq. 2.1) the samples spread more, and std(T, True) says so
    noisy = p.sample(4000, 25, generator=torch.Generator().manual_seed(8), observation_noise=True)
    assert_promp_moments(p, noisy, observation_noise=True)
    with pytest.raises(AssertionError):
        assert_promp_moments(p, noisy)  # the noise-free std is smaller: the check sees it
    # a conditioned ProMP: pinned steps are skipped by the variance test, the rest is checked
    c = p.condition([0.0, 1.0], torch.zeros(2, 2, dtype=F64))
    assert_promp_moments(c, c.sample(4000, 25, generator=torch.Generator().manual_seed(9)))


# ---------------------------------------------------------------------------------- conditioning

def test_conditioned_promp_passes_through_via_points():
    p = _random_promp(d=2, b=8, seed=9, obs=1e-4)
    t = torch.tensor([0.0, 0.4, 1.0], dtype=F64)
    y = torch.tensor([[1.0, -1.0], [2.0, 0.5], [-0.5, 3.0]], dtype=F64)
    c = p.condition(t, y)
    assert isinstance(c, ProMP) and c is not p
    assert torch.allclose(c.mean_at(t), y, atol=1e-6)
    T = 11  # t = 0, 0.4, 1 lie on linspace(0, 1, 11)
    assert (c.std(T)[[0, 4, 10]] < 1e-5 * p.std(T)[[0, 4, 10]]).all()
    assert torch.allclose(c.mean(T)[[0, 4, 10]], y, atol=1e-6)
    weight_var = (c.cov_at(t) - c.obs_cov).diagonal(dim1=-2, dim2=-1)
    prior_var = (p.cov_at(t) - p.obs_cov).diagonal(dim1=-2, dim2=-1)
    assert (weight_var.abs() < 1e-6 * prior_var).all()
    # elsewhere the variance is not collapsed
    mid = torch.tensor([0.7], dtype=F64)
    assert ((c.cov_at(mid) - c.obs_cov).diagonal(dim1=-2, dim2=-1) > 1e-3 * (p.cov_at(mid) - p.obs_cov).diagonal(dim1=-2, dim2=-1)).all()
    # samples of the conditioned ProMP hit the via-points
    s = c.sample(50, 11, generator=torch.Generator().manual_seed(0), observation_noise=False)
    assert (s[:, 0] - y[0]).abs().max() < 1e-3 and (s[:, -1] - y[2]).abs().max() < 1e-3
    # the original is unchanged (immutability)
    assert not torch.allclose(p.mean_at(t), y, atol=1e-2)


def test_joint_and_sequential_conditioning_agree():
    p = _random_promp(d=2, b=7, seed=10)
    t = [0.1, 0.5, 0.9]
    y = torch.tensor([[0.3, -0.2], [1.0, 1.0], [-1.0, 0.5]], dtype=F64)
    ycov = torch.stack([0.01 * torch.eye(2, dtype=F64), torch.tensor([[0.02, 0.005], [0.005, 0.03]], dtype=F64),
                        0.05 * torch.eye(2, dtype=F64)])
    joint = p.condition(t, y, ycov)
    seq = p
    for m in range(3):
        seq = seq.condition(t[m], y[m], ycov[m])
    assert torch.allclose(joint.mean_w, seq.mean_w, atol=1e-9)
    assert torch.allclose(joint.cov_w, seq.cov_w, atol=1e-9)
    # and both equal the textbook Gaussian conditional of the joint (w, y) computed densely
    phi = p.basis.basis(torch.tensor(t, dtype=F64))
    H = torch.einsum("de,mb->mdeb", torch.eye(2, dtype=F64), phi).reshape(6, -1)
    S = H @ p.cov_w @ H.T + torch.block_diag(*ycov)
    K = p.cov_w @ H.T @ torch.linalg.inv(S)
    assert torch.allclose(joint.mean_w, p.mean_w + K @ (y.reshape(-1) - H @ p.mean_w), atol=1e-9)
    assert torch.allclose(joint.cov_w, p.cov_w - K @ H @ p.cov_w, atol=1e-9)


def test_condition_validates_input():
    p = _random_promp(d=2)
    with pytest.raises(DataError, match=r"\[0, 1\]"):
        p.condition(1.5, [0.0, 0.0])
    with pytest.raises(DataError, match="shape"):
        p.condition([0.1, 0.2], [0.0, 0.0, 1.0])


# ---------------------------------------------------------------------------------- velocity

def test_velocity_distribution_and_max_velocity():
    p = _random_promp(d=2, b=6, seed=11)
    z = torch.linspace(0.05, 0.95, 9, dtype=F64)
    h = 1e-6
    duration = 2.5
    mean, cov = p.velocity_at(z, duration=duration)
    fd_mean = (p.mean_at(z + h) - p.mean_at(z - h)) / (2 * h) / duration
    assert torch.allclose(mean, fd_mean, atol=1e-6)
    dphi = (p.basis.basis(z + h) - p.basis.basis(z - h)) / (2 * h) / duration
    Hd = torch.einsum("de,zb->zdeb", torch.eye(2, dtype=F64), dphi).reshape(9, 2, -1)
    assert torch.allclose(cov, Hd @ p.cov_w @ Hd.transpose(1, 2), atol=1e-5)
    # eq. 4.2: max over a grid of |mean| + 2 std, per DoF; brute force on the same grid
    grid = torch.linspace(0, 1, 200, dtype=F64)
    m, c = p.velocity_at(grid)
    brute = torch.tensor([max(abs(m[i, d].item()) + 2 * math.sqrt(c[i, d, d].item()) for i in range(200))
                         for d in range(2)])
    assert torch.allclose(p.max_velocity(n_std=2, n_points=200), brute.to(F64), atol=1e-12)
    # halving the duration doubles every velocity
    assert torch.allclose(p.max_velocity(duration=0.5), 2 * p.max_velocity(duration=1.0), rtol=1e-12)


# ---------------------------------------------------------------------------------- fitting, LASA

def test_fit_recovers_a_known_promp():
    truth = _random_promp(d=2, b=5, seed=12, obs=1e-3)
    demos = list(truth.sample(3000, 40, generator=torch.Generator().manual_seed(12)))
    fitted = ProMP.fit(demos, basis=truth.basis, ridge=1e-9, cov_reg=0.0)
    assert torch.allclose(fitted.mean(40), truth.mean(40), atol=0.05)
    assert torch.allclose(fitted.std(40), truth.std(40), rtol=0.1)
    # per-trajectory weights: weight 0 means ignored
    w = torch.zeros(len(demos), dtype=F64)
    w[:10] = 1.0
    assert torch.allclose(ProMP.fit(demos, basis=truth.basis, weights=w).mean_w,
                          ProMP.fit(demos[:10], basis=truth.basis).mean_w, atol=1e-10)


def test_fit_does_not_modify_inputs_and_validates():
    demos = [torch.randn(20, 2, dtype=F64) for _ in range(3)]
    copies = [d.clone() for d in demos]
    ProMP.fit(demos, n_basis=5)
    assert all(torch.equal(a, b) for a, b in zip(demos, copies))
    with pytest.raises(DataError, match="weights"):
        ProMP.fit(demos, n_basis=5, weights=[1.0, -1.0, 1.0])
    with pytest.raises(DataError, match="obs_noise"):
        ProMP.fit(demos, n_basis=5, obs_noise=torch.eye(3))


@pytest.mark.parametrize("name", ["Angle", "GShape", "Sshape"])
def test_lasa_fit_covers_demonstrations_and_prefers_forward_direction(name):
    demos = lasa_shape(name)
    assert len(demos) == 7 and demos[0].shape == (1000, 2)
    p = ProMP.fit(demos, n_basis=15)
    mean, std = p.mean(1000), p.std(1000)
    inside = torch.stack([((d - mean).abs() <= 2 * std).all(-1) for d in demos]).double().mean()
    assert inside > 0.9
    # the mean is much closer to the demonstrations than their spread
    assert (torch.stack(demos).mean(0) - mean).abs().max() < 0.2 * std.max() + 1.0
    # held out: fit on six, score the seventh forwards and backwards
    held = demos[3]
    p6 = ProMP.fit(demos[:3] + demos[4:], n_basis=15)
    assert p6.log_prob(held) > p6.log_prob(held.flip(0))
    assert p6.step_log_prob(held).sum() > p6.step_log_prob(held.flip(0)).sum()


def test_vonmises_fit_of_a_rhythmic_movement():
    z = torch.linspace(0, 1, 200, dtype=F64)
    g = torch.Generator().manual_seed(0)
    demos = [torch.stack([torch.sin(2 * math.pi * z) * (1 + 0.1 * torch.randn((), dtype=F64, generator=g)),
                          torch.cos(2 * math.pi * z)], -1) for _ in range(5)]
    p = ProMP.fit(demos, n_basis=8, basis="vonmises")
    assert (p.mean(200) - torch.stack(demos).mean(0)).abs().max() < 0.05


# ---------------------------------------------------------------------------------- Library

def test_library():
    a, b = _random_promp(seed=1), _random_promp(seed=2)
    lib = Library((a, b), torch.tensor([2.0, 6.0], dtype=F64), names=("reach", "place"))
    assert len(lib) == 2 and lib[1] is b and lib["reach"] is a
    assert torch.allclose(lib.weights, torch.tensor([0.25, 0.75], dtype=F64))
    assert list(lib) == [a, b]
    assert torch.allclose(Library((a, b)).weights, torch.tensor([0.5, 0.5], dtype=F64))
    with pytest.raises(DataError, match="same number of DoFs"):
        Library((a, _random_promp(d=3)))
    with pytest.raises(DataError, match="non-negative"):
        Library((a, b), torch.tensor([-1.0, 2.0]))
    with pytest.raises(DataError, match="distinct"):
        Library((a, b), names=("x", "x"))


@pytest.mark.parametrize("group_min", [2, 10_000])  # exact-length chunks / padded chunks
def test_batched_paths_with_many_chunks_match_per_segment_results(monkeypatch, group_min):
    import pgm.promp as promp_module

    monkeypatch.setattr(promp_module, "_CHUNK_ELEMENTS", 60)  # force many small chunks
    monkeypatch.setattr(promp_module, "_GROUP_MIN", group_min)
    g = torch.Generator().manual_seed(4)
    x = torch.randn(80, 2, dtype=F64, generator=g)
    starts = torch.randint(0, 60, (14,), generator=g)
    ends = starts + torch.randint(1, 4, (14,), generator=g)  # lengths 2..4: every length repeats
    basis = RBFBasis(4)
    W = project_segments(x, starts, ends, basis)
    for n in range(14):
        seg = x[starts[n]:ends[n] + 1]
        phi = basis.basis(torch.linspace(0, 1, seg.shape[0], dtype=F64))
        w = torch.linalg.solve(phi.T @ phi + 1e-6 * torch.eye(4, dtype=F64), phi.T @ seg)
        assert torch.allclose(W[n], w.T.reshape(-1), atol=1e-9)
    p = _random_promp(d=2, b=4, seed=4)
    segs = [x[s:e + 1] for s, e in zip(starts.tolist(), ends.tolist())]
    assert torch.allclose(p.log_prob_many(segs), torch.stack([p.log_prob(s) for s in segs]), atol=1e-10)


# ---- the shared helpers: one Cholesky, one phase layout, one per-step likelihood ----------------

def test_cholesky_closed_form_and_lapack_agree():
    from pgm.linalg import cholesky

    g = torch.Generator().manual_seed(40)
    for n in (1, 2, 3, 4, 6):
        a = torch.randn(7, 5, n, n + 2, dtype=F64, generator=g)
        spd = a @ a.transpose(-1, -2) + 0.1 * torch.eye(n, dtype=F64)
        L = cholesky(spd)  # n <= 4: entry-wise closed form, else LAPACK
        torch.testing.assert_close(L, torch.linalg.cholesky(spd), rtol=1e-12, atol=1e-12)
        assert torch.equal(L, L.tril())
        assert torch.equal(cholesky(spd[0, 0]), torch.linalg.cholesky(spd[0, 0]))  # one matrix: LAPACK


def test_cholesky_jitter_is_the_smallest_level_that_works_and_errors_name_the_matrix():
    from pgm.linalg import cholesky

    v = torch.tensor([[1.0], [2.0], [-1.0]], dtype=F64)
    sing = v @ v.T                                   # rank 1: needs jitter
    good = torch.eye(3, dtype=F64) * 2.0
    scale = sing.diagonal().abs().mean()
    for batch in (sing, torch.stack([good, sing])):  # one matrix (LAPACK) and a batch of small ones
        L = cholesky(batch, jitter=1e-12, max_jitter=1e-4)
        rec = L @ L.transpose(-1, -2)
        s = sing if batch.ndim == 2 else batch
        used = ((rec - s).diagonal(dim1=-2, dim2=-1).mean(-1) / s.diagonal(dim1=-2, dim2=-1).abs().mean(-1))
        # every matrix of a batch gets the same relative jitter, the first of 1e-12, 1e-11, ... that works
        levels = torch.tensor([10.0 ** -k for k in range(12, 3, -1)], dtype=F64)
        for u in used.reshape(-1):
            j = levels[(levels - u).abs().argmin()]
            assert abs(float(u - j)) < 1e-3 * float(j)
            below = j / 10
            if below >= 1e-12:  # the level below fails
                ok = torch.linalg.cholesky_ex(sing + below * scale * torch.eye(3, dtype=F64)).info == 0
                assert not bool(ok)
    indefinite = torch.diag(torch.tensor([1.0, -1.0], dtype=F64))
    with pytest.raises(DataError, match="via-point covariance"):
        cholesky(indefinite, "via-point covariance")
    with pytest.raises(DataError, match="per-step"):
        cholesky(indefinite.expand(3, 2, 2), "per-step covariance", jitter=1e-10, max_jitter=1e-2)


def test_segment_pairs_phases_and_chunks_against_a_loop():
    from pgm.promp import pair_chunks, pair_phase, segment_pairs

    lengths = torch.tensor([3, 1, 5, 2, 2, 7], dtype=torch.long)
    seg, m = segment_pairs(lengths)
    ref = [(s, i) for s, L in enumerate(lengths.tolist()) for i in range(L)]
    assert list(zip(seg.tolist(), m.tolist())) == ref
    keep = lengths[seg] > 1
    z = pair_phase(m[keep], lengths[seg][keep] - 1)
    assert z.tolist() == [i / (L - 1) for s, i in ref for L in [int(lengths[s])] if L > 1]
    for chunk in (1, 4, 6, 100):
        cuts = pair_chunks(lengths, chunk)
        assert cuts[0] == 0 and cuts[-1] == len(lengths) and cuts == sorted(set(cuts))
        for lo, hi in zip(cuts[:-1], cuts[1:]):  # fewer than `chunk` pairs besides the first segment
            assert int(lengths[lo + 1:hi].sum()) < chunk


def test_step_log_likelihood_of_a_library_equals_per_step_normals():
    from pgm.likelihood import step_log_likelihood

    promps = [_random_promp(d=3, b=5, seed=41), _random_promp(d=3, b=7, seed=42),
              _random_promp(d=3, b=6, seed=43, basis=VonMisesBasis(6))]
    z = torch.rand(4, 6, dtype=F64, generator=torch.Generator().manual_seed(2))
    x = torch.randn(4, 6, 3, dtype=F64, generator=torch.Generator().manual_seed(3))
    ll = step_log_likelihood(x, z, Library(tuple(promps)))
    assert ll.shape == (4, 6, 3)
    for k, p in enumerate(promps):
        ref = torch.distributions.MultivariateNormal(p.mean_at(z), covariance_matrix=p.cov_at(z)).log_prob(x)
        torch.testing.assert_close(ll[..., k], ref, rtol=1e-12, atol=1e-10)
        assert torch.equal(p.step_log_prob(x, z), ll[..., k])  # the method is this function
    with pytest.raises(DataError, match="D=3"):
        step_log_likelihood(x[..., :2], z, promps)
