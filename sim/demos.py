"""Simulated demonstrations with ground truth: tic-tac-toe turns and toolbox handovers (Panda).

Each demonstration is a joint-space trajectory ``(T, 9)`` (7 arm joints + 2 finger joints)
sampled every ``dt`` seconds, built from primitives:

* an *arm* primitive is a smooth motion through key configurations found by inverse kinematics
  (gripper pointing down): lift/approach points above the grasp, the grasp itself, the home pose;
  the legs between key configurations are minimum-jerk profiles that overlap in time, so the
  motion passes close to the approach points without stopping there (:func:`blend`);
* a *hand* primitive opens or closes the fingers while the arm holds still.

Consecutive primitives meet (the last sample of one is the first of the next), so the
trajectories are continuous.  Variation: target positions jitter, the placed field is drawn, every
primitive's duration is scaled at random, and Gaussian sensor noise is added.  The ground truth
(true boundaries, the primitive names) is returned in a :class:`sim.tasks.SegmentationTask`.

Tic-tac-toe (thesis §4.7.1, GR 4.6): the 4 unique turns ``pick_far close place_right open home``
(5 observations), ``pick_near close place_right open home`` (3), ``pick_far close place_left open
home`` (4) and ``pick_near close place_left open home`` (3).  Toolbox (§4.7.2, GR 4.8): the three
orders of handing over 4 boards and 4 screws, each handover ``take_X close_X give_X open_X home``.
"""

from __future__ import annotations

import torch

from pgm.errors import ConfigError

from . import robots as _robots
from . import scenes as _scenes
from .tasks import SegmentationTask

DTYPE = torch.float64
DT = 0.02  # 50 Hz

#: the tic-tac-toe turns of GR 4.6 and how often each was observed
TICTACTOE_TURNS = (
    (("pick_far", "close", "place_right", "open", "home"), 5),
    (("pick_near", "close", "place_right", "open", "home"), 3),
    (("pick_far", "close", "place_left", "open", "home"), 4),
    (("pick_near", "close", "place_left", "open", "home"), 3),
)
#: GR 4.7, the thesis' grammar of those turns (§4.7.1), in the text format of ``pgm.grammar``
TICTACTOE_GRAMMAR = """\
START -> MOVE (1.00)
MOVE -> pick_near TO (0.40) | pick_far TO (0.60)
TO -> LEFT home (0.47) | RIGHT home (0.53)
LEFT -> close place_left open (1.00)
RIGHT -> close place_right open (1.00)
"""
#: the three toolbox orders of §4.7.2 (S = screw, B = board)
TOOLBOX_ORDERS = ("SBSBSBSB", "BSBSBSBS", "BBSBSBSS")

CATEGORIES = {"arm": list(range(7)), "hand": [7, 8]}
PRIMITIVE_CATEGORY = {
    "pick_near": "arm", "pick_far": "arm", "place_left": "arm", "place_right": "arm", "home": "arm",
    "close": "hand", "open": "hand",
    "take_board": "arm", "take_screw": "arm", "give_board": "arm", "give_screw": "arm",
    "close_board": "hand", "close_screw": "hand", "open_board": "hand", "open_screw": "hand",
}
# nominal durations in seconds
DURATION = {"pick": 1.4, "place": 1.8, "home": 1.4, "hand": 0.6, "take": 1.4, "give": 1.6}
FINGER_OPEN = 0.04
FINGER_CLOSED = {"stone": _scenes.STONE_RADIUS - 0.002, "board": 0.008, "screw": 0.004}
#: the toolbox's board and screw grasps (GR 4.8's close_board / close_screw) differ only in how far
#: the parallel fingers close (3.2 vs 3.6 cm of travel), so they are nearly one motion and ProbS may
#: learn one close and one open for both parts.  A wider board grasp (2 cm per finger) is slower
#: than the toolbox rest threshold (0.06 m/s at its peak, :data:`TOOLBOX_HEURISTIC`): 12 of seed
#: 1's 39 first-demonstration boundaries lost their candidate, so the grasps stay as they are
NOISE_STD = 5e-4  # rad / m of additive sensor noise
#: the sensor noise of the ``"sides"`` layout (the pipeline's; an encoder resolution well within
#: a Panda's): at a transition between a short hand motion and an arm motion the smoothed speed
#: of the motion itself is about 0.01 rad/s within ±3 samples of the boundary, so with
#: :data:`NOISE_STD` the noise's smoothed speed (max over the 9 DoFs) pushes some transitions over
#: the 0.015 rad/s rest threshold of :data:`REST_HEURISTIC` and they get no candidate (a seed-4
#: turn lost its close → place boundary so); half that noise leaves every transition of the five
#: seeds a rest candidate within ±3 samples (docs/pipeline-results.md)
SIDES_NOISE_STD = 2.5e-4
TASKS = ("tictactoe", "toolbox")
#: columns a place primitive puts stones on: the thesis' GR 4.6 turns use the outer columns only;
#: ``"board"`` lets ``place_left`` cover columns 0-1 and ``place_right`` 1-2, so that the learned
#: place primitives reach every field (the middle column lies outside both otherwise), and picks
#: the supplies' real stones in turn (the thesis layout jitters around each supply's centre);
#: ``"sides"`` (the pipeline's layout) has the columns of ``"board"``, stones within
#: ±:data:`STONE_JITTER` of the supply's centre, and each place primitive carries the stone over a
#: via point beside the board on its own side (:data:`SIDE_VIA`).  Why: segments are compared up
#: to translation, and a place starts where its pick ended, so the place primitives inherit the
#: near/far difference of the picks as within-primitive spread (on the shoulder and elbow joints)
#: while left and right differ only by about 0.2 rad of base and wrist yaw; G-means then merges
#: them (docs/pipeline-results.md prints the statistics).  The via points make left and right
#: differ by more than that spread, and tight picks keep near and far separable with 15 turns
COLUMNS = {"thesis": {"place_left": (0,), "place_right": (2,)},
           "board": {"place_left": (0, 1), "place_right": (1, 2)},
           "sides": {"place_left": (0, 1), "place_right": (1, 2)}}
#: ``"sides"``: the via point of each place primitive, ``(x, y, z)`` in metres (beside the board,
#: above the supplies' height)
SIDE_VIA = {"place_left": (0.55, 0.25, 0.35), "place_right": (0.55, -0.25, 0.35)}
#: half-width (m) of the square around a supply's centre where a demonstrated stone lies
STONE_JITTER = 0.02
#: the toolbox parts lie where the tic-tac-toe supplies lay before the supplies moved closer
#: together (so the toolbox demonstrations did not change): screws near, boards far
TOOLBOX_SITES = {"near": (0.30, 0.32), "far": (0.62, 0.36)}
#: candidates: every primitive starts and ends at rest, so a transition is the middle of a run of
#: samples where every DoF (smoothed over 40 ms) moves slower than 0.015 rad/s (or m/s)
REST_HEURISTIC = ("low-velocity", {"threshold": 0.015, "smooth": 0.04, "mode": "center"})
#: the toolbox's candidates: at 25 Hz a minimum-jerk motion leaves and reaches rest within a
#: sample or two, and the 40 ms smoothing blends those faster samples into a transition's slowest
#: one, so some transitions (mostly ``give → open``, noise-free too) have no sample slower than
#: the tic-tac-toe threshold (0.015 rad/s); the toolbox rests are runs slower than 0.06 rad/s
#: (the transitions between primitives and the pause at home, :data:`TOOLBOX_HOLD`)
TOOLBOX_HEURISTIC = ("low-velocity", {"threshold": 0.06, "smooth": 0.04, "mode": "center"})
#: the toolbox demonstrator pauses at the home pose between handovers: every ``take`` starts
#: (a demonstration's first too, so that all takes look alike) and every ``home`` but a
#: demonstration's last ends with this many seconds at rest.  Without the pause a ``home`` ran
#: straight into the next ``take``; at 25 Hz only a sample or two on either side of that
#: transition moved slower than the rest threshold, the sensor noise hid some of them, and the
#: transition got no candidate (1-4 of the 21 home → take transitions per seed, seeds 0-4).
#: ProbS then covered that ``home`` and the ``take`` after it with one segment and learned the
#: pair as an extra primitive (``home_2``: the K = 9 of seeds 2 and 3), those handovers no
#: longer repeated the turn, and the induction abstracted pieces of the turns.  Without a pause
#: before the first take, the first takes were 3 samples shorter and ProbS learned them apart
#: (``take_screw_2``); with a pause after the last home, the demonstration's final rest put a
#: candidate 3 samples before its end and ProbS gave those samples a primitive of their own
#: (docs/pipeline-results.md)
TOOLBOX_HOLD = 0.12
#: the toolbox demonstrations of the task registry (``pgm sim demos --task toolbox``) are sampled at
#: 25 Hz: half the samples of 50 Hz for ProbS to score, the same rests
TOOLBOX_DT = 0.04
#: the ProbS settings of the demonstration tasks (pgm.inference.pipeline.learn_library): the
#: over-segmentation start and the untempered E-step (the rests are the candidates, so every
#: candidate is a likely transition), 5 basis functions per DoF (a 45-dimensional weight space
#: for about 15 segments per primitive: G-means needs few dimensions per sample), segments
#: compared up to translation (a grasp is a grasp wherever the stone lies; measured in
#: docs/pipeline.md, absolute positions mix the labels of hand and arm segments)
PROBS_SETTINGS = {"init": "over-segmentation", "temperature": 1.0, "transition_prob": 0.5, "n_basis": 5,
                  "max_iter": 30}

#: the toolbox's ProbS settings: those of the demonstration tasks, and a segment may skip at most
#: 3 candidates (the rests are the handover's transitions, so a primitive spans one gap between
#: candidates, or a few where noise added a rest; without the bound ProbS scores all ~800
#: candidate pairs of each 40-primitive demonstration: one iteration took ~10 minutes on the
#: loaded 2-core machine)
TOOLBOX_PROBS = {**PROBS_SETTINGS, "max_skip": 3}

__all__ = ["make_demos", "blend", "min_jerk", "assemble", "TICTACTOE_TURNS", "TOOLBOX_ORDERS", "CATEGORIES"]


def min_jerk(s: torch.Tensor) -> torch.Tensor:
    """Minimum-jerk time scaling ``10 s³ − 15 s⁴ + 6 s⁵`` of ``s`` clamped to [0, 1]."""
    s = s.clamp(0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s**2)


def blend(waypoints: torch.Tensor, n_samples: int, overlap: float = 0.35) -> torch.Tensor:
    """A smooth path ``(n_samples, D)`` from ``waypoints[0]`` to ``waypoints[-1]``.

    Leg ``k`` (``waypoints[k] → waypoints[k+1]``) is a minimum-jerk displacement over a window;
    consecutive windows overlap by the fraction ``overlap``, so the path rounds the intermediate
    waypoints instead of stopping at them.  Starts and ends at rest, exactly at the end points.
    """
    W = waypoints.shape[0]
    if W < 2:
        raise ConfigError("blend needs at least two waypoints")
    legs = W - 1
    # windows [a_k, a_k + L] with a_k = k (1 - overlap) L, the last ending at 1
    L = 1.0 / (1 + (legs - 1) * (1 - overlap))
    t = torch.linspace(0, 1, n_samples, dtype=DTYPE)
    out = waypoints[0].expand(n_samples, -1).clone()
    for k in range(legs):
        a = k * (1 - overlap) * L
        out = out + min_jerk((t - a) / L).unsqueeze(-1) * (waypoints[k + 1] - waypoints[k])
    out[-1] = waypoints[-1]
    return out


def assemble(pieces: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Concatenate primitive trajectories that meet end to start.

    ``pieces[k]`` has ``n_k + 1`` samples whose first equals the last of ``pieces[k-1]``.  Returns
    ``(x (T, D), boundaries (K-1,))``: primitive ``k`` covers the half-open ``[b_k, b_{k+1})``
    (the last includes the final sample), the shared sample starting the next primitive.
    """
    parts = [pieces[0]] + [p[1:] for p in pieces[1:]]
    lengths = torch.tensor([p.shape[0] - 1 for p in pieces])
    boundaries = torch.cumsum(lengths, 0)[:-1]
    return torch.cat(parts, 0), boundaries.long()


class _Generator:
    """Shared machinery: the arm, IK with the gripper pointing down, random variation."""

    def __init__(self, seed: int, dt: float, noise: float):
        self.robot = _robots.panda()
        self.g = torch.Generator().manual_seed(int(seed))
        self.dt = dt
        self.noise = noise
        self.down = _robots.rotation_down()
        self.lift = torch.tensor([0.0, 0.0, _scenes.APPROACH_HEIGHT], dtype=DTYPE)

    def uniform(self, lo, hi, shape=()):
        return lo + (hi - lo) * torch.rand(shape, generator=self.g, dtype=DTYPE)

    def n_samples(self, kind: str) -> int:
        return max(8, int(round(DURATION[kind] * float(self.uniform(0.8, 1.25)) / self.dt)))

    def ik(self, targets: torch.Tensor, q0=None) -> torch.Tensor:
        """Arm configurations for positions ``(M, 3)`` (fingers open), gripper down."""
        return self.robot.ik(targets, self.down, q0=q0).q

    def grasp_and_above(self, targets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        above = self.ik(targets + self.lift)
        return self.ik(targets, q0=above), above

    def arm_motion(self, waypoints: list[torch.Tensor], kind: str, fingers: float) -> torch.Tensor:
        w = torch.stack(waypoints).clone()
        w[:, 7:] = fingers
        return blend(w, self.n_samples(kind) + 1)

    def hand_motion(self, q: torch.Tensor, start: float, end: float) -> torch.Tensor:
        n = self.n_samples("hand") + 1
        x = q.expand(n, -1).clone()
        s = min_jerk(torch.linspace(0, 1, n, dtype=DTYPE)).unsqueeze(-1)
        x[:, 7:] = start + s * (end - start)
        return x

    def hold(self, q: torch.Tensor) -> torch.Tensor:
        """:data:`TOOLBOX_HOLD` seconds at rest at ``q`` (the samples after or before a motion's
        end point ``q``)."""
        return q.expand(max(1, int(round(TOOLBOX_HOLD / self.dt))), -1).clone()

    def finish(self, pieces: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        x, b = assemble(pieces)
        x = x + self.noise * torch.randn(x.shape, generator=self.g, dtype=DTYPE)
        x = self.robot.clamp(x)
        return x, b


def _jitter(g: _Generator, site: torch.Tensor, radius: float = 0.02) -> torch.Tensor:
    d = g.uniform(-radius, radius, (2,))
    return site + torch.cat([d, torch.zeros(1, dtype=DTYPE)])


def _home() -> torch.Tensor:
    home = _robots.panda().rest.clone()
    home[7:] = FINGER_OPEN
    return home


def _tictactoe_turn(g: _Generator, labels, grasp, above, via=None) -> tuple[torch.Tensor, torch.Tensor]:
    """One turn ``pick_* close place_* open home`` from the key configurations of its stone
    (index 0) and its field (index 1); ``via``: the configuration the place passes beside the
    board (layout ``"sides"``)."""
    home = _home()
    closed = FINGER_CLOSED["stone"]
    pieces = [g.arm_motion([home, above[0], grasp[0]], "pick", FINGER_OPEN)]
    pieces.append(g.hand_motion(pieces[-1][-1], FINGER_OPEN, closed))
    carry = [above[0], above[1]] if via is None else [above[0], via, above[1]]
    pieces.append(g.arm_motion([pieces[-1][-1], *carry, grasp[1]], "place", closed))
    pieces.append(g.hand_motion(pieces[-1][-1], closed, FINGER_OPEN))
    pieces.append(g.arm_motion([pieces[-1][-1], above[1], home], "home", FINGER_OPEN))
    return g.finish(pieces)


def _toolbox_demo(g: _Generator, order: str, grasp, above) -> tuple[torch.Tensor, torch.Tensor, list[str]]:
    """One toolbox demonstration: a handover per letter of ``order`` (B board, S screw); key
    configurations ``grasp/above[2k]`` for the part, ``[2k+1]`` for the handover point."""
    home = _home()
    pieces, labels = [], []
    for k, part in enumerate(order):
        name = "board" if part == "B" else "screw"
        closed = FINGER_CLOSED[name]
        start = pieces[-1][-1] if pieces else home
        take = g.arm_motion([start, above[2 * k], grasp[2 * k]], "take", FINGER_OPEN)
        pieces.append(torch.cat([g.hold(start), take]))
        pieces.append(g.hand_motion(pieces[-1][-1], FINGER_OPEN, closed))
        pieces.append(g.arm_motion([pieces[-1][-1], above[2 * k], grasp[2 * k + 1]], "give", closed))
        pieces.append(g.hand_motion(pieces[-1][-1], closed, FINGER_OPEN))
        back = g.arm_motion([pieces[-1][-1], above[2 * k + 1], home], "home", FINGER_OPEN)
        pieces.append(torch.cat([back, g.hold(home)]) if k < len(order) - 1 else back)
        labels += [f"take_{name}", f"close_{name}", f"give_{name}", f"open_{name}", "home"]
    x, b = g.finish(pieces)
    return x, b, labels


def _with_heuristic(task: SegmentationTask, dt: float, heuristic=REST_HEURISTIC, probs=None) -> SegmentationTask:
    import dataclasses

    name, params = heuristic
    return dataclasses.replace(task, heuristic=name, heuristic_params={**params, "dt": dt}, translation_invariant=True,
                               meta={**task.meta, "probs": dict(PROBS_SETTINGS if probs is None else probs)})


def _next_field(g: _Generator, queue: list, cols) -> int:
    """The next field of a place primitive whose fields are the columns ``cols`` of every row: the
    fields are used up in a random order before any repeats (layout ``"sides"``).  Drawing each
    field independently can leave one primitive's 7-8 placements on two far-apart rows, and the
    home primitives that start there then form two clusters that G-means splits."""
    if not queue:
        cells = [3 * r + c for r in range(3) for c in cols]
        queue.extend(cells[i] for i in torch.randperm(len(cells), generator=g.g).tolist())
    return queue.pop(0)


def _tictactoe(seed: int, n: int | None, dt: float, noise: float, columns: str = "thesis") -> SegmentationTask:
    g = _Generator(seed, dt, noise)
    full = [k for k, (_, count) in enumerate(TICTACTOE_TURNS) for _ in range(count)]
    if n is not None and n < 1:
        raise ConfigError(f"n must be positive, got {n}")
    # the 15 observations in random order; other n cycle through that order (so every block of
    # 15 keeps the thesis' 5:3:4:3 proportions)
    order = torch.randperm(len(full), generator=g.g).tolist()
    plan = [full[order[i % len(full)]] for i in range(len(full) if n is None else n)]
    fields = _scenes.field_positions()
    info, targets, queues = [], [], {}
    for k in plan:
        seq = TICTACTOE_TURNS[k][0]
        supply = "near" if seq[0] == "pick_near" else "far"
        if columns != "board":  # around the supply's centre
            stone = _jitter(g, _scenes.site_position(supply), STONE_JITTER)
        else:  # the supply's real stones, in turn (±5 mm), as the scene holds them
            used = sum(1 for t in info if t["supply"] == supply)
            dx, dy = ((used % 2) - 0.5) * 0.05, ((used // 2 % 2) - 0.5) * 0.05
            stone = _jitter(g, _scenes.site_position(supply) + torch.tensor([dx, dy, 0.0], dtype=DTYPE), 0.005)
        cols = COLUMNS[columns][seq[2]]
        if columns == "sides":  # each place primitive's fields in turn (a fresh random order per round)
            field = _next_field(g, queues.setdefault(seq[2], []), cols)
        else:
            column = cols[0] if len(cols) == 1 else cols[int(torch.randint(0, len(cols), (), generator=g.g))]
            field = 3 * int(torch.randint(0, 3, (), generator=g.g)) + column
        targets += [stone, fields[field]]
        info.append({"sequence": k, "supply": supply, "field": field, "stone": stone.tolist()})
    grasp, above = g.grasp_and_above(torch.stack(targets))  # one batched IK for all turns
    vias = None
    if columns == "sides":
        pts = [torch.tensor(SIDE_VIA[TICTACTOE_TURNS[t["sequence"]][0][2]], dtype=DTYPE) for t in info]
        vias = g.ik(torch.stack(pts), q0=above[1::2])
    demos, bounds, labels = [], [], []
    for i, k in enumerate(plan):
        x, b = _tictactoe_turn(g, TICTACTOE_TURNS[k][0], grasp[2 * i: 2 * i + 2], above[2 * i: 2 * i + 2],
                               None if vias is None else vias[i])
        demos.append(x)
        bounds.append(b)
        labels.append(list(TICTACTOE_TURNS[k][0]))
    return _with_heuristic(SegmentationTask(
        name="tictactoe", demos=demos, true_boundaries=bounds, true_labels=labels, dt=dt,
        dof_names=_robots.panda().joint_names,
        meta={"categories": {k: list(v) for k, v in CATEGORIES.items()}, "primitive_category": dict(PRIMITIVE_CATEGORY),
              "turns": info, "sequence_ids": plan, "seed": seed, "robot": "panda", "columns": columns},
    ), dt)


def _toolbox(seed: int, n: int | None, dt: float, noise: float) -> SegmentationTask:
    g = _Generator(seed, dt, noise)
    n = len(TOOLBOX_ORDERS) if n is None else n
    if n < 1:
        raise ConfigError(f"n must be positive, got {n}")
    orders = [TOOLBOX_ORDERS[i % len(TOOLBOX_ORDERS)] for i in range(n)]
    handover = _scenes.site_position("handover")
    targets = []
    for order in orders:
        for part in order:
            x, y = TOOLBOX_SITES["far" if part == "B" else "near"]
            targets.append(_jitter(g, torch.tensor([x, y, _scenes.GRASP_HEIGHT], dtype=DTYPE)))
            targets.append(_jitter(g, handover, 0.03))
    grasp, above = g.grasp_and_above(torch.stack(targets))  # one batched IK for everything
    demos, bounds, labels = [], [], []
    offset = 0
    for order in orders:
        m = 2 * len(order)
        x, b, lab = _toolbox_demo(g, order, grasp[offset: offset + m], above[offset: offset + m])
        offset += m
        demos.append(x)
        bounds.append(b)
        labels.append(lab)
    return _with_heuristic(SegmentationTask(
        name="toolbox", demos=demos, true_boundaries=bounds, true_labels=labels, dt=dt,
        dof_names=_robots.panda().joint_names,
        meta={"categories": {k: list(v) for k, v in CATEGORIES.items()}, "primitive_category": dict(PRIMITIVE_CATEGORY),
              "orders": orders, "seed": seed, "robot": "panda"},
    ), dt, TOOLBOX_HEURISTIC, TOOLBOX_PROBS)


def make_demos(task: str, seed: int = 0, n: int | None = None, *, dt: float = DT, noise: float | None = None,
               columns: str = "thesis") -> SegmentationTask:
    """Simulated Panda demonstrations with ground truth.

    Parameters
    ----------
    task: ``"tictactoe"`` (15 turns: the 4 sequences of GR 4.6 observed 5, 3, 4 and 3 times, in
        random order) or ``"toolbox"`` (the 3 handover orders of §4.7.2, 40 primitives each).
    seed: random seed (targets, durations, order, noise).
    n: number of demonstrations (default 15 / 3); tic-tac-toe takes them from the shuffled 15
        observations (cyclically), toolbox cycles through the orders.
    dt: sampling interval (s); noise: standard deviation of the additive sensor noise (default
        :data:`NOISE_STD`, :data:`SIDES_NOISE_STD` for the ``"sides"`` layout).
    columns: tic-tac-toe only, the layout (:data:`COLUMNS`): ``"thesis"`` columns 0 / 2 of
        ``place_left`` / ``place_right`` and stones around the supply centres, ``"board"``
        columns 0-1 / 1-2 and the supplies' real stones, ``"sides"`` columns 0-1 / 1-2, stones
        around the centres and a via point beside the board per place primitive.

    Returns a :class:`~sim.tasks.SegmentationTask` whose ``demos`` are ``(T_i, 9)`` float64,
    ``true_boundaries`` the interior primitive boundaries, ``true_labels`` the primitive names,
    and ``meta["categories"] == {"arm": [0..6], "hand": [7, 8]}``; the task names its candidate
    heuristic (:data:`REST_HEURISTIC`, so ``with_candidates()`` works) and its ProbS settings
    (``meta["probs"]``, :data:`PROBS_SETTINGS`).
    """
    if columns not in COLUMNS:
        raise ConfigError(f"unknown columns {columns!r} (known: {', '.join(COLUMNS)})")
    if noise is None:
        noise = SIDES_NOISE_STD if task == "tictactoe" and columns == "sides" else NOISE_STD
    if task == "tictactoe":
        return _tictactoe(seed, n, dt, noise, columns)
    if task == "toolbox":
        return _toolbox(seed, n, dt, noise)
    raise ConfigError(f"unknown demonstration task {task!r} (known: {', '.join(TASKS)})")


def tictactoe_demos(seed: int = 0, n: int | None = None, **kwargs) -> SegmentationTask:
    """The pipeline's tic-tac-toe demonstrations (``pgm sim demos --task tictactoe``):
    :func:`make_demos` with the ``"sides"`` layout, under which ProbS can tell the 7 primitives apart."""
    return make_demos("tictactoe", seed, n, **{"columns": "sides", **kwargs})


def toolbox_demos(seed: int = 0, n: int | None = None, **kwargs) -> SegmentationTask:
    """The pipeline's toolbox demonstrations (``pgm sim demos --task toolbox``): :func:`make_demos`
    sampled every :data:`TOOLBOX_DT` seconds; the task names :data:`TOOLBOX_HEURISTIC`."""
    return make_demos("toolbox", seed, n, **{"dt": TOOLBOX_DT, **kwargs})


def sequences(task: SegmentationTask) -> list[tuple[str, ...]]:
    """The true primitive sequences of a task's demonstrations (input to grammar induction)."""
    return [tuple(lab) for lab in task.true_labels]


def segments_by_label(task: SegmentationTask) -> dict[str, list[torch.Tensor]]:
    """Cut every demonstration at its true boundaries: ``{label: [(T_s, D) tensors]}``.

    Each segment includes the shared sample that starts the next primitive, so the pieces can be
    fed directly to :meth:`pgm.promp.ProMP.fit`.
    """
    out: dict[str, list[torch.Tensor]] = {}
    for x, b, labels in zip(task.demos, task.true_boundaries, task.true_labels):
        edges = [0] + b.tolist() + [x.shape[0] - 1]
        for k, label in enumerate(labels):
            out.setdefault(label, []).append(x[edges[k]: edges[k + 1] + 1])
    return out

