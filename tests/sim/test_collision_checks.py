"""Collision checks: the broad phase changes no distance below its horizon, the hull bounds
bracket the exact convex-hull distance, pybullet's link distance is the hull distance less its
two collision margins, and ``cell_collisions`` gives pybullet's answer on sampled configurations
of the cleaning cell (the capsule stage never misses a pybullet collision)."""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize

from pgm.sim import collision, scenes


@pytest.fixture(scope="module")
def sampled():
    paths_l, paths_r = collision._cell_paths(8)
    g = torch.Generator().manual_seed(5)
    k = 120
    ql = paths_l.reshape(-1, 9)[torch.randint(0, 72, (k,), generator=g)]
    qr = paths_r.reshape(-1, 9)[torch.randint(0, 72, (k,), generator=g)]
    # jitter so that the sample is not only the path's own configurations
    ql = ql + 0.05 * torch.randn(ql.shape, generator=g, dtype=torch.float64)
    qr = qr + 0.05 * torch.randn(qr.shape, generator=g, dtype=torch.float64)
    return ql, qr


def test_broad_phase_is_exact_below_its_horizon(sampled):
    ql, qr = sampled
    cell = scenes.cleaning_robots()
    full = collision.arm_distance(cell["left"], ql, cell["right"], qr)
    for upto in (0.0, 0.01, 0.05, 0.3):
        part = collision.arm_distance(cell["left"], ql, cell["right"], qr, upto=upto)
        torch.testing.assert_close(part, full.clamp(max=upto), atol=1e-12, rtol=0)
    # batch shapes are kept
    assert collision.arm_distance(cell["left"], ql.reshape(4, 30, 9), cell["right"], qr.reshape(4, 30, 9),
                                  upto=0.01).shape == (4, 30)


def _pybullet_answers(ql, qr, margin):
    with scenes.cleaning_scene(objects=False) as sc:
        truth = []
        for i in range(ql.shape[0]):
            sc.set_q("left", ql[i])
            sc.set_q("right", qr[i])
            truth.append(bool(p.getClosestPoints(sc.arms["left"].body, sc.arms["right"].body, margin,
                                                 physicsClientId=sc.client)))
    return truth


def test_cell_collisions_give_pybullet_answers(sampled):
    ql, qr = sampled
    margin = collision.DEFAULT_MARGIN
    cell = scenes.cleaning_robots()
    stats = {}
    ours = collision.cell_collisions(ql, qr, margin, stats=stats).tolist()
    truth = _pybullet_answers(ql, qr, margin)
    assert ours == truth
    assert 0 < sum(truth) < len(truth)  # the sample has both answers
    # the hull bounds decide most flagged configurations, both ways; pybullet gets few
    assert stats["hull_contacts"] > 0 and stats["hull_free"] > 0
    assert stats["pybullet"] <= 0.15 * stats["flagged"]
    # no false negatives of the capsule stage at the threshold cell_collisions uses
    near = margin + 2 * collision.BULLET_MARGIN + collision.BAND
    capsules = (collision.arm_distance(cell["left"], ql, cell["right"], qr, upto=near) < near).tolist()
    assert not any(t and not c for t, c in zip(truth, capsules))


def test_cell_collisions_shape_mismatch_is_a_clear_error():
    from pgm.errors import ConfigError

    with pytest.raises(ConfigError, match="configurations"):
        collision.cell_collisions(torch.zeros(3, 9), torch.zeros(2, 9))


@settings(max_examples=25, deadline=None)
@given(st.one_of(st.floats(max_value=-1e-12), st.just(math.nan), st.just(math.inf), st.just(-math.inf)))
def test_cell_collisions_bad_margin_is_a_clear_error(margin):
    from pgm.errors import ConfigError

    with pytest.raises(ConfigError, match="margin"):
        collision.cell_collisions(torch.zeros(2, 9), torch.zeros(2, 9), margin)


def _hull_distance_oracle(a, b):
    """Distance between the convex hulls of the rows of ``a`` and ``b``: min |a^T l - b^T m| over
    the two simplices, by SLSQP (to about 1e-5 when the hulls touch, where the square root
    magnifies its error)."""
    na = a.shape[0]

    def f(w):
        r = a.T @ w[:na] - b.T @ w[na:]
        return r @ r

    cons = [{"type": "eq", "fun": lambda w: w[:na].sum() - 1}, {"type": "eq", "fun": lambda w: w[na:].sum() - 1}]
    w0 = np.concatenate([np.full(na, 1 / na), np.full(b.shape[0], 1 / b.shape[0])])
    res = minimize(f, w0, method="SLSQP", bounds=[(0, 1)] * w0.size, constraints=cons,
                   options={"ftol": 1e-14, "maxiter": 300})
    return math.sqrt(max(res.fun, 0.0))


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.0, 3.0))
def test_hull_distance_bounds_bracket_the_exact_distance(seed, shift):
    g = np.random.default_rng(seed)
    a = g.normal(size=(5, 3))
    b = g.normal(size=(6, 3)) + np.array([shift, 0.0, 0.0])
    truth = _hull_distance_oracle(a, b)
    A = torch.tensor(a.T[None])
    B = torch.tensor(b.T[None])
    gaps = []
    for iters in (1, 5, 200):
        up, lo = collision.hull_distance_bounds(A, B, iters=iters)
        assert float(lo) <= truth + 1e-5 and float(up) >= truth - 1e-5
        gaps.append(float(up - lo))
    assert gaps[2] <= gaps[1] <= gaps[0]  # more steps never loosen the bracket


def test_pybullet_distance_is_the_hull_distance_less_two_margins():
    """pybullet's closest distance between two links is the distance of their meshes' convex
    hulls less 2 * BULLET_MARGIN (each hull inflated by its collision margin), on link pairs of
    sampled cell configurations: the assumption every hull decision rests on."""
    paths_l, paths_r = collision._cell_paths(8)
    g = torch.Generator().manual_seed(7)
    k = 12
    ql = paths_l.reshape(-1, 9)[torch.randint(0, 72, (k,), generator=g)]
    qr = paths_r.reshape(-1, 9)[torch.randint(0, 72, (k,), generator=g)]
    links, verts, _ = collision._hull_vertices()
    arms = scenes.cleaning_robots()
    pl, pr = arms["left"].link_poses(ql, links), arms["right"].link_poses(qr, links)
    rows = []
    with scenes.cleaning_scene(objects=False) as sc:
        body_l, body_r = sc.arms["left"].body, sc.arms["right"].body
        names = [p.getJointInfo(body_l, m, physicsClientId=sc.client)[12].decode()
                 for m in range(p.getNumJoints(body_l, physicsClientId=sc.client))]
        index = {name: names.index(name) if name in names else -1 for name in links}  # link0 is the base
        for c in range(k):
            sc.set_q("left", ql[c])
            sc.set_q("right", qr[c])
            for a, name_a in enumerate(links):
                for b, name_b in enumerate(links):
                    pts = p.getClosestPoints(body_l, body_r, 0.1, linkIndexA=index[name_a], linkIndexB=index[name_b],
                                             physicsClientId=sc.client)
                    if pts:
                        rows.append((c, a, b, min(pt[8] for pt in pts)))
    c, a, b = (torch.tensor([r[m] for r in rows]) for m in range(3))
    dpb = torch.tensor([r[3] for r in rows], dtype=torch.float64)
    Ta, Tb = pl[c, a], pr[c, b]
    up, lo = collision.hull_distance_bounds(torch.bmm(Ta[:, :3, :3], verts[a]) + Ta[:, :3, 3:],
                                            torch.bmm(Tb[:, :3, :3], verts[b]) + Tb[:, :3, 3:], iters=400)
    tight = (up - lo < 1e-5) & (lo > 1e-3)
    assert int(tight.sum()) >= 10
    offset = dpb[tight] - up[tight]
    assert (offset - (-2 * collision.BULLET_MARGIN)).abs().max() < 1e-4
    # on every separated pair pybullet is no closer than the certified lower bound allows, and
    # pairs whose hulls (nearly) overlap are contacts for pybullet too
    sep = lo > 0
    assert (dpb[sep] >= lo[sep] - 2 * collision.BULLET_MARGIN - 1e-4).all()
    assert (dpb[up < 1e-3] < 0).all()
