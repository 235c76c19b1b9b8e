"""NurbsCurve against geomdl (an independent NURBS implementation), scipy quad and a circle."""

from __future__ import annotations

import numpy as np
import pytest
from geomdl import NURBS
from scipy.integrate import quad

from sewtwin.path.nurbs import NurbsCurve


def _random_curve(rng: np.random.Generator, p: int) -> tuple[np.ndarray, ...]:
    k = p + 1 + int(rng.integers(2, 9))
    P = rng.uniform(-0.3, 0.3, (k, 3))
    w = rng.uniform(0.5, 2.0, k)
    interior = np.sort(rng.uniform(0.0, 1.0, k - p - 1))
    t = np.concatenate([np.zeros(p + 1), interior, np.ones(p + 1)])
    return P, w, t


def _geomdl_curve(P: np.ndarray, w: np.ndarray, t: np.ndarray, p: int) -> NURBS.Curve:
    g = NURBS.Curve()
    g.degree = p
    # geomdl's ctrlptsw are homogeneous (w*x, w*y, w*z, w).
    g.ctrlptsw = np.column_stack([P * w[:, None], w]).tolist()
    g.knotvector = t.tolist()
    return g


def _rel(ours: np.ndarray, ref: np.ndarray) -> float:
    # Relative to the largest magnitude of the reference over the sample (a derivative can
    # pass through zero, so a point-wise relative error is not meaningful).
    return float(np.max(np.abs(ours - ref)) / np.max(np.abs(ref)))


@pytest.mark.parametrize("p", [2, 3, 4, 5])
def test_values_and_derivatives_match_geomdl(p: int) -> None:
    rng = np.random.default_rng(1234)
    for _ in range(3):
        P, w, t = _random_curve(rng, p)
        ours = NurbsCurve(P, w, t, p)
        ref = _geomdl_curve(P, w, t, p)
        u = np.concatenate([[0.0, 1.0], rng.uniform(0.0, 1.0, 150)])
        C, d1, d2 = ours.derivatives(u, order=2)
        G = np.array([ref.derivatives(float(x), order=2) for x in u])
        assert _rel(C, G[:, 0]) <= 1e-12
        assert _rel(d1, G[:, 1]) <= 1e-12
        assert _rel(d2, G[:, 2]) <= 1e-12
        np.testing.assert_allclose(ours.evaluate(u), np.array(ref.evaluate_list(u.tolist())),
                                   rtol=0, atol=1e-12 * np.max(np.abs(P)))
        np.testing.assert_allclose(ours.speed(u), np.linalg.norm(G[:, 1], axis=1),
                                   rtol=1e-12 * 10, atol=1e-12 * np.max(np.abs(G[:, 1])))


def test_end_points_are_end_control_points() -> None:
    rng = np.random.default_rng(1234)
    P, w, t = _random_curve(rng, 5)
    C = NurbsCurve(P, w, t, 5).evaluate([0.0, 1.0])
    np.testing.assert_allclose(C, P[[0, -1]], rtol=0, atol=1e-15)


def test_knots_are_normalised_to_unit_domain() -> None:
    rng = np.random.default_rng(1234)
    P, w, t = _random_curve(rng, 4)
    a = NurbsCurve(P, w, t, 4)
    b = NurbsCurve(P, w, 2.0 + 3.0 * t, 4)
    u = rng.uniform(0.0, 1.0, 50)
    np.testing.assert_allclose(b.knots, t, rtol=0, atol=1e-15)
    assert b.domain == (0.0, 1.0)
    for x, y in zip(a.derivatives(u), b.derivatives(u)):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-12 * np.max(np.abs(x)))


def test_rational_quarter_circle_is_exact() -> None:
    # Hand-derived oracle: degree 2, weights (1, sqrt(2)/2, 1) give an exact circular arc.
    R = 0.29
    P = R * np.array([[1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    c = NurbsCurve(P, [1.0, np.sqrt(0.5), 1.0], [0, 0, 0, 1, 1, 1], 2)
    u = np.linspace(0.0, 1.0, 101)
    np.testing.assert_allclose(np.linalg.norm(c.evaluate(u), axis=1), R, rtol=1e-15)
    np.testing.assert_allclose(c.curvature(u), 1.0 / R, rtol=1e-12)
    assert c.length == pytest.approx(np.pi / 2 * R, rel=1e-14)
    # s(u) of a circle is R times the polar angle of C(u).
    C = c.evaluate(u)
    np.testing.assert_allclose(c.cumulative_arc_length(u), R * np.arctan2(C[:, 1], C[:, 0]),
                               rtol=0, atol=1e-15)


@pytest.mark.parametrize("p", [2, 3, 5])
def test_arc_length_matches_scipy_quad(p: int) -> None:
    rng = np.random.default_rng(1234)
    P, w, t = _random_curve(rng, p)
    c = NurbsCurve(P, w, t, p)

    def quad_len(a: float, b: float) -> float:
        # quad is told where the knots are, so its accuracy is not limited by the kinks.
        pts = [x for x in c.breakpoints if a < x < b]
        return quad(lambda x: float(c.speed(x)[0]), a, b, points=pts or None, limit=400,
                    epsabs=0.0, epsrel=1e-13)[0]

    L = quad_len(0.0, 1.0)
    assert c.length == pytest.approx(L, rel=1e-12)
    assert c.arc_length() == c.length
    ub, sb = c.arc_length_table()
    assert set(c.breakpoints) <= set(ub)
    assert sb[0] == 0.0 and sb[-1] == c.length and np.all(np.diff(sb) > 0)
    u = rng.uniform(0.0, 1.0, 12)            # deliberately unsorted
    s = c.cumulative_arc_length(u)
    ref = np.array([quad_len(0.0, x) for x in u])
    np.testing.assert_allclose(s, ref, rtol=1e-12, atol=1e-13 * L)
    assert c.arc_length(u[1], u[0]) == pytest.approx(ref[0] - ref[1], abs=1e-13 * L)


def test_closest_parameters_beat_dense_search() -> None:
    rng = np.random.default_rng(1234)
    P, w, t = _random_curve(rng, 3)
    c = NurbsCurve(P, w, t, 3)
    X = c.evaluate(rng.uniform(0, 1, 20)) + rng.normal(0.0, 0.01, (20, 3))
    u = c.closest_parameters(X)
    d = np.linalg.norm(c.evaluate(u) - X, axis=1)
    G = c.evaluate(np.linspace(0.0, 1.0, 200001))
    d_ref = np.sqrt(((X[:, None, :] - G[None, :, :]) ** 2).sum(axis=2)).min(axis=1)
    assert np.all(d <= d_ref + 1e-12)
    assert np.all(d >= d_ref - 1e-6)          # the dense grid is within ~1e-6 of optimal


def test_arrays_are_read_only() -> None:
    rng = np.random.default_rng(1234)
    P, w, t = _random_curve(rng, 3)
    c = NurbsCurve(P, w, t, 3)
    for arr in (c.control_points, c.weights, c.knots):
        with pytest.raises(ValueError):
            arr[0] = 0.0
    P[0] = 99.0                      # the curve keeps its own copy
    assert c.control_points[0, 0] != 99.0


_GOOD_P = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 1]], float)
_GOOD_T = [0, 0, 0, 0.5, 1, 1, 1]


@pytest.mark.parametrize("args, match", [
    ((_GOOD_P[:, :2], np.ones(4), _GOOD_T, 2), r"control_points: expected shape \(k, 3\)"),
    ((_GOOD_P[:2], np.ones(2), [0, 0, 0, 1, 1], 2), "at least 3 control points"),
    ((np.where(np.eye(4, 3) > 0, np.nan, _GOOD_P), np.ones(4), _GOOD_T, 2),
     r"control_points\[0\]: expected finite"),
    ((_GOOD_P, np.ones(3), _GOOD_T, 2), r"weights: expected shape \(4,\)"),
    ((_GOOD_P, [1, 0, 1, 1], _GOOD_T, 2), r"weights\[1\]: expected a positive"),
    ((_GOOD_P, [1, 1, np.inf, 1], _GOOD_T, 2), r"weights\[2\]"),
    ((_GOOD_P, np.ones(4), [0, 0, 0, 1, 1, 1], 2), r"knots: expected shape \(7,\)"),
    ((_GOOD_P, np.ones(4), [0, 0, 0, 0.7, 0.5, 1, 1], 2), "non-decreasing"),
    ((_GOOD_P, np.ones(4), [0, 0, 0.1, 0.5, 1, 1, 1], 2), "clamped"),
    ((_GOOD_P, np.ones(4), [1, 1, 1, 1, 1, 1, 1], 2), "clamped|non-empty"),
    ((_GOOD_P, np.ones(4), [0, 0, 0, np.nan, 1, 1, 1], 2), "finite"),
    ((_GOOD_P, np.ones(4), _GOOD_T, 0), "degree"),
    ((_GOOD_P, np.ones(4), _GOOD_T, 2.0), "degree"),
    ((np.vstack([_GOOD_P, _GOOD_P]), np.ones(8), [0, 0, 0.5, 0.5, 0.5, 0.5, 1, 1, 1, 1],
      1), "multiplicity"),
])
def test_invalid_construction_raises(args: tuple, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        NurbsCurve(*args)


def test_bad_parameters_raise() -> None:
    c = NurbsCurve(_GOOD_P, np.ones(4), _GOOD_T, 2)
    with pytest.raises(ValueError, match=r"u: expected parameters in \[0, 1\]"):
        c.evaluate([0.5, 1.01])
    with pytest.raises(ValueError, match="finite"):
        c.speed([np.nan])
    with pytest.raises(ValueError, match="order"):
        c.derivatives(0.5, order=3)
    assert c.evaluate(1.0 + 1e-14).shape == (1, 3)   # round-off past the end is clipped
