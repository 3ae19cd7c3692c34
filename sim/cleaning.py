"""Compatibility alias: the rules of bimanual cleaning (boards, legal steps, collisions of a
step under a collision map, the minimum number of steps) are part of the task's model and live
in :mod:`pgm.models.cleaning`; import them from there::

    from pgm.models.cleaning import apply_step, check_plan, legal_steps, min_steps

The simulator keeps what is physical: the bimanual cell (:mod:`pgm.sim.scenes`) and the
collision map it yields (:func:`pgm.sim.collision.collision_map`), which the rules take as
data.  The names below are the same objects as in :mod:`pgm.models.cleaning`.
"""

from pgm.models.cleaning import (  # noqa: F401
    Step, apply_step, check_collision_map, check_plan, cleaning_boards, collides, legal_boards,
    legal_steps, max_matching, min_steps, o_fields, x_fields,
)

__all__ = [
    "Step", "apply_step", "check_collision_map", "check_plan", "cleaning_boards", "collides",
    "legal_boards", "legal_steps", "max_matching", "min_steps", "o_fields", "x_fields",
]
