"""Whole-path IK of the hat cell: sewtwin's solver against pybullet's calculateInverseKinematics.

Baseline (named, same run): for every node, pybullet.calculateInverseKinematics on the flange
pose with its own options (maxNumIterations, residualThreshold, currentPositions seeded from
the previous node), re-called and re-seeded from its own answer until the needle error is
within the tolerance or ROUNDS calls are spent. Errors of both are measured the same way
(float64 chain FK of the URDF). pybullet's wheel runs in single precision, so its IK stalls
near 1e-7 m; the script reports that, and the ratio at a tolerance both reach.

Run: python bench/bench_ik.py
"""

from __future__ import annotations

import time

import numpy as np
import pybullet as p
from scipy.spatial.transform import Rotation

from sewtwin.cell import load_cell
from sewtwin.plan import plan_cell
from sewtwin.sim.ik import solve_path
from sewtwin.sim.scene import Scene
from sewtwin.transforms import pose_from_transform

ROUNDS = 50


def errors(sc, q, T):
    Tq = sc.T_world_needle(q)
    return (np.linalg.norm(Tq[:3, 3] - T[:3, 3]),
            (Rotation.from_matrix(Tq[:3, :3]).inv() * Rotation.from_matrix(T[:3, :3])).magnitude())


def baseline(sc, Ts, q0, tol_p, tol_r):
    ch = sc.chain
    idx = [sc.arm_movable.index(j) for j in sc._arm_q_index]
    lo, hi = ch.lower.tolist(), ch.upper.tolist()
    rng = (ch.upper - ch.lower).tolist()
    q = q0.copy()
    worst_p = worst_r = 0.0
    reached = 0
    calls = 0
    t0 = time.perf_counter()
    for T in Ts:
        pos, quat = pose_from_transform(T @ np.linalg.inv(sc.T_flange_needle))
        for _ in range(ROUNDS):
            sc.set_arm(q)
            sol = p.calculateInverseKinematics(
                sc.arm_id, sc.flange_link_index, pos.tolist(), quat.tolist(),
                lowerLimits=lo, upperLimits=hi, jointRanges=rng, restPoses=q.tolist(),
                maxNumIterations=100, residualThreshold=1e-12,
                currentPositions=q.tolist(), physicsClientId=sc.client)
            calls += 1
            q = np.array(sol)[idx]
            ep, er = errors(sc, q, T)
            if ep <= tol_p and er <= tol_r:
                reached += 1
                break
        worst_p, worst_r = max(worst_p, ep), max(worst_r, er)
    return time.perf_counter() - t0, worst_p, worst_r, reached, calls


def main():
    cell = load_cell()
    traj = plan_cell(cell)
    Ts = traj.T_world_needle
    with Scene(cell) as sc:
        t0 = time.perf_counter()
        res = solve_path(sc, Ts, traj.segment, home=cell.arm.home, t=traj.t)
        t_ours = time.perf_counter() - t0
        print(f"nodes {len(Ts)}")
        print(f"sewtwin solve_path          {t_ours * 1e3:8.1f} ms  max error "
              f"{res.pos_err.max():.1e} m, {res.rot_err.max():.1e} rad")
        for tol_p, tol_r in ((1e-9, 1e-8), (1e-5, 1e-4)):
            tb, wp, wr, reached, calls = baseline(sc, Ts, res.q[0], tol_p, tol_r)
            print(f"pybullet IK to {tol_p:.0e} m/{tol_r:.0e} rad {tb * 1e3:8.1f} ms  reached "
                  f"{reached}/{len(Ts)} nodes in {calls} calls; max error {wp:.1e} m, "
                  f"{wr:.1e} rad")
            print(f"  ratio (pybullet / sewtwin time)   {tb / t_ours:6.1f}x"
                  + ("" if reached == len(Ts) else
                     "  (pybullet never reached the tolerance: ratio is a lower bound)"))


if __name__ == "__main__":
    main()
