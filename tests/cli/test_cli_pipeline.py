"""The files between the pipeline's commands: written atomically, read back by the next command;
bad inputs are one line, exit code 2 and nothing half-written."""

import json

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pgm.cli import main
from pgm.io import load_grammar, load_library, load_library_categories, load_sequences, save_demos, save_policy

F64 = torch.float64


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """segment -> induce on tiny 1-D demonstrations (an up and a down ramp, candidates given)."""
    d = tmp_path_factory.mktemp("pipe")
    g = torch.Generator().manual_seed(0)
    s = torch.linspace(0, 1, 21, dtype=F64).unsqueeze(-1)
    demos = []
    for _ in range(6):
        up = s * (1 + 0.05 * torch.randn(1, generator=g, dtype=F64))
        down = up[-1] - s[1:] * (1 + 0.05 * torch.randn(1, generator=g, dtype=F64))
        demos.append(torch.cat([up, down]) + 0.002 * torch.randn(41, 1, generator=g, dtype=F64))
    save_demos(d / "demos.npz", demos, [torch.tensor([10, 20, 30]) for _ in demos])
    assert main(["segment", "--data", str(d / "demos.npz"), "--seed", "0", "--max-iter", "5", "--init",
                 "over-segmentation", "--out-library", str(d / "L.json"), "--out-sequences", str(d / "S.txt"),
                 "--json"]) == 0
    assert main(["induce", "--data", str(d / "S.txt"), "--library", str(d / "L.json"), "--steps", "10",
                 "--chains", "1", "--seed", "0", "--out-grammar", str(d / "G.txt"), "--json"]) == 0
    return d


def test_files_are_read_back(files, capsys):
    capsys.readouterr()
    lib = load_library(files / "L.json")
    seqs = load_sequences(files / "S.txt")
    assert lib.n_dof == 1 and len(seqs) == 6
    assert {s for q in seqs for s in q} <= set(lib.names)
    assert all(n.startswith("p") for n in lib.names)  # no ground truth: generic names
    assert load_library_categories(files / "L.json") == {"all": [0]}
    g = load_grammar(files / "G.txt")
    assert set(g.terminals) <= set(lib.names)
    from pgm.parse import log_probability

    assert bool((log_probability(g, seqs) > float("-inf")).all())  # the grammar produces every sequence


def test_sequence_names_not_in_the_library(files, tmp_path, capsys):
    (tmp_path / "bad.txt").write_text("p0 jump p1\n")
    code, out, err = _run(capsys, "induce", "--data", tmp_path / "bad.txt", "--library", files / "L.json",
                          "--out-grammar", tmp_path / "G.txt", "--steps", "5", "--json")
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert "'jump', which is not in the library" in err
    assert not (tmp_path / "G.txt").exists()


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.text(alphabet="abqz_019", min_size=1, max_size=5))
def test_unknown_names_never_write_a_grammar(files, tmp_path_factory, capsys, name):
    d = tmp_path_factory.mktemp("bad")
    lib = load_library(files / "L.json")
    (d / "S.txt").write_text(f"{lib.names[0]} {name}\n")
    code, out, err = _run(capsys, "induce", "--data", d / "S.txt", "--library", files / "L.json",
                          "--out-grammar", d / "G.txt", "--steps", "3", "--chains", "1", "--json")
    if name in lib.names:
        assert code == 0 and (d / "G.txt").exists()
    else:
        assert code == 2 and len(err.strip().splitlines()) == 1 and not (d / "G.txt").exists()


def _ttt_policy(path):
    save_policy(path, {"task": "tictactoe", "method": "npg", "seed": 0, "policy": {"." * 9: [1 / 9] * 9},
                       "evaluation": {"win": 0.5, "draw": 0.3, "loss": 0.2}})


def test_policy_of_another_task(tmp_path, capsys):
    _ttt_policy(tmp_path / "P.json")
    code, out, err = _run(capsys, "sim", "play", "--task", "cleaning", "--policy", tmp_path / "P.json",
                          "--board", "ox.xo.x..", "--json")
    assert code == 2 and out == ""
    assert "a policy for task 'tictactoe', not for 'cleaning'" in err and len(err.strip().splitlines()) == 1


def test_library_dofs_must_match_the_arm(files, tmp_path, capsys):
    _ttt_policy(tmp_path / "P.json")
    code, out, err = _run(capsys, "sim", "play", "--task", "tictactoe", "--grammar", files / "G.txt",
                          "--library", files / "L.json", "--policy", tmp_path / "P.json", "--json")
    assert code == 2 and "the library has 1 DoFs but the panda arm has 9" in err


def test_out_policy_only_for_policy_tasks(tmp_path, capsys):
    code, out, err = _run(capsys, "learn", "--task", "anbn", "--iterations", "1", "--out-policy",
                          tmp_path / "P.json", "--json")
    assert code == 2 and "--out-policy is written for tictactoe and cleaning" in err
    assert not (tmp_path / "P.json").exists()


def test_policy_file_round_trip_and_bad_rows(tmp_path):
    from pgm.errors import FileFormatError
    from pgm.io import load_policy

    _ttt_policy(tmp_path / "P.json")
    doc = load_policy(tmp_path / "P.json", "tictactoe")
    assert doc["policy"]["." * 9] == pytest.approx([1 / 9] * 9)
    bad = json.loads((tmp_path / "P.json").read_text())
    bad["policy"]["x........"] = [0.5, 0.5] + [0.0] * 7
    (tmp_path / "B.json").write_text(json.dumps(bad))
    with pytest.raises(FileFormatError, match="plays an occupied field"):
        load_policy(tmp_path / "B.json", "tictactoe")


# ---- bad inputs of issue 13 as properties: one line on stderr, exit code 2, nothing written ----

TASK_NAMES = st.one_of(st.sampled_from(["tictactoe", "cleaning", "anbn", "toolbox", "chair"]),
                       st.text(alphabet="abcxyz_-", min_size=1, max_size=8))


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(TASK_NAMES, st.sampled_from(["tictactoe", "cleaning"]))
def test_a_policy_of_any_other_task_is_refused(tmp_path_factory, capsys, written_for, asked_for):
    from pgm.io import POLICY_FORMAT

    d = tmp_path_factory.mktemp("pol")
    (d / "P.json").write_text(json.dumps({"format": POLICY_FORMAT, "task": written_for, "method": "npg", "policy": {},
                                          "plans": []}))
    before = sorted(p.name for p in d.iterdir())
    extra = ["--board", "ox.xo.x.."] if asked_for == "cleaning" else ["--grammar", d / "G.txt", "--library", d / "L.json"]
    (d / "G.txt").write_text("START -> a [1.0]\n")
    code, out, err = _run(capsys, "sim", "play", "--task", asked_for, "--policy", d / "P.json", *extra, "--json",
                          "--record", d / "frames")
    if written_for == asked_for:
        return  # a policy of the right task is not this property's subject (a missing library fails elsewhere)
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert f"a policy for task {written_for!r}, not for {asked_for!r}" in err
    assert sorted(p.name for p in d.iterdir()) == sorted(before + ["G.txt"])  # no frames folder, nothing else


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.integers(1, 14).filter(lambda n: n != 9))
def test_a_library_of_any_other_dof_count_is_refused(tmp_path_factory, capsys, n_dof):
    from pgm.io import save_library
    from pgm.promp import Library, ProMP

    d = tmp_path_factory.mktemp("dof")
    g = torch.Generator().manual_seed(n_dof)
    p = ProMP.fit([torch.randn(8, n_dof, generator=g, dtype=F64) for _ in range(3)], n_basis=2)
    save_library(d / "L.json", Library((p, p), names=("pick_a", "place_b")))
    (d / "G.txt").write_text("START -> pick_a place_b [1.0]\n")
    _ttt_policy(d / "P.json")
    code, out, err = _run(capsys, "sim", "play", "--task", "tictactoe", "--grammar", d / "G.txt", "--library",
                          d / "L.json", "--policy", d / "P.json", "--json", "--record", d / "frames")
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert f"the library has {n_dof} DoFs but the panda arm has 9" in err
    assert not (d / "frames").exists()


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.floats(-1.0, 2.0), st.floats(-1.0, 1.0))
def test_a_field_target_off_the_board_is_refused(tmp_path_factory, capsys, x, y):
    from pgm.sim.placement import check_on_board
    from pgm.sim.scenes import BOARD_CENTER, FIELD_SPACING

    half = 1.5 * FIELD_SPACING
    on = abs(x - BOARD_CENTER[0]) <= half and abs(y - BOARD_CENTER[1]) <= half
    if on:
        check_on_board((x, y, 0.02))  # on the board: no error (the produced turn is tested elsewhere)
        return
    d = tmp_path_factory.mktemp("off")
    code, out, err = _run(capsys, "produce", "--task", "tictactoe", "--target", f"field={x!r},{y!r},0.02", "--json",
                          "--out", d / "turn.npz", "--plot", d / "tree.png")
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert "off the board" in err and "field target" in err
    assert list(d.iterdir()) == []
