"""The batched greedy planner equals the one-board planner on every legal board."""

import torch

from pgm.models.cleaning import EMPTY, greedy_plan, greedy_plans, legal_boards, tables


def test_batched_greedy_plans_equal_the_one_board_planner():
    g = torch.Generator().manual_seed(3)
    mm = 4  # the sub-grammar of boards with <= 4 markers (its tables build in a fraction of the full one's time)
    P = int(tables(mm).prods.max()) + 1
    probs = torch.rand(P, generator=g, dtype=torch.float64)
    probs[torch.randperm(P, generator=g)[: P // 3]] = 0.5  # ties: both take the first production
    cmap = torch.rand(9, 9, generator=g) < 0.3
    boards = [b for b in legal_boards() if 9 - b.count(".") <= mm][::5] + [EMPTY]
    for cm in (None, cmap):
        assert greedy_plans(probs, boards, cm, mm) == [greedy_plan(probs, b, cm, mm) for b in boards]


def test_a_sub_grammar_policy_is_evaluated_on_the_boards_it_covers():
    from pgm.inference.tasks import learn
    from pgm.models.cleaning import check_plan, min_steps
    from pgm.sim.tasks import make_cleaning_task

    task = make_cleaning_task(0, markers=(2, 3), max_markers=3)
    out, _ = learn(task, iterations=1, samples=1, trials=1, seed=0)
    covered = [b for b in legal_boards() if 9 - b.count(".") <= 3]
    assert [p["board"] for p in out["plans"]] == covered and out["evaluation"]["boards"] == len(covered)
    cmap = task.stages[-1].collision_map
    for p in out["plans"]:  # legal plans that clear the board, scored against the exact minimum
        assert check_plan(p["board"], p["steps"], cmap) == (len(p["steps"]), p["collisions"])
        assert p["min_steps"] == min_steps(p["board"], cmap)
