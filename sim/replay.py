"""Learned chair phases sequenced in a new order and executed on the simulated Panda (thesis
§3.4.2, Fig. 3.14).

The chain: ProbS learns the chair library from the wrist demonstrations (the caller runs
:func:`pgm.inference.pipeline.learn_library` on the ``chair`` task: ``pick``, ``show``,
``insert``, ``return``); a first-order :class:`pgm.models.transitions.TransitionTable` is
fitted to the demonstrations recorded back to back (each one ends at home, where the next
begins, so the table also learns ``return → pick``); a sequence drawn from the table that was
never demonstrated (a whole assembly of several legs) is turned into one wrist trajectory by
:func:`pgm.models.transitions.continuous_trajectory`: every phase starts where the previous one
ended, ``pick`` ends at its leg and ``insert`` at its hole (positions conditioned, orientation
left to the primitive), and the legs go into holes they never went into in the demonstrations.
The thesis widened its primitives (learned from six samples) before conditioning them on new
targets; here the targets are exact constraints of the Gaussian weights, under which the
conditioned mean does not depend on such a scale (``cov_scale`` stays 1; it matters only for a
noisy target, ``target_var > 0``).

The wrist poses become Panda joint configurations by inverse kinematics (tool frame = the
tracked wrist frame; the Panda's base stands at :data:`BASE`), which are played with pybullet's
position control in a scene with a table (:func:`replay_chair`).  Checked: continuity at the
junctions (in the wrist and in joint space), joint limits, contacts with the table during the
dynamic run, and self-collision at every measured configuration (pybullet closest points between
links that are not always touching; the pairs touching at the rest pose are adjacent links).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from pgm.errors import ConfigError, DataError

DTYPE = torch.float64
#: where the Panda's base stands in the chair scene (the thesis' KUKA stood at the table's edge)
BASE = (0.1, 0.0, 0.0)
#: finger opening (m per finger) held during the replay (the human wrist has no finger DoFs)
FINGERS = 0.02
#: how deep (m) below the hole's rim ``insert`` ends (the demonstrations push 2-4 cm)
INSERT_DEPTH = 0.03
#: joint speed (rad/s) the replay keeps below: a human's wrist turns faster than the Panda's
#: joints may (2.175-2.61 rad/s), so the joint trajectory is played slower where needed
SPEED_LIMIT = 1.5

__all__ = ["ChairReplay", "new_assembly", "chair_trajectory", "wrist_to_joints", "replay_chair",
           "self_collisions", "quat_to_matrix", "time_scaled"]


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``(..., 3, 3)`` of quaternions ``(..., 4)`` ``(w, x, y, z)``, any
    non-zero norm (pytorch-kinematics' conversion, which divides by the squared norm)."""
    import pytorch_kinematics as pk

    return pk.transforms.quaternion_to_matrix(torch.as_tensor(q, dtype=DTYPE))


def new_assembly(task, n_legs: int = 4) -> tuple[tuple, tuple]:
    """``(pairs, demonstrated)``: ``n_legs`` (leg, hole) index pairs of which none was
    demonstrated (leg ``legs[i]`` of the task's order goes into hole ``holes[i + 1]``, the legs
    taken in reverse order), and the demonstrated pairs.  ``task.meta`` holds the chair task's
    ``legs`` and ``holes`` permutations (demonstration ``d`` used ``legs[d % 4], holes[d % 4]``)."""
    from .chair import _HOLES, _LEGS

    if not {"legs", "holes"} <= set(getattr(task, "meta", {}) or {}):
        raise DataError("a chair assembly needs the chair task's meta['legs'] and meta['holes'] permutations")
    legs, holes = list(task.meta["legs"]), list(task.meta["holes"])
    if not 1 <= n_legs <= len(_LEGS):
        raise ConfigError(f"n_legs must be 1..{len(_LEGS)}, got {n_legs}")
    shown = tuple(sorted({(legs[d % len(legs)], holes[d % len(holes)]) for d in range(len(task.demos))}))
    pairs = tuple((legs[i], holes[(i + 1) % len(_HOLES)]) for i in reversed(range(len(_LEGS))))[:n_legs]
    assert not set(pairs) & set(shown)
    return pairs, shown


def _targets(sequence, pairs) -> list:
    """Per phase of ``sequence`` an end target (7,) with NaN orientation, or ``None``: the k-th
    ``pick`` ends at leg ``pairs[k][0]``, the k-th ``insert`` in hole ``pairs[k][1]``."""
    from .chair import _HOLES, _LEGS, _SEAT

    nan = torch.full((4,), float("nan"), dtype=DTYPE)
    out, n_pick, n_insert = [], 0, 0
    for name in sequence:
        if name == "pick" and n_pick < len(pairs):
            out.append(torch.cat([torch.tensor(_LEGS[pairs[n_pick][0]], dtype=DTYPE), nan]))
            n_pick += 1
        elif name == "insert" and n_insert < len(pairs):
            hx, hy = _HOLES[pairs[n_insert][1]]
            rim = torch.tensor(_SEAT, dtype=DTYPE) + torch.tensor([hx, hy, -INSERT_DEPTH], dtype=DTYPE)
            out.append(torch.cat([rim, nan]))
            n_insert += 1
        else:
            out.append(None)
    return out


def chair_trajectory(result, task, generator: torch.Generator, n_legs: int = 4, cov_scale: float = 1.0):
    """Sequence and wrist trajectory of a new assembly from a learned chair library.

    ``result``: :class:`pgm.inference.pipeline.LibraryResult` of the chair task.  Returns
    ``(sequence, pairs, table, x (T, 7), boundaries, targets)``: the sequence drawn from the
    transition table of the back-to-back demonstrations (``n_legs`` times as many phases as one
    demonstration, none of the demonstrations), the (leg, hole) pairs of :func:`new_assembly`,
    the table, the conditioned trajectory and its phase boundaries, the per-phase end targets."""
    from pgm.models.transitions import TransitionTable, continuous_trajectory, mean_durations

    session = tuple(a for seq in result.sequences for a in seq)
    table = TransitionTable.fit([session], names=result.library.names)
    per_demo = round(len(session) / len(result.sequences))
    sequence = table.sample_unseen([*result.sequences, session], generator, length=n_legs * per_demo)
    pairs, _ = new_assembly(task, n_legs)
    targets = _targets(sequence, pairs)
    durations = mean_durations(result.segmentation.segmentations, result.library.names)
    start = torch.stack([x[0] for x in task.demos]).mean(0)  # the demonstrations' mean home pose
    x, b = continuous_trajectory(result.library, sequence, durations, start=start, targets=targets,
                                 cov_scale=cov_scale)
    return sequence, pairs, table, x, b, targets


def wrist_to_joints(x: torch.Tensor, robot=None, chunk: int = 8, iters: int = 50) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Panda configurations ``(T, 9)`` for wrist poses ``x (T, 7)`` (position, quaternion) by
    batched inverse kinematics, fingers at :data:`FINGERS`; also the position and orientation
    errors ``(T,)`` (m, rad) of the solutions."""
    from . import robots as _robots

    robot = robot or _robots.panda().at(BASE)
    x = torch.as_tensor(x, dtype=DTYPE)
    if x.ndim != 2 or x.shape[1] != 7 or not bool(torch.isfinite(x).all()):
        raise DataError(f"wrist poses must be a finite (T, 7) tensor, got {tuple(x.shape)}")
    R = quat_to_matrix(x[:, 3:])
    q0 = robot.rest.clone()
    q0[7:] = FINGERS
    parts = []
    for pos, rot in zip(x[:, :3].split(chunk), R.split(chunk)):  # over chunks of samples
        # each chunk starts from the previous chunk's last solution and follows it without the
        # pull towards the rest pose (that pull, and one batch started from the rest pose, let
        # the redundant arm switch between solution branches: jumps of 0.8-1.4 rad between
        # consecutive samples); damped steps of at most 0.05 rad keep the track
        parts.append(robot.ik(pos, rot, q0=q0, check=False, max_iter=iters, damping=0.02, max_step=0.05,
                              nullspace_gain=0.0).q)
        q0 = parts[-1][-1]
    q = torch.cat(parts)
    q = q.clone()
    q[:, 7:] = FINGERS
    pos, rot = robot.fk(q)
    perr = (pos - x[:, :3]).norm(dim=-1)
    rerr = _robots._rotation_angle(rot, R)
    return q, perr, rerr


def _chair_scene():
    """A pybullet scene: the table (collides), the seat, its holes and the legs (visual only), a
    Panda at :data:`BASE`."""
    from . import robots as _robots
    from . import scenes as _scenes
    from .chair import _HOLES, _LEGS, _SEAT

    scene = _scenes.Scene("chair", _scenes._connect(False))
    cid = scene.client
    scene.bodies["table"] = _scenes._box(cid, [0.6, 0.8, 0.02], [0.45, 0.0, -0.02], [0.76, 0.62, 0.45, 1])
    sx, sy, sz = _SEAT
    scene.bodies["seat"] = _scenes._box(cid, [0.12, 0.12, 0.01], [sx, sy, sz - 0.01], [0.55, 0.4, 0.25, 1],
                                        collide=False)
    for k, (hx, hy) in enumerate(_HOLES):
        _scenes._box(cid, [0.012, 0.012, 0.001], [sx + hx, sy + hy, sz + 0.001], [0.1, 0.1, 0.1, 1], collide=False)
    for k, leg in enumerate(_LEGS):
        scene.bodies[f"leg_{k}"] = _scenes._box(cid, [0.015, 0.015, 0.05], [leg[0], leg[1], 0.05],
                                                [0.85, 0.75, 0.55, 1], collide=False)
    _scenes._add_arm(scene, "panda", _robots.panda().at(BASE))
    return scene


def _link_pairs(scene, arm: str = "panda") -> tuple[list, list]:
    """``(checked, touching)``: the arm's link pairs checked for self-collision and those in
    contact at the rest pose (adjacent links, excluded)."""
    p = scene_bullet()
    body = scene.arms[arm].body
    n = p.getNumJoints(body, physicsClientId=scene.client)
    scene.set_q(arm, scene.arms[arm].robot.rest)
    pairs = [(i, j) for i in range(-1, n) for j in range(i + 1, n)]
    touching = [ij for ij in pairs if p.getClosestPoints(body, body, 0.0, linkIndexA=ij[0], linkIndexB=ij[1],
                                                         physicsClientId=scene.client)]
    return [ij for ij in pairs if ij not in touching], touching


def scene_bullet():
    from . import scenes as _scenes

    return _scenes._bullet()


def self_collisions(scene, q: torch.Tensor, arm: str = "panda", every: int = 1) -> tuple[list, list]:
    """``(contacts, touching)``: ``{"step", "links", "distance"}`` for every configuration of
    ``q (T, n)`` (each ``every``-th) where two of the arm's links that are apart at the rest pose
    overlap (pybullet closest points at distance 0), and the excluded, always-touching pairs."""
    p = scene_bullet()
    checked, touching = _link_pairs(scene, arm)
    body = scene.arms[arm].body
    names = {-1: scene.arms[arm].robot.link_names[0]}
    names.update({i: p.getJointInfo(body, i, physicsClientId=scene.client)[12].decode()
                  for i in range(p.getNumJoints(body, physicsClientId=scene.client))})
    out = []
    for t in range(0, q.shape[0], every):
        scene.set_q(arm, q[t])
        for i, j in checked:
            pts = p.getClosestPoints(body, body, 0.0, linkIndexA=i, linkIndexB=j, physicsClientId=scene.client)
            if pts:
                out.append({"step": t, "links": (names[i], names[j]), "distance": min(c[8] for c in pts)})
    return out, [(names[i], names[j]) for i, j in touching]


def _table_clearance(scene, q: torch.Tensor, arm: str = "panda") -> float:
    """Smallest distance (m) between the arm and the table over the configurations ``q``."""
    p = scene_bullet()
    body, table = scene.arms[arm].body, scene.bodies["table"]
    best = math.inf
    for t in range(q.shape[0]):
        scene.set_q(arm, q[t])
        pts = p.getClosestPoints(body, table, 0.5, physicsClientId=scene.client)
        d = [c[8] for c in pts if c[3] != -1]  # the base link stands on the table
        if d:
            best = min(best, min(d))
    return best


@dataclass(frozen=True)
class ChairReplay:
    """A new chair assembly executed on the simulated Panda (:func:`replay_chair`).

    ``sequence``: the phases drawn from the table; ``pairs``/``demonstrated``: (leg, hole) pairs
    assembled / shown in the demonstrations; ``wrist (T, 7)``, ``boundaries``; ``q (T, 9)`` the
    commanded configurations, ``measured (T, 9)`` pybullet's; ``figures``: the checks (see
    :func:`replay_chair`); ``library``: the learning figures (K, boundary F1, ...)."""

    sequence: tuple
    pairs: tuple
    demonstrated: tuple
    wrist: torch.Tensor
    boundaries: torch.Tensor
    q: torch.Tensor
    measured: torch.Tensor
    targets: list
    figures: dict = field(default_factory=dict)
    library: dict = field(default_factory=dict)
    frames: list = field(default_factory=list)


def _steps(x: torch.Tensor, b: torch.Tensor, dims) -> tuple[float, float, float]:
    """(largest step at a junction, median step, largest step) between consecutive samples."""
    d = (x[1:, dims] - x[:-1, dims]).norm(dim=-1)
    at = torch.cat([d[b - 1], d[b]])
    return float(at.max()), float(d.median()), float(d.max())


def replay_chair(result, task, n_legs: int = 4, *, seed: int = 0, cov_scale: float = 1.0,
                 frames_every: int | None = None, frame_dir=None, progress=None) -> ChairReplay:
    """Draw a new assembly from the transition table of a learned chair library, condition it,
    convert it to Panda joints and execute it in pybullet.

    ``result``: the :class:`pgm.inference.pipeline.LibraryResult` of ProbS on ``task`` (the
    ``chair`` task, ``learn_library(task)``; learning is left to the caller, :mod:`pgm.sim` does
    not import :mod:`pgm.inference`); ``seed`` seeds the table's draw.

    ``figures``: ``wrist_junction_cm`` / ``wrist_median_step_cm`` / ``wrist_max_step_cm`` (steps
    between consecutive wrist samples), ``joint_junction_step`` / ``joint_median_step`` /
    ``joint_max_step`` (rad, largest joint change), ``target_error_cm`` (wrist end of each
    conditioned phase vs its leg or hole), ``ik_position_error_mm``, ``ik_rotation_error_deg``,
    ``executed_target_error_cm`` (measured tool position vs target), ``within_joint_limits``,
    ``table_contacts``, ``self_contacts``, ``table_clearance_cm``, ``max_tracking_error``."""
    from .execute import execute

    say = progress or (lambda s: None)
    res = result
    say(f"chair library: K {res.figures['n_primitives']}, boundary F1 {res.figures.get('boundary_f1', float('nan')):.3f}")
    g = torch.Generator().manual_seed(int(seed))
    sequence, pairs, table, x, b, targets = chair_trajectory(res, task, g, n_legs, cov_scale)
    q, perr, rerr = wrist_to_joints(x)
    robot = None
    scene = _chair_scene()
    try:
        robot = scene.arms["panda"].robot
        played, factor = time_scaled(q, task.dt)
        ex = execute(scene, played, dt=task.dt, allowed=(), grasp=False, frames_every=frames_every,
                     frame_dir=frame_dir)
        say(f"executed {q.shape[0]} steps, {len(ex.collisions)} contacts")
        selfc, touching = self_collisions(scene, ex.measured)
        clearance = _table_clearance(scene, ex.measured)
    finally:
        scene.close()
    ends = torch.cat([b, torch.tensor([x.shape[0] - 1])])
    tgt = [(int(e), t) for e, t in zip(ends.tolist(), targets) if t is not None]
    terr = max(float((x[e, :3] - t[:3]).norm()) for e, t in tgt) if tgt else float("nan")
    # the measured configuration when the played trajectory passes each conditioned phase end
    at = torch.tensor([min(ex.measured.shape[0] - 1, round(e * (ex.measured.shape[0] - 1) / (q.shape[0] - 1)))
                       for e, _ in tgt], dtype=torch.long)
    pos_meas = robot.fk(ex.measured[at])[0] if tgt else None
    eerr = max(float((pos_meas[k] - t[:3]).norm()) for k, (_, t) in enumerate(tgt)) if tgt else float("nan")
    wj, wm, wx = _steps(x, b, [0, 1, 2])
    qj, qm, qx = (float(v) for v in _joint_steps(q, b))
    lo, hi = robot.lower, robot.upper
    inside = bool(((q >= lo) & (q <= hi)).all() and ((ex.measured >= lo - 1e-3) & (ex.measured <= hi + 1e-3)).all())
    figures = {"wrist_junction_cm": 100 * wj, "wrist_median_step_cm": 100 * wm, "wrist_max_step_cm": 100 * wx,
               "joint_junction_step": qj, "joint_median_step": qm, "joint_max_step": qx,
               "target_error_cm": 100 * terr, "ik_position_error_mm": 1000 * float(perr.max()),
               "ik_rotation_error_deg": math.degrees(float(rerr.max())), "executed_target_error_cm": 100 * eerr,
               "within_joint_limits": inside, "table_contacts": len(ex.collisions), "self_contacts": len(selfc),
               "table_clearance_cm": 100 * clearance, "max_tracking_error": ex.max_tracking_error,
               "excluded_touching_pairs": len(touching), "steps": int(q.shape[0]),
               "time_scale": factor, "played_steps": int(played.shape[0]),
               "sequence_log_prob": table.log_prob(sequence)}
    lib = {k: res.figures[k] for k in ("n_primitives", "boundary_f1", "ari", "sequences_equal_truth") if k in res.figures}
    lib["names"] = tuple(res.library.names)
    return ChairReplay(tuple(sequence), pairs, new_assembly(task, n_legs)[1], x, b, q, ex.measured, targets,
                       figures, lib, list(ex.frames))


def time_scaled(q: torch.Tensor, dt: float, speed_limit: float = SPEED_LIMIT) -> tuple[torch.Tensor, float]:
    """``(q', factor)``: ``q (T, n)`` resampled (linear interpolation) ``factor >= 1`` times slower
    so that no arm joint moves faster than ``speed_limit`` rad/s at sampling interval ``dt``."""
    if q.shape[0] < 2:
        raise DataError("a trajectory needs at least two samples")
    v = float((q[1:, :7] - q[:-1, :7]).abs().max()) / dt
    factor = max(1.0, v / speed_limit)
    if factor == 1.0:
        return q, 1.0
    n = int(math.ceil((q.shape[0] - 1) * factor)) + 1
    t = torch.linspace(0, q.shape[0] - 1, n, dtype=DTYPE)
    i = t.floor().long().clamp(max=q.shape[0] - 2)
    w = (t - i).unsqueeze(-1)
    return q[i] * (1 - w) + q[i + 1] * w, factor


def _joint_steps(q: torch.Tensor, b: torch.Tensor):
    d = (q[1:, :7] - q[:-1, :7]).abs().amax(-1)
    return torch.cat([d[b - 1], d[b]]).max(), d.median(), d.max()
