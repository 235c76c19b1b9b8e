"""The hat cell in the twin: physics run, second arm, time scaling, clearance."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from sewtwin.cell import load_cell
from sewtwin.plan import plan_cell
from sewtwin.sim.simulate import simulate


@pytest.fixture(scope="module")
def hat():
    return load_cell()


@pytest.fixture(scope="module")
def physics(hat):
    return simulate(hat, mode="physics")


def test_hat_physics_run_passes_every_check(physics, hat):
    r = physics
    failed = [c.name for c in r.checks if not c.passed]
    assert not failed, failed
    ex = r.metrics["execution"]
    assert ex["tracking_max_sewing_m"] <= 1e-4
    assert ex["feed_rel_error_max"] <= 0.01
    assert r.metrics["ik"]["max_position_error_m"] <= 1e-9
    assert r.metrics["ik"]["max_orientation_error_rad"] <= 1e-8
    # the recording is at 1 kHz and covers the whole trajectory
    assert np.allclose(np.diff(r.recording.t), 1e-3)
    assert r.recording.t[-1] == pytest.approx(r.trajectory.t[-1], abs=1e-3)


def test_measured_relative_speed_recomputed_independently(physics, hat):
    """Needle speed relative to the template from the recorded joints, through pybullet's FK.

    Independent of the twin's own chain: pybullet computes the needle and pbase poses.
    """
    from sewtwin.sim.scene import Scene

    r = physics
    tr, rec = r.trajectory, r.recording
    with Scene(hat) as sc:
        rel = []
        for i in rec.node_sample:
            sc.set_arm(rec.q[i])
            sc.set_positioner(rec.theta[i])
            T_wn = sc.pybullet_T_world_needle()
            T_wp = sc.link_pose(sc.positioner_id, sc.pbase_link_index)
            rel.append(np.linalg.solve(T_wp, T_wn)[:3, 3])
    rel = np.array(rel)
    ts = rec.t[rec.node_sample]
    iv = tr.sewing[:-1] & tr.sewing[1:] & (tr.segment[:-1] == tr.segment[1:])
    iv &= np.diff(ts) > 0.05          # skip the short last steps (1 ms sample rounding)
    v = np.linalg.norm(np.diff(rel, axis=0), axis=1) / np.diff(ts)
    assert np.abs(v[iv] - hat.process.V).max() / hat.process.V < 0.01


def test_tcp_speed_drops_on_the_brim_as_in_fig10(physics, hat):
    s, tr = physics.series, physics.trajectory
    crown, brim = tr.segment_slice("crown"), tr.segment_slice("brim")
    V = hat.process.V
    # crown: template still, world speed = V; brim: the template turns under the needle
    assert np.median(s["v_tcp"][crown]) == pytest.approx(V, rel=0.01)
    assert np.median(s["v_tcp"][brim]) < 0.5 * V


@pytest.mark.parametrize("urdf, flange, base, joints", [
    # six axes, on a 0.15 m pedestal
    ("xarm/xarm6_robot.urdf", "link6", "[0.2, 0.0, 0.15]", [f"joint{k}" for k in range(1, 7)]),
    # seven axes (least-norm IK with a null-space pull), on a 0.2 m pedestal
    ("kuka_iiwa/model.urdf", "lbr_iiwa_link_7", "[0.1, 0.2, 0.2]",
     [f"lbr_iiwa_joint_{k}" for k in range(1, 8)]),
])
def test_second_arm_from_pybullet_data_by_changing_only_the_cell_file(tmp_path, hat, urdf,
                                                                       flange, base, joints):
    text = Path(hat.path).read_text()
    i, j = text.index("arm:"), text.index("positioner:")
    arm = f"""arm:
  urdf: pybullet_data:{urdf}
  base:
    position_m: {base}
    quaternion_xyzw: [0.0, 0.0, 0.0, 1.0]
  flange_link: {flange}
  tool:
    position_m: [0.0, 0.0, 0.2]
    quaternion_xyzw: [0.0, 0.0, 0.0, 1.0]

"""
    f = tmp_path / "arm2.yaml"
    f.write_text(text[:i] + arm + text[j:])
    cell = load_cell(f)
    r = simulate(cell, mode="physics")
    assert r.metrics["arm"]["joints"] == joints
    failed = [c.name for c in r.checks if not c.passed]
    assert not failed, failed
    # the same needle path as the built-in arm's
    np.testing.assert_allclose(r.trajectory.p_world, plan_cell(hat).p_world, atol=1e-12)


def test_time_scaling_keeps_stitch_length(hat):
    traj = plan_cell(hat)
    base = simulate(hat, traj, mode="kinematic")
    lim = base.timing.qd_limit.copy()
    j = int(np.argmax(base.timing.qd_max / lim))
    lim[j] = 0.6 * base.timing.qd_max[j]          # make that joint's limit bind
    r = simulate(hat, traj, mode="kinematic", velocity_limits=lim)
    sd = r.metrics["timing"]["slowdowns"]
    assert sd and all(s["factor"] > 1 for s in sd)
    assert any(s["joint"] == base.metrics["arm"]["joints"][j] for s in sd)
    assert all(s["reason"] == "joint speed" for s in sd)
    assert np.all(r.timing.qd_max <= lim + 1e-9)
    tr = r.trajectory
    assert tr.t[-1] > traj.t[-1]
    # the same geometric path in joint space and on the template
    np.testing.assert_allclose(tr.joints, base.ik.q, atol=1e-12)
    np.testing.assert_allclose(tr.p_pbase, traj.p_pbase, atol=1e-15)
    np.testing.assert_allclose(tr.theta, traj.theta, atol=1e-15)
    # slower feed where slowed, needle rate following: stitch length stays d
    sew = tr.sewing
    assert tr.feed[sew].min() < hat.process.V * 0.99
    np.testing.assert_allclose(60 * tr.feed[sew] / tr.needle_rate[sew], hat.process.d,
                               rtol=1e-12)
    assert r.metrics["execution"]["stitch_rel_error_max"] <= 0.01
    assert r.metrics["execution"]["feed_rel_error_max"] <= 0.01


def test_clearance_detects_a_head_pushed_into_the_template(hat):
    from sewtwin.sim.collision import check_path, collision_pairs
    from sewtwin.sim.ik import solve_path
    from sewtwin.sim.scene import Scene

    traj = plan_cell(hat)
    i = 100
    T = traj.T_world_needle[i].copy()
    T[:3, 3] += 0.012 * T[:3, 2]             # 12 mm along needle Z: into the template
    with Scene(hat) as sc:
        names = [pr.name for pr in collision_pairs(sc)]
        assert "arm:needle / positioner:pbase" not in names
        assert "arm:head / positioner:pbase" in names
        ok = solve_path(sc, traj.T_world_needle[i:i + 1], home=hat.arm.home)
        bad = solve_path(sc, T[None], home=ok.q[0])
        good = check_path(sc, ok.q, traj.theta[i:i + 1])
        hit = check_path(sc, bad.q, traj.theta[i:i + 1])
    assert good.min_clearance > 0.002
    assert hit.min_clearance < 0 and hit.min_pair == "arm:head / positioner:pbase"
    # the head's prongs stop 6 mm behind the needle: 12 mm in means about 6 mm penetration
    assert hit.min_clearance == pytest.approx(good.min_clearance - 0.012, abs=0.0015)


def test_physics_engages_weak_motors_sag(hat):
    """With a fifth of the URDF efforts the arm cannot hold the head up: tracking fails."""
    from sewtwin.sim.ik import solve_path
    from sewtwin.sim.run import needle_poses, run
    from sewtwin.sim.scene import Scene

    traj = plan_cell(hat)
    n = 30                                    # the first 3 s of the crown
    short = dataclasses.replace(
        traj, **{k: getattr(traj, k)[:n] for k in ("t", "u", "segment", "sewing", "p_pbase",
                                                   "p_world", "q_world", "theta", "feed",
                                                   "needle_rate")})
    with Scene(hat) as sc:
        q = solve_path(sc, short.T_world_needle, home=hat.arm.home).q
        full = run(sc, short, q, mode="physics")
        weak = run(sc, short, q, mode="physics", efforts=0.2 * sc.chain.effort)
        err = [np.linalg.norm(needle_poses(sc, r.q)[:, :3, 3]
                              - needle_poses(sc, r.q_cmd)[:, :3, 3], axis=1).max()
               for r in (full, weak)]
    assert err[0] < 1e-6
    assert err[1] > 1e-3          # millimetres of sag: the dynamics and effort caps are real
