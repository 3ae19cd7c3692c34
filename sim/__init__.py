"""Simulation: pybullet scenes, pytorch-kinematics arms, games, demonstration generators with
ground truth, collision maps and rendering.  Import the submodules you need, e.g.
``from sim import robots, scenes, demos``.
"""
