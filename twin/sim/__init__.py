"""The PyBullet twin: the only package that imports pybullet.

Modules: :mod:`~sewtwin.sim.scene` (the cell in pybullet), :mod:`~sewtwin.sim.chain` (float64
kinematics from the URDF), :mod:`~sewtwin.sim.ik` (whole-path IK), :mod:`~sewtwin.sim.feasibility`
(joint speeds and torques, time scaling), :mod:`~sewtwin.sim.collision` (clearances),
:mod:`~sewtwin.sim.run` (physics and kinematic execution), :mod:`~sewtwin.sim.simulate` (all of it,
with metrics and checks), :mod:`~sewtwin.sim.urdfgen` (URDF and mesh generators),
:mod:`~sewtwin.sim.snapshot`, :mod:`~sewtwin.sim.camera` and :mod:`~sewtwin.sim.markers` (rendering).
Import the modules directly; nothing is imported here, so ``import sewtwin`` stays light.
"""
