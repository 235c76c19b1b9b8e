"""Timing feasibility of a joint path: joint speeds and torques against the URDF limits.

The joint path ``q_i`` at the node times ``t_i`` is interpolated by a piecewise cubic spline
in time (:func:`joint_spline`: one not-a-knot piece per seam, clamped transition pieces in
between), the same curve the physics run commands. On a fine grid
the joint speeds are compared with the URDF ``velocity`` limits (and the positioner's speeds
with the cell's ``max_velocity``); at every node and interval midpoint pybullet's inverse
dynamics gives the joint torques for (q, q', q''), compared with the URDF ``effort`` limits.

Where a limit binds, the path is slowed locally by time scaling: an interval of length dt is
stretched to k dt. The geometric path in joint space (arm and positioner together) stays the
same, so the seam on the template is unchanged; speeds scale by 1/k and the velocity part of
the torque by 1/k^2 (gravity does not scale). The feed and the needle rate are divided by the
same k, so the stitch length d = 60 feed / n stays as planned. The report lists every
slowed stretch with its segment, time, factor, joint and reason.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.interpolate import CubicSpline, PPoly

__all__ = ["TimingResult", "joint_spline", "spline_breaks", "check_timing", "time_scale",
           "spread_binding", "limit_name", "SUBSAMPLES"]

SUBSAMPLES = 10    # velocity samples per interval
TARGET = 0.95      # time scaling aims at this fraction of a binding limit


def spline_breaks(sewing) -> list[int]:
    """Node indices where the joint spline is pieced: the ends of every sewing run.

    Parameters
    ----------
    sewing : (n,) array_like of bool

    Returns
    -------
    list of int
        The last node of each sewing run and the first node of the next one.
    """
    sew = np.asarray(sewing, dtype=bool)
    out = []
    for i in range(1, len(sew)):
        if sew[i] != sew[i - 1]:
            out.append(i - 1 if sew[i - 1] else i)
    return sorted(set(out))


def joint_spline(t, q, sewing=None) -> PPoly:
    """Piecewise cubic spline of joint angles ``q`` (n, k) rad over node times ``t`` (n,) s.

    Without ``sewing`` one not-a-knot cubic spline (scipy ``CubicSpline``). With it, the
    spline is pieced at the ends of every sewing run (:func:`spline_breaks`): each sewing run
    gets its own not-a-knot spline, so its speeds between the nodes are the plan's (one C2
    spline across a seam's end would bend the last sewing intervals: measured up to 9 %
    speed error next to the hat crown's short last step), and each transition piece is
    clamped to the neighbouring seams' end speeds, so the whole curve stays C1.

    Parameters
    ----------
    t : (n,) array_like, s
    q : (n, k) array_like, rad
    sewing : (n,) array_like of bool, optional

    Returns
    -------
    scipy.interpolate.PPoly
        ``sp(t)`` positions, ``sp(t, 1)`` speeds, ``sp(t, 2)`` accelerations.
    """
    t = np.asarray(t, dtype=float)
    q = np.asarray(q, dtype=float)
    if sewing is None:
        return CubicSpline(t, q, axis=0)
    sew = np.asarray(sewing, dtype=bool)
    cuts = [0] + [b for b in spline_breaks(sew) if 0 < b < len(t) - 1] + [len(t) - 1]
    spans = [(a, b) for a, b in zip(cuts[:-1], cuts[1:]) if b > a]
    is_sew = [bool(np.all(sew[a:b + 1])) for a, b in spans]
    pieces: list = [None] * len(spans)
    for k, (a, b) in enumerate(spans):
        if is_sew[k]:
            pieces[k] = CubicSpline(t[a:b + 1], q[a:b + 1], axis=0)
    for k, (a, b) in enumerate(spans):
        if is_sew[k]:
            continue
        left = pieces[k - 1](t[a], 1) if k > 0 and is_sew[k - 1] else None
        right = pieces[k + 1](t[b], 1) if k + 1 < len(spans) and is_sew[k + 1] else None
        bc = ((1, left) if left is not None else "not-a-knot",
              (1, right) if right is not None else "not-a-knot")
        if b - a < 2 and "not-a-knot" in bc:
            bc = "not-a-knot"
        pieces[k] = CubicSpline(t[a:b + 1], q[a:b + 1], axis=0, bc_type=bc)
    if len(pieces) == 1:
        return pieces[0]
    c = np.concatenate([pc.c for pc in pieces], axis=1)
    x = np.concatenate([pieces[0].x] + [pc.x[1:] for pc in pieces[1:]])
    return PPoly(c, x)


@dataclass(frozen=True)
class TimingResult:
    """Joint speeds and torques of a timed path, and the slow-downs applied.

    Attributes
    ----------
    trajectory : sewtwin.trajectory.Trajectory
        The (possibly time-scaled) trajectory, joints filled.
    qd_max : (k,) ndarray, rad/s
        Largest joint speed over the path (spline).
    qd_limit : (k,) ndarray, rad/s
    tau_max : (k,) ndarray, N m
        Largest inverse-dynamics torque at nodes and midpoints.
    tau_limit : (k,) ndarray, N m
    qdd_max : (k,) ndarray, rad/s^2
    theta_d_max : (m,) ndarray, rad/s
    theta_d_limit : (m,) ndarray, rad/s
    slowdowns : list of dict
        ``{segment, t_start, t_end, factor, joint, reason}`` in the *scaled* time.
    ok : bool
        Every speed and torque within its limit.
    """

    trajectory: object
    qd_max: np.ndarray
    qd_limit: np.ndarray
    tau_max: np.ndarray
    tau_limit: np.ndarray
    qdd_max: np.ndarray
    theta_d_max: np.ndarray
    theta_d_limit: np.ndarray
    slowdowns: list = field(default_factory=list)
    ok: bool = True


def _interval_ratios(scene, t, q, theta, qd_lim, tau_lim, th_lim, sewing=None):
    """Per interval: (velocity ratio, torque ratio, joint names) and global maxima."""
    import pybullet as p

    n = len(t)
    sp = joint_spline(t, q, sewing)
    s = np.linspace(0, 1, SUBSAMPLES + 1)
    tt = (t[:-1, None] + (t[1:] - t[:-1])[:, None] * s[None, :])        # (n-1, S+1)
    qd = sp(tt.ravel(), 1).reshape(n - 1, SUBSAMPLES + 1, -1)
    qdd = sp(tt.ravel(), 2).reshape(n - 1, SUBSAMPLES + 1, -1)
    vr = np.abs(qd) / qd_lim                                           # (n-1, S+1, k)
    thd = np.diff(theta, axis=0) / np.diff(t)[:, None]                  # piecewise linear
    tr = np.abs(thd) / th_lim
    # torques at the interval ends and middle (inverse dynamics, gravity included)
    k = q.shape[1]
    movable = scene.arm_movable
    idx = [movable.index(j) for j in scene._arm_q_index]
    tau_ratio = np.zeros((n - 1, k))
    tau_max = np.zeros(k)
    samples = (0, SUBSAMPLES // 2, SUBSAMPLES)
    for i in range(n - 1):
        for j in samples:
            qq = np.zeros(len(movable))
            vv = np.zeros(len(movable))
            aa = np.zeros(len(movable))
            qq[idx] = sp(tt[i, j])
            vv[idx] = qd[i, j]
            aa[idx] = qdd[i, j]
            tau = np.array(p.calculateInverseDynamics(scene.arm_id, qq.tolist(), vv.tolist(),
                                                      aa.tolist(), physicsClientId=scene.client))
            g = np.array(p.calculateInverseDynamics(scene.arm_id, qq.tolist(),
                                                    [0.0] * len(movable), [0.0] * len(movable),
                                                    physicsClientId=scene.client))
            tau, g = tau[idx], g[idx]
            tau_max = np.maximum(tau_max, np.abs(tau))
            # speeds scale the non-gravity part by 1/k^2: ratio^2 of what is left for it
            room = np.maximum(tau_lim - np.abs(g), 1e-9)
            tau_ratio[i] = np.maximum(tau_ratio[i], np.sqrt(np.abs(tau - g) / room)
                                      * (np.abs(tau) > tau_lim))
    return dict(vel=vr.max(axis=1), theta=tr, tau=tau_ratio, qd_max=np.abs(qd).max(axis=(0, 1)),
                qdd_max=np.abs(qdd).max(axis=(0, 1)), tau_max=tau_max,
                thd_max=np.abs(thd).max(axis=0))


def spread_binding(k) -> tuple[np.ndarray, np.ndarray]:
    """Spread per-interval slow-down factors to the neighbours, remembering the source.

    The spline's speed in an interval depends on its neighbours too, so each interval takes
    the largest factor of itself and its two neighbours.

    Parameters
    ----------
    k : (n,) array_like
        Own factor of each interval (1 where nothing binds).

    Returns
    -------
    k_spread : (n,) ndarray
    source : (n,) int ndarray
        The interval whose own factor each interval took (itself on ties).
    """
    k = np.asarray(k, dtype=float)
    n = len(k)
    cand = np.stack([k, np.r_[1.0, k[:-1]], np.r_[k[1:], 1.0]])   # self first: wins ties
    pick = np.argmax(cand, axis=0)
    source = np.arange(n) + np.array([0, -1, 1])[pick]
    return cand[pick, np.arange(n)], np.clip(source, 0, max(n - 1, 0))


def limit_name(j: int, joint_names, m: int) -> tuple[str, str]:
    """(joint, reason) of column ``j`` of the ratio table: arm speeds, positioner, torques."""
    nk = len(joint_names)
    if j < nk:
        return joint_names[j], "joint speed"
    if j < nk + m:
        return f"positioner joint {j - nk + 1}", "positioner speed"
    return joint_names[j - nk - m], "joint torque"


def check_timing(scene, traj, q, *, velocity_limits=None, effort_limits=None) -> TimingResult:
    """Joint speeds and torques of a timed joint path against the limits (no scaling).

    Parameters
    ----------
    scene : sewtwin.sim.scene.Scene
    traj : sewtwin.trajectory.Trajectory
    q : (n, k) array_like, rad
    velocity_limits, effort_limits : (k,) array_like, optional
        Override the URDF's limits (rad/s, N m).

    Returns
    -------
    TimingResult
    """
    return time_scale(scene, traj, q, velocity_limits=velocity_limits,
                      effort_limits=effort_limits, scale=False)


def time_scale(scene, traj, q, *, velocity_limits=None, effort_limits=None,
               scale: bool = True, max_rounds: int = 8) -> TimingResult:
    """Check the timing and slow the path down locally where a limit binds.

    Parameters
    ----------
    scene : sewtwin.sim.scene.Scene
    traj : sewtwin.trajectory.Trajectory
    q : (n, k) array_like, rad
        Arm joints at the nodes.
    velocity_limits, effort_limits : (k,) array_like, optional
        Override the URDF's limits (rad/s, N m).
    scale : bool
        False only checks.
    max_rounds : int
        Scaling rounds (each recomputes the spline).

    Returns
    -------
    TimingResult
        With the scaled trajectory (joints filled) and the list of slow-downs.
    """
    q = np.asarray(q, dtype=float)
    ch = scene.chain
    qd_lim = np.asarray(ch.velocity if velocity_limits is None else velocity_limits, float)
    tau_lim = np.asarray(ch.effort if effort_limits is None else effort_limits, float)
    th_lim = np.asarray(scene.cell.positioner.max_velocity, dtype=float)
    t = traj.t.copy()
    theta = traj.theta
    k_total = np.ones(len(t) - 1)
    why = [None] * (len(t) - 1)
    for _ in range(max_rounds):
        r = _interval_ratios(scene, t, q, theta, qd_lim, tau_lim, th_lim, traj.sewing)
        ratios = np.concatenate([r["vel"], r["theta"], r["tau"]], axis=1)
        worst = ratios.max(axis=1)
        if not scale or worst.max() <= 1.0:
            break
        k, src = spread_binding(np.where(worst > 1.0, worst / TARGET, 1.0))
        for i in np.flatnonzero(k > 1.0):
            # the limit that binds where the slow-down comes from, not this interval's own
            # largest ratio (an interval slowed for its neighbour may bind on nothing)
            why[i] = limit_name(int(ratios[src[i]].argmax()), ch.names, theta.shape[1])
        k_total *= k
        t = np.concatenate([[t[0]], t[0] + np.cumsum(np.diff(t) * k)])
    ok = bool(ratios.max() <= 1.0)
    out = traj
    slowdowns = []
    if np.any(k_total > 1.0):
        # a node's feed and needle rate hold until the next node (zero-order hold, as a
        # controller applies per-sample set points): node i takes its interval's factor
        kn = np.r_[k_total, k_total[-1]]
        out = replace(traj, t=t, feed=traj.feed / kn, needle_rate=traj.needle_rate / kn)
        i = 0
        while i < len(k_total):
            if k_total[i] > 1.0:
                j = i
                while j + 1 < len(k_total) and k_total[j + 1] > 1.0:
                    j += 1
                worst_i = i + int(np.argmax(k_total[i:j + 1]))
                name, reason = why[worst_i] or ("?", "limit")
                slowdowns.append(dict(segment=str(traj.segment[i]), t_start=float(t[i]),
                                      t_end=float(t[j + 1]), factor=float(k_total[i:j + 1].max()),
                                      joint=name, reason=reason, nodes=[int(i), int(j + 1)]))
                i = j + 1
            else:
                i += 1
    out = out.with_joints(q)
    return TimingResult(trajectory=out, qd_max=r["qd_max"], qd_limit=qd_lim,
                        tau_max=r["tau_max"], tau_limit=tau_lim, qdd_max=r["qdd_max"],
                        theta_d_max=r["thd_max"], theta_d_limit=th_lim, slowdowns=slowdowns,
                        ok=ok)
