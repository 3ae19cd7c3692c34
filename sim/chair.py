"""Chair assembly demonstrations (§3.4.2): 7-D wrist poses of a human inserting chair legs.

Each of the 6 demonstrations has 4 phases — (1) approach and pick up a leg, (2) show the leg's
tip to a camera, (3) approach the seat and insert the leg into a hole, (4) return home — and
every sample is a wrist pose ``(x, y, z, qw, qx, qy, qz)`` in metres and a unit quaternion (the
OptiTrack recording of the thesis, sampled here at 50 Hz).

Human variation, drawn per demonstration:

* every sub-movement is a minimum-jerk movement of position and orientation together; its
  duration varies independently (±25 %), every phase is hurried or careful (×0.7–1.45) and the
  person has a tempo (±15 %), so the phases do not keep their share of the demonstration's time
  and one time-normalised movement cannot follow them all;
* phases are made of overlapping sub-movements — pick: reach above the leg, then a slow, careful
  descent onto it (how long the hand takes to settle on the leg varies 0.4–1.1 s); show: carry
  the leg from the table to the camera, turning its tip to the camera over the last 30–60 % of
  the carry; insert: reach above the hole, then push the leg in with a screwing twist
  (0.5–1.2 s); return: go home.  How much consecutive sub-movements overlap varies, so the speed
  profile has a varying number of extrema;
* which leg and which hole are used is a random permutation per seed; the camera and home pose
  stay put up to human variation (1.5–2 cm);
* between two phases the hand either stops briefly (up to 0.1 s) or already starts the next
  movement (coarticulation, up to 0.06 s early).

The true phase boundary is where the noise-free wrist speed is lowest between the last
sub-movement of one phase and the first of the next (the middle of the stop, if any) — the
kinematic definition a person annotating the recording would use.  The velocity-extrema
heuristic (speed extrema of the smoothed positions) gives about 10 candidates per demonstration
(9–12; the thesis had 9) with the phase boundaries among them within 2–3 samples.  Still rests
longer than about 0.1 s are avoided at phase boundaries on purpose: sensor noise puts the speed
minimum anywhere inside a still rest, so no speed-extremum heuristic could find the boundary;
the time a person spends at a target is a slow, careful final approach instead.  Positions are absolute (``translation_invariant=False``).
"""

from __future__ import annotations

import math

import torch

from .tasks import SegmentationTask

PHASES = ("pick", "show", "insert", "return")

# speed extrema of the wrist position (Gaussian smoothing 60 ms, extrema at least 0.2 s apart,
# speed maxima below 3 cm/s ignored)
_HEURISTIC = {"dt": 0.02, "smooth": 0.06, "min_gap": 0.2, "min_speed": 0.03, "dims": [0, 1, 2]}

_HOME = (0.35, 0.0, 0.45)
_CAMERA = (0.30, 0.45, 0.55)
_LEGS = ((0.65, -0.35, 0.05), (0.72, -0.28, 0.05), (0.58, -0.25, 0.05), (0.66, -0.18, 0.05))
_SEAT = (0.75, 0.18, 0.22)
_HOLES = ((0.07, 0.07), (-0.07, 0.07), (0.07, -0.07), (-0.07, -0.07))
DTYPE = torch.float64
_PACE = (0.7, 1.45)  # per-phase duration factor: a hurried or a careful phase
_NOISE = (0.0003, 0.0005)  # sensor noise: position (m), quaternion component


def _quat_from_rpy(r: float, p: float, y: float) -> torch.Tensor:
    """Unit quaternion (w, x, y, z) of roll-pitch-yaw angles (radians)."""
    cr, sr, cp, sp, cy, sy = (math.cos(r / 2), math.sin(r / 2), math.cos(p / 2), math.sin(p / 2),
                              math.cos(y / 2), math.sin(y / 2))
    return torch.tensor([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                         cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], dtype=DTYPE)


def _qmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of quaternions (..., 4)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def _qconj(q: torch.Tensor) -> torch.Tensor:
    return q * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=DTYPE)


def _qlog(q: torch.Tensor) -> torch.Tensor:
    """Rotation vector (3,) of a unit quaternion, taking the shorter way round."""
    if float(q[0]) < 0:
        q = -q
    v = q[1:]
    n = float(v.norm())
    if n < 1e-12:
        return torch.zeros(3, dtype=DTYPE)
    return 2.0 * math.atan2(n, float(q[0])) * v / n


def _qexp(r: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (N, 4) of rotation vectors (N, 3)."""
    angle = r.norm(dim=-1, keepdim=True)
    axis = r / angle.clamp_min(1e-300)
    return torch.cat([torch.cos(angle / 2), torch.sin(angle / 2) * axis], -1)


def _minjerk(tau: torch.Tensor) -> torch.Tensor:
    tau = tau.clamp(0, 1)
    return 10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5


def _minjerk_speed(tau: torch.Tensor) -> torch.Tensor:
    """d/dτ of the minimum-jerk profile (zero outside [0, 1])."""
    inside = (tau > 0) & (tau < 1)
    return torch.where(inside, 30 * tau ** 2 * (1 - tau) ** 2, torch.zeros_like(tau))


def _render(moves, pos0, quat0, n: int, dt: float):
    """Superpose minimum-jerk sub-movements ``(start s, duration s, target pos, target quat)``.

    Position: each sub-movement adds its displacement (target minus the previous target) with a
    minimum-jerk profile.  Orientation: each adds its relative rotation, as a rotation vector
    scaled by the same profile, composed in order.  Returns positions (n, 3), quaternions (n, 4)
    and the noise-free speed (n,) at the sample times ``0, dt, ..., (n-1) dt``.
    """
    tt = torch.arange(n, dtype=DTYPE) * dt
    P = pos0.expand(n, 3).clone()
    V = torch.zeros(n, 3, dtype=DTYPE)
    Q = quat0.expand(n, 4).clone()
    prev_p, prev_q = pos0, quat0
    for t0, dur, p, q in moves:
        tau = (tt - t0) / dur
        P = P + _minjerk(tau)[:, None] * (p - prev_p)
        V = V + (_minjerk_speed(tau) / dur)[:, None] * (p - prev_p)
        rel = _qlog(_qmul(_qconj(prev_q), q))
        Q = _qmul(Q, _qexp(_minjerk(tau)[:, None] * rel))
        prev_p, prev_q = p, q
    return P, Q, V.norm(dim=-1)


def make_task(seed: int = 0, n_demos: int = 6, *, dt: float = 0.02, candidates: bool = True
              ) -> SegmentationTask:
    """``n_demos`` (default 6) chair-assembly demonstrations with their phase boundaries.

    Args:
        seed: seeds every random choice (legs, holes, timing, poses, sensor noise).
        n_demos: number of demonstrations.
        dt: sampling interval in seconds (50 Hz).
        candidates: also run the velocity-extrema heuristic (``_HEURISTIC``) on each.

    Returns:
        A :class:`~sim.tasks.SegmentationTask` of ``(T_i, 7)`` float64 wrist poses (metres, unit
        quaternions with sign continuity), true boundaries (3 per demonstration) and labels.
    """
    g = torch.Generator().manual_seed(int(seed))

    def nrm(scale, shape=()):
        return scale * torch.randn(shape, generator=g, dtype=DTYPE)

    def u(lo, hi):
        return lo + (hi - lo) * float(torch.rand((), generator=g, dtype=DTYPE))

    legs = torch.randperm(len(_LEGS), generator=g).tolist()
    holes = torch.randperm(len(_HOLES), generator=g).tolist()
    up = torch.tensor([0.0, 0.0, 1.0], dtype=DTYPE)
    demos, bounds, labels = [], [], []
    for d in range(n_demos):
        tempo = u(0.85, 1.15)
        pace = [u(*_PACE) for _ in PHASES]  # how hurried or careful each phase is

        def dur(lo, hi, k):
            return tempo * pace[k] * u(lo, hi)

        home = torch.tensor(_HOME, dtype=DTYPE) + nrm(0.015, (3,))
        leg = torch.tensor(_LEGS[legs[d % len(legs)]], dtype=DTYPE) + nrm(0.01, (3,))
        cam = torch.tensor(_CAMERA, dtype=DTYPE) + nrm(0.02, (3,))
        hole = torch.tensor(_SEAT, dtype=DTYPE) + torch.tensor(
            (*_HOLES[holes[d % len(holes)]], 0.0), dtype=DTYPE) + nrm(0.005, (3,))
        q_home = _quat_from_rpy(math.pi, 0.0, u(-0.1, 0.1))
        q_leg = _quat_from_rpy(math.pi, 0.1, u(-0.6, 0.6))
        q_cam = _quat_from_rpy(math.pi / 2 + u(-0.15, 0.15), 0.3, 1.2 + u(-0.2, 0.2))
        q_turn = _qmul(q_cam, _qexp((u(0.3, 0.6) * torch.tensor([[0.0, 0.0, 1.0]], dtype=DTYPE)))[0])
        q_above = _quat_from_rpy(math.pi, -0.05, u(-0.3, 0.3))
        q_in = _qmul(q_above, _qexp((u(0.5, 1.2) * torch.tensor([[0.0, 0.0, 1.0]], dtype=DTYPE)))[0])
        # phases as sub-movements (duration, target pos, target quat, overlap with the next one:
        # the next starts ``overlap`` of this duration before this one ends)
        plan = [
            [(dur(1.1, 1.7, 0), leg + up * u(0.08, 0.14), q_leg, u(0.15, 0.4)),
             (dur(0.4, 1.1, 0), leg, q_leg, None)],
            [(dur(1.2, 1.9, 1), cam, q_cam, None)],
            [(dur(1.1, 1.7, 2), hole + up * u(0.10, 0.14), q_above, u(0.1, 0.35)),
             (dur(0.5, 1.2, 2), hole - up * u(0.02, 0.04), q_in, None)],
            [(dur(1.2, 1.8, 3), home, q_home, None)],
        ]
        moves, phase_span, t = [], [], u(0.04, 0.1)
        for k, phase in enumerate(plan):
            first = len(moves)
            for du, p, q, ov in phase:
                moves.append((t, du, p, q))
                if ov is not None:
                    t += du * (1.0 - ov)
            t_end = t + phase[-1][0]
            phase_span.append((first, len(moves) - 1))
            if k == 1:
                # showing: the wrist turns the leg's tip to the camera near the end of the carry
                c0, cd = moves[-1][0], moves[-1][1]
                t0 = c0 + cd * u(0.4, 0.7)
                moves.append((t0, t_end - t0, cam, q_turn))
            # between phases: a short stop or an early start of the next (coarticulation)
            t = t_end + u(-0.06, 0.10)
        t_total = t_end + u(0.04, 0.1)
        n = int(round(t_total / dt)) + 1
        P, Q, speed = _render(moves, home, q_home, n, dt)
        # true boundaries: lowest noise-free speed between the last sub-movement of a phase
        # reaching its peak speed and the next phase's first one reaching its peak
        ends = []
        for k in range(3):
            a = moves[phase_span[k][1]]
            b = moves[phase_span[k + 1][0]]
            lo = int(math.ceil((a[0] + 0.5 * a[1]) / dt))
            hi = int(math.floor((b[0] + 0.5 * b[1]) / dt))
            win = speed[lo:hi + 1]
            zero = torch.nonzero(win <= win.min() + 1e-9).flatten()
            ends.append(lo + int(zero[(zero.numel() - 1) // 2]))
        # sign continuity of the quaternions, sensor noise, renormalisation
        sign = torch.sign((Q[1:] * Q[:-1]).sum(-1))
        sign = torch.cat([torch.ones(1, dtype=DTYPE), torch.cumprod(sign, 0)])
        Q = Q * sign[:, None]
        P = P + nrm(_NOISE[0], P.shape)
        Q = Q + nrm(_NOISE[1], Q.shape)
        Q = Q / Q.norm(dim=-1, keepdim=True)
        demos.append(torch.cat([P, Q], dim=1))
        bounds.append(torch.tensor(ends, dtype=torch.long))
        labels.append(list(PHASES))
    params = dict(_HEURISTIC)
    task = SegmentationTask(
        name="chair", demos=demos, heuristic="velocity-extrema", heuristic_params=params,
        true_boundaries=bounds, true_labels=labels, translation_invariant=False, dt=dt, init="rests",
        dof_names=("x [m]", "y [m]", "z [m]", "qw", "qx", "qy", "qz"), meta={"legs": legs, "holes": holes},
    )
    return task.with_candidates() if candidates else task
