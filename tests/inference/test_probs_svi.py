"""ProbS("svi"): the library size adapts between SVI phases, init is honoured, the segmentation is
right (boundary F1 and ARI against the truth), and the objective is ProbS's tempered evidence."""

import pytest
import torch

from pgm.errors import ConfigError
from pgm.inference.probs import ProbS, _default_offset_scale as _offset_scale
from pgm.metrics import adjusted_rand_index, boundary_f1, sample_labels
from pgm.models.segmentation import SegmentedTrajectory
from pgm.segments import SegmentGraph

F64 = torch.float64


def _two_shapes(seed=0, n_demos=6):
    """2-D demos chaining a bump and a ramp in random order; one false candidate inside every
    bump; returns demos, candidates, true boundaries and per-sample true labels."""
    g = torch.Generator().manual_seed(seed)
    demos, cands, bounds, labels = [], [], [], []
    for _ in range(n_demos):
        pen = torch.zeros(2, dtype=F64)
        parts, c, b, lab, n = [], [], [], [], 0
        for kind in torch.randint(0, 2, (3,), generator=g).tolist():
            L = int(torch.randint(18, 24, (), generator=g))
            z = torch.linspace(0, 1, L, dtype=F64)[:, None]
            if kind == 0:
                shape = torch.cat([z, torch.sin(torch.pi * z)], 1) * torch.tensor([3.0, 2.0], dtype=F64)
            else:
                shape = torch.cat([0.5 * z, -z ** 2], 1) * torch.tensor([2.0, 3.0], dtype=F64)
            piece = pen + shape + 0.01 * torch.randn(L, 2, generator=g, dtype=F64)
            if n > 0:
                piece = piece[1:]
                c.append(n - 1)
                b.append(n - 1)
            if kind == 0:
                c.append(n + piece.shape[0] // 2)
            parts.append(piece)
            lab += [kind] * piece.shape[0]
            n += piece.shape[0]
            pen = piece[-1].clone()
        demos.append(torch.cat(parts))
        cands.append(torch.tensor(sorted(set(c)), dtype=torch.long))
        bounds.append(b)
        labels.append(lab)
    graphs = [SegmentGraph(x.shape[0], cc) for x, cc in zip(demos, cands)]
    return demos, graphs, bounds, labels


@pytest.fixture(scope="module")
def toy():
    return _two_shapes(0)


@pytest.fixture(scope="module")
def prior_run(toy):
    demos, graphs, _, _ = toy
    return ProbS("svi", n_basis=6, init="prior", svi_steps=12, svi_lr=0.005, max_iter=6, temperature=4.0,
                 translation_invariant=True).fit(demos, graphs)


def test_svi_grows_the_library_and_finds_the_true_segmentation(toy, prior_run):
    demos, graphs, bounds, labels = toy
    res = prior_run
    assert res.method == "svi" and res.start == "prior"
    # the prior start is one primitive; G-means between the phases changes K
    ks = [r["n_primitives"] for r in res.history]
    assert ks[0] == 1 and res.n_primitives == 2 and len(set(ks)) >= 2
    assert boundary_f1(res.boundaries(), bounds, tolerance=2) >= 0.85
    truth = torch.tensor([k for lab in labels for k in lab])
    pred = torch.cat([sample_labels(s, x.shape[0]) for s, x in zip(res.segmentations, demos)])
    assert adjusted_rand_index(truth, pred) >= 0.85


def test_svi_objective_is_the_tempered_evidence_of_the_returned_library(toy, prior_run):
    demos, graphs, _, _ = toy
    res = prior_run
    kappa = res.history[-1]["temperature"]
    scale = _offset_scale(demos)
    ti = [SegmentedTrajectory(g, res.library, "offset", scale, temperature=kappa) for g in graphs]
    tempered = sum(float(d.log_prob(x)) for d, x in zip(ti, demos))
    assert res.objective == pytest.approx(tempered, rel=1e-9)
    plain = sum(float(SegmentedTrajectory(g, res.library, "offset", scale).log_prob(x)) for g, x in zip(graphs, demos))
    assert res.log_likelihood == pytest.approx(plain, rel=1e-9)
    # a phase returns its highest evaluated library: the last E-step's objective is that maximum
    phases = sorted({r["phase"] for r in res.history})
    objs = {p: [r["objective"] for r in res.history if r["phase"] == p] for p in phases}
    assert res.objective == pytest.approx(max(objs[phases[-1]]), rel=1e-9)
    # and Adam climbs the exact objective: most phases rise above where they started
    assert sum(max(o) > o[0] + 1e-9 * abs(o[0]) for o in objs.values()) >= len(phases) / 2


def test_svi_honours_init(toy):
    demos, graphs, bounds, _ = toy
    # a given labelled segmentation (the truth) is a warm start: the run keeps it
    truth = [[(a, b, 0) for a, b in zip([0, *bd], [*bd, x.shape[0]])] for x, bd in zip(demos, bounds)]
    res = ProbS("svi", n_basis=6, init=truth, svi_steps=5, max_iter=2).fit(demos, graphs)
    assert res.start == "given" and res.method == "svi"
    over = ProbS("svi", n_basis=6, init="over-segmentation", svi_steps=3, max_iter=1).fit(demos, graphs)
    assert over.start == "over-segmentation"
    with pytest.raises(ConfigError, match="init"):
        ProbS("svi", init="nonsense")
    with pytest.raises(ConfigError, match="svi_steps"):
        ProbS("svi", n_basis=6, svi_steps=0).fit(demos, graphs)


def test_svi_leaves_the_param_store_and_global_rng_alone(toy):
    import pyro

    demos, graphs, _, _ = toy
    pyro.clear_param_store()
    pyro.param("mine", torch.ones(2))
    torch.manual_seed(5)
    expect = torch.rand(1)
    torch.manual_seed(5)
    ProbS("svi", n_basis=6, init="over-segmentation", svi_steps=2, max_iter=1).fit(demos, graphs)
    assert torch.equal(torch.rand(1), expect)
    assert list(pyro.get_param_store().keys()) == ["mine"]


def test_tempered_distribution_rejects_a_temperature_below_one(toy):
    demos, graphs, _, _ = toy
    lib = ProbS("em-gmm", n_basis=6).fit(demos, graphs).library
    with pytest.raises(ConfigError, match="temperature"):
        SegmentedTrajectory(graphs[0], lib, temperature=0.5)


def test_svi_from_the_default_start_adapts_k_and_segments_right(toy):
    """``init="auto"`` (the default): SVI from each of ProbS's data-agnostic starts, the highest
    tempered evidence kept; the kept library has the true size and the segmentation is right."""
    demos, graphs, bounds, labels = toy
    res = ProbS("svi", n_basis=6, svi_steps=8, svi_lr=0.02, max_iter=4, temperature=4.0,
                translation_invariant=True).fit(demos, graphs)
    starts = [a["start"] for a in res.alternatives]
    assert starts == ["prior", "annealed", "over-segmentation"]
    assert res.objective == max(a["objective"] for a in res.alternatives)
    assert res.n_primitives == 2
    assert boundary_f1(res.boundaries(), bounds, tolerance=2) >= 0.85
    truth = torch.tensor([k for lab in labels for k in lab])
    pred = torch.cat([sample_labels(s, x.shape[0]) for s, x in zip(res.segmentations, demos)])
    assert adjusted_rand_index(truth, pred) >= 0.85


def _library_values(lib, generator):
    """A perturbed copy of ``lib``'s tensors as the unconstrained leaves Adam moves, and the
    constrained values built from them (differentiable)."""
    from torch.distributions import transform_to

    from pgm.inference import probs_svi
    from pgm.linalg import cholesky

    K = len(lib)
    start = {"mu": torch.stack([p.mean_w for p in lib.promps]),
             "scale_tril": cholesky(torch.stack([p.cov_w for p in lib.promps]), "cov"),
             "obs_var": torch.stack([p.obs_cov.diagonal() for p in lib.promps]),
             "weights": lib.weights}
    cons = probs_svi._constraints()
    raw = {n: transform_to(cons[n]).inv(start[n]).detach().clone() for n in probs_svi._PARAMS}
    for n in raw:  # away from the fitted optimum, so that every gradient is non-trivial
        raw[n] += 0.1 * torch.randn(raw[n].shape, dtype=F64, generator=generator)
    raw = {n: t.requires_grad_() for n, t in raw.items()}
    assert K >= 2
    return raw, (lambda: {n: transform_to(cons[n])(raw[n]) for n in probs_svi._PARAMS})


@pytest.mark.parametrize("ti", [False, True])
def test_closed_form_gradient_equals_autograd_through_the_dp(ti):
    """The SVI step's gradient (Fisher's identity: expected statistics per phase, no autograd
    through the table or the DP) equals autograd of Σ_τ log Z_κ(τ) through SegmentedTrajectory,
    for every tensor of the library, with and without offsets; and its objective is that sum."""
    from types import SimpleNamespace

    from pgm.inference import probs_svi
    from pgm.promp import Library

    demos, graphs, bounds, _ = _two_shapes(1, n_demos=3)
    two = [[(a, b, k % 2) for k, (a, b) in enumerate(zip([0, *bd], [*bd, x.shape[0]]))] for x, bd in zip(demos, bounds)]
    lib = ProbS("em-gmm", n_basis=4, init=two, translation_invariant=ti, max_iter=1).fit(demos, graphs).library
    scale = _offset_scale(demos) if ti else None
    mode = "offset" if ti else False
    ctx = SimpleNamespace(demos=demos, graphs=graphs, offset_scale=scale)
    pairs = probs_svi._PairGroups(demos, graphs, ti, scale)
    raw, values = _library_values(lib, torch.Generator().manual_seed(3))
    kappa = 2.5
    objective, q = probs_svi.tempered_evidence_surrogate(pairs, ctx, lib[0].basis, values(), kappa)
    ours = torch.autograd.grad(q, [raw[n] for n in probs_svi._PARAMS])
    val = values()
    library = Library(probs_svi._promps(lib[0].basis, val), val["weights"])
    exact = sum(SegmentedTrajectory(g, library, mode, scale, temperature=kappa).log_prob(x) for g, x in zip(graphs, demos))
    theirs = torch.autograd.grad(exact, [raw[n] for n in probs_svi._PARAMS])
    assert objective == pytest.approx(float(exact), rel=1e-11)
    for name, a, b in zip(probs_svi._PARAMS, ours, theirs):
        assert float(b.abs().max()) > 0, name
        assert float((a - b).abs().max()) <= 1e-9 * float(b.abs().max()), name  # (assert_close imports DTensor: 3 s)


def test_segment_tables_from_the_pair_groups_equal_the_library_ones(toy):
    """The tables the SVI step scores from its pair groups equal pgm.likelihood's, with offsets
    (global and per-demonstration offset scale) and without."""
    from pgm.inference import probs_svi
    from pgm.likelihood import _library_pack, _phase_stats, segment_log_likelihoods

    demos, graphs, _, _ = toy
    lib = ProbS("em-gmm", n_basis=5, max_iter=2).fit(demos, graphs).library
    for ti, scale in ((False, None), (True, None), (True, _offset_scale(demos))):
        pairs = probs_svi._PairGroups(demos, graphs, ti, scale)
        tab = _phase_stats(_library_pack(lib.promps), 2, pairs.z, precision=True).reshape(pairs.z.numel(), -1, len(lib))
        ours, _, _ = pairs.evidence_terms(tab)
        theirs = segment_log_likelihoods(demos, graphs, lib, translation_invariant=ti, offset_scale=scale)
        for a, b in zip(ours, theirs):
            assert float((a - b).abs().max()) <= 1e-10 * float(b.abs().max()) + 1e-8


def test_adam_is_the_published_update():
    """The phase's Adam is Kingma & Ba's update with torch's defaults (bias-corrected moments,
    step lr * m_hat / (sqrt(v_hat) + eps)), written out here one number at a time."""
    import math

    from pgm.inference.probs_svi import _Adam

    g = torch.Generator().manual_seed(0)
    ours = torch.randn(4, 3, dtype=F64, generator=g)
    ref = ours.tolist()
    m = [[0.0] * 3 for _ in range(4)]
    v = [[0.0] * 3 for _ in range(4)]
    opt = _Adam([ours], lr=0.01)
    for t in range(1, 21):
        grad = torch.randn(4, 3, dtype=F64, generator=g)
        opt.step([grad])
        for i in range(4):
            for j in range(3):
                gij = float(grad[i, j])
                m[i][j] = 0.9 * m[i][j] + 0.1 * gij
                v[i][j] = 0.999 * v[i][j] + 0.001 * gij * gij
                ref[i][j] -= 0.01 * (m[i][j] / (1 - 0.9 ** t)) / (math.sqrt(v[i][j] / (1 - 0.999 ** t)) + 1e-8)
    assert float((ours - torch.tensor(ref, dtype=F64)).abs().max()) <= 1e-12
