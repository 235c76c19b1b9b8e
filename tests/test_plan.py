"""The planner on the built-in hat cell: eq. 18 composition, feed relative to the fabric,
orientation, positioner schedule, transitions, file round trips and the CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.optimize import brentq
from scipy.spatial.transform import Rotation

from sewtwin.cell import BUILTIN_HAT as BUILTIN, load_cell
from sewtwin.errors import TrajectoryFileError
from sewtwin.plan import make_plan
from sewtwin.positioner import forward_kinematics
from sewtwin.trajectory import Trajectory, read_trajectory
from sewtwin.transforms import invert_transform


@pytest.fixture(scope="module")
def cell():
    return load_cell()


@pytest.fixture(scope="module")
def plan(cell):
    return make_plan(cell)


def _seg(plan, name):
    return next(s for s in plan.segments if s.name == name)


def test_brim_needle_speed_relative_to_template_is_V(cell, plan):
    """Recover the needle in pbase from the WORLD poses and the positioner angles, project it
    on the seam curve, and measure arc length per step with scipy's quad: V within 1e-6."""
    traj = plan.trajectory
    sl = traj.segment_slice("brim")
    seg = _seg(plan, "brim")
    curve = seg.curve
    T_pbase_world = invert_transform(cell.T_world_temp @ forward_kinematics(
        cell.positioner.dh, traj.theta[sl], cell.positioner.T_last_pbase))
    p_rec = np.einsum("nij,nj->ni", T_pbase_world[:, :3, :3], traj.p_world[sl]) \
        + T_pbase_world[:, :3, 3]
    grid = np.linspace(0, 1, 4001)
    dense = curve.evaluate(grid)
    u_rec = []
    for p in p_rec:
        k = int(np.argmin(np.linalg.norm(dense - p, axis=1)))
        lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
        # foot of the perpendicular: (C(u) - p) . C'(u) = 0, by Brent's root finder
        def g(u):
            C, C1 = curve.derivatives([u], order=1)
            return float(np.dot(C[0] - p, C1[0]))
        ga, gb = g(lo), g(hi)
        if ga * gb > 0:  # the foot is the curve's end point (u = 0 or 1)
            u = lo if abs(ga) < abs(gb) else hi
        else:
            u = brentq(g, lo, hi, xtol=1e-15, rtol=4 * np.finfo(float).eps)
        u_rec.append(u)
        assert np.linalg.norm(curve.evaluate([u])[0] - p) < 1e-9  # the needle is on the seam
    u_rec = np.asarray(u_rec)
    speed = lambda u: float(curve.speed([u])[0])  # noqa: E731
    t = traj.t[sl]
    ds = np.array([quad(speed, a, b, epsabs=1e-15, epsrel=1e-13)[0]
                   for a, b in zip(u_rec[:-2], u_rec[1:-1])])  # last clamped step excluded
    v_rel = ds / np.diff(t)[:-1]
    V = cell.process.V
    assert np.max(np.abs(v_rel - V)) / V < 1e-6
    # The positioner turns the fabric under the needle, so the WORLD speed is far from V
    # (paper Fig. 10: the arm slows down while joint 1 turns).
    v_world = np.linalg.norm(np.diff(traj.p_world[sl], axis=0), axis=1) / np.diff(t)
    assert np.median(v_world) < 0.5 * V
    assert np.all(np.diff(traj.theta[sl, 0]) > 0)  # counter-clockwise


def test_feed_figures(plan):
    s = plan.summary()
    assert s["max_feed_error"] <= 1e-10
    assert s["max_drift_m"] <= 1e-9
    assert s["max_fit_residual_m"] <= 1e-12  # interpolation passes through the points


def test_taylor1_is_measurably_worse(cell):
    s = make_plan(cell, feed_method="taylor1").summary()
    assert s["max_feed_error"] > 1e-4


def test_needle_z_points_straight_down_at_start(plan):
    R0 = Rotation.from_quat(plan.trajectory.q_world[0]).as_matrix()
    np.testing.assert_allclose(R0[:, 2], [0, 0, -1], atol=1e-12)


def test_quaternions_unit_and_sign_continuous(plan):
    q = plan.trajectory.q_world
    assert np.max(np.abs(np.linalg.norm(q, axis=1) - 1)) < 1e-12
    assert np.all(np.sum(q[1:] * q[:-1], axis=1) > 0)


def test_key_poses_match_the_fabric_normals(cell, plan):
    """At every key point the needle's Z is minus the given normal and X runs against the
    seam tangent (paper's tool frame), exactly."""
    for i, seg_cfg in enumerate(cell.segments):
        if seg_cfg.kind != "sew":
            continue
        sp = plan.segments[i]
        s_keys = np.asarray(sp.stats["key_s_m"])
        R = Rotation.from_quat(sp.interp(s_keys)).as_matrix()
        u_keys = sp.fit.u_points[[k.point for k in seg_cfg.key_poses]]
        tan = sp.curve.derivatives(u_keys, order=1)[1]
        tan /= np.linalg.norm(tan, axis=1, keepdims=True)
        for k, kp in enumerate(seg_cfg.key_poses):
            np.testing.assert_allclose(R[k][:, 2], -kp.normal, atol=1e-12)
            # X is minus the tangent projected onto the plane normal to the fabric normal
            x = -(tan[k] - np.dot(tan[k], kp.normal) * kp.normal)
            np.testing.assert_allclose(R[k][:, 0], x / np.linalg.norm(x), atol=1e-12)


def test_positioner_follows_the_schedules(cell, plan):
    traj = plan.trajectory
    crown = traj.segment_slice("crown")
    np.testing.assert_allclose(traj.theta[crown], [[0, -np.pi / 2]] * (crown.stop - crown.start),
                               atol=0)
    brim = traj.segment_slice("brim")
    t0 = traj.t[brim][0]
    rate = 50 / 360 * np.pi
    # the brim's first sample is its start (t_local = 0)
    np.testing.assert_allclose(traj.theta[brim, 0], rate * (traj.t[brim] - t0), atol=1e-12)
    # the transition blends: it leaves at the crown's joint speeds (0) and joins the brim's
    # (joint 1 at 50/360 pi rad/s), so the positioner's speed never steps
    sp = _seg(plan, "crown-to-brim")
    sched = cell.segments[1].schedule
    assert sched.kind == "blend"
    tr = traj.segment_slice("crown-to-brim")
    th = traj.theta[tr]
    assert np.all(np.diff(th[:, 1]) > 0) and th[0, 1] > -np.pi / 2 and th[-1, 1] < 0
    from dataclasses import replace
    eff = replace(sched, v_start=np.zeros(2), v_end=np.array([rate, 0.0]))
    np.testing.assert_allclose(eff.at(sp.t, sp.duration), th, atol=1e-15)
    D = sp.duration
    np.testing.assert_allclose(eff.at([0.0, D], D), [[0, -np.pi / 2], [0, 0]], atol=1e-15)
    np.testing.assert_allclose(eff.velocity([0.0, D], D), [[0, 0], [rate, 0]], atol=1e-14)
    # the joint speed is continuous across both joints of the schedule (finite differences)
    h = 1e-6
    v_fd = (eff.at([D], D) - eff.at([D - h], D)) / h
    np.testing.assert_allclose(v_fd[0], [rate, 0], atol=1e-5)


def test_linear_transition_reproduces_the_paper(cell, tmp_path):
    """linear_rad interpolates the joints linearly, as the paper does."""
    text = cell.path.read_text().replace("positioner: {blend_rad:", "positioner: {linear_rad:")
    p = tmp_path / "hat_linear.yaml"
    p.write_text(text)
    plan = make_plan(load_cell(p))
    th = plan.trajectory.theta[plan.trajectory.segment_slice("crown-to-brim")]
    np.testing.assert_allclose(np.diff(th[:, 1], 2), 0, atol=1e-12)
    np.testing.assert_allclose(th[:, 0], 0, atol=0)


def test_transition_is_lifted_continuous_and_bounded(cell, plan):
    traj = plan.trajectory
    sp = _seg(plan, "crown-to-brim")
    a, b = cell.template.semi_axes
    h, zb = cell.template.height, cell.template.brim_z
    p = sp.path.position(np.linspace(0, sp.duration, 2001))
    # the lifted needle stays outside the template (crown ellipsoid and band below it)
    inside = np.where(p[:, 2] >= zb,
                      (p[:, 0] / a) ** 2 + (p[:, 1] / b) ** 2 + ((p[:, 2] - zb) / h) ** 2,
                      (p[:, 0] / a) ** 2 + (p[:, 1] / b) ** 2)
    assert inside[50:-50].min() > 1.0
    # velocity relative to the fabric matches the seams' feed at both ends (C1)
    V = cell.process.V
    crown, brim = _seg(plan, "crown"), _seg(plan, "brim")
    ta = crown.curve.derivatives([1.0], 1)[1][0]
    tb = brim.curve.derivatives([0.0], 1)[1][0]
    np.testing.assert_allclose(sp.path.position(0.0, 1), V * ta / np.linalg.norm(ta), atol=1e-12)
    np.testing.assert_allclose(sp.path.position(sp.duration, 1), V * tb / np.linalg.norm(tb),
                               atol=1e-12)
    assert sp.path.max_speed < 3 * cell.process.transition_speed
    # no jumps anywhere: world steps bounded by a speed, orientation steps by an angle
    step = np.linalg.norm(np.diff(traj.p_world, axis=0), axis=1) / np.diff(traj.t)
    assert step.max() < 0.5
    dq = Rotation.from_quat(traj.q_world[1:]) * Rotation.from_quat(traj.q_world[:-1]).inv()
    assert np.degrees(dq.magnitude()).max() < 10.0
    assert np.all(~traj.sewing[traj.segment_slice("crown-to-brim")])
    assert np.all(traj.needle_rate[~traj.sewing] == 0)


def test_needle_rate_keeps_stitch_length(cell, plan):
    traj = plan.trajectory
    d = cell.process.d
    np.testing.assert_allclose(traj.needle_rate[traj.sewing], 60 * traj.feed[traj.sewing] / d,
                               rtol=1e-15)
    np.testing.assert_allclose(traj.needle_rate[traj.sewing], cell.process.n, rtol=1e-9)


def test_time_strictly_increases_and_segments_join(plan):
    traj = plan.trajectory
    assert np.all(np.diff(traj.t) > 0)
    assert traj.segment_names() == ["crown", "crown-to-brim", "brim"]
    crown = _seg(plan, "crown")
    # the transition lasts exactly its duration between the crown's end and the brim's start
    brim = traj.segment_slice("brim")
    assert traj.t[brim][0] == pytest.approx(crown.duration + 4.0, abs=1e-12)


def test_transition_without_duration_runs_at_the_nominal_speed(tmp_path):
    text = BUILTIN.read_text().replace("    duration_s: 4.0", "    # no duration")
    p = tmp_path / "free.yaml"
    p.write_text(text)
    plan = make_plan(load_cell(p))
    tr = _seg(plan, "crown-to-brim")
    T, v = plan.cell.process.T, plan.cell.process.transition_speed
    assert tr.duration == pytest.approx(
        np.ceil(tr.stats["length_m"] / v / T - 1e-9) * T, abs=1e-12)
    speed = np.linalg.norm(tr.path.position(np.linspace(0, tr.duration, 2001), 1), axis=1)
    assert np.abs(speed - v).max() < 0.05 * v


def test_world_pose_is_eq18(cell, plan):
    traj = plan.trajectory
    i = 120
    T_temp_pbase = forward_kinematics(cell.positioner.dh, traj.theta[i],
                                      cell.positioner.T_last_pbase)
    p = cell.T_world_temp @ T_temp_pbase @ np.append(traj.p_pbase[i], 1.0)
    np.testing.assert_allclose(traj.p_world[i], p[:3], atol=1e-15)


@pytest.mark.parametrize("suffix", [".csv", ".json"])
def test_trajectory_file_round_trip(plan, tmp_path, suffix):
    traj = plan.trajectory
    path = traj.write(tmp_path / f"plan{suffix}")
    back = read_trajectory(path)
    for name in ("t", "u", "p_pbase", "p_world", "theta", "feed", "needle_rate"):
        np.testing.assert_array_equal(getattr(back, name), getattr(traj, name))
    np.testing.assert_allclose(back.q_world, traj.q_world, atol=1e-15)
    assert list(back.segment) == list(traj.segment)
    np.testing.assert_array_equal(back.sewing, traj.sewing)
    if suffix == ".json":
        assert back.meta["feed_m_per_s"] == 0.05


def test_joint_columns_round_trip(plan, tmp_path):
    traj = plan.trajectory.with_joints(np.random.default_rng(1234).normal(size=(len(plan.trajectory), 6)))
    back = read_trajectory(traj.write(tmp_path / "j.csv"))
    np.testing.assert_array_equal(back.joints, traj.joints)


def test_failed_write_leaves_previous_file(plan, tmp_path, monkeypatch):
    path = tmp_path / "plan.csv"
    path.write_text("previous\n")
    import sewtwin.trajectory as tmod

    def boom(x):
        raise RuntimeError("disk full")
    monkeypatch.setattr(tmod, "_fmt", boom)
    with pytest.raises(RuntimeError):
        plan.trajectory.write(path)
    assert path.read_text() == "previous\n"
    assert list(tmp_path.iterdir()) == [path]


@pytest.mark.parametrize("edit,fragment", [
    (lambda L: [L[0].replace(",qw", ",qq")] + L[1:], "missing column(s) qw"),
    (lambda L: L[:2] + [L[2].replace(L[2].split(",")[0], "nan", 1)] + L[3:], "finite"),
    (lambda L: L[:2] + [L[1]] + L[3:], "strictly increase"),
    (lambda L: L[:1] + [L[1] + ",7"] + L[2:], "values as in the header"),
])
def test_malformed_trajectory_files(plan, tmp_path, edit, fragment):
    path = plan.trajectory.write(tmp_path / "p.csv")
    lines = path.read_text().splitlines()
    path.write_text("\n".join(edit(lines)) + "\n")
    with pytest.raises(TrajectoryFileError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
        Trajectory.read(path)


def test_cli_plan_default_cell(tmp_path):
    out = tmp_path / "plan.csv"
    r = subprocess.run([sys.executable, "-m", "sewtwin.cli", "plan", "--out", str(out)],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "max feed err" in r.stdout
    header = out.read_text().splitlines()[0].split(",")
    assert header == ["t", "u", "segment", "sewing", "px", "py", "pz", "x", "y", "z", "qx", "qy",
                      "qz", "qw", "theta1", "theta2", "feed", "needle_rate", "pqx", "pqy", "pqz", "pqw"]
    out_j = tmp_path / "plan.json"
    r = subprocess.run([sys.executable, "-m", "sewtwin.cli", "plan", "--out", str(out_j),
                        "--feed-method", "taylor2", "--orientation", "slerp"],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert json.loads(out_j.read_text())["meta"]["feed_method"] == "taylor2"


def test_plan_plots_are_written(cell, plan, tmp_path):
    import matplotlib.image as mpimg

    from sewtwin.plan_plots import plot_feed_methods, plot_orientation_methods, plot_plan

    for f in (plot_plan(plan, tmp_path), plot_feed_methods(cell, tmp_path),
              plot_orientation_methods(cell, tmp_path)):
        img = mpimg.imread(f)
        assert img.shape[0] > 300 and img.shape[1] > 300
        assert img[..., :3].std() > 0.05  # not a blank canvas


def test_transition_continues_the_seams_angular_velocity(cell, plan):
    """Where sewing stops and starts the needle's angular velocity (pbase) does not step:
    one-sided finite differences of the transition's orientation equal the seams' rates."""
    V = cell.process.V
    sp = _seg(plan, "crown-to-brim")
    crown, brim = _seg(plan, "crown"), _seg(plan, "brim")
    w_a = crown.interp.angular_velocity(np.array([crown.samples.length]), V)[0]
    w_b = brim.interp.angular_velocity(np.array([0.0]), V)[0]
    assert np.linalg.norm(w_a) > 0.1 and np.linalg.norm(w_b) > 0.1  # rates worth keeping
    h = 1e-6
    D = sp.duration
    R = lambda t: Rotation.from_quat(sp.path.orientation(np.atleast_1d(t))[0])  # noqa: E731
    w0 = (R(h) * R(0.0).inv()).as_rotvec() / h
    w1 = (R(D) * R(D - h).inv()).as_rotvec() / h
    np.testing.assert_allclose(w0, w_a, atol=2e-5)
    np.testing.assert_allclose(w1, w_b, atol=2e-5)
    # and the orientation itself joins exactly
    np.testing.assert_allclose(np.abs(np.sum(sp.path.orientation([0.0])[0] * crown.q_pbase[-1])),
                               1, atol=1e-14)
    np.testing.assert_allclose(np.abs(np.sum(sp.path.orientation([D])[0] * brim.q_pbase[0])),
                               1, atol=1e-14)


def test_transition_speed_is_smooth_and_joins_the_feed(cell, plan):
    """Relative to the fabric the lifted needle leaves and arrives at V and in between keeps
    close to the nominal speed (no bumps from the waypoint spacing)."""
    sp = _seg(plan, "crown-to-brim")
    tt = np.linspace(0, sp.duration, 4001)
    v = np.linalg.norm(sp.path.position(tt, 1), axis=1)
    V = cell.process.V
    assert v[0] == pytest.approx(V, rel=1e-12) and v[-1] == pytest.approx(V, rel=1e-12)
    # one smooth rise and fall (the quintic arc-length profile), no bumps in between
    turns = np.flatnonzero(np.diff(np.sign(np.diff(v))) != 0)
    assert len(turns) == 1
    assert v.max() < 1.5 * sp.stats["length_m"] / sp.duration
    # the velocity is the derivative of the position (central differences)
    h = 1e-6
    mid = tt[100:-100:200]
    fd = (sp.path.position(mid + h) - sp.path.position(mid - h)) / (2 * h)
    np.testing.assert_allclose(fd, sp.path.position(mid, 1), atol=1e-7)
    # and the arc length it travels is the path's length
    p = sp.path.position(tt)
    assert np.linalg.norm(np.diff(p, axis=0), axis=1).sum() == pytest.approx(
        sp.stats["length_m"], rel=1e-6)


def test_too_long_a_transition_is_a_planning_error(tmp_path):
    from sewtwin.errors import PlanningError
    text = BUILTIN.read_text().replace("    duration_s: 4.0", "    duration_s: 60.0")
    p = tmp_path / "slow.yaml"
    p.write_text(text)
    with pytest.raises(PlanningError) as ei:
        make_plan(load_cell(p))
    assert ei.value.field == "segments[1].duration_s" and "without stopping" in ei.value.message
