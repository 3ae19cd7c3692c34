"""The segmented-trajectory distribution against brute force over all 2^|C| segmentations."""

import functools
import itertools
import math

import pyro
import pyro.poutine as poutine
import pytest
import torch
from pyro.distributions.testing.gof import multinomial_goodness_of_fit

from pgm.models.segmentation import (SegmentedTrajectory, backward_messages, log_partition,
                                 map_segmentation, sample_segmentations, segment_log_likelihood,
                                 segment_marginals)
from pgm.errors import ConfigError, DataError
from pgm.promp import Library, ProMP, RBFBasis
from pgm.segments import SegmentGraph

F64 = torch.float64


def random_promp(D=2, B=5, seed=0, obs=0.05, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    mw = scale * torch.randn(D * B, dtype=F64, generator=g)
    a = 0.3 * torch.randn(D * B, D * B, dtype=F64, generator=g)
    return ProMP(RBFBasis(B), mw, a @ a.T + 0.01 * torch.eye(D * B, dtype=F64), obs * torch.eye(D, dtype=F64))


def random_library(K=3, D=2, seed=0, **kw):
    g = torch.Generator().manual_seed(seed + 100)
    w = torch.rand(K, dtype=F64, generator=g) + 0.1
    return Library(tuple(random_promp(D, seed=seed + k, **kw) for k in range(K)), w / w.sum())


def all_segmentations(graph):
    """Every segmentation allowed by the graph, as segment-index tensors (brute force)."""
    out = []
    for mask in itertools.product([False, True], repeat=graph.n_candidates):
        try:
            out.append(graph.segmentation_from_active(torch.tensor(mask, dtype=torch.bool)))
        except DataError:  # needs a segment beyond the maximum span
            pass
    return out


def brute_force(graph, log_factors):
    segs = all_segmentations(graph)
    scores = torch.stack([log_factors[s].sum() for s in segs])
    log_z = torch.logsumexp(scores, 0)
    alpha = torch.zeros(graph.n_segments, dtype=F64)
    for s, sc in zip(segs, scores):
        alpha[s] += torch.exp(sc - log_z)
    best = segs[int(torch.argmax(scores))]
    return log_z, alpha, best, segs, scores


GRAPHS = [
    dict(n_samples=40, candidates=[5, 9, 17, 22, 30, 35]),
    dict(n_samples=40, candidates=[5, 9, 17, 22, 30, 35], max_skip=1),
    dict(n_samples=40, candidates=[5, 9, 17, 22, 30, 35], max_span=14, transition_prob=0.3),
    dict(n_samples=12, candidates=[]),
    dict(n_samples=12, candidates=[1, 10]),
]


@pytest.mark.parametrize("spec", GRAPHS)
def test_generic_dp_matches_brute_force(spec):
    graph = SegmentGraph(**spec)
    g = torch.Generator().manual_seed(1)
    logf = 30.0 * torch.randn(graph.n_segments, dtype=F64, generator=g) - 200.0  # far from 0
    log_z_bf, alpha_bf, best_bf, _, _ = brute_force(graph, logf)
    alpha, log_z = segment_marginals(graph, logf)
    assert abs(float(log_z - log_z_bf)) < 1e-9  # 1e-9 relative on Z
    torch.testing.assert_close(alpha, alpha_bf, rtol=1e-9, atol=1e-300)
    gamma = backward_messages(graph, logf)
    assert abs(float(gamma[0] - log_z)) < 1e-9
    best, score = map_segmentation(graph, logf)
    assert best.tolist() == best_bf.tolist()
    assert abs(float(score - logf[best_bf].sum())) < 1e-9


@pytest.mark.parametrize("spec", GRAPHS[:3])
def test_alpha_is_gradient_of_log_z(spec):
    graph = SegmentGraph(**spec)
    logf = torch.randn(graph.n_segments, dtype=F64, generator=torch.Generator().manual_seed(2)).requires_grad_()
    log_z = log_partition(graph, logf)[-1]
    (grad,) = torch.autograd.grad(log_z, logf)
    alpha, _ = segment_marginals(graph, logf.detach())
    torch.testing.assert_close(grad, alpha, rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("mode", [False, "offset", "first-sample"])
def test_distribution_matches_brute_force_with_library(mode):
    graph = SegmentGraph(36, [6, 11, 19, 27], transition_prob=0.35)
    lib = random_library(K=3)
    x = torch.randn(36, 2, dtype=F64, generator=torch.Generator().manual_seed(3))
    dist = SegmentedTrajectory(graph, lib, translation_invariant=mode, offset_scale=2.0)
    ll = dist.segment_log_likelihood(x)
    if mode != "offset":  # the table itself against ProMP.step_log_prob, one segment at a time
        for s in range(graph.n_segments):
            a, b, e = int(graph.starts[s]), int(graph.stops[s]), int(graph.ends[s])
            z = (torch.arange(a, b) - a).to(F64) / (e - a)
            seg = x[a:b] - (x[a] if mode == "first-sample" else 0.0)
            for k in range(3):
                assert abs(float(lib[k].step_log_prob(seg, z).sum() - ll[s, k])) < 1e-9
    # independent brute force: normalised Bernoulli prior times the product of mixtures
    pc = graph.transition_prob
    total = []
    for mask in itertools.product([False, True], repeat=graph.n_candidates):
        segs = graph.segmentation_from_active(torch.tensor(mask))
        n_on = sum(mask)
        lp = n_on * math.log(pc) + (graph.n_candidates - n_on) * math.log1p(-pc)
        total.append(lp + torch.logsumexp(ll[segs] + torch.log(lib.weights), -1).sum())
    log_z_bf = torch.logsumexp(torch.stack(total), 0)
    assert abs(float(dist.log_prob(x) - log_z_bf)) < 1e-9
    assert abs(float(dist.posterior(x).log_z - log_z_bf)) < 1e-9


def test_prior_sums_to_one_over_segmentations():
    graph = SegmentGraph(30, [4, 8, 13, 20, 25], transition_prob=0.2)
    tot = torch.logsumexp(torch.stack([graph.log_prior_of(s) for s in all_segmentations(graph)]), 0)
    assert abs(float(tot)) < 1e-12


def test_offset_likelihood_against_numerical_integration():
    """The rank-D offset marginal equals integrating a broad Gaussian offset prior numerically (D=1)."""
    from pgm.promp import ProMP, RBFBasis

    p = ProMP(RBFBasis(4), torch.tensor([0.0, 1.0, -0.5, 0.3], dtype=F64),
              0.05 * torch.eye(4, dtype=F64), 0.02 * torch.eye(1, dtype=F64))
    graph = SegmentGraph(15, [])
    x = torch.linspace(0, 1, 15, dtype=F64)[:, None] * 0.8 + 3.0
    ll = segment_log_likelihood(x, graph, [p], translation_invariant="offset", offset_scale=1.0)
    # flat-prior limit: int N(0 | 0, S) prod_t N(x_t - o | mu_t, C_t) do on a fine grid
    o = torch.linspace(-5, 10, 200001, dtype=F64)
    z = torch.linspace(0, 1, 15, dtype=F64)
    mu, var = p.mean_at(z)[:, 0], p.cov_at(z)[:, 0, 0]
    logint = (-0.5 * ((x[:, 0, None] - o - mu[:, None]) ** 2 / var[:, None] + torch.log(2 * math.pi * var[:, None]))).sum(0)
    log_prior_height = -0.5 * math.log(2 * math.pi)
    num = torch.logsumexp(logint, 0) + math.log(float(o[1] - o[0])) + log_prior_height
    assert abs(float(ll[0, 0] - num)) < 1e-6


def test_map_of_distribution_is_a_valid_half_open_cover():
    graph = SegmentGraph(50, [7, 15, 22, 31, 44])
    lib = random_library(K=2)
    x = torch.randn(50, 2, dtype=F64, generator=torch.Generator().manual_seed(4))
    dist = SegmentedTrajectory(graph, lib)
    segs = dist.map(x)
    assert segs[0][0] == 0 and segs[-1][1] == 50
    assert all(a[1] == b[0] for a, b in zip(segs, segs[1:]))
    logf = dist.posterior(x).log_factors
    _, _, best_bf, _, _ = brute_force(graph, logf)
    assert [s[0] for s in segs] == graph.starts[best_bf].tolist()
    resp = dist.posterior(x).responsibilities
    assert torch.allclose(resp.sum(-1), torch.ones(graph.n_segments, dtype=F64))
    for (a, b, k), s in zip(segs, best_bf.tolist()):
        assert k == int(torch.argmax(resp[s]))


def test_posterior_samples_follow_exact_posterior():
    graph = SegmentGraph(30, [5, 11, 18, 24])
    logf = 1.5 * torch.randn(graph.n_segments, dtype=F64, generator=torch.Generator().manual_seed(5))
    _, _, _, segs, scores = brute_force(graph, logf)
    probs = torch.softmax(scores, 0)
    keys = [tuple(graph.active_from_segments(s).tolist()) for s in segs]
    n = 20000
    active = sample_segmentations(graph, logf, n, generator=torch.Generator().manual_seed(6))
    index = {k: i for i, k in enumerate(keys)}
    counts = torch.zeros(len(keys), dtype=F64)
    for row in active.tolist():
        counts[index[tuple(row)]] += 1
    # merge rare outcomes so that the chi-square approximation holds
    order = torch.argsort(probs, descending=True)
    p_sorted, c_sorted = probs[order], counts[order]
    keep = p_sorted * n >= 20
    p = torch.cat([p_sorted[keep], p_sorted[~keep].sum()[None]])
    c = torch.cat([c_sorted[keep], c_sorted[~keep].sum()[None]])
    assert multinomial_goodness_of_fit(p, c) > 1e-3


def test_sampled_components_follow_responsibilities():
    from pgm.models.segmentation import SegmentationPosterior

    graph = SegmentGraph(20, [9])
    table = torch.tensor([[-1.0, -0.2], [-0.7, -1.5], [-2.2, -1.9]], dtype=F64)  # (|A|=3, K=2)
    post = SegmentationPosterior(graph, table, torch.log(torch.tensor([0.4, 0.6], dtype=F64)))
    samples = post.sample(4000, generator=torch.Generator().manual_seed(8))
    full = graph.segment_index(0, 2)
    on_full = [s[0][2] for s in samples if len(s) == 1]
    p_full = float(post.alpha[full])
    assert 0.05 < p_full < 0.95
    assert multinomial_goodness_of_fit(torch.tensor([1 - p_full, p_full], dtype=F64),
                                       torch.tensor([4000 - len(on_full), len(on_full)], dtype=F64)) > 1e-3
    r = post.responsibilities[full]
    c = torch.bincount(torch.tensor(on_full), minlength=2).to(F64)
    assert multinomial_goodness_of_fit(r, c) > 1e-3


@pytest.mark.parametrize("T, max_skip", [(220, None), (2000, 8)])
def test_stable_with_many_candidates(T, max_skip):
    n_c = 101
    g = torch.Generator().manual_seed(9)
    cand = torch.sort(torch.randperm(T - 2, generator=g)[:n_c] + 1).values
    graph = SegmentGraph(T, cand, max_skip=max_skip)
    lib = random_library(K=2, obs=0.01)
    t = torch.linspace(0, T / 75, T, dtype=F64)
    x = torch.stack([torch.sin(t), torch.cos(0.7 * t)], -1) * 3
    dist = SegmentedTrajectory(graph, lib)
    post = dist.posterior(x)
    alpha = post.alpha
    assert torch.isfinite(post.log_z) and post.log_z < -1000  # a tiny likelihood, no underflow
    assert torch.isfinite(alpha).all() and (alpha >= 0).all()
    # every sample is covered by exactly one segment in every segmentation
    cover = torch.zeros(T + 1, dtype=F64)
    cover.index_add_(0, graph.starts, alpha)
    cover.index_add_(0, graph.stops, -alpha)
    torch.testing.assert_close(torch.cumsum(cover, 0)[:T], torch.ones(T, dtype=F64), rtol=0, atol=1e-9)
    # the autograd path of the forward recursion agrees, and its gradient is alpha
    lf = post.log_factors.detach().clone().requires_grad_()
    lz = log_partition(graph, lf)[-1] + graph.log_prior_constant
    (grad,) = torch.autograd.grad(lz, lf)
    assert abs(float(lz - post.log_z)) < 1e-8
    torch.testing.assert_close(grad, alpha, rtol=1e-8, atol=1e-12)
    gamma = backward_messages(graph, post.log_factors)
    assert abs(float(gamma[0] + graph.log_prior_constant - lz)) < 1e-8 * abs(float(lz))


def test_log_prob_is_differentiable_in_library_parameters():
    graph = SegmentGraph(25, [8, 16])
    base = random_promp(seed=1)
    x = torch.randn(25, 2, dtype=F64, generator=torch.Generator().manual_seed(10))

    def f(mean_w):
        lib = Library((ProMP(base.basis, mean_w, base.cov_w, base.obs_cov), random_promp(seed=2)))
        return SegmentedTrajectory(graph, lib).log_prob(x)

    m = base.mean_w.clone().requires_grad_()
    assert torch.autograd.gradcheck(f, (m,), eps=1e-6, atol=1e-5)


def test_usable_in_a_pyro_model():
    graphs = [SegmentGraph(20, [6, 13]), SegmentGraph(24, [5, 12, 18])]
    demos = [torch.randn(20, 2, dtype=F64), torch.randn(24, 2, dtype=F64)]
    base = random_promp(seed=4)

    def model():
        mw = pyro.param("mean_w", base.mean_w.clone())
        lib = Library((ProMP(base.basis, mw, base.cov_w, base.obs_cov),))
        for i, (x, g) in enumerate(zip(demos, graphs)):
            pyro.sample(f"demo_{i}", SegmentedTrajectory(g, lib), obs=x)

    tr = poutine.trace(model).get_trace()
    lib = Library((base,))
    expected = sum(SegmentedTrajectory(g, lib).log_prob(x) for x, g in zip(demos, graphs))
    assert abs(float(tr.log_prob_sum().detach() - expected)) < 1e-9
    # one MAP step by SVI increases the likelihood
    opt = pyro.infer.SVI(model, lambda: None, pyro.optim.Adam({"lr": 0.05}), pyro.infer.Trace_ELBO())
    before = float(tr.log_prob_sum())
    for _ in range(3):
        opt.step()
    after = float(poutine.trace(model).get_trace().log_prob_sum())
    assert after > before


def test_generative_sample_shape_and_scoring():
    graph = SegmentGraph(30, [10, 20])
    dist = SegmentedTrajectory(graph, random_library(K=2))
    xs = dist.sample((3,), generator=torch.Generator().manual_seed(11))
    assert xs.shape == (3, 30, 2)
    lp = dist.log_prob(xs)
    assert lp.shape == (3,) and torch.isfinite(lp).all()


def test_bad_inputs():
    graph = SegmentGraph(20, [6, 13])
    dist = SegmentedTrajectory(graph, random_library(K=2))
    with pytest.raises(DataError, match="shape"):
        dist.log_prob(torch.zeros(19, 2, dtype=F64))
    x = torch.zeros(20, 2, dtype=F64)
    x[3, 1] = float("nan")
    with pytest.raises(DataError, match="NaN"):
        dist.log_prob(x)
    with pytest.raises(ConfigError):
        SegmentedTrajectory(graph, random_library(K=2), translation_invariant="rotation")


# ---- translation invariance ------------------------------------------------------------------

STROKES = [
    lambda u: torch.stack([u, -0.5 * u], -1),
    lambda u: 0.5 * torch.stack([torch.sin(math.pi * u), 1 - torch.cos(math.pi * u)], -1),
    lambda u: torch.stack([0.3 * torch.sin(2 * math.pi * u), u], -1),
]


def _stroke(k, n, g):
    u = torch.arange(n + 1, dtype=F64) / n
    c = STROKES[k](u) * (1 + 0.08 * torch.randn(2, dtype=F64, generator=g))
    return c - c[0]


@functools.lru_cache(maxsize=None)
def _shared_stroke_library():
    return _stroke_library(torch.Generator().manual_seed(11), "mean")


def _stroke_library(g, centre, noise=0.005):
    promps = []
    for k in range(len(STROKES)):
        trajs = []
        for _ in range(25):
            c = _stroke(k, int(torch.randint(40, 71, (1,), generator=g)), g)
            c = c + noise * torch.randn(c.shape, dtype=F64, generator=g)
            trajs.append(c - (c.mean(0) if centre == "mean" else c[0]))
        promps.append(ProMP.fit(trajs, n_basis=8, cov_reg=1e-6))
    return Library(tuple(promps))


def _word(g, n_seg=4, noise=0.005):
    """Continuous pen path of n_seg strokes at a random place, with 2 false candidates per stroke."""
    pos = 10 * torch.rand(2, dtype=F64, generator=g) - 5
    parts, bounds, cands, t = [], [], set(), 0
    for i in range(n_seg):
        n = int(torch.randint(40, 71, (1,), generator=g))
        c = _stroke(int(torch.randint(0, 3, (1,), generator=g)), n, g)
        parts.append((c if i == n_seg - 1 else c[:-1]) + pos)
        pos = pos + c[-1]
        if i:
            bounds.append(t)
            cands.add(t)
        for _ in range(2):
            cands.add(t + int(torch.randint(8, n - 8, (1,), generator=g)))
        t += n
    x = torch.cat(parts)
    return x + noise * torch.randn(x.shape, dtype=F64, generator=g), bounds, sorted(cands)


def test_offset_mode_is_invariant_to_shifting_a_segment():
    g = torch.Generator().manual_seed(12)
    lib = _shared_stroke_library()
    x, bounds, cands = _word(g)
    graph = SegmentGraph(x.shape[0], cands)
    ll = segment_log_likelihood(x, graph, lib, translation_invariant="offset", offset_scale=3.0)
    s = graph.segment_index(1, 3)
    a, b = int(graph.starts[s]), int(graph.stops[s])
    shifted = x.clone()
    shifted[a:b] += torch.tensor([40.0, -25.0], dtype=F64)
    ll2 = segment_log_likelihood(shifted, graph, lib, translation_invariant="offset", offset_scale=3.0)
    torch.testing.assert_close(ll2[s], ll[s], rtol=1e-9, atol=1e-9)
    # shifting the whole demonstration changes nothing at all
    d = SegmentedTrajectory(graph, lib, translation_invariant=True, offset_scale=3.0)
    moved = x + torch.tensor([123.0, -77.0], dtype=F64)
    assert abs(float(d.log_prob(moved) - d.log_prob(x))) < 1e-8
    # ... while the absolute model does care
    d_abs = SegmentedTrajectory(graph, lib)
    assert abs(float(d_abs.log_prob(moved) - d_abs.log_prob(x))) > 1.0


def test_offset_mode_recovers_boundaries_without_over_segmentation():
    g = torch.Generator().manual_seed(13)
    lib = _shared_stroke_library()
    for _ in range(4):
        x, bounds, cands = _word(g)
        d = SegmentedTrajectory(SegmentGraph(x.shape[0], cands), lib, translation_invariant="offset", offset_scale=5.0)
        post = d.posterior(x)
        assert [s[0] for s in post.map()[1:]] == bounds
        # the posterior expects as many transitions as there are, not more
        assert abs(float(post.alpha.sum()) - 1 - len(bounds)) < 0.05


@pytest.mark.parametrize("mode", [False, "offset", "velocity", "first-sample"])
def test_chunking_does_not_change_the_table(mode):
    graph = SegmentGraph(80, [7, 15, 22, 31, 44, 52, 60, 71], max_span=50)
    lib = random_library(K=2)
    x = torch.randn(80, 2, dtype=F64, generator=torch.Generator().manual_seed(14))
    whole = segment_log_likelihood(x, graph, lib, translation_invariant=mode, offset_scale=2.0)
    tiny = segment_log_likelihood(x, graph, lib, translation_invariant=mode, offset_scale=2.0, chunk_elements=300)
    torch.testing.assert_close(tiny, whole, rtol=1e-12, atol=1e-10)
    again = segment_log_likelihood(x, graph, lib, translation_invariant=mode, offset_scale=2.0)  # cached plan
    assert torch.equal(again, whole)


def test_offset_likelihood_against_dense_gaussian_with_broad_prior():
    """D = 2 with cross-DoF covariances: the rank-D formula equals the dense T*D Gaussian of
    x = mu + 1 o + eps with o ~ N(0, s^2 I), up to the O(1/s^2) broad-prior limit."""
    p = random_promp(D=2, seed=7)
    graph = SegmentGraph(12, [5])
    x = torch.randn(12, 2, dtype=F64, generator=torch.Generator().manual_seed(15)) * 0.3 + torch.tensor([2.0, -1.0], dtype=F64)
    s = 1e3
    ll = segment_log_likelihood(x, graph, [p], translation_invariant="offset", offset_scale=s)
    for seg in range(graph.n_segments):
        a, b, e = int(graph.starts[seg]), int(graph.stops[seg]), int(graph.ends[seg])
        z = (torch.arange(a, b) - a).to(F64) / (e - a)
        n = b - a
        cov = torch.block_diag(*p.cov_at(z)) + s ** 2 * torch.eye(2, dtype=F64).repeat(n, n)
        ref = torch.distributions.MultivariateNormal(p.mean_at(z).reshape(-1), covariance_matrix=cov)
        assert abs(float(ref.log_prob(x[a:b].reshape(-1)) - ll[seg, 0])) < 1e-5


def test_velocity_mode_against_dense_difference_model_and_invariance():
    p = random_promp(D=2, seed=8)
    lib = Library((p, random_promp(D=2, seed=9)))
    graph = SegmentGraph(30, [9, 17, 24])
    x = torch.randn(30, 2, dtype=F64, generator=torch.Generator().manual_seed(16))
    ll = segment_log_likelihood(x, graph, lib, translation_invariant="velocity")
    B = p.basis.n_basis
    for s in range(graph.n_segments):
        a, e = int(graph.starts[s]), int(graph.ends[s])
        z = torch.arange(e - a + 1, dtype=F64) / (e - a)
        Phi = torch.kron(torch.eye(2, dtype=F64), p.basis.basis(z))          # ((d+1) * 2 ... ) DoF-major
        Phi = Phi.reshape(2, e - a + 1, 2 * B).transpose(0, 1)               # (d+1, D, D*B)
        dPhi = Phi[1:] - Phi[:-1]
        mean = dPhi @ p.mean_w
        cov = dPhi @ p.cov_w @ dPhi.transpose(-1, -2) + 2 * p.obs_cov
        ref = torch.distributions.MultivariateNormal(mean, covariance_matrix=cov).log_prob(x[a + 1:e + 1] - x[a:e]).sum()
        assert abs(float(ref - ll[s, 0])) < 1e-9
    # shifting a segment's closed range leaves its entry unchanged; shifting everything, log_prob
    s = graph.segment_index(1, 3)
    a, e = int(graph.starts[s]), int(graph.ends[s])
    y = x.clone()
    y[a:e + 1] += torch.tensor([7.0, -3.0], dtype=F64)
    ll2 = segment_log_likelihood(y, graph, lib, translation_invariant="velocity")
    assert abs(float(ll2[s, 0] - ll[s, 0])) < 1e-9 and abs(float(ll2[s, 1] - ll[s, 1])) < 1e-9
    d = SegmentedTrajectory(graph, lib, translation_invariant="velocity")
    assert abs(float(d.log_prob(x + 50.0) - d.log_prob(x))) < 1e-9


def _table_by_step_log_prob(x, graph, promps):
    """The segment table one segment and one primitive at a time (the reference)."""
    out = torch.empty(graph.n_segments, len(promps), dtype=F64)
    for s in range(graph.n_segments):
        a, b, e = int(graph.starts[s]), int(graph.stops[s]), int(graph.ends[s])
        z = (torch.arange(a, b) - a).to(F64) / (e - a)
        for k, p in enumerate(promps):
            out[s, k] = p.step_log_prob(x[a:b], z).sum()
    return out


@pytest.mark.parametrize("D", [1, 3])
def test_table_for_other_dof_counts_and_mixed_bases(D):
    """The closed-form per-entry factorisation for D != 2, and a library whose primitives use
    different bases (grouped per basis, then put back in library order)."""
    from pgm.promp import VonMisesBasis

    g = torch.Generator().manual_seed(21)
    promps = []
    for k, basis in enumerate([RBFBasis(5), RBFBasis(7), RBFBasis(5), VonMisesBasis(6)]):
        B = basis.n_basis
        a = 0.3 * torch.randn(D * B, D * B, dtype=F64, generator=g)
        o = 0.1 * torch.randn(D, D, dtype=F64, generator=g)
        promps.append(ProMP(basis, torch.randn(D * B, dtype=F64, generator=g),
                            a @ a.T + 0.01 * torch.eye(D * B, dtype=F64), o @ o.T + 0.02 * torch.eye(D, dtype=F64)))
    graph = SegmentGraph(45, [7, 16, 23, 31, 38])
    x = torch.randn(45, D, dtype=F64, generator=g)
    ref = _table_by_step_log_prob(x, graph, promps)
    torch.testing.assert_close(segment_log_likelihood(x, graph, promps), ref, rtol=1e-12, atol=1e-9)


def test_table_with_singular_per_step_covariances_uses_jitter():
    """A primitive with a rank-1 weight covariance and no observation noise has singular
    per-step covariances: the table falls back to the jittered factorisation of ``_chol``
    (``C + 1e-10 mean|diag C| I`` for every matrix of the batch) and stays finite."""
    B = 4
    g = torch.Generator().manual_seed(22)
    v = torch.randn(2 * B, 1, dtype=F64, generator=g)
    sing = ProMP(RBFBasis(B), torch.randn(2 * B, dtype=F64, generator=g), v @ v.T, torch.zeros(2, 2, dtype=F64))
    good = random_promp(B=B, seed=23)
    graph = SegmentGraph(30, [9, 18])
    x = torch.randn(30, 2, dtype=F64, generator=g)
    ll = segment_log_likelihood(x, graph, [good, sing])
    assert torch.isfinite(ll).all()
    for s in range(graph.n_segments):
        a, b, e = int(graph.starts[s]), int(graph.stops[s]), int(graph.ends[s])
        z = (torch.arange(a, b) - a).to(F64) / (e - a)
        for k, p in enumerate([good, sing]):
            cov = p.cov_at(z)
            cov = cov + 1e-10 * cov.diagonal(dim1=-2, dim2=-1).abs().mean(-1)[:, None, None] * torch.eye(2, dtype=F64)
            ref = torch.distributions.MultivariateNormal(p.mean_at(z), covariance_matrix=cov).log_prob(x[a:b]).sum()
            # relative 1e-4: rounding of C (~1e-16 |C|) is amplified by the 1e-10 jitter; the next
            # jitter level (1e-9) would change the singular primitive's entries ~10-fold
            assert abs(float(ref - ll[s, k])) < 1e-4 * max(1.0, abs(float(ref)))


@pytest.mark.parametrize("mode", [False, "offset", "velocity"])
def test_uncached_plan_gives_the_same_table(mode, monkeypatch):
    """Graphs too large to keep per-pair indices rebuild them per chunk: same table."""
    import pgm.likelihood as seg

    monkeypatch.setattr(seg, "_GROUPED", False)  # the per-pair scorer both times (grouped: test_probs_scale)
    graph = SegmentGraph(70, [8, 19, 27, 40, 51, 60])
    lib = random_library(K=2)
    x = torch.randn(70, 2, dtype=F64, generator=torch.Generator().manual_seed(24))
    cached = segment_log_likelihood(x, graph, lib, translation_invariant=mode, offset_scale=2.0, chunk_elements=2000)
    monkeypatch.setattr(seg, "_PLAN_CACHE_PAIRS", 0)
    fresh = SegmentGraph(70, [8, 19, 27, 40, 51, 60])
    again = segment_log_likelihood(x, fresh, lib, translation_invariant=mode, offset_scale=2.0, chunk_elements=2000)
    assert not fresh._cache  # nothing kept
    assert torch.equal(again, cached)
