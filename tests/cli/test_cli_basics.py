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


def test_demo_promp_stage_end_to_end(tmp_path):
    out = tmp_path / "report"
    page = tmp_path / "results.md"
    page.write_text("# Results\n\nTyped by hand.\n\n<!-- demo:begin -->\nold\n<!-- demo:end -->\n\nAfter.\n")
    r = _pgm("demo", "--quick", "--only", "demo_promp", "--out", str(out), "--results", str(page), "--json")
    assert r.returncode == 0, r.stderr
    summary = _check_report(out, r.stdout, ["pgm.cli.demo_promp"])
    text = page.read_text()
    assert text.startswith("# Results\n\nTyped by hand.\n") and text.endswith("<!-- demo:end -->\n\nAfter.\n")
    assert "old" not in text and f"### {summary['stages'][0]['title']}" in text
    res = summary["stages"][0]["results"]
    assert res["shapes"] and set(res["per_shape"]) == set(res["shapes"])
    for fig in res["per_shape"].values():
        assert 0.0 <= fig["coverage_2std"] <= 1.0
        assert fig["loo_loglik_per_sample"] > fig["loo_loglik_per_sample_reversed"]
    assert summary["stages"][0]["figures"] == ["promp_lasa.png"]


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


@pytest.mark.slow
def test_full_quick_demo_runs_every_existing_stage(tmp_path):
    out = tmp_path / "report"
    r = _pgm("demo", "--quick", "--out", str(out), "--json", timeout=1200)
    assert r.returncode == 0, r.stderr[-3000:]
    _check_report(out, r.stdout, _existing_stages())
