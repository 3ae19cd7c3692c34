"""Compatibility alias: the tic-tac-toe rules, symmetries, opponent and exact evaluation are part
of the task's model and live in :mod:`pgm.models.tictactoe`; import them from there::

    from pgm.models.tictactoe import canonical, decode, evaluate_policy, expectimax

The simulator keeps the physical side of the game (the pybullet table in
:mod:`pgm.sim.scenes`, the demonstrations of playing in :mod:`pgm.sim.demos`).  The names below
are the same objects as in :mod:`pgm.models.tictactoe`.
"""

from pgm.models.tictactoe import (  # noqa: F401
    EMPTY, GENERATORS, LINES, Evaluation, PolicyFn, apply_word, canonical, check_board, decode,
    empty_fields, evaluate_policy, expectimax, is_x_to_move, opponent, place, reachable_states,
    symmetries, transform, winner, x_states,
)

__all__ = [
    "EMPTY", "GENERATORS", "LINES", "Evaluation", "PolicyFn", "apply_word", "canonical", "check_board",
    "decode", "empty_fields", "evaluate_policy", "expectimax", "is_x_to_move", "opponent", "place",
    "reachable_states", "symmetries", "transform", "winner", "x_states",
]
