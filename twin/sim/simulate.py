"""``sewtwin simulate`` as a library call: IK, timing, clearance, execution, metrics, checks.

:func:`simulate` runs the whole proof of one cell and returns a :class:`SimResult` whose
``metrics`` dict is JSON-ready and whose ``checks`` list says what passed. Figures are drawn
by :mod:`sewtwin.report` from the same result.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from sewtwin.transforms import invert_transform

__all__ = ["Check", "SimResult", "simulate", "relative_speed", "tcp_speed", "LIMITS"]

# Pass thresholds (SI units). IK tolerances are the twin's promise; the solver goes further.
LIMITS = {
    "ik_position_m": 1e-9,
    "ik_orientation_rad": 1e-8,
    "pybullet_fk_agreement_m": 2e-6,   # pybullet's single-precision link states
    "tracking_m": 1e-4,
    "feed_rel": 0.01,
    "stitch_rel": 0.01,
    "clearance_m": 0.002,
}


@dataclass(frozen=True)
class Check:
    """One pass/fail check: name, passed, measured value, limit, unit and a sentence."""

    name: str
    passed: bool
    value: float
    limit: float
    unit: str
    detail: str = ""

    def as_dict(self) -> dict:
        return dict(name=self.name, passed=bool(self.passed), value=float(self.value),
                    limit=float(self.limit), unit=self.unit, detail=self.detail)


@dataclass
class SimResult:
    """Everything a simulate run produced (arrays for the figures, metrics for the JSON)."""

    cell: object
    trajectory: object          # time-scaled, joints filled
    planned: object             # as planned
    ik: object
    timing: object
    clearance: object
    recording: object
    checks: list
    metrics: dict
    series: dict = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)


#: Most physics steps of one run (1 kHz: 1000 s of program), checked before the run.
MAX_RUN_STEPS = 1_000_000


def _check_run_length(ttraj, timing, cell) -> None:
    """Refuse a run the time scaling stretched past :data:`MAX_RUN_STEPS` (e.g. a URDF
    whose effort limit is 1e-9 N m slows every node a billionfold)."""
    from sewtwin.errors import PlanningError

    duration = float(ttraj.t[-1] - ttraj.t[0])
    if not np.isfinite(duration) or duration * 1000.0 > MAX_RUN_STEPS:
        worst = max(timing.slowdowns, key=lambda sd: sd["factor"], default=None)
        why = "" if worst is None else (f" ({worst['joint']} {worst['reason']}, slowed "
                                        f"x{worst['factor']:.3g})")
        raise PlanningError(f"the arm's limits stretch the program to {duration:.4g} s"
                            f"{why}: more than {MAX_RUN_STEPS / 1000:g} s of physics at 1 kHz; "
                            f"check the URDF's velocity and effort limits",
                            file=getattr(cell, "path", None), field="arm.urdf")


def _segment_gradient(traj, values: np.ndarray) -> np.ndarray:
    """d(values)/dt per node, differenced inside each segment (schedules kink at borders)."""
    out = np.zeros_like(values)
    for name in traj.segment_names():
        sl = traj.segment_slice(name)
        t = traj.t[sl]
        if len(t) >= 2:
            # second-order at the ends too: a positioner that accelerates where a seam
            # starts (a chosen theta(t)) would read one-sided first-order speeds there
            out[sl] = np.gradient(values[sl], t, axis=0, edge_order=2 if len(t) >= 3 else 1)
    return out


def tcp_speed(scene, traj, q) -> tuple[np.ndarray, np.ndarray]:
    """TCP speed from the arm Jacobian at every node (paper Fig. 10) and relative speed.

    Parameters
    ----------
    scene : sewtwin.sim.scene.Scene
    traj : sewtwin.trajectory.Trajectory
    q : (n, k) ndarray, rad

    Returns
    -------
    v_world : (n,) ndarray, m/s
        ``|J_v(q) q'|``: needle speed in world, q' from the joint spline.
    v_rel : (n,) ndarray, m/s
        Needle speed relative to the template: the world velocity minus the velocity of the
        fabric point under the needle (positioner motion), by
        :func:`sewtwin.positioner.point_velocity`.
    """
    from sewtwin.positioner import point_velocity
    from sewtwin.sim.feasibility import joint_spline

    qd = joint_spline(traj.t, q, traj.sewing)(traj.t, 1)
    pos = scene.cell.positioner
    thd = _segment_gradient(traj, traj.theta)
    R_wb = scene.T_world_base[:3, :3]
    v = np.empty((len(q), 3))
    for i in range(len(q)):
        J, _ = scene.chain.jacobian(q[i], scene.T_flange_needle)
        v[i] = R_wb @ (J[:3] @ qd[i])
    v_fab = point_velocity(pos.dh, traj.theta, thd, traj.p_pbase, pos.T_last_pbase)
    v_fab = v_fab @ scene.T_world_temp[:3, :3].T
    return np.linalg.norm(v, axis=1), np.linalg.norm(v - v_fab, axis=1)


def relative_speed(scene, traj, rec, q_nodes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Measured needle path relative to the template, and its speed per node interval.

    Parameters
    ----------
    scene : sewtwin.sim.scene.Scene
    traj : sewtwin.trajectory.Trajectory
        The executed (time-scaled) trajectory.
    rec : sewtwin.sim.run.Recording
    q_nodes : (n, k) ndarray, rad
        The commanded arm joints at the nodes.

    Returns
    -------
    p_rel_nodes : (n, 3) ndarray, m
        Measured needle position in pbase at the node times (recording interpolated).
    v_rel : (n-1,) ndarray, m/s
        Chord speed between consecutive nodes.
    p_world_nodes : (n, 3) ndarray, m
        Measured needle position in world at the node times.
    """
    from sewtwin.sim.run import needle_poses

    # Joints at the node times: the command there (exact) plus the tracking deviation
    # interpolated between the bracketing samples. Interpolating the joints themselves would
    # cut the corner of the positioner's schedule at segment borders (a kink in theta(t)).
    tn = traj.t
    idx = np.clip(np.searchsorted(rec.t, tn) - 1, 0, len(rec.t) - 2)
    w = np.clip((tn - rec.t[idx]) / (rec.t[idx + 1] - rec.t[idx]), 0.0, 1.0)[:, None]
    dq = rec.q - rec.q_cmd
    dth = rec.theta - rec.theta_cmd
    q = q_nodes + dq[idx] * (1 - w) + dq[idx + 1] * w
    th = traj.theta + dth[idx] * (1 - w) + dth[idx + 1] * w
    Pw = needle_poses(scene, q)[:, :3, 3]
    from sewtwin.positioner import forward_kinematics

    pos = scene.cell.positioner
    T_wp = scene.T_world_temp @ forward_kinematics(pos.dh, th, pos.T_last_pbase)
    T_pw = invert_transform(T_wp)
    P_rel = np.einsum("nij,nj->ni", T_pw[:, :3, :3], Pw) + T_pw[:, :3, 3]
    v = np.linalg.norm(np.diff(P_rel, axis=0), axis=1) / np.diff(tn)
    return P_rel, v, Pw


def simulate(cell, traj=None, *, mode: str = "physics", gui: bool = False,
             progress=None, velocity_limits=None) -> SimResult:
    """Prove one cell in the twin.

    Parameters
    ----------
    cell : sewtwin.cell.Cell
    traj : sewtwin.trajectory.Trajectory, optional
        Planned trajectory; planned from the cell when None.
    mode : {"physics", "kinematic"}
    gui : bool
    progress : callable(str, int) , optional
        ``progress(stage, n)`` after each stage or batch of samples.
    velocity_limits : (k,) array_like, optional
        Override the URDF joint speed limits (rad/s), e.g. to exercise the time scaling.

    Returns
    -------
    SimResult

    Raises
    ------
    ConfigError, ReachabilityError
        Bad input or unreachable nodes (the CLI's exit 2).
    """
    from sewtwin.sim.collision import check_path
    from sewtwin.sim.feasibility import time_scale
    from sewtwin.sim.ik import MAX_JOINT_STEP, solve_path
    from sewtwin.sim.run import needle_poses, run
    from sewtwin.sim.scene import Scene

    def tick(stage, n=1):
        if progress is not None:
            progress(stage, n)

    timings = {}
    t0 = time.perf_counter()
    if traj is None:
        from sewtwin.plan import plan_cell

        traj = plan_cell(cell)
    timings["plan_s"] = time.perf_counter() - t0
    tick("plan")
    with Scene(cell, gui=gui) as sc:
        t1 = time.perf_counter()
        ik = solve_path(sc, traj.T_world_needle, traj.segment, home=cell.arm.home, t=traj.t)
        timings["ik_s"] = time.perf_counter() - t1
        # cross-check against pybullet's own forward kinematics (single precision)
        pb = np.empty(len(traj))
        pb_rot = np.empty(len(traj))
        for i in range(len(traj)):
            sc.set_arm(ik.q[i])
            T = sc.pybullet_T_world_needle()
            pb[i] = np.linalg.norm(T[:3, 3] - traj.p_world[i])
            pb_rot[i] = (Rotation.from_quat(traj.q_world[i]).inv()
                         * Rotation.from_matrix(T[:3, :3])).magnitude()
        tick("ik")
        t1 = time.perf_counter()
        timing = time_scale(sc, traj, ik.q, velocity_limits=velocity_limits)
        ttraj = timing.trajectory
        _check_run_length(ttraj, timing, cell)
        timings["timing_s"] = time.perf_counter() - t1
        tick("timing")
        t1 = time.perf_counter()
        clr = check_path(sc, ik.q, traj.theta)
        timings["clearance_s"] = time.perf_counter() - t1
        tick("clearance")
        t1 = time.perf_counter()
        rec = run(sc, ttraj, ik.q, mode=mode, realtime=sc.gui,
                  progress=None if progress is None else (lambda n: progress("run", n)))
        timings["run_s"] = time.perf_counter() - t1
        v_tcp, v_rel_jac = tcp_speed(sc, ttraj, ik.q)
        T_act = needle_poses(sc, rec.q)
        T_cmd = needle_poses(sc, rec.q_cmd)
        P_rel, v_rel_meas, P_w_nodes = relative_speed(sc, ttraj, rec, ik.q)
        snapshot = None
        try:
            from sewtwin.sim.snapshot import render_cell

            sc.set_arm(ik.q[len(ik.q) // 2])
            sc.set_positioner(traj.theta[len(ik.q) // 2])
            snapshot = render_cell(sc)
        except Exception as e:  # a renderer problem must not hide the run's results
            snapshot = f"snapshot failed: {e.__class__.__name__}: {e}"
        chain = sc.chain
        from sewtwin.sim.posture import posture_metrics

        posture = posture_metrics(chain, sc.T_flange_needle, ik.q, traj.sewing)
        joint_names = list(chain.names)
        lower, upper = chain.lower.copy(), chain.upper.copy()

    # ------------------------------------------------------------------ metrics
    sew = ttraj.sewing
    track = np.linalg.norm(T_act[:, :3, 3] - T_cmd[:, :3, 3], axis=1)
    rot_track = (Rotation.from_matrix(T_act[:, :3, :3]).inv()
                 * Rotation.from_matrix(T_cmd[:, :3, :3])).magnitude()
    sample_seg = np.clip(np.searchsorted(ttraj.t, rec.t, side="right") - 1, 0, len(ttraj) - 1)
    sample_sew = sew[sample_seg] & sew[np.minimum(sample_seg + 1, len(ttraj) - 1)]
    node_err = np.linalg.norm(P_w_nodes - ttraj.p_world, axis=1)
    # sewing intervals: both ends sewing, same segment
    iv = sew[:-1] & sew[1:] & (ttraj.segment[:-1] == ttraj.segment[1:])
    # per-node feed and needle rate hold over the interval that starts at the node
    feed_ref = ttraj.feed[:-1]
    V = cell.process.V
    d = cell.process.d
    feed_err = np.abs(v_rel_meas - feed_ref) / V
    rate = ttraj.needle_rate[:-1]
    stitch = np.where(rate > 0, v_rel_meas * 60.0 / np.where(rate > 0, rate, 1), np.nan)
    stitch_err = np.abs(stitch - d) / d
    jac_err = np.abs(v_rel_jac - ttraj.feed) / V

    def mx(a, mask):
        return float(np.max(a[mask])) if np.any(mask) else 0.0

    seams = {}
    for name in ttraj.segment_names():
        sl = ttraj.segment_slice(name)
        if not ttraj.sewing[sl].any():
            continue
        m = iv.copy()
        m[:] = False
        m[sl.start:sl.stop - 1] = iv[sl.start:sl.stop - 1]
        seams[name] = dict(stitch_mean_m=float(np.nanmean(stitch[m])),
                           stitch_min_m=float(np.nanmin(stitch[m])),
                           stitch_max_m=float(np.nanmax(stitch[m])),
                           feed_rel_err_max=mx(feed_err, m),
                           length_m=float(np.sum(v_rel_meas[m] * np.diff(ttraj.t)[m])))

    checks = [
        Check("ik_position", ik.pos_err.max() <= LIMITS["ik_position_m"], ik.pos_err.max(),
              LIMITS["ik_position_m"], "m", "max needle position error over all nodes "
              "(float64 chain FK)"),
        Check("ik_orientation", ik.rot_err.max() <= LIMITS["ik_orientation_rad"],
              ik.rot_err.max(), LIMITS["ik_orientation_rad"], "rad",
              "max needle orientation error over all nodes (float64 chain FK)"),
        Check("pybullet_fk", pb.max() <= LIMITS["pybullet_fk_agreement_m"], pb.max(),
              LIMITS["pybullet_fk_agreement_m"], "m",
              "pybullet getLinkState at the IK solution vs the plan (pybullet is float32)"),
        Check("joint_limits", ik.limit_margin >= 0, ik.limit_margin, 0.0, "rad",
              "smallest distance of any arm joint to its URDF limit"),
        Check("no_branch_jump", ik.max_step <= MAX_JOINT_STEP, ik.max_step, MAX_JOINT_STEP,
              "rad", f"largest joint step between nodes (node {ik.max_step_node}, "
              f"{joint_names[ik.max_step_joint]})"),
        Check("joint_speed", bool(np.all(timing.qd_max <= timing.qd_limit)),
              float(np.max(timing.qd_max / timing.qd_limit)), 1.0, "of limit",
              "largest joint speed / URDF limit after time scaling"),
        Check("joint_torque", bool(np.all(timing.tau_max <= timing.tau_limit)),
              float(np.max(timing.tau_max / timing.tau_limit)), 1.0, "of limit",
              "largest inverse-dynamics torque / URDF effort"),
        Check("positioner_speed", bool(np.all(timing.theta_d_max <= timing.theta_d_limit)),
              float(np.max(timing.theta_d_max / timing.theta_d_limit)), 1.0, "of limit",
              "largest positioner joint speed / cell limit"),
        Check("clearance", clr.min_clearance >= LIMITS["clearance_m"], clr.min_clearance,
              LIMITS["clearance_m"], "m", f"closest approach at node {clr.min_node}: "
              f"{clr.min_pair} (needle/fabric excluded)"),
        Check("tracking", mx(track, sample_sew) <= LIMITS["tracking_m"], mx(track, sample_sew),
              LIMITS["tracking_m"], "m", f"max |needle actual - commanded| over sewing "
              f"samples ({mode})"),
        Check("feed", mx(feed_err, iv) <= LIMITS["feed_rel"], mx(feed_err, iv),
              LIMITS["feed_rel"], "of V", "max |measured needle speed relative to the "
              "template - planned feed| / V on sewing intervals"),
        Check("feed_jacobian", mx(jac_err, sew) <= LIMITS["feed_rel"], mx(jac_err, sew),
              LIMITS["feed_rel"], "of V", "max |J(q) q' relative to the template - planned "
              "feed| / V at the sewing nodes (commanded joint spline)"),
        Check("stitch_length", mx(stitch_err, iv) <= LIMITS["stitch_rel"],
              mx(stitch_err, iv), LIMITS["stitch_rel"], "of d",
              "max |measured stitch length - d| / d on sewing intervals"),
    ]
    metrics = dict(
        cell=cell.name, cell_file=str(cell.path) if cell.path else None, mode=mode,
        passed=all(c.passed for c in checks), checks=[c.as_dict() for c in checks],
        nodes=len(ttraj), duration_s=float(ttraj.t[-1] - ttraj.t[0]),
        planned_duration_s=float(traj.t[-1] - traj.t[0]),
        arm=dict(urdf=cell.arm.urdf, joints=joint_names, lower_rad=lower.tolist(),
                 upper_rad=upper.tolist()),
        ik=dict(max_position_error_m=float(ik.pos_err.max()),
                max_orientation_error_rad=float(ik.rot_err.max()),
                pybullet_fk_max_position_diff_m=float(pb.max()),
                pybullet_fk_max_orientation_diff_rad=float(pb_rot.max()),
                max_joint_step_rad=ik.max_step, max_joint_step_node=ik.max_step_node,
                max_joint_step_joint=joint_names[ik.max_step_joint],
                joint_limit_margin_rad=ik.limit_margin,
                iterations_mean=float(ik.iterations.mean()),
                iterations_max=int(ik.iterations.max())),
        timing=dict(qd_max_rad_per_s=timing.qd_max.tolist(),
                    qd_limit_rad_per_s=timing.qd_limit.tolist(),
                    qdd_max_rad_per_s2=timing.qdd_max.tolist(),
                    tau_max_Nm=timing.tau_max.tolist(), tau_limit_Nm=timing.tau_limit.tolist(),
                    positioner_speed_max_rad_per_s=timing.theta_d_max.tolist(),
                    slowdowns=timing.slowdowns,
                    note=("no limit binds: timing as planned" if not timing.slowdowns else
                          "feed slowed where listed; needle rate follows (stitch length d)")),
        clearance=dict(min_m=clr.min_clearance, node=clr.min_node, pair=clr.min_pair,
                       by_pair_m={k: v for k, v in sorted(clr.by_pair.items(),
                                                          key=lambda kv: kv[1])[:12]}),
        execution=dict(
            mode=mode, rate_hz=float(round(1.0 / (rec.t[1] - rec.t[0]))) if len(rec.t) > 1
            else 0.0,
            tracking_max_sewing_m=mx(track, sample_sew),
            tracking_max_all_m=float(track.max()),
            orientation_tracking_max_rad=float(rot_track.max()),
            node_error_max_sewing_m=mx(node_err, sew), node_error_max_all_m=float(node_err.max()),
            feed_rel_error_max=mx(feed_err, iv),
            feed_from_jacobian_rel_error_max=mx(jac_err, sew),
            stitch_rel_error_max=mx(stitch_err, iv)),
        seams=seams,
        posture=posture,
        tcp_speed_world_m_per_s=dict(
            min=float(v_tcp.min()), max=float(v_tcp.max()),
            by_segment={n: [float(v_tcp[ttraj.segment_slice(n)].min()),
                            float(v_tcp[ttraj.segment_slice(n)].max())]
                        for n in ttraj.segment_names()}),
        timings_s={k: round(v, 4) for k, v in timings.items()},
        per_node=dict(
            t_s=ttraj.t.tolist(), segment=[str(x) for x in ttraj.segment],
            tcp_speed_world_m_per_s=v_tcp.tolist(),
            needle_speed_rel_template_m_per_s=v_rel_jac.tolist(),
            clearance_m=clr.clearance.tolist(),
            ik_position_error_m=ik.pos_err.tolist(),
            ik_orientation_error_rad=ik.rot_err.tolist()),
    )
    series = dict(v_tcp=v_tcp, v_rel_jac=v_rel_jac, v_rel_meas=v_rel_meas, iv=iv,
                  track=track, rot_track=rot_track, sample_sew=sample_sew, stitch=stitch,
                  P_rel=P_rel, joint_names=joint_names, lower=lower, upper=upper,
                  snapshot=snapshot, clearance=clr.clearance)
    return SimResult(cell=cell, trajectory=ttraj, planned=traj, ik=ik, timing=timing,
                     clearance=clr, recording=rec, checks=checks, metrics=metrics,
                     series=series)
