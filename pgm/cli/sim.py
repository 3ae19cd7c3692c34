"""``pgm sim``: the simulated robots — render scenes, the cleaning collision map, demonstrations.

    pgm sim render --task tictactoe|cleaning --out P.png [--width W] [--height H] [--board B]
    pgm sim collision-map [--margin M] [--steps N] [--method exact|pybullet|capsules] [--no-cache] --json [--plot P.png]
    pgm sim demos --task tictactoe|toolbox|table-tennis --out F.npz [-n N] --seed S --json
    pgm sim play --task tictactoe --grammar G.txt --library L.json --policy P.json --games N --seed S --json [--record DIR]
    pgm sim play --task cleaning --policy P.json --board BOARD --json [--record DIR]

``collision-map`` JSON: ``collision_map`` (9×9 bools, [left field][right field], true =
collision), ``n_collisions``, ``margin`` (m), ``distances`` (9×9 m), ``method``, ``n_steps``,
``pybullet_checks``, ``cached``.  ``demos`` writes the .npz format of DESIGN.md (``demo_000``, ...)
plus ``boundaries_000``, ... (true interior boundaries), ``labels_json`` (a JSON string: one list
of primitive names per demo), ``dof_names_json`` and ``dt`` (:func:`pgm.sim.tasks.save_task_npz`;
the tasks are the registry's of kind ``demos``); it prints ``task``, ``out``,
``n_demos``, ``lengths``, ``n_dof``, ``labels``.  ``play`` executes the pipeline's files
(:func:`pgm.sim.play.tictactoe_from_files`: ``games``, ``counts`` win/draw/loss, ``exact``,
``p_value``, ``boards_match``, ``max_placement_error_m``, ``moves``;
:func:`pgm.sim.play.cleaning_from_files`: ``steps``, ``plan_steps``, ``contacts``,
``min_distance_m``, ``all_in_basket``).  This module also provides the simulation stage
of ``pgm demo``.
"""

from __future__ import annotations

from . import add_output_options, add_task_argument


def register(sub):
    p = sub.add_parser("sim", help="simulation: render scenes, collision map, demonstrations")
    actions = p.add_subparsers(dest="sim_command", metavar="ACTION", parser_class=type(p))
    actions.required = True

    r = actions.add_parser("render", help="render a scene to PNG (pybullet TinyRenderer)")
    r.add_argument("--task", required=True, choices=("tictactoe", "cleaning"), help="scene to render")
    r.add_argument("--out", required=True, metavar="P.png", help="output PNG file")
    r.add_argument("--width", type=int, default=640)
    r.add_argument("--height", type=int, default=480)
    r.add_argument("--board", default=None, metavar="B", help="9 characters x/o/. (row-major)")
    add_output_options(r, seed=False)
    r.set_defaults(run=run_render, human=lambda res: f"wrote {res['path']} ({res['width']}x{res['height']}, {res['distinct_colours']} colours)")

    c = actions.add_parser("collision-map", help="the bimanual cleaning cell's 9x9 collision map (Figure 5.8)")
    c.add_argument("--margin", type=float, default=None, metavar="M", help="distance in metres below which links collide (default 0.01)")
    c.add_argument("--steps", type=int, default=None, metavar="N", help="time steps per simultaneous reach (default 24)")
    c.add_argument("--method", default="exact", choices=("exact", "pybullet", "capsules"))
    c.add_argument("--no-cache", action="store_true", help="recompute instead of using $PGM_CACHE_DIR")
    add_output_options(c, seed=False, plot=True)
    c.set_defaults(run=run_collision_map, human=human_collision_map)

    d = actions.add_parser("demos", help="generate demonstrations with ground truth to an .npz file")
    add_task_argument(d, "demos", required=True, help="demonstration task")
    d.add_argument("--out", required=True, metavar="F.npz")
    d.add_argument("-n", type=int, default=None, metavar="N", help="number of demonstrations (default per task)")
    add_output_options(d, seed=True)
    d.set_defaults(run=run_demos, human=lambda res: f"wrote {res['n_demos']} demonstrations of {res['task']} to {res['out']}")
    _register_play(actions)
    return p


def _register_play(actions) -> None:
    g = actions.add_parser("play", help="execute a learned strategy: tic-tac-toe games or a cleaning plan")
    g.add_argument("--task", required=True, choices=("tictactoe", "cleaning"))
    g.add_argument("--grammar", metavar="G.txt", help="tictactoe: the turn grammar (pgm induce --out-grammar)")
    g.add_argument("--library", metavar="L.json", help="tictactoe: the primitive library (pgm segment --out-library)")
    g.add_argument("--policy", metavar="P.json", required=True, help="the strategy (pgm learn --out-policy)")
    g.add_argument("--keywords", default=None, metavar="NAME=KEY,...",
                   help="tictactoe: keyword of each targeted primitive (stone or field; default by name)")
    g.add_argument("--games", type=int, default=1, metavar="N", help="tictactoe: games to play (default 1)")
    g.add_argument("--board", default=None, metavar="B", help="cleaning: the board to clear (9 characters x/o/.)")
    g.add_argument("--record", default=None, metavar="DIR", help="write PNG frames of the run to DIR")
    add_output_options(g, seed=True)
    g.set_defaults(run=run_play, human=human_play)


def _keywords(text):
    if not text:
        return None
    from ..errors import ConfigError

    out = {}
    for part in filter(None, (t.strip() for t in text.split(","))):
        name, eq, key = part.partition("=")
        if not eq or not name.strip() or not key.strip():
            raise ConfigError(f"--keywords expects NAME=KEY[,NAME=KEY], got {part!r}")
        out[name.strip()] = key.strip()
    return out


def run_play(args) -> dict:
    from ..errors import ConfigError
    from pgm.sim import play

    if args.task == "tictactoe":
        if not (args.grammar and args.library):
            raise ConfigError("--task tictactoe needs --grammar and --library")
        return play.tictactoe_from_files(args.grammar, args.library, args.policy, games=args.games, seed=args.seed,
                                         record=args.record, keywords=_keywords(args.keywords))
    if not args.board:
        raise ConfigError("--task cleaning needs --board")
    return play.cleaning_from_files(args.policy, args.board, record=args.record)


def human_play(res: dict) -> str:
    if res["task"] == "tictactoe":
        c = res["counts"]
        return (f"{res['games']} game(s): {c['win']} won, {c['draw']} drawn, {c['loss']} lost (exact: {res['exact']}, "
                f"p = {res['p_value']}); boards match: {res['boards_match']}, "
                f"largest placement error {res['max_placement_error_m'] * 100:.2f} cm")
    return (f"board {res['board']}: {res['steps']} steps (plan {res['plan_steps']}), {res['contacts']} arm-arm "
            f"contacts, smallest distance {res['min_distance_m']} m, all markers in their baskets: {res['all_in_basket']}")


def run_render(args) -> dict:
    from pgm.sim.render import render_task

    kwargs = {"board": args.board} if args.board is not None else {}
    return render_task(args.task, args.out, args.width, args.height, **kwargs)


def run_collision_map(args) -> dict:
    from pgm.sim import collision

    margin = collision.DEFAULT_MARGIN if args.margin is None else args.margin
    steps = collision.DEFAULT_STEPS if args.steps is None else args.steps
    data = collision.collision_data(margin=margin, cache=not args.no_cache, method=args.method, n_steps=steps)
    if args.plot:
        import torch

        collision.plot_collision_map(torch.tensor(data["collision_map"]), args.plot)
        data = {**data, "plot": args.plot}
    return data


def human_collision_map(res: dict) -> str:
    rows = []
    for l in range(9):
        rows.append(f"left {l}: " + " ".join("X" if v else "." for v in res["collision_map"][l]))
    return f"{res['n_collisions']}/81 pairs collide (margin {res['margin']} m; X = collision, columns = right field)\n" + "\n".join(rows)


def run_demos(args) -> dict:
    from pgm.sim.tasks import load_demo_task, save_task_npz

    task = load_demo_task(args.task, args.seed, args.n)
    save_task_npz(task, args.out)
    return {"task": task.name, "out": args.out, "n_demos": len(task.demos),
            "lengths": [int(x.shape[0]) for x in task.demos], "n_dof": int(task.demos[0].shape[1]),
            "dt": task.dt, "labels": task.true_labels}


def demo_stage(ctx) -> dict:
    """Simulation stage of ``pgm demo``: tic-tac-toe demonstrations with ground truth, rendered
    scenes (tic-tac-toe table, bimanual cleaning cell) and the cleaning collision map."""
    import torch

    from pgm.sim import collision, render
    from pgm.sim.tasks import load_demo_task, save_task_npz

    quick = ctx.quick
    task = load_demo_task("tictactoe", seed=ctx.seed, n=4 if quick else None)
    ctx.shared["tictactoe_demos"] = task
    save_task_npz(task, ctx.path("sim/tictactoe_demos.npz"))
    size = (320, 240) if quick else (640, 480)
    ttt = render.render_task("tictactoe", ctx.path("sim_tictactoe.png"), *size)
    cell = render.render_task("cleaning", ctx.path("sim_cleaning.png"), *size)
    data = collision.collision_data(n_steps=8 if quick else collision.DEFAULT_STEPS)
    collision.plot_collision_map(torch.tensor(data["collision_map"]), ctx.path("sim_collision_map.png"))
    ctx.shared["collision_map"] = torch.tensor(data["collision_map"])
    lengths = [int(x.shape[0]) for x in task.demos]
    return {
        "tictactoe_demos": len(task.demos),
        "tictactoe_sequences": len({tuple(l) for l in task.true_labels}),
        "mean_demo_seconds": round(sum(lengths) / len(lengths) * task.dt, 2),
        "collision_pairs": f"{data['n_collisions']}/81 (margin {data['margin']} m, {data['n_steps']} steps)",
        "rendered_colours": {"tictactoe": ttt["distinct_colours"], "cleaning": cell["distinct_colours"]},
    }
