"""Joint limits, resampling to the controller rate, and the checks made before a frame leaves.

Resampling uses a shape-preserving piecewise-cubic Hermite interpolant (scipy's
``PchipInterpolator``) per joint: between two trajectory samples the command stays inside the
interval spanned by those two samples (no overshoot), and it is C1. Orientations (pose
streaming) are resampled with scipy's ``Slerp``, positions with PCHIP.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import PchipInterpolator
from scipy.spatial.transform import Rotation, Slerp

from sewtwin.errors import ConfigError, SafetyError

__all__ = ["JointLimits", "resample", "resample_poses", "check_limits", "limit_violations",
           "approach", "stop_ramp", "retime"]


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits (k joints).

    Attributes
    ----------
    lower, upper : (k,) ndarray, rad
        Position limits.
    velocity : (k,) ndarray, rad/s
        Speed limits (> 0).
    acceleration : (k,) ndarray, rad/s^2
        Acceleration limits (> 0).
    names : tuple of str
        Joint names for reports.
    units : tuple of str
        Position unit of each value for reports (``rad`` by default; ``m`` for positions,
        ``""`` for quaternion components in pose space); rates add ``/s``, ``/s^2``.
    """

    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    names: tuple[str, ...] = ()
    units: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        arrs = [np.atleast_1d(np.asarray(getattr(self, n), dtype=float))
                for n in ("lower", "upper", "velocity", "acceleration")]
        k = len(arrs[0])
        for n, a in zip(("lower", "upper", "velocity", "acceleration"), arrs):
            if a.shape != (k,) or not np.all(np.isfinite(a)):
                raise ValueError(f"JointLimits.{n}: expected ({k},) finite values, got {a}")
            object.__setattr__(self, n, a)
        if np.any(self.lower >= self.upper):
            raise ValueError("JointLimits: expected lower < upper for every joint")
        if np.any(self.velocity <= 0) or np.any(self.acceleration <= 0):
            raise ValueError("JointLimits: expected positive velocity and acceleration limits")
        names = tuple(self.names) or tuple(f"q{j + 1}" for j in range(k))
        if len(names) != k:
            raise ValueError(f"JointLimits.names: expected {k} names, got {len(names)}")
        object.__setattr__(self, "names", names)
        units = tuple(self.units) or ("rad",) * k
        if len(units) != k:
            raise ValueError(f"JointLimits.units: expected {k} units, got {len(units)}")
        object.__setattr__(self, "units", units)

    def __len__(self) -> int:
        return len(self.lower)

    @classmethod
    def default(cls, k: int) -> "JointLimits":
        """Conservative defaults for a k-joint arm: +-2 pi rad, 2 rad/s, 10 rad/s^2."""
        return cls(np.full(k, -2 * math.pi), np.full(k, 2 * math.pi), np.full(k, 2.0),
                   np.full(k, 10.0))

    @classmethod
    def from_yaml(cls, path) -> "JointLimits":
        """Read a limits file::

            joints:
              - {name: j1, lower_rad: -3.1, upper_rad: 3.1, max_velocity_rad_s: 2.0,
                 max_acceleration_rad_s2: 10.0}
              ...

        Raises
        ------
        ConfigError
            Unreadable file, missing or non-numeric fields (naming the field path).
        """
        from sewtwin.yamlio import load_yaml

        path = Path(path)
        ydoc = load_yaml(path, what="limits")
        doc = ydoc.data
        if not isinstance(doc, dict) or not isinstance(doc.get("joints"), list) or not doc["joints"]:
            raise ConfigError("expected a mapping with a non-empty 'joints' list", file=path,
                              field="joints")
        cols: dict[str, list] = {k: [] for k in ("lower_rad", "upper_rad", "max_velocity_rad_s",
                                                 "max_acceleration_rad_s2")}
        names = []
        for i, j in enumerate(doc["joints"]):
            if not isinstance(j, dict):
                raise ydoc.error(f"joints[{i}]", "expected a mapping")
            names.append(str(j.get("name", f"q{i + 1}")))
            for key in cols:
                v = j.get(key)
                if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                    raise ydoc.error(f"joints[{i}].{key}", f"expected a finite number, got {v!r}")
                cols[key].append(float(v))
        try:
            return cls(*(np.array(cols[k]) for k in cols), names=tuple(names))
        except ValueError as e:
            raise ConfigError(str(e), file=path, field="joints") from e

    @classmethod
    def from_urdf(cls, path, acceleration: float = 10.0) -> "JointLimits":
        """Limits of the revolute/prismatic joints of a URDF, in file order.

        URDF has no acceleration limit; ``acceleration`` (rad/s^2) is used for every joint.
        Continuous joints get +-2 pi.
        """
        path = Path(path)
        try:
            root = ET.parse(path).getroot()
        except (OSError, ET.ParseError) as e:
            raise ConfigError(f"cannot read URDF: {e}", file=path) from e
        lo, hi, vel, names = [], [], [], []
        for j in root.iter("joint"):
            kind = j.get("type")
            if kind not in ("revolute", "prismatic", "continuous"):
                continue
            lim = j.find("limit")
            names.append(j.get("name", f"q{len(names) + 1}"))
            if kind == "continuous" or lim is None:
                lo.append(-2 * math.pi)
                hi.append(2 * math.pi)
            else:
                lo.append(float(lim.get("lower", -2 * math.pi)))
                hi.append(float(lim.get("upper", 2 * math.pi)))
            v = float(lim.get("velocity", 0)) if lim is not None else 0.0
            vel.append(v if v > 0 else 2.0)
        if not names:
            raise ConfigError("no movable joints found", file=path, field="robot.joint")
        return cls(np.array(lo), np.array(hi), np.array(vel), np.full(len(names), acceleration),
                   names=tuple(names))


def _ease_time(t0: float, t1: float, ease_in: float, ease_out: float,
               period: float) -> np.ndarray:
    """Trajectory times s(tau) on the command grid tau = i * period.

    ds/dtau rises from 0 to 1 over ``ease_in`` seconds and falls back to 0 over the last
    ``ease_out`` seconds (smoothstep 3x^2 - 2x^3, so the rate itself is C1); elsewhere it is 1.
    The path is the same, only travelled with a smooth start and stop: a trajectory that
    starts or ends in motion is streamed from rest to rest without leaving its samples'
    range.
    """
    dur = (t1 - t0) + 0.5 * (ease_in + ease_out)    # each smoothstep ramp loses half its time
    n = max(2, int(math.ceil(dur / period - 1e-9)) + 1)
    tau = np.arange(n) * period
    rate = np.ones(n)
    if ease_in > 0:
        x = np.clip(tau / ease_in, 0, 1)
        rate = np.minimum(rate, x * x * (3 - 2 * x))
    if ease_out > 0:
        x = np.clip((tau[-1] - tau) / ease_out, 0, 1)
        rate = np.minimum(rate, x * x * (3 - 2 * x))
    s = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * period)])
    return t0 + s * ((t1 - t0) / s[-1])


def _ease_lengths(interp, t0: float, t1: float, acceleration, ease: bool) -> tuple[float, float]:
    if not ease or acceleration is None:
        return 0.0, 0.0
    amax = np.asarray(acceleration, dtype=float)
    d = interp.derivative()
    out = []
    for tt in (t0, t1):
        v = np.abs(np.atleast_1d(d(tt)))[: len(amax)]
        # smoothstep's rate changes at most 1.5 / T: keep that term within a third of amax
        need = float(np.max(4.5 * v / amax)) if v.size else 0.0
        if not need <= 600.0:
            raise SafetyError(f"refused before the first frame: the trajectory starts or ends "
                              f"moving so fast that easing it from or to rest would take "
                              f"{need:.3g} s (speed {float(np.max(v)):.6g} per s)")
        out.append(0.0 if need < 1e-9 else max(0.05, need))
    return out[0], out[1]


def resample(t: np.ndarray, values: np.ndarray, period: float, *,
             acceleration: np.ndarray | None = None, ease: bool = True
             ) -> tuple[np.ndarray, np.ndarray]:
    """Resample joint trajectories to a fixed period without overshoot.

    Parameters
    ----------
    t : (n,) ndarray, s
        Strictly increasing sample times.
    values : (n, k) ndarray
        Samples (rad or m).
    period : float, s
        Controller period.
    acceleration : (k,) ndarray, optional
        Acceleration limits (per s^2). With ``ease`` and a trajectory that starts or ends in
        motion, the path is travelled with a smooth speed ramp from and to rest whose length
        keeps the ramp's own acceleration within a third of these limits.
    ease : bool
        Allow the ramps (see :func:`_ease_time`).

    Returns
    -------
    s_out : (m,) ndarray, s
        Trajectory time of each command (``t[0] .. t[-1]``; command i is sent at
        ``i * period``).
    v_out : (m, k) ndarray
        Interpolated values, shape-preserving (PCHIP): inside each sample interval the
        command stays between the two samples.
    """
    t = np.asarray(t, dtype=float)
    values = np.asarray(values, dtype=float)
    if values.ndim != 2 or len(t) != len(values) or len(t) < 2:
        raise ValueError(f"Expected t (n,) and values (n, k) with n >= 2, got {t.shape}, {values.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(values))):
        raise ValueError("Expected finite trajectory values (found NaN or inf)")
    if period <= 0:
        raise ValueError(f"Expected a positive period, got {period}")
    interp = PchipInterpolator(t, values, axis=0)
    e_in, e_out = _ease_lengths(interp, t[0], t[-1], acceleration, ease)
    s = _ease_time(t[0], t[-1], e_in, e_out, period)
    s[-1] = t[-1]
    return s, interp(np.clip(s, t[0], t[-1]))


def resample_poses(t: np.ndarray, poses: np.ndarray, period: float, *,
                   acceleration: np.ndarray | None = None, ease: bool = True
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Resample needle poses ``(n, 7)`` ``x, y, z, qx, qy, qz, qw`` (m, 1): PCHIP + Slerp."""
    poses = np.asarray(poses, dtype=float)
    if poses.ndim != 2 or poses.shape[1] != 7:
        raise ValueError(f"Expected poses (n, 7), got {poses.shape}")
    t = np.asarray(t, dtype=float)
    s, p = resample(t, poses[:, :3], period,
                    acceleration=None if acceleration is None else np.asarray(acceleration)[:3],
                    ease=ease)
    slerp = Slerp(t, Rotation.from_quat(poses[:, 3:]))
    q = slerp(np.clip(s, t[0], t[-1])).as_quat()
    # keep the sign continuous (q and -q are the same rotation)
    flip = np.cumprod(np.where(np.sum(q[1:] * q[:-1], axis=1) < 0, -1.0, 1.0))
    q[1:] *= flip[:, None]
    return s, np.hstack([p, q])


def limit_violations(q: np.ndarray, period: float, limits: JointLimits,
                     max_report: int = 5, v0: np.ndarray | None = None) -> list[str]:
    """Human-readable violations of position, velocity and acceleration limits.

    Parameters
    ----------
    q : (m, k) ndarray, rad
        Commands at a fixed period.
    period : float, s
    limits : JointLimits
    max_report : int
        At most this many lines (first in time first).
    v0 : (k,) ndarray, optional, rad/s
        Velocity before the first command (default 0: the stream starts from rest).

    Returns
    -------
    list of str
        Empty when every command is within limits.
    """
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != len(limits):
        raise ValueError(f"Expected commands (m, {len(limits)}), got {q.shape}")
    found: list[tuple[int, str]] = []
    bad = ~np.isfinite(q)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        return [f"{limits.names[j]} sample {i}: not a finite number"]
    tol = 1e-9
    u = limits.units

    def per(j: int, rate: str) -> str:
        return f"{u[j]}/{rate}" if u[j] else f"1/{rate}"
    for kind, arr, lo, hi in (("position", q, limits.lower, limits.upper),):
        for i, j in np.argwhere((arr < lo - tol) | (arr > hi + tol))[:max_report]:
            found.append((int(i), f"{limits.names[j]} sample {i} (t={i * period:.4f} s): {kind} "
                                  f"{arr[i, j]:.6g} {u[j]} outside [{lo[j]:.6g}, {hi[j]:.6g}]"
                          .replace("  outside", " outside")))
    v0 = np.zeros(q.shape[1]) if v0 is None else np.asarray(v0, dtype=float)
    v = np.diff(q, axis=0) / period
    vv = np.vstack([v0, v])
    for i, j in np.argwhere(np.abs(v) > limits.velocity * (1 + 1e-9))[:max_report]:
        found.append((int(i) + 1, f"{limits.names[j]} sample {i + 1} (t={(i + 1) * period:.4f} s): "
                                  f"velocity {v[i, j]:.6g} {per(j, 's')} exceeds {limits.velocity[j]:.6g}"))
    a = np.diff(vv, axis=0) / period
    for i, j in np.argwhere(np.abs(a) > limits.acceleration * (1 + 1e-9))[:max_report]:
        found.append((int(i) + 1, f"{limits.names[j]} sample {i + 1} (t={(i + 1) * period:.4f} s): "
                                  f"acceleration {a[i, j]:.6g} {per(j, 's^2')} exceeds "
                                  f"{limits.acceleration[j]:.6g}"))
    found.sort(key=lambda x: x[0])
    return [s for _, s in found[:max_report]]


def check_limits(q: np.ndarray, period: float, limits: JointLimits,
                 v0: np.ndarray | None = None) -> None:
    """Raise :class:`SafetyError` listing the first violations; return None when all is in limits."""
    bad = limit_violations(q, period, limits, v0=v0)
    if bad:
        raise SafetyError("refused before the first frame: " + "; ".join(bad))


def stop_ramp(q_last: np.ndarray, v_last: np.ndarray, period: float,
              acceleration: np.ndarray, max_periods: int) -> np.ndarray:
    """Positions (s, k) that bring the joints from velocity ``v_last`` to rest.

    All joints decelerate together (synchronised, linear velocity decay) in the fewest periods
    that keep every joint's deceleration within ``acceleration`` (rad/s^2), but never more than
    ``max_periods``. The last row repeats: the hold position.
    """
    v_last = np.asarray(v_last, dtype=float)
    need = np.abs(v_last) / (np.asarray(acceleration, dtype=float) * period)
    s = int(min(max_periods, max(1, math.ceil(float(np.max(need)) - 1e-9))))
    steps = [np.asarray(q_last, dtype=float)]
    for i in range(1, s + 1):
        steps.append(steps[-1] + v_last * (1 - i / s) * period)
    return np.array(steps[1:])


def approach(q_from: np.ndarray, q_to: np.ndarray, v_to: np.ndarray, a_to: np.ndarray,
             period: float, limits: JointLimits, max_duration: float = 60.0) -> np.ndarray:
    """A quintic move from rest at ``q_from`` that arrives at ``q_to`` with ``v_to``, ``a_to``.

    Used to resume after a stop: it ends in the plan's own state at the resume sample, so the
    stream continues without a jump in position, velocity or acceleration. The duration grows
    until the move is within ``limits``.

    Returns
    -------
    (s, k) ndarray, rad
        Commands at ``period``, excluding ``q_from`` itself and excluding ``q_to`` (the plan
        sample that follows).
    """
    q0 = np.asarray(q_from, dtype=float)
    q1 = np.asarray(q_to, dtype=float)
    v1 = np.asarray(v_to, dtype=float)
    a1 = np.asarray(a_to, dtype=float)
    d = np.abs(q1 - q0)
    dur = max(2 * period, float(np.max(np.sqrt(5.8 * d / limits.acceleration))),
              float(np.max(1.9 * d / limits.velocity)))
    while dur <= max_duration:
        n = int(math.ceil(dur / period))
        T = n * period
        tau = np.arange(1, n) * period
        # Quintic with boundary conditions (q0, 0, 0) -> (q1, v1, a1) over T.
        h = q1 - q0
        c3 = (20 * h - 8 * v1 * T + a1 * T ** 2) / (2 * T ** 3)
        c4 = (-30 * h + 14 * v1 * T - 2 * a1 * T ** 2) / (2 * T ** 4)
        c5 = (12 * h - 6 * v1 * T + a1 * T ** 2) / (2 * T ** 5)
        tt = tau[:, None]
        q = q0 + c3 * tt ** 3 + c4 * tt ** 4 + c5 * tt ** 5
        full = np.vstack([q0, q, q1])
        if not limit_violations(full, period, limits, max_report=1):
            return q
        dur *= 1.25
    raise SafetyError(f"no move within the joint limits reaches the resume sample in {max_duration:g} s")


def _violation_peaks(q: np.ndarray, period: float, limits: JointLimits) -> list[tuple[int, float]]:
    """(command index, ratio needed) of each velocity/acceleration violation cluster."""
    v = np.diff(q, axis=0) / period
    a = np.diff(np.vstack([np.zeros(q.shape[1]), v]), axis=0) / period
    rv = np.max(np.abs(v) / limits.velocity, axis=1)
    ra = np.max(np.abs(a) / limits.acceleration, axis=1)
    # Slowing by m scales velocity by m and acceleration by about m^2.
    need = np.maximum(rv, np.sqrt(ra))            # row i: command i + 1
    bad = np.flatnonzero(need > 1.0)
    peaks = []
    for cluster in np.split(bad, np.flatnonzero(np.diff(bad) > 3) + 1) if bad.size else []:
        i = int(cluster[np.argmax(need[cluster])])
        peaks.append((i + 1, float(need[i])))
    return peaks


def retime(t: np.ndarray, values: np.ndarray, period: float, limits: JointLimits, *,
           width: float = 0.25, max_iter: int = 30, ease: bool = True
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Slow a joint trajectory down locally until velocity and acceleration are within limits.

    The samples keep their values (the same path, still PCHIP-interpolated, so no overshoot);
    only their times are stretched around each violation by a smooth dip of the speed
    (``(1 - x^2)^2`` bump of half-width ``width`` seconds), deepened until the commands pass.
    Position-limit violations cannot be retimed away and are left for :func:`check_limits`.

    Parameters
    ----------
    t : (n,) ndarray, s
    values : (n, k) ndarray, rad
    period : float, s
    limits : JointLimits
    width : float, s
        Half-width of each slowdown in trajectory time.
    max_iter : int

    Returns
    -------
    s_out : (m,) ndarray, s
        Original trajectory time of each command.
    q_out : (m, k) ndarray, rad
        Commands.
    speed : (m,) ndarray
        Speed factor (1 = as planned) at each command, for reports.
    """
    t = np.asarray(t, dtype=float)
    fine = np.linspace(t[0], t[-1], max(2, int((t[-1] - t[0]) / 1e-3) + 1))
    m = np.ones_like(fine)
    for _ in range(max_iter):
        # Warped sample times: dt' = dt / m.
        w = np.concatenate([[0.0], np.cumsum(0.5 * (1 / m[1:] + 1 / m[:-1]) * np.diff(fine))])
        t_warp = t[0] + np.interp(t, fine, w)
        s_w, q = resample(t_warp, values, period, acceleration=limits.acceleration, ease=ease)
        peaks = _violation_peaks(q, period, limits)
        s_orig = np.interp(s_w, t_warp, t)
        if not peaks:
            speed = np.interp(s_orig, fine, m)
            return s_orig, q, speed
        for i, need in peaks:
            tc = s_orig[min(i, len(s_orig) - 1)]
            x = (fine - tc) / width
            bump = np.where(np.abs(x) < 1, (1 - x * x) ** 2, 0.0)
            m = m * (1 - (1 - 1 / (1.15 * need)) * bump)
    speed = np.interp(s_orig, fine, m)
    return s_orig, q, speed
