"""Property suite over every CLI command's flags (found by walking ``pgm``'s parser, so a new
command or flag is covered without editing this file): for a generated value of one flag on a
cheap base invocation, ``pgm`` exits 0 with one JSON object or 2 with one line naming the
problem -- never a traceback -- and never changes or truncates an existing file that is not
the command's output."""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from pgm.budget import budget_setting

from fuzzing import CLI, assert_clean_outcome, run_cli, snapshot

WORK = Path(tempfile.mkdtemp(prefix="pgm-cli-fuzz-"))
INPUTS = WORK / "in"
OUTPUTS = WORK / "out"


def _inputs() -> dict:
    from pgm.io import save_demos, save_sequences

    INPUTS.mkdir(exist_ok=True)
    OUTPUTS.mkdir(exist_ok=True)
    (INPUTS / "g.txt").write_text("S -> a S [0.4] | b [0.6]\n")
    save_sequences(INPUTS / "seqs.txt", [("a", "b"), ("a", "a", "b"), ("b",)])
    rng = np.random.default_rng(0)
    save_demos(INPUTS / "demos.npz", [np.cumsum(rng.normal(size=(24, 2)), 0) for _ in range(2)],
               [np.array([6, 12, 18]), np.array([8, 16])])
    os.mkfifo(OUTPUTS / "fifo.png")
    (OUTPUTS / "adir.png").mkdir()
    (OUTPUTS / "old.png").write_bytes(b"old output")
    return {"grammar": str(INPUTS / "g.txt"), "seqs": str(INPUTS / "seqs.txt"), "demos": str(INPUTS / "demos.npz")}


FILES = _inputs()

# cheap invocations every flag is tried on (a command not listed here is tried bare)
BASES = {
    ("parse",): ["parse", FILES["grammar"], "a", "b", "--json"],
    ("sample",): ["sample", FILES["grammar"], "-n", "3", "--json"],
    ("fit",): ["fit", FILES["grammar"], FILES["seqs"], "--iterations", "2", "--json"],
    ("segment",): ["segment", "--data", FILES["demos"], "--max-iter", "1", "--n-basis", "3", "--json"],
    ("induce",): ["induce", "--data", FILES["seqs"], "--steps", "2", "--json"],
    ("learn",): ["learn", "--task", "anbn", "--iterations", "1", "--samples", "2", "--trials", "1", "--json"],
    ("sim", "collision-map"): ["sim", "collision-map", "--method", "capsules", "--steps", "2", "--no-cache", "--json"],
    ("sim", "render"): ["sim", "render", "--task", "tictactoe", "--width", "16", "--height", "16",
                        "--out", str(OUTPUTS / "r.png"), "--json"],
    ("demo",): ["demo", "--only", "nosuchstage", "--out", str(OUTPUTS / "report"), "--json"],
}
# flags whose values select how much work is done: only flags guarded by the memory budget
# get astronomically large values; for the others a huge value is a long run, not a bug
BUDGETED = {"-n", "--kbest", "--samples", "--width", "--height"}
SKIP = {("sim", "demos"), ("produce",), ("sweep",)}  # pybullet simulation / sub-processes: too slow per example

INTS = ["-1", "0", "1", "2", "x", "", "1.5", "nan", "-2147483649", str(2 ** 32), " 3"]
HUGE = [str(10 ** 9), str(10 ** 12), str(2 ** 63)]
FLOATS = ["nan", "inf", "-inf", "-1", "0", "1e-300", "1e300", "0.5", "1", "2", "x", ""]
STRINGS = ["", "x", "nosuch", "a=1", "a,b", "0-1000000000", "arm=0-1000000000", "merge=nan", "\x01", "é"]
PATHS = [str(OUTPUTS / n) for n in ("fifo.png", "adir.png", "old.png", "new.png", "noext", "p.xyz", "sub/n.png")] + \
        ["/dev/null", "/dev/full", "/dev/zero", FILES["grammar"], FILES["demos"], FILES["seqs"], str(INPUTS / "missing")]


def _commands():
    from pgm.cli import build_parser

    out = {}

    def walk(parser, prefix):
        for a in parser._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sp in a.choices.items():
                    walk(sp, prefix + (name,))
                return
        out[prefix] = [a for a in parser._actions if a.option_strings and a.option_strings[0] not in ("-h",)]

    walk(build_parser(), ())
    return {k: v for k, v in out.items() if k and k not in SKIP}


COMMANDS = _commands()
FLAGS = sorted((cmd, a.option_strings[-1]) for cmd, actions in COMMANDS.items() for a in actions)


def _values(cmd, flag):
    action = next(a for a in COMMANDS[cmd] if a.option_strings[-1] == flag)
    if action.nargs == 0:
        return st.just(None)
    if action.choices:
        return st.sampled_from(list(action.choices) + ["nosuch", ""])
    name = getattr(action.type, "__name__", "")
    if action.type is int or name == "seed_value":
        return st.sampled_from(INTS + (HUGE if flag in BUDGETED or name == "seed_value" else []))
    if action.type is float:
        return st.sampled_from(FLOATS)
    if name == "plot_path" or flag.startswith("--out") or flag in ("--data", "--library", "--held-out", "--results"):
        return st.sampled_from(PATHS)
    return st.sampled_from(STRINGS + PATHS[:3])


@CLI
@given(data=st.data())
def test_every_flag_gives_json_or_one_line_error(data):
    cmd, flag = data.draw(st.sampled_from(FLAGS), label="flag")
    value = data.draw(_values(cmd, flag), label="value")
    base = list(BASES.get(cmd, list(cmd) + ["--json"]))
    if flag in base:  # replace the base's value of this flag
        i = base.index(flag)
        del base[i:i + (1 if value is None and base[i + 1:i + 2] and base[i + 1].startswith("-") else 2)]
    argv = base + [flag] + ([] if value is None else [value])
    before = snapshot(INPUTS)
    old = (OUTPUTS / "old.png").read_bytes()
    with budget_setting("512M"):
        rc, out, err = run_cli(argv)
    assert_clean_outcome(rc, out, err, as_json=True)
    assert snapshot(INPUTS) == before, argv  # inputs are never written to
    if not (rc == 0 and str(OUTPUTS / "old.png") in argv):
        assert (OUTPUTS / "old.png").read_bytes() == old
    assert (OUTPUTS / "fifo.png").is_fifo() and (OUTPUTS / "adir.png").is_dir()
    assert not list(WORK.rglob("*.tmp")) and not list(WORK.rglob("*.tmp.png"))


@pytest.mark.parametrize("cmd", sorted(COMMANDS))
def test_help_with_json_is_one_json_object(cmd):
    rc, out, err = run_cli(list(cmd) + ["--help", "--json"])
    assert rc == 0 and "usage: pgm" in json.loads(out)["help"]


@pytest.mark.parametrize("seed", ["-1", str(2 ** 32), str(2 ** 64), "1.5"])
def test_one_seed_rule(seed):
    for cmd, actions in COMMANDS.items():
        if any(a.option_strings[-1] == "--seed" for a in actions) and cmd in BASES:
            rc, out, err = run_cli(list(BASES[cmd]) + ["--seed", seed])
            assert rc == 2 and "--seed must be" in err and out == ""


@pytest.mark.slow
@pytest.mark.parametrize("cmd", sorted(BASES))
def test_base_invocations_succeed(cmd):
    """The bases really run (so the flag property exercises the commands, not only their errors)."""
    rc, out, err = run_cli(BASES[cmd])
    if cmd == ("demo",):
        assert rc == 2 and "names no stage" in err
    else:
        assert rc == 0, err
        assert_clean_outcome(rc, out, err)


@CLI
@given(st.integers(1, 1200))
def test_deep_trees_print(n):
    """Left-recursive sentences deeper than the recursion limit parse and print (H18's iterative Tree)."""
    g = INPUTS / "left.txt"
    if not g.exists():
        g.write_text("S -> S a [0.5] | a [0.5]\n")
    rc, out, err = run_cli(["parse", g] + ["a"] * n + ["--json"])
    assert rc == 0, err
    tree = json.loads(out)["viterbi"]["tree"]
    assert tree.count("(S") == n and tree.count("(") == tree.count(")")
