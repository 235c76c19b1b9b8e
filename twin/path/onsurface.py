"""Seams that lie on the template surface, and the surface normal along them.

A NURBS curve fitted through a few points on a curved surface does not lie on the surface
between the points (a degree-5 curve through 8 points on a 75 mm cylinder leaves it by up
to millimetres). :func:`fit_on_surface` makes it lie there: sample the curve every
``spacing`` metres of arc length, project the samples onto the surface, fit again through
the projections, and check the new curve half-way (and more) between its points; where it
is farther than ``tolerance`` from the surface, the spacing is halved and the loop runs
again. Each pass starts from the previous curve, so the seam keeps its course along the
surface; the projection only removes the part of it that left the surface.

The surface is given as a function (``project(points) -> (closest, distance, normal)``),
so this module needs nothing but numpy and scipy; :mod:`sewtwin.surface` supplies it for
meshes (trimesh) and for the analytic hat template.

:class:`NormalAlongSeam` is the surface's outward normal as a C2 function of arc length: a
cubic spline through the normals at the seam's points, normalised. Barycentric vertex
normals are only C0 across mesh edges, so their rate of turn steps at every edge the seam
crosses; the spline through them turns smoothly, which the needle's angular velocity (and so
the arm's wrist speeds) inherits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from sewtwin.path.feed import parameters_at_arc_length
from sewtwin.path.fit import FitResult, fit_curve

__all__ = ["SurfaceSeam", "NormalAlongSeam", "fit_on_surface", "SURFACE_TOLERANCE_M",
           "SEAM_NODE_SPACING_M", "MAX_SEAM_NODES"]

#: Largest distance of the fitted seam from the template surface (m), checked between nodes.
SURFACE_TOLERANCE_M = 2e-5
#: First spacing of the projected seam nodes (m of arc length); halved until within tolerance.
SEAM_NODE_SPACING_M = 0.005
#: More nodes than this and the seam is reported as unable to follow the surface.
MAX_SEAM_NODES = 4000
_CHECKS_PER_SPAN = 4


@dataclass(frozen=True)
class SurfaceSeam:
    """A seam fitted onto a surface.

    Attributes
    ----------
    fit : FitResult
        The final fit (mode ``interpolate`` through the projected nodes).
    nodes : (k, 3) ndarray, m
        The projected nodes the curve passes through (pbase).
    normals : (k, 3) ndarray
        Outward surface normals at the nodes.
    s_nodes : (k,) ndarray, m
        Arc length of each node along the final curve.
    max_deviation : float, m
        Largest distance from the surface at the check points between the nodes.
    passes : int
        Fit-project passes run.
    """

    fit: FitResult
    nodes: np.ndarray
    normals: np.ndarray
    s_nodes: np.ndarray
    max_deviation: float
    passes: int


class NormalAlongSeam:
    """The surface's outward unit normal as a C2 function of arc length s (m).

    Parameters
    ----------
    s_nodes : (k,) array_like, m, strictly increasing
    normals : (k, 3) array_like
        Unit normals at ``s_nodes``.
    """

    def __init__(self, s_nodes, normals) -> None:
        s = np.asarray(s_nodes, float)
        n = np.asarray(normals, float)
        if s.ndim != 1 or n.shape != (len(s), 3) or len(s) < 2:
            raise ValueError(f"Expected s_nodes (k,) and normals (k, 3) with k >= 2, got "
                             f"{s.shape} and {n.shape}")
        self.s_range = (float(s[0]), float(s[-1]))
        self._spline = CubicSpline(s, n, bc_type="not-a-knot" if len(s) > 3 else "natural")

    def __call__(self, s) -> np.ndarray:
        """Unit normals (n, 3) at arc lengths ``s`` (n,), m (clamped to the seam)."""
        s = np.clip(np.atleast_1d(np.asarray(s, float)), *self.s_range)
        v = self._spline(s)
        return v / np.linalg.norm(v, axis=1, keepdims=True)


def _uniform_nodes(curve, spacing: float, minimum: int) -> tuple[np.ndarray, np.ndarray]:
    L = curve.length
    k = max(minimum, int(math.ceil(L / spacing)) + 1)
    s = np.linspace(0.0, L, k)
    u = parameters_at_arc_length(curve, s)
    u[0], u[-1] = 0.0, 1.0
    return u, s


def _check_parameters(u_points: np.ndarray, per_span: int) -> np.ndarray:
    frac = (np.arange(1, per_span + 1) / (per_span + 1))[None, :]
    return (u_points[:-1, None] + np.diff(u_points)[:, None] * frac).ravel()


def fit_on_surface(curve, project, *, degree: int, parametrization: str,
                   tolerance: float = SURFACE_TOLERANCE_M,
                   spacing: float = SEAM_NODE_SPACING_M,
                   max_nodes: int = MAX_SEAM_NODES) -> SurfaceSeam:
    """Refit a seam curve until it lies on a surface within ``tolerance``.

    Parameters
    ----------
    curve : NurbsCurve
        The first fit (through the points projected onto the surface), pbase, m.
    project : callable
        ``project(points (n, 3)) -> (closest (n, 3), distance (n,), normal (n, 3))``, m.
    degree : int
        NURBS degree of the refits.
    parametrization : {"chord", "centripetal"}
    tolerance : float, m
        Largest distance of the final curve from the surface, checked at
        ``_CHECKS_PER_SPAN`` points between consecutive nodes.
    spacing : float, m
        First node spacing (arc length); halved on every pass that misses the tolerance.
    max_nodes : int

    Returns
    -------
    SurfaceSeam

    Raises
    ------
    ValueError
        The seam needs more than ``max_nodes`` nodes to follow the surface (message names
        the distance reached), or a refit fails.
    """
    if not (tolerance > 0 and spacing > 0):
        raise ValueError(f"Expected tolerance and spacing > 0, got {tolerance!r}, {spacing!r}")
    h = float(min(spacing, curve.length / (degree + 1)))
    passes = 0
    while True:
        passes += 1
        u, _ = _uniform_nodes(curve, h, degree + 1)
        nodes, _, _ = project(curve.evaluate(u))
        fit = fit_curve(nodes, degree=degree, mode="interpolate",
                        parametrization=parametrization)
        new = fit.curve
        u_chk = _check_parameters(fit.u_points, _CHECKS_PER_SPAN)
        _, dist, _ = project(new.evaluate(u_chk))
        dev = float(dist.max()) if dist.size else 0.0
        if dev <= tolerance:
            _, _, normals = project(nodes)
            return SurfaceSeam(fit=fit, nodes=nodes, normals=normals,
                               s_nodes=new.cumulative_arc_length(fit.u_points),
                               max_deviation=dev, passes=passes)
        if 2 * len(nodes) > max_nodes:
            raise ValueError(f"the seam cannot follow the surface within {tolerance:g} m: "
                             f"{dev:.3g} m off with {len(nodes)} nodes {h:.3g} m apart "
                             f"(a very coarse or folded mesh?)")
        curve, h = new, h / 2.0
