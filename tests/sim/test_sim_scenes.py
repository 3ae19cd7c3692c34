"""pybullet scenes: own clients, layout, and rendered pictures that are real pictures."""

import numpy as np
import pybullet as p
import pytest
import torch

from pgm.errors import ConfigError
from pgm.sim import render, robots, scenes


def test_scenes_coexist_on_their_own_clients():
    with scenes.tictactoe_scene() as a, scenes.cleaning_scene() as b:
        assert a.client != b.client
        assert set(b.arms) == {"left", "right"} and set(a.arms) == {"arm"}
        q = robots.panda().rest.clone()
        q[0] = 0.5
        a.set_q("arm", q)
        assert torch.allclose(a.get_q("arm"), q)
        assert not torch.allclose(b.get_q("left"), q)  # the other scene is untouched
        # the pybullet arm sits where the kinematic model says
        for name, arm in b.arms.items():
            state = p.getLinkState(arm.body, arm.link_indices["panda_hand"], computeForwardKinematics=True, physicsClientId=b.client)
            want = arm.robot.fk(b.get_q(name), "panda_hand")[0]
            assert np.allclose(state[4], want.numpy(), atol=1e-5)
    assert a.client == -1 and b.client == -1  # closed


def test_tictactoe_layout_objects():
    with scenes.tictactoe_scene(board="x...o....") as s:
        poses = s.object_poses()
        for name in ("table", "board", "near_supply", "far_supply", "side_panel", "basket"):
            assert name in poses
        fields = scenes.field_positions()
        assert np.allclose(poses["stone_field_0_x"][:2], fields[0, :2].numpy())
        assert np.allclose(poses["stone_field_4_o"][:2], fields[4, :2].numpy())
        assert sum(k.startswith("stone_near") for k in poses) == 4


def test_field_geometry():
    f = scenes.field_positions()
    assert f.shape == (9, 3) and f.dtype == torch.float64
    # row 0 is far (largest x), column 0 the robot's left (largest y)
    assert f[0, 0] > f[6, 0] and f[0, 1] > f[2, 1]
    assert torch.allclose((f[1] - f[0]).norm(), torch.tensor(scenes.FIELD_SPACING, dtype=torch.float64))


def test_bad_scene_arguments():
    with pytest.raises(ConfigError, match="unknown scene"):
        scenes.make_scene("chess")
    with pytest.raises(ConfigError, match="board"):
        scenes.tictactoe_scene(board="xx")
    with pytest.raises(ConfigError):
        scenes.site_position("garage")


@pytest.mark.parametrize("task", ["tictactoe", "cleaning"])
def test_render_is_a_real_picture(task, tmp_path):
    with scenes.make_scene(task) as s:
        img = render.render(s, 320, 240)
    assert img.shape == (240, 320, 3) and img.dtype == np.uint8
    colours = len(np.unique(img.reshape(-1, 3), axis=0))
    assert colours > 200  # shaded geometry, not a flat fill
    assert img.std() > 20
    # the board (near-white squares with black grid lines) is visible in the middle
    centre = img[80:200, 100:240].reshape(-1, 3).astype(int)
    assert ((centre > 220).all(-1)).mean() > 0.05  # board surface
    assert ((centre < 40).all(-1)).mean() > 0.002  # grid lines
    out = render.save_png(img, tmp_path / "x.png")
    import matplotlib.pyplot as plt

    back = (plt.imread(out)[..., :3] * 255).round().astype(np.uint8)
    assert np.array_equal(back, img)
