"""Fit a NURBS curve to calibrated seam points.

Three modes (docs/paper.md, "points as control points"):

``control``
    The paper's reading (section 2.1): the calibrated points are the control points, weights
    1, clamped uniform knots. The curve does not pass through the points; the residual
    reports how far off it is (distance from each point to the closest curve point).
``interpolate``
    Global interpolation through every point (Piegl & Tiller, The NURBS Book, 9.2.1):
    chord-length or centripetal parameters, knots by averaging (eq. 9.8).
``approximate``
    Least squares with the end points interpolated (The NURBS Book, 9.4.1, knots by
    eq. 9.68-9.69) using the fewest control points whose maximum residual at the fit
    parameters meets ``tolerance``; it falls back to interpolation when nothing fewer does.

All fits are non-rational (weights 1), the usual choice for fitting: rational weights add
no accuracy for free-form seams and make the least-squares problem non-linear.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import BSpline, make_interp_spline
from scipy.linalg import LinAlgError, cho_factor, cho_solve

from sewtwin.path.nurbs import NurbsCurve

__all__ = ["FitResult", "fit_curve", "FIT_MODES", "PARAMETRIZATIONS", "MIN_CHORD_M"]

FIT_MODES = ("interpolate", "control", "approximate")
PARAMETRIZATIONS = ("chord", "centripetal")

#: Consecutive points closer than this (metres) are treated as duplicates.
MIN_CHORD_M = 1e-9


@dataclass(frozen=True)
class FitResult:
    """A fitted curve and its residual at the calibrated points.

    Attributes
    ----------
    curve : NurbsCurve
        The fitted curve, in the frame of the points (pbase for seams).
    u_points : (k,) ndarray
        Parameter assigned to each calibrated point: the fit parameters for
        ``interpolate``/``approximate``; the closest curve point for ``control``.
    residual : (k,) ndarray, metres
        |C(u_points[i]) - points[i]|.
    max_residual, rms_residual : float, metres
        Maximum and root-mean-square of ``residual``.
    mode : str
        The fit mode used.
    """

    curve: NurbsCurve
    u_points: NDArray[np.float64]
    residual: NDArray[np.float64]
    max_residual: float
    rms_residual: float
    mode: str


def _check_points(points: ArrayLike, degree: int) -> NDArray[np.float64]:
    try:
        Q = np.array(points, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError("points: expected a (k, 3) array of numbers in metres") from exc
    if Q.ndim != 2 or Q.shape[1] != 3:
        raise ValueError(f"points: expected shape (k, 3), got {Q.shape}")
    finite = np.all(np.isfinite(Q), axis=1)
    if not np.all(finite):
        bad = int(np.flatnonzero(~finite)[0])
        raise ValueError(f"points[{bad}]: expected finite coordinates, got {Q[bad].tolist()}")
    if Q.shape[0] < degree + 1:
        raise ValueError(f"points: a degree-{degree} curve needs at least {degree + 1} points, "
                         f"got {Q.shape[0]}")
    chord = np.linalg.norm(np.diff(Q, axis=0), axis=1)
    if np.any(chord < MIN_CHORD_M):
        bad = int(np.flatnonzero(chord < MIN_CHORD_M)[0])
        raise ValueError(f"points[{bad + 1}]: duplicates points[{bad}] (chord "
                         f"{chord[bad]:.3g} m < {MIN_CHORD_M:g} m); consecutive points must differ")
    return Q


def _parameters(Q: NDArray[np.float64], parametrization: str) -> NDArray[np.float64]:
    # The NURBS Book eq. 9.5 (chord) and 9.6 (centripetal, exponent 1/2).
    d = np.linalg.norm(np.diff(Q, axis=0), axis=1)
    if parametrization == "centripetal":
        d = np.sqrt(d)
    ub = np.concatenate([[0.0], np.cumsum(d)])
    ub /= ub[-1]
    ub[-1] = 1.0
    return ub


def _clamped(interior: NDArray[np.float64], p: int) -> NDArray[np.float64]:
    return np.concatenate([np.zeros(p + 1), interior, np.ones(p + 1)])


def _averaged_knots(ub: NDArray[np.float64], p: int) -> NDArray[np.float64]:
    # The NURBS Book eq. 9.8: u_{j+p} = (1/p) sum_{i=j}^{j+p-1} ub_i, j = 1..n-p.
    n = ub.size - 1
    csum = np.concatenate([[0.0], np.cumsum(ub)])
    j = np.arange(1, n - p + 1)
    return _clamped((csum[j + p] - csum[j]) / p, p)


def _approx_knots(ub: NDArray[np.float64], p: int, n_ctrl: int) -> NDArray[np.float64]:
    # The NURBS Book eq. 9.68-9.69: every knot span holds at least one parameter, which
    # keeps the normal equations non-singular.
    m = ub.size - 1
    n = n_ctrl - 1
    d = (m + 1) / (n - p + 1)
    j = np.arange(1, n - p + 1)
    i = np.floor(j * d).astype(int)
    alpha = j * d - i
    return _clamped((1.0 - alpha) * ub[i - 1] + alpha * ub[i], p)


def _bspline_curve(t: NDArray[np.float64], ctrl: NDArray[np.float64], p: int) -> NurbsCurve:
    return NurbsCurve(ctrl, np.ones(ctrl.shape[0]), t, p)


def _interpolate(Q: NDArray[np.float64], p: int, ub: NDArray[np.float64]) -> NurbsCurve:
    t = _averaged_knots(ub, p)
    spl = make_interp_spline(ub, Q, k=p, t=t)
    return _bspline_curve(t, np.asarray(spl.c), p)


def _lsq(Q: NDArray[np.float64], p: int, ub: NDArray[np.float64],
         n_ctrl: int) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    """Least-squares control points with the ends fixed; also the knots and max residual."""
    t = _approx_knots(ub, p, n_ctrl)
    N = BSpline.design_matrix(ub, t, p).toarray()
    ctrl = np.empty((n_ctrl, 3))
    ctrl[0] = Q[0]
    ctrl[-1] = Q[-1]
    # Rows 0 and m are the clamped end conditions, met exactly by ctrl[0] and ctrl[-1].
    rhs = Q[1:-1] - np.outer(N[1:-1, 0], Q[0]) - np.outer(N[1:-1, -1], Q[-1])
    if n_ctrl > 2:
        A = N[1:-1, 1:-1]
        # Normal equations (The NURBS Book eq. 9.66): the knots of eq. 9.69 put a parameter
        # in every span, so A is well conditioned and Cholesky is safe and several times
        # faster than an SVD; lstsq remains the fallback.
        try:
            ctrl[1:-1] = cho_solve(cho_factor(A.T @ A), A.T @ rhs)
        except LinAlgError:
            ctrl[1:-1] = np.linalg.lstsq(A, rhs, rcond=None)[0]
    # The residual at the fit parameters straight from the design matrix: no curve needed
    # for the counts that are rejected.
    worst = float(np.max(np.linalg.norm(N @ ctrl - Q, axis=1)))
    return t, ctrl, worst


def _result(curve: NurbsCurve, Q: NDArray[np.float64], u: NDArray[np.float64],
            mode: str) -> FitResult:
    r = np.linalg.norm(curve.evaluate(u) - Q, axis=1)
    for arr in (u, r):
        arr.setflags(write=False)
    return FitResult(curve=curve, u_points=u, residual=r, max_residual=float(r.max()),
                     rms_residual=float(np.sqrt(np.mean(r ** 2))), mode=mode)


def fit_curve(points: ArrayLike, degree: int = 5, mode: str = "interpolate",
              parametrization: str = "chord", tolerance: float = 1e-4) -> FitResult:
    """Fit a clamped NURBS curve to ordered seam points.

    Parameters
    ----------
    points : (k, 3) array_like, metres
        Calibrated seam points in order (pbase frame for seams); k >= degree + 1, no two
        consecutive points closer than :data:`MIN_CHORD_M`.
    degree : int
        Curve degree p (the paper uses 5).
    mode : {"interpolate", "control", "approximate"}
        See the module docstring.
    parametrization : {"chord", "centripetal"}
        Parameters of the points for ``interpolate`` and ``approximate`` (ignored by
        ``control``).
    tolerance : float, metres
        Maximum residual that ``approximate`` must meet.

    Returns
    -------
    FitResult

    Raises
    ------
    ValueError
        Unknown mode or parametrization, bad degree or tolerance, too few points for the
        degree, non-finite points, duplicate consecutive points. The message starts with
        ``points[i]`` when one point is at fault.
    """
    if mode not in FIT_MODES:
        raise ValueError(f"mode: expected one of {', '.join(FIT_MODES)}, got {mode!r}")
    if parametrization not in PARAMETRIZATIONS:
        raise ValueError(f"parametrization: expected one of {', '.join(PARAMETRIZATIONS)}, "
                         f"got {parametrization!r}")
    if isinstance(degree, (bool, np.bool_)) or not isinstance(degree, (int, np.integer)) \
            or degree < 1:
        raise ValueError(f"degree: expected an integer >= 1, got {degree!r}")
    p = int(degree)
    if mode == "approximate" and not (np.isfinite(tolerance) and tolerance > 0.0):
        raise ValueError(f"tolerance: expected a positive finite distance in metres, "
                         f"got {tolerance!r}")
    Q = _check_points(points, p)
    k = Q.shape[0]

    if mode == "control":
        # Clamped uniform knots, as the paper's "calibrated points as control points".
        t = _clamped(np.arange(1, k - p) / (k - p), p)
        curve = _bspline_curve(t, Q, p)
        return _result(curve, Q, curve.closest_parameters(Q), mode)

    ub = _parameters(Q, parametrization)
    if mode == "interpolate":
        return _result(_interpolate(Q, p, ub), Q, ub, mode)

    # The fewest control points: increase the count until the tolerance is met. The
    # residual is not monotone in the count, so this is a scan, not a bisection.
    for n_ctrl in range(p + 1, k):
        t, ctrl, worst = _lsq(Q, p, ub, n_ctrl)
        if worst <= tolerance:
            res = _result(_bspline_curve(t, ctrl, p), Q, ub, mode)
            if res.max_residual <= tolerance:
                return res
    return _result(_interpolate(Q, p, ub), Q, ub, mode)
