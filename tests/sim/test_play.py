"""Behaviour executed in pybullet: a tic-tac-toe turn of the attributed grammar, the physical
board read back, outcome tests, bimanual cleaning with and without arm contact."""

import pytest
import torch

from pgm.errors import DataError
from pgm.grammar import Grammar
from pgm.models.cleaning import collides
from pgm.sim import play, scenes
from pgm.sim.collision import collision_map
from pgm.sim.demos import TICTACTOE_GRAMMAR


def test_outcome_test_accepts_and_rejects():
    exact = {"win": 0.5, "draw": 0.3, "loss": 0.2}
    assert play.outcome_test({"win": 50, "draw": 30, "loss": 20}, exact) > 0.9
    assert play.outcome_test({"win": 100, "draw": 0, "loss": 0}, exact) < 1e-6
    assert play.outcome_test({"win": 3, "draw": 0, "loss": 1}, {"win": 1.0, "draw": 0.0, "loss": 0.0}) == 0.0


def test_physical_board_reads_stones_back():
    with scenes.tictactoe_scene(board=".........") as s:
        a = play._spawn_stone(s, 4, "x")
        b = play._spawn_stone(s, 2, "o")
        board, err = play.physical_board(s, {a: "x", b: "o"})
        assert board == "..o.x...." and err < 1e-3
        p = scenes._bullet()
        p.resetBasePositionAndOrientation(s.bodies[a], [0.55 + 0.05, 0.0, 0.02], [0, 0, 0, 1], physicsClientId=s.client)
        board, err = play.physical_board(s, {a: "x", b: "o"})
        assert err > 0.04  # moved half a field: no longer within the 2 cm tolerance
        assert err > play.TOLERANCE


@pytest.mark.slow
def test_a_produced_turn_puts_the_stone_on_its_field():
    from pgm.sim.placement import turn_library

    mg = play.turn_movement_grammar(Grammar.from_text(TICTACTOE_GRAMMAR), turn_library(0))
    g = torch.Generator().manual_seed(0)
    supply = list(play._SUPPLY_ORDER)
    with scenes.tictactoe_scene(board=".........") as s:
        prod, res, body = play._x_move(s, mg, ".........", 5, supply, g, None, "t")
        play._settle(s)
        board, err = play.physical_board(s, {body: "x"})
    assert prod.sequence[0].startswith("pick") and prod.sequence[2].startswith("place")
    assert len(supply) == 7 and body is not None
    assert board == ".....x..." and err < play.TOLERANCE
    assert res.collisions == []


def test_turn_keywords_and_arm_check():
    assert play.turn_keywords(("pick_a", "close", "place_b")) == {"pick_a": "stone", "place_b": "field"}
    with pytest.raises(Exception, match="not a primitive"):
        play.turn_keywords(("a",), {"b": "stone"})
    from pgm.promp import Library, ProMP

    lib = Library((ProMP.fit([torch.zeros(10, 2, dtype=torch.float64) + 0.01 * torch.randn(10, 2, dtype=torch.float64)
                              for _ in range(3)], n_basis=3),), names=("pick",))
    with pytest.raises(DataError, match="the library has 2 DoFs but the panda arm has 9"):
        play.check_arm_library(lib)


@pytest.mark.slow
def test_cleaning_step_free_by_the_map_has_no_contact_and_fills_the_baskets():
    cmap = collision_map()
    step = (1, 8)  # left arm o on field 1, right arm x on field 8
    assert not collides(step, cmap)
    r = play.run_cleaning(".o......x", [step])
    assert r["steps"] == r["plan_steps"] == 1
    assert r["contacts"] == 0 and r["min_distance_m"] > 0
    assert r["all_in_basket"] and set(r["markers_in_basket"]) == {"stone_field_1_o", "stone_field_8_x"}


@pytest.mark.slow
def test_cleaning_step_the_map_forbids_makes_the_arms_touch():
    cmap = collision_map()
    step = (4, 0)
    assert collides(step, cmap)
    r = play.run_cleaning("x...o....", [step])
    assert r["contacts"] > 0  # the contact check can fail


def test_cleaning_refuses_illegal_plans():
    with pytest.raises(DataError, match="leaves markers"):
        play.run_cleaning(".o......x", [(1, None)])
    with pytest.raises(DataError, match="no o there"):
        play.run_cleaning(".o......x", [(2, 8)])
