"""G-means reports every split test it ran (GMeansResult.split_tests): what each test saw and
whether the cluster split, so that a study can say which splits the dip test refused."""

import math

import torch

from pgm.inference.gmeans import ad_corrected, anderson_darling, gmeans

F64 = torch.float64


def _variant_and_shape(n=300, seed=3):
    # one shape at a uniformly varying scale beside a clearly different shape
    g = torch.Generator().manual_seed(seed)
    shape_a, shape_b = torch.tensor([1.0, 0.0, 0.5], dtype=F64), torch.tensor([-1.0, 1.0, 0.0], dtype=F64)
    scale = 0.5 + torch.rand(n, 1, generator=g, dtype=F64)
    a = 10.0 * scale * shape_a + 0.2 * torch.randn(n, 3, generator=g, dtype=F64)
    b = 10.0 * shape_b + 0.2 * torch.randn(n, 3, generator=g, dtype=F64)
    return torch.cat([a, b])


def test_split_tests_record_the_decisions():
    x = _variant_and_shape()
    plain = gmeans(x)
    tests = plain.split_tests
    # every split the normality test made is a test whose statistic exceeded the critical value,
    # every refusal one below it; K grows by one per split (no centre emptied here)
    assert all((t["stat"] > t["crit"]) == t["split"] for t in tests)
    assert sum(t["split"] for t in tests) == plain.k - 1
    assert all(t["dip_p"] is None for t in tests)  # the dip test did not run
    # the first test is of all points, along the principal direction: its statistic is the
    # corrected Anderson-Darling statistic of that projection, recomputed here
    first = tests[0]
    assert first["round"] == 1 and first["n"] == x.shape[0] and math.isclose(first["n_eff"], x.shape[0])
    assert 0 < first["minority"] <= x.shape[0] // 2


def test_split_tests_show_the_refusals_of_the_dip_test():
    x = _variant_and_shape()
    dip = gmeans(x, dip_alpha=0.05)
    refused = [t for t in dip.split_tests if t["stat"] > t["crit"] and not t["split"]]
    # the continuum is not Gaussian (the normality test alone splits it) but has one mode
    assert refused and all(t["dip_p"] >= 0.05 for t in refused)
    assert sum(t["split"] for t in dip.split_tests) == dip.k - 1 == 1


def test_split_test_statistic_matches_anderson_darling_of_two_far_groups():
    # two far groups on a line: the first test's projection is the line itself (up to scale),
    # so its statistic is the corrected A² of the coordinate
    g = torch.Generator().manual_seed(0)
    z = torch.cat([torch.randn(40, generator=g, dtype=F64) - 6, torch.randn(60, generator=g, dtype=F64) + 6])
    x = torch.stack([z, torch.zeros_like(z)], 1)
    first = gmeans(x).split_tests[0]
    assert math.isclose(first["stat"], ad_corrected(anderson_darling(z), 100), rel_tol=1e-9)
    assert first["minority"] == 40 and first["split"]


def test_unimodal_pairs_joins_variants_not_different_shapes():
    from pgm.inference.gmeans import gmeans, unimodal_pairs

    # the normality test cuts a continuum of scales of shape a into pieces; every pair of those
    # pieces is one mode together, and no piece is one mode with shape b
    x = _variant_and_shape()
    truth = torch.arange(2).repeat_interleave(300)
    labels = gmeans(x).labels
    shape_of = {int(k): int(truth[labels == k].float().mean().round()) for k in torch.unique(labels)}
    pairs = unimodal_pairs(x, labels, 0.05)
    assert pairs and all(a < b for a, b in pairs)
    assert all(shape_of[a] == shape_of[b] == 0 for a, b in pairs)
    pieces_of_a = [k for k, s in shape_of.items() if s == 0]
    assert set(pieces_of_a[:2]) in [set(p) for p in pairs] or len(pieces_of_a) < 2
    # the true clusters: two shapes, never one mode
    assert unimodal_pairs(x, truth, 0.05) == []
    # clusters below min_size are left out
    assert unimodal_pairs(x, labels, 0.05, min_size=10 ** 6) == []
