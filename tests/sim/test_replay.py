"""Chair phases in a new order executed on the simulated Panda (thesis Fig. 3.14, sim/replay.py)."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pgm.errors import DataError
from pgm.sim import replay

F64 = torch.float64


@pytest.fixture(scope="module")
def run():
    from pgm.inference.pipeline import learn_library
    from pgm.sim.tasks import load_task

    task = load_task("chair", seed=0)
    return replay.replay_chair(learn_library(task, seed=0), task, n_legs=2)


@pytest.mark.slow
def test_new_chair_assembly_is_continuous_and_collision_free_on_the_arm(run):
    from pgm.sim.chair import PHASES

    assert run.library["n_primitives"] == 4 and set(run.library["names"]) == set(PHASES)
    # a two-leg assembly from the table: never demonstrated (each demonstration is one leg), and
    # the legs go into holes they never went into
    assert run.sequence == PHASES * 2
    assert math.isfinite(run.figures["sequence_log_prob"])
    assert run.pairs and not set(run.pairs) & set(run.demonstrated)
    f = run.figures
    # continuity: the step across a junction is no larger than a typical step of the motion
    assert f["wrist_junction_cm"] < f["wrist_median_step_cm"]
    assert f["joint_junction_step"] < 2 * f["joint_median_step"]
    assert f["joint_max_step"] < 0.1  # no branch switch of the inverse kinematics anywhere
    # pick ends on its leg, insert in its hole; the arm reaches every wrist pose
    assert f["target_error_cm"] < 0.1
    assert f["ik_position_error_mm"] < 1.0 and f["ik_rotation_error_deg"] < 0.5
    # executed in pybullet: within limits, no contact with the table or itself, on target
    assert f["within_joint_limits"] and f["table_contacts"] == 0 and f["self_contacts"] == 0
    assert f["table_clearance_cm"] > 0 and f["executed_target_error_cm"] < 1.0
    assert f["time_scale"] >= 1 and f["played_steps"] >= f["steps"]
    assert run.q.shape == (run.wrist.shape[0], 9) and run.measured.shape[1] == 9


@pytest.mark.slow
def test_the_collision_checks_see_collisions():
    """Positive controls: a folded arm collides with itself, a hand pushed below the table top
    has a negative clearance; the rest pose does neither, and the excluded pairs are neighbours."""
    from pgm.sim import robots

    scene = replay._chair_scene()
    try:
        rest = scene.arms["panda"].robot.rest
        folded = rest.clone()
        folded[:7] = torch.tensor([0.0, 1.5, 0.0, -3.0, 0.0, 0.5, 0.0], dtype=F64)
        hits, touching = replay.self_collisions(scene, torch.stack([rest, folded]))
        assert hits and all(h["step"] == 1 for h in hits)
        names = robots.panda().link_names
        for a, b in touching:  # always-touching pairs are adjacent in the chain (fixed frames skipped)
            assert abs(names.index(a) - names.index(b)) <= 2
        arm = robots.panda().at(replay.BASE)
        down = arm.ik(torch.tensor([[0.5, 0.0, -0.02]], dtype=F64), robots.rotation_down(), check=False).q
        assert replay._table_clearance(scene, rest[None]) > 0
        assert replay._table_clearance(scene, down) < 0
    finally:
        scene.close()


def test_quaternion_matrices_match_pybullet():
    import pybullet as p

    g = torch.Generator().manual_seed(0)
    q = torch.randn(20, 4, generator=g, dtype=F64)
    R = replay.quat_to_matrix(q)
    q = q / q.norm(dim=-1, keepdim=True)
    for k in range(20):
        w, x, y, z = q[k].tolist()
        ref = torch.tensor(p.getMatrixFromQuaternion([x, y, z, w]), dtype=F64).reshape(3, 3)
        assert torch.allclose(R[k], ref, atol=1e-12)


@given(st.integers(2, 30), st.floats(0.001, 3.0), st.integers(0, 2 ** 31 - 1))
@settings(max_examples=30, deadline=None)
def test_time_scaling_keeps_the_path_and_the_speed_limit(n, amplitude, seed):
    g = torch.Generator().manual_seed(seed)
    q = amplitude * torch.randn(n, 9, generator=g, dtype=F64).cumsum(0)
    out, factor = replay.time_scaled(q, 0.02, speed_limit=1.5)
    assert factor >= 1.0 and torch.equal(out[0], q[0]) and torch.allclose(out[-1], q[-1])
    speed = (out[1:, :7] - out[:-1, :7]).abs().max() / 0.02
    assert float(speed) <= 1.5 * (1 + 1e-9)


@given(st.sampled_from(["nan", "shape", "inf"]))
@settings(max_examples=6, deadline=None)
def test_bad_wrist_poses_are_refused(kind):
    x = torch.zeros(5, 7, dtype=F64)
    x[:, 3] = 1.0
    if kind == "nan":
        x[2, 0] = float("nan")
    elif kind == "inf":
        x[1, 5] = float("inf")
    else:
        x = x[:, :6]
    with pytest.raises(DataError, match="wrist poses"):
        replay.wrist_to_joints(x)


def test_an_assembly_needs_the_chair_task():
    from types import SimpleNamespace

    with pytest.raises(DataError, match="meta\\['legs'\\]"):
        replay.new_assembly(SimpleNamespace(meta={}, demos=[]))
