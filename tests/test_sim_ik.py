"""Whole-path IK: accuracy (checked by pybullet's FK too), redundancy, failure reports."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sewtwin.cell import ArmSpec, load_cell
from sewtwin.errors import ReachabilityError
from sewtwin.sim.ik import solve_path
from sewtwin.sim.scene import Scene


@pytest.fixture(scope="module")
def hat():
    return load_cell()


@pytest.fixture(scope="module")
def scene(hat):
    with Scene(hat) as sc:
        yield sc


def _smooth_path(rng, lo, hi, n, centre):
    """A smooth joint path inside [lo, hi] (sum of slow sines around ``centre``)."""
    t = np.linspace(0, 1, n)[:, None]
    k = len(lo)
    amp = 0.25 * np.minimum(hi - lo, 2.0)
    ph = rng.uniform(0, 2 * np.pi, k)
    return np.clip(centre + amp * np.sin(2 * np.pi * 0.7 * t + ph) - amp * np.sin(ph), lo, hi)


def test_chain_fk_and_jacobian_agree_with_pybullet_and_differences(scene):
    rng = np.random.default_rng(1234)
    ch = scene.chain
    worst = 0.0
    for _ in range(30):
        q = rng.uniform(ch.lower, ch.upper)
        scene.set_arm(q)
        worst = max(worst, np.abs(scene.pybullet_T_world_needle() - scene.T_world_needle(q)).max())
        J, T = ch.jacobian(q, scene.T_flange_needle)
        h = 1e-6
        for j in range(ch.n):
            dq = np.zeros(ch.n)
            dq[j] = h
            Tp = ch.forward(q + dq) @ scene.T_flange_needle
            Tm = ch.forward(q - dq) @ scene.T_flange_needle
            np.testing.assert_allclose(J[:3, j], (Tp[:3, 3] - Tm[:3, 3]) / (2 * h), atol=1e-8)
            w = (Rotation.from_matrix(Tp[:3, :3]) * Rotation.from_matrix(Tm[:3, :3]).inv()
                 ).as_rotvec() / (2 * h)
            np.testing.assert_allclose(J[3:, j], w, atol=1e-8)
    assert worst < 1e-6   # pybullet's wheel computes link states in single precision


def test_path_solved_to_tolerance_and_checked_by_pybullet(scene, hat):
    rng = np.random.default_rng(1234)
    ch = scene.chain
    q_true = _smooth_path(rng, ch.lower + 0.3, ch.upper - 0.3, 60, hat.arm.home)
    T = np.stack([scene.T_world_needle(q) for q in q_true])
    res = solve_path(scene, T, ["synthetic"] * len(T), home=q_true[0] + 0.05)
    assert res.pos_err.max() <= 1e-9 and res.rot_err.max() <= 1e-8
    # the same branch as the generating path: no jumps
    assert np.abs(res.q - q_true).max() < 1e-6
    assert res.max_step <= np.abs(np.diff(q_true, axis=0)).max() + 1e-6
    for i in range(0, len(T), 7):
        scene.set_arm(res.q[i])
        Tp = scene.pybullet_T_world_needle()
        assert np.linalg.norm(Tp[:3, 3] - T[i, :3, 3]) < 1e-6
        assert (Rotation.from_matrix(Tp[:3, :3]).inv() * Rotation.from_matrix(T[i, :3, :3])
                ).magnitude() < 2e-6


def test_redundant_arm_least_norm(hat):
    rng = np.random.default_rng(1234)
    tool = np.eye(4)
    tool[2, 3] = 0.2
    arm = ArmSpec(urdf="pybullet_data:kuka_iiwa/model.urdf", T_world_base=np.eye(4),
                  flange_link="lbr_iiwa_link_7", T_flange_needle=tool, home=None)
    cell = dataclasses.replace(hat, arm=arm)
    with Scene(cell) as sc:
        ch = sc.chain
        assert ch.n == 7
        centre = np.array([0.2, 0.6, 0.0, -1.2, 0.0, 0.9, 0.0])
        q_true = _smooth_path(rng, ch.lower + 0.4, ch.upper - 0.4, 40, centre)
        T = np.stack([sc.T_world_needle(q) for q in q_true])
        res = solve_path(sc, T, home=q_true[0])
        assert res.pos_err.max() <= 1e-9 and res.rot_err.max() <= 1e-8
        assert res.limit_margin > 0
        # least-norm steps (plus a small null-space pull): no larger than the generating
        # path's own steps, which are one solution of the same poses
        gen = np.linalg.norm(np.diff(q_true, axis=0), axis=1).max()
        assert np.linalg.norm(np.diff(res.q, axis=0), axis=1).max() <= 1.5 * gen
        for i in (0, 20, 39):
            sc.set_arm(res.q[i])
            assert np.linalg.norm(sc.pybullet_T_world_needle()[:3, 3] - T[i, :3, 3]) < 1e-6


def test_unreachable_nodes_are_reported_by_index_and_segment(scene, hat):
    rng = np.random.default_rng(1234)
    ch = scene.chain
    q_true = _smooth_path(rng, ch.lower + 0.3, ch.upper - 0.3, 20, hat.arm.home)
    T = np.stack([scene.T_world_needle(q) for q in q_true])
    T[8:11, :3, 3] += [3.0, 0.0, 0.0]       # 3 m further: beyond any reach
    seg = ["crown"] * 10 + ["brim"] * 10
    with pytest.raises(ReachabilityError) as ei:
        solve_path(scene, T, seg, home=q_true[0])
    msg = str(ei.value)
    assert "node 8 (crown)" in msg and "node 9 (crown)" in msg and "node 10 (brim)" in msg
    assert "out of reach" in msg
    res = solve_path(scene, T, seg, home=q_true[0], raise_on_failure=False)
    ok = res.pos_err <= 1e-9
    assert not ok[8:11].any() and ok[:8].all()


def test_joint_limit_is_reported(scene, hat):
    ch = scene.chain
    q_true = np.tile(hat.arm.home, (12, 1))
    j5 = ch.names.index("joint_5")
    q_true[:, j5] = np.linspace(1.7, ch.upper[j5] + 0.2, 12)   # wrist beyond its limit
    T = np.stack([scene.T_world_needle(q) for q in q_true])
    with pytest.raises(ReachabilityError, match="joint_5 at .* outside"):
        solve_path(scene, T, home=q_true[0])


def test_first_node_candidates_are_distinct_exact_solutions(scene, hat):
    from sewtwin.plan import plan_cell
    from sewtwin.sim.ik import first_node_candidates

    T = plan_cell(hat).T_world_needle[0]
    sols = first_node_candidates(scene, T)
    assert len(sols) >= 2          # a 6R arm with a spherical wrist has several branches
    for q in sols:
        assert np.linalg.norm(scene.T_world_needle(q)[:3, 3] - T[:3, 3]) <= 1e-9
        assert np.all(q >= scene.chain.lower) and np.all(q <= scene.chain.upper)
    for a in range(len(sols)):
        for b in range(a):
            assert np.abs(sols[a] - sols[b]).max() > 1e-3
    # without a home, solve_path picks a branch that clears the whole hat path
    res = solve_path(scene, plan_cell(hat).T_world_needle, home=None)
    assert res.pos_err.max() <= 1e-9 and res.limit_margin > 0
