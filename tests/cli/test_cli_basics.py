import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import pgm

ROOT = Path(__file__).resolve().parents[2]


def _pgm(*args, timeout=600):
    env = dict(os.environ, MPLBACKEND="Agg")
    return subprocess.run([sys.executable, "-m", "pgm", *args], capture_output=True, text=True, cwd=ROOT,
                          env=env, timeout=timeout)


def test_version():
    r = _pgm("--version")
    assert r.returncode == 0
    assert r.stdout.strip() == f"pgm {pgm.__version__}"


def test_unknown_subcommand_is_one_line_and_exit_2():
    r = _pgm("no-such-command")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert "Traceback" not in r.stderr and lines[0].startswith("pgm")
    assert r.stdout == ""


@pytest.mark.parametrize("args", [["demo", "--no-such-option"], ["--bogus"], ["demo", "--seed", "not-a-number"]])
def test_bad_options_are_one_line_and_exit_2(args, capsys):
    from pgm.cli import main

    assert main(args) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert "Traceback" not in captured.err and lines[0].startswith("pgm")
    assert captured.out == ""


def _check_report(out: Path, stdout: str, expected_modules):
    summary = json.loads((out / "summary.json").read_text())
    assert json.loads(stdout) == summary  # --json prints exactly the summary, nothing else on stdout
    assert [s["module"] for s in summary["stages"]] == expected_modules
    md = (out / "summary.md").read_text()
    for st in summary["stages"]:
        assert f"## {st['title']}" in md
        for fig in st["figures"]:
            assert (out / fig).stat().st_size > 1000 and f"]({fig})" in md
    return summary


def _existing_stages():
    from pgm.cli.demo import STAGES

    mods = []
    for _, where in STAGES:  # "module:function"; a module's demo_stage is reported by its module name
        name, _, func = where.partition(":")
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue
            raise
        if hasattr(module, func or "demo_stage"):
            mods.append(name if func in ("", "demo_stage") else where)
    return mods


PIPELINE = ["pgm.cli.demo_pipeline:stage_" + s for s in ("demos", "segment", "induce", "attributes", "learn", "play")]


def test_full_quick_demo_runs_every_existing_stage_each_reading_the_previous_files(tmp_path, capsys):
    """One in-process run of ``pgm demo --quick`` (every stage, the results page too): the stages
    pass real files along, each read back by a later stage, and the report shows what they held."""
    from pgm.cli import main
    from pgm.inference.pipeline import read_library_files
    from pgm.io import load_grammar, load_policy

    out, page = tmp_path / "report", tmp_path / "results.md"
    page.write_text("# Results\n\nTyped by hand.\n\n<!-- demo:begin -->\nold\n<!-- demo:end -->\n\nAfter.\n")
    rc = main(["demo", "--quick", "--out", str(out), "--results", str(page), "--json"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err[-3000:]
    summary = _check_report(out, captured.out, _existing_stages())
    # one progress line per stage on stderr although it is not a terminal
    for st in summary["stages"]:
        assert f"[demo] stage: {st['title']}" in captured.err and f"[demo] done: {st['title']}" in captured.err
    stages = {s["module"]: s["results"] for s in summary["stages"]}
    written = set()
    for where in PIPELINE:  # every file a stage reads was written by an earlier stage, and exists
        res = stages[where]
        assert set(res["reads"]) <= written, (where, res["reads"], written)
        written |= set(res["writes"])
        for f in res["writes"]:
            assert (out / f).stat().st_size > 0
    assert all(stages[w]["reads"] for w in PIPELINE[1:4] + PIPELINE[5:])
    # what the later stages report is what the files hold
    files = out / "files"
    lib, _, seqs = read_library_files(files / "library.json", files / "sequences.txt")
    assert stages[PIPELINE[1]]["primitive names"] == ", ".join(lib.names)
    assert stages[PIPELINE[2]]["sequences read back"] == len(seqs) == stages[PIPELINE[0]]["demonstrations"]
    assert stages[PIPELINE[2]]["grammar"] == load_grammar(files / "grammar.txt").pretty()
    ttt, cl = load_policy(files / "policy-tictactoe.json", "tictactoe"), load_policy(files / "policy-cleaning.json", "cleaning")
    learn = stages[PIPELINE[4]]
    e = ttt["evaluation"]
    assert learn["tic-tac-toe exact expected return (learned / expectimax)"] == [round(e["expected_return"], 4),
                                                                              round(e["expectimax"], 4)]
    play = stages[PIPELINE[5]]
    board = next(k for k in play if k.startswith("cleaning ") and "steps" in k).split()[1].rstrip(":")
    plan = next(p for p in cl["plans"] if p["board"] == board)
    assert play[f"cleaning {board}: steps executed / in the plan"].endswith(f"/ {len(plan['steps'])}")
    assert play["frames"] > 0 and any("frames/cleaning" in f for f in summary["stages"][5]["figures"])
    # the promp side stage and the results page
    text = page.read_text()
    assert text.startswith("# Results\n\nTyped by hand.\n") and text.endswith("<!-- demo:end -->\n\nAfter.\n")
    assert "old" not in text and all(f"### {st['title']}" in text for st in summary["stages"])
    res = stages["pgm.cli.demo_promp"]
    assert res["shapes"] and set(res["per_shape"]) == set(res["shapes"])
    for fig in res["per_shape"].values():
        assert 0.0 <= fig["coverage_2std"] <= 1.0
        assert fig["loo_loglik_per_sample"] > fig["loo_loglik_per_sample_reversed"]
