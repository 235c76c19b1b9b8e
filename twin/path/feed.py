"""Constant-feed sampling of one curve: parameters u_i at the sampling instants t_i = i*T.

The needle must cover arc length V*T per sampling period T (paper, section 2.2). Three
methods:

``exact`` (default)
    Drift-free arc-length sampling. Targets s_i = i*V*T for every i with s_i < L; the
    inverse map s -> u is seeded by a quintic Hermite table through the Gauss-Legendre
    arc-length table with du/ds = 1/|C'| and d2u/ds2 = -(C'.C'')/|C'|^4, then refined by
    safeguarded Newton steps on the global target s(u_i) = s_i. Because every sample solves
    for its own absolute arc length, nothing accumulates from step to step.
``taylor1``
    The paper's eq. 9: u_{i+1} = u_i + V*T/|C'(u_i)|.
``taylor2``
    Second order: u_{i+1} = u_i + T u' + (T^2/2) u'' with u' = V/|C'| and
    u'' = -V^2 (C'.C'')/|C'|^4. docs/paper.md: the paper's eq. 7 drops the minus sign and has
    |C'| to the first power instead of the fourth, and its eq. 8 subtracts the second-order
    term; both are corrected here.

In all three the last sample is u = 1 exactly (eqs. 10-11). ``exact`` gives that step the
time (L - s_last)/V from the exact arc length; the Taylor methods follow the paper and use
the chord |S(1) - S(u_end-1)|/V. A last step shorter than 1e-9 s is merged into the one
before it so that t stays strictly increasing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import BPoly

from sewtwin.errors import PlanningError
from sewtwin.path.nurbs import NurbsCurve

__all__ = ["FeedSamples", "sample_feed", "feed_errors", "parameters_at_arc_length", "FEED_METHODS",
           "MIN_LAST_STEP_S"]

FEED_METHODS = ("exact", "taylor1", "taylor2")

#: A final step shorter than this (seconds) is merged into the previous one.
MIN_LAST_STEP_S = 1e-9

# Newton stops at this many ulps of the total length (the arc-length floor) and fails
# loudly above 1e-12 L, which would already spoil the 1e-10 step-error figure.
_NEWTON_ULPS = 64.0
_NEWTON_ACCEPT = 1e-12
_NEWTON_MAX_ITER = 60
_SPEED_GRID_PER_SPAN = 16
_FLOOR_GRID_PER_SPAN = 256


@dataclass(frozen=True)
class FeedSamples:
    """Samples of one curve at the feed's sampling instants.

    Attributes
    ----------
    u : (n,) ndarray
        Curve parameters, strictly increasing from 0 to exactly 1.
    t : (n,) ndarray, seconds
        Local time from 0; t_i = i*T except the last sample.
    s : (n,) ndarray, metres
        Exact (Gauss-Legendre) arc length from u = 0 to each u_i.
    length : float, metres
        Total arc length L of the curve.
    method : str
        The sampling method.
    V : float, m/s
        Feed the samples were planned for.
    T : float, seconds
        Sampling period.
    """

    u: NDArray[np.float64]
    t: NDArray[np.float64]
    s: NDArray[np.float64]
    length: float
    method: str
    V: float
    T: float


def _check_positive(value: float, name: str, unit: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a positive number in {unit}, got {value!r}") from exc
    if not (np.isfinite(v) and v > 0.0):
        raise ValueError(f"{name}: expected a positive finite number in {unit}, got {value!r}")
    return v


def _speed_grid(curve: NurbsCurve, per_span: int = _SPEED_GRID_PER_SPAN) -> NDArray[np.float64]:
    b = curve.breakpoints
    frac = np.linspace(0.0, 1.0, per_span, endpoint=False)
    return np.concatenate([(b[:-1, None] + np.diff(b)[:, None] * frac).ravel(), [1.0]])


def _check_regular(curve: NurbsCurve) -> None:
    grid = _speed_grid(curve)
    sp = curve._speed_fast(grid)
    L = curve.length
    if not np.all(sp > 1e-12 * L):
        bad = float(grid[np.argmin(sp)])
        raise ValueError(f"curve: the speed |C'(u)| vanishes near u = {bad:.6g}; constant-feed "
                         f"sampling needs a regular curve (no repeated control points)")


def _inverse_seed(curve: NurbsCurve) -> BPoly:
    """Quintic Hermite u(s) through the arc-length table, matching u, du/ds, d2u/ds2."""
    ub, sb = curve.arc_length_table()
    _, d1, d2 = curve._derivs(ub, 2)
    sp = np.linalg.norm(d1, axis=1)
    du = 1.0 / sp
    ddu = -np.einsum("ij,ij->i", d1, d2) / sp ** 4
    # Bernstein coefficients of the quintic Hermite interpolant on each interval of width
    # h (from B'(0) = 5 (c1 - c0)/h and B''(0) = 20 (c2 - 2 c1 + c0)/h^2, and mirrored at
    # the right end). BPoly.from_derivatives builds the same polynomial interval by
    # interval in Python, which dominated the sampling time on long seams. At an interior
    # knot of reduced continuity the right-hand derivatives are used; Newton removes the
    # seed's error either way.
    h = np.diff(sb)
    y0, y1 = ub[:-1], ub[1:]
    c = np.empty((6, h.size))
    c[0] = y0
    c[1] = y0 + h * du[:-1] / 5.0
    c[2] = y0 + 2.0 * h * du[:-1] / 5.0 + h ** 2 * ddu[:-1] / 20.0
    c[3] = y1 - 2.0 * h * du[1:] / 5.0 + h ** 2 * ddu[1:] / 20.0
    c[4] = y1 - h * du[1:] / 5.0
    c[5] = y1
    return BPoly(c, sb, extrapolate=True)


def _solve_u(curve: NurbsCurve, targets: NDArray[np.float64]) -> tuple[NDArray[np.float64],
                                                                       NDArray[np.float64]]:
    """u with s(u) = targets, by safeguarded Newton on the global arc length."""
    ub, sb = curve.arc_length_table()
    L = curve.length
    j = np.clip(np.searchsorted(sb, targets, side="right") - 1, 0, sb.size - 2)
    lo = ub[j].copy()
    hi = ub[j + 1].copy()
    u = np.clip(_inverse_seed(curve)(targets), lo, hi)
    tol = _NEWTON_ULPS * np.finfo(float).eps * L
    for _ in range(_NEWTON_MAX_ITER):
        s = curve._cumulative(u)
        r = s - targets
        if np.all(np.abs(r) <= tol):
            # One more Newton step takes each sample from the tolerance to the rounding
            # floor (quadratic convergence); keep it only where it did not get worse.
            u2 = np.clip(u - r / curve._speed_fast(u), lo, hi)
            s2 = curve._cumulative(u2)
            better = np.abs(s2 - targets) < np.abs(r)
            return np.where(better, u2, u), np.where(better, s2, s)
        below = r < 0.0
        lo = np.where(below, np.maximum(lo, u), lo)
        hi = np.where(below, hi, np.minimum(hi, u))
        u_new = u - r / curve._speed_fast(u)
        outside = ~((u_new > lo) & (u_new < hi))
        u_new = np.where(outside, 0.5 * (lo + hi), u_new)
        # Converged samples stay put so the bracket logic cannot nudge them off the floor.
        u = np.where(np.abs(r) <= tol, u, u_new)
    s = curve._cumulative(u)
    worst = float(np.max(np.abs(s - targets)))
    if worst > _NEWTON_ACCEPT * L:
        raise PlanningError(f"exact feed sampling did not converge: arc-length error "
                            f"{worst:.3g} m on a {L:.6g} m curve after {_NEWTON_MAX_ITER} steps")
    return u, s


def parameters_at_arc_length(curve: NurbsCurve, s) -> NDArray[np.float64]:
    """Curve parameters u (n,) at arc lengths ``s`` (n,) in metres from u = 0.

    The inverse of :meth:`NurbsCurve.cumulative_arc_length` to the rounding floor (the
    ``exact`` feed method's solver). ``s`` is clipped to [0, L].
    """
    targets = np.clip(np.atleast_1d(np.asarray(s, dtype=float)), 0.0, curve.length)
    return _solve_u(curve, targets)[0]


def _sample_exact(curve: NurbsCurve, V: float, T: float) -> tuple[NDArray[np.float64], ...]:
    L = curve.length
    step = V * T
    i = np.arange(int(np.floor(L / step)) + 2)
    i = i[i * step < L]
    targets = i * step
    u, s = _solve_u(curve, targets)
    u[0] = 0.0
    s[0] = 0.0
    t = i * T
    if i.size > 1 and (L - s[-1]) / V < MIN_LAST_STEP_S:
        u, s, t = u[:-1], s[:-1], t[:-1]
    t_end = t[-1] + (L - s[-1]) / V
    return (np.append(u, 1.0), np.append(t, t_end), np.append(s, L))


def _sample_taylor(curve: NurbsCurve, V: float, T: float,
                   second_order: bool) -> tuple[NDArray[np.float64], ...]:
    L = curve.length
    # The Taylor step can be far from V*T, so the bound is generous; it only stops a runaway.
    max_steps = int(20 * L / (V * T)) + 100
    us = [0.0]
    u = 0.0
    for _ in range(max_steps):
        _, d1, d2 = curve._derivs(np.array([u]), 2)
        d1, d2 = d1[0], d2[0]
        sp = float(np.sqrt(d1 @ d1))
        du = V * T / sp
        if second_order:
            du += 0.5 * T * T * (-V * V * float(d1 @ d2) / sp ** 4)
            if du <= 0.0:
                raise PlanningError(f"taylor2 feed sampling: non-positive parameter step at "
                                    f"u = {u:.6g}; T = {T} s is too long for this curve")
        u = u + du
        if u >= 1.0:
            break
        us.append(u)
    else:
        raise PlanningError(f"taylor feed sampling did not reach u = 1 in {max_steps} steps")
    uu = np.array(us)
    t = np.arange(uu.size) * T
    C = curve._derivs(np.array([uu[-1], 1.0]), 0)[0]
    dt_end = float(np.linalg.norm(C[1] - C[0])) / V      # eq. 10: chord over V
    if uu.size > 1 and dt_end < MIN_LAST_STEP_S:
        uu, t = uu[:-1], t[:-1]
        C = curve._derivs(np.array([uu[-1], 1.0]), 0)[0]
        dt_end = float(np.linalg.norm(C[1] - C[0])) / V
    uu = np.append(uu, 1.0)
    s = curve._cumulative(uu)
    s[0] = 0.0
    s[-1] = L
    return uu, np.append(t, t[-1] + dt_end), s


def sample_feed(curve: NurbsCurve, V: float, T: float, method: str = "exact") -> FeedSamples:
    """Sample a curve at constant feed.

    Parameters
    ----------
    curve : NurbsCurve
        The seam curve (pbase frame); it must be regular (|C'| > 0 everywhere).
    V : float, m/s
        Feed: needle speed relative to the curve's frame (eq. 2: V = d*n/60).
    T : float, seconds
        Sampling period.
    method : {"exact", "taylor1", "taylor2"}
        See the module docstring.

    Returns
    -------
    FeedSamples
        n >= 2 samples, u from 0 to exactly 1, t strictly increasing from 0.

    Raises
    ------
    ValueError
        Non-positive or non-finite V or T, an unknown method, or a curve with zero speed.
    sewtwin.errors.PlanningError
        If the sampling fails to converge (taylor2: a non-positive step).
    """
    V = _check_positive(V, "V", "m/s")
    T = _check_positive(T, "T", "s")
    if method not in FEED_METHODS:
        raise ValueError(f"method: expected one of {', '.join(FEED_METHODS)}, got {method!r}")
    if not isinstance(curve, NurbsCurve):
        raise ValueError(f"curve: expected a NurbsCurve, got {type(curve).__name__}")
    _check_regular(curve)
    if method == "exact":
        u, t, s = _sample_exact(curve, V, T)
    else:
        u, t, s = _sample_taylor(curve, V, T, second_order=(method == "taylor2"))
    for arr in (u, t, s):
        arr.setflags(write=False)
    return FeedSamples(u=u, t=t, s=s, length=curve.length, method=method, V=V, T=T)


def feed_errors(curve: NurbsCurve, samples: FeedSamples, V: float, T: float) -> dict[str, float]:
    """Feed-accuracy figures of a sampling.

    Steps are the intervals between consecutive samples; the last, clamped step (to u = 1)
    is excluded from the step figures, and the last sample from the drift.

    Parameters
    ----------
    curve : NurbsCurve
        The sampled curve.
    samples : FeedSamples
        Output of :func:`sample_feed` on ``curve``.
    V : float, m/s
        Feed.
    T : float, seconds
        Sampling period.

    Returns
    -------
    dict
        ``max_rel_step_error``: max |dS_i - V*T|/(V*T), dS_i the Gauss-Legendre arc length
        between consecutive samples; ``max_drift_m``: max |s(u_i) - V*t_i| (= i*V*T), metres;
        ``max_rel_chord_error``: max | |C(u_{i+1}) - C(u_i)| - V*T |/(V*T);
        ``chord_error_floor``: max over the curve of kappa^2 (V*T)^2/24, the relative amount
        by which a chord is shorter than an arc of length V*T; ``n_samples``;
        ``duration_s``: the last t; ``length_m``: the curve length.
    """
    V = _check_positive(V, "V", "m/s")
    T = _check_positive(T, "T", "s")
    u = np.asarray(samples.u, dtype=float)
    t = np.asarray(samples.t, dtype=float)
    step = V * T
    s = curve.cumulative_arc_length(u)
    dS = np.diff(s)[:-1]
    C = curve.evaluate(u)
    chord = np.linalg.norm(np.diff(C, axis=0), axis=1)[:-1]
    grid = np.unique(np.concatenate([_speed_grid(curve, _FLOOR_GRID_PER_SPAN), u]))
    kappa = curve.curvature(grid)
    out = {
        "max_rel_step_error": float(np.max(np.abs(dS - step)) / step) if dS.size else 0.0,
        "max_drift_m": float(np.max(np.abs(s[:-1] - V * t[:-1]))),
        "max_rel_chord_error": float(np.max(np.abs(chord - step)) / step) if chord.size else 0.0,
        "chord_error_floor": float(np.max(kappa) ** 2 * step ** 2 / 24.0),
        "n_samples": int(u.size),
        "duration_s": float(t[-1]),
        "length_m": float(curve.length),
    }
    return out
