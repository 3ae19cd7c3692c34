"""The tensor-op forward kinematics of sim/robots.py against an independent peer
(pytorch_kinematics' own FK of the same URDF), and the geometric Jacobian against autograd of FK."""

from __future__ import annotations

import pytest
import torch

from pgm.errors import DataError
from pgm.sim import robots


@pytest.mark.parametrize("make", [robots.panda, robots.kuka])
def test_fk_matches_pytorch_kinematics(make):
    arm = make().at((0.3, -0.2, 0.1), 0.7)
    g = torch.Generator().manual_seed(0)
    q = arm.lower + (arm.upper - arm.lower) * torch.rand(64, arm.n_dof, generator=g, dtype=torch.float64)
    mine = arm.link_poses(q)
    frames = arm.chain.forward_kinematics(q)
    ref = arm.base @ torch.stack([frames[n].get_matrix() for n in arm.link_names], 1)
    torch.testing.assert_close(mine, ref, atol=1e-12, rtol=0)
    # one configuration, and a (2, 32) batch, give the same poses as the flat batch
    torch.testing.assert_close(arm.link_poses(q[5]), mine[5], atol=0, rtol=0)
    torch.testing.assert_close(arm.link_poses(q.reshape(2, 32, -1)), mine.reshape(2, 32, *mine.shape[1:]))


def test_jacobian_is_the_derivative_of_fk():
    arm = robots.panda().at((0.1, 0.2, 0.0), -0.4)
    q = arm.rest + 0.1
    J = arm.jacobian(q)
    Jp = torch.autograd.functional.jacobian(lambda x: arm.fk(x)[0], q)
    torch.testing.assert_close(J[:3], Jp, atol=1e-10, rtol=0)
    # angular part: dR/dq_j R^T = [ω_j]x (to 1e-7: the URDF's fixed rotations come out of the
    # parser orthonormal only to float32 precision, so dR R^T is skew only to that precision)
    dR = torch.autograd.functional.jacobian(lambda x: arm.fk(x)[1], q)  # (3, 3, n)
    R = arm.fk(q)[1]
    for j in range(arm.n_dof):
        W = dR[..., j] @ R.T
        torch.testing.assert_close(torch.stack([W[2, 1], W[0, 2], W[1, 0]]), J[3:, j], atol=1e-7, rtol=0)


def test_thread_setting_is_chosen_and_restored():
    arm = robots.panda()
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        arm.link_poses(torch.zeros(10, arm.n_dof, dtype=torch.float64))
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(old)


def test_unknown_link_and_bad_shape_are_clear_errors():
    arm = robots.panda()
    with pytest.raises(DataError, match="unknown link"):
        arm.link_poses(arm.rest, ["nope"])
    with pytest.raises(DataError, match="entries"):
        arm.link_poses(torch.zeros(3, dtype=torch.float64))
