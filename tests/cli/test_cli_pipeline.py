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
