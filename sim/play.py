"""Behaviour executed in pybullet: full tic-tac-toe games on the Panda, a bimanual cleaning plan
on the two Pandas (thesis §4.7.1, §5.2.2, Fig. 5.11).

* :func:`play_tictactoe` — games of the strategy (board → field probabilities, e.g. the NPG
  policy of ``pgm learn --out-policy``) against the thesis' opponent
  (:func:`pgm.models.tictactoe.opponent`).  Every x move is produced by the attributed turn
  grammar (:func:`pgm.sim.placement.turn_grammar`: GR 4.1 on a grammar and a library, targets
  the next stone of a supply and the chosen field) and executed by the Panda; the opponent's
  stone is put on its field (the human's move).  After every move the physical board is read
  back — the nearest field of every stone on the board — and compared with the logical board;
  every stone must lie within :data:`TOLERANCE` of its field's centre.
* :func:`run_cleaning` — a plan ``[(left field | None, right field | None), ...]`` on the
  cleaning cell: in each step both arms start together, each reaches its field, grasps the
  marker, carries it to its own basket and returns home; the arms' contacts with each other
  (pybullet contact points) and their smallest distance are recorded at every control step.
* :func:`outcome_test` — the games' win/draw/loss counts against the strategy's exact outcome
  probabilities (Pearson chi-square with the exact probabilities; a p-value);
  :func:`exact_outcome_test` — the same hypothesis by the exact multinomial test (valid for any
  number of games: the strategy loses with probability 0.014, far too rare for the chi-square
  approximation with tens of games).

With ``record`` a folder receives PNG frames (TinyRenderer) of the runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import torch

from pgm.errors import ConfigError, DataError
from pgm.models import tictactoe as _ttt

from . import demos as _demos
from . import scenes as _scenes

DTYPE = torch.float64
#: a stone counts as on its field within this horizontal distance (m) of the field's centre
TOLERANCE = 0.02
PHYSICS_HZ = 240
#: where each cleaning arm drops its markers (x, y, z): outside the board, on the arm's own side
BASKETS = {"left": (0.50, 0.52, 0.0), "right": (0.50, -0.45, 0.0)}
BASKET_HALF = 0.07
_SUPPLY_ORDER = tuple(("near", k) for k in range(4)) + tuple(("far", k) for k in range(4))
#: the dispenser's supplies: the stone ``k = None`` lies at the supply's centre (refilled after each pick)
_DISPENSER_ORDER = (("near", None), ("far", None))
#: ``reachable`` band (standard deviations) of the learned turn grammar in play: 15 demonstrated
#: turns sample the 9 fields sparsely (about 7 placements per place primitive over its 6 fields),
#: so a field between demonstrated ones lies up to about 3 std from a learned primitive's mean
TURN_N_STD = 3.0

__all__ = ["GameRecord", "PlayResult", "play_tictactoe", "run_cleaning", "outcome_test", "exact_outcome_test",
           "physical_board",
           "TOLERANCE", "BASKETS"]


class UnproducibleMove(DataError):
    """The turn grammar cannot produce the strategy's move (no stone/field within its bands)."""


@dataclass(frozen=True)
class GameRecord:
    """One game: ``moves`` [{player, field, board_after, sequence?, placement_error_m?}],
    ``outcome`` ("win" | "draw" | "loss" for x, or "unproducible": a move the turn grammar could
    not produce, where the game stops), ``boards_match`` (physical == logical after
    every move), ``max_placement_error_m`` (over every stone after every move), ``collisions``."""

    moves: list
    outcome: str
    boards_match: bool
    max_placement_error_m: float
    collisions: list = field(default_factory=list)
    frames: list = field(default_factory=list)


@dataclass(frozen=True)
class PlayResult:
    games: list
    counts: dict
    exact: dict | None
    p_value: float | None
    exact_p_value: float | None = None

    def to_dict(self) -> dict:
        return {"games": len(self.games), "counts": self.counts, "exact": self.exact, "p_value": self.p_value,
                "exact_p_value": self.exact_p_value,
                "boards_match": all(g.boards_match for g in self.games),
                "max_placement_error_m": max((g.max_placement_error_m for g in self.games), default=0.0),
                "collisions": sum(len(g.collisions) for g in self.games),
                "moves": [[m for m in g.moves] for g in self.games],
                "outcomes": [g.outcome for g in self.games],
                "frames": sum(len(g.frames) for g in self.games),
                "frame_files": [f for g in self.games for f in g.frames]}


def physical_board(scene, stones: dict) -> tuple[str, float]:
    """The board read from the stones' positions (``stones``: body name → player): each stone on
    its nearest field; returns ``(board, largest distance of a stone from its field centre)``.
    Two stones on one field, or a stone farther than half a field from every centre, give '?'."""
    poses = scene.object_poses()
    fields = _scenes.field_positions()
    board, worst = ["."] * 9, 0.0
    for body, player in stones.items():
        pos = torch.tensor(poses[body], dtype=DTYPE)
        d = (fields[:, :2] - pos[:2]).norm(dim=-1)
        k = int(d.argmin())
        worst = max(worst, float(d[k]))
        if float(d[k]) > 0.5 * _scenes.FIELD_SPACING or board[k] != ".":
            return "?" * 9, max(worst, float(d[k]))
        board[k] = player
    return "".join(board), worst


def _spawn_stone(scene, f: int, player: str) -> str:
    pos = _scenes.field_positions()[f]
    rgba = [0.15, 0.3, 0.85, 1] if player == "o" else [0.85, 0.15, 0.1, 1]
    body = _scenes._cylinder(scene.client, _scenes.STONE_RADIUS, _scenes.STONE_HEIGHT,
                             [float(pos[0]), float(pos[1]), 0.004 + _scenes.STONE_HEIGHT / 2], rgba, mass=0.02)
    name = f"stone_{player}_field_{f}"
    scene.bodies[name] = body
    scene.stones.append(body)
    return name


def _settle(scene, seconds: float = 0.25) -> None:
    p = _scenes._bullet()
    for _ in range(int(seconds * PHYSICS_HZ)):
        p.stepSimulation(physicsClientId=scene.client)


def _draw(probs, board: str, g: torch.Generator) -> int:
    p = torch.tensor([float(v) for v in probs], dtype=DTYPE)
    free = torch.tensor([s == "." for s in board])
    p = torch.where(free, p, torch.zeros_like(p))
    if not float(p.sum()) > 0:
        raise DataError(f"the strategy has no move on board {board!r}")
    return int(torch.multinomial(p / p.sum(), 1, generator=g))


def _x_move(scene, movement, board, f, stone, g, record, tag):
    """Produce the x turn for field ``f`` with the first stone of the remaining supply ``stone``
    (a list, the stone used is removed) that the grammar can reach, and execute it."""
    from .execute import execute
    from .placement import produce_turn, stone_position

    seed = int(torch.randint(0, 2**31 - 1, (), generator=g))
    prod = None
    for i, (supply, k) in enumerate(stone):  # the first remaining stone the grammar can reach
        pos = _scenes.site_position(supply) if k is None else stone_position(supply, k)
        prod, _ = produce_turn(f, supply, stone_pos=pos, grammar=movement, seed=seed)
        if prod.producible:
            if k is not None:  # a dispenser's stone (k None) is refilled, not used up
                del stone[i]
            break
    if prod is None or not prod.producible:
        raise UnproducibleMove(f"the turn grammar cannot produce a move to field {f}: "
                        f"{prod.message if prod is not None else 'no stone left'}")
    kw = {}
    if record is not None:
        kw = dict(frames_every=max(1, prod.trajectory.shape[0] // 4), frame_dir=Path(record) / tag)
    res = execute(scene, prod.trajectory, allowed=("stone", "board", "supply"), **kw)
    grasped = [e["body"] for e in res.grasps if e["action"] == "attach"]
    return prod, res, (grasped[0] if grasped else None)


def _dispense(scene, supply: str) -> str:
    """Put a stone at the centre of ``supply``'s pad (the dispenser); returns its body name."""
    x, y, _ = _scenes.site_position(supply).tolist()
    body = _scenes._cylinder(scene.client, _scenes.STONE_RADIUS, _scenes.STONE_HEIGHT,
                             [x, y, 0.006 + _scenes.STONE_HEIGHT / 2], [0.85, 0.15, 0.1, 1], mass=0.02)
    name = f"stone_{supply}_dispensed_{len(scene.stones)}"
    scene.bodies[name] = body
    scene.stones.append(body)
    return name


def _use_dispensers(scene) -> dict:
    """Replace the supplies' four stones by one stone at each supply's centre."""
    p = _scenes._bullet()
    for name in [n for n in scene.bodies if n.startswith(("stone_near_", "stone_far_"))]:
        body = scene.bodies.pop(name)
        scene.stones.remove(body)
        p.removeBody(body, physicsClientId=scene.client)
    return {supply: _dispense(scene, supply) for supply, _ in _DISPENSER_ORDER}


def play_game(movement, policy, g: torch.Generator, record=None, game: int = 0, dispenser: bool = True) -> GameRecord:
    """One game of the strategy ``policy`` (board → 9 probabilities) on the simulated table.

    ``dispenser``: each supply presents one stone at its centre and is refilled after every pick
    (the demonstrations of :func:`pgm.sim.demos.make_demos` pick there, ±2 cm); otherwise the
    scene's four stones per supply are used in turn."""
    board, moves, stones, worst, ok = _ttt.EMPTY, [], {}, 0.0, True
    collisions, frames, supply = [], [], list(_DISPENSER_ORDER if dispenser else _SUPPLY_ORDER)
    with _scenes.tictactoe_scene(board=_ttt.EMPTY) as scene:
        presented = _use_dispensers(scene) if dispenser else {}
        while True:
            f = _draw(policy(board), board, g)
            try:
                prod, res, body = _x_move(scene, movement, board, f, supply, g, record,
                                          f"game_{game:03d}/move_{len(moves):02d}")
            except UnproducibleMove as exc:  # reported as such: the game stops there
                moves.append({"player": "x", "field": f, "unproducible": str(exc)})
                return GameRecord(moves, "unproducible", ok, worst, collisions, frames)
            collisions += res.collisions
            frames += res.frames
            board = _ttt.place(board, f, "x")
            if body is not None:
                stones[body] = "x"
            for sup, name in list(presented.items()):  # refill the supply whose stone was taken
                if name == body:
                    presented[sup] = _dispense(scene, sup)
            _settle(scene)
            phys, err = physical_board(scene, stones)
            worst, ok = max(worst, err), ok and phys == board and err <= TOLERANCE
            moves.append({"player": "x", "field": f, "sequence": list(prod.sequence), "board_after": board,
                          "physical_board": phys, "placement_error_m": err})
            if _ttt.winner(board) or "." not in board:
                break
            fields, probs = zip(*_ttt.opponent(board))
            o = fields[int(torch.multinomial(torch.tensor(probs, dtype=DTYPE), 1, generator=g))]
            stones[_spawn_stone(scene, o, "o")] = "o"
            board = _ttt.place(board, o, "o")
            _settle(scene)
            phys, err = physical_board(scene, stones)
            worst, ok = max(worst, err), ok and phys == board and err <= TOLERANCE
            moves.append({"player": "o", "field": o, "board_after": board, "physical_board": phys})
            if _ttt.winner(board) or "." not in board:
                break
    w = _ttt.winner(board)
    outcome = "win" if w == "x" else "loss" if w == "o" else "draw"
    return GameRecord(moves, outcome, ok, worst, collisions, frames)


def outcome_test(counts: dict, exact: dict) -> float:
    """Pearson chi-square p-value of win/draw/loss ``counts`` under the ``exact`` probabilities
    (outcomes of probability 0 that occurred give 0; fewer than two possible outcomes give 1)."""
    from scipy.stats import chi2

    n = sum(counts.values())
    keys = [k for k in ("win", "draw", "loss") if exact.get(k, 0.0) > 1e-12]
    if any(counts.get(k, 0) > 0 for k in ("win", "draw", "loss") if k not in keys):
        return 0.0
    if len(keys) < 2 or n == 0:
        return 1.0
    stat = sum((counts.get(k, 0) - n * exact[k]) ** 2 / (n * exact[k]) for k in keys)
    return float(chi2.sf(stat, len(keys) - 1))


def exact_outcome_test(counts: dict, exact: dict) -> float:
    """Exact multinomial test of win/draw/loss ``counts`` under the ``exact`` probabilities: the
    probability, under ``exact``, of every outcome of the same number of games that is no more
    likely than the observed one (the outcomes are enumerated; an outcome of probability 0 that
    occurred gives 0)."""
    n = int(sum(int(counts.get(k, 0)) for k in ("win", "draw", "loss")))
    c = [int(counts.get(k, 0)) for k in ("win", "draw", "loss")]
    if any(v < 0 for v in c):
        raise DataError(f"negative outcome counts {counts}")
    p = torch.tensor([float(exact.get(k, 0.0)) for k in ("win", "draw", "loss")], dtype=DTYPE)
    if bool((p < 0).any()) or abs(float(p.sum()) - 1.0) > 1e-6:
        raise DataError(f"exact outcome probabilities must be non-negative and sum to 1, got {exact}")
    if n == 0:
        return 1.0
    w, d = torch.meshgrid(torch.arange(n + 1, dtype=DTYPE), torch.arange(n + 1, dtype=DTYPE), indexing="ij")
    y = torch.stack([w, d, n - w - d], -1).reshape(-1, 3)
    y = y[y[:, 2] >= 0]
    logp = torch.where(p > 0, p.log(), torch.tensor(float("-inf"), dtype=DTYPE))
    terms = torch.where(y > 0, y * logp, torch.zeros((), dtype=DTYPE))  # 0 log 0 = 0
    lp = math.lgamma(n + 1) - torch.lgamma(y + 1).sum(-1) + terms.sum(-1)
    obs = lp[(y == torch.tensor(c, dtype=DTYPE)).all(-1)][0]
    if obs == float("-inf"):
        return 0.0
    return float(lp[lp <= obs + 1e-7 * abs(float(obs)) + 1e-12].exp().sum().clamp(max=1.0))


def play_tictactoe(movement, policy, games: int, *, seed: int = 0, record=None, exact: dict | None = None) -> PlayResult:
    """Play ``games`` games (see :func:`play_game`); ``movement`` is the attributed turn grammar
    (:func:`pgm.sim.placement.turn_grammar`), ``policy`` a board → probabilities callable or
    mapping; ``exact`` the strategy's exact ``{"win", "draw", "loss"}`` for :func:`outcome_test`."""
    if games < 1:
        raise ConfigError(f"--games must be positive, got {games}")
    fn = policy.__getitem__ if isinstance(policy, dict) else policy

    def lookup(board):
        try:
            return fn(board)
        except KeyError:
            raise DataError(f"the policy has no row for board {board!r}") from None

    g = torch.Generator().manual_seed(int(seed))
    played = [play_game(movement, lookup, g, record, i) for i in range(int(games))]
    counts = {k: sum(r.outcome == k for r in played) for k in ("win", "draw", "loss", "unproducible")}
    done = {k: counts[k] for k in ("win", "draw", "loss")}
    p = outcome_test(done, exact) if exact is not None and sum(done.values()) else None
    q = exact_outcome_test(done, exact) if exact is not None and sum(done.values()) else None
    return PlayResult(played, counts, exact, p, q)


# ---------------------------------------------------------------------------------------------
# bimanual cleaning
# ---------------------------------------------------------------------------------------------
def _add_baskets(scene) -> dict:
    wall = [0.55, 0.45, 0.3, 1]
    out = {}
    for arm, (bx, by, _) in BASKETS.items():
        name = f"basket_{arm}"
        if arm == "left" and "basket" in scene.bodies:  # the cell's own basket is the left arm's
            out[arm] = "basket"
            continue
        scene.bodies[name] = _scenes._box(scene.client, [BASKET_HALF, BASKET_HALF, 0.004], [bx, by, 0.004], wall)
        for sx, sy, hx, hy in ((BASKET_HALF, 0, 0.004, BASKET_HALF), (-BASKET_HALF, 0, 0.004, BASKET_HALF),
                               (0, BASKET_HALF, BASKET_HALF, 0.004), (0, -BASKET_HALF, BASKET_HALF, 0.004)):
            _scenes._box(scene.client, [hx, hy, 0.04], [bx + sx, by + sy, 0.04], wall)
        out[arm] = name
    return out


def _arm_step(robot, home, target, basket, n: int) -> torch.Tensor:
    """Joint trajectory ``(5n + 1, 9)``: home → above → grasp, close, lift, above the basket,
    open, home (segments of ``n`` samples, minimum-jerk blends)."""
    from .collision import reach_keyframes

    above, grasp = reach_keyframes(robot, torch.stack([target, basket + torch.tensor([0, 0, 0.12], dtype=DTYPE)]))
    q_above, q_grasp = above[0], grasp[0]
    q_basket = grasp[1]
    open_, closed = _demos.FINGER_OPEN, _demos.FINGER_CLOSED["stone"]

    def leg(points, fingers):
        w = torch.stack(points).clone()
        w[:, 7:] = fingers
        return _demos.blend(w, n + 1)

    def hand(q, a, b):
        x = q.expand(n + 1, -1).clone()
        s = _demos.min_jerk(torch.linspace(0, 1, n + 1, dtype=DTYPE)).unsqueeze(-1)
        x[:, 7:] = a + s * (b - a)
        return x

    h = home.clone()
    h[7:] = open_
    pieces = [leg([h, q_above, q_grasp], open_)]
    pieces.append(hand(pieces[-1][-1], open_, closed))
    pieces.append(leg([pieces[-1][-1], q_above, q_basket], closed))
    pieces.append(hand(pieces[-1][-1], closed, open_))
    pieces.append(leg([pieces[-1][-1], h], open_))
    return _demos.assemble(pieces)[0]


def run_cleaning(board: str, steps, *, n_samples: int = 30, record=None, frames_every: int | None = None,
                 dt: float = 0.02, margin: float = 0.0) -> dict:
    """Execute the cleaning plan ``steps`` on ``board`` with both arms at once.

    Returns ``steps`` (executed), ``plan_steps``, ``contacts`` (arm–arm contact points, per step
    the count), ``min_distance_m`` (smallest arm–arm distance seen), ``markers_in_basket``
    (marker → bool), ``all_in_basket``, ``wrong_arm`` (markers an arm was not meant to take),
    ``frames``."""
    from .execute import _attach

    _ttt.check_board(board)
    steps = [tuple(s) for s in steps]
    b = board
    for s in steps:  # the plan must be legal for the board (pgm.models.cleaning rules)
        from pgm.models.cleaning import apply_step

        b = apply_step(b, s)
    if b != _ttt.EMPTY:
        raise DataError(f"the plan leaves markers on the board: {b!r}")
    p = _scenes._bullet()
    frames, contacts, dmin = [], [], math.inf
    with _scenes.cleaning_scene(board=board) as scene:
        baskets = _add_baskets(scene)
        homes = _scenes.cleaning_homes()
        fields = _scenes.field_positions()
        arms = scene.arms
        markers = {body: name for name, body in scene.bodies.items() if name.startswith("stone_field_")}
        held = {"left": None, "right": None}
        substeps = max(1, int(round(dt * PHYSICS_HZ)))
        p.setTimeStep(1.0 / PHYSICS_HZ, physicsClientId=scene.client)
        t_frame = 0
        for k, step in enumerate(steps):
            traj = {}
            for arm, f in zip(("left", "right"), step):
                base = torch.tensor(BASKETS[arm], dtype=DTYPE)
                if f is None:
                    h = homes[arm].clone()
                    traj[arm] = h.expand(5 * n_samples + 1, -1).clone()
                else:
                    traj[arm] = _arm_step(arms[arm].robot, homes[arm], fields[f], base, n_samples)
            T = max(v.shape[0] for v in traj.values())
            n_contacts = 0
            for t in range(T):
                for arm, x in traj.items():
                    q = x[min(t, x.shape[0] - 1)]
                    a = arms[arm]
                    width = float(q[7:].mean())
                    if held[arm] is None and width < 0.75 * _demos.FINGER_OPEN and step[0 if arm == "left" else 1] is not None:
                        ee = a.link_indices.get(a.robot.ee_link)
                        body, c = _attach(p, scene.client, a.body, ee, markers, 0.03)
                        held[arm] = (body, c) if body is not None else None
                    elif held[arm] is not None and width > 0.9 * _demos.FINGER_OPEN:
                        p.removeConstraint(held[arm][1], physicsClientId=scene.client)
                        markers.pop(held[arm][0], None)  # dropped: no longer on offer for a grasp
                        held[arm] = None
                    p.setJointMotorControlArray(a.body, list(a.joint_indices), p.POSITION_CONTROL,
                                                targetPositions=q.tolist(), forces=[200.0] * len(a.joint_indices),
                                                physicsClientId=scene.client)
                for _ in range(substeps):
                    p.stepSimulation(physicsClientId=scene.client)
                n_contacts += len(p.getContactPoints(bodyA=arms["left"].body, bodyB=arms["right"].body,
                                                     physicsClientId=scene.client))
                close = p.getClosestPoints(arms["left"].body, arms["right"].body, 0.5, physicsClientId=scene.client)
                if close:
                    dmin = min(dmin, min(c[8] for c in close))
                if record is not None and frames_every and t_frame % frames_every == 0:
                    from .render import render, save_png

                    frames.append(str(save_png(render(scene, 320, 240), Path(record) / f"frame_{t_frame:04d}.png")))
                t_frame += 1
            contacts.append(n_contacts)
        _settle(scene, 0.5)
        poses = scene.object_poses()
        inside, positions = {}, {}
        for name in (n for n in scene.bodies if n.startswith("stone_field_")):
            player = name[-1]
            arm = "left" if player == "o" else "right"
            bx, by, _ = BASKETS[arm]
            x, y, z = poses[name]
            inside[name] = bool(abs(x - bx) < BASKET_HALF and abs(y - by) < BASKET_HALF and z < 0.1)
            positions[name] = [round(v, 4) for v in (x, y, z)]
    return {"board": board, "plan_steps": len(steps), "steps": len(contacts), "contacts": sum(contacts),
            "contacts_per_step": contacts, "min_distance_m": dmin if math.isfinite(dmin) else None,
            "markers_in_basket": inside, "all_in_basket": all(inside.values()), "marker_positions": positions, "frames": frames,
            "baskets": baskets}


# ---------------------------------------------------------------------------------------------
# from the pipeline's files (pgm sim play)
# ---------------------------------------------------------------------------------------------
def turn_keywords(names, keywords: dict | None = None) -> dict:
    """The §4.6 keywords of the turn primitives: ``keywords`` (terminal → key) if given, else
    ``stone`` for every primitive named ``pick*`` and ``field`` for every ``place*`` (the names a
    majority vote against the true labels gives; a user's library maps them with --keywords)."""
    if keywords:
        unknown = [k for k in keywords if k not in names]
        if unknown:
            raise ConfigError(f"--keywords names {unknown[0]!r}, which is not a primitive of the library")
        return dict(keywords)
    out = {n: "stone" for n in names if n.startswith("pick")}
    out.update({n: "field" for n in names if n.startswith("place")})
    if not out:
        raise ConfigError("no primitive is named pick*/place*: give --keywords NAME=stone,NAME=field")
    return out


def check_arm_library(library, robot=None) -> None:
    """DataError when the library's DoF count is not the arm's."""
    from . import robots as _robots

    robot = robot or _robots.panda()
    if library.n_dof != robot.n_dof:
        raise DataError(f"the library has {library.n_dof} DoFs but the {robot.name} arm has {robot.n_dof} "
                        f"({', '.join(robot.joint_names)})")


def turn_movement_grammar(grammar, library, keywords: dict | None = None):
    """GR 4.1 on a (learned) grammar and library: :func:`pgm.models.attributes.movement_grammar`
    with the :func:`turn_keywords`, targets on the arm joints, the demonstrations' durations."""
    from pgm.models.attributes import movement_grammar

    from .placement import ARM_DOFS, turn_samples

    check_arm_library(library)
    samples = turn_samples()
    n = {name: samples.get(name, samples.get(name.rsplit("_", 1)[0], 50)) for name in library.names}
    return movement_grammar(grammar, library, turn_keywords(library.names, keywords), target_dofs=ARM_DOFS, n_samples=n,
                            n_std=TURN_N_STD)


def tictactoe_from_files(grammar_path, library_path, policy_path, *, games: int, seed: int = 0, record=None,
                         keywords: dict | None = None) -> dict:
    """``pgm sim play --task tictactoe``: read the grammar, library and policy files, build the
    attributed turn grammar and play ``games`` games (:func:`play_tictactoe`)."""
    from pgm.io import load_grammar, load_library, load_policy

    if games < 1:
        raise ConfigError(f"--games must be positive, got {games}")
    policy = load_policy(policy_path, "tictactoe")  # the cheap check first: a policy of another task
    grammar, library = load_grammar(grammar_path), load_library(library_path)
    if library.names is None:
        raise DataError(f"{library_path}: the library has no primitive names")
    check_arm_library(library)
    missing = sorted(set(grammar.terminals) - set(library.names))
    if missing:
        raise DataError(f"{grammar_path}: terminal {missing[0]!r} is not a primitive of {library_path}")
    movement = turn_movement_grammar(grammar, library, keywords)
    ev = policy.get("evaluation") or {}
    exact = {k: float(ev[k]) for k in ("win", "draw", "loss")} if all(k in ev for k in ("win", "draw", "loss")) else None
    res = play_tictactoe(movement, policy["policy"], games, seed=seed, record=record, exact=exact)
    return {"task": "tictactoe", **res.to_dict()}


def cleaning_from_files(policy_path, board: str, *, record=None, frames_every: int = 20) -> dict:
    """``pgm sim play --task cleaning``: the policy file's plan for ``board`` on the two arms."""
    from pgm.io import load_policy

    _ttt.check_board(board)
    policy = load_policy(policy_path, "cleaning")
    plan = next((p for p in policy["plans"] if p["board"] == board), None)
    if plan is None:
        raise DataError(f"{policy_path}: no plan for board {board!r} (the policy holds the boards of legal play)")
    steps = [tuple(None if v is None else int(v) for v in s) for s in plan["steps"]]
    res = run_cleaning(board, steps, record=record, frames_every=frames_every if record else None)
    return {"task": "cleaning", **res, "steps_match_plan": res["steps"] == len(steps)}
