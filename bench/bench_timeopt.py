"""Smooth time-optimal transitions (sewtwin.sim.timeopt) against toppra on the same paths.

Paths: the arm's and the positioner's joint path along the hat's and the tilt-rotate cell's
coordinated transition (``--positioner auto``), and seeded synthetic joint paths. Limits:
the URDF speeds, the cell's accelerations (arm default 5 rad/s^2). For each: the duration
from ``time_optimal_law`` and from toppra (TOPP-RA, 201 and 801 grid points, constant
acceleration between them), both checked on 4001 times for the largest speed and
acceleration over the limit, the largest step of any joint's acceleration (toppra's are
bang-bang), and the compute time. toppra is the reference: its bang-bang optimum bounds any
timing of the path from below.

    python bench/bench_timeopt.py
"""

from __future__ import annotations

import os
import time

import numpy as np
from scipy.interpolate import CubicSpline

from sewtwin.sim.timeopt import path_limits_ratio, time_optimal_law


def toppra_law(path_spline, S, vmax, amax, n):
    import toppra as ta
    import toppra.algorithm as algo
    import toppra.constraint as constraint

    x = np.linspace(0, S, 401)
    p = ta.SplineInterpolator(x, path_spline(x), bc_type=((1, path_spline(0, 1)),
                                                         (1, path_spline(S, 1))))
    inst = algo.TOPPRA([constraint.JointVelocityConstraint(np.column_stack([-vmax, vmax])),
                        constraint.JointAccelerationConstraint(np.column_stack([-amax, amax]))],
                       p, gridpoints=np.linspace(0, S, n), parametrizer="ParametrizeConstAccel")
    t0 = time.perf_counter()
    jt = inst.compute_trajectory(1.0, 1.0)
    dt = time.perf_counter() - t0
    return jt, dt


def check_joint_traj(jt, vmax, amax, n=4001):
    t = np.linspace(0, jt.duration, n)
    qd, qdd = jt(t, 1), jt(t, 2)
    ratio = max((np.abs(qd).max(axis=0) / vmax).max(), (np.abs(qdd).max(axis=0) / amax).max())
    jump = np.abs(np.diff(qdd, axis=0)).max()
    return ratio, jump


def ours_jump(path, law, n=4001):
    t = np.linspace(0, law.duration, n)
    s, sd, sdd = law(t), law(t, 1), law(t, 2)
    qdd = path(s, 1) * sdd[:, None] + path(s, 2) * sd[:, None] ** 2
    return np.abs(np.diff(qdd, axis=0)).max()


def synthetic(seed, d=6, S=4.0):
    rng = np.random.default_rng(seed)
    a, w, ph = rng.uniform(0.3, 1.0, d), rng.uniform(0.5, 1.5, d), rng.uniform(0, 6, d)
    s = np.linspace(0, S, 201)
    f = a * np.sin(np.outer(s, w) + ph)
    bc = ((1, a * w * np.cos(ph)), (1, a * w * np.cos(w * S + ph)))
    return CubicSpline(s, f, bc_type=bc), S, np.full(d, 1.5), np.full(d, 3.0)


def cell_transition(path_to_cell):
    """The coordinated transition's joint path of a cell and the limits it was timed to."""
    from sewtwin.cell import load_cell
    from sewtwin.sim.coordinate import coordinate_cell

    co = coordinate_cell(load_cell(path_to_cell), every_segment=True)
    return next(iter(co.paths.values()))


def main():
    from sewtwin.cell import BUILTIN_HAT

    print(f"cpus {os.cpu_count()}, load average {os.getloadavg()[0]:.2f}")
    cases = [(f"synthetic seed {k}", *synthetic(k)) for k in (1, 2, 3)]
    for name, f in (("hat transition", BUILTIN_HAT),
                    ("tilt-rotate transition", BUILTIN_HAT.with_name("tilt_rotate.yaml"))):
        cases.append((name, *cell_transition(f)))
    print("| path | ours s | toppra 201 s | toppra 801 s | ours / toppra 801 | limit ratio ours "
          "/ toppra 801 | max accel step ours / toppra 801 (rad/s^2) | compute ms ours / "
          "toppra 801 |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, path, S, vmax, amax in cases:
        t0 = time.perf_counter()
        sol = time_optimal_law(lambda s, nu: path(s, nu), S, vmax, amax)
        ms = 1e3 * (time.perf_counter() - t0)
        r_ours = path_limits_ratio(lambda s, nu: path(s, nu), sol.law, vmax, amax)[0]
        j_ours = ours_jump(lambda s, nu: path(s, nu), sol.law)
        jt201, _ = toppra_law(path, S, vmax, amax, 201)
        jt801, ms801 = toppra_law(path, S, vmax, amax, 801)
        r801, j801 = check_joint_traj(jt801, vmax, amax)
        print(f"| {name} | {sol.duration:.3f} | {jt201.duration:.3f} | {jt801.duration:.3f} | "
              f"{sol.duration / jt801.duration:.3f} | {r_ours:.4f} / {r801:.4f} | "
              f"{j_ours:.3f} / {j801:.3f} | {ms:.0f} / {1e3 * ms801:.0f} |")


if __name__ == "__main__":
    main()
