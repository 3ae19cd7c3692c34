"""pybullet scenes: the tic-tac-toe table and the bimanual cleaning cell.

Every scene owns its own physics client (``p.DIRECT`` by default, ``p.GUI`` on request) and
passes ``physicsClientId`` on every call, so several scenes coexist in one process and nothing
touches pybullet's global default client.  Close a scene with :meth:`Scene.close` or use it as a
context manager.

Geometry (world frame, metres, z up, table top at z = 0, robots facing +x):

* the 3×3 board is centred at :data:`BOARD_CENTER` with fields :data:`FIELD_SPACING` apart;
  field index ``3·row + col`` (board strings are row-major); row 0 is the far row (largest x),
  column 0 the robot's left (largest y);
* a near and a far stone supply, a side panel (where the right arm puts x stones back) and a
  basket (where the left arm throws o stones).

:func:`field_positions` etc. give the same geometry as tensors for kinematics without pybullet.
"""

from __future__ import annotations

import math
import os
import sys
from functools import lru_cache
from dataclasses import dataclass, field

import torch

from pgm.errors import ConfigError

from . import robots as _robots

DTYPE = torch.float64

BOARD_CENTER = (0.55, 0.0, 0.0)
FIELD_SPACING = 0.10
STONE_RADIUS = 0.02
STONE_HEIGHT = 0.02
# grasp height of the end effector (between the fingertips) above the table
GRASP_HEIGHT = 0.02
# height of the approach point above a grasp
APPROACH_HEIGHT = 0.10

# the two supplies 0.2 m apart (they were 0.32 m): a place starts where its pick ended, so the
# supplies' distance is spread within each place primitive (sim/demos.py COLUMNS, issue 13)
NEAR_SUPPLY = (0.40, 0.30, 0.0)
FAR_SUPPLY = (0.60, 0.33, 0.0)
SIDE_PANEL = (0.50, -0.52, 0.0)
BASKET = (0.50, 0.52, 0.0)
HANDOVER = (0.45, -0.15, 0.25)  # where the toolbox parts are handed to the human

# bimanual cell: arms side by side behind the board, both facing it
_BASE_Y = 0.42
_BASE_X = 0.12
_FACE = math.atan2(_BASE_Y, BOARD_CENTER[0] - _BASE_X)  # yaw that points an arm at the board centre
CLEANING_BASES = {"left": ((_BASE_X, _BASE_Y, 0.0), -_FACE), "right": ((_BASE_X, -_BASE_Y, 0.0), _FACE)}

TASKS = ("tictactoe", "cleaning")


def field_positions(center=BOARD_CENTER, spacing: float = FIELD_SPACING, z: float = GRASP_HEIGHT) -> torch.Tensor:
    """``(9, 3)`` grasp positions of the nine fields (index ``3·row + col``)."""
    idx = torch.arange(9)
    row, col = idx // 3, idx % 3
    x = center[0] + (1 - row).to(DTYPE) * spacing
    y = center[1] + (1 - col).to(DTYPE) * spacing
    return torch.stack([x, y, torch.full((9,), z, dtype=DTYPE)], dim=-1)


def site_position(name: str, z: float = GRASP_HEIGHT) -> torch.Tensor:
    """``(3,)`` grasp position of a named site: ``near``, ``far``, ``panel``, ``basket``, ``handover``."""
    sites = {"near": NEAR_SUPPLY, "far": FAR_SUPPLY, "panel": SIDE_PANEL, "basket": BASKET}
    if name == "handover":
        return torch.tensor(HANDOVER, dtype=DTYPE)
    try:
        x, y, _ = sites[name]
    except KeyError:
        raise ConfigError(f"unknown site {name!r} (known: {', '.join(sorted(sites) + ['handover'])})") from None
    return torch.tensor([x, y, z], dtype=DTYPE)


def _bullet():
    """The pybullet module, imported with its build-time banner (printed on file descriptor 2
    at import) silenced, so that the CLI's stderr carries only its own lines."""
    mod = sys.modules.get("pybullet")
    if mod is not None:
        return mod
    try:
        saved = os.dup(2)
    except OSError:  # no real stderr (embedded interpreters)
        import pybullet

        return pybullet
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        import pybullet
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)
    return pybullet


@dataclass
class SceneArm:
    """An arm in a scene: its kinematic model (already placed), its pybullet body and the body's
    joint indices in the robot's DoF order, and link indices by link name."""

    robot: _robots.Robot
    body: int
    joint_indices: tuple[int, ...]
    link_indices: dict[str, int]


@dataclass
class Scene:
    """A pybullet world with arms and objects.  ``client`` is the physics client id."""

    name: str
    client: int
    arms: dict[str, SceneArm] = field(default_factory=dict)
    bodies: dict[str, int] = field(default_factory=dict)
    stones: list[int] = field(default_factory=list)

    # -- lifetime
    def close(self) -> None:
        """Disconnect this scene's physics client (idempotent)."""
        if self.client >= 0:
            p = _bullet()
            try:
                p.disconnect(physicsClientId=self.client)
            except Exception:  # already gone
                pass
            self.client = -1

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- state
    def set_q(self, arm: str, q) -> None:
        """Reset an arm's joints to ``q (n,)`` (kinematic reset, no dynamics)."""
        p = _bullet()
        a = self.arms[arm]
        for j, v in zip(a.joint_indices, torch.as_tensor(q, dtype=DTYPE).tolist()):
            p.resetJointState(a.body, j, v, physicsClientId=self.client)

    def get_q(self, arm: str) -> torch.Tensor:
        """Current joint positions ``(n,)`` of an arm."""
        p = _bullet()
        a = self.arms[arm]
        states = p.getJointStates(a.body, list(a.joint_indices), physicsClientId=self.client)
        return torch.tensor([s[0] for s in states], dtype=DTYPE)

    def object_poses(self) -> dict[str, list[float]]:
        """World positions ``[x, y, z]`` of every non-arm body (stones included)."""
        p = _bullet()
        out = {}
        for name, body in self.bodies.items():
            pos, _ = p.getBasePositionAndOrientation(body, physicsClientId=self.client)
            out[name] = list(pos)
        return out


def _connect(gui: bool) -> int:
    p = _bullet()
    cid = p.connect(p.GUI if gui else p.DIRECT)
    if cid < 0:
        raise ConfigError("could not start a pybullet client" + (" with a GUI" if gui else ""))
    p.setGravity(0, 0, -9.81, physicsClientId=cid)
    return cid


def _box(cid, half, pos, rgba, mass=0.0, collide=True):
    p = _bullet()
    vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=cid)
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid) if collide else -1
    return p.createMultiBody(mass, col, vis, basePosition=pos, physicsClientId=cid)


def _cylinder(cid, radius, height, pos, rgba, mass=0.0):
    p = _bullet()
    vis = p.createVisualShape(p.GEOM_CYLINDER, radius=radius, length=height, rgbaColor=rgba, physicsClientId=cid)
    col = p.createCollisionShape(p.GEOM_CYLINDER, radius=radius, height=height, physicsClientId=cid)
    return p.createMultiBody(mass, col, vis, basePosition=pos, physicsClientId=cid)


def _add_arm(scene: Scene, name: str, robot: _robots.Robot) -> SceneArm:
    p = _bullet()
    pos = robot.base[:3, 3].tolist()
    yaw = math.atan2(float(robot.base[1, 0]), float(robot.base[0, 0]))
    body = p.loadURDF(robot.urdf, pos, p.getQuaternionFromEuler([0, 0, yaw]), useFixedBase=True,
                      physicsClientId=scene.client)
    info = [p.getJointInfo(body, i, physicsClientId=scene.client) for i in range(p.getNumJoints(body, physicsClientId=scene.client))]
    by_joint = {inf[1].decode(): i for i, inf in enumerate(info)}
    links = {inf[12].decode(): i for i, inf in enumerate(info)}
    links[robot.link_names[0]] = -1  # the base link
    arm = SceneArm(robot, body, tuple(by_joint[j] for j in robot.joint_names), links)
    scene.arms[name] = arm
    scene.set_q(name, robot.rest)
    return arm


def _table_and_board(scene: Scene) -> None:
    cid = scene.client
    scene.bodies["table"] = _box(cid, [0.6, 0.8, 0.02], [0.4, 0.0, -0.02], [0.76, 0.62, 0.45, 1])
    cx, cy, _ = BOARD_CENTER
    half = 1.5 * FIELD_SPACING
    scene.bodies["board"] = _box(cid, [half, half, 0.002], [cx, cy, 0.002], [0.95, 0.95, 0.92, 1])
    # the grid: two lines in each direction (visual only)
    for k in (-0.5, 0.5):
        _box(cid, [half, 0.004, 0.001], [cx, cy + k * FIELD_SPACING, 0.005], [0.1, 0.1, 0.1, 1], collide=False)
        _box(cid, [0.004, half, 0.001], [cx + k * FIELD_SPACING, cy, 0.005], [0.1, 0.1, 0.1, 1], collide=False)


def _supplies(scene: Scene, n_each: int = 4, pads: bool = True) -> None:
    cid = scene.client
    for label, site, rgba in (("near", NEAR_SUPPLY, [0.85, 0.15, 0.1, 1]), ("far", FAR_SUPPLY, [0.85, 0.15, 0.1, 1])):
        if not pads:
            break
        scene.bodies[f"{label}_supply"] = _box(cid, [0.06, 0.06, 0.003], [site[0], site[1], 0.003], [0.35, 0.35, 0.38, 1])
        for k in range(n_each):
            dx = (k % 2 - 0.5) * 0.05
            dy = (k // 2 - 0.5) * 0.05
            body = _cylinder(cid, STONE_RADIUS, STONE_HEIGHT, [site[0] + dx, site[1] + dy, 0.006 + STONE_HEIGHT / 2], rgba, mass=0.02)
            scene.stones.append(body)
            scene.bodies[f"stone_{label}_{k}"] = body
    px, py, _ = SIDE_PANEL
    scene.bodies["side_panel"] = _box(cid, [0.12, 0.015, 0.08], [px, py - 0.06, 0.08], [0.2, 0.45, 0.7, 1])
    bx, by, _ = BASKET
    wall = [0.55, 0.45, 0.3, 1]
    scene.bodies["basket"] = _box(cid, [0.07, 0.07, 0.004], [bx, by, 0.004], wall)
    for sx, sy, hx, hy in ((0.07, 0, 0.004, 0.07), (-0.07, 0, 0.004, 0.07), (0, 0.07, 0.07, 0.004), (0, -0.07, 0.07, 0.004)):
        _box(scene.client, [hx, hy, 0.04], [bx + sx, by + sy, 0.04], wall)


def _board_stones(scene: Scene, board: str) -> None:
    pos = field_positions()
    for i, ch in enumerate(board):
        if ch == ".":
            continue
        rgba = [0.85, 0.15, 0.1, 1] if ch == "x" else [0.15, 0.3, 0.85, 1]
        body = _cylinder(scene.client, STONE_RADIUS, STONE_HEIGHT, [float(pos[i, 0]), float(pos[i, 1]), 0.004 + STONE_HEIGHT / 2], rgba, mass=0.02)
        scene.stones.append(body)
        scene.bodies[f"stone_field_{i}_{ch}"] = body


def _check_board(board: str) -> str:
    if len(board) != 9 or set(board) - set("xo."):
        raise ConfigError(f"board must be 9 characters of 'x', 'o', '.', got {board!r}")
    return board


def tictactoe_scene(board: str = "x.o.x.o..", gui: bool = False) -> Scene:
    """The tic-tac-toe table with one Panda at the origin facing the board, the near and far
    stone supplies, the side panel and the basket; ``board`` places x (red) and o (blue) stones."""
    scene = Scene("tictactoe", _connect(gui))
    try:
        _table_and_board(scene)
        _supplies(scene)
        _board_stones(scene, _check_board(board))
        _add_arm(scene, "arm", _robots.panda())
    except Exception:
        scene.close()
        raise
    return scene


def cleaning_robots() -> dict[str, _robots.Robot]:
    """The two placed Pandas of the bimanual cleaning cell, ``{"left": ..., "right": ...}``."""
    return {name: _robots.panda().at(pos, yaw) for name, (pos, yaw) in CLEANING_BASES.items()}


# where each arm of the cleaning cell waits (gripper pointing down, above its own side)
CLEANING_HOMES = {"left": (0.32, 0.30, 0.30), "right": (0.32, -0.30, 0.30)}


@lru_cache(maxsize=None)
def cleaning_homes() -> dict[str, torch.Tensor]:
    """Home configurations ``(n,)`` of the two cleaning arms (IK to :data:`CLEANING_HOMES`)."""
    arms = cleaning_robots()
    return {name: arms[name].ik(torch.tensor(CLEANING_HOMES[name], dtype=DTYPE), _robots.rotation_down(math.pi / 2)).q
            for name in arms}


def cleaning_scene(board: str = "xo.ox.o.x", gui: bool = False, objects: bool = True) -> Scene:
    """The bimanual cleaning cell: two Pandas side by side behind the board (left arm at +y,
    right arm at −y), both facing it.  ``objects=False`` loads only the arms (collision checks)."""
    scene = Scene("cleaning", _connect(gui))
    try:
        if objects:
            _table_and_board(scene)
            _supplies(scene, n_each=0, pads=False)
            _board_stones(scene, _check_board(board))
        homes = cleaning_homes()
        for name, robot in cleaning_robots().items():
            _add_arm(scene, name, robot)
            scene.set_q(name, homes[name])
    except Exception:
        scene.close()
        raise
    return scene


def make_scene(task: str, gui: bool = False, **kwargs) -> Scene:
    """``"tictactoe"`` → :func:`tictactoe_scene`, ``"cleaning"`` → :func:`cleaning_scene`."""
    if task == "tictactoe":
        return tictactoe_scene(gui=gui, **kwargs)
    if task == "cleaning":
        return cleaning_scene(gui=gui, **kwargs)
    raise ConfigError(f"unknown scene {task!r} (known: {', '.join(TASKS)})")
