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

import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial.transform import Rotation

from sewtwin import plan_checks
from sewtwin.cell import JUMP_TOL_RAD, Cell, KeyPose, Schedule, SewSegment, \
    TransitionSegment, jump_message
from sewtwin.errors import PlanningError
from sewtwin.path.feed import feed_errors, parameters_at_arc_length, sample_feed
from sewtwin.path.fit import fit_curve
from sewtwin.path.onsurface import NormalAlongSeam, fit_on_surface
from sewtwin.path.orientation import FollowingNormal, KeyPoseInterpolator, \
    frame_from_tangent_normal, make_continuous, omega_jump_at_keys
from sewtwin.path.transition import plan_transition, transition_times
from sewtwin.positioner import forward_kinematics
from sewtwin.trajectory import Trajectory
from sewtwin.transforms import transforms_from_poses

__all__ = ["plan_cell", "make_plan", "resolve_schedules", "Plan", "SegmentPlan"]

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
        The fit result, NURBS curve, feed samples and orientation (sewing: a
        KeyPoseInterpolator, or FollowingNormal on a seam on the surface), or the
        transition path (transition).
    surface_seam : sewtwin.path.onsurface.SurfaceSeam or None
        The seam's projected nodes and normals (seams ``on_surface``).
    schedule : sewtwin.cell.Schedule or None
        The resolved positioner schedule as run, on this segment's own clock (``previous``
        filled in; a transition's blend with its neighbours' end speeds; a retimed
        transition's schedule on its time law).
    stats : dict
        JSON-ready figures: length, fit residual, feed error, ...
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
    surface_seam: object = None
    schedule: object = None
    stats: dict = field(default_factory=dict)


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

    Order of work: the seams' geometry first (fit, on the surface where asked, feed
    sampling, orientation: none of it depends on the positioner), then the transitions
    (they join the seams' end states), then the positioner schedules in segment order
    (``previous`` needs the previous segment's duration; a blend needs its neighbours'
    speeds), then eq. 18 for every sample. Caps and the positioner's limits are checked by
    :mod:`sewtwin.plan_checks` (before the work where they can be); an error about a field
    of the cell names its line.
    """
    with plan_checks.located(cell):
        plan_checks.precheck(cell)
        return _make_plan(cell, feed_method=feed_method, orientation=orientation)


def _make_plan(cell: Cell, *, feed_method: str | None = None,
               orientation: str | None = None) -> Plan:
    proc = cell.process
    feed_method = feed_method or proc.feed_method
    orientation = orientation or proc.orientation
    surface = _SurfaceOnDemand(cell)
    planned: dict[int, SegmentPlan] = {}
    for i, seg in enumerate(cell.segments):
        if isinstance(seg, SewSegment):
            planned[i] = _plan_sew(cell, i, seg, feed_method, orientation, surface)
    for i, seg in enumerate(cell.segments):
        if isinstance(seg, TransitionSegment):
            planned[i] = _plan_transition(cell, i, seg, planned[i - 1], planned[i + 1])
    segs = [planned[i] for i in range(len(cell.segments))]
    retimed = {i: sp.path.duration for i, sp in enumerate(segs)
               if sp.kind == "transition" and cell.segments[i].time_law is not None}
    schedules = resolve_schedules(cell, [sp.duration for sp in segs], retimed)
    for sp, sched in zip(segs, schedules):
        sp.schedule = sched
        sp.theta = sched.at(sp.t, sp.duration)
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
                      feed=feed, needle_rate=needle_rate, q_pbase=q_pbase, meta=meta)
    return Plan(trajectory=traj, segments=segs, cell=cell)


# ----------------------------------------------------------------------------- schedules
def resolve_schedules(cell: Cell, durations, references=None) -> list[Schedule]:
    """Every segment's positioner schedule, ready to evaluate on the segment's own clock.

    ``previous`` starts take the previous segment's end (its schedule at its duration), in
    segment order; a transition's ``blend_rad`` takes its neighbours' joint speeds and
    accelerations at its ends; a transition with a time law runs its schedule on the law's
    clock. This is the one place the plan turns the cell's schedules into evaluable ones.

    Parameters
    ----------
    cell : Cell
    durations : sequence of float, s
        Each segment's duration (sewing: from feed sampling; transitions: planned).
    references : dict of int to float, optional
        Reference duration (s) of each retimed transition (its schedule's own duration).

    Returns
    -------
    list of Schedule

    Raises
    ------
    PlanningError
        An unresolved ``auto`` schedule (the commands resolve them with
        :func:`sewtwin.sim.coordinate.coordinate_cell`).
    """
    references = references or {}

    def own(k):          # the duration a segment's schedule itself runs over
        return references.get(k, durations[k])

    out: list[Schedule] = []
    for i, seg in enumerate(cell.segments):
        sched = seg.schedule
        if sched.kind == "auto":
            raise PlanningError("positioner: auto must be resolved with the arm's kinematics: "
                                "sewtwin.sim.coordinate.coordinate_cell (sewtwin plan and "
                                "simulate do)", file=cell.path, field=f"segments[{i}].positioner")
        if sched.from_previous:
            if i == 0:
                raise PlanningError("'previous' in the first segment: nothing to start from",
                                    file=cell.path, field="segments[0].positioner")
            sched = sched.resolve(out[i - 1].end(own(i - 1)))
        out.append(sched)
    for i, seg in enumerate(cell.segments):
        if isinstance(seg, TransitionSegment) and out[i].kind == "blend":
            # the positioner leaves and joins at the neighbouring segments' joint speeds
            # and accelerations
            a, b, Da, Db = out[i - 1], out[i + 1], durations[i - 1], durations[i + 1]
            out[i] = replace(out[i], v_start=a.velocity([Da], Da)[0],
                             v_end=b.velocity([0.0], Db)[0],
                             a_start=a.acceleration([Da], Da)[0],
                             a_end=b.acceleration([0.0], Db)[0])
    for i, D0 in references.items():
        out[i] = out[i].retimed(cell.segments[i].time_law, D0)
    return out


# ----------------------------------------------------------------------------- surface
class _SurfaceOnDemand:
    """The cell's template surface, loaded the first time a seam needs it."""

    def __init__(self, cell: Cell) -> None:
        self.cell = cell
        self._surface = None

    def get(self):
        if self._surface is None:
            from sewtwin.surface import template_surface

            self._surface = template_surface(self.cell.template, self.cell.path)
        return self._surface

    def project(self, points):
        hit = self.get().closest(points)
        return hit.point, hit.distance, hit.normal


def _mm(x: float) -> str:
    # 3 decimals of a mm, or 4 significant digits below that (a max_projection_m of 1e-9 m
    # was "at most 0.000 mm")
    return f"{x * 1e3:.3f} mm" if x >= 1e-5 or x == 0.0 else f"{x * 1e3:.4g} mm"


def _seam_fit(cell: Cell, i: int, seg: SewSegment, surface: _SurfaceOnDemand):
    """Fit of the seam points; on the surface when the seam asks. Returns (fit, seam)."""
    proc = cell.process
    where = f"segments[{i}]"
    points = seg.points
    if seg.on_surface:
        closest, dist, _ = surface.project(points)
        far = np.flatnonzero(dist > seg.max_projection)
        if far.size:
            j = int(far[np.argmax(dist[far])])
            raise PlanningError(
                f"point {j} is {_mm(dist[j])} from the template surface; expected at most "
                f"{_mm(seg.max_projection)} (max_projection_m) for a seam on_surface"
                + (f" ({far.size} points too far)" if far.size > 1 else ""),
                file=cell.path, field=f"{where}.points_m[{j}]")
        points = closest
    try:
        fit = fit_curve(points, degree=proc.degree, mode=proc.fit,
                        parametrization=proc.parametrization, tolerance=proc.tolerance)
    except ValueError as e:
        raise PlanningError(f"cannot fit the seam: {e}", file=cell.path,
                            field=f"{where}.points_m") from e
    if not seg.on_surface:
        return fit, None
    # An edge found first: refitting a seam onto it halves the node spacing to the cap and
    # then reports "cannot follow the surface", which does not say where or why.
    u_chk = np.linspace(0.0, 1.0, int(min(20_001, math.ceil(fit.curve.length / 1e-3) + 2)))
    _, _, n_chk = surface.project(fit.curve.evaluate(u_chk))
    _refuse_crease(cell, i, fit.curve.cumulative_arc_length(u_chk), n_chk,
                   fit.curve.cumulative_arc_length(fit.u_points))
    try:
        seam = fit_on_surface(fit.curve, surface.project, degree=proc.degree,
                              parametrization=proc.parametrization)
    except ValueError as e:
        raise PlanningError(str(e), file=cell.path, field=f"{where}.on_surface") from e
    # Report the calibrated points' distance from the seam that is sewn, each at its own
    # place along it (a global closest point would put the first point of a closed seam,
    # which is also its last, at the end).
    u_pts = _parameters_along(fit.curve, fit.u_points, seam.fit.curve, points)
    _refuse_crease(cell, i, seam.s_nodes, seam.normals,
                   seam.fit.curve.cumulative_arc_length(u_pts))
    resid = np.linalg.norm(seam.fit.curve.evaluate(u_pts) - points, axis=1)
    fit = replace(seam.fit, u_points=u_pts, residual=resid,
                  max_residual=float(resid.max()),
                  rms_residual=float(np.sqrt(np.mean(resid ** 2))), mode=proc.fit)
    return fit, seam


def _refuse_crease(cell: Cell, i: int, s: np.ndarray, normals: np.ndarray,
                   s_pts: np.ndarray) -> None:
    """Refuse a seam on the surface whose normal turns by a crease between two places.

    Parameters
    ----------
    s : (k,) ndarray, m
        Arc lengths along the seam (at most 5 mm apart).
    normals : (k, 3) ndarray
        Surface normals there.
    s_pts : (p,) ndarray, m
        Arc lengths of the seam's points (the message names the nearest).

    Across a mesh edge sharper than ``CREASE_ANGLE_DEG`` the normals are not blended, so the
    needle would turn by the whole angle in one step (a seam around a box's edge turned
    90 deg in one 50 ms sample, 25 rad/s, with no word).
    """
    from sewtwin.surface import CREASE_ANGLE_DEG

    n = normals
    turn = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", n[1:], n[:-1]), -1.0, 1.0)))
    if not turn.size or turn.max() <= CREASE_ANGLE_DEG:
        return
    k = int(np.argmax(turn))
    s0, s1 = float(s[k]), float(s[k + 1])
    j = int(np.argmin(np.abs(np.asarray(s_pts) - 0.5 * (s0 + s1))))
    raise PlanningError(
        f"the template's normal turns {turn[k]:.1f} deg within {_mm(s1 - s0)} of seam at "
        f"{s0:.4g} m (near point {j}): an edge or crease sharper than {CREASE_ANGLE_DEG:g} deg "
        f"that the needle cannot follow; split the seam there or round the edge",
        file=cell.path, field=f"segments[{i}].points_m[{j}]")


def _parameters_along(first, u_first, curve, points) -> np.ndarray:
    """Parameters (n,) on ``curve`` of the points (n, 3) m, in their order along the seam.

    ``first`` is the curve the points were fitted with, ``u_first`` (n,) their parameters
    there. Each point starts at the same fraction of arc length on ``curve`` (the refits
    onto the surface keep the seam's course) and Newton steps move it to the nearest curve
    point from there; the ends stay at u = 0 and 1, where every fit starts and ends.
    """
    frac = first.cumulative_arc_length(np.asarray(u_first, float)) / first.length
    u = parameters_at_arc_length(curve, frac * curve.length)
    X = np.asarray(points, float)
    for _ in range(20):
        C, d1, d2 = curve.derivatives(u, order=2)
        r = C - X
        f = np.einsum("ij,ij->i", r, d1)
        fp = np.einsum("ij,ij->i", d1, d1) + np.einsum("ij,ij->i", r, d2)
        step = np.where(fp > 0.0, f / np.where(fp > 0.0, fp, 1.0), 0.0)
        u_new = np.clip(u - step, 0.0, 1.0)
        worse = np.linalg.norm(curve.evaluate(u_new) - X, axis=1) > np.linalg.norm(r, axis=1)
        u_new = np.where(worse, u, u_new)
        if np.max(np.abs(u_new - u)) <= 1e-15:
            break
        u = u_new
    u[0], u[-1] = 0.0, 1.0
    return u


def _key_frames(cell: Cell, i: int, seg: SewSegment, curve, u_keys, s_keys, normal_at,
                surface: _SurfaceOnDemand, key_specs) -> np.ndarray:
    """Key quaternions ``R_pbase_needle`` (k, 4) from the key poses' normals or quaternions."""
    where = f"segments[{i}]"
    C1 = curve.derivatives(u_keys, order=1)[1]
    tangents = C1 / np.linalg.norm(C1, axis=1, keepdims=True)
    need = [k for k, kp in enumerate(key_specs) if kp.q_pbase is None and kp.normal is None]
    from_surface = {}
    if need:
        if normal_at is not None:
            ns = normal_at(s_keys[need])
        else:
            closest, dist, ns = surface.project(curve.evaluate(u_keys[need]))
            for k, d in zip(need, dist):
                if d > seg.max_projection:
                    field = f"{where}.key_poses[{k}]" if seg.key_every is None \
                        else f"{where}.key_poses.every_m"
                    raise PlanningError(
                        f"key pose at {s_keys[k]:.6g} m of seam has no normal and the seam is "
                        f"{_mm(d)} from the template surface there; expected at most "
                        f"{_mm(seg.max_projection)} (max_projection_m), or give the normal",
                        file=cell.path, field=field)
        from_surface = dict(zip(need, ns))
    q_keys = []
    for k, kp in enumerate(key_specs):
        if kp.q_pbase is not None:
            q_keys.append(kp.q_pbase)
            continue
        given = kp.normal is not None
        n = kp.normal if given else from_surface[k]
        # The fabric normal is the measured quantity (the flap stands along it between the
        # clamping plates); the fitted curve's tangent may lean out of the tangent plane by
        # the fit error. So Z = -normal exactly and the tangent is projected onto the plane.
        lean = np.degrees(np.arcsin(min(1.0, abs(float(np.dot(tangents[k], n))))))
        if given and lean > MAX_NORMAL_LEAN_DEG:
            raise PlanningError(
                f"the fabric normal must be perpendicular to the seam: it leans "
                f"{lean:.1f} deg towards the tangent (at most {MAX_NORMAL_LEAN_DEG} deg)",
                file=cell.path, field=f"{where}.key_poses[{k}].normal")
        t_k = tangents[k] - np.dot(tangents[k], n) * n
        try:
            q_keys.append(frame_from_tangent_normal(t_k[None], n[None])[0])
        except ValueError as e:
            raise PlanningError(f"normal is parallel to the seam tangent ({e})",
                                file=cell.path, field=f"{where}.key_poses[{k}]") from e
    return np.asarray(q_keys)


def _key_poses(cell: Cell, i: int, seg: SewSegment, fit, curve):
    """Key poses of a seam as (specs, labels, u_keys, s_keys)."""
    if seg.key_every is not None:
        L = curve.length
        s_keys = np.linspace(0.0, L, plan_checks.key_count(cell, i, L))
        u_keys = parameters_at_arc_length(curve, s_keys)
        u_keys[0], u_keys[-1] = 0.0, 1.0
        s_keys = curve.cumulative_arc_length(u_keys)
        specs = [KeyPose(point=-1) for _ in s_keys]
        labels = [f"{seg.name}@{s:.3f}m" for s in s_keys]
        return specs, labels, u_keys, s_keys
    u_keys = fit.u_points[[k.point for k in seg.key_poses]]
    s_keys = curve.cumulative_arc_length(u_keys)
    bad = np.flatnonzero(np.diff(s_keys) <= 0)
    if bad.size:
        raise PlanningError("two key poses fall on the same place of the fitted seam",
                            file=cell.path, field=f"segments[{i}].key_poses[{bad[0] + 1}]")
    return list(seg.key_poses), list(seg.key_labels), u_keys, s_keys


# ----------------------------------------------------------------------------- segments
def _plan_sew(cell: Cell, i: int, seg: SewSegment, feed_method: str,
              orientation: str, surface: _SurfaceOnDemand) -> SegmentPlan:
    proc = cell.process
    where = f"segments[{i}]"
    fit, seam = _seam_fit(cell, i, seg, surface)
    curve = fit.curve
    plan_checks.check_feed_samples(cell, i, curve.length)
    try:
        samples = sample_feed(curve, proc.V, proc.T, method=feed_method)
    except ValueError as e:
        raise PlanningError(f"cannot sample the seam at constant feed: {e}", file=cell.path,
                            field=f"{where}.points_m") from e
    errs = feed_errors(curve, samples, proc.V, proc.T)

    # Key poses sit at the key seam points (or every key_every m); the orientation is
    # scheduled by arc length. On the surface the needle's Z follows the surface normal.
    normal_at = NormalAlongSeam(seam.s_nodes, seam.normals) if seam is not None else None
    specs, labels, u_keys, s_keys = _key_poses(cell, i, seg, fit, curve)
    q_keys = _key_frames(cell, i, seg, curve, u_keys, s_keys, normal_at, surface, specs)
    interp = KeyPoseInterpolator(s_keys, q_keys, method=orientation)
    orient = interp if normal_at is None else \
        FollowingNormal(interp, normal_at, (0.0, samples.length))
    q = orient(samples.s)
    p = curve.evaluate(samples.u)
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
        "key_labels": labels, "key_s_m": s_keys.tolist(),
        # angular-velocity jump at the interior key poses, relative to the mean |omega|
        "max_omega_jump": float(np.max(omega_jump_at_keys(interp, proc.V)))
        if len(s_keys) >= 3 else 0.0,
    }
    if seam is not None:
        stats.update(on_surface=True, surface_max_deviation_m=seam.max_deviation,
                     surface_nodes=int(len(seam.nodes)), surface_passes=seam.passes)
    return SegmentPlan(name=seg.name, kind="sew", t=samples.t, u=samples.u, p_pbase=p,
                       q_pbase=q, theta=None, feed=feed, duration=float(samples.t[-1]),
                       fit=fit, curve=curve, samples=samples, interp=orient,
                       surface_seam=seam, stats=stats)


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
    # The needle's angular velocity where the seams stop and start (pbase, rad/s), at the
    # very samples the seams end and start on.
    w_a = prev.interp.angular_velocity(np.array([prev.samples.s[-1]]), V)[0]
    w_b = nxt.interp.angular_velocity(np.array([nxt.samples.s[0]]), V)[0]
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
    speed = path.max_speed
    if law is not None:
        tt = np.linspace(0.0, duration, 2001)
        speed = float(np.max(np.linalg.norm(path.position(law(tt), 1), axis=1) * law(tt, 1)))
    stats = {"name": seg.name, "kind": "transition", "samples": int(len(t)),
             "duration_s": duration, "length_m": path.length, "max_speed_m_per_s": speed}
    if law is not None:
        stats["reference_duration_s"] = path.duration
    return SegmentPlan(name=seg.name, kind="transition", t=t, u=tau / path.duration, p_pbase=p,
                       q_pbase=q, theta=None, feed=np.linalg.norm(v, axis=1),
                       duration=duration, path=path, stats=stats)


def _check_continuity(cell: Cell, segs: list) -> None:
    for i in range(1, len(segs)):
        a, b = segs[i - 1], segs[i]
        th_end = a.schedule.end(a.duration)
        th_start = b.schedule.at([0.0], b.duration)[0]
        if np.abs(th_end - th_start).max() > JUMP_TOL_RAD:
            raise PlanningError(jump_message(th_start, th_end, a.name), file=cell.path,
                                field=f"segments[{i}].positioner")
        if a.kind == "sew" and b.kind == "sew" and \
                np.linalg.norm(a.p_pbase[-1] - b.p_pbase[0]) > 1e-6:
            raise PlanningError(
                f"seam '{b.name}' does not start where '{a.name}' ends "
                f"({np.linalg.norm(a.p_pbase[-1] - b.p_pbase[0]):.4g} m apart); put a "
                f"transition segment between them", file=cell.path, field=f"segments[{i}]")


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)
