"""fit_curve: interpolation, least-squares approximation and the paper's control-point mode.

geomdl.fitting implements the same Piegl & Tiller algorithms independently, so it is the
oracle for control points and knots; geomdl's evaluator checks residuals.
"""

from __future__ import annotations

import numpy as np
import pytest
from geomdl import BSpline as GBSpline
from geomdl import fitting

from sewtwin.path.fit import fit_curve, MIN_CHORD_M


def _seam(rng: np.random.Generator, k: int = 24, noise: float = 0.0) -> np.ndarray:
    # A crown-like seam over a cap (about 0.3 m long), unevenly spaced as calibration is.
    th = np.sort(rng.uniform(0.0, np.pi, k))
    th[0], th[-1] = 0.0, np.pi
    Q = np.column_stack([0.09 * np.cos(th), 0.1 * np.sin(th), 0.05 * np.sin(th) ** 2])
    return Q + rng.normal(0.0, noise, Q.shape)


def _geomdl_eval(curve, u: np.ndarray) -> np.ndarray:
    g = GBSpline.Curve()
    g.degree = curve.degree
    g.ctrlpts = curve.control_points.tolist()
    g.knotvector = curve.knots.tolist()
    return np.array(g.evaluate_list(u.tolist()))


@pytest.mark.parametrize("parametrization", ["chord", "centripetal"])
@pytest.mark.parametrize("degree", [3, 5])
def test_interpolation_passes_through_points(degree: int, parametrization: str) -> None:
    rng = np.random.default_rng(1234)
    Q = _seam(rng, noise=3e-4)
    r = fit_curve(Q, degree=degree, mode="interpolate", parametrization=parametrization)
    assert r.mode == "interpolate"
    assert r.max_residual <= 1e-12
    np.testing.assert_allclose(_geomdl_eval(r.curve, r.u_points), Q, rtol=0, atol=1e-12)
    ref = fitting.interpolate_curve(Q.tolist(), degree,
                                    centripetal=(parametrization == "centripetal"))
    np.testing.assert_allclose(r.curve.knots, ref.knotvector, rtol=0, atol=1e-14)
    np.testing.assert_allclose(r.curve.control_points, ref.ctrlpts, rtol=0, atol=1e-12)
    d = np.linalg.norm(np.diff(Q, axis=0), axis=1)
    if parametrization == "centripetal":
        d = np.sqrt(d)
    np.testing.assert_allclose(r.u_points, np.concatenate([[0], np.cumsum(d)]) / d.sum(),
                               rtol=0, atol=1e-15)


@pytest.mark.parametrize("tol", [1e-3, 1e-4, 1e-5])
def test_approximation_meets_tolerance_with_fewest_control_points(tol: float) -> None:
    rng = np.random.default_rng(1234)
    Q = _seam(rng, k=60)
    r = fit_curve(Q, degree=5, mode="approximate", tolerance=tol)
    n = r.curve.control_points.shape[0]
    assert r.max_residual <= tol
    assert n < Q.shape[0]                        # a real approximation, not interpolation
    np.testing.assert_allclose(r.curve.control_points[[0, -1]], Q[[0, -1]], atol=1e-15)
    ref = fitting.approximate_curve(Q.tolist(), 5, ctrlpts_size=n)
    np.testing.assert_allclose(r.curve.control_points, ref.ctrlpts, rtol=0, atol=1e-12)
    resid = np.linalg.norm(_geomdl_eval(r.curve, r.u_points) - Q, axis=1)
    np.testing.assert_allclose(r.residual, resid, rtol=0, atol=1e-13)
    # Every smaller count (fitted by geomdl) misses the tolerance: n is the fewest.
    for m in range(6, n):
        fewer = fitting.approximate_curve(Q.tolist(), 5, ctrlpts_size=m)
        g = np.array(fewer.evaluate_list(r.u_points.tolist()))
        assert np.max(np.linalg.norm(g - Q, axis=1)) > tol


def test_approximation_falls_back_to_interpolation_on_noisy_points() -> None:
    rng = np.random.default_rng(1234)
    Q = _seam(rng, k=20, noise=5e-4)
    r = fit_curve(Q, degree=5, mode="approximate", tolerance=1e-6)
    assert r.curve.control_points.shape[0] == Q.shape[0]
    assert r.max_residual <= 1e-12


def test_control_mode_is_the_paper_and_reports_its_residual() -> None:
    rng = np.random.default_rng(1234)
    Q = _seam(rng)
    r = fit_curve(Q, degree=5, mode="control")
    k = Q.shape[0]
    np.testing.assert_array_equal(r.curve.control_points, Q)
    np.testing.assert_array_equal(r.curve.weights, np.ones(k))
    expected_knots = np.concatenate([np.zeros(6), np.arange(1, k - 5) / (k - 5), np.ones(6)])
    np.testing.assert_allclose(r.curve.knots, expected_knots, rtol=0, atol=1e-15)
    assert r.max_residual > 1e-4                  # the curve really does miss the points
    assert r.residual[0] == 0.0 and r.residual[-1] == 0.0
    # The residual is the true distance to the curve: a dense search cannot beat it.
    G = r.curve.evaluate(np.linspace(0.0, 1.0, 100001))
    dense = np.sqrt(((Q[:, None, :] - G[None]) ** 2).sum(axis=2)).min(axis=1)
    assert np.all(r.residual <= dense + 1e-12)
    assert np.all(r.residual >= dense - 1e-7)
    assert r.rms_residual == pytest.approx(np.sqrt(np.mean(r.residual ** 2)), rel=1e-15)


def test_results_are_read_only() -> None:
    rng = np.random.default_rng(1234)
    r = fit_curve(_seam(rng), degree=5)
    with pytest.raises(ValueError):
        r.residual[0] = 1.0
    with pytest.raises(AttributeError):
        r.mode = "control"


@pytest.mark.parametrize("mutate, kwargs, match", [
    (lambda Q: Q[:5], {}, "needs at least 6 points, got 5"),
    (lambda Q: Q[:3], {"degree": 3}, "needs at least 4 points, got 3"),
    (lambda Q: np.insert(Q, 4, Q[3], axis=0), {}, r"points\[4\]: duplicates points\[3\]"),
    (lambda Q: np.insert(Q, 4, Q[3] + MIN_CHORD_M / 10, axis=0), {"mode": "control"},
     r"points\[4\]: duplicates"),
    (lambda Q: np.where(np.arange(Q.shape[0])[:, None] == 7, np.nan, Q), {},
     r"points\[7\]: expected finite"),
    (lambda Q: np.where(np.arange(Q.shape[0])[:, None] == 2, np.inf, Q), {"mode": "control"},
     r"points\[2\]: expected finite"),
    (lambda Q: Q[:, :2], {}, r"expected shape \(k, 3\)"),
    (lambda Q: Q, {"mode": "intepolate"}, "mode: expected one of"),
    (lambda Q: Q, {"parametrization": "uniform"}, "parametrization: expected one of"),
    (lambda Q: Q, {"degree": 0}, "degree"),
    (lambda Q: Q, {"degree": 2.5}, "degree"),
    (lambda Q: Q, {"mode": "approximate", "tolerance": 0.0}, "tolerance"),
    (lambda Q: Q, {"mode": "approximate", "tolerance": float("nan")}, "tolerance"),
    (lambda Q: "not points", {}, "points"),
])
def test_bad_input_raises_value_error(mutate, kwargs: dict, match: str) -> None:
    rng = np.random.default_rng(1234)
    with pytest.raises(ValueError, match=match):
        fit_curve(mutate(_seam(rng)), **kwargs)
