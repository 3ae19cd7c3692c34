"""Tic-tac-toe rules, symmetries, opponent and exact evaluation; cleaning steps and the
minimum number of steps (against brute-force search).

The rules are part of the tasks' models (pgm.models.tictactoe, pgm.models.cleaning);
pgm.sim.tictactoe and pgm.sim.cleaning keep the old names as aliases of the same objects."""

import itertools
import random

import pytest
import torch

from pgm.errors import DataError
from pgm.models import cleaning as cl
from pgm.models import tictactoe as ttt


def test_symmetries_form_the_dihedral_group():
    syms = ttt.symmetries()
    perms = {p for _, p in syms}
    assert len(perms) == 8
    for a, b in itertools.product(perms, perms):  # closed under composition
        assert tuple(a[b[i]] for i in range(9)) in perms
    # a word's permutation is the composition of its generators applied in order
    for word, perm in syms:
        board = "xo.x..o.x"
        assert ttt.apply_word(board, word) == ttt.transform(board, perm)
    assert ttt.transform("x........", ttt.GENERATORS["r"]) == "..x......"  # clockwise
    assert ttt.transform(".x.......", ttt.GENERATORS["m"]) == "...x....."  # transposition


def test_canonical_is_invariant_and_reached_by_its_word():
    rng = random.Random(0)
    for b in rng.sample(ttt.x_states(), 200):
        c, word, perm = ttt.canonical(b)
        assert ttt.apply_word(b, word) == c
        for _, p in ttt.symmetries():
            assert ttt.canonical(ttt.transform(b, p))[0] == c


def test_decode_maps_the_canonical_field_back():
    rng = random.Random(1)
    for b in rng.sample(ttt.x_states(), 300):
        c, word, perm = ttt.canonical(b)
        for f in ttt.empty_fields(c):
            g = ttt.decode(b, list(word) + [str(f)])
            assert b[g] == "."
            # marking g on b is the same position as marking f on c, up to the transformation
            assert ttt.apply_word(ttt.place(b, g, "x"), word) == ttt.place(c, f, "x")


def test_x_states_are_the_legal_x_to_move_boards():
    legal = cl.legal_boards()
    assert len(legal) == 5478  # the number of legal tic-tac-toe positions
    expected = {b for b in legal if ttt.is_x_to_move(b)}
    assert set(ttt.x_states()) == expected


def test_opponent_wins_else_blocks_else_random():
    # o can win on field 2 (row 0) although x threatens field 5 as well
    d = dict(ttt.opponent("oo.xx.x.."))
    assert d == {2: 1.0}
    # no win for o: it blocks x's threat on field 2
    d = dict(ttt.opponent("xx.o....."))
    assert d == {2: 1.0}
    d = dict(ttt.opponent("x........"))
    assert set(d) == set(range(1, 9)) and all(abs(p - 1 / 8) < 1e-15 for p in d.values())
    for b in random.Random(2).sample([s for s in cl.legal_boards() if s.count("x") == s.count("o") + 1
                                      and ttt.winner(s) is None and "." in s], 100):
        assert abs(sum(p for _, p in ttt.opponent(b)) - 1) < 1e-12


def test_expectimax_dominates_and_is_attained_by_its_greedy_policy():
    ex = ttt.expectimax()
    uniform = ttt.evaluate_policy(lambda b: [1 / b.count(".") if s == "." else 0.0 for s in b])
    assert ex.expected_return > uniform.expected_return
    assert abs(uniform.win + uniform.draw + uniform.loss - 1) < 1e-12
    rng = random.Random(3)
    for _ in range(5):  # random deterministic policies never beat expectimax
        choice = {}
        pol = lambda b: [1.0 if i == choice.setdefault(b, rng.choice(ttt.empty_fields(b))) else 0.0 for i in range(9)]
        assert ttt.evaluate_policy(pol).expected_return <= ex.expected_return + 1e-12
    with pytest.raises(DataError):
        ttt.evaluate_policy(lambda b: [1.0] + [0.0] * 8)  # plays the occupied corner eventually


def _brute_min_steps(board, cmap):
    """Breadth-first search over boards with collision-free steps."""
    frontier, depth, seen = {board}, 0, {board}
    while True:
        if "." * 9 in frontier:
            return depth
        nxt = set()
        for b in frontier:
            for st in cl.legal_steps(b):
                if not cl.collides(st, cmap):
                    b1 = cl.apply_step(b, st)
                    if b1 not in seen:
                        seen.add(b1)
                        nxt.add(b1)
        frontier, depth = nxt, depth + 1


def test_min_steps_matches_brute_force_on_random_maps():
    rng = random.Random(4)
    gen = torch.Generator().manual_seed(4)
    boards = [b for b in cl.legal_boards() if b != "." * 9]
    for trial in range(4):
        cmap = torch.rand(9, 9, generator=gen) < [0.2, 0.5, 0.8, 0.65][trial]
        for b in rng.sample(boards, 60):
            assert cl.min_steps(b, cmap) == _brute_min_steps(b, cmap)


def test_steps_and_plans_are_checked():
    cmap = torch.zeros(9, 9, dtype=torch.bool)
    cmap[0, 1] = True
    b = "ox......."
    assert set(cl.legal_steps(b)) == {(None, 1), (0, None), (0, 1)}
    assert cl.check_plan(b, [(0, 1)], cmap) == (1, 1)
    assert cl.check_plan(b, [(0, None), (None, 1)], cmap) == (2, 0)
    with pytest.raises(DataError):
        cl.check_plan(b, [(1, None)], cmap)  # no o on field 1
    with pytest.raises(DataError):
        cl.check_plan(b, [(0, None)], cmap)  # x left on the board
    with pytest.raises(DataError):
        cl.check_collision_map(torch.zeros(3, 3))
    assert cl.min_steps(b, cmap) == 2 and cl.min_steps(b, torch.zeros(9, 9, dtype=torch.bool)) == 1


def test_sim_aliases_are_the_model_rules():
    from pgm.sim import cleaning as sim_cl
    from pgm.sim import tictactoe as sim_ttt

    for alias, model in ((sim_ttt, ttt), (sim_cl, cl)):
        assert alias.__all__
        for name in alias.__all__:
            assert getattr(alias, name) is getattr(model, name), name
