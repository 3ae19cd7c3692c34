"""Tic-tac-toe turns produced by the attribute grammar (GR 4.1 on GR 4.7) and executed on the
simulated Panda: where does the stone land?

* :func:`placement_demos` — simulated turn demonstrations (the generator of
  :mod:`pgm.sim.demos`) whose stones are the supplies' real stones and whose fields cover the
  board: ``place_left`` puts stones on columns 0-1, ``place_right`` on columns 1-2 (the 15
  built-in demonstrations of GR 4.6 use columns 0 and 2 only, which leaves the middle column
  outside both place primitives' 2-std bands; ``docs/attributes-results.md`` measures it);
* :func:`turn_library` — one ProMP per true label (:func:`pgm.sim.demos.segments_by_label`);
* :func:`turn_grammar` — GR 4.7 + the library + keywords ``stone`` on ``pick_near`` /
  ``pick_far`` and ``field`` on ``place_left`` / ``place_right``
  (:func:`pgm.models.attributes.movement_grammar`, targets on the 7 arm joints);
* :func:`produce_turn` — targets from the board (a field index or a position; a stone supply or
  a position) turned into arm configurations by inverse kinematics (gripper down, as the
  demonstrations were made), then the grammar's production from the home pose;
* :func:`place_stone` — execute a production in pybullet and measure where the stone lies.
"""

from __future__ import annotations

import math
from functools import lru_cache

import torch

from pgm.errors import ConfigError, DataError
from pgm.grammar import Grammar
from pgm.promp import Library, ProMP

from . import demos as _demos
from . import robots as _robots
from . import scenes as _scenes

DTYPE = torch.float64
#: the keywords of GR 4.1
TURN_KEYWORDS = {"pick_near": "stone", "pick_far": "stone", "place_left": "field", "place_right": "field"}
#: targets are given for the arm joints; the fingers follow the primitives
ARM_DOFS = tuple(range(7))
#: a stone counts as placed within this distance (m) of the field centre (the issue's 2 cm)
PLACEMENT_TOLERANCE = 0.02
SUPPLIES = ("near", "far")
# offsets of the 4 stones of a supply (sim.scenes._supplies)
_STONE_OFFSETS = [((k % 2 - 0.5) * 0.05, (k // 2 - 0.5) * 0.05) for k in range(4)]
_COLUMNS = {"place_left": (0, 1), "place_right": (1, 2)}

__all__ = ["placement_demos", "turn_library", "turn_grammar", "produce_turn", "place_stone",
           "stone_position", "field_position", "joint_target", "turn_samples", "TURN_KEYWORDS",
           "PLACEMENT_TOLERANCE", "produce_tictactoe", "produce_from_files", "save_production", "turn_notes"]


def stone_position(supply: str, k: int = 0) -> torch.Tensor:
    """Grasp position ``(3,)`` of stone ``k`` (0..3) of the ``near`` or ``far`` supply
    (``stone_<supply>_<k>`` in :func:`pgm.sim.scenes.tictactoe_scene`)."""
    if supply not in SUPPLIES:
        raise ConfigError(f"unknown stone supply {supply!r} (known: near, far)")
    dx, dy = _STONE_OFFSETS[k]
    return _scenes.site_position(supply) + torch.tensor([dx, dy, 0.0], dtype=DTYPE)


def field_position(field: int) -> torch.Tensor:
    """Grasp position ``(3,)`` of field ``field`` (0..8, index 3·row + col)."""
    if isinstance(field, bool) or not isinstance(field, int) or not 0 <= field <= 8:
        raise ConfigError(f"field must be an integer 0..8, got {field!r}")
    return _scenes.field_positions()[field]


def joint_target(position) -> torch.Tensor:
    """Arm configuration ``(7,)`` that puts the grasp point at ``position`` with the gripper
    down, solved as the demonstrations are (above the point first, then down); the closest
    configuration when the point cannot be reached exactly."""
    arm = _robots.panda()
    down = _robots.rotation_down()
    pos = torch.as_tensor(position, dtype=DTYPE)
    lift = torch.tensor([0.0, 0.0, _scenes.APPROACH_HEIGHT], dtype=DTYPE)
    above = arm.ik(pos + lift, down, check=False).q
    return arm.ik(pos, down, q0=above, check=False).q[list(ARM_DOFS)]


def placement_demos(seed: int = 0, n_per_turn: int = 12, noise: float = _demos.NOISE_STD):
    """Simulated turns ``pick_* close place_* open home`` (``n_per_turn`` of each of the 4
    sequences of GR 4.6) with true labels: each picks one of the supply's 4 stones at random
    (±5 mm) and places it on the fields of the place primitive's columns in turn (±5 mm)."""
    g = _demos._Generator(seed, _demos.DT, noise)
    plan, targets, info = [], [], []
    for seq, _ in _demos.TICTACTOE_TURNS:
        fields = [3 * row + col for row in range(3) for col in _COLUMNS[seq[2]]]
        for i in range(int(n_per_turn)):  # a random stone, every field of the columns in turn
            supply = "near" if seq[0] == "pick_near" else "far"
            k, field = int(torch.randint(0, 4, (), generator=g.g)), fields[i % len(fields)]
            targets += [_demos._jitter(g, stone_position(supply, k), 0.005),
                        _demos._jitter(g, _scenes.field_positions()[field], 0.005)]
            plan.append(seq)
            info.append({"supply": supply, "stone": k, "field": field})
    grasp, above = g.grasp_and_above(torch.stack(targets))
    xs, bounds = [], []
    for i, seq in enumerate(plan):
        x, b = _demos._tictactoe_turn(g, seq, grasp[2 * i: 2 * i + 2], above[2 * i: 2 * i + 2])
        xs.append(x)
        bounds.append(b)
    from .tasks import SegmentationTask

    return SegmentationTask(name="tictactoe-placement", demos=xs, true_boundaries=bounds,
                            true_labels=[list(s) for s in plan], dt=_demos.DT,
                            dof_names=_robots.panda().joint_names, meta={"turns": info, "seed": seed})


@lru_cache(maxsize=4)
def turn_library(seed: int = 0, n_basis: int = 10, builtin_demos: bool = False) -> Library:
    """One ProMP per true label of the turn demonstrations: :func:`placement_demos`, or with
    ``builtin_demos`` the 15 turns of :func:`pgm.sim.demos.make_demos` (GR 4.6's counts)."""
    with _robots._few_threads(1):  # small batched solves: one thread is much faster
        task = _demos.make_demos("tictactoe", seed=seed) if builtin_demos else placement_demos(seed)
        segments = _demos.segments_by_label(task)
        names = tuple(sorted(segments))
        return Library(tuple(ProMP.fit(segments[k], n_basis=n_basis) for k in names), names=names)


def turn_samples(dt: float = _demos.DT) -> dict[str, int]:
    """Samples per primitive in a produced turn: the demonstrations' nominal durations."""
    kinds = {"pick_near": "pick", "pick_far": "pick", "place_left": "place", "place_right": "place",
             "home": "home", "close": "hand", "open": "hand"}
    return {name: int(round(_demos.DURATION[kind] / dt)) + 1 for name, kind in kinds.items()}


def turn_grammar(library: Library | None = None, grammar: Grammar | None = None, seed: int = 0,
                 keywords: dict | None = None):
    """GR 4.1: the turn grammar (default GR 4.7; e.g. an induced one) and library (default
    :func:`turn_library`) enhanced with the §4.6 scheme; ``keywords`` default
    :data:`TURN_KEYWORDS` (pass others for a library whose primitives have other names)."""
    from pgm.models.attributes import movement_grammar

    grammar = Grammar.from_text(_demos.TICTACTOE_GRAMMAR) if grammar is None else grammar
    library = turn_library(seed) if library is None else library
    keywords = TURN_KEYWORDS if keywords is None else keywords
    return movement_grammar(grammar, library, keywords, target_dofs=ARM_DOFS, n_samples=turn_samples())


def home_configuration() -> torch.Tensor:
    """Where every turn starts: the Panda's rest pose with the fingers open."""
    home = _robots.panda().rest.clone()
    home[7:] = _demos.FINGER_OPEN
    return home


def _position(value, what: str) -> torch.Tensor:
    try:
        t = torch.as_tensor(value, dtype=DTYPE).reshape(-1)
    except (TypeError, ValueError, RuntimeError):
        raise DataError(f"{what} is not a list of numbers") from None
    if t.numel() != 3:
        raise DataError(f"{what} must have 3 coordinates (x, y, z), got {t.numel()}")
    if not bool(torch.isfinite(t).all()):
        raise DataError(f"{what} contains NaN or inf")
    return t


def check_on_board(position, what: str = "field target") -> None:
    """ConfigError when ``position`` (x, y, ...) lies outside the board's square (centre ± 1.5
    field spacings in x and y): a field target off the board is a bad input, not an
    unproducible turn."""
    cx, cy, _ = _scenes.BOARD_CENTER
    half = 1.5 * _scenes.FIELD_SPACING
    x, y = float(position[0]), float(position[1])
    if not (abs(x - cx) <= half and abs(y - cy) <= half):
        raise ConfigError(f"the {what} ({x:.3f}, {y:.3f}) m is off the board (x {cx - half:.2f}..{cx + half:.2f}, "
                          f"y {cy - half:.2f}..{cy + half:.2f} m)")


def produce_turn(field=None, stone="near", *, field_pos=None, stone_pos=None, seed: int = 0,
                 grammar=None) -> tuple:
    """Produce one turn: targets ``field`` (index) or ``field_pos`` (x, y, z); ``stone``
    (``near``/``far``: that supply's stone 0) or ``stone_pos``.  Returns ``(production,
    targets)`` with the Cartesian targets ``{"field": [...], "stone": [...]}``; a ``field_pos``
    off the board is a ConfigError (:func:`check_on_board`); an unreachable target gives the
    empty sequence and a message naming it (positions in metres)."""
    if (field is None) == (field_pos is None):
        raise ConfigError("give exactly one of field (an index 0..8) and field_pos (x, y, z)")
    fpos = field_position(field) if field_pos is None else _position(field_pos, "field target")
    if field_pos is not None:
        check_on_board(fpos)
    spos = stone_position(stone) if stone_pos is None else _position(stone_pos, "stone target")
    mg = turn_grammar() if grammar is None else grammar
    targets = {"stone": joint_target(spos), "field": joint_target(fpos)}
    prod = mg.produce(targets, start=home_configuration(), generator=torch.Generator().manual_seed(int(seed)))
    cart = {"field": fpos.tolist(), "stone": spos.tolist()}
    if not prod.producible:
        where = ", ".join(f"{k} at ({', '.join(f'{v:.3f}' for v in p)}) m" for k, p in cart.items())
        import dataclasses

        prod = dataclasses.replace(prod, message=f"{prod.message}; Cartesian targets: {where}")
    return prod, cart


def place_stone(production, target_field_pos=None, board: str = ".........") -> dict:
    """Execute ``production.trajectory`` on the tic-tac-toe scene and report where the stone
    that was grasped ended: ``placed_field`` (nearest field centre within half a field
    spacing, else ``None``), ``placement_error_m`` (horizontal distance to ``target_field_pos``,
    default the placed field's centre), ``stone``, ``stone_position``, ``collisions``,
    ``max_tracking_error``."""
    from .execute import execute

    if not production.producible:
        raise DataError(f"nothing to execute: {production.message}")
    with _scenes.tictactoe_scene(board=board) as scene:
        res = execute(scene, production.trajectory)
    grasped = [g["body"] for g in res.grasps if g["action"] == "attach"]
    if not grasped:
        return {"placed_field": None, "placement_error_m": None, "stone": None, "stone_position": None,
                "collisions": res.collisions, "max_tracking_error": res.max_tracking_error}
    pos = torch.tensor(res.object_poses[grasped[0]], dtype=DTYPE)
    fields = _scenes.field_positions()
    d = (fields[:, :2] - pos[:2]).norm(dim=-1)
    nearest = int(d.argmin())
    placed = nearest if float(d[nearest]) < 0.5 * _scenes.FIELD_SPACING else None
    ref = fields[nearest] if target_field_pos is None else torch.as_tensor(target_field_pos, dtype=DTYPE)
    return {"placed_field": placed, "placement_error_m": float((pos[:2] - ref[:2]).norm()), "stone": grasped[0],
            "stone_position": pos.tolist(), "collisions": res.collisions,
            "max_tracking_error": res.max_tracking_error}



# --------------------------------------------------------------------------------------------
# entry points of `pgm produce`
# --------------------------------------------------------------------------------------------

def turn_notes(production, cartesian: dict | None = None) -> dict:
    """Notes for :func:`pgm.plots.plot_attributed_tree`: per terminal with keywords, its
    targets as the board names them (``field = 4``, ``stone = near 0``; else the position)."""
    notes = {}
    for path, node in production.tree.nodes():
        used = node.synthesized.get("used") if node.is_terminal else None
        if not used:
            continue
        lines = []
        for key in used:
            pos = torch.tensor((cartesian or {}).get(key, [math.nan] * 3), dtype=DTYPE)
            lines.append(f"{key} = {_board_name(key, pos)}")
        notes[path] = "\n".join(lines)
    return notes


def _board_name(key: str, pos: torch.Tensor) -> str:
    if key == "field":
        d = (_scenes.field_positions() - pos).norm(dim=-1)
        if float(d.min()) < 1e-3:
            return str(int(d.argmin()))
    if key == "stone":
        for supply in SUPPLIES:
            for k in range(4):
                if float((stone_position(supply, k) - pos).norm()) < 1e-3:
                    return f"{supply} {k}"
    return "(" + ", ".join(f"{v:.2f}" for v in pos.tolist()) + ")"


def save_production(path, production) -> None:
    """Write a produced trajectory as a demonstrations ``.npz`` (:func:`pgm.io.save_demos`):
    ``demo_000`` the trajectory, ``candidates_000`` the primitive boundaries,
    ``sequence_json`` the primitive names."""
    import json

    from pgm.io import save_demos

    save_demos(path, [production.trajectory], [production.boundaries],
               sequence_json=json.dumps(list(production.sequence)))


def _finish(prod, result: dict, *, out=None, plot=None, notes=None, title="") -> dict:
    from pgm.models.attributes import JUMP_TOLERANCE
    from pgm.plots import plot_attributed_tree

    result.update(prod.to_dict())
    result["jump_tolerance"] = JUMP_TOLERANCE
    result["out"] = None
    if out is not None and prod.producible:
        save_production(out, prod)
        result["out"] = str(out)
    if plot is not None and prod.producible:
        plot_attributed_tree(prod.tree, plot, notes=notes, title=title)
    return result


def produce_tictactoe(field=None, targets: dict | None = None, stone=None, *, seed: int = 0, execute: bool = False,
                      out=None, plot=None) -> dict:
    """``pgm produce --task tictactoe``: a turn for a field index or ``targets["field"]``
    (x, y, z) and a supply (``stone``) or ``targets["stone"]``; with ``execute`` the turn runs
    in pybullet and ``placed_field`` / ``placement_error_m`` report where the stone lies."""
    from pgm.io import check_figure_path, check_output_path

    targets = dict(targets or {})
    unknown = sorted(set(targets) - {"field", "stone"})
    if unknown:
        raise ConfigError(f"unknown keyword {unknown[0]!r} for tictactoe (keywords: field, stone)")
    if stone is not None and "stone" in targets:
        raise ConfigError("give the stone either as --stone or as --target stone=x,y,z")
    if out is not None:
        check_output_path(out)
    if plot is not None:
        check_figure_path(plot)
    prod, cart = produce_turn(field, stone or "near", field_pos=targets.get("field"), stone_pos=targets.get("stone"),
                              seed=seed)
    result = _finish(prod, {"task": "tictactoe", "targets": cart, "seed": int(seed)}, out=out, plot=plot,
                     notes=turn_notes(prod, cart) if prod.producible else None,
                     title="GR 4.1: " + ", ".join(f"{k} = {_board_name(k, torch.tensor(v, dtype=DTYPE))}"
                                                  for k, v in cart.items()))
    if execute:
        placed = place_stone(prod, cart["field"]) if prod.producible else {}
        for key in ("placed_field", "placement_error_m", "stone", "collisions"):
            result["executed_stone" if key == "stone" else key] = placed.get(key)
    return result


def produce_from_files(grammar_path, library_path, keywords: dict, targets: dict, *, start=None, seed: int = 0,
                       target_dofs=None, out=None, plot=None) -> dict:
    """``pgm produce --grammar G.txt --library L.json --keywords NAME=KEY,... --target KEY=...``:
    any grammar and named library with keywords per terminal; targets in the primitives' state
    space (or ``target_dofs``); ``start`` the current state (default: none)."""
    from pgm.io import check_figure_path, check_output_path, load_grammar, load_library
    from pgm.models.attributes import movement_grammar

    if out is not None:
        check_output_path(out)
    if plot is not None:
        check_figure_path(plot)
    mg = movement_grammar(load_grammar(grammar_path), load_library(library_path), keywords, target_dofs=target_dofs)
    prod = mg.produce(targets, start=start, generator=torch.Generator().manual_seed(int(seed)))
    return _finish(prod, {"grammar": str(grammar_path), "library": str(library_path), "seed": int(seed)},
                   out=out, plot=plot)
