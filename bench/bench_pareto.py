"""Coordinated motion: how far from singularities can the arm sew for a given transition time?

The cycle time of a two-seam cell is the seams' (fixed by the feed V) plus the transition's;
the transition must carry the positioner from the first seam's end angles to the second
seam's start angles. This bench sweeps those angles and prints (and plots) the Pareto front
between the transition's time and the best worst-case smallest singular value of the arm's
Jacobian while sewing:

1. every seam is staged every 0.5 s; at each stage, every positioner state on a grid whose
   step divides the positioner's travel in one stage at its speed limit (so steps between
   neighbouring stages are allowed exactly up to the speed limit); the arm's IK at each
   state on the branch of the shipped home (flood-filled, as the optimiser's grid search)
   and on its wrist flip (the same singular values, other joint-limit distances); a state
   counts when every joint keeps ``--margin`` (default 0.3 rad, the issue's target) from its
   limits;
2. a max-min dynamic program over the first seam gives, for every end state, the best
   worst-case sigma any motion ending there keeps (the arm's joints continuous between
   stages: no branch jumps); the same backwards over the second seam for every start
   state;
3. the transition between them: the shortest time the positioner needs for the angle
   change, joint by joint at its speed limit alone (a bound: the arm's own limits, the
   positioner's acceleration and the transition's lifted path ignored) and at its speed and
   acceleration limits from rest (closer to what a smooth transition needs);
4. the front: for each transition time T, the best min(first seam, second seam) over the
   pairs of end and start states the positioner joins within T.

So the front is optimistic (sigma only at the stages, the transition's own constraints
relaxed): a point above it cannot be reached by any motion; the coordinated-motion
optimiser's results (run here for the modes and a few transition budgets, retimed and lifted,
their sigma and cycle from a kinematic twin run) lie on or below it.

With ``--basins`` it also shows what bounds the optimiser's two basins: ``auto`` and
``max-min`` run again with the arm's and the positioner's acceleration limits raised, and
with the positioner's ranges widened (the cell's own limits are what the issue's figures
use; these runs only say which limit decides).

    python bench/bench_pareto.py [--cell hat|tilt_rotate] [--figure PATH] [--no-runs] [--basins]
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from sewtwin.cell import SewSegment, TransitionSegment, load_cell
from sewtwin.sim import _coordgrid as G
from sewtwin.sim.coordinate import _arm, _program, coordinate_cell, make_auto

from _coordbench import CELLS, peaks, save_figure  # bench/ is the script's folder

STAGE_S = 0.5
STEPS_PER_STAGE = 5          # grid cells the positioner crosses in one stage at full speed


def grid(pos) -> tuple[list[np.ndarray], np.ndarray]:
    """Per joint a step h = v * STAGE_S / STEPS_PER_STAGE, from the lower limit."""
    axes = []
    for lo, hi, v in zip(pos.lower, pos.upper, pos.max_velocity):
        h = v * STAGE_S / STEPS_PER_STAGE
        axes.append(lo + h * np.arange(int(math.floor((hi - lo) / h + 1e-9)) + 1))
    mesh = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(axes))
    return axes, mesh


def seam_nodes(prog, i: int) -> list[int]:
    """Program nodes of seam i every STAGE_S of its own time, and its last node."""
    idx = np.flatnonzero(prog.seg == i)
    t = prog.local[idx]
    marks = np.arange(0.0, t[-1] + 1e-9, STAGE_S)
    picks = sorted({int(np.argmin(np.abs(t - x))) for x in marks} | {len(idx) - 1})
    return [int(idx[p]) for p in picks]


def stage_states(cell, prog, arm, nodes, mesh, shape, margin):
    """Per stage: joints (2S, k) of every grid state (its flood-filled IK, then its wrist
    flip), which are valid, and their smallest singular values."""
    out = []
    prev = None
    for n in nodes:
        st = G._Stage(n, mesh, True, int(prog.seg[n]))
        G._solve_stage(arm, cell, prog, st, prev, shape)
        st.cost = np.where(st.ok, 0.0, np.inf)
        T = G._targets(cell, prog, n, mesh)
        flip = st.q.copy()
        flip[:, 3] += np.pi
        flip[:, 4] *= -1.0
        flip[:, 5] += np.pi
        qf, okf, _ = arm.solve(T, flip, tol_pos=1e-9, tol_rot=1e-9, max_iter=30)
        okf &= st.ok & (np.abs(qf[:, 4] + st.q[:, 4]) < 0.5)
        Q = np.concatenate([st.q, qf])
        ok = np.concatenate([st.ok, okf])
        ok &= np.all((Q >= arm.lower + margin) & (Q <= arm.upper - margin), axis=1)
        out.append((Q, ok, np.where(ok, arm.sigma_min(Q), -1.0)))
        prev = st
    return out


def maxmin(states, times, shape, h, vmax, backwards=False) -> np.ndarray:
    """Best worst-case sigma (2S,) over the stages of a seam, at its last stage (or, with
    ``backwards``, at its first)."""
    order = list(range(len(states)))[::-1] if backwards else list(range(len(states)))
    S = int(np.prod(shape))
    V = states[order[0]][2].copy()
    for a, b in zip(order[:-1], order[1:]):
        Qa, Qb = states[a][0], states[b][0]
        dt = abs(times[b] - times[a])
        reach = np.floor(vmax * dt / h + 1e-6).astype(int)
        best = np.full(2 * S, -1.0)
        for off in itertools.product(*[range(-r, r + 1) for r in reach]):
            dst, src = G._shift(shape, off)
            for fa, fb in ((0, 0), (1, 1)):
                sa, sb = src + fa * S, dst + fb * S
                # the arm's joints continuous between stages (no branch jumps)
                ok = np.abs(Qb[sb] - Qa[sa]).max(axis=1) <= 0.3 + 2.0 * dt
                np.maximum.at(best, sb, np.where(ok, V[sa], -1.0))
        V = np.where(states[b][1], np.minimum(best, states[b][2]), -1.0)
    return V


def move_time(d: np.ndarray, v: np.ndarray, a: np.ndarray | None) -> np.ndarray:
    """Shortest time (...,) for joint changes d (..., m): speed limit alone, or speed and
    acceleration from rest to rest; the slowest joint decides."""
    d = np.abs(d)
    if a is None:
        return np.max(d / v, axis=-1)
    t = np.where(d >= v ** 2 / a, d / v + v / a, 2.0 * np.sqrt(d / a))
    return np.max(t, axis=-1)


def front(cell, margin: float):
    """The Pareto front of one cell: transition times (s) and best worst-case sigma for
    speed-only and speed + acceleration transitions, and the crown/brim angle map."""
    auto = make_auto(cell)
    prog = _program(auto)
    arm = _arm(cell)
    pos = cell.positioner
    axes, mesh = grid(pos)
    shape = tuple(len(a) for a in axes)
    h = np.array([a[1] - a[0] for a in axes])
    seams = [i for i, s in enumerate(cell.segments) if isinstance(s, SewSegment)]
    if len(seams) != 2 or not isinstance(cell.segments[seams[0] + 1], TransitionSegment):
        raise SystemExit("the bench expects seam, transition, seam")
    t0 = time.process_time()
    first_nodes, second_nodes = seam_nodes(prog, seams[0]), seam_nodes(prog, seams[1])
    # each seam's IK seeded from the cell's home: its own branch, not the other seam's
    A = stage_states(auto, prog, arm, first_nodes, mesh, shape, margin)
    B = stage_states(auto, prog, arm, second_nodes, mesh, shape, margin)
    Vc = maxmin(A, prog.t[first_nodes], shape, h, pos.max_velocity)
    Vb = maxmin(B, prog.t[second_nodes], shape, h, pos.max_velocity, backwards=True)
    S = len(mesh)
    # the positioner state (either IK branch) at the first seam's end / the second's start
    vc = np.maximum(Vc[:S], Vc[S:])
    vb = np.maximum(Vb[:S], Vb[S:])
    ic, ib = np.flatnonzero(vc > 0), np.flatnonzero(vb > 0)
    T_grid = np.linspace(0.0, 6.0, 121)
    curves = {}
    for label, acc in (("speed limit", None), ("speed and acceleration", pos.acceleration_limits)):
        best = np.full(len(T_grid), 0.0)
        for chunk in np.array_split(ic, max(1, len(ic) // 200)):
            T = move_time(mesh[ib][None, :, :] - mesh[chunk][:, None, :], pos.max_velocity, acc)
            val = np.minimum(vc[chunk][:, None], vb[ib][None, :])
            for k, Tb in enumerate(T_grid):
                sel = T <= Tb
                if sel.any():
                    best[k] = max(best[k], float(val[sel].max()))
        curves[label] = best
    # the angle map: best over the other joint(s) for each pair of first-joint angles
    a0 = axes[0]
    M = np.full((len(a0), len(a0)), 0.0)
    j_c = np.unravel_index(np.arange(S), shape)[0]
    for u in range(len(a0)):
        cu = vc[j_c == u].max(initial=0.0)
        for w in range(len(a0)):
            M[u, w] = min(cu, vb[j_c == w].max(initial=0.0))
    sewing_s = sum(prog.durations[i] for i in seams)
    return dict(T=T_grid, curves=curves, map=M, axis=a0, sewing_s=sewing_s,
                cpu_s=time.process_time() - t0, states=S,
                seam_best=(float(vc.max()), float(vb.max())))


def realised(cell, budgets) -> list[dict]:
    """The optimiser's results: (label, cycle s, sigma, margin, peak speed, peak accel)."""
    from sewtwin.sim.simulate import simulate

    out = []
    runs = [("paper's schedule", None, None)] + [("auto", "auto", None),
                                                 ("max-min", "max-min", None)]
    runs += [(f"max-min, transition budget {b:g} s", "max-min", b) for b in budgets]
    for label, start, budget in runs:
        c = cell if start is None else coordinate_cell(
            cell, every_segment=True, start=start, transition_budget_s=budget).cell
        r = simulate(c, mode="kinematic")
        p = peaks(r.trajectory, n=20001)
        out.append(dict(label=label, cycle=float(r.trajectory.t[-1]),
                        sigma=r.metrics["posture"]["sigma_min_sewing"],
                        margin=r.metrics["ik"]["joint_limit_margin_rad"],
                        qd=float(p["qd"]), qdd=float(p["qdd"]),
                        passed=all(x.passed for x in r.checks)))
    return out


def basins(cell) -> list[dict]:
    """What bounds each basin: ``auto`` and ``max-min`` again with the limits they ran into
    loosened, one at a time (arm acceleration; arm and positioner acceleration; the
    positioner's ranges widened). Each row: cycle, sigma while sewing, the transition's
    duration and what bounds it (kinematic twin)."""
    from sewtwin.errors import SewTwinError
    from sewtwin.sim.simulate import simulate

    pos = cell.positioner
    variants = [("the cell's limits", cell)]
    for a_arm, a_pos in ((5.0, None), (10.0, 10.0)):
        c = replace(cell, arm=replace(cell.arm, max_acceleration=np.array([a_arm])))
        label = f"arm acceleration {a_arm:g} rad/s^2"
        if a_pos is not None:
            c = replace(c, positioner=replace(pos, max_acceleration=np.full(pos.n_joints, a_pos)))
            label += f", positioner {a_pos:g} rad/s^2"
        variants.append((label, c))
    for widen in (0.25, 0.75):
        c = replace(cell, positioner=replace(pos, lower=np.asarray(pos.lower) - widen,
                                             upper=np.asarray(pos.upper) + widen))
        variants.append((f"positioner ranges widened by {widen:g} rad each side", c))
    out = []
    for label, c in variants:
        for mode in ("auto", "max-min"):
            try:
                co = coordinate_cell(c, every_segment=True, start=mode)
            except SewTwinError as e:
                out.append(dict(limits=label, mode=mode, cycle=np.nan, sigma=np.nan,
                                transition=f"failed: {e}", passed=False))
                print(f"  {label}, {mode}: failed: {e}", flush=True)
                continue
            r = simulate(co.cell, mode="kinematic")
            trs = co.report.get("transitions", [])
            out.append(dict(limits=label, mode=mode, cycle=float(r.trajectory.t[-1]),
                            sigma=r.metrics["posture"]["sigma_min_sewing"],
                            transition=", ".join(f"{t['duration_s']:.3f} s ({t['binding']})"
                                                 for t in trs),
                            passed=all(x.passed for x in r.checks)))
            print(f"  {label}, {mode}: cycle {out[-1]['cycle']:.3f} s, sigma "
                  f"{out[-1]['sigma']:.4f}, transition {out[-1]['transition']}", flush=True)
    return out


def plot(name, f, points, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 4.6))
    for (label, y), style in zip(f["curves"].items(), ("-", "--")):
        ax.plot(f["sewing_s"] + f["T"], y, style, color="C0",
                label=f"front, transition at the positioner's {label}")
    if points:
        paper = points[0]
        ax.axvline(0.9 * paper["cycle"], color="0.5", lw=0.8)
        ax.axhline(2.0 * paper["sigma"], color="0.5", lw=0.8)
        ax.fill_between([f["sewing_s"], 0.9 * paper["cycle"]], 2.0 * paper["sigma"],
                        max(0.3, 2.0 * paper["sigma"]) + 0.03, color="C2", alpha=0.12,
                        label="the issue's target (cycle <= 0.9x, sigma >= 2x)")
        for k, p in enumerate(points):
            ax.plot(p["cycle"], p["sigma"], "o" if k else "s", color=f"C{k + 1}",
                    label=f"{p['label']}: {p['cycle']:.2f} s, {p['sigma']:.3f}")
    ax.set_xlabel("cycle time (s): the seams' plus the transition's")
    ax.set_ylabel("smallest singular value of J while sewing")
    ax.set_xlim(f["sewing_s"] + 1.0, f["sewing_s"] + 6.0)
    ax.set_title(f"{name}: best worst-case posture for a cycle time", fontsize=9)
    ax.legend(fontsize=6.5, loc="lower right")
    a = f["axis"]
    im = bx.imshow(f["map"].T, origin="lower", extent=[a[0], a[-1], a[0], a[-1]],
                   aspect="auto", cmap="viridis")
    fig.colorbar(im, ax=bx, label="best worst-case sigma")
    bx.set_xlabel("positioner joint 1 at the first seam's end (rad)")
    bx.set_ylabel("joint 1 at the second seam's start (rad)")
    bx.set_title("each seam's best worst-case sigma for its end / start angle: min of the two",
                 fontsize=9)
    fig.tight_layout()
    return save_figure(fig, path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cell", choices=list(CELLS), default="hat")
    ap.add_argument("--margin", type=float, default=0.3, help="joint-limit margin, rad")
    ap.add_argument("--budgets", type=float, nargs="*", default=[2.1, 2.6, 3.2],
                    help="transition budgets (s) for the optimiser's points")
    ap.add_argument("--no-runs", action="store_true", help="the front only")
    ap.add_argument("--basins", action="store_true",
                    help="also run auto and max-min with the limits they meet loosened")
    ap.add_argument("--figure", type=Path, default=None)
    args = ap.parse_args()
    cell = load_cell(CELLS[args.cell])
    print(f"cpus {os.cpu_count()}, load average {os.getloadavg()[0]:.2f}")
    f = front(cell, args.margin)
    print(f"\n### {args.cell}: front ({f['states']} positioner states per stage, every "
          f"{STAGE_S} s; joint-limit margin >= {args.margin} rad; {f['cpu_s']:.0f} s CPU; "
          f"`python bench/bench_pareto.py --cell {args.cell}`)")
    print(f"each seam alone at best: {f['seam_best'][0]:.3f} / {f['seam_best'][1]:.3f}; "
          f"sewing time {f['sewing_s']:.2f} s")
    print("| transition time s | cycle s | best worst-case sigma, speed limit | "
          "speed and acceleration |")
    print("| --- | --- | --- | --- |")
    for k in range(0, len(f["T"]), 4):
        T = f["T"][k]
        if T < 1.0:
            continue
        print(f"| {T:.2f} | {f['sewing_s'] + T:.2f} | "
              + " | ".join(f"{c[k]:.3f}" for c in f["curves"].values()) + " |")
    points = [] if args.no_runs else realised(cell, args.budgets)
    if points:
        print("\n| run | cycle s | sigma sewing | margin rad | peak speed rad/s | "
              "peak acceleration rad/s^2 | checks |")
        print("| --- | --- | --- | --- | --- | --- | --- |")
        for p in points:
            print(f"| {p['label']} | {p['cycle']:.2f} | {p['sigma']:.3f} | {p['margin']:.3f} | "
                  f"{p['qd']:.3f} | {p['qdd']:.3f} | {'pass' if p['passed'] else 'FAIL'} |")
    if args.basins:
        print(f"\n### {args.cell}: what bounds each basin (kinematic twin)")
        rows = basins(cell)
        print("| limits | mode | cycle s | sigma sewing | transition | checks |")
        print("| --- | --- | --- | --- | --- | --- |")
        for b in rows:
            print(f"| {b['limits']} | {b['mode']} | {b['cycle']:.3f} | {b['sigma']:.4f} | "
                  f"{b['transition']} | {'pass' if b['passed'] else 'FAIL'} |")
    fig = args.figure or Path(f"docs/img/pareto_{args.cell}.png")
    print(f"\nwrote {plot(args.cell, f, points, fig)}")


if __name__ == "__main__":
    main()
