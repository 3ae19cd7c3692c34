"""BP-AR-HMM: the chain dynamic program against brute force and the semiring core, FFBS by a
chi-square test, the conjugate samplers' moments, recovery of a known AR-HMM, bad input."""

import itertools
import math

import pytest
import torch
from hypothesis import given, settings, strategies as st

from pgm.errors import ConfigError, DataError
from pgm.inference.bp_ar_hmm import (BPARHMM, ARBehaviours, MNIWPrior, _sample_inv_wishart, chain_edge_weights,
                                     chain_hypergraph, chain_log_z, runs_of, sample_states, simulate_ar_hmm,
                                     state_marginals)
from pgm.metrics import adjusted_rand_index
from pgm.testing import assert_discrete_gof

F64 = torch.float64


def _tiny_chain(seed, n, K, dead=()):
    g = torch.Generator().manual_seed(seed)
    log_init = torch.log_softmax(torch.randn(1, K, generator=g, dtype=F64), -1)
    log_trans = torch.log_softmax(torch.randn(1, K, K, generator=g, dtype=F64), -1)
    for k in dead:  # a behaviour the demonstration does not use
        log_init[0, k] = -math.inf
        log_trans[0, :, k] = -math.inf
    log_trans = log_trans - torch.logsumexp(log_trans, -1, keepdim=True)
    log_emit = 2.0 * torch.randn(1, n, K, generator=g, dtype=F64)
    return log_init, log_trans, log_emit


def _enumerate(log_init, log_trans, log_emit):
    """All K^n state paths with their log joint (the brute-force oracle)."""
    n, K = log_emit.shape[1:]
    paths = list(itertools.product(range(K), repeat=n))
    scores = []
    for z in paths:
        s = log_init[0, z[0]] + sum(log_emit[0, t, z[t]] for t in range(n))
        s = s + sum(log_trans[0, z[t - 1], z[t]] for t in range(1, n))
        scores.append(s)
    return paths, torch.stack([torch.as_tensor(s, dtype=F64) for s in scores])


@pytest.mark.parametrize("seed,n,K,dead", [(0, 1, 3, ()), (1, 2, 2, ()), (2, 5, 3, (1,)), (3, 6, 3, ()),
                                           (4, 7, 2, ())])
def test_state_posterior_equals_brute_force_enumeration(seed, n, K, dead):
    li, lt, le = _tiny_chain(seed, n, K, dead)
    marg, log_z = state_marginals(li, lt, le)
    paths, scores = _enumerate(li, lt, le)
    assert float(log_z[0]) == pytest.approx(float(torch.logsumexp(scores, 0)), abs=1e-10)
    assert float(chain_log_z(li, lt, le)[0]) == pytest.approx(float(torch.logsumexp(scores, 0)), abs=1e-10)
    post = torch.softmax(scores, 0)
    brute = torch.zeros(n, K, dtype=F64)
    for p, z in zip(post, paths):
        brute[torch.arange(n), torch.tensor(z)] += p
    torch.testing.assert_close(marg[0], brute, atol=1e-12, rtol=0)
    for k in dead:
        assert float(marg[0, :, k].abs().max()) == 0.0


def test_chain_dp_equals_the_semiring_core_on_the_trellis_hypergraph():
    li, lt, le = _tiny_chain(5, 9, 3)
    hg = chain_hypergraph(9, 3)
    w = chain_edge_weights(li[0], lt[0], le[0])
    marg, log_z = state_marginals(li, lt, le)
    assert float(hg.log_z(w)[0]) == pytest.approx(float(log_z[0]), abs=1e-10)
    # node marginals: the posterior of the edges into each node (t, k), summed
    edge_post = hg.marginals(w)
    head = torch.as_tensor(hg._head_in)
    node_post = torch.zeros(hg.n_nodes, dtype=F64).index_add_(0, head, edge_post)
    torch.testing.assert_close(node_post[1:1 + 27].reshape(9, 3), marg[0], atol=1e-10, rtol=0)


def test_ffbs_draws_follow_the_exact_path_posterior():
    li, lt, le = _tiny_chain(7, 4, 3, dead=(2,))
    paths, scores = _enumerate(li, lt, le)
    probs = dict(zip(paths, torch.softmax(scores, 0).tolist()))
    n = 6000
    z = sample_states(li.expand(n, -1), lt.expand(n, -1, -1), le.expand(n, -1, -1), torch.Generator().manual_seed(0))
    assert_discrete_gof([tuple(r) for r in z.tolist()], probs)


def test_inverse_wishart_draws_have_the_analytic_mean():
    scale = torch.tensor([[2.0, 0.5], [0.5, 1.0]], dtype=F64)
    df = 9.0
    n = 4000
    sig = _sample_inv_wishart(torch.full((n,), df, dtype=F64), scale.expand(n, 2, 2), torch.Generator().manual_seed(1))
    mean = scale / (df - 2 - 1)
    # var of the diagonal entries of IW: 2 s_ii^2 / ((df-p-1)^2 (df-p-3))
    sd = torch.sqrt(2 * scale.diagonal() ** 2 / ((df - 3) ** 2 * (df - 5)) / n)
    z = (sig.mean(0).diagonal() - mean.diagonal()) / sd
    assert float(z.abs().max()) < 4.5


def test_mniw_posterior_concentrates_on_the_generating_regression():
    g = torch.Generator().manual_seed(2)
    A = torch.tensor([[0.9, 0.1, 0.3], [-0.2, 0.8, -0.1]], dtype=F64)
    x = torch.cat([torch.randn(3000, 2, generator=g, dtype=F64), torch.ones(3000, 1, dtype=F64)], 1)
    y = x @ A.T + 0.1 * torch.randn(3000, 2, generator=g, dtype=F64)
    prior = MNIWPrior(torch.zeros(2, 3, dtype=F64), 0.01 * torch.eye(3, dtype=F64), 4.0, torch.eye(2, dtype=F64))
    beh = prior.posterior_sample((x.T @ x)[None], (y.T @ x)[None], (y.T @ y)[None], torch.tensor([3000.0]), g)
    assert float((beh.coef[0] - A).abs().max()) < 0.02
    torch.testing.assert_close(beh.cov[0], 0.01 * torch.eye(2, dtype=F64), atol=2e-3, rtol=0)


def _rot(a):
    return torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]], dtype=F64)


def _known_ar_hmm():
    coef = torch.stack([torch.cat([0.97 * _rot(a), torch.tensor(b, dtype=F64)[:, None]], 1)
                        for a, b in [(0.3, [0.5, 0.0]), (-0.2, [0.0, 1.0]), (0.0, [-1.0, -0.5])]])
    return ARBehaviours(coef, torch.stack([0.01 * torch.eye(2, dtype=F64)] * 3))


def test_recovers_the_behaviours_and_features_of_a_known_ar_hmm():
    features = [[0, 1], [1, 2], [0, 2], [0, 1, 2]]
    demos, states = simulate_ar_hmm(_known_ar_hmm(), features, [200] * 4, seed=0)
    res = BPARHMM(max_behaviours=8, n_sweeps=40, n_basis=None, seed=0).fit(demos)
    assert adjusted_rand_index(torch.cat(states), torch.cat(res.states)) >= 0.9
    assert res.n_primitives == 3
    # the features of the behaviours each demonstration uses match the truth (up to renaming)
    name = {}
    for z_true, z_fit in zip(states, res.states):
        for a, b in zip(z_true.tolist(), z_fit.tolist()):
            name.setdefault(b, a)
    used = [sorted({name[k] for k in z.tolist()}) for z in res.states]
    assert used == [sorted(f) for f in features]
    # segmentation = where the state changes
    for seg, z in zip(res.segmentations, res.states):
        assert seg == runs_of(z) and seg[-1][1] == z.shape[0]


def test_same_seed_same_result_and_the_global_rng_untouched():
    demos, _ = simulate_ar_hmm(_known_ar_hmm(), [[0, 1], [1, 2]], [80, 90], seed=1)
    torch.manual_seed(123)
    before = torch.rand(1)
    torch.manual_seed(123)
    a = BPARHMM(max_behaviours=4, n_sweeps=4, n_basis=None, seed=3).fit(demos)
    assert torch.equal(torch.rand(1), before)
    b = BPARHMM(max_behaviours=4, n_sweeps=4, n_basis=None, seed=3).fit(demos)
    assert a.segmentations == b.segmentations


def test_bad_settings_are_config_errors():
    for kw in ({"max_behaviours": 0}, {"ar_order": 0}, {"n_sweeps": 0}, {"kappa": -1.0}, {"alpha": 0.0},
               {"n_sweeps": 5, "burn_in": 5}):
        with pytest.raises(ConfigError):
            BPARHMM(**kw)


@settings(max_examples=25, deadline=None)
@given(kind=st.sampled_from(["nan", "inf", "ndim", "dof", "short", "empty"]), T=st.integers(0, 12))
def test_bad_demonstrations_are_data_errors_naming_the_problem(kind, T):
    good = torch.randn(20, 2, dtype=F64)
    if kind == "empty":
        demos = []
    elif kind == "nan":
        bad = torch.randn(max(T, 3), 2, dtype=F64)
        bad[T % bad.shape[0], 0] = math.nan
        demos = [good, bad]
    elif kind == "inf":
        bad = torch.randn(max(T, 3), 2, dtype=F64)
        bad[-1, 1] = math.inf
        demos = [good, bad]
    elif kind == "ndim":
        demos = [good, torch.randn(max(T, 1), dtype=F64)]
    elif kind == "dof":
        demos = [good, torch.randn(max(T, 5), 3, dtype=F64)]
    else:
        demos = [good, torch.randn(T % 3, 2, dtype=F64)]
    with pytest.raises(DataError, match="demonstration|no demonstrations"):
        BPARHMM(n_sweeps=2, n_basis=None).fit(demos)
