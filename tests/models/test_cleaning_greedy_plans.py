"""The batched greedy planner equals the one-board planner on every legal board."""

import torch

from pgm.models.cleaning import EMPTY, greedy_plan, greedy_plans, legal_boards, tables


def test_batched_greedy_plans_equal_the_one_board_planner():
    g = torch.Generator().manual_seed(3)
    P = int(tables().prods.max()) + 1
    probs = torch.rand(P, generator=g, dtype=torch.float64)
    probs[torch.randperm(P, generator=g)[: P // 3]] = 0.5  # ties: both take the first production
    cmap = torch.rand(9, 9, generator=g) < 0.3
    boards = list(legal_boards()[::37]) + [EMPTY]
    for cm in (None, cmap):
        assert greedy_plans(probs, boards, cm) == [greedy_plan(probs, b, cm) for b in boards]
