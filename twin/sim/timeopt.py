"""Smooth time-optimal parametrisation of a joint path (numpy and scipy only).

A transition's geometry is fixed (the needle's lifted path in pbase, the positioner's
blend, hence the arm's joint path): only its timing is free. With a path parameter s (here
the reference transition's own time, so ds/dt = 1 means "as planned") the joint velocities
and accelerations are ``q' sdot`` and ``q' sddot + q'' sdot^2``. In ``b(s) = sdot^2``
every joint speed and acceleration limit is linear (``q'^2 b <= v^2``,
``|q' b'/2 + q'' b| <= a``) and the duration ``int ds / sqrt(b)`` is convex, so the
shortest timing is a convex program (the formulation of Verscheure et al. 2009, which
TOPP-RA solves stage by stage).

TOPP-RA (toppra) gives the exact optimum of a discretised problem with b piecewise linear:
the joint accelerations jump between the bounds (bang-bang), also where the transition
leaves a seam. Here b is a cubic B-spline instead, so the path acceleration ``b'/2`` is C1
and the joint accelerations continuous; ``b' = 0`` at both ends continues the seams'
accelerations and ``b = 1`` their speeds. The limits are enforced at dense collocation
points (eight per knot span), then checked on a 4001-point grid; a limit passed between
collocation points is tightened and the program solved again. The program is a linear one:
maximise ``int b ds`` (for the discretised problem the time-optimal profile is the pointwise
largest feasible one), solved by scipy's HiGHS. The price of smoothness is a slightly longer
duration than toppra's bang-bang optimum: ``bench/bench_timeopt.py`` measures both on the
same paths.

:class:`TimeLaw` turns b(s) into s(t) (a C2 piecewise quintic) for the planner.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import BPoly, BSpline
from scipy.optimize import linprog

__all__ = ["TimeLaw", "TimingSolution", "time_optimal_law", "path_limits_ratio"]

_GL = np.polynomial.legendre.leggauss(6)


class TimeLaw:
    """Path parameter s(t) of a retimed path: a C2 piecewise quintic in t.

    Parameters
    ----------
    s : (n,) array_like
        Increasing path parameter values from 0 to S (here: reference time, s).
    b : (n,) array_like
        ``sdot^2`` at ``s`` (> 0).
    db : (n,) array_like
        ``d b / ds`` at ``s`` (so ``sddot = db / 2``).
    t : (n,) array_like, s
        Time at ``s`` (from 0).

    Attributes
    ----------
    duration : float, s
    """

    def __init__(self, s, b, db, t) -> None:
        s, b, db, t = (np.asarray(x, float) for x in (s, b, db, t))
        y = np.stack([s, np.sqrt(b), 0.5 * db], axis=1)
        self._poly = BPoly.from_derivatives(t, y)   # value, slope, curvature at each t
        self._d = [self._poly.derivative(k) for k in (1, 2)]
        self.duration = float(t[-1])
        self.s_end = float(s[-1])

    def __call__(self, t, nu: int = 0) -> np.ndarray:
        """s (nu = 0), sdot (1) or sddot (2) at times ``t`` (n,) s, clipped to the law."""
        t = np.clip(np.asarray(t, float), 0.0, self.duration)
        if nu == 0:
            return np.clip(self._poly(t), 0.0, self.s_end)
        if nu in (1, 2):
            return self._d[nu - 1](t)
        raise ValueError(f"Expected nu 0, 1 or 2, got {nu}")


@dataclass(frozen=True)
class TimingSolution:
    """A solved timing: the law, its duration and what bound it.

    Attributes
    ----------
    law : TimeLaw
    duration : float, s
    ratio : float
        Largest speed or acceleration over its limit on a dense check grid (<= 1 + 1e-6
        when the limits hold).
    binding : str
        ``"speed j"`` or ``"acceleration j"``: the joint column that binds most.
    iterations : int
        Simplex iterations of the last linear program.
    """

    law: TimeLaw
    duration: float
    ratio: float
    binding: str
    iterations: int


def _basis(knots: np.ndarray, t, nu: int = 0) -> np.ndarray:
    """Cubic B-spline basis (n, K) (or its nu-th derivative) at t (n,), clamped to the
    knots' range (also the coordinated-motion model's, :mod:`._coordmodel`)."""
    K = len(knots) - 4
    spl = BSpline(knots, np.eye(K), 3)
    if nu:
        spl = spl.derivative(nu)
    return np.atleast_2d(spl(np.clip(np.asarray(t, float), knots[0], knots[-1])))


def time_optimal_law(path, S: float, vmax, amax, *, sd_start: float = 1.0,
                     sd_end: float = 1.0, n_spans: int | None = None,
                     per_span: int = 8) -> TimingSolution:
    """The shortest smooth timing of a joint path under speed and acceleration limits.

    Parameters
    ----------
    path : callable
        ``path(s, nu)`` -> (n, d) joint positions (nu = 0), first (1) and second (2)
        derivatives with respect to s at parameters s (n,), e.g. a scipy CubicSpline.
    S : float
        End of the path parameter (s runs over [0, S]).
    vmax, amax : (d,) array_like
        Joint speed (rad/s) and acceleration (rad/s^2) limits per path column.
    sd_start, sd_end : float
        ``ds/dt`` at the ends (1: the reference timing's speed, so velocities join).
    n_spans : int, optional
        Knot spans of the cubic B-spline b(s) (default 24).
    per_span : int
        Collocation points per knot span where the limits are enforced.

    Returns
    -------
    TimingSolution

    Raises
    ------
    ValueError
        Bad limits, or no timing satisfies them (the boundary speeds already exceed one).
    """
    vmax = np.asarray(vmax, float)
    amax = np.asarray(amax, float)
    if np.any(vmax <= 0) or np.any(amax <= 0):
        raise ValueError("Expected positive speed and acceleration limits")
    # the limits hold at the collocation points; between them a binding limit may be
    # passed by a little: tighten what the dense check finds over and solve again
    v_eff, a_eff = vmax.copy(), amax.copy()
    for _ in range(8):
        sol = _solve(path, S, v_eff, a_eff, sd_start, sd_end, n_spans, per_span)
        rv, ra = _ratios(path, sol.law, vmax, amax)
        if max(rv.max(), ra.max()) <= 1.0 + 1e-9:
            break
        # twice the overshoot and a hair more: the new profile moves the peak between
        # other collocation points, so tightening by the overshoot alone creeps up on it
        v_eff = v_eff / np.where(rv > 1.0, rv ** 2 * 1.0005, 1.0)
        a_eff = a_eff / np.where(ra > 1.0, ra ** 2 * 1.0005, 1.0)
    ratio, binding = path_limits_ratio(path, sol.law, vmax, amax)
    if ratio > 1.0 + 1e-6:
        raise ValueError(f"no timing keeps the path within its limits ({binding} at "
                         f"{ratio:.4g} of its limit)")
    return TimingSolution(law=sol.law, duration=sol.duration, ratio=ratio, binding=binding,
                          iterations=sol.iterations)


def _solve(path, S, vmax, amax, sd_start, sd_end, n_spans, per_span) -> TimingSolution:
    n_spans = 24 if n_spans is None else int(n_spans)
    knots = np.concatenate([[0.0] * 3, np.linspace(0.0, S, n_spans + 1), [S] * 3])
    K = n_spans + 3
    # collocation: per_span points inside each span plus the knots
    xs = np.unique(np.concatenate([np.linspace(a, b, per_span + 1) for a, b in
                                   zip(knots[3:-4], knots[4:-3])]))
    B0, B1 = _basis(knots, xs), _basis(knots, xs, 1)
    d1, d2 = np.asarray(path(xs, 1), float), np.asarray(path(xs, 2), float)
    # quadrature of the duration: Gauss-Legendre on each span
    xg, wg = _GL
    a_, b_ = knots[3:-4], knots[4:-3]
    xq = (0.5 * (a_ + b_)[:, None] + 0.5 * (b_ - a_)[:, None] * xg[None, :]).ravel()
    wq = (0.5 * (b_ - a_)[:, None] * wg[None, :]).ravel()
    Bq = _basis(knots, xq)
    b_floor = 1e-6 * min(sd_start, sd_end, 1.0) ** 2

    # inequality rows A beta + c >= 0
    rows, rhs = [B0], [np.full(len(xs), -b_floor)]                 # b >= floor
    for j in range(d1.shape[1]):
        g = d1[:, j] ** 2
        m = g > 0.0
        rows.append(-g[m, None] * B0[m])                            # v^2 - q'^2 b >= 0
        rhs.append(np.full(m.sum(), vmax[j] ** 2))
        acc = 0.5 * d1[:, j, None] * B1 + d2[:, j, None] * B0       # q' b'/2 + q'' b
        rows.extend([-acc, acc])
        rhs.extend([np.full(len(xs), amax[j])] * 2)
    A = np.vstack(rows)
    c = np.concatenate(rhs)
    scale = 1.0 / np.maximum(np.abs(c), 1e-6)                       # rows of unit size
    A, c = A * scale[:, None], c * scale
    E = np.vstack([_basis(knots, np.array([0.0, S])), _basis(knots, np.array([0.0, S]), 1)])
    e = np.array([sd_start ** 2, sd_end ** 2, 0.0, 0.0])

    # The largest profile: maximise int b ds (a linear program). For the discretised
    # problem the time-optimal profile is the pointwise largest feasible one; here a
    # duration-minimising SLSQP started from it gained nothing measurable and took 5-10x
    # as long (docs/positioner.md).
    lp = linprog(-(wq @ Bq), A_ub=-A, b_ub=c, A_eq=E, b_eq=e, bounds=[(None, None)] * K,
                 method="highs")
    if lp.status != 0:
        raise ValueError(f"no timing keeps the path within its limits ({lp.message})")
    law = _law_from_b(knots, lp.x, S)
    return TimingSolution(law=law, duration=law.duration, ratio=np.nan, binding="",
                          iterations=int(lp.nit))


def _law_from_b(knots: np.ndarray, beta: np.ndarray, S: float, n: int = 160) -> TimeLaw:
    spl = BSpline(knots, beta, 3)
    s = np.linspace(0.0, S, n + 1)
    b = np.maximum(spl(s), 1e-300)
    # time at each s: Gauss-Legendre of 1/sqrt(b) per interval
    xg, wg = _GL
    mid, half = 0.5 * (s[1:] + s[:-1]), 0.5 * (s[1:] - s[:-1])
    nodes = mid[:, None] + half[:, None] * xg[None, :]
    dt = half * (wg[None, :] / np.sqrt(np.maximum(spl(nodes), 1e-300))).sum(axis=1)
    t = np.concatenate([[0.0], np.cumsum(dt)])
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0.0):
        # b at its floor somewhere: the path all but stops there (no usable timing)
        raise ValueError("no timing keeps the path within its limits (the profile stops "
                         "on the way)")
    return TimeLaw(s, b, spl.derivative()(s), t)


def path_limits_ratio(path, law, vmax, amax, n: int = 4001) -> tuple[float, str]:
    """Largest joint speed or acceleration of a timed path over its limit.

    Parameters
    ----------
    path : callable
        ``path(s, nu)`` as in :func:`time_optimal_law`.
    law : callable
        ``law(t, nu)`` -> s, sdot, sddot at times t, with ``law.duration`` (s): a
        :class:`TimeLaw` or an adapter of another tool's timing.
    vmax, amax : (d,) array_like
    n : int
        Check times, evenly spread over the duration.

    Returns
    -------
    ratio : float
    binding : str
        ``"speed j"`` or ``"acceleration j"`` (column index j).
    """
    rv, ra = _ratios(path, law, vmax, amax, n)
    if rv.max() >= ra.max():
        return float(rv.max()), f"speed {int(rv.argmax())}"
    return float(ra.max()), f"acceleration {int(ra.argmax())}"


def _ratios(path, law, vmax, amax, n: int = 4001) -> tuple[np.ndarray, np.ndarray]:
    """Per column: max |speed| / vmax and max |acceleration| / amax over n check times."""
    t = np.linspace(0.0, law.duration, n)
    s, sd, sdd = law(t), law(t, 1), law(t, 2)
    d1, d2 = np.asarray(path(s, 1)), np.asarray(path(s, 2))
    qd = d1 * sd[:, None]
    qdd = d1 * sdd[:, None] + d2 * (sd ** 2)[:, None]
    return (np.abs(qd).max(axis=0) / np.asarray(vmax, float),
            np.abs(qdd).max(axis=0) / np.asarray(amax, float))
