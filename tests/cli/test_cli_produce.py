"""``pgm produce``: built-in attribute grammars, tic-tac-toe turns on the simulated Panda, any
grammar + library from files, and one-line errors for bad input."""

from __future__ import annotations

import json
import math

import pytest
import torch
from hypothesis import HealthCheck, assume, given, settings, strategies as st

from pgm.cli import main
from pgm.io import load_demos, save_library
from pgm.models.attributes import JUMP_TOLERANCE, in_anbncn
from pgm.promp import Library, ProMP

F64 = torch.float64


def run_cli(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_builtin_anbncn_samples_are_in_the_language_with_exact_log_probabilities(capsys):
    code, out, _ = run_cli(capsys, "produce", "--builtin", "anbncn", "-n", 300, "--seed", 4, "--json")
    assert code == 0
    result = json.loads(out)
    assert len(result["samples"]) == 300
    for s in result["samples"]:
        assert in_anbncn(s["sentence"])
        assert s["log_probability"] == pytest.approx(len(s["sentence"]) // 3 * math.log(0.5))
    assert run_cli(capsys, "produce", "--builtin", "anbncn", "-n", 300, "--seed", 4, "--json")[1] == out
    code, out, _ = run_cli(capsys, "produce", "--builtin", "depth", "--max-depth", 2, "-n", 50, "--json")
    assert code == 0 and {len(s["sentence"]) for s in json.loads(out)["samples"]} <= {2, 4}


def test_tictactoe_turn_is_produced_executed_plotted_and_saved(capsys, tmp_path):
    plot, traj = tmp_path / "tree.png", tmp_path / "traj.npz"
    code, out, err = run_cli(capsys, "produce", "--task", "tictactoe", "--field", 2, "--stone", "far", "--json",
                             "--execute", "--plot", plot, "--out", traj)
    assert code == 0, err
    r = json.loads(out)
    assert r["producible"] and r["message"] is None
    assert r["sequence"] == ["pick_far", "close", "place_right", "open", "home"]
    assert r["tree"].startswith("(START (MOVE pick_far")
    assert r["max_jump"] < JUMP_TOLERANCE == r["jump_tolerance"]
    assert r["placed_field"] == 2 and r["placement_error_m"] < 0.02
    assert plot.stat().st_size > 0
    demos, candidates = load_demos(traj)
    assert demos[0].shape == (r["n_samples"], 9) and len(candidates[0]) == len(r["sequence"]) - 1
    # a stone no pick primitive reaches: no sequence, a message naming the stone target, exit code 0
    code, out, _ = run_cli(capsys, "produce", "--task", "tictactoe", "--field", 4, "--target", "stone=0.55,-0.45,0.02",
                           "--json")
    r = json.loads(out)
    assert code == 0 and not r["producible"] and r["sequence"] == [] and r["tree"] is None
    assert "'stone'" in r["message"] and "'field'" not in r["message"]
    # a field target off the board is a bad input (issue 13): one line, exit code 2
    code, out, err = run_cli(capsys, "produce", "--task", "tictactoe", "--target", "field=0.55,0.5,0.02", "--json")
    assert code == 2 and out == "" and "off the board" in err and len(err.strip().splitlines()) == 1


@pytest.fixture()
def files(tmp_path):
    t = torch.linspace(0, 1, 30, dtype=F64)[:, None]
    g = torch.Generator().manual_seed(0)

    def lines(a, b):
        return [a + 0.05 * torch.randn(1, generator=g, dtype=F64) + (b - a + 0.05 * torch.randn(1, generator=g, dtype=F64)) * t
                for _ in range(12)]

    lib = Library((ProMP.fit(lines(0.0, 1.0), n_basis=5), ProMP.fit(lines(1.0, 0.0), n_basis=5)), names=("up", "down"))
    save_library(tmp_path / "lib.json", lib)
    (tmp_path / "g.txt").write_text("START -> up down [1.0]\n")
    (tmp_path / "bad.txt").write_text("START -> up sideways [1.0]\n")
    return tmp_path


def test_any_grammar_and_library_from_files(capsys, files):
    code, out, err = run_cli(capsys, "produce", "--grammar", files / "g.txt", "--library", files / "lib.json",
                             "--keywords", "up=goal", "--target", "goal=1.03", "--start", "0.0", "--json")
    assert code == 0, err
    r = json.loads(out)
    assert r["producible"] and r["sequence"] == ["up", "down"] and r["max_jump"] < JUMP_TOLERANCE
    assert r["targets_used"][0]["goal"]["point"] == [1.03]
    for argv, words in ((("--grammar", files / "bad.txt", "--keywords", "up=goal"), "'sideways'"),
                        (("--grammar", files / "g.txt", "--keywords", "up=goal", "--target", "gaol=1"), "'gaol'"),
                        (("--grammar", files / "g.txt", "--keywords", "up=goal", "--target", "goal=1,2"), "coordinates"),
                        (("--grammar", files / "g.txt", "--keywords", "up=goal", "--target", "goal=nan"), "NaN"),
                        (("--grammar", files / "g.txt", "--keywords", "left=goal"), "'left'")):
        code, out, err = run_cli(capsys, "produce", *argv, "--library", files / "lib.json", "--json")
        assert code == 2 and out == "" and len(err.strip().splitlines()) == 1 and words in err, (argv, err)


_values = st.lists(st.one_of(st.floats(-2, 2).map(lambda v: f"{v:.3f}"), st.sampled_from(["nan", "inf", "x", ""])),
                   min_size=0, max_size=5).map(",".join)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(key=st.sampled_from(["field", "stone", "foo", ""]), values=_values)
def test_bad_tictactoe_targets_are_one_line_errors(capsys, key, values):
    parts = values.split(",")
    good = key in ("field", "stone") and len(parts) == 3 and all(
        p not in ("", "x") and math.isfinite(float(p)) for p in parts)
    assume(not good)  # a valid target would fit the turn library
    code, out, err = run_cli(capsys, "produce", "--task", "tictactoe", "--field" if key == "stone" else "--seed",
                             4 if key == "stone" else 0, "--target", f"{key}={values}", "--json")
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1, err


def test_bad_combinations_are_one_line_errors(capsys):
    for argv in (("--builtin", "anbncn", "--field", 3), ("--task", "tictactoe", "--library", "x.json"),
                 ("--builtin", "anbncn", "--target", "a=1"), ("--grammar", "g.txt"),
                 ("--task", "tictactoe", "--field", 3, "--target", "field=1,2,3", "--plot", "p.nofmt"),
                 ("--builtin", "nope"), ("--task", "tictactoe", "--field", 12),
                 ("--builtin", "anbncn", "-n", -1)):
        code, out, err = run_cli(capsys, "produce", *argv, "--json")
        assert code == 2 and out == "" and len(err.strip().splitlines()) == 1, (argv, err)
