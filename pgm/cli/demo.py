"""``pgm demo``: the whole pipeline on built-in data, written to a report folder.

Each capability contributes a *stage*: a function ``demo_stage(ctx)`` in its CLI module that
runs on built-in (simulated or shipped) data, writes its figures with ``ctx.path(name)`` and
returns a dict of headline figures.  Stages run in ``STAGES`` order and may pass results to
later stages through ``ctx.shared``.  The report folder gets ``summary.json`` (every stage's
figures) and ``summary.md`` (the same, readable, with the figures linked).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from . import _import_optional, add_output_options, dumps

# (title, module providing demo_stage)
STAGES = (
    ("ProMPs on handwriting", "pgm.cli.demo_promp"),
    ("Simulation", "pgm.cli.sim"),
    ("Segmentation (ProbS)", "pgm.cli.segment"),
    ("Grammars: sampling, parsing, inside-outside", "pgm.cli.parse"),
    ("Grammar induction", "pgm.cli.induce"),
    ("Reinforcement learning for grammars", "pgm.cli.learn"),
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


def run(args) -> dict:
    unknown = [o for o in args.only or () if not any(m.endswith(o) for _, m in STAGES)]
    if unknown:
        from ..errors import ConfigError

        raise ConfigError(f"--only {unknown[0]!r} names no stage (stages: {', '.join(m.rsplit('.', 1)[-1] for _, m in STAGES)})")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ctx = DemoContext(out=out, seed=args.seed, quick=args.quick)
    stages = []
    for title, module_name in STAGES:
        if args.only and not any(module_name.endswith(o) for o in args.only):
            continue
        module = _import_optional(module_name)
        stage = getattr(module, "demo_stage", None) if module is not None else None
        if stage is None:
            continue
        ctx.log(f"stage: {title}")
        first_figure = len(ctx.figures)
        t0 = time.perf_counter()
        result = stage(ctx) or {}
        stages.append({
            "title": title,
            "module": module_name,
            "seconds": round(time.perf_counter() - t0, 2),
            "results": result,
            "figures": ctx.figures[first_figure:],
        })
    summary = {"report": str(out), "stages": stages}
    from ..io import atomic_write_text

    atomic_write_text(out / "summary.json", dumps(summary) + "\n")
    atomic_write_text(out / "summary.md", _markdown(summary))
    if args.results:
        from ..report import demo_section, replace_section

        replace_section(args.results, "demo", demo_section(summary), title="Results")
    return summary


def _markdown(summary: dict) -> str:
    lines = ["# pgm demo report", ""]
    for st in summary["stages"]:
        lines += [f"## {st['title']}", "", f"_{st['seconds']} s_", ""]
        for key, value in st["results"].items():
            text = json.dumps(value) if not isinstance(value, str) else value
            if "\n" in text:
                lines += [f"**{key}**", "", "```", text, "```", ""]
            else:
                lines.append(f"- **{key}**: {text}")
        lines.append("")
        for fig in st["figures"]:
            lines += [f"![{fig}]({fig})", ""]
    return "\n".join(lines) + "\n"


def human(summary: dict) -> str:
    lines = [f"report written to {summary['report']}/ (summary.md, summary.json)"]
    for st in summary["stages"]:
        lines.append(f"  {st['title']}: {st['seconds']} s, {len(st['figures'])} figure(s)")
    return "\n".join(lines)
