"""The ``pgm`` command line.

One subcommand per capability; each lives in its own module under ``pgm.cli`` and provides

* ``register(subparsers)`` — add its parser (``parser.set_defaults(run=run)``),
* ``run(args) -> dict`` — do the work and return the JSON-able result,
* optionally ``human(result) -> str`` — the text shown without ``--json``,
* optionally ``demo_stage(ctx)`` — its part of ``pgm demo`` (see :mod:`pgm.cli.demo`).

Contract: with ``--json`` exactly one JSON object is printed on stdout and nothing else goes
there; progress goes to stderr.  Every expected bad input raises :class:`pgm.errors.PgmError`,
which becomes one line on stderr and exit code 2 — never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys

from ..errors import PgmError

# Subcommand modules, in the order ``pgm --help`` lists them.  A module that is not present
# in this checkout is skipped.
COMMAND_MODULES = (
    "pgm.cli.parse",
    "pgm.cli.sample",
    "pgm.cli.fit",
    "pgm.cli.segment",
    "pgm.cli.induce",
    "pgm.cli.learn",
    "pgm.cli.sim",
    "pgm.cli.produce",
    "pgm.cli.demo",
    "pgm.cli.sweep",
)


class CliError(PgmError):
    """A usage error found by the argument parser."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit code 2
        raise CliError(f"{self.prog}: {message}")


SEED_MAX = 2 ** 32 - 1


def seed_value(text: str) -> int:
    """The one seed rule of every command: an integer 0 <= seed <= 2**32 - 1 (what numpy,
    torch and Pyro all accept unchanged); anything else is a usage error (exit 2)."""
    try:
        seed = int(str(text).strip(), 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seed must be an integer, got {text!r}") from None
    if not 0 <= seed <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"--seed must be between 0 and 2**32 - 1 = {SEED_MAX}, got {seed}")
    return seed


def plot_path(text: str) -> str:
    """A ``--plot`` file name: a known figure extension and a writable regular-file target
    (checked before any work is done)."""
    from ..io import check_figure_path

    try:
        check_figure_path(text)
    except PgmError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def output_path(text: str) -> str:
    """An ``--out`` file name whose target is a regular file or does not exist yet."""
    from ..io import check_output_path

    try:
        check_output_path(text)
    except PgmError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def add_output_options(parser: argparse.ArgumentParser, *, seed: bool = True, plot: bool = False) -> None:
    """The options every subcommand shares: ``--json``, ``--progress`` and optionally ``--seed``/``--plot``."""
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    parser.add_argument("--progress", action="store_true", help="show progress bars on stderr even with --json")
    if seed:
        parser.add_argument("--seed", type=seed_value, default=0, help=f"random seed, 0 to {SEED_MAX} (default 0)")
    if plot:
        parser.add_argument("--plot", metavar="P.png", type=plot_path, default=None,
                            help="write a figure to this file (.png, .pdf, .svg, ...)")


def add_task_argument(parser, kind: str, *, required: bool = False, help: str = "built-in task"):
    """``--task NAME`` with the names of the registry's tasks of ``kind`` (:mod:`pgm.sim.tasks`)
    as its choices; an unknown name is reported with the registry's message."""
    from pgm.sim import tasks

    def task_name(text: str) -> str:
        try:
            return tasks.get(text, kind).name
        except PgmError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    names = tasks.names(kind)
    parser.add_argument("--task", required=required, type=task_name, choices=names,
                        help=f"{help}: {', '.join(names)}")


def _import_optional(name: str):
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name == name:
            return None
        raise


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

    parser = _Parser(prog="pgm", description="Parsing motion and composing behaviour (ProMPs, grammars, RL).")
    parser.add_argument("--version", action="version", version=f"pgm {__version__}")
    parser.add_argument("--memory-budget", metavar="SIZE", default=None,
                        help="refuse requests estimated to need more memory (default 2G or $PGM_MEMORY_BUDGET)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMAND_MODULES:
        module = _import_optional(name)
        if module is not None:
            module.register(sub)
    return parser


def _jsonable(obj):
    """Replace non-finite floats by None so the output is strict JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if hasattr(obj, "to_dict"):      # pgm.history.History / Record
        return _jsonable(obj.to_dict())
    if hasattr(obj, "tolist"):
        return _jsonable(obj.tolist())
    return obj


def dumps(obj) -> str:
    return json.dumps(_jsonable(obj), allow_nan=False)


def main(argv=None) -> int:
    from ..budget import set_budget

    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        parser = build_parser()
        if "--json" in argv and any(a in ("-h", "--help", "--version") for a in argv):
            return _json_help(parser, argv)
        args = parser.parse_args(argv)
        set_budget(args.memory_budget)
        if getattr(args, "command", None) is None:
            parser.print_help(sys.stderr)
            return 2
        as_json = getattr(args, "json", False)
        from ..heartbeat import heartbeat

        with _progress_for(args, as_json), heartbeat(f"pgm {args.command}", as_json and not args.progress):
            _print_result(args, args.run(args), as_json)
        return 0
    except PgmError as exc:
        sys.stderr.write(f"pgm: error: {_one_line(str(exc))}\n")
        return 2
    except (OSError, json.JSONDecodeError) as exc:
        sys.stderr.write(f"pgm: error: {_one_line(str(exc))}\n")
        return 2
    except MemoryError:
        sys.stderr.write("pgm: error: out of memory (lower the request's sizes; see PGM_MEMORY_BUDGET)\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("pgm: interrupted\n")
        return 130
    finally:
        set_budget(None)


JSON_PROGRESS_INTERVAL = 60.0
"""Under ``--json`` (without ``--progress``) a loop still reports, but only once a minute, so a
long run is never silent (quick runs print nothing on stderr)."""


def _progress_for(args, as_json: bool):
    """The progress setting of one command (restored afterwards): on with ``--progress``,
    automatic otherwise, and under ``--json`` automatic with a line at most once a minute."""
    from ..progress import progress_setting

    if getattr(args, "progress", False):
        return progress_setting(True)
    if as_json:
        return progress_setting(None, interval=JSON_PROGRESS_INTERVAL)
    return progress_setting(None)


def _print_result(args, result, as_json: bool) -> None:
    if as_json:
        sys.stdout.write(dumps(result if result is not None else {}) + "\n")
    else:
        human = getattr(args, "human", None)
        if human is not None and result is not None:
            text = human(result)
        elif result is not None:
            text = json.dumps(_jsonable(result), indent=2)
        else:
            text = ""
        if text:
            sys.stdout.write(text.rstrip("\n") + "\n")
    sys.stdout.flush()


def _json_help(parser, argv) -> int:
    """``--help --json`` / ``--version --json``: the text as one JSON object on stdout."""
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        try:
            parser.parse_args(argv)
        except SystemExit:
            pass
    key = "version" if "--version" in argv and not any(a in ("-h", "--help") for a in argv) else "help"
    sys.stdout.write(dumps({key: buf.getvalue()}) + "\n")
    sys.stdout.flush()
    return 0


def _one_line(text: str) -> str:
    return " ".join(text.split())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
