"""Constant-feed sampling: exact arc-length sampling against independent arc lengths.

Oracles: scipy.integrate.quad for the arc length of each step, a straight line (where arc
length is plain distance), and the paper's own step formulas (eqs. 9-11) for the Taylor
methods.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import quad

from sewtwin.path.feed import feed_errors, sample_feed, MIN_LAST_STEP_S
from sewtwin.path.fit import fit_curve
from sewtwin.path.nurbs import NurbsCurve

V = 0.05   # m/s, the paper's 5 cm/s
T = 0.1    # s


def _seam_curve(rng: np.random.Generator) -> NurbsCurve:
    # A brim-like oval seam (about 0.45 m), unevenly calibrated, fitted the paper's way
    # (points as control points, degree 5), so |C'| varies strongly along u.
    th = np.sort(rng.uniform(0.2, 2 * np.pi - 0.2, 18))
    th[0], th[-1] = 0.2, 2 * np.pi - 0.2
    Q = np.column_stack([0.1 * np.cos(th), 0.084 * np.sin(th),
                         0.03 + 0.01 * np.sin(2 * th)])
    return fit_curve(Q, degree=5, mode="control").curve


def _quad_length(c: NurbsCurve, a: float, b: float) -> float:
    pts = [x for x in c.breakpoints if a < x < b]
    return quad(lambda x: float(c.speed(x)[0]), a, b, points=pts or None, limit=200,
                epsabs=0.0, epsrel=1e-13)[0]


def test_exact_sampling_holds_the_feed_to_the_floating_point_floor() -> None:
    rng = np.random.default_rng(1234)
    c = _seam_curve(rng)
    fs = sample_feed(c, V, T)
    assert fs.method == "exact"
    n = fs.u.size
    assert fs.u[0] == 0.0 and fs.u[-1] == 1.0
    assert np.all(np.diff(fs.u) > 0) and np.all(np.diff(fs.t) > 0)
    np.testing.assert_array_equal(fs.t[:-1], np.arange(n - 1) * T)
    # Every regular step measured by an independent integrator (quad, not our GL).
    dS = np.array([_quad_length(c, a, b) for a, b in zip(fs.u[:-2], fs.u[1:-1])])
    assert np.max(np.abs(dS - V * T)) / (V * T) <= 1e-10
    e = feed_errors(c, fs, V, T)
    assert e["max_rel_step_error"] <= 1e-10
    assert e["max_drift_m"] <= 1e-9
    assert e["n_samples"] == n
    # The last (clamped) step takes the remaining arc length at speed V.
    L = _quad_length(c, 0.0, 1.0)
    assert fs.length == pytest.approx(L, rel=1e-12)
    assert fs.t[-1] - fs.t[-2] == pytest.approx((L - (n - 2) * V * T) / V, rel=1e-9)
    assert fs.s[-1] == fs.length


def test_chord_error_sits_on_its_curvature_floor() -> None:
    rng = np.random.default_rng(1234)
    c = _seam_curve(rng)
    e = feed_errors(c, sample_feed(c, V, T), V, T)
    # An exact arc of length V*T is shorter as a chord by about kappa^2 (V*T)^2 / 24.
    assert e["chord_error_floor"] > 0
    assert 0.8 * e["chord_error_floor"] <= e["max_rel_chord_error"] <= 1.01 * e["chord_error_floor"]


def test_taylor_methods_follow_their_formulas_and_are_worse() -> None:
    rng = np.random.default_rng(1234)
    c = _seam_curve(rng)
    exact = feed_errors(c, sample_feed(c, V, T, "exact"), V, T)
    t1 = sample_feed(c, V, T, "taylor1")
    t2 = sample_feed(c, V, T, "taylor2")
    for fs in (t1, t2):
        assert fs.u[0] == 0.0 and fs.u[-1] == 1.0
        assert np.all(np.diff(fs.t) > 0)
        # Eq. 10: the clamped last step lasts |S(1) - S(u_end-1)| / V.
        chord = np.linalg.norm(np.diff(c.evaluate(fs.u[-2:]), axis=0))
        assert fs.t[-1] - fs.t[-2] == pytest.approx(chord / V, rel=1e-12)
    _, d1, d2 = c.derivatives(t1.u[:-2])
    sp = np.linalg.norm(d1, axis=1)
    np.testing.assert_allclose(np.diff(t1.u[:-1]), V * T / sp, rtol=1e-12)     # eq. 9
    _, d1, d2 = c.derivatives(t2.u[:-2])
    sp = np.linalg.norm(d1, axis=1)
    upp = -V ** 2 * np.einsum("ij,ij->i", d1, d2) / sp ** 4                    # corrected eq. 7
    np.testing.assert_allclose(np.diff(t2.u[:-1]), T * V / sp + 0.5 * T ** 2 * upp, rtol=1e-12)
    e1 = feed_errors(c, t1, V, T)
    e2 = feed_errors(c, t2, V, T)
    assert e1["max_rel_step_error"] > 1e-4
    assert e1["max_rel_step_error"] > e2["max_rel_step_error"] > exact["max_rel_step_error"]
    assert e1["max_drift_m"] > 1e-5 > exact["max_drift_m"]


def test_straight_line_arc_length_is_distance() -> None:
    # Collinear, unevenly spaced control points: u is far from arc length, yet s(u) is just
    # the distance along the line, an oracle that needs no integration at all.
    rng = np.random.default_rng(1234)
    x = np.concatenate([[0.0], np.sort(rng.uniform(0.0, 0.4, 6)), [0.4]])
    d = np.array([1.0, 2.0, -0.5]) / np.sqrt(5.25)
    c = NurbsCurve(x[:, None] * d, np.ones(8), [0, 0, 0, 0, 0.2, 0.3, 0.5, 0.9, 1, 1, 1, 1], 3)
    fs = sample_feed(c, V, T)
    along = c.evaluate(fs.u) @ d
    np.testing.assert_allclose(along[:-1], np.arange(fs.u.size - 1) * V * T, rtol=0, atol=1e-15)
    assert fs.length == pytest.approx(0.4, rel=1e-14)


def test_a_vanishing_last_step_is_merged() -> None:
    # L = 100 V T + 1e-12 m: the 101st step would last 2e-11 s, so sample 100 is dropped.
    L = 100 * V * T + 1e-12
    c = NurbsCurve([[0, 0, 0], [L, 0, 0]], [1, 1], [0, 0, 1, 1], 1)
    fs = sample_feed(c, V, T)
    assert (1e-12 / V) < MIN_LAST_STEP_S
    assert fs.u.size == 101
    assert fs.t[-1] == pytest.approx(100 * T, abs=1e-9)
    assert np.all(np.diff(fs.t) > 0)
    # Exactly 100 V T: the last regular target is 99 V T and the final step is one full T.
    c2 = NurbsCurve([[0, 0, 0], [0.5, 0, 0]], [1, 1], [0, 0, 1, 1], 1)
    fs2 = sample_feed(c2, V, T)
    assert fs2.u.size == 101 and fs2.t[-1] == pytest.approx(10.0, rel=1e-12)


def test_curve_shorter_than_one_step() -> None:
    c = NurbsCurve([[0, 0, 0], [0.001, 0, 0]], [1, 1], [0, 0, 1, 1], 1)
    for method in ("exact", "taylor1", "taylor2"):
        fs = sample_feed(c, V, T, method)
        np.testing.assert_array_equal(fs.u, [0.0, 1.0])
        assert fs.t[-1] == pytest.approx(0.001 / V, rel=1e-12)


@pytest.mark.parametrize("kwargs, match", [
    ({"V": 0.0}, "V: expected a positive"),
    ({"V": -0.05}, "V: expected a positive"),
    ({"V": float("nan")}, "V: expected a positive"),
    ({"T": 0.0}, "T: expected a positive"),
    ({"T": float("inf")}, "T: expected a positive"),
    ({"method": "taylor3"}, "method: expected one of"),
])
def test_bad_arguments_raise(kwargs: dict, match: str) -> None:
    rng = np.random.default_rng(1234)
    args = {"V": V, "T": T, "method": "exact"} | kwargs
    with pytest.raises(ValueError, match=match):
        sample_feed(_seam_curve(rng), **args)


def test_zero_speed_curve_is_rejected() -> None:
    # A doubled control point in a degree-2 curve makes C'(0.5) = 0: no arc-length inverse.
    P = [[0, 0, 0], [0.1, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0]]
    c = NurbsCurve(P, np.ones(4), [0, 0, 0, 0.5, 1, 1, 1], 2)
    with pytest.raises(ValueError, match="speed"):
        sample_feed(c, V, T)


def test_inverse_seed_is_the_quintic_hermite_of_scipy() -> None:
    # The seed's Bernstein coefficients are derived by hand; scipy's own constructor of the
    # same Hermite interpolant is the oracle.
    from scipy.interpolate import BPoly

    from sewtwin.path.feed import _inverse_seed

    rng = np.random.default_rng(1234)
    c = _seam_curve(rng)
    ub, sb = c.arc_length_table()
    _, d1, d2 = c.derivatives(ub)
    sp = np.linalg.norm(d1, axis=1)
    ref = BPoly.from_derivatives(
        sb, np.column_stack([ub, 1 / sp, -np.einsum("ij,ij->i", d1, d2) / sp ** 4]))
    seed = _inverse_seed(c)
    x = rng.uniform(0.0, c.length, 500)
    np.testing.assert_allclose(seed(x), ref(x), rtol=0, atol=1e-14)
    np.testing.assert_allclose(seed.derivative(2)(sb[1:-1]), ref.derivative(2)(sb[1:-1]),
                               rtol=1e-9, atol=1e-9 * np.max(np.abs(ref.derivative(2)(sb))))
