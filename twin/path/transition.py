"""Transitions: the needle lifted, moving from one seam's end to the next seam's start.

Planned in the template frame pbase (the fabric's frame), so the needle keeps its clearance
from the template however the positioner turns meanwhile. Position: geometry and timing
apart. The path is a C2 cubic through ``p_a, p_a + lift n_a, via..., p_b + lift n_b, p_b``
(chord-length parameter) leaving and arriving along the seams' tangents; it is travelled by
arc length s(t), a quintic from s = 0 at the previous seam's feed to s = L at the next one's
with zero tangential acceleration at both ends. So the needle's velocity relative to the
fabric is continuous where sewing stops and starts, and its speed has no bumps from the
waypoint spacing (a spline timed through the waypoints directly swung between 5 and 8.4
cm/s on the hat). Without a given duration the transition runs at the nominal speed.

Orientation: the seams' angular velocities continue into the transition too (a step in the
needle's angular velocity is a step in the wrist's joint speeds). Near each end the frame is
the seam's end frame rotated on at the seam's own body rate, fading out,
``A(t) = R_a exp(tau_a(t) w_a)`` and ``B(t) = R_b exp(tau_b(t) w_b)`` with
``tau_a = t (1 - x)^3`` and ``tau_b = (t - D) x^3`` (x = t/D: slope 1 at their own end, zero
at the other; the run-on is at most 0.105 D). Measured on the hat: a higher power (faster
fade) keeps the wrist farther from its limit (joint 5 margin 0.065 rad with the cube, 0.149
rad with the 6th power) but raises the joint accelerations the 250 Hz streamer sees past its
10 rad/s^2 default (10.1 with the 4th power); the cube passes both), and the needle turns from A to B along the geodesic with a quintic smoothstep
sigma(x): ``R(t) = A exp(sigma log(A^-1 B))``. Since sigma and its slope vanish at x = 0 and
sigma = 1 with zero slope at x = 1, R and its angular velocity equal the seams' at both ends.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import BPoly, CubicSpline
from scipy.spatial.transform import Rotation

__all__ = ["TransitionPath", "plan_transition", "transition_times"]


@dataclass(frozen=True)
class TransitionPath:
    """A planned transition in pbase.

    Attributes
    ----------
    duration : float, s
    position : callable
        ``position(t)`` -> p_pbase (n, 3) m at local times t (n,) s; ``position(t, 1)`` is the
        velocity (m/s), like a scipy spline.
    q_a, q_b : (4,) ndarray
        Needle orientations in pbase at the start and end (scalar-last).
    max_speed : float, m/s
        Largest needle speed relative to the template (sampled densely).
    w_a, w_b : (3,) ndarray, rad/s
        Angular velocities of the needle in pbase at the start and end (the seams').
    length : float, m
        Arc length of the path.
    """

    duration: float
    position: object
    q_a: np.ndarray
    q_b: np.ndarray
    max_speed: float
    w_a: np.ndarray = field(default_factory=lambda: np.zeros(3))
    w_b: np.ndarray = field(default_factory=lambda: np.zeros(3))
    length: float = 0.0

    def orientation(self, t) -> np.ndarray:
        """Needle orientation (n, 4) in pbase at local times ``t`` (n,) in s."""
        t = np.clip(np.atleast_1d(np.asarray(t, dtype=float)), 0.0, self.duration)
        D = self.duration
        x = t / D
        sigma = x ** 3 * (10.0 - 15.0 * x + 6.0 * x ** 2)  # quintic smoothstep
        R_a, R_b = Rotation.from_quat(self.q_a), Rotation.from_quat(self.q_b)
        # body rates: R_a^T w_a (w_a is spatial, in pbase)
        wa_body, wb_body = R_a.inv().apply(self.w_a), R_b.inv().apply(self.w_b)
        tau_a = t * (1.0 - x) ** 3
        tau_b = (t - D) * x ** 3
        A = R_a * Rotation.from_rotvec(tau_a[:, None] * wa_body)
        B = R_b * Rotation.from_rotvec(tau_b[:, None] * wb_body)
        L = self._continuous_log(t, (A.inv() * B).as_rotvec())
        return (A * Rotation.from_rotvec(sigma[:, None] * L)).as_quat()

    def _continuous_log(self, t: np.ndarray, L: np.ndarray) -> np.ndarray:
        """``log(A^-1 B)`` (n, 3) on the branch that is continuous in t.

        The principal rotation vector flips from +pi to -pi about its axis when the relative
        rotation between the run-on end frames passes half a turn (seams whose needle turns
        fast at the ends run on far enough to do so); A exp(sigma L) then jumps by up to
        sigma * 2 pi, a whole wrist turn in one sample. The branch is followed on a fine grid
        from the middle of the move (where the principal value is kept) outwards, and each
        requested time takes the branch nearest that reference.
        """
        grid = np.linspace(0.0, self.duration, 2001)
        cands = _branches(self._principal_log(grid))          # (5, g, 3)
        ref = np.empty((len(grid), 3))
        mid = len(grid) // 2
        ref[mid] = cands[2, mid]                              # the principal value
        for order in (range(mid + 1, len(grid)), range(mid - 1, -1, -1)):
            prev = ref[mid]
            for k in order:
                c = cands[:, k]
                prev = ref[k] = c[np.argmin(((c - prev) ** 2).sum(axis=1))]
        near = np.stack([np.interp(t, grid, ref[:, j]) for j in range(3)], axis=1)
        return _nearest_branch(L, near)

    def _principal_log(self, t: np.ndarray) -> np.ndarray:
        D = self.duration
        x = t / D
        R_a, R_b = Rotation.from_quat(self.q_a), Rotation.from_quat(self.q_b)
        wa_body, wb_body = R_a.inv().apply(self.w_a), R_b.inv().apply(self.w_b)
        A = R_a * Rotation.from_rotvec((t * (1.0 - x) ** 3)[:, None] * wa_body)
        B = R_b * Rotation.from_rotvec(((t - D) * x ** 3)[:, None] * wb_body)
        return (A.inv() * B).as_rotvec()


def _branches(r: np.ndarray) -> np.ndarray:
    """The rotation vectors r + 2 pi k r/|r|, k = -2..2 (one rotation): (5, n, 3), rad."""
    r = np.asarray(r, float)
    ang = np.linalg.norm(r, axis=-1, keepdims=True)
    axis = np.where(ang > 1e-12, r / np.where(ang > 1e-12, ang, 1.0), 0.0)
    return np.stack([r + 2.0 * math.pi * k * axis for k in (-2, -1, 0, 1, 2)], axis=0)


def _nearest_branch(r: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Of the rotation vectors that give the rotation r (n, 3), those nearest ``ref`` (n, 3)."""
    cands = _branches(r)
    best = np.argmin(np.linalg.norm(cands - np.asarray(ref, float)[None], axis=-1), axis=0)
    return np.take_along_axis(cands, best[None, ..., None], axis=0)[0]


def plan_transition(p_a, v_a, q_a, p_b, v_b, q_b, *, lift: float, via=None,
                    speed: float, duration: float | None, T: float, w_a=None,
                    w_b=None) -> TransitionPath:
    """Plan a lifted move in pbase between two seams.

    Parameters
    ----------
    p_a, p_b : (3,) array_like, m
        Needle position at the end of the previous seam and the start of the next, pbase.
    v_a, v_b : (3,) array_like, m/s
        Needle velocity relative to the fabric there (feed V along the seam tangent).
    q_a, q_b : (4,) array_like
        Needle orientations there (pbase, scalar-last). The fabric normal is the needle
        frame's -Z axis (the needle frame of docs/orientation.md: Z = -fabric normal).
    lift : float, m
        Clearance along the fabric normal at both ends.
    via : (k, 3) array_like or None, m
        Clearance waypoints in pbase.
    w_a, w_b : (3,) array_like or None, rad/s
        Needle angular velocities in pbase at the seam end and the next seam start (None:
        at rest).
    speed : float, m/s
        Nominal speed used to choose the duration when ``duration`` is None.
    duration : float or None, s
        Duration of the move. None: the path's length / ``speed``, rounded up to a whole number
        of sampling periods.
    T : float, s
        Sampling time (the duration is rounded to it).

    Returns
    -------
    TransitionPath

    Raises
    ------
    ValueError
        A duration so long that the needle would have to stop or turn back on the way.
    """
    p_a, p_b = np.asarray(p_a, float), np.asarray(p_b, float)
    q_a, q_b = np.asarray(q_a, float), np.asarray(q_b, float)
    n_a = -Rotation.from_quat(q_a).as_matrix()[:, 2]
    n_b = -Rotation.from_quat(q_b).as_matrix()[:, 2]
    via = np.zeros((0, 3)) if via is None else np.asarray(via, float).reshape(-1, 3)
    # The needle rises (and later sinks) along the fabric normal while it keeps moving along
    # the seam: the lift points sit `lift` out and `lift` ahead (behind), so the path turns on
    # a radius of about `lift` instead of folding back on itself.
    ta0 = np.asarray(v_a, float) / max(float(np.linalg.norm(v_a)), 1e-300)
    tb0 = np.asarray(v_b, float) / max(float(np.linalg.norm(v_b)), 1e-300)
    pts = [p_a]
    if lift > 0:
        pts.append(p_a + lift * (n_a + ta0))
    pts.extend(via)
    if lift > 0:
        pts.append(p_b + lift * (n_b - tb0))
    pts.append(p_b)
    pts = np.asarray(pts)
    chords = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.concatenate([[True], chords > 1e-9])
    pts, chords = pts[keep], chords[chords > 1e-9]
    if len(pts) < 2:
        # Same start and end, nothing between: a pause in place.
        pts = np.vstack([p_a, p_b + 1e-12])
        chords = np.array([1e-12])
    v_a, v_b = np.asarray(v_a, float), np.asarray(v_b, float)
    sa, sb = float(np.linalg.norm(v_a)), float(np.linalg.norm(v_b))
    # Geometry first: a C2 cubic through the waypoints in a chord-length parameter lam (m),
    # leaving and arriving along the seams' feed directions with |dG/dlam| = 1 there.
    lam = np.concatenate([[0.0], np.cumsum(chords)])
    ta = v_a / sa if sa > 0 else (pts[1] - pts[0]) / chords[0]
    tb = v_b / sb if sb > 0 else (pts[-1] - pts[-2]) / chords[-1]
    geom = CubicSpline(lam, pts, bc_type=((1, ta), (1, tb)))
    table = _ArcTable(geom, lam)
    L = table.length
    # Then timing: arc length s(t) from 0 to L, leaving at the previous seam's speed and
    # arriving at the next one's, zero tangential acceleration at both ends (quintic).
    if duration is None:
        duration = max(T, math.ceil(L / speed / T - 1e-9) * T)
    s_of_t = BPoly.from_derivatives([0.0, duration], [[0.0, sa, 0.0], [L, sb, 0.0]])
    tt = np.linspace(0.0, duration, 2001)
    sdot = s_of_t.derivative()(tt)
    if sdot.min() <= 0:
        lo = L / (2.0 * max(sa, sb, 1e-12))
        raise ValueError(f"a {duration:.3g} s transition over {L:.4g} m cannot leave and arrive "
                         f"at the seams' speeds without stopping; choose a duration under "
                         f"about {lo * 1.6:.3g} s (or none)")
    path = _TimedPath(geom, table, s_of_t, duration)
    max_speed = float(np.abs(sdot).max())
    return TransitionPath(duration=float(duration), position=path, q_a=q_a, q_b=q_b,
                          max_speed=max_speed,
                          w_a=np.zeros(3) if w_a is None else np.asarray(w_a, float),
                          w_b=np.zeros(3) if w_b is None else np.asarray(w_b, float),
                          length=L)


class _ArcTable:
    """Arc length of a curve G(lam) and its inverse, to rounding (Gauss-Legendre + Newton)."""

    _NODES = np.polynomial.legendre.leggauss(10)

    def __init__(self, geom: CubicSpline, lam: np.ndarray, per_piece: int = 64):
        self.geom = geom
        grid = np.concatenate([np.linspace(a, b, per_piece, endpoint=False)
                               for a, b in zip(lam[:-1], lam[1:])] + [lam[-1:]])
        self.grid = grid
        self.s_grid = np.concatenate([[0.0], np.cumsum(self._gl(grid[:-1], grid[1:]))])
        self.length = float(self.s_grid[-1])

    def _gl(self, a, b):
        x, w = self._NODES
        mid, half = 0.5 * (a + b), 0.5 * (b - a)
        nodes = mid[None, :] + half[None, :] * x[:, None]
        sp = np.linalg.norm(self.geom(nodes.ravel(), 1), axis=1).reshape(nodes.shape)
        return half * (w[:, None] * sp).sum(axis=0)

    def s(self, lam):
        """Arc length (m) from the start to each lam (n,)."""
        k = np.clip(np.searchsorted(self.grid, lam, side="right") - 1, 0, len(self.grid) - 2)
        return self.s_grid[k] + self._gl(self.grid[k], lam)

    def lam(self, s):
        """Parameter (n,) at arc lengths s (n,) in m: table seed, then Newton on s(lam) = s."""
        s = np.clip(np.asarray(s, float), 0.0, self.length)
        lam = np.interp(s, self.s_grid, self.grid)
        for _ in range(4):
            lam = lam - (self.s(lam) - s) / np.linalg.norm(self.geom(lam, 1), axis=1)
            lam = np.clip(lam, self.grid[0], self.grid[-1])
        return lam


class _TimedPath:
    """p(t) = G(lam(s(t))) with its time derivative; called like a scipy spline: (t, nu)."""

    def __init__(self, geom, table, s_of_t, duration):
        self.geom, self.table, self.s_of_t, self.duration = geom, table, s_of_t, duration
        self._sdot = s_of_t.derivative()

    def __call__(self, t, nu: int = 0):
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.duration)
        scalar = t.ndim == 0
        t = np.atleast_1d(t)
        lam = self.table.lam(self.s_of_t(t))
        if nu == 0:
            out = self.geom(lam)
        elif nu == 1:
            d = self.geom(lam, 1)
            out = d / np.linalg.norm(d, axis=1, keepdims=True) * self._sdot(t)[:, None]
        else:
            raise ValueError(f"Expected nu 0 or 1, got {nu}")
        return out[0] if scalar else out


def transition_times(duration: float, T: float) -> np.ndarray:
    """Local sample times strictly inside (0, duration): T, 2T, ... (s), shape (k,).

    The end points belong to the seams on either side.
    """
    k = int(math.floor(duration / T + 1e-9))
    t = np.arange(1, k + 1) * T
    return t[t < duration - 1e-9]
