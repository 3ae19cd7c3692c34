"""pgm.sweep: a sweep's cells are the commands run one by one; reruns skip finished cells;
the summary is the mean ± std of its cells; bad configs are refused by name."""

import io
import json
import statistics
import sys
from contextlib import redirect_stdout

import pytest
from hypothesis import given, settings, strategies as st

from pgm.cli import main
from pgm.errors import ConfigError, FileFormatError
from pgm.sweep import ResultsFile, Sweep, run_sweep, summarize, summary_markdown, sweep_from_flags

GRAMMAR = "S -> 'a' S [0.4] | 'b' [0.6]\n"


def _config(tmp_path, **extra):
    (tmp_path / "g.txt").write_text(GRAMMAR)
    d = {"command": "sample", "positional": ["g.txt"], "options": {"n": 3},
         "grid": {"seed": {"range": [0, 3]}, "method": ["compiled", "pyro"]},
         "metrics": {"first": "samples.0.log_probability", "total": "samples.2.log_probability"}}
    d.update(extra)
    return Sweep.from_dict(d)


def _one_by_one(argv):
    out = io.StringIO()
    with redirect_stdout(out):
        assert main(list(argv)) == 0
    return json.loads(out.getvalue())


def test_cells_are_the_grid_in_order(tmp_path):
    sw = _config(tmp_path)
    cells = sw.cells()
    assert [c.params for c in cells] == [{"seed": s, "method": m} for m in ("compiled", "pyro") for s in range(3)]
    assert cells[0].argv == ("sample", "g.txt", "-n", "3", "--seed", "0", "--method", "compiled", "--json")
    assert len({c.key for c in cells}) == len(cells)


def test_serial_sweep_equals_the_commands_run_one_by_one(tmp_path, monkeypatch):
    from pgm.progress import progress_enabled, progress_setting

    monkeypatch.chdir(tmp_path)
    sw = _config(tmp_path)
    with progress_setting(True):
        done = run_sweep(sw, tmp_path / "r.jsonl", serial=True)
        assert progress_enabled()  # the cells' --json did not switch this process's progress off
    assert done.ran == 6 and done.skipped == 0 and not done.failed
    for rec in done.records:
        assert rec["result"] == _one_by_one(rec["argv"])
    lines = (tmp_path / "r.jsonl").read_text().splitlines()
    assert [json.loads(line)["key"] for line in lines] == [c.key for c in sw.cells()]


def test_rerun_skips_finished_cells_and_retries_failed_ones(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    sw = _config(tmp_path)
    out = tmp_path / "r.jsonl"
    first = run_sweep(sw, out, serial=True)
    before = out.read_text()
    again = run_sweep(sw, out, serial=True)
    assert again.ran == 0 and again.skipped == 6 and out.read_text() == before
    assert again.records == first.records
    # a failed cell (its grammar file missing) is recorded, then retried by the next run
    bad = Sweep.from_dict({"command": "sample", "positional": ["missing.txt"], "grid": {"seed": [0, 1]}})
    failed = run_sweep(bad, tmp_path / "b.jsonl", serial=True)
    assert len(failed.failed) == 2 and "missing.txt" in failed.failed[0]["error"]
    (tmp_path / "missing.txt").write_text(GRAMMAR)
    fixed = run_sweep(bad, tmp_path / "b.jsonl", serial=True)
    assert fixed.ran == 2 and not fixed.failed


def test_summary_is_mean_and_std_over_seeds(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    sw = _config(tmp_path)
    done = run_sweep(sw, tmp_path / "r.jsonl", serial=True)
    rows = summarize(sw, done.records)
    assert [r["method"] for r in rows] == ["compiled", "pyro"]
    for row in rows:
        vals = [r["result"]["samples"][0]["log_probability"] for r in done.records if r["cell"]["method"] == row["method"]]
        m = row["metrics"]["first"]
        assert m["n"] == 3
        assert m["mean"] == pytest.approx(statistics.fmean(vals), rel=1e-12)
        assert m["std"] == pytest.approx(statistics.stdev(vals), rel=1e-12, abs=1e-15)
    table = summary_markdown(sw, rows)
    assert table.splitlines()[0] == "| method | first | total |" and "(n=3)" in table


def test_flags_give_the_same_sweep_as_a_config(tmp_path):
    a = sweep_from_flags("learn", ["seed=0..3", "method=npg,reinforce"], ["task=anbn", "iterations=2"], ["r=x.y"],
                         name="learn")
    b = Sweep.from_dict({"command": "learn", "name": "learn", "grid": {"seed": {"range": [0, 3]}, "method": ["npg", "reinforce"]},
                         "options": {"task": "anbn", "iterations": 2}, "metrics": {"r": "x.y"}})
    assert [c.argv for c in a.cells()] == [c.argv for c in b.cells()]


def test_a_bad_option_fails_before_any_cell_runs(tmp_path):
    sw = Sweep.from_dict({"command": "learn", "options": {"task": "anbn"}, "grid": {"method": ["npg", "sgd"]}})
    with pytest.raises(ConfigError, match="invalid choice: 'sgd'"):
        run_sweep(sw, tmp_path / "r.jsonl", serial=True)
    assert not (tmp_path / "r.jsonl").exists()


def test_a_corrupt_results_file_is_refused_not_overwritten(tmp_path):
    path = tmp_path / "r.jsonl"
    path.write_text('{"key": "k", "status": "ok"}\nnot json\n')
    with pytest.raises(FileFormatError, match="line 2"):
        ResultsFile(path)
    assert path.read_text().endswith("not json\n")


def test_missing_ray_is_a_clean_error(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match=r"Ray is not installed: pip install -e \"\.\[sweep\]\""):
        run_sweep(_config(tmp_path), tmp_path / "r.jsonl")
    assert main(["sweep", "--command", "learn", "--grid", "seed=0,1", "--set", "task=anbn"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Ray is not installed" in err
    assert not (tmp_path / "learn.jsonl").exists()


_bad_configs = st.one_of(
    st.just({"grid": {"seed": [0]}}),                                      # no command
    st.just({"command": "sample"}),                                        # no grid
    st.just({"command": "sweep", "grid": {"seed": [0]}}),                  # recursion
    st.builds(lambda k: {"command": "sample", "grid": {"seed": [0]}, k: 1},
              st.text("abcxyz_", min_size=1, max_size=6).filter(
                  lambda k: k not in {"command", "name", "options", "grid", "metrics", "positional", "group_by",
                                      "description"})),
    st.builds(lambda v: {"command": "sample", "grid": {"seed": v}},
              st.one_of(st.just([]), st.just([0, 0]), st.just([[1]]), st.just({"range": [0]}),
                        st.just({"range": ["a", 2]}), st.just({"step": 1}))),
    st.just({"command": "sample", "grid": {"seed": [0]}, "options": {"seed": 1}}),
    st.just({"command": "sample", "grid": {"seed": [0]}, "group_by": ["method"]}),
    st.just({"command": "sample", "grid": {"seed": [0]}, "metrics": {"m": 3}}),
    st.just({"command": "sample", "grid": {"seed": [0]}, "options": {"n": [1, 2]}}),
    st.just({"command": "sample", "grid": "seed"}),
)


@settings(max_examples=40, deadline=None)
@given(cfg=_bad_configs)
def test_bad_configs_are_refused_by_name(cfg):
    with pytest.raises(ConfigError):
        Sweep.from_dict(cfg, source="bad.toml")


def test_bad_toml_is_a_file_format_error(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("command = \n")
    with pytest.raises(FileFormatError, match="bad.toml"):
        Sweep.from_toml(path)


@pytest.mark.slow
def test_ray_sweep_with_two_workers_equals_the_commands_run_one_by_one(tmp_path, monkeypatch):
    ray = pytest.importorskip("ray")
    monkeypatch.chdir(tmp_path)
    sw = Sweep.from_dict({"command": "learn", "options": {"task": "anbn", "iterations": 2, "samples": 10, "trials": 1},
                          "grid": {"seed": [0, 1], "method": ["npg", "reinforce"]}})
    run = run_sweep(sw, tmp_path / "r.jsonl", workers=2)  # starts and stops its own local Ray
    assert not ray.is_initialized()
    assert not run.failed and run.ran == len(run.records) == 4
    for rec in run.records:
        assert rec["result"] == _one_by_one(rec["argv"])


@pytest.mark.parametrize("name,cells", [("tictactoe", 25), ("induction", 200), ("segmentation", 20)])
def test_the_thesis_protocols_are_valid_sweeps(name, cells):
    from pathlib import Path

    sw = Sweep.from_toml(Path(__file__).resolve().parents[2] / "sweeps" / f"{name}.toml")
    assert len(sw.cells()) == cells
    sw.check()  # every cell's argv parses with the command's own parser


def test_summary_table_escapes_pipes_in_names():
    sw = Sweep.from_dict({"command": "sample", "positional": ["g.txt"], "grid": {"seed": [0], "method": ["a|b"]},
                          "metrics": {"E|T|": "x"}})
    rows = summarize(sw, [{"key": "k", "status": "ok", "cell": {"seed": 0, "method": "a|b"}, "result": {"x": 2.0}}])
    head, rule, row = summary_markdown(sw, rows).splitlines()
    assert head == "| method | E\\|T\\| |" and row == "| a\\|b | 2 ± – (n=1) |"
    assert len(rule.split("|")) == len(head.replace("\\|", "").split("|"))
