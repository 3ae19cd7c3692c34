"""The toolbox demonstrations of the task registry name their own candidate heuristic (issue 13
item 3): ``with_candidates()`` and the ``pgm sim demos`` → ``pgm segment --data`` files work
without hand glue, and the candidates are the true handover boundaries."""

import pytest
import torch

from pgm.sim import demos
from pgm.sim.tasks import get, load_demo_task, load_task_npz, save_task_npz


@pytest.fixture(scope="module")
def toolbox():
    return load_demo_task("toolbox", seed=0, n=1)  # one demonstration: 8 handovers, 39 boundaries


def test_registry_toolbox_names_its_heuristic_and_rate(toolbox):
    assert get("toolbox", "demos").loader == "pgm.sim.demos:toolbox_demos"
    assert toolbox.dt == demos.TOOLBOX_DT
    assert toolbox.heuristic == demos.TOOLBOX_HEURISTIC[0]
    assert toolbox.heuristic_params == {**demos.TOOLBOX_HEURISTIC[1], "dt": demos.TOOLBOX_DT}
    assert toolbox.translation_invariant and toolbox.meta["probs"] == {**demos.PROBS_SETTINGS, "max_skip": 3}
    # the tic-tac-toe demonstrations keep their own (slower) rest threshold
    assert demos.make_demos("tictactoe", seed=0, n=1).heuristic_params["threshold"] == demos.REST_HEURISTIC[1]["threshold"]


def test_candidates_find_the_true_handover_boundaries(toolbox):
    """Nine in ten true boundaries (40 primitives per demonstration) have a candidate within 2
    samples, and there are about as many candidates as boundaries (not an over-segmentation of
    hundreds)."""
    t = toolbox.with_candidates()
    hit = total = 0
    for c, b in zip(t.candidates, t.true_boundaries):
        d = (b[:, None] - c[None, :]).abs().min(1).values
        hit += int((d <= 2).sum())
        total += b.numel()
        assert b.numel() - 3 <= c.numel() <= b.numel() + 5
    assert hit >= 0.9 * total
    # the tic-tac-toe threshold finds fewer: at 25 Hz a transition's slowest (smoothed) sample
    # can already move faster than 0.015 rad/s (mostly give -> open)
    import dataclasses

    slow = dataclasses.replace(toolbox, heuristic_params={**toolbox.heuristic_params, "threshold": 0.015})
    slow_hit = 0
    for c, b in zip(slow.with_candidates().candidates, t.true_boundaries):
        slow_hit += int(((b[:, None] - c[None, :]).abs().min(1).values <= 2).sum())
    assert slow_hit < hit


def test_every_home_to_take_transition_has_a_candidate(toolbox):
    """The demonstrator pauses at home between handovers (:data:`TOOLBOX_HOLD`), so every
    ``home → take`` transition rests and gets a candidate within 2 samples: without the pause
    some had none and ProbS learned ``home take`` as one extra primitive."""
    t = toolbox.with_candidates()
    n = 0
    for c, b, lab in zip(t.candidates, t.true_boundaries, t.true_labels):
        for i, bb in enumerate(b.tolist()):
            if lab[i] == "home":
                n += 1
                assert int((c - bb).abs().min()) <= 2, f"home -> {lab[i + 1]} at {bb} has no candidate"
    assert n == 7  # 8 handovers, 7 of them followed by another


def test_the_pause_belongs_to_home_and_take():
    """Without noise, every ``take`` starts (the first too, so all takes look alike) and every
    ``home`` but the demonstration's last ends with the pause's samples at the home pose."""
    task = demos.make_demos("toolbox", seed=1, n=1, dt=demos.TOOLBOX_DT, noise=0.0)
    x, b, lab = task.demos[0], task.true_boundaries[0], task.true_labels[0]
    edges = [0] + b.tolist() + [x.shape[0] - 1]
    h = round(demos.TOOLBOX_HOLD / demos.TOOLBOX_DT)
    home = x[0]
    assert not torch.allclose(x[-2], home)  # the last home ends the demonstration without a pause
    for k, name in enumerate(lab):
        s, e = edges[k], edges[k + 1]
        if name.startswith("take_"):
            assert torch.allclose(x[s: s + h + 1], home.expand(h + 1, -1)) and not torch.allclose(x[s + h + 1], home)
        if name == "home" and k < len(lab) - 1:
            assert torch.allclose(x[e - h: e + 1], home.expand(h + 1, -1)) and not torch.allclose(x[e - h - 1], home)


def test_demonstration_file_keeps_the_heuristic(toolbox, tmp_path):
    path = tmp_path / "toolbox.npz"
    save_task_npz(toolbox, path)
    back = load_task_npz(path, find_candidates=True)
    assert back.heuristic == toolbox.heuristic and back.heuristic_params == toolbox.heuristic_params
    assert all(torch.equal(a, b) for a, b in zip(back.candidates, toolbox.with_candidates().candidates))


@pytest.mark.slow
def test_chain_on_a_formerly_split_seed_abstracts_both_turns():
    """The whole toolbox chain of ``benchmarks/toolbox_pipeline.py`` on seed 2, whose ProbS
    learned ``home take`` as an extra primitive before the demonstrator paused at home: no
    learned primitive is a second ``home`` or ``take``, the boundaries are found, and the induced
    grammar has a nonterminal for each part's whole learned handover (about 15 s of CPU)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "toolbox_pipeline.py"
    spec = importlib.util.spec_from_file_location("toolbox_pipeline", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    row = mod.run_seed(2)
    assert not [n for n in row["names"] if n.startswith(("home_", "take_board_", "take_screw_"))], row["names"]
    assert row["f1"] >= 0.99
    assert row["abstracted"] == {"board": True, "screw": True}, row["grammar"]
