"""Timing feasibility: torques against a hand-summed gravity oracle; solve_trajectory."""

from __future__ import annotations

import dataclasses

import numpy as np
import pybullet as p
import pytest

from sewtwin.cell import load_cell
from sewtwin.plan import plan_cell
from sewtwin.sim.feasibility import time_scale
from sewtwin.sim.ik import solve_trajectory
from sewtwin.sim.scene import Scene


@pytest.fixture(scope="module")
def hat():
    return load_cell()


def test_static_pose_torque_is_the_gravity_moment(hat):
    """A path that stands still: the torque check sees exactly the gravity moments.

    Oracle: tau_j = axis_j . sum over the links after joint j of (c_link - o_j) x m_link g,
    with the link masses from pybullet's dynamics info and their centres of mass from
    getLinkState.
    """
    traj = plan_cell(hat)
    n = 5
    rng = np.random.default_rng(1234)
    with Scene(hat) as sc:
        ch = sc.chain
        q = hat.arm.home + rng.uniform(-0.3, 0.3, ch.n)
        still = dataclasses.replace(
            traj, t=np.linspace(0, 1, n), u=traj.u[:n], segment=traj.segment[:n],
            sewing=traj.sewing[:n], p_pbase=traj.p_pbase[:n], p_world=traj.p_world[:n],
            q_world=traj.q_world[:n], theta=np.tile(traj.theta[0], (n, 1)),
            feed=traj.feed[:n], needle_rate=traj.needle_rate[:n])
        res = time_scale(sc, still, np.tile(q, (n, 1)))
        assert not res.slowdowns
        assert np.all(res.qd_max < 1e-12)
        sc.set_arm(q)
        g = np.array([0, 0, -9.81])
        nl = p.getNumJoints(sc.arm_id, physicsClientId=sc.client)
        F, _ = ch.frames(q)
        axes = np.einsum("kij,kj->ki", F[:, :3, :3], ch._axes)
        # joint index in pybullet of each chain joint and the links that hang on it
        idx = sc._arm_q_index
        tau = np.zeros(ch.n)
        for link in range(nl):
            m = p.getDynamicsInfo(sc.arm_id, link, physicsClientId=sc.client)[0]
            c = np.array(p.getLinkState(sc.arm_id, link, computeForwardKinematics=True,
                                        physicsClientId=sc.client)[0])
            for k, j in enumerate(idx):
                if link >= j:          # serial chain: links numbered outward
                    tau[k] += axes[k] @ np.cross(c - F[k, :3, 3], m * g)
    # the motor must supply the opposite of the gravity moment
    np.testing.assert_allclose(res.tau_max, np.abs(tau), rtol=1e-4, atol=1e-3)


def test_solve_trajectory_fills_joints_for_plan_joints(hat, tmp_path):
    traj = plan_cell(hat)
    out = solve_trajectory(hat, traj)
    assert out.joints.shape == (len(traj), 6)
    f = out.write(tmp_path / "plan.csv")
    header = f.read_text().splitlines()[0].split(",")
    assert header[-6:] == [f"q{k}" for k in range(1, 7)]
    with Scene(hat) as sc:
        err = max(np.linalg.norm(sc.T_world_needle(q)[:3, 3] - pw)
                  for q, pw in zip(out.joints, traj.p_world))
    assert err <= 1e-9


def test_joint_spline_exact_per_seam_and_c1(hat):
    from scipy.interpolate import CubicSpline

    from sewtwin.sim.feasibility import joint_spline, spline_breaks

    traj = plan_cell(hat)
    rng = np.random.default_rng(1234)
    q = np.cumsum(rng.normal(0, 0.02, (len(traj), 3)), axis=0)
    sp = joint_spline(traj.t, q, traj.sewing)
    np.testing.assert_allclose(sp(traj.t), q, atol=1e-12)
    br = spline_breaks(traj.sewing)
    assert br == [traj.segment_slice("crown").stop - 1, traj.segment_slice("brim").start]
    # each seam is its own not-a-knot spline: identical inside it
    for name in ("crown", "brim"):
        sl = traj.segment_slice(name)
        ref = CubicSpline(traj.t[sl], q[sl], axis=0)
        tt = np.linspace(traj.t[sl.start], traj.t[sl.stop - 1], 500)[1:-1]
        np.testing.assert_allclose(sp(tt, 1), ref(tt, 1), atol=1e-9)
    # C1 at the breaks
    for b in br:
        eps = 1e-9
        np.testing.assert_allclose(sp(traj.t[b] - eps, 1), sp(traj.t[b] + eps, 1), atol=1e-6)
