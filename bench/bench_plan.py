"""Planner benchmark: hat-cell planning time, scaling with seam length, and the brim's
needle speed relative to the template beside its world-frame speed.

Run: ``python bench/bench_plan.py``. Baseline for the scaling: the hat cell itself (a seam
ten times longer must take under ten times as long).
"""

from __future__ import annotations

import copy
import time

import numpy as np
from scipy.integrate import quad

from sewtwin.cell import load_cell
from sewtwin.plan import make_plan
from sewtwin.positioner import forward_kinematics
from sewtwin.transforms import invert_transform


def best_of(fn, n=7):
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return min(ts), out


def spiral_cell(cell, turns: int):
    """A cell with one seam that runs ``turns`` times around the brim oval, climbing 4 mm a
    turn: the same kind of curve, ``turns`` times as long (14 seam points and 4 key poses
    per turn), the positioner holding still."""
    from dataclasses import replace

    from sewtwin.cell import KeyPose, Schedule, SewSegment

    a, b = cell.template.semi_axes
    phi = np.radians(np.linspace(0.0, -360.0 * turns, 14 * turns + 1))
    pts = np.column_stack([a * np.cos(phi), b * np.sin(phi),
                           cell.template.brim_z + 0.004 * phi / (-2 * np.pi)])
    normals = np.column_stack([np.cos(phi) / a, np.sin(phi) / b, np.zeros_like(phi)])
    keys = tuple(KeyPose(point=int(i), normal=normals[i] / np.linalg.norm(normals[i]))
                 for i in range(0, len(phi), 4))
    seg = SewSegment(name="spiral", points=pts, key_poses=keys,
                     schedule=Schedule("hold", np.zeros(cell.positioner.n_joints)))
    return replace(cell, segments=(seg,))


def brim_speed(cell, plan):
    traj = plan.trajectory
    sl = traj.segment_slice("brim")
    seg = next(s for s in plan.segments if s.name == "brim")
    T_pbase_world = invert_transform(cell.T_world_temp @ forward_kinematics(
        cell.positioner.dh, traj.theta[sl], cell.positioner.T_last_pbase))
    p_rec = np.einsum("nij,nj->ni", T_pbase_world[:, :3, :3], traj.p_world[sl]) \
        + T_pbase_world[:, :3, 3]
    u = seg.curve.closest_parameters(p_rec)
    ds = np.array([quad(lambda x: float(seg.curve.speed([x])[0]), a, b,
                        epsabs=1e-15, epsrel=1e-13)[0] for a, b in zip(u[:-2], u[1:-1])])
    v_rel = ds / np.diff(traj.t[sl])[:-1]
    v_world = np.linalg.norm(np.diff(traj.p_world[sl], axis=0), axis=1) / np.diff(traj.t[sl])
    return v_rel, v_world


def main() -> None:
    cell = load_cell()
    V = cell.process.V
    t_hat, plan = best_of(lambda: make_plan(cell))
    s = plan.summary()
    print(f"hat cell: {s['samples']} samples, {s['duration_s']:.3f} s, sewn "
          f"{s['sewn_length_m']:.4f} m; plan time {t_hat * 1e3:.1f} ms (best of 7; target < 200 ms)")
    print(f"  max feed error {s['max_feed_error']:.2e}, max drift {s['max_drift_m']:.2e} m, "
          f"fit residual {s['max_fit_residual_m']:.2e} m")
    v_rel, v_world = brim_speed(cell, plan)
    print(f"brim (positioner joint 1 turning at {50 / 360 * np.pi:.4f} rad/s):")
    print(f"  needle speed relative to the template: max |v - V|/V = "
          f"{np.max(np.abs(v_rel - V)) / V:.2e} (target <= 1e-6; arc length by quad over "
          f"recovered parameters)")
    print(f"  needle speed in the world frame (chord/T): min {v_world.min() * 100:.3f}, median "
          f"{np.median(v_world) * 100:.3f}, max {v_world.max() * 100:.3f} cm/s (V = {V * 100:g} cm/s)")
    print("scaling (one spiral seam around the brim; turns -> plan time):")
    base = None
    for turns in (1, 10):
        c = spiral_cell(cell, turns)
        t, p = best_of(lambda: make_plan(c), n=7 if turns == 1 else 3)
        base = t if base is None else base
        ps = p.summary()
        print(f"  {turns:3d} turn(s): sewn {ps['sewn_length_m']:.3f} m  {ps['samples']:5d} samples"
              f"  {t * 1e3:8.1f} ms  ratio {t / base:5.2f} (10x longer must be < 10)  "
              f"feed err {ps['max_feed_error']:.1e}")


if __name__ == "__main__":
    main()
