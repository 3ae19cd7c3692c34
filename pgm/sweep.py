"""Sweeps: one ``pgm`` command over a grid of seeds × parameters × tasks, run as Ray tasks.

A sweep is a command (``learn``, ``induce``, ``segment``, ``sample``, ...), fixed options, and a
grid of option values; every combination of the grid is a *cell*, which runs exactly as
``pgm COMMAND --opt value ... --json`` would (in-process, through :func:`pgm.cli.main`).
Written as TOML (see ``sweeps/`` and ``docs/sweeps.md``)::

    command = "learn"
    name = "tictactoe"
    [options]                 # the same for every cell
    task = "tictactoe"
    iterations = 40
    [grid]                    # one cell per combination
    seed = {range = [0, 25]}  # or a list: [0, 1, 2]
    method = ["npg", "reinforce"]
    [metrics]                 # summarised numbers: name = dotted path into the command's JSON
    "exact return" = "evaluation.expected_return"

Results stream into one JSON Lines file, one record per finished cell, rewritten atomically after
each (a killed sweep leaves a valid file); a rerun skips the cells already finished and retries
the failed ones.  :func:`summarize` gives mean ± std of each metric over the seeds of each cell
of the other grid keys (``group_by``), :func:`summary_markdown` the table, :func:`plot_sweep` the
figure.  Ray (the ``sweep`` extra) is imported only when a sweep runs on it; ``serial=True`` runs
the cells one by one in this process without it.
"""

from __future__ import annotations

import contextlib
import io
import itertools
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from .errors import ConfigError, FileFormatError
from .io import atomic_write_figure, atomic_write_text, check_output_path

_TOP_KEYS = {"command", "name", "options", "grid", "metrics", "positional", "group_by", "description"}
_SCALAR = (str, int, float, bool)
_NOT_COMMANDS = {"sweep"}


def _option_flag(name: str) -> str:
    name = str(name)
    if name.startswith("-"):
        return name
    return ("-" if len(name) == 1 else "--") + name.replace("_", "-")


def _option_argv(name: str, value) -> list[str]:
    flag = _option_flag(name)
    if value is True:
        return [flag]
    if value is False or value is None:
        return []
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"option {name!r}: {value!r} is not a finite number")
    return [flag, str(value)]


@dataclass(frozen=True)
class Cell:
    """One grid point: its parameters (grid keys in order), argv and a stable key."""

    params: dict
    argv: tuple
    key: str


@dataclass
class Sweep:
    """A command, fixed options and a grid (see the module docstring)."""

    command: str
    grid: dict
    options: dict = field(default_factory=dict)
    positional: list = field(default_factory=list)
    metrics: dict = field(default_factory=dict)
    group_by: list | None = None
    name: str = "sweep"

    def __post_init__(self):
        if not isinstance(self.command, str) or not self.command:
            raise ConfigError("a sweep needs 'command', the pgm subcommand each cell runs")
        if self.command in _NOT_COMMANDS:
            raise ConfigError(f"a sweep cannot run 'pgm {self.command}'")
        if not isinstance(self.grid, dict) or not self.grid:
            raise ConfigError("a sweep needs a non-empty [grid] of option = [values]")
        grid = {}
        for k, v in self.grid.items():
            grid[str(k)] = _grid_values(k, v)
        self.grid = grid
        for k, v in self.options.items():
            if not isinstance(v, _SCALAR):
                raise ConfigError(f"option {k!r} must be a string, number or boolean, got {v!r}")
            if k in grid:
                raise ConfigError(f"{k!r} is both a fixed option and a grid key")
        if not all(isinstance(p, _SCALAR) and not isinstance(p, bool) for p in self.positional):
            raise ConfigError("'positional' must be a list of strings or numbers")
        for name, path in self.metrics.items():
            if not isinstance(path, str) or not path:
                raise ConfigError(f"metric {name!r} must be a dotted path into the result, got {path!r}")
        if self.group_by is None:
            self.group_by = [k for k in grid if k != "seed"]
        unknown = [g for g in self.group_by if g not in grid]
        if unknown:
            raise ConfigError(f"group_by names {unknown[0]!r}, which is not a grid key")

    @classmethod
    def from_dict(cls, d: dict, *, source: str | None = None) -> "Sweep":
        where = f"{source}: " if source else ""
        if not isinstance(d, dict):
            raise ConfigError(f"{where}a sweep is a table")
        extra = sorted(set(d) - _TOP_KEYS)
        if extra:
            raise ConfigError(f"{where}unknown key {extra[0]!r} (known: {', '.join(sorted(_TOP_KEYS))})")
        for key in ("options", "grid", "metrics"):
            if key in d and not isinstance(d[key], dict):
                raise ConfigError(f"{where}[{key}] must be a table")
        try:
            return cls(command=d.get("command"), grid=dict(d.get("grid") or {}), options=dict(d.get("options") or {}),
                       positional=list(d.get("positional") or []), metrics=dict(d.get("metrics") or {}),
                       group_by=d.get("group_by"), name=str(d.get("name") or (Path(source).stem if source else "sweep")))
        except ConfigError as exc:
            raise ConfigError(f"{where}{exc}") from None

    @classmethod
    def from_toml(cls, path) -> "Sweep":
        try:
            import tomllib
        except ModuleNotFoundError:  # Python 3.10
            import tomli as tomllib
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise FileFormatError(path, "no such file") from None
        except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise FileFormatError(path, f"not a TOML sweep file ({exc})") from None
        return cls.from_dict(data, source=str(path))

    def cells(self) -> list[Cell]:
        """Every grid combination, seeds varying fastest."""
        keys = list(self.grid)
        order = [k for k in keys if k != "seed"] + (["seed"] if "seed" in self.grid else [])
        fixed = [a for k, v in self.options.items() for a in _option_argv(k, v)]
        out = []
        for values in itertools.product(*(self.grid[k] for k in order)):
            params = {k: v for k, v in zip(order, values)}
            params = {k: params[k] for k in keys}
            argv = [self.command, *map(str, self.positional), *fixed]
            for k in keys:
                argv += _option_argv(k, params[k])
            argv.append("--json")
            key = json.dumps({"command": self.command, "positional": self.positional, "options": self.options,
                              "params": params}, sort_keys=True)
            out.append(Cell(params, tuple(argv), key))
        return out

    def check(self) -> None:
        """Parse every cell's argv with the command's parser (a bad option fails before any run)."""
        from .cli import CliError, build_parser

        parser = build_parser()
        for cell in self.cells():
            try:
                parser.parse_args(list(cell.argv))
            except CliError as exc:
                raise ConfigError(f"sweep cell {cell.params}: {exc}") from None


def _grid_values(key, value) -> list:
    if isinstance(value, dict):
        if set(value) != {"range"} or not isinstance(value["range"], list) or len(value["range"]) not in (2, 3) \
                or not all(isinstance(x, int) and not isinstance(x, bool) for x in value["range"]):
            raise ConfigError(f"grid {key!r}: a range is {{range = [start, stop]}} or [start, stop, step] of integers")
        values = list(range(*value["range"]))
    elif isinstance(value, list):
        values = value
    else:
        values = [value]
    if not values:
        raise ConfigError(f"grid {key!r} has no values")
    for v in values:
        if not isinstance(v, _SCALAR):
            raise ConfigError(f"grid {key!r}: {v!r} is not a string, number or boolean")
    if len({json.dumps(v) for v in values}) != len(values):
        raise ConfigError(f"grid {key!r} repeats a value")
    return values


# -- running one cell ------------------------------------------------------------------------

def run_cell(argv, cwd: str | None = None) -> dict:
    """Run ``pgm ARGV`` in this process, as the command line would; returns the record's status,
    result (the command's JSON) or error (its one-line message), and wall seconds."""
    from .cli import main
    from .progress import progress_setting

    out, err = io.StringIO(), io.StringIO()
    old = os.getcwd()
    start = time.perf_counter()
    try:
        if cwd and os.path.isdir(cwd):
            os.chdir(cwd)
        # main() sets the process-wide progress switch for its --json; restore it afterwards
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), progress_setting(False):
            code = main(list(argv))
    except Exception as exc:  # a bug in the command: keep the sweep going, record it
        return {"status": "error", "error": f"{type(exc).__name__}: {exc}", "seconds": time.perf_counter() - start}
    finally:
        os.chdir(old)
    seconds = time.perf_counter() - start
    if code != 0:
        lines = err.getvalue().strip().splitlines()
        return {"status": "error", "exit_code": code, "error": lines[-1] if lines else f"exit code {code}",
                "seconds": seconds}
    try:
        return {"status": "ok", "result": json.loads(out.getvalue()), "seconds": seconds}
    except json.JSONDecodeError:
        return {"status": "error", "error": "the command printed no JSON object", "seconds": seconds}


def _ray_cell(argv, cwd):
    """The Ray task: one cell on one thread (the cells are the parallelism)."""
    import torch

    torch.set_num_threads(1)
    os.environ.setdefault("PGM_PROGRESS", "0")
    return run_cell(argv, cwd)


# -- the results file ------------------------------------------------------------------------

class ResultsFile:
    """A JSON Lines file of cell records, rewritten atomically after each append."""

    def __init__(self, path):
        check_output_path(path)
        self.path = Path(path)
        self.records: list[dict] = []
        if self.path.exists():
            text = self.path.read_text(encoding="utf-8")
            for i, line in enumerate(text.splitlines(), start=1):
                if not line.strip():
                    continue
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError as exc:
                    raise FileFormatError(self.path, f"line {i} is not JSON ({exc.msg})") from None
                if not isinstance(rec, dict) or "key" not in rec or "status" not in rec:
                    raise FileFormatError(self.path, f"line {i} is not a sweep record")
                self.records.append(rec)

    def finished(self) -> set:
        return {r["key"] for r in self.records if r["status"] == "ok"}

    def append(self, record: dict) -> None:
        self.records = [r for r in self.records if r["key"] != record["key"]] + [record]
        atomic_write_text(self.path, "".join(json.dumps(r, allow_nan=False, sort_keys=True) + "\n"
                                             for r in self.records))


def _clean(obj):
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_clean(v) for v in obj]
    return obj


@dataclass
class SweepRun:
    """What :func:`run_sweep` did: the records of this sweep's cells (in grid order) and counts."""

    sweep: Sweep
    path: Path
    records: list
    ran: int
    skipped: int

    @property
    def failed(self) -> list:
        return [r for r in self.records if r["status"] != "ok"]

    def summary(self) -> list[dict]:
        return summarize(self.sweep, self.records)


def _import_ray():
    try:
        import ray
    except ModuleNotFoundError as exc:
        if exc.name != "ray":
            raise
        raise ConfigError("pgm sweep runs its cells as Ray tasks and Ray is not installed: "
                          "pip install -e \".[sweep]\" (or run the cells one by one with --serial)") from None
    return ray


def run_sweep(sweep: Sweep, out, *, address: str | None = None, workers: int | None = None,
              serial: bool = False) -> SweepRun:
    """Run the cells not yet finished in ``out`` (JSON Lines) and return all of this sweep's records.

    ``address=None`` starts an embedded local Ray with ``workers`` CPUs (default: all) and shuts
    it down at the end; ``address="auto"`` or ``"ray://host:10001"`` joins an existing cluster
    (every node must have pgm installed).  ``serial=True`` needs no Ray."""
    from .progress import progress

    if workers is not None and workers < 1:
        raise ConfigError(f"--workers must be at least 1, got {workers}")
    sweep.check()
    results = ResultsFile(out)
    cells = sweep.cells()
    done = results.finished()
    todo = [c for c in cells if c.key not in done]
    cwd = os.getcwd()

    def record(cell, rec):
        return _clean({"key": cell.key, "cell": cell.params, "argv": list(cell.argv), **rec})

    bar = progress(total=len(todo), desc=f"sweep {sweep.name}")
    if serial or not todo:
        for cell in todo:
            results.append(record(cell, run_cell(cell.argv, cwd)))
            bar.update()
    else:
        _run_on_ray(_import_ray(), todo, cwd, results, record, bar, address, workers)
    bar.close()
    by_key = {r["key"]: r for r in results.records}
    return SweepRun(sweep, results.path, [by_key[c.key] for c in cells if c.key in by_key],
                    ran=len(todo), skipped=len(cells) - len(todo))


def _run_on_ray(ray, todo, cwd, results, record, bar, address, workers):
    started = not ray.is_initialized()
    if started:
        kwargs = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
        if address is None:
            kwargs.update(num_cpus=workers or os.cpu_count() or 1, object_store_memory=128 * 1024 ** 2)
        ray.init(address=address, **kwargs)
    try:
        task = ray.remote(num_cpus=1)(_ray_cell)
        pending = {task.remote(list(c.argv), cwd): c for c in todo}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                cell = pending.pop(ref)
                try:
                    rec = ray.get(ref)
                except Exception as exc:  # the worker died, or Ray could not run the task
                    rec = {"status": "error", "error": f"{type(exc).__name__}: {str(exc).splitlines()[0]}"}
                results.append(record(cell, rec))
                bar.update()
    finally:
        if started:
            ray.shutdown()


# -- summary ----------------------------------------------------------------------------------

def _lookup(result, path: str):
    node = result
    for part in path.split("."):
        if isinstance(node, dict) and part in node:
            node = node[part]
        elif isinstance(node, list) and part.lstrip("-").isdigit() and -len(node) <= int(part) < len(node):
            node = node[int(part)]
        else:
            return None
    if isinstance(node, bool) or not isinstance(node, (int, float)):
        return None
    return float(node)


def _default_metrics(sweep: Sweep, records) -> dict:
    """Numeric leaves (not in lists) of the first result, minus echoed settings."""
    skip = set(sweep.grid) | set(sweep.options) | {"seed"}
    skip |= {k.replace("-", "_") for k in skip}
    first = next((r["result"] for r in records if r["status"] == "ok"), {})
    found = {}

    def walk(node, prefix):
        for k, v in node.items():
            path = f"{prefix}{k}"
            if isinstance(v, dict):
                walk(v, path + ".")
            elif isinstance(v, (int, float)) and not isinstance(v, bool) and k not in skip:
                found[path] = path

    if isinstance(first, dict):
        walk(first, "")
    return found


def summarize(sweep: Sweep, records) -> list[dict]:
    """One row per cell of ``sweep.group_by``: its parameters, the number of finished seeds and,
    per metric, mean and standard deviation (ddof 1; None with one value) over them."""
    metrics = sweep.metrics or _default_metrics(sweep, records)
    groups: dict[str, dict] = {}
    for r in records:
        if r["status"] != "ok":
            continue
        params = {g: r["cell"][g] for g in sweep.group_by}
        row = groups.setdefault(json.dumps(params, sort_keys=True), {"params": params, "values": {}})
        for name, path in metrics.items():
            value = _lookup(r["result"], path)
            if value is not None and math.isfinite(value):
                row["values"].setdefault(name, []).append(value)
    rows = []
    for g in groups.values():
        stats = {}
        for name in metrics:
            vals = g["values"].get(name, [])
            n = len(vals)
            mean = math.fsum(vals) / n if n else None
            std = math.sqrt(math.fsum((v - mean) ** 2 for v in vals) / (n - 1)) if n > 1 else None
            stats[name] = {"mean": mean, "std": std, "n": n}
        rows.append({**g["params"], "metrics": stats})
    return rows


def _fmt(x) -> str:
    if x is None:
        return "–"
    return f"{x:.4g}"


def summary_markdown(sweep: Sweep, rows) -> str:
    """The summary as a Markdown table: one row per cell, ``mean ± std (n)`` per metric."""
    def esc(text) -> str:
        return str(text).replace("|", "\\|")

    names = list(rows[0]["metrics"]) if rows else []
    head = [*sweep.group_by, *names]
    lines = ["| " + " | ".join(map(esc, head or ["(all)"])) + " |", "|" + "---|" * max(len(head), 1)]
    for row in rows:
        cells = [esc(row[g]) for g in sweep.group_by]
        for name in names:
            s = row["metrics"][name]
            cells.append(f"{_fmt(s['mean'])} ± {_fmt(s['std'])} (n={s['n']})")
        lines.append("| " + " | ".join(cells or ["–"]) + " |")
    return "\n".join(lines) + "\n"


def plot_sweep(sweep: Sweep, rows, path) -> None:
    """One panel per metric: mean ± std (error bars) of every cell."""
    from matplotlib.figure import Figure

    names = list(rows[0]["metrics"]) if rows else []
    if not names:
        raise ConfigError("the sweep has no finished cell with a numeric metric to plot")
    fig = Figure(figsize=(max(4.0, 1.0 + 0.6 * len(rows)), 2.6 * len(names)), layout="constrained")
    labels = [", ".join(f"{row[g]}" for g in sweep.group_by) or "all" for row in rows]
    for i, name in enumerate(names):
        ax = fig.add_subplot(len(names), 1, i + 1)
        means = [row["metrics"][name]["mean"] for row in rows]
        stds = [row["metrics"][name]["std"] or 0.0 for row in rows]
        xs = range(len(rows))
        ax.errorbar(xs, [m if m is not None else float("nan") for m in means], yerr=stds, fmt="o", capsize=4)
        ax.set_xticks(list(xs), labels, rotation=30 if len(rows) > 4 else 0, ha="right" if len(rows) > 4 else "center")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    fig.suptitle(f"{sweep.name}: mean ± std over {', '.join(k for k in sweep.grid if k not in sweep.group_by) or 'cells'}")
    atomic_write_figure(fig, path, dpi=90)


def sweep_from_flags(command: str, grid: list[str], options: list[str], metrics: list[str], name: str = "sweep") -> Sweep:
    """A :class:`Sweep` from ``KEY=V1,V2`` grid strings (``a..b`` an integer range, stop excluded),
    ``KEY=VALUE`` options and ``NAME=PATH`` metrics, as ``pgm sweep --command ...`` takes them."""

    def pairs(items, what):
        out = {}
        for item in items:
            key, sep, value = item.partition("=")
            if not sep or not key:
                raise ConfigError(f"{what} expects KEY=VALUE, got {item!r}")
            out[key] = value
        return out

    def parse_values(text):
        if ".." in text and all(p.strip().lstrip("-").isdigit() for p in text.split("..", 1)):
            a, b = (int(p) for p in text.split("..", 1))
            return {"range": [a, b]}
        return [_scalar(v) for v in text.split(",")]

    g = {k: parse_values(v) for k, v in pairs(grid, "--grid").items()}
    return Sweep(command=command, grid=g, options={k: _scalar(v) for k, v in pairs(options, "--set").items()},
                 metrics=pairs(metrics, "--metric"), name=name)


def _scalar(text: str):
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


__all__ = ["Sweep", "Cell", "SweepRun", "ResultsFile", "run_sweep", "run_cell", "summarize",
           "summary_markdown", "plot_sweep", "sweep_from_flags"]
