"""Plan-level checks: caps checked before the work, and the positioner against its limits.

Called by :func:`sewtwin.plan.make_plan`:

- :func:`precheck` before any fitting: at most :data:`MAX_SEAM_POINTS` points per seam, a
  plausible feed and transition speeds (at most :data:`MAX_NEEDLE_SPEED_M_PER_S`), and an
  estimate of the program's sample count (seam polyline length / (V T), transition
  duration / T) of at most :data:`MAX_SAMPLES`, so a ``sampling_time_s: 1.0e-9`` or a
  ``needle_rate_per_min: 1.0e-12`` is refused in microseconds instead of asking for 28 GiB;
- :func:`check_feed_samples` after a seam's fit and before its feed sampling (the fitted
  curve is longer than the polyline of its points, sometimes by much);
- :func:`check_planned` after the segments are planned: the sample count, the transitions'
  needle speed, and every positioner schedule against ``positioner.lower_rad``,
  ``upper_rad``, ``max_velocity_rad_per_s`` (and a maximum acceleration where the cell
  defines one), exactly at the schedule's values and on its samples;
- :func:`located` turns the field path of any error about the cell into its line.

Memory: a planned sample costs about 1.4 kB at the plan's peak (trajectory arrays, eq. 18's
4x4 transforms; tracemalloc on the hat cell at T = 0.1 ms, 184,263 samples), so
:data:`MAX_SAMPLES` bounds a plan near 0.7 GB.
"""

from __future__ import annotations

import contextlib
import math
from pathlib import Path

import numpy as np

from sewtwin.cell import Cell, SewSegment, TransitionSegment
from sewtwin.errors import ConfigError, PlanningError, SewTwinError
from sewtwin.yamlio import field_line

__all__ = ["precheck", "check_feed_samples", "check_planned", "located", "MAX_SAMPLES",
           "MAX_SEAM_POINTS", "MAX_KEY_POSES", "MAX_NEEDLE_SPEED_M_PER_S", "LIMIT_TOL_RAD"]

#: Most samples a planned program may have (all segments together).
MAX_SAMPLES = 500_000
#: Most calibrated points in one seam (the fit solves one system over all of them).
MAX_SEAM_POINTS = 20_000
#: Most key poses on one seam (``key_poses: {every_m: D}`` gives ceil(L / D) + 1): no more
#: than a seam may have points; 20,000 keys plan in about a minute.
MAX_KEY_POSES = MAX_SEAM_POINTS
#: Fastest plausible needle speed relative to the template, sewing or lifted (m/s).
MAX_NEEDLE_SPEED_M_PER_S = 5.0
#: Joint angles may pass a limit by this much (rad) before it counts (rounding of -pi/2).
LIMIT_TOL_RAD = 1e-9


def _polyline_length(points: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)))


def precheck(cell: Cell) -> None:
    """Refuse a cell whose program is implausible or too large, before any work.

    Raises
    ------
    ConfigError
        A seam with more than :data:`MAX_SEAM_POINTS` points, a feed or a transition faster
        than :data:`MAX_NEEDLE_SPEED_M_PER_S`, or an estimated program of more than
        :data:`MAX_SAMPLES` samples; naming the field.
    """
    proc = cell.process
    f = cell.path
    _check_home(cell)
    if proc.V > MAX_NEEDLE_SPEED_M_PER_S:
        fld = "process.feed_m_per_s" if "feed_m_per_s" in cell.raw.get("process", {}) \
            else "process.needle_rate_per_min"
        raise ConfigError(f"feed V = d n / 60 = {proc.V:.6g} m/s is faster than any sewing "
                          f"head (at most {MAX_NEEDLE_SPEED_M_PER_S:g} m/s)", file=f, field=fld)
    step = proc.V * proc.T  # m of seam per sample
    counts: list[tuple[float, str, str]] = []  # (samples, field, how)
    for i, seg in enumerate(cell.segments):
        where = f"segments[{i}]"
        if isinstance(seg, SewSegment):
            if len(seg.points) > MAX_SEAM_POINTS:
                raise ConfigError(f"{len(seg.points)} seam points; at most {MAX_SEAM_POINTS} "
                                  f"per seam (thin the scan first)", file=f,
                                  field=f"{where}.points_m")
            length = _polyline_length(seg.points)
            if seg.key_every is not None:
                # the polyline is about as long as the fitted seam: refuse the clear cases
                # now, check_key_count refuses the rest on the fitted length
                _key_count(cell, i, length, ConfigError, "at least ")
            counts.append((length / step + 1, f"{where}.points_m",
                           f"seam '{seg.name}' of at least {length:.4g} m"))
        elif isinstance(seg, TransitionSegment):
            duration = seg.duration
            if duration is None:
                continue  # from the path length at transition_speed: bounded by the seams
            counts.append((duration / proc.T, f"{where}.duration_s",
                           f"transition '{seg.name}' of {duration:.6g} s"))
            prev, nxt = cell.segments[i - 1], cell.segments[i + 1]
            if isinstance(prev, SewSegment) and isinstance(nxt, SewSegment):
                gap = float(np.linalg.norm(nxt.points[0] - prev.points[-1]))
                if gap / duration > MAX_NEEDLE_SPEED_M_PER_S:
                    raise ConfigError(
                        f"the lifted needle would cross {gap:.4g} m in {duration:.6g} s, at "
                        f"least {gap / duration:.4g} m/s; at most "
                        f"{MAX_NEEDLE_SPEED_M_PER_S:g} m/s is plausible", file=f,
                        field=f"{where}.duration_s")
    if proc.transition_speed > MAX_NEEDLE_SPEED_M_PER_S:
        raise ConfigError(f"expected at most {MAX_NEEDLE_SPEED_M_PER_S:g} m/s, got "
                          f"{proc.transition_speed:.6g}", file=f,
                          field="process.transition_speed_m_per_s")
    total = sum(c[0] for c in counts)
    if total > MAX_SAMPLES:
        big = max(counts)
        # point at the one segment that asks for most of it, else at the sampling itself
        fld = big[1] if big[0] > 0.5 * total and "duration_s" in big[1] else "process"
        raise ConfigError(
            f"the program would take about {total:.3g} samples, more than {MAX_SAMPLES}: "
            f"{big[2]} at V T = {step:.3g} m per sample (sampling_time_s {proc.T:.6g} s, "
            f"feed {proc.V:.6g} m/s)", file=f, field=fld)


def _check_home(cell: Cell) -> None:
    """``arm.home_rad`` has one angle per movable joint of the arm's URDF (when it reads), and
    so has ``arm.max_acceleration_rad_per_s2`` when it is a list of more than one."""
    home = cell.arm.home
    acc = cell.arm.max_acceleration
    if home is None and (acc is None or len(acc) == 1):
        return
    from sewtwin.sim.chain import read_chain  # XML and numpy only: no pybullet here
    from sewtwin.sim.scene import resolve_urdf

    try:
        chain = read_chain(resolve_urdf(cell.arm.urdf, cell.path), cell.arm.flange_link)
    except ConfigError:
        return  # the URDF itself is simulate's to report (plan does not need it)
    if home is not None and len(home) != chain.n:
        raise ConfigError(f"expected {chain.n} joint angles (the movable joints of the arm up "
                          f"to {cell.arm.flange_link!r}), got {len(home)}", file=cell.path,
                          field="arm.home_rad")
    if acc is not None and len(acc) not in (1, chain.n):
        raise ConfigError(f"expected one number (every joint) or {chain.n} (one per movable "
                          f"joint of the arm up to {cell.arm.flange_link!r}), got {len(acc)}",
                          file=cell.path, field="arm.max_acceleration_rad_per_s2")


def check_feed_samples(cell: Cell, i: int, curve_length: float) -> None:
    """Refuse a fitted seam that would need more than :data:`MAX_SAMPLES` feed samples.

    Parameters
    ----------
    cell : Cell
    i : int
        Index of the sewing segment.
    curve_length : float, m
        Arc length of the fitted curve.
    """
    proc = cell.process
    n = curve_length / (proc.V * proc.T) + 1
    if not math.isfinite(n) or n > MAX_SAMPLES:
        raise PlanningError(f"the fitted seam is {curve_length:.4g} m long: {n:.3g} samples at "
                            f"V T = {proc.V * proc.T:.3g} m, more than {MAX_SAMPLES} (check the "
                            f"points or the sampling time)", file=cell.path,
                            field=f"segments[{i}].points_m")


def key_count(cell: Cell, i: int, curve_length: float) -> int:
    """Number of key poses ``key_poses: {every_m: D}`` puts on a fitted seam.

    Parameters
    ----------
    cell : Cell
    i : int
        Index of the sewing segment (its ``key_every`` is set).
    curve_length : float, m
        Arc length of the fitted curve.

    Returns
    -------
    int
        N + 1 keys at arc lengths 0, L/N, ..., L with N = ceil(L / D) (at least 1).

    Raises
    ------
    PlanningError
        More than :data:`MAX_KEY_POSES` keys, naming ``segments[i].key_poses.every_m``.
    """
    return _key_count(cell, i, curve_length, PlanningError, "")


def _key_count(cell: Cell, i: int, length: float, error, about: str) -> int:
    every = cell.segments[i].key_every
    n = length / every - 1e-9
    if not math.isfinite(n) or n + 1 > MAX_KEY_POSES:
        raise error(f"key poses every {every:.6g} m on a seam {about}{length:.4g} m long are "
                    f"{n + 1:.3g} key poses, more than {MAX_KEY_POSES} per seam; expected "
                    f"every_m of at least {length / (MAX_KEY_POSES - 1):.3g} m",
                    file=cell.path, field=f"segments[{i}].key_poses.every_m")
    return max(1, int(math.ceil(n))) + 1


def _schedule_fields(sched, where: str) -> dict:
    """Field path of the theta_a / theta_b / rate vector of a schedule in the cell file."""
    key = {"hold": "hold_rad", "linear": "linear_rad", "blend": "blend_rad",
           "velocity": "velocity", "spline": "auto"}.get(sched.kind, sched.kind)
    base = f"{where}.positioner.{key}"
    if sched.kind == "hold":
        return {"a": base, "b": base, "rate": base, "any": base}
    if sched.kind == "velocity":
        return {"a": f"{base}.start_rad", "rate": f"{base}.rate_rad_per_s", "any": base}
    return {"a": f"{base}.from", "b": f"{base}.to", "any": base}


def check_planned(cell: Cell, segs: list) -> None:
    """Check the planned segments: sample count, transition speed, positioner limits.

    Parameters
    ----------
    cell : Cell
    segs : list of sewtwin.plan.SegmentPlan
        One per cell segment, with ``t`` (s), ``theta`` (k, m) rad and ``duration`` (s);
        ``schedule`` (the resolved schedule) where the planner keeps it.

    Raises
    ------
    PlanningError
        Naming the segment's field, the joint, the time, the value and the limit.
    """
    total = sum(len(sp.t) for sp in segs)
    if total > MAX_SAMPLES:
        raise PlanningError(f"the planned program has {total} samples, more than "
                            f"{MAX_SAMPLES}", file=cell.path, field="process.sampling_time_s")
    for i, sp in enumerate(segs):
        if sp.kind == "transition":
            vmax = float(sp.stats.get("max_speed_m_per_s", 0.0))
            if vmax > MAX_NEEDLE_SPEED_M_PER_S:
                seg = cell.segments[i]
                fld = f"segments[{i}].duration_s" if seg.duration is not None \
                    else "process.transition_speed_m_per_s"
                raise PlanningError(f"the lifted needle reaches {vmax:.4g} m/s relative to the "
                                    f"template in transition '{sp.name}'; at most "
                                    f"{MAX_NEEDLE_SPEED_M_PER_S:g} m/s is plausible",
                                    file=cell.path, field=fld)
    # the values written in the file first (the error points at the very number), then the
    # motion between them
    checks = [_PositionerCheck(cell, i, sp) for i, sp in enumerate(segs)]
    for c in checks:
        c.written_values()
    for c in checks:
        c.motion()


class _PositionerCheck:
    """One segment's positioner schedule against the positioner's limits."""

    def __init__(self, cell: Cell, i: int, sp) -> None:
        pos = cell.positioner
        self.cell, self.sp = cell, sp
        self.sched = getattr(sp, "schedule", None) or cell.segments[i].schedule
        # the fields as the file names them (a retimed blend still is its blend_rad)
        self.fields = _schedule_fields(cell.segments[i].schedule, f"segments[{i}]")
        self.lo = np.asarray(pos.lower, float)
        self.hi = np.asarray(pos.upper, float)
        self.vmax = np.asarray(pos.max_velocity, float)
        amax = getattr(pos, "max_acceleration", None)
        self.amax = None if amax is None else np.asarray(amax, float)

    def refuse(self, fld: str, what: str) -> PlanningError:
        return PlanningError(f"segment '{self.sp.name}': {what}", file=self.cell.path,
                             field=fld)

    def written_values(self) -> None:
        sched, fields = self.sched, self.fields
        for tag, vec in (("a", sched.theta_a), ("b", getattr(sched, "theta_b", None))):
            if vec is None or tag not in fields:
                continue
            for j, x in enumerate(np.asarray(vec, float)):
                _limit(self.refuse, f"{fields[tag]}[{j}]", j, float(x), self.lo[j],
                       self.hi[j], None)
        if sched.kind == "velocity" and sched.rate is not None:
            for j, r in enumerate(np.asarray(sched.rate, float)):
                if abs(r) > self.vmax[j] + 1e-12:
                    raise self.refuse(f"{fields['rate']}[{j}]",
                                      f"joint {j + 1} turns at {abs(r):.6g} rad/s; its limit "
                                      f"is {self.vmax[j]:.6g} rad/s "
                                      f"(positioner.max_velocity_rad_per_s[{j}])")

    def motion(self) -> None:
        """Angles on the samples; speeds (and accelerations) on a fine grid of the schedule."""
        sp, fld = self.sp, self.fields["any"]
        theta = np.asarray(sp.theta, float)
        if theta.size:
            theta = theta.reshape(len(sp.t), -1)
            for j in range(theta.shape[1]):
                k = int(np.argmax(np.maximum(theta[:, j] - self.hi[j], self.lo[j] - theta[:, j])))
                _limit(self.refuse, fld, j, float(theta[k, j]), self.lo[j], self.hi[j],
                       float(sp.t[k]))
        if not sp.duration > 0:
            return
        tt = np.linspace(0.0, sp.duration, 401)
        vel = np.asarray(self.sched.velocity(tt, sp.duration), float)
        for j in range(vel.shape[1]):
            k = int(np.argmax(np.abs(vel[:, j])))
            if abs(vel[k, j]) > self.vmax[j] * (1 + 1e-9):
                raise self.refuse(fld, f"joint {j + 1} turns at {abs(vel[k, j]):.6g} rad/s at "
                                       f"t = {tt[k]:.3f} s; its limit is {self.vmax[j]:.6g} "
                                       f"rad/s (positioner.max_velocity_rad_per_s[{j}])")
        if self.amax is not None and self.sched.kind in ("linear", "blend", "spline"):
            acc = np.gradient(vel, tt, axis=0)
            for j in range(acc.shape[1]):
                k = int(np.argmax(np.abs(acc[1:-1, j]))) + 1
                if abs(acc[k, j]) > self.amax[j] * 1.001:  # finite differences: 0.1 %
                    raise self.refuse(fld, f"joint {j + 1} accelerates at {abs(acc[k, j]):.6g} "
                                           f"rad/s^2 at t = {tt[k]:.3f} s; its limit is "
                                           f"{self.amax[j]:.6g} rad/s^2")


def _limit(refuse, fld: str, j: int, x: float, lo: float, hi: float, t) -> None:
    when = "" if t is None else f" at t = {t:.3f} s"
    if x < lo - LIMIT_TOL_RAD:
        raise refuse(fld, f"joint {j + 1} at {x:.6g} rad{when} is below its lower limit "
                          f"{lo:.6g} rad (positioner.lower_rad[{j}])")
    if x > hi + LIMIT_TOL_RAD:
        raise refuse(fld, f"joint {j + 1} at {x:.6g} rad{when} is above its upper limit "
                          f"{hi:.6g} rad (positioner.upper_rad[{j}])")


@contextlib.contextmanager
def located(cell: Cell):
    """Give an error about the cell file the line of its field (from ``cell.lines``)."""
    try:
        yield
    except SewTwinError as e:
        lines = getattr(cell, "lines", None) or {}
        same = e.file is None or cell.path is None or Path(e.file) == Path(cell.path)
        if e.line is None and e.field and lines and same:
            if e.file is None and cell.path is not None:
                e.file = str(cell.path)
            e.at_line(field_line(lines, e.field))
        raise
