"""``pgm demo``: the pipeline on built-in simulated data, written to a report folder.

The stages (:mod:`pgm.cli.demo_pipeline`) are the command line's own chain: simulated
demonstrations → ``pgm segment --out-library --out-sequences`` → ``pgm induce --library
--out-grammar`` → attributed turns → ``pgm learn --out-policy`` → ``pgm sim play``; each writes
its real files into ``report/files/`` and the next reads them back.  Two side stages follow
(ProMPs on LASA handwriting, grammar sampling/parsing/inside-outside).  Every stage prints one
progress line on stderr (also when it is not a terminal).  The report folder gets
``summary.json`` (every stage's figures) and ``summary.md`` (one table per stage, units in the
row names, the figures and rendered frames shown).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from . import _import_optional, add_output_options, dumps

# (title, "module:function" of the stage)
STAGES = (
    ("1 Demonstrations (simulated Panda, tic-tac-toe turns)", "pgm.cli.demo_pipeline:stage_demos"),
    ("2 Segmentation (ProbS) -> library.json, sequences.txt", "pgm.cli.demo_pipeline:stage_segment"),
    ("3 Grammar induction -> grammar.txt", "pgm.cli.demo_pipeline:stage_induce"),
    ("4 Attributes: turns of the learned grammar and library", "pgm.cli.demo_pipeline:stage_attributes"),
    ("5 Strategies (NPG) -> policy files", "pgm.cli.demo_pipeline:stage_learn"),
    ("6 Execution in pybullet (games, bimanual cleaning)", "pgm.cli.demo_pipeline:stage_play"),
    ("ProMPs on handwriting", "pgm.cli.demo_promp:demo_stage"),
    ("Grammars: sampling, parsing, inside-outside", "pgm.cli.parse:demo_stage"),
)


@dataclass
class DemoContext:
    """What a stage gets: the report folder, a seed, a quick flag and a dict shared by stages."""

    out: Path
    seed: int = 0
    quick: bool = False
    shared: dict = field(default_factory=dict)
    figures: list = field(default_factory=list)

    def path(self, name: str) -> Path:
        """A path inside the report folder; PNG files are listed in the summary."""
        p = self.out / name
        p.parent.mkdir(parents=True, exist_ok=True)
        if p.suffix == ".png":
            self.figures.append(p.relative_to(self.out).as_posix())
        return p

    def log(self, message: str) -> None:
        sys.stderr.write(f"[demo] {message}\n")
        sys.stderr.flush()


def register(sub):
    p = sub.add_parser("demo", help="run the pipeline on built-in data and write a report folder")
    p.add_argument("--out", default="report", help="report folder (default: report)")
    p.add_argument("--quick", action="store_true", help="smaller problem sizes (used by the tests)")
    p.add_argument("--only", action="append", default=None, metavar="MODULE",
                   help="run only the stage(s) whose module name ends with this (repeatable)")
    p.add_argument("--results", default=None, metavar="PAGE.md",
                   help="also write the headline figures into the 'demo' section of this Markdown "
                        "page (make demo: docs/results.md)")
    add_output_options(p)
    p.set_defaults(run=run, human=human)
    return p


def _matches(where: str, name: str) -> bool:
    """``--only NAME``: the stage's ``module:function``, module or function ends with NAME."""
    module, func = where.split(":")
    return where.endswith(name) or module.endswith(name) or func.endswith(name)


def run(args) -> dict:
    unknown = [o for o in args.only or () if not any(_matches(m, o) for _, m in STAGES)]
    if unknown:
        from ..errors import ConfigError

        raise ConfigError(f"--only {unknown[0]!r} names no stage (stages: {', '.join(m.rsplit('.', 1)[-1] for _, m in STAGES)})")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ctx = DemoContext(out=out, seed=args.seed, quick=args.quick)
    stages = []
    for title, where in STAGES:
        module_name, func = where.split(":")
        if args.only and not any(_matches(where, o) for o in args.only):
            continue
        module = _import_optional(module_name)
        stage = getattr(module, func, None) if module is not None else None
        if stage is None:
            continue
        ctx.log(f"stage: {title}")
        first_figure = len(ctx.figures)
        t0 = time.perf_counter()
        result = stage(ctx) or {}
        stages.append({"title": title, "module": module_name if func == "demo_stage" else where,
                       "seconds": round(time.perf_counter() - t0, 2),
                       "results": result, "figures": ctx.figures[first_figure:]})
        ctx.log(f"done: {title} ({stages[-1]['seconds']} s)")
    summary = {"report": str(out), "stages": stages}
    from ..io import atomic_write_text

    atomic_write_text(out / "summary.json", dumps(summary) + "\n")
    atomic_write_text(out / "summary.md", _markdown(summary))
    if args.results:
        from ..report import demo_section, replace_section

        replace_section(args.results, "demo", demo_section(summary), title="Results")
    return summary


def _cell(value) -> str:
    text = value if isinstance(value, str) else json.dumps(value)
    return text.replace("|", "\\|").replace("\n", " / ")


def _markdown(summary: dict) -> str:
    lines = ["# pgm demo report", "",
             "The pipeline's files are in `files/`; every stage read the previous stage's files back.", ""]
    for st in summary["stages"]:
        lines += [f"## {st['title']}", "", "| figure | value |", "|---|---|",
                  f"| stage time (s) | {st['seconds']} |"]
        for key, value in st["results"].items():
            lines.append(f"| {_cell(key)} | {_cell(value)} |")
        lines.append("")
        for fig in st["figures"]:
            lines += [f"![{fig}]({fig})", ""]
    return "\n".join(lines) + "\n"


def human(summary: dict) -> str:
    lines = [f"report written to {summary['report']}/ (summary.md, summary.json)"]
    for st in summary["stages"]:
        lines.append(f"  {st['title']}: {st['seconds']} s, {len(st['figures'])} figure(s)")
    return "\n".join(lines)
