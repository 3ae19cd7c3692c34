"""Execute primitive sequences on the simulated robot (joint position control in pybullet).

A primitive is a :class:`pgm.promp.ProMP` over joint space.  :func:`conditioned_mean` conditions
it on where it must start (the previous primitive's end, phase 0) and, optionally, where it must
end (a target configuration, phase 1) and returns the mean trajectory (Gaussian conditioning of the weights,
:meth:`ProMP.condition`).  :func:`sequence_trajectory` chains several; :func:`execute` plays a
joint trajectory with pybullet's position controller and reports the tracking error, contacts of
the arm with other bodies, the final object poses and optional PNG frames (TinyRenderer).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from pgm.errors import DataError

from . import scenes as _scenes

DTYPE = torch.float64
PHYSICS_HZ = 240

__all__ = ["ExecutionResult", "conditioned_mean", "sequence_trajectory", "execute"]


@dataclass(frozen=True)
class ExecutionResult:
    """What happened when a trajectory was played.

    Attributes: ``commanded (T, n)`` and ``measured (T, n)`` joint positions at the trajectory's
    time steps; ``max_tracking_error`` and ``rms_tracking_error`` (rad / m, over all DoFs and
    steps); ``collisions``: contacts of the arm with bodies not in ``allowed`` as dicts
    ``{"step", "body", "link"}`` (first contact per body/link pair); ``object_poses``: final
    world positions of the scene's bodies; ``frames``: paths of the PNG frames written;
    ``grasps``: ``{"step", "body", "action": "attach" | "release"}`` events.
    """

    commanded: torch.Tensor
    measured: torch.Tensor
    max_tracking_error: float
    rms_tracking_error: float
    collisions: list = field(default_factory=list)
    object_poses: dict = field(default_factory=dict)
    frames: list = field(default_factory=list)
    grasps: list = field(default_factory=list)


def conditioned_mean(promp, n_samples: int, start=None, target=None, y_cov=None) -> torch.Tensor:
    """Mean ``(n_samples, D)`` of ``promp`` conditioned to start at ``start`` (phase 0) and end at
    ``target`` (phase 1); either may be ``None`` (not conditioned)."""
    ts, ys = [], []
    if start is not None:
        ts.append(0.0)
        ys.append(torch.as_tensor(start, dtype=DTYPE))
    if target is not None:
        ts.append(1.0)
        ys.append(torch.as_tensor(target, dtype=DTYPE))
    if ts:
        promp = promp.condition(torch.tensor(ts, dtype=DTYPE), torch.stack(ys), y_cov=y_cov)
    return promp.mean(int(n_samples))


def sequence_trajectory(promps, start, targets, n_samples) -> tuple[torch.Tensor, torch.Tensor]:
    """Chain primitives: each starts where the previous one ended (the first at ``start``) and
    ends at its target (``None``: its own mean end).  ``n_samples`` an int or one per primitive.

    Returns ``(x (T, D), boundaries (K-1,))`` in the layout of :func:`sim.demos.assemble`.
    """
    from .demos import assemble

    promps = list(promps)
    targets = list(targets)
    if len(targets) != len(promps):
        raise DataError(f"{len(promps)} primitives but {len(targets)} targets")
    counts = [n_samples] * len(promps) if isinstance(n_samples, int) else list(n_samples)
    pieces = []
    current = torch.as_tensor(start, dtype=DTYPE)
    for promp, target, n in zip(promps, targets, counts):
        piece = conditioned_mean(promp, n, start=current, target=target)
        pieces.append(piece)
        current = piece[-1]
    return assemble(pieces)


def execute(scene: _scenes.Scene, trajectory, arm: str | None = None, dt: float = 0.02,
            allowed=("stone",), frames_every: int | None = None, frame_dir=None,
            frame_size=(320, 240), force: float = 200.0, grasp: bool = True,
            grasp_radius: float = 0.03) -> ExecutionResult:
    """Play a joint trajectory ``(T, n)`` on ``scene``'s arm with position control.

    The arm is reset to the first sample, then every ``dt`` seconds the next sample becomes the
    position target and the physics steps at 240 Hz.  Contacts between the arm and bodies whose
    name does not contain one of ``allowed`` are reported as collisions.  With ``frames_every=k``
    every k-th step is rendered into ``frame_dir/frame_XXXX.png``.

    With ``grasp=True`` (arms with fingers) a stone within ``grasp_radius`` of the grasp point is
    attached to the hand by a fixed constraint when the commanded fingers close (below 75 % of
    their range), and released when they open again (above 90 %) (friction grasps of small cylinders are unreliable in pybullet), so
    ``object_poses`` shows where the stones were put.
    """
    p = _scenes._bullet()

    arm = arm or next(iter(scene.arms))
    a = scene.arms[arm]
    x = torch.as_tensor(trajectory, dtype=DTYPE)
    if x.ndim != 2 or x.shape[1] != a.robot.n_dof or x.shape[0] < 2:
        raise DataError(f"trajectory must be (T, {a.robot.n_dof}) with T >= 2, got {tuple(x.shape)}")
    if not torch.isfinite(x).all():
        raise DataError("trajectory contains NaN or inf")
    substeps = max(1, int(round(dt * PHYSICS_HZ)))
    cid = scene.client
    p.setTimeStep(1.0 / PHYSICS_HZ, physicsClientId=cid)
    scene.set_q(arm, x[0])
    names = {body: name for name, body in scene.bodies.items()}
    for other_name, other in scene.arms.items():
        if other_name != arm:
            names[other.body] = f"arm:{other_name}"
    link_names = {idx: name for name, idx in a.link_indices.items()}
    joints = list(a.joint_indices)
    measured = []
    collisions, seen = [], set()
    frames = []
    if frames_every:
        from .render import render, save_png

        frame_dir = Path(frame_dir or ".")
    hand = list(a.robot.hand_dofs)
    ee = a.link_indices.get(a.robot.ee_link)
    stone_names = {body: name for name, body in scene.bodies.items() if "stone" in name}
    held, constraint, grasps = None, None, []
    if hand:  # hysteresis on the commanded finger opening: closed below 75 %, open above 90 %
        top = float(a.robot.upper[hand].mean())
        close_level, open_level = 0.75 * top, 0.9 * top
    for t in range(x.shape[0]):
        if grasp and hand and ee is not None:
            width = float(x[t, hand].mean())
            if held is None and width < close_level:
                held, constraint = _attach(p, cid, a.body, ee, stone_names, grasp_radius)
                if held is not None:
                    grasps.append({"step": t, "body": stone_names[held], "action": "attach"})
            elif held is not None and width > open_level:
                p.removeConstraint(constraint, physicsClientId=cid)
                grasps.append({"step": t, "body": stone_names[held], "action": "release"})
                held, constraint = None, None
        p.setJointMotorControlArray(a.body, joints, p.POSITION_CONTROL, targetPositions=x[t].tolist(),
                                    forces=[force] * len(joints), physicsClientId=cid)
        for _ in range(substeps):
            p.stepSimulation(physicsClientId=cid)
        measured.append(scene.get_q(arm))
        for c in p.getContactPoints(bodyA=a.body, physicsClientId=cid):
            other = names.get(c[2], str(c[2]))
            if any(s in other for s in allowed):
                continue
            key = (other, c[3])
            if key not in seen:
                seen.add(key)
                collisions.append({"step": t, "body": other, "link": link_names.get(c[3], str(c[3]))})
        if frames_every and t % frames_every == 0:
            image = render(scene, *frame_size)
            frames.append(str(save_png(image, frame_dir / f"frame_{t:04d}.png")))
    measured = torch.stack(measured)
    err = (measured - x).abs()
    return ExecutionResult(commanded=x, measured=measured, max_tracking_error=float(err.max()),
                           rms_tracking_error=float(err.pow(2).mean().sqrt()), collisions=collisions,
                           object_poses=scene.object_poses(), frames=frames, grasps=grasps)


def _attach(p, cid, body, link, stones: dict, radius: float):
    """Fix the stone nearest to the grasp point (within ``radius``) to the hand link."""
    state = p.getLinkState(body, link, computeForwardKinematics=True, physicsClientId=cid)
    pos, orn = state[4], state[5]
    best, best_d = None, radius
    for stone in stones:
        spos, _ = p.getBasePositionAndOrientation(stone, physicsClientId=cid)
        d = sum((u - v) ** 2 for u, v in zip(spos, pos)) ** 0.5
        if d < best_d:
            best, best_d = stone, d
    if best is None:
        return None, None
    spos, sorn = p.getBasePositionAndOrientation(best, physicsClientId=cid)
    inv_pos, inv_orn = p.invertTransform(pos, orn)
    rel_pos, rel_orn = p.multiplyTransforms(inv_pos, inv_orn, spos, sorn)
    c = p.createConstraint(body, link, best, -1, p.JOINT_FIXED, [0, 0, 0], rel_pos, [0, 0, 0],
                           parentFrameOrientation=rel_orn, physicsClientId=cid)
    p.changeConstraint(c, maxForce=50, physicsClientId=cid)
    return best, c
