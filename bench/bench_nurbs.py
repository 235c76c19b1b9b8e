"""Benchmark: C, C', C'' of a rational degree-5 curve at 100k parameters, ours vs geomdl.

Run: python bench/bench_nurbs.py

geomdl evaluates one parameter per call in pure Python, so it is timed on a subset and
scaled linearly to 100k (said in the output). Both run in this process on the same curve.
The script exits 1 if the speed ratio is below 100x or the values differ by more than
1e-12 relative.
"""

from __future__ import annotations

import sys
import time

import numpy as np
from geomdl import NURBS

from sewtwin.path.nurbs import NurbsCurve

N_OURS = 100_000
N_GEOMDL = 2_000
DEGREE = 5
N_CTRL = 24


def main() -> int:
    rng = np.random.default_rng(1234)
    P = rng.uniform(-0.15, 0.15, (N_CTRL, 3))
    w = rng.uniform(0.5, 2.0, N_CTRL)
    interior = np.sort(rng.uniform(0.0, 1.0, N_CTRL - DEGREE - 1))
    t = np.concatenate([np.zeros(DEGREE + 1), interior, np.ones(DEGREE + 1)])
    ours = NurbsCurve(P, w, t, DEGREE)
    ref = NURBS.Curve()
    ref.degree = DEGREE
    ref.ctrlptsw = np.column_stack([P * w[:, None], w]).tolist()
    ref.knotvector = t.tolist()

    u = rng.uniform(0.0, 1.0, N_OURS)
    ours.derivatives(u[:100])                       # warm-up
    best = np.inf
    for _ in range(5):
        t0 = time.perf_counter()
        C, d1, d2 = ours.derivatives(u, order=2)
        best = min(best, time.perf_counter() - t0)

    sub = u[:N_GEOMDL]
    t0 = time.perf_counter()
    G = np.array([ref.derivatives(float(x), order=2) for x in sub])
    t_geomdl_sub = time.perf_counter() - t0
    t_geomdl = t_geomdl_sub * (N_OURS / N_GEOMDL)

    rel = []
    for k, ours_k in enumerate((C, d1, d2)):
        g = G[:, k]
        rel.append(float(np.max(np.abs(ours_k[:N_GEOMDL] - g)) / np.max(np.abs(g))))
    ratio = t_geomdl / best

    print(f"NURBS degree {DEGREE}, {N_CTRL} control points, random weights 0.5..2, "
          f"random knots; C, C', C'' at {N_OURS} parameters")
    print(f"{'implementation':<34}{'time (s)':>12}")
    print(f"{'sewtwin.path.NurbsCurve (best of 5)':<34}{best:>12.4f}")
    print(f"{'geomdl 5.4 NURBS.Curve.derivatives':<34}{t_geomdl:>12.2f}   "
          f"(timed on {N_GEOMDL} parameters: {t_geomdl_sub:.3f} s, scaled x{N_OURS // N_GEOMDL})")
    print(f"speed ratio geomdl/ours: {ratio:.0f}x  (required >= 100x)")
    print(f"max relative difference on the {N_GEOMDL} shared parameters "
          f"(max |ours - geomdl| / max |geomdl|): C {rel[0]:.2e}, C' {rel[1]:.2e}, "
          f"C'' {rel[2]:.2e}  (required <= 1e-12)")
    ok = ratio >= 100 and max(rel) <= 1e-12
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
