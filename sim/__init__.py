"""Simulation: pybullet scenes, pytorch-kinematics arms, demonstration generators with ground
truth, collision maps, execution and rendering (the games' rules are part of the task models in
:mod:`pgm.models`).  The main entry points are imported lazily; import submodules as
``pgm.sim.<name>``::

    from pgm.sim import make_demos, make_scene, collision_map
    from pgm.sim import robots, scenes, demos

Always import this package as ``pgm.sim`` (its folder is ``sim/`` in the repository).
"""

from pgm._lazy import lazy_exports

_EXPORTS = {
    "make_demos": "pgm.sim.demos",
    "make_scene": "pgm.sim.scenes",
    "collision_map": "pgm.sim.collision",
    "Robot": "pgm.sim.robots",
    "panda": "pgm.sim.robots",
    "kuka": "pgm.sim.robots",
    "render_task": "pgm.sim.render",
    "produce_turn": "pgm.sim.placement",
    "place_stone": "pgm.sim.placement",
    "play_tictactoe": "pgm.sim.play",
    "run_cleaning": "pgm.sim.play",
}

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
__all__ = sorted(_EXPORTS)
