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
    # the tic-tac-toe threshold finds too few: the home → take transitions never rest that slowly
    import dataclasses

    slow = dataclasses.replace(toolbox, heuristic_params={**toolbox.heuristic_params, "threshold": 0.015})
    assert sum(int(c.numel()) for c in slow.with_candidates().candidates) < 0.8 * total


def test_demonstration_file_keeps_the_heuristic(toolbox, tmp_path):
    path = tmp_path / "toolbox.npz"
    save_task_npz(toolbox, path)
    back = load_task_npz(path, find_candidates=True)
    assert back.heuristic == toolbox.heuristic and back.heuristic_params == toolbox.heuristic_params
    assert all(torch.equal(a, b) for a, b in zip(back.candidates, toolbox.with_candidates().candidates))
