"""``pgm segment``: JSON contract, --data with and without candidates, errors, plot."""

import json

import numpy as np
import pytest

from pgm.cli import main
from pgm.io import save_demos


def _run(capsys, argv):
    code = main(argv)
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def _toy_npz(path, with_candidates=True):
    rng = np.random.default_rng(0)
    demos, cands = [], []
    for i in range(4):
        parts, c, n, pen = [], [], 0, np.zeros(2)
        for kind in [(i + j) % 2 for j in range(3)]:
            z = np.linspace(0, 1, 20)[:, None]
            shape = np.hstack([3 * z, 2 * np.sin(np.pi * z)]) if kind == 0 else np.hstack([z, -3 * z ** 2])
            piece = pen + shape + 0.01 * rng.standard_normal((20, 2))
            if n:
                piece = piece[1:]
                c.append(n - 1)
            c.append(n + len(piece) // 2)
            parts.append(piece)
            n += len(piece)
            pen = piece[-1]
        x = np.vstack(parts)
        demos.append(x)
        cands.append(np.array(sorted(v for v in c if 0 < v < len(x) - 1)))
    save_demos(path, demos, cands if with_candidates else None)
    return demos, cands


def test_segment_data_json(tmp_path, capsys):
    f = tmp_path / "demos.npz"
    demos, cands = _toy_npz(f)
    code, out, err = _run(capsys, ["segment", "--data", str(f), "--translation-invariant", "--n-basis", "6",
                                   "--max-iter", "4", "--seed", "1", "--json"])
    assert code == 0, err
    res = json.loads(out)
    assert set(res) >= {"n_primitives", "demos", "encoding_bits", "log_likelihood", "iterations"}
    assert len(res["demos"]) == 4 and len(res["encoding_bits"]) == 4
    for d, x, c in zip(res["demos"], demos, cands):
        segs = d["segments"]
        assert segs[0][0] == 0 and segs[-1][1] == len(x)
        assert all(a[1] == b[0] for a, b in zip(segs, segs[1:]))
        assert {s[0] for s in segs[1:]} <= set(c.tolist())
        assert all(0 <= s[2] < res["n_primitives"] for s in segs)
    assert res["encoding_bits"][0] == len(res["demos"][0]["segments"]) * int(np.ceil(np.log2(res["n_primitives"])))


def test_segment_em_gmm_keeps_candidates_and_heuristic_without_candidates(tmp_path, capsys):
    f = tmp_path / "plain.npz"
    _toy_npz(f, with_candidates=False)
    code, out, err = _run(capsys, ["segment", "--data", str(f), "--method", "em-gmm", "--n-basis", "5",
                                   "--heuristic", "curvature:threshold=1.0", "--json"])
    assert code == 0, err
    res = json.loads(out)
    assert [len(d["segments"]) - 1 for d in res["demos"]] == res["n_candidates"]
    assert res["method"] == "em-gmm"


def test_segment_task_with_ground_truth_and_plot(tmp_path, capsys):
    plot = tmp_path / "seg.png"
    code, out, err = _run(capsys, ["segment", "--task", "letters", "--words", "aau,uya,yay", "--method", "em-gmm",
                                   "--json", "--plot", str(plot)])
    assert code == 0, err
    res = json.loads(out)
    assert res["task"] == "letters" and 0.0 <= res["boundary_f1"] <= 1.0 and -1.0 <= res["ari"] <= 1.0
    assert res["translation_invariant"] is True
    assert plot.stat().st_size > 1000 and plot.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("argv, needle", [
    (["segment", "--task", "no-such-task", "--json"], "unknown segmentation task"),
    (["segment", "--data", "/nonexistent/file.npz", "--json"], "file.npz"),
    (["segment", "--task", "letters", "--heuristic", "nope", "--json"], "unknown candidate heuristic"),
    (["segment", "--task", "chair", "--words", "aa", "--json"], "--words"),
    (["segment", "--task", "letters", "--max-iter", "0", "--json"], "--max-iter"),
    (["segment", "--json"], "required"),
    (["segment", "--task", "letters", "--max-span", "0", "--json"], "--max-span"),
    (["segment", "--task", "letters", "--max-skip", "-1", "--json"], "--max-skip"),
])
def test_segment_bad_input_is_one_line_exit_2(argv, needle, capsys):
    code, out, err = _run(capsys, argv)
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and needle in err


def test_segment_nan_data(tmp_path, capsys):
    f = tmp_path / "bad.npz"
    np.savez(f, demo_000=np.array([[0.0, 1.0], [np.nan, 2.0], [1.0, 2.0], [2.0, 3.0]]))
    code, out, err = _run(capsys, ["segment", "--data", str(f), "--json"])
    assert code == 2 and "NaN" in err and len(err.strip().splitlines()) == 1


def test_segment_max_skip_bounds_the_segments(tmp_path, capsys):
    """--max-skip 0 leaves only the over-segmentation: every candidate becomes a transition."""
    f = tmp_path / "demos.npz"
    demos, cands = _toy_npz(f)
    code, out, err = _run(capsys, ["segment", "--data", str(f), "--translation-invariant", "--n-basis", "6",
                                   "--max-iter", "2", "--max-skip", "0", "--init", "prior", "--json"])
    assert code == 0, err
    res = json.loads(out)
    assert [[s[0] for s in d["segments"][1:]] for d in res["demos"]] == [c.tolist() for c in cands]
    code, out, err = _run(capsys, ["segment", "--data", str(f), "--translation-invariant", "--n-basis", "6",
                                   "--max-iter", "2", "--max-span", "1000", "--init", "prior", "--json"])
    assert code == 0, err
