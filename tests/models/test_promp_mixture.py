import itertools

import pyro
import pytest
import torch
from pyro.infer import TraceEnum_ELBO

from pgm.models.promp_mixture import (SegmentBatch, enumerated_log_likelihood, map_components, mixture_log_likelihood,
                                  mixture_params, promp_mixture_model, responsibilities, sample_components,
                                  segment_log_likelihoods)
from pgm.promp import Library, ProMP, RBFBasis
from pgm.testing import assert_discrete_gof

F64 = torch.float64


def _setup(seed=0, k=3, d=2, b=5):
    g = torch.Generator().manual_seed(seed)
    basis = RBFBasis(b)
    promps = []
    for j in range(k):
        a = torch.randn(d * b, d * b, dtype=F64, generator=g)
        promps.append(ProMP(basis, 2.0 * torch.randn(d * b, dtype=F64, generator=g), 0.3 * a @ a.T / (d * b),
                            (0.05 + 0.02 * j) * torch.eye(d, dtype=F64)))
    lib = Library(tuple(promps), torch.tensor([0.5, 0.3, 0.2][:k], dtype=F64))
    segments = []
    for n, T in enumerate((6, 11, 11, 4, 17, 9)):
        segments.append(promps[n % k].sample(1, T, generator=g)[0])
    return lib, segments


def _closed_form(lib, segments, likelihood):
    if likelihood == "joint":
        ll = torch.stack([torch.stack([p.log_prob(s) for p in lib]) for s in segments])
    else:
        ll = torch.stack([torch.stack([p.step_log_prob(s).sum() for p in lib]) for s in segments])
    return ll, torch.logsumexp(ll + lib.weights.log(), -1).sum()


@pytest.mark.parametrize("likelihood", ["joint", "steps"])
def test_enumerated_elbo_equals_closed_form_mixture_log_likelihood(likelihood):
    lib, segments = _setup()
    params = mixture_params(lib)
    ll_ref, ref = _closed_form(lib, segments, likelihood)
    assert torch.allclose(segment_log_likelihoods(segments, params["means"], params["covs"], params["obs_cov"],
                                                  params["basis"], likelihood), ll_ref, atol=1e-9)
    elbo = TraceEnum_ELBO(max_plate_nesting=1)
    loss = elbo.loss(promp_mixture_model, lambda *a, **k: None, segments, likelihood=likelihood, **params)
    assert abs(-loss - ref.item()) < 1e-8 * max(1.0, abs(ref.item()))
    assert torch.allclose(enumerated_log_likelihood(segments, likelihood=likelihood, **params), ref, atol=1e-8)
    assert torch.allclose(mixture_log_likelihood(segments, likelihood=likelihood, **params), ref, atol=1e-9)


def test_closed_form_equals_brute_force_sum_over_all_assignments():
    lib, segments = _setup(seed=1)
    segments = segments[:4]
    params = mixture_params(lib)
    ll, _ = _closed_form(lib, segments, "joint")
    terms = []
    for labels in itertools.product(range(3), repeat=4):
        terms.append(sum(lib.weights[k].log() + ll[n, k] for n, k in enumerate(labels)))
    brute = torch.logsumexp(torch.stack(terms), 0)
    assert torch.allclose(enumerated_log_likelihood(segments, **params), brute, atol=1e-9)


def test_infer_discrete_map_equals_argmax_responsibilities():
    lib, segments = _setup(seed=2)
    params = mixture_params(lib)
    r = responsibilities(segments, **params)
    assert r.shape == (6, 3) and torch.allclose(r.sum(-1), torch.ones(6, dtype=F64))
    labels = map_components(segments, **params)
    assert labels.shape == (6,)
    assert torch.equal(labels, r.argmax(-1))
    # a SegmentBatch built once gives the same answers
    batch = SegmentBatch.build(segments, params["basis"])
    assert torch.equal(map_components(batch, **params), labels)


def test_posterior_samples_follow_responsibilities():
    # one ambiguous segment: two components that explain it about equally well
    basis = RBFBasis(3)
    eye = torch.eye(3, dtype=F64)
    a = ProMP(basis, torch.zeros(3, dtype=F64), eye, torch.eye(1, dtype=F64) * 0.5)
    b = ProMP(basis, torch.full((3,), 1.5, dtype=F64), eye, torch.eye(1, dtype=F64) * 0.5)
    lib = Library((a, b), torch.tensor([0.4, 0.6], dtype=F64))
    seg = [torch.full((5, 1), 0.5, dtype=F64)] * 2000  # independent copies in the plate
    params = mixture_params(lib)
    r = responsibilities(seg[:1], **params)[0]
    assert 0.2 < r[0] < 0.8
    pyro.set_rng_seed(0)
    draws = sample_components(seg, **params).tolist()
    assert_discrete_gof(draws, {0: float(r[0]), 1: float(r[1])})
    with pytest.raises(AssertionError):  # the check is sharp enough to see the prior instead
        assert_discrete_gof(draws, {0: 0.4, 1: 0.6})


def test_gradients_flow_to_the_parameters():
    lib, segments = _setup(seed=3)
    params = mixture_params(lib)
    means = params["means"].clone().requires_grad_(True)
    value = enumerated_log_likelihood(segments, params["weights"], means, params["covs"], params["obs_cov"],
                                      params["basis"])
    value.backward()
    assert means.grad is not None and torch.isfinite(means.grad).all() and means.grad.abs().sum() > 0
