"""Conventions a user of the command line expects: fixed vocabularies as choices, --version
from the package metadata, progress on a non-terminal stderr."""

import argparse
from importlib.metadata import version

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from pgm.cli import build_parser, main

# (command, option): options whose values form a fixed vocabulary
FIXED = [
    ("learn", "--task"), ("learn", "--method"),
    ("segment", "--method"), ("segment", "--init"),
    ("induce", "--prior"), ("induce", "--method"), ("induce", "--init"),
    ("sample", "--method"),
]


def _subparsers(parser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices
    raise AssertionError("no subcommands")


def _option(command, option):
    sub = _subparsers(build_parser())[command]
    for action in sub._actions:
        if option in action.option_strings:
            return action
    raise AssertionError(f"{command} has no {option}")


def test_version_is_the_package_metadata(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.strip() == f"pgm {version('pgm')}"


@pytest.mark.parametrize("command,option", FIXED, ids=[f"{c} {o}" for c, o in FIXED])
def test_fixed_vocabularies_are_choices(command, option):
    action = _option(command, option)
    assert action.choices, f"pgm {command} {option} takes free text"
    assert all(isinstance(c, str) for c in action.choices)
    assert f"{{{','.join(action.choices)}}}" in _subparsers(build_parser())[command].format_usage() \
        or all(c in _subparsers(build_parser())[command].format_help() for c in action.choices)


def test_learn_methods_are_the_learners():
    """Each choice of ``pgm learn --method`` builds a learner; anything else is refused there too."""
    from pgm.errors import ConfigError
    from pgm.inference.tasks import learner
    from pgm.sim.tasks import get

    st_ = get("anbn", "rl").load(seed=0).settings
    for method in _option("learn", "--method").choices:
        assert learner(method, st_, iterations=1, samples=1, trials=1) is not None
    with pytest.raises(ConfigError):
        learner("sgd", st_, iterations=1, samples=1, trials=1)


_CHOICES = {(c, o): tuple(_option(c, o).choices) for c, o in FIXED}


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(case=st.sampled_from(FIXED), word=st.text("abcdefghijklmnopqrstuvwxyz-0123456789", min_size=1, max_size=12))
def test_a_word_outside_the_vocabulary_is_one_line_and_exit_2(case, word, capsys):
    command, option = case
    if word in _CHOICES[case]:
        return
    needs = {"learn": ["--task", "anbn"], "segment": ["--task", "letters"], "induce": ["--task", "tictactoe"],
             "sample": ["grammar.txt"]}[command]
    value = f"{option}={word}"  # one token, so a word starting with '-' is a value, not an option
    argv = [command, *needs, value] if option != "--task" else [command, value]
    if command == "sample":
        argv = [command, "grammar.txt", value]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and option in err
    assert "invalid choice" in err or "unknown" in err  # argparse's words or the task registry's


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 6), method=st.sampled_from(["compiled", "pyro"]))
def test_the_same_seed_gives_the_same_first_samples_whatever_n(seed, n, method, tmp_path_factory, capsys):
    import json

    path = tmp_path_factory.mktemp("g") / "g.txt"
    path.write_text("S -> a S [0.45] | b S [0.15] | c [0.4]\n")
    runs = []
    for k in (1, n):
        assert main(["sample", str(path), "-n", str(k), "--seed", str(seed), "--method", method, "--json"]) == 0
        runs.append(json.loads(capsys.readouterr().out)["samples"])
    assert runs[1][:1] == runs[0]


def test_progress_reaches_a_non_terminal_stderr_as_lines(monkeypatch, capsys):
    """``pgm learn`` with stderr captured (not a terminal): plain progress lines, none with
    ``--json`` (unless ``--progress``), and stdout untouched by them."""
    import json

    from pgm.progress import progress_setting

    monkeypatch.setenv("PGM_PROGRESS_INTERVAL", "1e-6")
    argv = ["learn", "--task", "anbn", "--iterations", "3", "--samples", "10", "--trials", "1"]
    with progress_setting(None):
        assert main(argv) == 0
        text = capsys.readouterr()
        assert "\r" not in text.err
        lines = text.err.splitlines()
        assert lines and lines[-1].startswith("NPG: 3/3 (100%)") and lines[-1].endswith("(done)")
        assert "NPG" not in text.out
        assert main(argv + ["--json"]) == 0
        quiet = capsys.readouterr()
        assert quiet.err == "" and json.loads(quiet.out)["iterations"] == 3
        assert main(argv + ["--json", "--progress"]) == 0
        loud = capsys.readouterr()
        assert "NPG: 3/3" in loud.err and json.loads(loud.out)["iterations"] == 3


def test_sim_subcommand_tasks_are_choices():
    sim = _subparsers(build_parser())["sim"]
    for name, sub in _subparsers(sim).items():
        for action in sub._actions:
            if "--task" in action.option_strings:
                assert action.choices, f"pgm sim {name} --task takes free text"
