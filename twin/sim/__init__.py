"""The PyBullet twin: the only package that imports pybullet.

Modules: :mod:`~twin.sim.scene` (the cell in pybullet), :mod:`~twin.sim.chain` (float64
kinematics from the URDF), :mod:`~twin.sim.ik` (whole-path IK), :mod:`~twin.sim.feasibility`
(joint speeds and torques, time scaling), :mod:`~twin.sim.collision` (clearances),
:mod:`~twin.sim.run` (physics and kinematic execution), :mod:`~twin.sim.simulate` (all of it,
with metrics and checks), :mod:`~twin.sim.urdfgen` (URDF and mesh generators),
:mod:`~twin.sim.snapshot`, :mod:`~twin.sim.camera` and :mod:`~twin.sim.markers` (rendering).
Import the modules directly; nothing is imported here, so ``import twin`` stays light.
"""
