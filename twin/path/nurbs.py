"""Rational B-spline (NURBS) curves with exact derivatives and Gauss-Legendre arc length.

The curve of the paper's eq. 1, C(u) = sum N_ip(u) w_i P_i / sum N_ip(u) w_i, is held as one
:class:`scipy.interpolate.BSpline` in homogeneous coordinates: coefficients ``[w*P, w]`` of
shape (k, 4), so A(u) = sum N w P and w(u) = sum N w come out of a single call. Values and
derivatives follow from the quotient rule (NURBS Book eq. 4.8 specialised to orders 1 and 2):

    C   = A / w
    C'  = (A'  - w' C) / w
    C'' = (A'' - 2 w' C' - w'' C) / w

There are no hand-written basis loops: scipy's compiled de Boor evaluation does the work.

Arc length uses Gauss-Legendre quadrature on each knot span (the speed |C'| is smooth inside
a span but only C^(p-m) across a knot of multiplicity m, so quadrature must not straddle one).
Spans are halved until a 16-node rule and the rule on the two halves agree to about 1e-14,
which puts the total length at the floating-point floor.
"""

from __future__ import annotations

import numpy as np
from numpy.polynomial.legendre import leggauss
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import BSpline
from scipy.spatial import cKDTree

__all__ = ["NurbsCurve", "GL_NODES"]

#: Gauss-Legendre nodes per quadrature piece (a piece never straddles a knot).
GL_NODES = 16

_GL_X, _GL_W = leggauss(GL_NODES)
# Nodes and weights mapped from [-1, 1] to [0, 1] once, so a piece [a, b] is a + (b - a) x.
_GL_X01 = 0.5 * (_GL_X + 1.0)
_GL_W01 = 0.5 * _GL_W

# Relative agreement between a piece and its two halves at which a piece is accepted. The
# 16-node rule converges like h^32 on a smooth integrand, so one halving usually suffices.
_PIECE_RTOL = 1e-14
_MAX_HALVINGS = 12

# Parameters this far outside [0, 1] are treated as round-off and clipped; further is an error.
_DOMAIN_SLACK = 1e-12


def _as_float_array(value: ArrayLike, name: str) -> NDArray[np.float64]:
    try:
        # A private copy: the curve freezes its arrays and must not freeze the caller's.
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected an array of numbers, got {type(value).__name__}") from exc
    return arr


class NurbsCurve:
    """A clamped NURBS curve on the parameter domain u in [0, 1].

    Parameters
    ----------
    control_points : (k, 3) array_like, metres
        Control points P_i (in whatever frame the caller uses; the planner uses pbase).
    weights : (k,) array_like
        Positive finite weights w_i.
    knots : (k + p + 1,) array_like
        Non-decreasing, clamped knot vector (first and last p + 1 knots equal). It is
        normalised affinely to [0, 1]; interior multiplicity at most p (a continuous curve).
    degree : int
        Degree p >= 1.

    Raises
    ------
    ValueError
        If any argument has the wrong shape, is not finite, or violates the rules above.

    Notes
    -----
    The object is immutable in practice: its arrays are read-only and the arc-length table
    is computed once on first use and cached.
    """

    __slots__ = ("_P", "_w", "_t", "_p", "_A", "_pieces", "_piece_s", "_length",
                 "_span_breaks")

    def __init__(self, control_points: ArrayLike, weights: ArrayLike, knots: ArrayLike,
                 degree: int) -> None:
        if isinstance(degree, (bool, np.bool_)) or not isinstance(degree, (int, np.integer)):
            raise ValueError(f"degree: expected an integer >= 1, got {degree!r}")
        p = int(degree)
        if p < 1:
            raise ValueError(f"degree: expected an integer >= 1, got {p}")
        P = _as_float_array(control_points, "control_points")
        if P.ndim != 2 or P.shape[1] != 3:
            raise ValueError(f"control_points: expected shape (k, 3), got {P.shape}")
        k = P.shape[0]
        if k < p + 1:
            raise ValueError(
                f"control_points: a degree-{p} curve needs at least {p + 1} control points, "
                f"got {k}")
        if not np.all(np.isfinite(P)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(P), axis=1))[0])
            raise ValueError(f"control_points[{bad}]: expected finite coordinates, got {P[bad]}")
        w = _as_float_array(weights, "weights")
        if w.shape != (k,):
            raise ValueError(f"weights: expected shape ({k},) to match control_points, got {w.shape}")
        if not np.all(np.isfinite(w)) or np.any(w <= 0.0):
            bad = int(np.flatnonzero(~(np.isfinite(w) & (w > 0.0)))[0])
            raise ValueError(f"weights[{bad}]: expected a positive finite weight, got {w[bad]}")
        t = _as_float_array(knots, "knots")
        if t.shape != (k + p + 1,):
            raise ValueError(
                f"knots: expected shape ({k + p + 1},) = (k + degree + 1,), got {t.shape}")
        if not np.all(np.isfinite(t)):
            raise ValueError("knots: expected finite values")
        if np.any(np.diff(t) < 0.0):
            bad = int(np.flatnonzero(np.diff(t) < 0.0)[0])
            raise ValueError(f"knots[{bad + 1}]: knot vector must be non-decreasing "
                             f"({t[bad + 1]} < {t[bad]})")
        if np.any(t[: p + 1] != t[0]) or np.any(t[-(p + 1):] != t[-1]):
            raise ValueError(f"knots: expected a clamped knot vector (first and last "
                             f"{p + 1} knots equal for degree {p})")
        if not t[-1] > t[0]:
            raise ValueError("knots: expected a non-empty domain (last knot > first knot)")
        t = (t - t[0]) / (t[-1] - t[0])
        # Exact ends after normalisation, so u = 0 and u = 1 hit the end points bit for bit.
        t[: p + 1] = 0.0
        t[-(p + 1):] = 1.0
        interior = t[p + 1: k]
        if interior.size:
            _, counts = np.unique(interior, return_counts=True)
            if np.any(counts > p):
                raise ValueError(f"knots: interior knot multiplicity {int(counts.max())} exceeds "
                                 f"the degree {p} (the curve would break apart)")
        for arr in (P, w, t):
            arr.setflags(write=False)
        self._P = P
        self._w = w
        self._t = t
        self._p = p
        coeffs = np.empty((k, 4))
        coeffs[:, :3] = P * w[:, None]
        coeffs[:, 3] = w
        self._A = BSpline(t, coeffs, p, extrapolate=True)
        self._span_breaks = np.unique(t)
        self._pieces = None
        self._piece_s = None
        self._length = None

    # ------------------------------------------------------------------ properties
    @property
    def control_points(self) -> NDArray[np.float64]:
        """(k, 3) read-only array of control points, metres."""
        return self._P

    @property
    def weights(self) -> NDArray[np.float64]:
        """(k,) read-only array of weights."""
        return self._w

    @property
    def knots(self) -> NDArray[np.float64]:
        """(k + p + 1,) read-only knot vector normalised to [0, 1]."""
        return self._t

    @property
    def degree(self) -> int:
        """Degree p."""
        return self._p

    @property
    def domain(self) -> tuple[float, float]:
        """The parameter domain, always (0.0, 1.0)."""
        return (0.0, 1.0)

    @property
    def breakpoints(self) -> NDArray[np.float64]:
        """(m,) distinct knots in [0, 1], where the curve may lose smoothness."""
        return self._span_breaks

    def __repr__(self) -> str:
        return (f"NurbsCurve(degree={self._p}, n_control={self._P.shape[0]}, "
                f"spans={self._span_breaks.size - 1})")

    # ------------------------------------------------------------------ evaluation
    def _check_u(self, u: ArrayLike) -> NDArray[np.float64]:
        uu = np.atleast_1d(_as_float_array(u, "u"))
        if uu.ndim != 1:
            raise ValueError(f"u: expected a scalar or a 1-D array, got shape {uu.shape}")
        if not np.all(np.isfinite(uu)):
            raise ValueError("u: expected finite parameters")
        if uu.size and (uu.min() < -_DOMAIN_SLACK or uu.max() > 1.0 + _DOMAIN_SLACK):
            raise ValueError(f"u: expected parameters in [0, 1], got range "
                             f"[{uu.min()!r}, {uu.max()!r}]")
        return np.clip(uu, 0.0, 1.0)

    def _derivs(self, u: NDArray[np.float64], order: int) -> tuple[NDArray[np.float64], ...]:
        # Hot path for the feed sampler: no validation, one BSpline call per order.
        H = self._A(u)
        w = H[:, 3:4]
        C = H[:, :3] / w
        if order == 0:
            return (C,)
        H1 = self._A(u, 1)
        w1 = H1[:, 3:4]
        C1 = (H1[:, :3] - w1 * C) / w
        if order == 1:
            return (C, C1)
        H2 = self._A(u, 2)
        C2 = (H2[:, :3] - 2.0 * H1[:, 3:4] * C1 - H2[:, 3:4] * C) / w
        return (C, C1, C2)

    def evaluate(self, u: ArrayLike) -> NDArray[np.float64]:
        """Points on the curve.

        Parameters
        ----------
        u : float or (n,) array_like
            Parameters in [0, 1].

        Returns
        -------
        (n, 3) ndarray, metres
            C(u) in the frame of the control points (n = 1 for a scalar).
        """
        return self._derivs(self._check_u(u), 0)[0]

    def derivatives(self, u: ArrayLike, order: int = 2) -> tuple[NDArray[np.float64], ...]:
        """Curve values and exact derivatives with respect to u.

        Parameters
        ----------
        u : float or (n,) array_like
            Parameters in [0, 1]. At an interior knot the right-hand derivative is returned
            (the left-hand one at u = 1).
        order : {0, 1, 2}
            Highest derivative order.

        Returns
        -------
        tuple of (n, 3) ndarrays
            ``(C,)``, ``(C, C')`` or ``(C, C', C'')``; metres, metres per unit u, metres per
            unit u squared.
        """
        if order not in (0, 1, 2):
            raise ValueError(f"order: expected 0, 1 or 2, got {order!r}")
        return self._derivs(self._check_u(u), order)

    def speed(self, u: ArrayLike) -> NDArray[np.float64]:
        """Parametric speed |C'(u)|.

        Parameters
        ----------
        u : float or (n,) array_like
            Parameters in [0, 1].

        Returns
        -------
        (n,) ndarray, metres per unit u
        """
        return np.linalg.norm(self._derivs(self._check_u(u), 1)[1], axis=1)

    def curvature(self, u: ArrayLike) -> NDArray[np.float64]:
        """Curvature kappa = |C' x C''| / |C'|^3.

        Parameters
        ----------
        u : float or (n,) array_like
            Parameters in [0, 1].

        Returns
        -------
        (n,) ndarray, 1/metres
        """
        _, d1, d2 = self._derivs(self._check_u(u), 2)
        sp = np.linalg.norm(d1, axis=1)
        return np.linalg.norm(np.cross(d1, d2), axis=1) / sp ** 3

    # ------------------------------------------------------------------ arc length
    def _speed_fast(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.linalg.norm(self._derivs(u, 1)[1], axis=1)

    def _gl(self, a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
        # Gauss-Legendre on each [a_j, b_j] with all nodes in one vectorised speed call.
        h = b - a
        x = a[:, None] + h[:, None] * _GL_X01[None, :]
        f = self._speed_fast(x.ravel()).reshape(x.shape)
        return h * (f @ _GL_W01)

    def _build_table(self) -> None:
        spans_a = self._span_breaks[:-1]
        spans_b = self._span_breaks[1:]
        pending_a, pending_b = spans_a, spans_b
        whole = self._gl(pending_a, pending_b)
        done_a: list[NDArray[np.float64]] = []
        done_b: list[NDArray[np.float64]] = []
        done_s: list[NDArray[np.float64]] = []
        for _ in range(_MAX_HALVINGS):
            mid = 0.5 * (pending_a + pending_b)
            left = self._gl(pending_a, mid)
            right = self._gl(mid, pending_b)
            ok = np.abs(whole - (left + right)) <= _PIECE_RTOL * np.abs(left + right)
            done_a.append(pending_a[ok])
            done_b.append(pending_b[ok])
            done_s.append(whole[ok])
            if np.all(ok):
                pending_a = pending_a[:0]
                break
            bad = ~ok
            pending_a = np.concatenate([pending_a[bad], mid[bad]])
            pending_b = np.concatenate([mid[bad], pending_b[bad]])
            whole = np.concatenate([left[bad], right[bad]])
        if pending_a.size:
            # Accept whatever is left after the halving budget (only reachable with an
            # extremely ill-conditioned curve); these pieces are already tiny.
            done_a.append(pending_a)
            done_b.append(pending_b)
            done_s.append(whole)
        a = np.concatenate(done_a)
        b = np.concatenate(done_b)
        s = np.concatenate(done_s)
        order = np.argsort(a)
        a, b, s = a[order], b[order], s[order]
        breaks = np.concatenate([a, b[-1:]])
        cum = np.concatenate([[0.0], np.cumsum(s)])
        breaks.setflags(write=False)
        cum.setflags(write=False)
        self._pieces = breaks
        self._piece_s = cum
        self._length = float(cum[-1])

    def arc_length_table(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Quadrature pieces and the cumulative arc length at their ends.

        Returns
        -------
        u_breaks : (m + 1,) ndarray
            Piece boundaries in [0, 1]; every distinct knot is one of them. Each piece is
            integrated with a 16-node Gauss-Legendre rule.
        s_breaks : (m + 1,) ndarray, metres
            Arc length from u = 0 to each boundary; ``s_breaks[-1]`` is the total length.
        """
        if self._pieces is None:
            self._build_table()
        return self._pieces, self._piece_s

    @property
    def length(self) -> float:
        """Total arc length, metres (cached)."""
        if self._length is None:
            self._build_table()
        return self._length

    def _cumulative(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        # s(u) = S(piece start) + GL over [piece start, u]; the partial interval lies inside
        # one smooth piece, so it is integrated at least as accurately as the piece itself.
        breaks, cum = self.arc_length_table()
        j = np.clip(np.searchsorted(breaks, u, side="right") - 1, 0, breaks.size - 2)
        return cum[j] + self._gl(breaks[j], u)

    def cumulative_arc_length(self, u: ArrayLike) -> NDArray[np.float64]:
        """Arc length from u = 0 to each parameter.

        Parameters
        ----------
        u : float or (n,) array_like
            Parameters in [0, 1], in any order.

        Returns
        -------
        (n,) ndarray, metres
            s(u), exact to about 1e-13 relative.
        """
        return self._cumulative(self._check_u(u))

    def arc_length(self, u0: float = 0.0, u1: float = 1.0) -> float:
        """Arc length between two parameters.

        Parameters
        ----------
        u0, u1 : float
            Parameters in [0, 1]; the result is negative when u1 < u0.

        Returns
        -------
        float, metres
        """
        uu = self._check_u([u0, u1])
        if uu[0] == 0.0 and uu[1] == 1.0:
            return self.length
        s = self._cumulative(uu)
        return float(s[1] - s[0])

    # ------------------------------------------------------------------ projection
    def closest_parameters(self, points: ArrayLike, samples_per_span: int = 32,
                           newton_steps: int = 30) -> NDArray[np.float64]:
        """Parameters of the curve points closest to given points.

        A dense sampling (``samples_per_span`` per knot span) picks the start, then Newton
        steps on f(u) = (C(u) - X) . C'(u) = 0 refine it, clamped to [0, 1].

        Parameters
        ----------
        points : (n, 3) array_like, metres
            Points X in the frame of the control points.
        samples_per_span : int
            Dense samples per knot span for the starting guess.
        newton_steps : int
            Maximum Newton iterations.

        Returns
        -------
        (n,) ndarray
            Parameters u in [0, 1].
        """
        X = _as_float_array(points, "points")
        if X.ndim != 2 or X.shape[1] != 3:
            raise ValueError(f"points: expected shape (n, 3), got {X.shape}")
        if not np.all(np.isfinite(X)):
            raise ValueError("points: expected finite coordinates")
        b = self._span_breaks
        frac = np.linspace(0.0, 1.0, int(samples_per_span), endpoint=False)
        grid = np.concatenate([(b[:-1, None] + np.diff(b)[:, None] * frac).ravel(), [1.0]])
        # A k-d tree keeps the start search O(n log n) for long seams.
        _, nearest = cKDTree(self._derivs(grid, 0)[0]).query(X)
        u = grid[nearest]
        for _ in range(int(newton_steps)):
            C, d1, dd = self._derivs(u, 2)
            r = C - X
            f = np.einsum("ij,ij->i", r, d1)
            fp = np.einsum("ij,ij->i", d1, d1) + np.einsum("ij,ij->i", r, dd)
            step = np.where(fp > 0.0, f / np.where(fp > 0.0, fp, 1.0), 0.0)
            u_new = np.clip(u - step, 0.0, 1.0)
            # Newton on f can climb towards a distance maximum far from the start; a step
            # that moves the point away is refused (the dense start is already close).
            d_old = np.einsum("ij,ij->i", r, r)
            r_new = self._derivs(u_new, 0)[0] - X
            worse = np.einsum("ij,ij->i", r_new, r_new) > d_old
            u_new = np.where(worse, u, u_new)
            if np.max(np.abs(u_new - u)) <= 1e-15:
                u = u_new
                break
            u = u_new
        return u
