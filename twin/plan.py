"""Compose a Cell into a Trajectory (the paper's Omega, eq. 19).

For every sewing segment: fit the seam points (pbase) with a NURBS curve, sample it at
constant feed V and sampling time T, orient the needle from the key poses (scheduled by arc
length, not raw u), run the positioner schedule theta(t), and compose eq. 18::

    T_world_needle(t_i) = T_world_temp @ T_temp_pbase(theta(t_i)) @ T_pbase_needle(u_i)

The needle moves at V relative to the fabric (pbase) whatever the positioner does; the
world-frame speed is whatever results (paper Fig. 10). Transitions lift the needle and join
one seam's end to the next seam's start (:mod:`sewtwin.path.transition`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial.transform import Rotation

from sewtwin import plan_checks
from sewtwin.cell import Cell, SewSegment, TransitionSegment
from sewtwin.errors import PlanningError
from sewtwin.path.feed import feed_errors, sample_feed
from sewtwin.path.fit import fit_curve
from sewtwin.path.orientation import KeyPoseInterpolator, frame_from_tangent_normal, \
    make_continuous, omega_jump_at_keys
from sewtwin.path.transition import plan_transition, transition_times
from sewtwin.positioner import forward_kinematics
from sewtwin.trajectory import Trajectory
from sewtwin.transforms import transforms_from_poses

__all__ = ["plan_cell", "make_plan", "Plan", "SegmentPlan"]

#: A key pose's fabric normal may lean this far (deg) out of the plane normal to the seam
#: tangent (fit error, rounding) before it is treated as a mistake in the cell file.
MAX_NORMAL_LEAN_DEG = 15.0


@dataclass
class SegmentPlan:
    """One planned segment (local time from the segment's start).

    Attributes
    ----------
    name, kind : str
    t : (k,) ndarray, s
        Local sample times.
    u : (k,) ndarray
        Curve parameter (sewing) or progress 0..1 (transition).
    p_pbase : (k, 3) ndarray, m
    q_pbase : (k, 4) ndarray
        Needle orientation in pbase.
    theta : (k, m) ndarray, rad
    feed : (k,) ndarray, m/s
        Needle speed relative to the fabric.
    duration : float, s
    fit, curve, samples, interp, path
        The fit result, NURBS curve, feed samples and orientation interpolator (sewing), or
        the transition path (transition).
    stats : dict
        JSON-ready figures: length, fit residual, feed error, ...
    schedule : sewtwin.cell.Schedule or None
        The positioner schedule as run, on this segment's own clock (a transition's blend
        with its neighbours' end speeds; a retimed transition's schedule on its time law).
    """

    name: str
    kind: str
    t: np.ndarray
    u: np.ndarray
    p_pbase: np.ndarray
    q_pbase: np.ndarray
    theta: np.ndarray
    feed: np.ndarray
    duration: float
    fit: object = None
    curve: object = None
    samples: object = None
    interp: object = None
    path: object = None
    stats: dict = field(default_factory=dict)
    schedule: object = None


@dataclass
class Plan:
    """The planned cell: the trajectory plus each segment's intermediate results."""

    trajectory: Trajectory
    segments: list
    cell: Cell

    def summary(self) -> dict:
        """JSON-ready summary: samples, duration (s), lengths (m), feed and fit figures."""
        traj = self.trajectory
        sew = [s.stats for s in self.segments if s.kind == "sew"]
        return {
            "samples": len(traj),
            "duration_s": float(traj.t[-1] - traj.t[0]),
            "sewn_length_m": float(sum(s["length_m"] for s in sew)),
            "path_length_m": float(sum(s.stats["length_m"] for s in self.segments)),
            "max_feed_error": float(max(s["max_rel_step_error"] for s in sew)),
            "max_drift_m": float(max(s["max_drift_m"] for s in sew)),
            "max_fit_residual_m": float(max(s["fit_max_residual_m"] for s in sew)),
            "segments": [s.stats for s in self.segments],
        }


def plan_cell(cell: Cell, *, feed_method: str | None = None,
              orientation: str | None = None) -> Trajectory:
    """Plan the cell's whole program and return the Trajectory.

    Parameters
    ----------
    cell : Cell
    feed_method : {"exact", "taylor1", "taylor2"} or None
        None: the cell's ``process.feed_method``.
    orientation : {"slerp", "spline"} or None
        None: the cell's ``process.orientation``.

    Raises
    ------
    PlanningError
        Naming the segment (``segments[i]``) and what is wrong.
    """
    return make_plan(cell, feed_method=feed_method, orientation=orientation).trajectory


def make_plan(cell: Cell, *, feed_method: str | None = None,
              orientation: str | None = None) -> Plan:
    """Like :func:`plan_cell`, also returning every segment's curve, fit and figures.

    Caps and the positioner's limits are checked by :mod:`sewtwin.plan_checks` (before the
    work where they can be); an error about a field of the cell names its line.
    """
    with plan_checks.located(cell):
        plan_checks.precheck(cell)
        return _make_plan(cell, feed_method=feed_method, orientation=orientation)


def _make_plan(cell: Cell, *, feed_method: str | None = None,
               orientation: str | None = None) -> Plan:
    proc = cell.process
    feed_method = feed_method or proc.feed_method
    orientation = orientation or proc.orientation
    # Sewing segments first (transitions need both neighbours' end states).
    planned: dict[int, SegmentPlan] = {}
    for i, seg in enumerate(cell.segments):
        if isinstance(seg, SewSegment):
            planned[i] = _plan_sew(cell, i, seg, feed_method, orientation)
    for i, seg in enumerate(cell.segments):
        if isinstance(seg, TransitionSegment):
            planned[i] = _plan_transition(cell, i, seg, planned[i - 1], planned[i + 1])
    segs = [planned[i] for i in range(len(cell.segments))]
    _check_continuity(cell, segs)
    plan_checks.check_planned(cell, segs)

    # Stitch the segments end to end in time. Sewing segments keep both ends; transitions
    # hold only interior samples; two seams back to back share the joining sample.
    parts, starts, t0 = [], [], 0.0
    for i, sp in enumerate(segs):
        keep = np.ones(len(sp.t), bool)
        if i > 0 and sp.kind == "sew" and segs[i - 1].kind == "sew":
            keep[0] = False
        parts.append((sp, keep))
        starts.append(t0)
        t0 += sp.duration

    def cat(values) -> np.ndarray:
        return np.concatenate([values(sp)[keep] for sp, keep in parts])

    t = np.concatenate([t_start + sp.t[keep] for (sp, keep), t_start in zip(parts, starts)])
    name = cat(lambda sp: np.full(len(sp.t), sp.name, dtype=object))
    sewing = cat(lambda sp: np.full(len(sp.t), sp.kind == "sew"))
    u, p_pbase, theta, feed = (cat(lambda sp, a=a: getattr(sp, a))
                               for a in ("u", "p_pbase", "theta", "feed"))
    q_pbase = make_continuous(cat(lambda sp: sp.q_pbase))

    T_temp_pbase = forward_kinematics(cell.positioner.dh, theta, cell.positioner.T_last_pbase)
    T_pbase_needle = transforms_from_poses(p_pbase, q_pbase)
    T_world_needle = cell.T_world_temp @ T_temp_pbase @ T_pbase_needle  # eq. 18
    q_world = make_continuous(Rotation.from_matrix(T_world_needle[:, :3, :3]).as_quat())
    if np.any(np.diff(t) <= 0):
        raise PlanningError("internal: sample times do not increase", file=cell.path)
    needle_rate = np.where(sewing, 60.0 * feed / proc.d, 0.0)
    meta = {
        "cell": cell.name,
        "cell_file": None if cell.path is None else str(cell.path),
        "sampling_time_s": proc.T, "feed_m_per_s": proc.V, "stitch_length_m": proc.d,
        "needle_rate_per_min": proc.n, "nurbs_degree": proc.degree, "fit": proc.fit,
        "feed_method": feed_method, "orientation": orientation,
        "positioner_dh": [[r.alpha, r.a, r.d, r.theta_offset] for r in cell.positioner.dh],
        "T_last_pbase": cell.positioner.T_last_pbase.tolist(),
        "T_world_temp": cell.T_world_temp.tolist(),
        "segments": [s.stats for s in segs],
    }
    traj = Trajectory(t=t, u=u, segment=name.astype(str), sewing=sewing, p_pbase=p_pbase,
                      p_world=T_world_needle[:, :3, 3], q_world=q_world, theta=theta,
                      feed=feed, needle_rate=needle_rate, meta=meta)
    return Plan(trajectory=traj, segments=segs, cell=cell)


def _plan_sew(cell: Cell, i: int, seg: SewSegment, feed_method: str,
              orientation: str) -> SegmentPlan:
    proc = cell.process
    where = f"segments[{i}]"
    try:
        fit = fit_curve(seg.points, degree=proc.degree, mode=proc.fit,
                        parametrization=proc.parametrization, tolerance=proc.tolerance)
    except ValueError as e:
        raise PlanningError(f"cannot fit the seam: {e}", file=cell.path,
                            field=f"{where}.points_m") from e
    curve = fit.curve
    plan_checks.check_feed_samples(cell, i, curve.length)
    try:
        samples = sample_feed(curve, proc.V, proc.T, method=feed_method)
    except ValueError as e:
        raise PlanningError(f"cannot sample the seam at constant feed: {e}", file=cell.path,
                            field=f"{where}.points_m") from e
    errs = feed_errors(curve, samples, proc.V, proc.T)

    # Key poses sit at the key seam points; the orientation is scheduled by arc length.
    u_keys = fit.u_points[[k.point for k in seg.key_poses]]
    s_keys = curve.cumulative_arc_length(u_keys)
    C1 = curve.derivatives(u_keys, order=1)[1]
    tangents = C1 / np.linalg.norm(C1, axis=1, keepdims=True)
    # The fabric normal is the measured quantity (the flap stands along it between the
    # clamping plates); the fitted curve's tangent may lean out of the tangent plane by the
    # fit error. So Z = -normal exactly and the tangent is projected onto the tangent plane.
    q_keys = []
    for k, kp in enumerate(seg.key_poses):
        if kp.q_pbase is not None:
            q_keys.append(kp.q_pbase)
            continue
        try:
            lean = np.degrees(np.arcsin(min(1.0, abs(float(np.dot(tangents[k], kp.normal))))))
            if lean > MAX_NORMAL_LEAN_DEG:
                raise PlanningError(
                    f"the fabric normal must be perpendicular to the seam: it leans "
                    f"{lean:.1f} deg towards the tangent (at most {MAX_NORMAL_LEAN_DEG} deg)",
                    file=cell.path, field=f"{where}.key_poses[{k}].normal")
            t_k = tangents[k] - np.dot(tangents[k], kp.normal) * kp.normal
            q_keys.append(frame_from_tangent_normal(t_k[None], kp.normal[None])[0])
        except ValueError as e:
            raise PlanningError(f"normal is parallel to the seam tangent ({e})",
                                file=cell.path,
                                field=f"{where}.key_poses[{k}].normal") from e
    interp = KeyPoseInterpolator(s_keys, np.asarray(q_keys), method=orientation)
    q = interp(samples.s)
    p = curve.evaluate(samples.u)
    theta = _schedule_at(cell, seg.schedule, samples.t, samples.t[-1], f"{where}.positioner")
    # Feed at each sample: the exact arc length of the step that ends there over its time
    # (the first sample takes its outgoing step): honest for the Taylor methods too.
    ds, dt = np.diff(samples.s), np.diff(samples.t)
    step = ds / dt
    feed = np.concatenate([[step[0]], step]) if len(step) else np.array([proc.V])
    stats = {
        "name": seg.name, "kind": "sew", "samples": int(len(samples.u)),
        "duration_s": float(samples.t[-1]), "length_m": float(samples.length),
        "fit_mode": fit.mode, "fit_max_residual_m": float(fit.max_residual),
        "fit_rms_residual_m": float(fit.rms_residual),
        "max_rel_step_error": float(errs["max_rel_step_error"]),
        "max_drift_m": float(errs["max_drift_m"]),
        "max_rel_chord_error": float(errs["max_rel_chord_error"]),
        "chord_error_floor": float(errs["chord_error_floor"]),
        "key_labels": list(seg.key_labels), "key_s_m": s_keys.tolist(),
        # angular-velocity jump at the interior key poses, relative to the mean |omega|
        "max_omega_jump": float(np.max(omega_jump_at_keys(interp, proc.V)))
        if len(s_keys) >= 3 else 0.0,
    }
    return SegmentPlan(name=seg.name, kind="sew", t=samples.t, u=samples.u, p_pbase=p,
                       q_pbase=q, theta=theta, feed=feed, duration=float(samples.t[-1]),
                       fit=fit, curve=curve, samples=samples, interp=interp, stats=stats,
                       schedule=seg.schedule)


def _plan_transition(cell: Cell, i: int, seg: TransitionSegment, prev: SegmentPlan,
                     nxt: SegmentPlan) -> SegmentPlan:
    proc = cell.process
    if prev.kind != "sew" or nxt.kind != "sew":
        raise PlanningError("a transition must stand between two sewing segments",
                            file=cell.path, field=f"segments[{i}]")
    V = proc.V
    law = seg.time_law
    if seg.duration_auto and law is None:
        raise PlanningError("duration_s: auto needs the arm's and the positioner's limits: "
                            "resolve the cell with sewtwin.sim.coordinate.coordinate_cell "
                            "(sewtwin plan and simulate do)", file=cell.path,
                            field=f"segments[{i}].duration_s")
    t_a = _unit(prev.curve.derivatives([1.0], order=1)[1][0])
    t_b = _unit(nxt.curve.derivatives([0.0], order=1)[1][0])
    # The needle's angular velocity where the seams stop and start (pbase, rad/s).
    w_a = prev.interp.angular_velocity(np.array([prev.samples.length]), V)[0]
    w_b = nxt.interp.angular_velocity(np.array([0.0]), V)[0]
    try:
        path = plan_transition(prev.p_pbase[-1], V * t_a, prev.q_pbase[-1], nxt.p_pbase[0],
                               V * t_b, nxt.q_pbase[0], lift=seg.lift, via=seg.via,
                               speed=proc.transition_speed, duration=seg.duration, T=proc.T,
                               w_a=w_a, w_b=w_b)
    except ValueError as e:
        raise PlanningError(str(e), file=cell.path, field=f"segments[{i}].duration_s") from e
    # A time law retimes the planned (reference) transition: tau(t) is the reference's own
    # time, with tau' = 1 at both ends so every speed still joins the seams'.
    duration = path.duration if law is None else float(law.duration)
    t = transition_times(duration, proc.T)
    tau = t if law is None else law(t)
    rate = np.ones_like(t) if law is None else law(t, 1)
    p = path.position(tau)
    v = path.position(tau, 1) * rate[:, None]
    q = path.orientation(tau)
    sched = _transition_schedule(cell, i, prev, nxt)
    theta = _schedule_at(cell, sched, tau, path.duration, f"segments[{i}].positioner")
    length = path.length
    speed = path.max_speed if law is None else float(np.max(np.linalg.norm(
        path.position(law(np.linspace(0.0, duration, 2001)), 1), axis=1)
        * law(np.linspace(0.0, duration, 2001), 1)))
    stats = {"name": seg.name, "kind": "transition", "samples": int(len(t)),
             "duration_s": duration, "length_m": length, "max_speed_m_per_s": speed}
    if law is not None:
        stats["reference_duration_s"] = path.duration
    return SegmentPlan(name=seg.name, kind="transition", t=t, u=tau / path.duration, p_pbase=p,
                       q_pbase=q, theta=theta, feed=np.linalg.norm(v, axis=1),
                       duration=duration, path=path, stats=stats,
                       schedule=sched if law is None else sched.retimed(law, path.duration))


def _transition_schedule(cell: Cell, i: int, prev: SegmentPlan, nxt: SegmentPlan):
    """The transition's schedule; a blend leaves and joins at the neighbours' joint speeds
    and accelerations (in the reference transition's time)."""
    sched = cell.segments[i].schedule
    if sched.kind != "blend":
        return sched
    a, b = cell.segments[i - 1].schedule, cell.segments[i + 1].schedule
    return replace(sched, v_start=a.velocity([prev.duration], prev.duration)[0],
                   v_end=b.velocity([0.0], nxt.duration)[0],
                   a_start=a.acceleration([prev.duration], prev.duration)[0],
                   a_end=b.acceleration([0.0], nxt.duration)[0])


def _schedule_at(cell: Cell, sched, t, duration: float, field: str) -> np.ndarray:
    if sched.kind == "auto":
        raise PlanningError("positioner: auto must be resolved with the arm's kinematics: "
                            "sewtwin.sim.coordinate.coordinate_cell (sewtwin plan and simulate "
                            "do)", file=cell.path, field=field)
    return sched.at(t, duration)





def _check_continuity(cell: Cell, segs: list) -> None:
    for i in range(1, len(segs)):
        a, b = segs[i - 1], segs[i]
        seg_b = cell.segments[i]
        # each segment's schedule as run, on its own clock
        th_end = a.schedule.at([a.duration], a.duration)[0]
        th_start = b.schedule.at([0.0], b.duration)[0]
        if np.abs(th_end - th_start).max() > 1e-9:
            raise PlanningError(
                f"positioner jump: starts at {np.round(th_start, 6).tolist()} rad but segment "
                f"'{a.name}' ends at {np.round(th_end, 6).tolist()} rad", file=cell.path,
                field=f"segments[{i}].positioner")
        if a.kind == "sew" and b.kind == "sew" and \
                np.linalg.norm(a.p_pbase[-1] - b.p_pbase[0]) > 1e-6:
            raise PlanningError(
                f"seam '{b.name}' does not start where '{a.name}' ends "
                f"({np.linalg.norm(a.p_pbase[-1] - b.p_pbase[0]):.4g} m apart); put a "
                f"transition segment between them", file=cell.path, field=f"segments[{i}]")


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)

