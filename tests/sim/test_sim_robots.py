"""Kinematics of the Panda and KUKA models against pybullet and against finite differences."""

import math

import pybullet as p
import pytest
import torch

from pgm.errors import DataError, InfeasibleError
from pgm.sim import robots, scenes

F64 = torch.float64


def _random_q(robot, n, seed):
    g = torch.Generator().manual_seed(seed)
    return robot.lower + (robot.upper - robot.lower) * torch.rand(n, robot.n_dof, generator=g, dtype=F64)


@pytest.mark.parametrize("make, base", [(robots.panda, ((0.1, -0.2, 0.05), 0.7)), (robots.kuka, ((-0.3, 0.4, 0.0), -2.0))])
def test_fk_agrees_with_pybullet(make, base):
    robot = make().at(*base)
    cid = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(robot.urdf, base[0], p.getQuaternionFromEuler([0, 0, base[1]]), useFixedBase=True, physicsClientId=cid)
        info = [p.getJointInfo(body, i, physicsClientId=cid) for i in range(p.getNumJoints(body, physicsClientId=cid))]
        joint_index = {inf[1].decode(): i for i, inf in enumerate(info)}
        link_index = {inf[12].decode(): i for i, inf in enumerate(info)}
        q = _random_q(robot, 25, seed=1)
        poses = robot.link_poses(q)  # (25, L, 4, 4), one batched pass
        worst_pos = worst_rot = 0.0
        n_links = 0
        for b in range(q.shape[0]):
            for d, name in enumerate(robot.joint_names):
                p.resetJointState(body, joint_index[name], float(q[b, d]), physicsClientId=cid)
            for li, name in enumerate(robot.link_names):
                if name not in link_index:
                    continue  # the base link
                n_links += 1
                state = p.getLinkState(body, link_index[name], computeForwardKinematics=True, physicsClientId=cid)
                pos = torch.tensor(state[4], dtype=F64)
                rot = torch.tensor(p.getMatrixFromQuaternion(state[5]), dtype=F64).view(3, 3)
                worst_pos = max(worst_pos, float((pos - poses[b, li, :3, 3]).norm()))
                worst_rot = max(worst_rot, float((rot - poses[b, li, :3, :3]).abs().max()))
        assert n_links >= 7 * 25
        assert worst_pos < 1e-5
        assert worst_rot < 1e-5
    finally:
        p.disconnect(physicsClientId=cid)


@pytest.mark.parametrize("make", [robots.panda, robots.kuka])
def test_jacobian_matches_finite_differences(make):
    robot = make().at((0.2, 0.1, 0.0), 0.4)
    q = _random_q(robot, 4, seed=2)
    J = robot.jacobian(q)
    assert J.shape == (4, 6, robot.n_dof)
    eps = 1e-6
    cols_v, cols_w = [], []
    for i in range(robot.n_dof):
        dq = torch.zeros(robot.n_dof, dtype=F64)
        dq[i] = eps
        (p1, R1), (p0, R0) = robot.fk(q + dq), robot.fk(q - dq)
        cols_v.append((p1 - p0) / (2 * eps))
        dR = (R1 - R0) / (2 * eps) @ robot.fk(q)[1].transpose(-1, -2)  # skew(ω)
        cols_w.append(torch.stack([dR[..., 2, 1], dR[..., 0, 2], dR[..., 1, 0]], dim=-1))
    assert torch.allclose(J[:, :3], torch.stack(cols_v, -1), atol=1e-7)
    assert torch.allclose(J[:, 3:], torch.stack(cols_w, -1), atol=1e-7)


def test_panda_categories_and_shapes():
    robot = robots.panda()
    assert robot.n_dof == 9 and robot.arm_dofs == tuple(range(7)) and robot.hand_dofs == (7, 8)
    assert robots.kuka().n_dof == 7
    q = robot.rest.expand(2, 3, 9)
    pos, rot = robot.fk(q)
    assert pos.shape == (2, 3, 3) and rot.shape == (2, 3, 3, 3) and pos.dtype == F64
    with pytest.raises(DataError):
        robot.fk(torch.zeros(7, dtype=F64))
    with pytest.raises(DataError):
        robot.fk(torch.full((9,), float("nan"), dtype=F64))


def _tictactoe_targets():
    sites = torch.stack([scenes.site_position(s) for s in ("near", "far", "panel", "basket")])
    return torch.cat([scenes.field_positions(), sites])


def test_ik_reaches_every_field_and_supply_within_a_millimetre():
    down = robots.rotation_down()
    arm = robots.panda()
    targets = _tictactoe_targets()
    res = arm.ik(targets, down)
    pos, rot = arm.fk(res.q)
    assert (pos - targets).norm(dim=-1).max() < 1e-3
    assert (rot - down).abs().max() < 1e-3  # gripper points down
    assert ((res.q >= arm.lower - 1e-12) & (res.q <= arm.upper + 1e-12)).all()
    # both arms of the cleaning cell reach every field
    for name, robot in scenes.cleaning_robots().items():
        r = robot.ik(scenes.field_positions(), robots.rotation_down(math.pi / 2))
        assert (robot.fk(r.q)[0] - scenes.field_positions()).norm(dim=-1).max() < 1e-3, name


def test_ik_position_only_batched_random_reachable_targets():
    robot = robots.kuka()
    q_true = _random_q(robot, 16, seed=3)
    targets = robot.fk(q_true)[0]
    res = robot.ik(targets, check=False)
    assert res.converged.float().mean() >= 0.9  # random targets: most from one start
    assert res.position_error[res.converged].max() < 1e-3
    assert ((res.q >= robot.lower) & (res.q <= robot.upper)).all()


def test_ik_unreachable_target_raises():
    with pytest.raises(InfeasibleError, match="inverse kinematics failed"):
        robots.panda().ik(torch.tensor([3.0, 0.0, 0.5], dtype=F64), max_iter=40)
    res = robots.panda().ik(torch.tensor([3.0, 0.0, 0.5], dtype=F64), check=False, max_iter=50)
    assert not bool(res.converged)
