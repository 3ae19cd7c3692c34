"""Chair assembly demonstrations (§3.4.2): 7-D wrist poses of a human inserting chair legs.

Each of the 6 demonstrations has 4 phases — (1) approach and pick up a leg, (2) show the leg's
tip to a camera, (3) approach the seat and insert the leg into a hole, (4) return home — and
every sample is a wrist pose ``(x, y, z, qw, qx, qy, qz)`` in metres and a unit quaternion (the
OptiTrack recording of the thesis, sampled here at 50 Hz).  Phases 1 and 3 consist of two
overlapping minimum-jerk sub-movements (approach above the target, then descend), phases 2 and
4 of one, so the wrist speed has several extrema per phase: the velocity-extrema heuristic
gives about 9–11 candidate transitions per demonstration, the phase ends among them.  Which leg
and which hole are used changes between demonstrations; the camera and home pose stay put up to
human variation.  Positions are absolute (``translation_invariant=False``).
"""

from __future__ import annotations

import math

import torch

from .tasks import SegmentationTask

PHASES = ("pick", "show", "insert", "return")

# velocity extrema of the wrist position (smoothed over 60 ms, at least 0.2 s apart)
_HEURISTIC = {"dt": 0.02, "smooth": 0.06, "min_gap": 0.2, "dims": [0, 1, 2]}

_HOME = (0.35, 0.0, 0.45)
_CAMERA = (0.30, 0.45, 0.55)
_LEGS = ((0.65, -0.35, 0.05), (0.72, -0.28, 0.05), (0.58, -0.25, 0.05), (0.66, -0.18, 0.05))
_SEAT = (0.75, 0.18, 0.22)
_HOLES = ((0.07, 0.07), (-0.07, 0.07), (0.07, -0.07), (-0.07, -0.07))


def _quat_from_rpy(r: float, p: float, y: float) -> torch.Tensor:
    cr, sr, cp, sp, cy, sy = (math.cos(r / 2), math.sin(r / 2), math.cos(p / 2), math.sin(p / 2),
                              math.cos(y / 2), math.sin(y / 2))
    return torch.tensor([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                         cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], dtype=torch.float64)


def _slerp(q0: torch.Tensor, q1: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Spherical interpolation between unit quaternions for s (N,) in [0, 1] -> (N, 4)."""
    dot = float(q0 @ q1)
    if dot < 0:
        q1, dot = -q1, -dot
    theta = math.acos(min(dot, 1.0))
    if theta < 1e-8:
        return q0.expand(s.shape[0], 4).clone()
    s = s[:, None]
    return (torch.sin((1 - s) * theta) * q0 + torch.sin(s * theta) * q1) / math.sin(theta)


def _minjerk(tau: torch.Tensor) -> torch.Tensor:
    tau = tau.clamp(0, 1)
    return 10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5


def make_task(seed: int = 0, n_demos: int = 6, *, dt: float = 0.02, candidates: bool = True
              ) -> SegmentationTask:
    """Six (``n_demos``) chair-assembly demonstrations with their phase boundaries."""
    g = torch.Generator().manual_seed(int(seed))

    def nrm(scale, shape=()):
        return scale * torch.randn(shape, generator=g, dtype=torch.float64)

    def u(lo, hi):
        return lo + (hi - lo) * float(torch.rand((), generator=g, dtype=torch.float64))

    demos, bounds, labels = [], [], []
    for d in range(n_demos):
        home = torch.tensor(_HOME, dtype=torch.float64) + nrm(0.015, (3,))
        leg = torch.tensor(_LEGS[d % len(_LEGS)], dtype=torch.float64) + nrm(0.01, (3,))
        cam = torch.tensor(_CAMERA, dtype=torch.float64) + nrm(0.02, (3,))
        hole = torch.tensor(_SEAT, dtype=torch.float64) + torch.tensor(
            (*_HOLES[(d + 1) % len(_HOLES)], 0.0), dtype=torch.float64) + nrm(0.005, (3,))
        above = torch.tensor([0.0, 0.0, 0.12], dtype=torch.float64)
        q_home = _quat_from_rpy(math.pi, 0.0, 0.0 + u(-0.1, 0.1))
        q_leg = _quat_from_rpy(math.pi, 0.1, u(-0.6, 0.6))
        q_cam = _quat_from_rpy(math.pi / 2 + u(-0.15, 0.15), 0.3, 1.2 + u(-0.2, 0.2))
        q_hole = _quat_from_rpy(math.pi, -0.05, u(-0.3, 0.3))
        # phases as (target pose, durations of sub-movements); sub-movements overlap by 30 %
        plan = [
            [(leg + above, q_leg, u(1.2, 1.8)), (leg, q_leg, u(0.6, 0.9))],
            [(cam, q_cam, u(1.3, 1.9))],
            [(hole + above, q_hole, u(1.2, 1.7)), (hole, q_hole, u(0.6, 0.9))],
            [(home, q_home, u(1.3, 1.9))],
        ]
        pos, quat = home, q_home
        segs_p, segs_q, ends = [], [], []
        t_total = 0
        for phase in plan:
            # a phase: sub-movements with 30 % overlap, then a short rest at the phase end
            starts, t = [], 0.0
            for _, _, dur in phase:
                starts.append(t)
                t += 0.7 * dur
            length = starts[-1] + phase[-1][2] + u(0.05, 0.15)
            n = int(round(length / dt))
            tt = torch.arange(1, n + 1, dtype=torch.float64) * dt
            p = pos.expand(n, 3).clone()
            disp_from = pos
            for (target, _, dur), t0 in zip(phase, starts):
                s = _minjerk((tt - t0) / dur)
                p = p + s[:, None] * (target - disp_from)
                disp_from = target
            # the wrist turns once per phase, over the whole phase
            q = _slerp(quat, phase[-1][1], _minjerk(tt / (starts[-1] + phase[-1][2])))
            segs_p.append(p)
            segs_q.append(q)
            pos, quat = phase[-1][0], phase[-1][1]
            # the phase ends in the middle of its closing rest (sample 0 is the start pose)
            motion_end = int(round((starts[-1] + phase[-1][2]) / dt))
            ends.append(t_total + 1 + (motion_end + n) // 2)
            t_total += n
        P = torch.cat([home[None], *segs_p])
        Q = torch.cat([q_home[None], *segs_q])
        # sign continuity of the quaternions, sensor noise, renormalisation
        sign = torch.sign((Q[1:] * Q[:-1]).sum(-1))
        sign = torch.cat([torch.ones(1, dtype=torch.float64), torch.cumprod(sign, 0)])
        Q = Q * sign[:, None]
        P = P + nrm(0.0003, P.shape)
        Q = Q + nrm(0.0005, Q.shape)
        Q = Q / Q.norm(dim=-1, keepdim=True)
        demos.append(torch.cat([P, Q], dim=1))
        bounds.append(torch.tensor(ends[:-1], dtype=torch.long))
        labels.append(list(PHASES))
    params = dict(_HEURISTIC)
    cands = None
    if candidates:
        from pgm.segments import find_candidates

        cands = [find_candidates(x, "velocity-extrema", **params) for x in demos]
    return SegmentationTask(
        name="chair", demos=demos, candidates=cands, heuristic="velocity-extrema", heuristic_params=params,
        true_boundaries=bounds, true_labels=labels, translation_invariant=False, dt=dt,
        dof_names=("x [m]", "y [m]", "z [m]", "qw", "qx", "qy", "qz"), meta={},
    )
