"""``pgm sweep CONFIG.toml``: one pgm command over a grid of seeds × parameters × tasks, on Ray.

    pgm sweep sweeps/tictactoe.toml [--out R.jsonl] [--address auto] [--workers N] [--serial]
                                    [--summary S.md] [--plot P.png] [--json]
    pgm sweep --command learn --grid seed=0..25 --grid method=npg,reinforce \\
              --set task=anbn --set iterations=30 --metric "E r=learned.expected_reward"

Each cell runs exactly as ``pgm COMMAND ... --json`` would; records stream into one JSON Lines
file (default: the config's name with ``.jsonl``) as cells finish, a rerun skips finished cells,
and the end prints the summary table (mean ± std over seeds per cell).  The work is
:func:`pgm.sweep.run_sweep`; see docs/sweeps.md.
"""

from __future__ import annotations

from . import add_output_options


def register(sub):
    p = sub.add_parser("sweep", help="run a pgm command over a grid of seeds and parameters (Ray)")
    p.add_argument("config", metavar="CONFIG.toml", nargs="?", default=None, help="sweep file (see docs/sweeps.md)")
    p.add_argument("--command", dest="sweep_command", default=None, help="without a config: the pgm subcommand to sweep")
    p.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2|A..B", help="a grid axis (repeatable)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a fixed option (repeatable)")
    p.add_argument("--metric", action="append", default=[], metavar="NAME=PATH", help="a summarised number (repeatable)")
    p.add_argument("--out", default=None, metavar="R.jsonl", help="JSON Lines results file (default NAME.jsonl)")
    p.add_argument("--address", default=None, help="an existing Ray cluster ('auto', 'ray://host:10001'); default: local Ray")
    p.add_argument("--workers", type=int, default=None, metavar="N", help="local Ray CPUs (default: all)")
    p.add_argument("--serial", action="store_true", help="run the cells one by one in this process (no Ray)")
    p.add_argument("--summary", default=None, metavar="S.md", help="also write the summary table to this file")
    add_output_options(p, seed=False, plot=True)
    p.set_defaults(run=run, human=human)
    return p


def _load(args):
    from ..errors import ConfigError
    from ..sweep import Sweep, sweep_from_flags

    if args.config is not None:
        if args.sweep_command or args.grid or args.set or args.metric:
            raise ConfigError("give either CONFIG.toml or --command/--grid/--set/--metric, not both")
        return Sweep.from_toml(args.config)
    if not args.sweep_command:
        raise ConfigError("give a sweep file CONFIG.toml or --command with at least one --grid")
    return sweep_from_flags(args.sweep_command, args.grid, args.set, args.metric, name=args.sweep_command)


def run(args) -> dict:
    from ..io import atomic_write_text, check_figure_path
    from ..sweep import plot_sweep, run_sweep, summary_markdown

    sweep = _load(args)
    if args.plot:
        check_figure_path(args.plot)
    done = run_sweep(sweep, args.out or f"{sweep.name}.jsonl", address=args.address, workers=args.workers,
                     serial=args.serial)
    rows = done.summary()
    table = summary_markdown(sweep, rows)
    if args.summary:
        atomic_write_text(args.summary, table)
    if args.plot and rows:
        plot_sweep(sweep, rows, args.plot)
    return {"name": sweep.name, "out": str(done.path), "cells": len(done.records), "ran": done.ran,
            "skipped": done.skipped, "failed": [{"cell": r["cell"], "error": r.get("error")} for r in done.failed],
            "summary": rows, "table": table}


def human(result: dict) -> str:
    head = (f"{result['name']}: {result['cells']} cells ({result['ran']} run, {result['skipped']} already "
            f"finished, {len(result['failed'])} failed) -> {result['out']}")
    fails = [f"  failed {f['cell']}: {f['error']}" for f in result["failed"][:5]]
    return "\n".join([head, *fails, "", result["table"]])
