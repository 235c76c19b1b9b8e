"""Benchmark: constant-feed sampling, exact vs the paper's taylor1 vs corrected taylor2.

Run: python bench/bench_feed.py

Curves: a synthetic seam-like degree-5 curve (an unevenly calibrated brim oval fitted the
paper's way, points as control points) and, when twin/examples/hat.yaml is present, each
sewing segment of the hat cell fitted with the cell's own fit mode and with the paper's
control mode (their fit residuals are printed first). V and T are the cell's (the paper's
5 cm/s and 0.1 s otherwise).

Figures (the last, clamped step excluded from the step figures):
  step err   max |dS_i - V*T| / (V*T), dS_i Gauss-Legendre arc length between samples
  drift      max |s(u_i) - i*V*T|, metres
  chord err  max | |C(u_i+1) - C(u_i)| - V*T | / (V*T)
  floor      max kappa^2 (V*T)^2 / 24: how much shorter than V*T the chord of an exact
             arc step is where the curvature is highest (exact sits at or just below it)
  runtime    best of 5 calls of sample_feed on a fresh curve (arc-length table included), ms
For exact, the step error is re-measured with scipy.integrate.quad (an independent
integrator). The script exits 1 if exact misses 1e-10 (step, either integrator) or 1e-9 m
(drift) on any curve.
"""

from __future__ import annotations

import importlib.resources
import sys
import time

import numpy as np
import yaml
from scipy.integrate import quad

from sewtwin.path.feed import FEED_METHODS, feed_errors, sample_feed
from sewtwin.path.fit import fit_curve
from sewtwin.path.nurbs import NurbsCurve

V_DEFAULT = 0.05
T_DEFAULT = 0.1


def _synthetic() -> NurbsCurve:
    rng = np.random.default_rng(1234)
    th = np.sort(rng.uniform(0.2, 2 * np.pi - 0.2, 18))
    th[0], th[-1] = 0.2, 2 * np.pi - 0.2
    Q = np.column_stack([0.1 * np.cos(th), 0.084 * np.sin(th), 0.03 + 0.01 * np.sin(2 * th)])
    return fit_curve(Q, degree=5, mode="control").curve


def _hat_curves() -> tuple[list[tuple[str, NurbsCurve]], float, float]:
    try:
        text = importlib.resources.files("sewtwin.examples").joinpath("hat.yaml").read_text()
    except (FileNotFoundError, ModuleNotFoundError):
        return [], V_DEFAULT, T_DEFAULT
    cell = yaml.safe_load(text)
    proc = cell.get("process", {})
    T = float(proc.get("sampling_time_s", T_DEFAULT))
    if "feed_m_per_s" in proc:
        V = float(proc["feed_m_per_s"])
    else:
        V = float(proc["stitch_length_m"]) * float(proc["needle_rate_per_min"]) / 60.0  # eq. 2
    degree = int(proc.get("nurbs_degree", 5))
    mode = proc.get("fit", "interpolate")
    par = proc.get("parametrization", "chord")
    tol = float(proc.get("fit_tolerance_m", 1e-4))
    out = []
    for seg in cell.get("segments", []):
        if seg.get("kind") != "sew":
            continue
        pts = np.asarray(seg["points_m"], dtype=float)
        for m in dict.fromkeys([mode, "control"]):
            fit = fit_curve(pts, degree=degree, mode=m, parametrization=par, tolerance=tol)
            out.append((f"hat {seg.get('name', '?')} ({m})", fit.curve))
            print(f"fit {'hat ' + str(seg.get('name', '?')):<10} {m:<12} {pts.shape[0]:>3} points "
                  f"{fit.curve.control_points.shape[0]:>3} control points   residual at the "
                  f"calibrated points: max {fit.max_residual * 1e3:.3g} mm, "
                  f"rms {fit.rms_residual * 1e3:.3g} mm")
    return out, V, T


def _quad_step_error(c: NurbsCurve, fs, V: float, T: float) -> float:
    # An independent integrator for the same figure (adaptive Gauss-Kronrod, knots given).
    def length(a: float, b: float) -> float:
        pts = [x for x in c.breakpoints if a < x < b]
        return quad(lambda x: float(c.speed(x)[0]), a, b, points=pts or None, limit=200,
                    epsabs=0.0, epsrel=1e-13)[0]
    dS = np.array([length(a, b) for a, b in zip(fs.u[:-2], fs.u[1:-1])])
    return float(np.max(np.abs(dS - V * T)) / (V * T))


def main() -> int:
    hat, V, T = _hat_curves()
    curves = [("synthetic seam (control)", _synthetic())] + hat
    print(f"V = {V} m/s, T = {T} s, V*T = {V * T * 1e3:.3g} mm; Gauss-Legendre 16 nodes "
          f"per piece, pieces split at knots")
    if not hat:
        print("(twin/examples/hat.yaml not found: synthetic curve only)")
    head = (f"{'curve':<30}{'L (m)':>8}{'method':>9}{'step err':>11}{'drift (m)':>11}"
            f"{'chord err':>11}{'floor':>10}{'samples':>9}{'ms':>7}")
    print(head)
    print("-" * len(head))
    ok = True
    exact_quad: list[tuple[str, float]] = []
    for name, c in curves:
        for method in FEED_METHODS:
            best = np.inf
            for _ in range(5):
                # A fresh curve each time: the arc-length table it caches is part of the cost.
                fresh = NurbsCurve(c.control_points, c.weights, c.knots, c.degree)
                t0 = time.perf_counter()
                fs = sample_feed(fresh, V, T, method)
                best = min(best, time.perf_counter() - t0)
            e = feed_errors(c, fs, V, T)
            print(f"{name:<30}{c.length:>8.4f}{method:>9}{e['max_rel_step_error']:>11.2e}"
                  f"{e['max_drift_m']:>11.2e}{e['max_rel_chord_error']:>11.2e}"
                  f"{e['chord_error_floor']:>10.2e}{e['n_samples']:>9d}{best * 1e3:>7.2f}")
            if method == "exact":
                ok &= e["max_rel_step_error"] <= 1e-10 and e["max_drift_m"] <= 1e-9
                exact_quad.append((name, _quad_step_error(c, fs, V, T)))
    print("exact, re-measured with scipy.integrate.quad instead of our Gauss-Legendre:")
    for name, err in exact_quad:
        print(f"  {name:<30} max step error {err:.2e}")
        ok &= err <= 1e-10
    print("exact: step error <= 1e-10 and drift <= 1e-9 m on every curve:",
          "PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
