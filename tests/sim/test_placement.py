"""GR 4.1 on the simulated Panda: produced tic-tac-toe turns, executed in pybullet."""

import pytest
import torch

from pgm.errors import ConfigError, DataError
from pgm.models.attributes import JUMP_TOLERANCE
from pgm.sim import placement, robots, scenes

F64 = torch.float64


@pytest.fixture(scope="module")
def grammar():
    return placement.turn_grammar()


@pytest.mark.parametrize("supply", ["near", "far"])
def test_every_field_is_produced_and_the_pick_follows_the_stone(grammar, supply):
    arm = robots.panda()
    for field in range(9):
        prod, cart = placement.produce_turn(field, supply, grammar=grammar)
        assert prod.producible and prod.message is None
        assert prod.sequence[0] == f"pick_{supply}" and prod.sequence[1:] in (
            ("close", "place_left", "open", "home"), ("close", "place_right", "open", "home"))
        # place_left reaches the columns 0-1, place_right the columns 1-2
        assert field % 3 in ((0, 1) if prod.sequence[2] == "place_left" else (1, 2))
        assert prod.max_jump < JUMP_TOLERANCE
        # the pick ends at the stone and the place at the field (gripper down)
        b = prod.boundaries.tolist()
        hand = arm.fk(prod.trajectory[[b[0], b[2]]])[0]
        assert (hand[0] - torch.tensor(cart["stone"], dtype=F64)).norm() < 2e-3
        assert (hand[1] - torch.tensor(cart["field"], dtype=F64)).norm() < 2e-3
        assert prod.trajectory[0].allclose(placement.home_configuration(), atol=1e-6)


@pytest.mark.parametrize("field,supply", [(0, "near"), (4, "far"), (8, "far")])
def test_executed_turn_puts_the_stone_on_the_field(grammar, field, supply):
    prod, cart = placement.produce_turn(field, supply, grammar=grammar)
    result = placement.place_stone(prod, cart["field"])
    assert result["stone"] == f"stone_{supply}_0"
    assert result["placed_field"] == field
    assert result["placement_error_m"] < placement.PLACEMENT_TOLERANCE
    assert not [c for c in result["collisions"] if c["body"] in ("table", "board")]


def test_targets_nobody_reaches_give_the_empty_sequence_and_a_message(grammar):
    with pytest.raises(ConfigError, match="off the board"):  # beside the board: a bad input
        placement.produce_turn(field_pos=[0.55, 0.5, 0.02], grammar=grammar)
    # a stone beyond the supplies: neither pick primitive reaches it
    prod, _ = placement.produce_turn(4, stone_pos=[0.50, 0.45, 0.02], grammar=grammar)
    assert not prod.producible and prod.sequence == () and prod.trajectory.shape[0] == 0
    assert "'stone'" in prod.message and "0.450" in prod.message
    with pytest.raises(DataError, match="nothing to execute"):
        placement.place_stone(prod)


def test_bad_targets_are_clear_errors(grammar):
    with pytest.raises(ConfigError, match="field"):
        placement.produce_turn(9, grammar=grammar)
    with pytest.raises(ConfigError, match="exactly one"):
        placement.produce_turn(1, field_pos=[0.5, 0.0, 0.02], grammar=grammar)
    with pytest.raises(ConfigError, match="supply"):
        placement.produce_turn(1, "middle", grammar=grammar)
    with pytest.raises(DataError, match="NaN"):
        placement.produce_turn(field_pos=[0.5, float("nan"), 0.02], grammar=grammar)
    with pytest.raises(DataError, match="3 coordinates"):
        placement.produce_turn(field_pos=[0.5, 0.0], grammar=grammar)


def test_stone_and_field_positions_are_the_scene_geometry():
    with scenes.tictactoe_scene(board=".........") as s:
        poses = s.object_poses()
    for supply in ("near", "far"):
        for k in range(4):
            assert torch.tensor(poses[f"stone_{supply}_{k}"][:2], dtype=F64).allclose(
                placement.stone_position(supply, k)[:2], atol=1e-6)
    assert placement.field_position(4)[:2].allclose(torch.tensor(scenes.BOARD_CENTER[:2], dtype=F64))
