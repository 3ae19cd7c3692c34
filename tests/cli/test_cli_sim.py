"""``pgm sim``: render, collision-map and demos subcommands; the simulation demo stage."""

import json
import subprocess
import sys

import numpy as np
import pytest

from pgm.cli import main


def _run(args, capsys):
    code = main(args)
    out, err = capsys.readouterr()
    return code, out, err


def test_render_json(tmp_path, capsys):
    out = tmp_path / "scene.png"
    code, stdout, _ = _run(["sim", "render", "--task", "cleaning", "--out", str(out), "--width", "160", "--height", "120", "--json"], capsys)
    assert code == 0
    res = json.loads(stdout)
    assert res["path"] == str(out) and out.stat().st_size > 2000 and res["distinct_colours"] > 100


def test_collision_map_json_and_plot(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("PGM_CACHE_DIR", str(tmp_path / "cache"))
    plot = tmp_path / "map.png"
    code, stdout, _ = _run(["sim", "collision-map", "--steps", "4", "--method", "capsules", "--json", "--plot", str(plot)], capsys)
    assert code == 0
    res = json.loads(stdout)
    cmap = np.array(res["collision_map"])
    assert cmap.shape == (9, 9) and cmap.dtype == bool
    assert res["n_collisions"] == int(cmap.sum()) and res["margin"] == 0.01
    assert plot.stat().st_size > 1000
    code, stdout, _ = _run(["sim", "collision-map", "--steps", "4", "--method", "capsules", "--json"], capsys)
    assert json.loads(stdout)["cached"] is True


def test_demos_npz_round_trip(tmp_path, capsys):
    from pgm.io import load_demos

    out = tmp_path / "ttt.npz"
    code, stdout, _ = _run(["sim", "demos", "--task", "tictactoe", "-n", "3", "--out", str(out), "--seed", "2", "--json"], capsys)
    assert code == 0
    res = json.loads(stdout)
    assert res["n_demos"] == 3 and res["n_dof"] == 9
    demos, candidates = load_demos(out)
    assert len(demos) == 3 and candidates is None
    with np.load(out, allow_pickle=False) as z:
        labels = json.loads(str(z["labels_json"]))
        assert labels == res["labels"]
        for i in range(3):
            b = z[f"boundaries_{i:03d}"]
            assert len(b) == len(labels[i]) - 1 and (np.diff(b) > 0).all()
            assert [x.shape[0] for x in demos] == res["lengths"]


@pytest.mark.parametrize("args, needle", [
    (["sim", "demos", "--task", "chess", "--out", "x.npz"], "unknown demonstration task"),
    (["sim", "render", "--task", "chess", "--out", "x.png"], "invalid choice: 'chess'"),
    (["sim", "collision-map", "--margin", "-1"], "margin"),
    (["sim"], "required"),
])
def test_bad_input_is_one_line_exit_2(args, needle, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, stdout, err = _run(args, capsys)
    assert code == 2 and stdout == ""
    assert len(err.strip().splitlines()) == 1 and needle in err


def test_subprocess_stdout_is_pure_json(tmp_path):
    """Run as a program: nothing but the JSON object on stdout, no pybullet banner on stderr."""
    out = tmp_path / "s.png"
    proc = subprocess.run([sys.executable, "-m", "pgm", "sim", "render", "--task", "tictactoe", "--out", str(out),
                           "--width", "64", "--height", "48", "--json"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    json.loads(proc.stdout)
    assert "build time" not in proc.stderr


def test_demo_stage_quick(tmp_path, monkeypatch):
    monkeypatch.setenv("PGM_CACHE_DIR", str(tmp_path / "cache"))
    from pgm.cli.demo import DemoContext
    from pgm.cli.sim import demo_stage

    ctx = DemoContext(out=tmp_path / "report", quick=True)
    res = demo_stage(ctx)
    assert res["tictactoe_demos"] == 4
    assert {"sim_tictactoe.png", "sim_cleaning.png", "sim_collision_map.png"} <= set(ctx.figures)
    assert ctx.shared["collision_map"].shape == (9, 9)
    json.dumps(res)
