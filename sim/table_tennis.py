"""Simulated robot table tennis (thesis §3.4.3): forehand and backhand swings of a 7-DoF arm.

16 demonstrations of the KUKA iiwa's 7 joints sampled at 100 Hz.  Each demonstration alternates
waiting periods of random length (the racket almost still: the joints drift by at most
:data:`WAIT_DRIFT` rad) with forehand and backhand swings, alternating as in a drill where the
ball comes to the forehand and the backhand side in turn.  A swing goes from the
posture the arm waits in back over a backswing point, through the hitting point, and returns to
the ready posture of its side: after a forehand the arm waits on the forehand side, after a
backhand on the backhand side (:data:`WAIT_SIDE` apart), so the demonstrations hold the four
primitives the thesis found — a forehand swing, a backhand swing and two waiting primitives
(labels ``forehand``, ``backhand``, ``wait-forehand``, ``wait-backhand``; the first stroke of a
demonstration is random, the first wait on the other side).  Shape, amplitude and duration vary
from swing to swing.

Why alternating: the model is not translation invariant, so a swing that starts on the
forehand side and the same swing started on the backhand side are two different movements.
With strokes in random order (the previous generator) every swing came from both sides, and
G-means rightly found two clusters per swing (seed 0: the 122 true segments of the exact
over-segmentation fall into 6 clusters, each swing split 14/13 and 14/12 by the side it started
from; the dip test of unimodality agrees).  Alternating strokes make the four primitives the
only ones in the data.

Registered as the segmentation task ``table-tennis`` (:func:`make_task`) with the low-velocity
candidate heuristic of the thesis (a transition wherever all joints move slower than a threshold).
:func:`plot_cartesian` draws primitives in Cartesian space by forward kinematics (Figure 3.18).
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

from pgm.errors import ConfigError, DataError

from . import robots as _robots
from .demos import blend, min_jerk
from .tasks import SegmentationTask

DTYPE = torch.float64
DT = 0.01  # 100 Hz
N_DEMOS = 16
WAIT_DRIFT = 0.02  # rad: largest joint drift during a waiting period
NOISE_STD = 2e-4  # rad
READY = (0.0, 0.55, 0.0, -1.25, 0.0, 0.75, 0.0)
# joint offsets of the forehand side's waiting posture from READY (the backhand side: minus)
WAIT_SIDE = (0.3, 0.0, 0.2, 0.0, -0.15, 0.0, 0.2)
# joint offsets from the ready posture of the backswing and of the follow-through, per stroke
STROKES = {
    "forehand": ((0.75, -0.15, 0.35, 0.30, -0.30, 0.25, 0.5), (-0.85, 0.25, -0.30, -0.25, 0.35, -0.20, -0.6)),
    "backhand": ((-0.75, -0.10, -0.40, 0.35, 0.30, 0.30, -0.5), (0.80, 0.20, 0.35, -0.20, -0.40, -0.25, 0.6)),
}
# defaults of the low-velocity heuristic (pgm.segments.low_velocity): rad/s, s
HEURISTIC_PARAMS = {"threshold": 0.5, "dt": DT, "smooth": 0.02, "min_duration": 0.05}
# samples: every true transition lies within 0.1 s of a low-velocity candidate (a swing leaves
# the ready posture slowly), so found transitions are scored with this tolerance
CANDIDATE_PRECISION = 10
OTHER = {"forehand": "backhand", "backhand": "forehand"}

__all__ = ["make_task", "plot_cartesian", "HEURISTIC_PARAMS"]


def _swing(g: torch.Generator, start: torch.Tensor, kind: str, ready: torch.Tensor) -> torch.Tensor:
    back, through = (torch.tensor(v, dtype=DTYPE) for v in STROKES[kind])
    scale = 0.8 + 0.4 * torch.rand((), generator=g, dtype=DTYPE)
    jitter = lambda: 0.06 * (2 * torch.rand(7, generator=g, dtype=DTYPE) - 1)  # noqa: E731
    end = ready + 0.05 * (2 * torch.rand(7, generator=g, dtype=DTYPE) - 1)
    waypoints = torch.stack([start, ready + scale * back + jitter(), ready + scale * through + jitter(), end])
    duration = 1.0 + 0.5 * float(torch.rand((), generator=g, dtype=DTYPE))
    return blend(waypoints, int(round(duration / DT)) + 1, overlap=0.15)


def _wait(g: torch.Generator, start: torch.Tensor) -> torch.Tensor:
    duration = 0.5 + 2.0 * float(torch.rand((), generator=g, dtype=DTYPE))
    n = int(round(duration / DT)) + 1
    drift = WAIT_DRIFT * (2 * torch.rand(7, generator=g, dtype=DTYPE) - 1)
    s = min_jerk(torch.linspace(0, 1, n, dtype=DTYPE)).unsqueeze(-1)
    return start + s * drift


def make_task(seed: int = 0, n_demos: int = N_DEMOS, noise: float = NOISE_STD) -> SegmentationTask:
    """The table-tennis segmentation task: ``n_demos`` demonstrations ``(T_i, 7)`` at 100 Hz.

    Each demonstration is ``wait (swing wait)+`` with 2–4 swings, forehand and backhand in
    turn from a random first stroke (forehand with probability 20/46, the thesis' ratio).  ``true_labels`` use ``forehand``, ``backhand`` and
    the waits ``wait-forehand`` / ``wait-backhand`` (the side the arm waits on);
    ``heuristic="low_velocity"`` with :data:`HEURISTIC_PARAMS`.
    """
    if n_demos < 1:
        raise ConfigError(f"n_demos must be positive, got {n_demos}")
    from .demos import assemble

    g = torch.Generator().manual_seed(int(seed))
    side = torch.tensor(WAIT_SIDE, dtype=DTYPE)
    ready = {"forehand": torch.tensor(READY, dtype=DTYPE) + side, "backhand": torch.tensor(READY, dtype=DTYPE) - side}
    robot = _robots.kuka()
    demos, bounds, labels = [], [], []
    for _ in range(n_demos):
        n_swings = int(torch.randint(2, 5, (), generator=g))
        kind = "forehand" if float(torch.rand((), generator=g)) < 20 / 46 else "backhand"
        q = ready[OTHER[kind]] + 0.05 * (2 * torch.rand(7, generator=g, dtype=DTYPE) - 1)
        pieces = [_wait(g, q)]
        lab = [f"wait-{OTHER[kind]}"]
        for _ in range(n_swings):
            pieces.append(_swing(g, pieces[-1][-1], kind, ready[kind]))
            pieces.append(_wait(g, pieces[-1][-1]))
            lab += [kind, f"wait-{kind}"]
            kind = OTHER[kind]
        x, b = assemble(pieces)
        x = robot.clamp(x + noise * torch.randn(x.shape, generator=g, dtype=DTYPE))
        demos.append(x)
        bounds.append(b)
        labels.append(lab)
    return SegmentationTask(
        name="table-tennis", demos=demos, heuristic="low_velocity", heuristic_params=dict(HEURISTIC_PARAMS),
        true_boundaries=bounds, true_labels=labels, translation_invariant=False, dt=DT,
        dof_names=robot.joint_names, tolerance=CANDIDATE_PRECISION, meta={"seed": seed, "robot": "kuka", "categories": {"arm": list(range(7))}},
    )


def plot_cartesian(segments_by_label: dict[str, list[torch.Tensor]], path, demos=None, robot=None) -> None:
    """Draw primitives in Cartesian space like Figure 3.18.

    ``segments_by_label`` maps a primitive name to joint trajectories ``(T, 7)`` (segments, or
    the mean of a ProMP); each is mapped through the arm's forward kinematics (default
    :func:`sim.robots.kuka`) to the racket's path, drawn in one 3-D panel per primitive with the
    brightness showing the speed and an arrow showing the direction.  ``demos`` (optional, list of
    ``(T, 7)``) are drawn as grey lines behind.  Writes a PNG to ``path``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    robot = robot or _robots.kuka()
    if not segments_by_label:
        raise DataError("plot_cartesian: no segments to draw")
    names = list(segments_by_label)
    cols = min(4, len(names))
    rows = math.ceil(len(names) / cols)
    fig = plt.figure(figsize=(4 * cols, 3.8 * rows))
    grey = [robot.fk(torch.as_tensor(d, dtype=DTYPE))[0] for d in (demos or [])]
    for i, name in enumerate(names):
        ax = fig.add_subplot(rows, cols, i + 1, projection="3d")
        for path_xyz in grey:
            ax.plot(*path_xyz.T.numpy(), color="0.8", lw=0.5)
        for seg in segments_by_label[name]:
            seg = torch.as_tensor(seg, dtype=DTYPE)
            if seg.ndim != 2 or seg.shape[-1] != robot.n_dof or seg.shape[0] < 2:
                raise DataError(f"plot_cartesian: segment of {name!r} must be (T, {robot.n_dof}), got {tuple(seg.shape)}")
            xyz = robot.fk(seg)[0]
            speed = (xyz[1:] - xyz[:-1]).norm(dim=-1)
            c = (0.15 + 0.75 * speed / speed.max().clamp_min(1e-12)).numpy()
            colours = [(v, 0.25 * v, 1 - 0.8 * v) for v in c]
            pieces = torch.stack([xyz[:-1], xyz[1:]], dim=1).numpy()  # (T-1, 2, 3)
            ax.add_collection3d(Line3DCollection(pieces, colors=colours, linewidths=1.2))
            lo, hi = xyz.min(0).values.numpy(), xyz.max(0).values.numpy()
            ax.auto_scale_xyz([lo[0], hi[0]], [lo[1], hi[1]], [lo[2], hi[2]], had_data=True)
            tail, head = xyz[-2], xyz[-1]
            d = head - tail
            if d.norm() > 1e-9:
                d = 0.05 * d / d.norm()
                ax.quiver(*tail.numpy(), *d.numpy(), color="k", arrow_length_ratio=0.5)
        ax.set_title(f"{name} ({len(segments_by_label[name])})", fontsize=9)
        ax.set_xlabel("x [m]", fontsize=7)
        ax.set_ylabel("y [m]", fontsize=7)
        ax.set_zlabel("z [m]", fontsize=7)
        ax.tick_params(labelsize=6)
    fig.tight_layout()
    from pgm.io import atomic_write_figure

    atomic_write_figure(fig, path, dpi=110)  # no .tmp.png left behind, only regular files replaced
    plt.close(fig)
