"""Executing conditioned ProMP sequences on the simulated Panda."""

import pytest
import torch

from pgm.errors import DataError
from pgm.promp import ProMP
from pgm.sim import demos, execute, robots, scenes

F64 = torch.float64


@pytest.fixture(scope="module")
def library():
    task = demos.make_demos("tictactoe", seed=11, n=8)
    return {k: ProMP.fit(v, n_basis=10) for k, v in demos.segments_by_label(task).items()}


def test_conditioned_mean_hits_start_and_target(library):
    arm = robots.panda()
    start = arm.rest.clone()
    start[7:] = 0.04
    target = arm.ik(scenes.field_positions()[4:5], robots.rotation_down()).q[0]
    x = execute.conditioned_mean(library["place_right"], 40, start=start, target=target)
    assert x.shape == (40, 9)
    assert torch.allclose(x[0], start, atol=1e-4) and torch.allclose(x[-1], target, atol=1e-4)


def test_execute_sequence_tracks_places_and_renders(library, tmp_path):
    arm = robots.panda()
    home = arm.rest.clone()
    home[7:] = 0.04
    field = scenes.field_positions()[5]
    q_field = arm.ik(field, robots.rotation_down()).q
    q_field[7:] = demos.FINGER_CLOSED["stone"]  # arrive with the stone still held
    stone = scenes.site_position("near") + torch.tensor([-0.025, -0.025, 0.0], dtype=F64)  # stone_near_0
    q_stone = arm.ik(stone, robots.rotation_down()).q
    names = ["pick_near", "close", "place_right", "open", "home"]
    x, b = execute.sequence_trajectory([library[n] for n in names], home, [q_stone, None, q_field, None, home], 40)
    assert x.shape == (5 * 39 + 1, 9) and b.tolist() == [39, 78, 117, 156]
    assert (arm.fk(x[b[2]])[0] - field).norm() < 1e-3  # place ends on the field
    with scenes.tictactoe_scene(board=".........") as s:
        before = s.object_poses()["stone_near_0"]
        res = execute.execute(s, x, frames_every=80, frame_dir=tmp_path)
    assert res.measured.shape == x.shape
    assert res.rms_tracking_error < 0.03 and res.max_tracking_error < 0.2
    assert (arm.fk(res.measured[-1])[0] - arm.fk(home)[0]).norm() < 0.01
    assert res.collisions == []  # no contact with table, board or supplies
    assert len(res.frames) == 3 and all((tmp_path / f"frame_{t:04d}.png").exists() for t in (0, 80, 160))
    # the stone was picked during "close" and released during "open", and now lies on field 5
    assert [(g["body"], g["action"]) for g in res.grasps] == [("stone_near_0", "attach"), ("stone_near_0", "release")]
    assert b[0] <= res.grasps[0]["step"] <= b[1] and b[2] <= res.grasps[1]["step"] <= b[3]
    after = torch.tensor(res.object_poses["stone_near_0"], dtype=F64)
    assert (after[:2] - field[:2]).norm() < 0.01 and (after[:2] - torch.tensor(before[:2], dtype=F64)).norm() > 0.3


def test_execute_reports_collisions():
    # drive the hand through the table: the contact must be reported
    arm = robots.panda()
    start = arm.rest.clone()
    low = arm.ik(torch.tensor([0.45, 0.0, -0.05], dtype=F64), robots.rotation_down()).q
    x = start + torch.linspace(0, 1, 30, dtype=F64).unsqueeze(-1) * (low - start)
    with scenes.tictactoe_scene(board=".........") as s:
        res = execute.execute(s, x)
    assert any(c["body"] in ("table", "board") for c in res.collisions)


def test_execute_rejects_bad_trajectories(library):
    with scenes.tictactoe_scene() as s:
        with pytest.raises(DataError):
            execute.execute(s, torch.zeros(10, 7, dtype=F64))
        with pytest.raises(DataError):
            execute.execute(s, torch.full((10, 9), float("nan"), dtype=F64))
    with pytest.raises(DataError):
        execute.sequence_trajectory([library["home"]], torch.zeros(9, dtype=F64), [], 10)
