"""Collision checks: the broad phase changes no distance below its horizon, and
``cell_collisions`` gives pybullet's answer on sampled configurations of the cleaning cell
(the capsule stage never misses a pybullet collision)."""

from __future__ import annotations

import pybullet as p
import pytest
import torch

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


def test_cell_collisions_give_pybullet_answers(sampled):
    ql, qr = sampled
    margin = collision.DEFAULT_MARGIN
    cell = scenes.cleaning_robots()
    with scenes.cleaning_scene(objects=False) as sc:
        ours = collision.cell_collisions(ql, qr, margin, scene=sc).tolist()
        truth = []
        for i in range(ql.shape[0]):
            sc.set_q("left", ql[i])
            sc.set_q("right", qr[i])
            truth.append(bool(p.getClosestPoints(sc.arms["left"].body, sc.arms["right"].body, margin,
                                                 physicsClientId=sc.client)))
    assert ours == truth
    assert 0 < sum(truth) < len(truth)  # the sample has both answers
    capsules = (collision.arm_distance(cell["left"], ql, cell["right"], qr, upto=margin) < margin).tolist()
    assert not any(t and not c for t, c in zip(truth, capsules))  # no false negatives


def test_cell_collisions_shape_mismatch_is_a_clear_error():
    from pgm.errors import ConfigError

    with pytest.raises(ConfigError, match="configurations"):
        collision.cell_collisions(torch.zeros(3, 9), torch.zeros(2, 9))


def test_hull_point_certificates_are_pybullet_contacts():
    """The configurations certified by hull vertices closer than the margin (skipping
    pybullet) are pybullet contacts, on configurations along the cell's reaching motions where
    many pairs do collide; and the certificate decides a share of them."""
    paths_l, paths_r = collision._cell_paths(8)
    g = torch.Generator().manual_seed(6)
    k = 200
    ql = paths_l.reshape(-1, 9)[torch.randint(0, 72, (k,), generator=g)]
    qr = paths_r.reshape(-1, 9)[torch.randint(0, 72, (k,), generator=g)]
    margin = collision.DEFAULT_MARGIN
    arms = scenes.cleaning_robots()
    links = collision._hull_samples()[0]
    pl, pr = arms["left"].link_poses(ql, links), arms["right"].link_poses(qr, links)
    a0, a1, ra = collision.capsule_points(arms["left"], ql)
    b0, b1, rb = collision.capsule_points(arms["right"], qr)
    n, i, j, d = collision._close_pairs(a0, a1, ra, b0, b1, rb, margin)
    certain = collision._certain_contacts(pl, pr, n, i, j, d, margin)
    with scenes.cleaning_scene(objects=False) as sc:
        truth = []
        for c in range(k):
            sc.set_q("left", ql[c])
            sc.set_q("right", qr[c])
            truth.append(bool(p.getClosestPoints(sc.arms["left"].body, sc.arms["right"].body, margin,
                                                 physicsClientId=sc.client)))
    truth = torch.tensor(truth)
    assert not (certain & ~truth).any()
    assert int(certain.sum()) >= 0.2 * int(truth.sum()) > 0  # not vacuous: it decides some
