"""``pgm produce``: primitive sequences from an attribute grammar (thesis §4.6).

* ``pgm produce --task tictactoe (--field F | --target field=x,y,z) [--stone near|far |
  --target stone=x,y,z] [--seed S] --json [--plot P.png] [--out traj.npz] [--execute]`` —
  GR 4.1 on the simulated Panda (:func:`pgm.sim.placement.produce_tictactoe`) → ``sequence``,
  ``tree``, ``producible``, ``message``, ``max_jump``, ``targets``; with ``--execute``
  ``placed_field`` and ``placement_error_m`` from pybullet.
* ``pgm produce --grammar G.txt --library L.json --keywords NAME=KEY,... --target KEY=v,v,...
  [--start v,v,...]`` — any grammar and named library (:func:`pgm.sim.placement.produce_from_files`).
* ``pgm produce --builtin anbncn|depth -n N --seed S --json`` → ``samples``
  (:func:`pgm.models.attributes.sample_builtin`).

An unknown keyword, a target of the wrong dimension or with NaN, a primitive absent from the
library: one line on stderr, exit code 2.  An unproducible target is not an error:
``producible`` is false and ``message`` names the target.
"""

from __future__ import annotations

from . import add_output_options


def register(sub):
    p = sub.add_parser("produce", help="produce primitive sequences from an attribute grammar (§4.6)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--task", choices=("tictactoe",), help="built-in task: tictactoe (GR 4.1 on the Panda)")
    src.add_argument("--builtin", choices=("anbncn", "depth"), help="built-in attribute grammar to sample")
    src.add_argument("--grammar", metavar="G.txt", help="a grammar over the library's primitives")
    p.add_argument("--library", metavar="L.json", help="primitive library (with --grammar)")
    p.add_argument("--keywords", action="append", default=[], metavar="NAME=KEY,...",
                   help="keywords of terminals, e.g. pick_near=stone,place_left=field (with --grammar)")
    p.add_argument("--target", action="append", default=[], metavar="KEY=v,v,...", help="a target point (repeatable)")
    p.add_argument("--field", type=int, metavar="F", help="tictactoe: the field 0..8 to play")
    p.add_argument("--stone", choices=("near", "far"), help="tictactoe: the stone supply (default near)")
    p.add_argument("--start", metavar="v,v,...", help="--grammar: the current state (default: none)")
    p.add_argument("-n", type=int, default=10, metavar="N", help="--builtin: number of samples (default 10)")
    p.add_argument("--max-depth", type=int, default=None, metavar="M", help="--builtin depth: max_depth (default 3)")
    p.add_argument("--out", metavar="traj.npz", help="write the trajectory (demonstrations .npz format)")
    p.add_argument("--execute", action="store_true", help="tictactoe: run the turn in pybullet")
    add_output_options(p, seed=True, plot=True)
    p.set_defaults(run=run, human=human)
    return p


def _numbers(text: str, what: str) -> list[float]:
    from ..errors import ConfigError

    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise ConfigError(f"{what} must be comma-separated numbers, got {text!r}") from None


def _targets(specs) -> dict:
    from ..errors import ConfigError

    out: dict = {}
    for spec in specs:
        key, sep, values = spec.partition("=")
        if not sep or not key or not values:
            raise ConfigError(f"--target must look like KEY=x,y,z, got {spec!r}")
        out.setdefault(key, []).append(_numbers(values, f"--target {key}"))
    return {k: v[0] if len(v) == 1 else v for k, v in out.items()}


def _keywords(specs) -> dict:
    from ..errors import ConfigError

    out: dict = {}
    for spec in ",".join(specs).split(",") if specs else []:
        name, sep, key = spec.partition("=")
        if not sep or not name or not key:
            raise ConfigError(f"--keywords must look like NAME=KEY,NAME=KEY, got {spec!r}")
        out.setdefault(name, []).append(key)
    return out


def _check_combination(args) -> None:
    from ..errors import ConfigError

    if args.task is None and (args.field is not None or args.stone is not None or args.execute):
        raise ConfigError("--field, --stone and --execute belong to --task tictactoe")
    if args.grammar is None and (args.library or args.keywords or args.start):
        raise ConfigError("--library, --keywords and --start belong to --grammar")
    if args.builtin is not None and (args.target or args.out):
        raise ConfigError("--builtin samples sentences; it takes no --target or --out")
    if args.grammar is not None and not args.library:
        raise ConfigError("--grammar needs --library L.json")


def run(args) -> dict:
    _check_combination(args)
    if args.builtin is not None:
        from pgm.models.attributes import sample_builtin

        attrs = {} if args.max_depth is None else {"max_depth": args.max_depth}
        result = sample_builtin(args.builtin, args.n, args.seed, attrs)
        trees = result.pop("trees")
        if args.plot and trees and trees[0] is not None:
            from ..plots import plot_attributed_tree

            plot_attributed_tree(trees[0], args.plot, title=f"{args.builtin}: first sample")
        return result
    targets = _targets(args.target)
    if args.task == "tictactoe":
        from pgm.sim.placement import produce_tictactoe

        return produce_tictactoe(args.field, targets, args.stone, seed=args.seed, execute=args.execute,
                                 out=args.out, plot=args.plot)
    from pgm.sim.placement import produce_from_files

    start = None if args.start is None else _numbers(args.start, "--start")
    return produce_from_files(args.grammar, args.library, _keywords(args.keywords), targets, start=start,
                              seed=args.seed, out=args.out, plot=args.plot)


def human(result: dict) -> str:
    if "samples" in result:
        return "\n".join(" ".join(s["sentence"]) if s else "(unproducible)" for s in result["samples"])
    if not result["producible"]:
        return f"not producible: {result['message']}"
    line = " ".join(result["sequence"]) + f"   (max jump {result['max_jump']:.2g})"
    if result.get("placed_field") is not None or "placement_error_m" in result:
        line += f"\nplaced on field {result.get('placed_field')}, error {result.get('placement_error_m')} m"
    return line
