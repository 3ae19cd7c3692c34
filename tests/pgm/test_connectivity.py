"""Primitive categories (eq. 4.1–4.3) and connectivity (§4.4)."""

import math

import pytest
import torch

from pgm.connectivity import (Connectivity, assign_categories, observed_pairs, plot_connectivity,
                              primitive_connectivity, transition_overlap, velocity_features)
from pgm.errors import DataError
from pgm.promp import Library, ProMP

DOFS = {"arm": [0, 1], "hand": [2]}


def _prim(start, end, n=12, T=60, seed=0, noise=0.02):
    g = torch.Generator().manual_seed(seed)
    z = torch.linspace(0, 1, T, dtype=torch.float64)[:, None]
    s, e = torch.tensor(start, dtype=torch.float64), torch.tensor(end, dtype=torch.float64)
    trajs = []
    for _ in range(n):
        off = noise * torch.randn(3, generator=g, dtype=torch.float64)
        trajs.append(s + off + (e - s) * (3 * z ** 2 - 2 * z ** 3) + 0.002 * torch.randn(T, 3, generator=g, dtype=torch.float64))
    return ProMP.fit(trajs, n_basis=8)


@pytest.fixture(scope="module")
def library():
    prims = {
        "reach": _prim([0, 0, 0], [1, 1, 0], seed=1),
        "back": _prim([1, 1, 1], [0, 0, 1], seed=2),
        "grip": _prim([1, 1, 0], [1, 1, 1], seed=3),
        "far": _prim([5, 5, 0], [6, 6, 0], seed=4),
        "both": _prim([0, 0, 1], [1, 1, 0], seed=5),
    }
    names = tuple(prims)
    return Library(tuple(prims[n] for n in names), names=names)


SEQS = [("reach", "grip", "back"), ("both", "grip", "back")]


def test_categories_are_multi_label_from_velocity(library):
    feats = velocity_features(library.promps)
    cats, eps = assign_categories(feats, DOFS)
    got = dict(zip(library.names, cats))
    assert got["reach"] == {"arm"} and got["back"] == {"arm"} and got["far"] == {"arm"}
    assert got["grip"] == {"hand"}
    assert got["both"] == {"arm", "hand"}
    # eq. 4.3 by hand with explicit thresholds
    cats2, _ = assign_categories(feats, DOFS, {"arm": 10.0, "hand": 0.0})
    for k in range(len(cats2)):
        assert ("arm" in cats2[k]) == bool(feats[k, :2].max() > 10.0)
        assert "hand" in cats2[k]


def test_velocity_feature_bounds_the_mean_velocity(library):
    # eq. 4.2 >= max_t |d mean / dt| (finite differences of the mean trajectory, duration 1)
    feats = velocity_features(library.promps)
    for k, p in enumerate(library.promps):
        m = p.mean(400)
        fd = ((m[1:] - m[:-1]) * 399).abs().max(0).values
        assert bool((feats[k] >= fd * 0.98).all())


def _interval(p, which, n_std):
    m, s = p.mean(50), p.std(50, observation_noise=True)   # the marginal of cov_at (interfaces.md)
    row = 0 if which == "start" else -1
    return m[row] - n_std * s[row], m[row] + n_std * s[row]


def test_overlap_matches_interval_arithmetic(library):
    cats, _ = assign_categories(velocity_features(library.promps), DOFS)
    for n_std in (1.0, 2.0):
        ov = transition_overlap(library.promps, cats, DOFS, n_std=n_std)
        for i, pi in enumerate(library.promps):
            lo_i, hi_i = _interval(pi, "end", n_std)
            for j, pj in enumerate(library.promps):
                shared = cats[i] & cats[j]
                if not shared:
                    assert math.isnan(float(ov[i, j]))
                    continue
                lo_j, hi_j = _interval(pj, "start", n_std)
                dofs = sorted({d for c in shared for d in DOFS[c]})
                vals = [max(0.0, min(float(hi_i[d]), float(hi_j[d])) - max(float(lo_i[d]), float(lo_j[d])))
                        / float(hi_i[d] - lo_i[d]) for d in dofs]
                assert float(ov[i, j]) == pytest.approx(min(vals), abs=1e-9)


def test_threshold_and_con_sets(library):
    pc = primitive_connectivity(library, SEQS, DOFS, alpha=0.9)
    names = library.names
    pairs = observed_pairs(SEQS, names, [pc.categories[n] for n in names])
    shared = [float(pc.overlap[i, j]) for i, j in pairs if not math.isnan(float(pc.overlap[i, j]))]
    assert pc.epsilon == pytest.approx(0.9 * min(shared))
    for i, j in pairs:  # observed transitions stay connectible
        assert pc.connectible(names[i], names[j])
    assert pc.connectible("reach", "grip")          # different categories: not subject to the requirement
    assert not pc.connectible("reach", "far")       # far starts elsewhere
    assert not pc.connectible("far", "back")
    conn = pc.connectivity
    for a in names:
        assert conn.con_next(a, names) == pc.con_next(a)
        assert conn.con_prev(a, names) == pc.con_prev(a)
        for b in names:
            v = float(pc.overlap[names.index(a), names.index(b)])
            assert (b in pc.con_next(a)) == (math.isnan(v) or v >= pc.epsilon)


def test_unrestricted_connectivity():
    c = Connectivity()
    assert c.connectible("x", "y")
    c2 = Connectivity({"a": frozenset({"b"}), "b": frozenset()})
    assert c2.connectible("a", "b") and not c2.connectible("b", "a")
    assert c2.connectible("a", "unknown")


def test_bad_inputs_raise(library):
    with pytest.raises(DataError, match="outside"):
        assign_categories(velocity_features(library.promps), {"arm": [0, 7]})
    with pytest.raises(DataError, match="not a primitive"):
        primitive_connectivity(library, [("reach", "jump")], DOFS)
    with pytest.raises(DataError, match="names"):
        primitive_connectivity(list(library.promps), SEQS, DOFS)


def test_plot_writes_png(library, tmp_path):
    pc = primitive_connectivity(library, SEQS, DOFS)
    out = tmp_path / "con.png"
    plot_connectivity(pc, out, category="arm")
    assert out.stat().st_size > 10_000
