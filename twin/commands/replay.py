"""``sewtwin replay LOG``: the sewn seam from a stream log alone.

Decodes the command sets of a ``sewtwin stream`` log (cantools / canopen,
:mod:`sewtwin.drivers.replay`), runs the arm's forward kinematics (the URDF chain of
:mod:`sewtwin.sim.chain`, pure numpy float64, no pybullet) and the positioner's DH chain
(:mod:`sewtwin.positioner`), and reports in the template frame pbase:

- the needle path (``needle_path.csv``: command, x, y, z in m, shaft angle in rad);
- the stitch points, where the needle shaft passes its penetration angle (bus file
  ``penetration_rad``), linearly interpolated between commands (``stitches.csv``);
- the stitch length of every sewing stitch (consecutive stitches of one seam) against the
  cell's stitch length d;
- the seam deviation: distance of the needle path, between the first and last penetration
  of each seam, from the plan's seam curve (the NURBS of that segment, evaluated densely);
- a figure of both (``replay.png``) and the figures as JSON (``replay.json``).

Exit 0 when every stitch is within ``--stitch-tolerance`` (1 %) of d and the deviation within
``--max-deviation`` (0.05 mm); 1 when not; 2 for bad input.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from sewtwin.errors import ConfigError

__all__ = ["register", "run", "replay_seam"]


def register(sub) -> None:
    """Add the ``replay`` subcommand."""
    p = sub.add_parser("replay", help="the sewn seam from a stream log: stitches and deviation",
                       description="Decode a `sewtwin stream` log, run the arm and positioner "
                                   "forward kinematics and report the needle path in the "
                                   "template frame, the stitch points, the stitch-length error "
                                   "against d and the seam deviation from the plan, with a "
                                   "figure.",
                       epilog="exit codes: 0 every stitch within tolerance; 1 a stitch or the "
                              "deviation out of tolerance; 2 bad input")
    from sewtwin.commands.stream import _number, _one_line_error

    p.error = _one_line_error(p)
    p.add_argument("log", type=Path, help="CAN log written by sewtwin stream (.log/.blf/.asc/.csv)")
    p.add_argument("--cell", type=Path, help="cell .yaml that was streamed (default: built-in hat)")
    p.add_argument("--bus", type=Path, help="bus file of the stream (default: the hat's)")
    p.add_argument("--out", type=Path, help="output folder (default: replay-<log name>)")
    p.add_argument("--plan-step", type=_number(1e-3, 1.0, what="a time step in s"),
                   default=0.02, help="sampling time the stream planned the cell at, s (as "
                                      "sewtwin stream --plan-step; for the expected stitch count)")
    p.add_argument("--stitch-tolerance", type=_number(0, lo_open=True, what="a fraction"),
                   default=0.01, help="largest |stitch length - d| / d (0.01)")
    p.add_argument("--max-deviation", type=_number(0, lo_open=True, what="a distance in m"),
                   default=5e-5, help="largest seam deviation, m (5e-5)")
    p.set_defaults(func=run)


def _kinematics(cell):
    """Functions (q (m, k), theta (m, j)) -> needle positions in pbase (m, 3), m."""
    import numpy as np

    from sewtwin.positioner import forward_kinematics
    from sewtwin.sim.chain import read_chain
    from sewtwin.sim.scene import resolve_urdf

    chain = read_chain(resolve_urdf(cell.arm.urdf, cell.path), cell.arm.flange_link)
    T_wb, T_fn = cell.arm.T_world_base, cell.arm.T_flange_needle
    pos = cell.positioner

    def needle_pbase(q, theta):
        T_b_f = chain.forward_batch(q)                       # (m, 4, 4) flange in base
        T_w_n = T_wb @ T_b_f @ T_fn
        T_w_p = cell.T_world_temp @ forward_kinematics(pos.dh, theta, pos.T_last_pbase)
        p_w = np.concatenate([T_w_n[:, :3, 3], np.ones((len(q), 1))], axis=1)
        return np.einsum("mij,mj->mi", np.linalg.inv(T_w_p), p_w)[:, :3]
    return needle_pbase


def _seam_curves(cell):
    """Dense points (k, 3) of each sewing segment's planned seam curve, in order, m."""
    import numpy as np

    from sewtwin.plan import make_plan

    plan = make_plan(cell)
    out = []
    for seg in plan.segments:
        if seg.kind != "sew":
            continue
        lo, hi = seg.curve.domain
        u = np.linspace(lo, hi, 200_001)
        out.append((seg.name, np.asarray(seg.curve.evaluate(u), dtype=float)))
    return plan, out


def _polyline_distance(points, curve):
    """Distance (n,) m of each point to a dense polyline ``curve`` (k, 3)."""
    import numpy as np
    from scipy.spatial import cKDTree

    tree = cKDTree(curve)
    _, i = tree.query(points)
    best = np.full(len(points), np.inf)
    for a_off, b_off in ((-1, 0), (0, 1)):
        a = np.clip(i + a_off, 0, len(curve) - 1)
        b = np.clip(i + b_off, 0, len(curve) - 1)
        ab = curve[b] - curve[a]
        ap = points - curve[a]
        L2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-30)
        t = np.clip(np.einsum("ij,ij->i", ap, ab) / L2, 0.0, 1.0)
        d = np.linalg.norm(ap - t[:, None] * ab, axis=1)
        best = np.minimum(best, d)
    return best


def replay_seam(log, cell=None, bus=None, plan_step: float = 0.02) -> dict:
    """Stitches and seam deviation of a stream log (see the module docstring).

    Parameters
    ----------
    log : path-like
    cell : sewtwin.cell.Cell, optional
        Default: the built-in hat.
    bus : sewtwin.drivers.busfile.BusConfig, optional
        Default: the hat's bus file.

    Returns
    -------
    dict
        ``protocol``, ``commands``, ``stitch_points`` (s, 3) m in pbase, ``stitch_seam`` (s,)
        seam index, ``stitch_lengths`` (list per seam of (n_i,) m), ``d`` m,
        ``path`` (m, 3) m in pbase, ``phi`` (m,) rad, ``deviation`` (list per seam of (p,) m),
        ``seams`` names.
    """
    import numpy as np

    from sewtwin.cell import load_cell
    from sewtwin.drivers.busfile import default_bus
    from sewtwin.drivers.replay import decode_log

    import dataclasses

    cell = cell or load_cell()
    bus = bus or default_bus()
    # Planned as `sewtwin stream` plans it (the same sampling), for the expected stitch count.
    step = min(cell.process.T, plan_step)
    cell = dataclasses.replace(cell, process=dataclasses.replace(cell.process, T=step))
    cmds = decode_log(log, bus)
    cols = cmds.columns
    if "needle" not in cols:
        raise ConfigError("the bus file names no needle axis: no stitches to find", file=bus.path,
                          field="nodes")
    q = cmds.values[:, [i for i, c in enumerate(cols) if c.startswith("q")]]
    th = cmds.values[:, [i for i, c in enumerate(cols) if c.startswith("theta")]]
    phi = cmds.values[:, cols.index("needle")]
    if th.shape[1] != cell.positioner.n_joints or q.shape[1] == 0:
        raise ConfigError(f"the log has {q.shape[1]} arm and {th.shape[1]} positioner axes; the "
                          f"cell has {cell.positioner.n_joints} positioner joints", file=log)
    pen = bus.of_role("needle")[0].penetration_rad
    path = _kinematics(cell)(q, th)
    plan, curves = _seam_curves(cell)
    d = cell.process.d
    # Stitch k is the k-th crossing of pen + 2 pi k (the shaft only turns forward).
    k_of = np.floor((phi - pen) / (2 * math.pi))
    cross = np.flatnonzero(np.diff(k_of) > 0)
    pts, kk = [], []
    for i in cross:
        for k in range(int(k_of[i]) + 1, int(k_of[i + 1]) + 1):
            target = pen + 2 * math.pi * k
            f = (target - phi[i]) / (phi[i + 1] - phi[i])
            pts.append(path[i] + f * (path[i + 1] - path[i]))
            kk.append(k)
    pts = np.array(pts).reshape(-1, 3)
    kk = np.array(kk, dtype=int)
    # Seams from the log alone: the shaft stands still between seams, so the commands between
    # two stitches of different seams far outnumber those between two stitches of one seam.
    at = np.array([i for i in cross for _ in range(int(k_of[i + 1] - k_of[i]))], dtype=float)
    gap = np.diff(at)
    split = np.flatnonzero(gap > 3 * np.median(gap)) + 1 if gap.size else np.zeros(0, int)
    groups = np.split(np.arange(len(pts)), split) if len(pts) else []
    seam_of = np.zeros(len(pts), dtype=int)
    lengths, devs, names = [], [], []
    for s, sel in enumerate(groups):
        seam_of[sel] = s
        p = pts[sel]
        lengths.append(np.linalg.norm(np.diff(p, axis=0), axis=1))
        # The planned seam this one sews: the curve its stitch points lie closest to.
        name, curve = min(curves, key=lambda nc: float(np.median(_polyline_distance(p, nc[1]))))
        names.append(name)
        i0, i1 = int(at[sel[0]]), int(at[sel[-1]]) + 1
        devs.append(_polyline_distance(path[i0:i1 + 1], curve))
    from sewtwin.drivers.needle import needle_profile

    traj = plan.trajectory
    prof = needle_profile(traj.t, traj.sewing, traj.needle_rate, traj.segment,
                          penetration=pen, d=d)
    return {"protocol": cmds.protocol, "commands": len(cmds.values), "stitch_points": pts,
            "stitch_seam": seam_of, "stitch_lengths": lengths, "d": d, "path": path,
            "phi": phi, "deviation": devs, "seams": names,
            "expected_stitches": [r["stitches"] for r in prof.runs]}


def _figure(res, out: Path, tol: float, max_dev: float) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from sewtwin.fileio import atomic_write

    d = res["d"]
    fig, (a1, a2, a3) = plt.subplots(1, 3, figsize=(15, 4.5))
    n0 = 0
    for name, L, dev in zip(res["seams"], res["stitch_lengths"], res["deviation"]):
        a1.plot(np.arange(n0, n0 + len(L)), 1e3 * L, ".", ms=3, label=name)
        a2.plot(1e3 * dev, lw=0.8, label=name)
        n0 += len(L) + 1
    a1.axhspan(1e3 * d * (1 - tol), 1e3 * d * (1 + tol), color="0.9", label=f"d +-{100 * tol:g} %")
    a1.axhline(1e3 * d, color="k", lw=0.5)
    a1.set(xlabel="stitch", ylabel="stitch length (mm)", title="stitch length vs d")
    a1.legend(fontsize=7)
    a2.axhline(1e3 * max_dev, color="r", lw=0.5, label="limit")
    a2.set(xlabel="command (while sewing)", ylabel="distance to planned seam (mm)",
           title="seam deviation")
    a2.legend(fontsize=7)
    p = res["stitch_points"]
    path = res["path"]
    a3.plot(1e3 * path[:, 0], 1e3 * path[:, 1], lw=0.4, color="0.6", label="needle path")
    a3.plot(1e3 * p[:, 0], 1e3 * p[:, 1], ".", ms=2, color="C3", label="stitch points")
    a3.set(xlabel="pbase x (mm)", ylabel="pbase y (mm)", title="needle in the template frame",
           aspect="equal")
    a3.legend(fontsize=7)
    fig.tight_layout()
    target = out / "replay.png"
    with atomic_write(target, "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)
    return target


def run(args: argparse.Namespace) -> int:
    """Replay a log and write the report; returns the exit code."""
    import numpy as np

    from sewtwin.cell import load_cell
    from sewtwin.drivers.busfile import HAT_BUS, load_bus
    from sewtwin.fileio import atomic_write

    if not args.log.is_file():
        raise ConfigError("expected an existing CAN log file", file=args.log)
    cell = load_cell(args.cell)
    bus = load_bus(args.bus or HAT_BUS)
    out = args.out or Path(f"replay-{args.log.stem}")
    if out.exists() and not out.is_dir():
        raise ConfigError("expected a folder for the report, this is a file", file=out,
                          field="--out")
    res = replay_seam(args.log, cell, bus, args.plan_step)
    out.mkdir(parents=True, exist_ok=True)
    d = res["d"]
    tol, max_dev = args.stitch_tolerance, args.max_deviation
    allL = np.concatenate([L for L in res["stitch_lengths"] if len(L)]) if any(
        len(L) for L in res["stitch_lengths"]) else np.zeros(0)
    allD = np.concatenate([x for x in res["deviation"] if len(x)]) if any(
        len(x) for x in res["deviation"]) else np.zeros(0)
    err = np.abs(allL - d) / d if allL.size else np.zeros(0)
    n_st = len(res["stitch_points"])
    print(f"log           {args.log}: {res['commands']} command sets ({res['protocol']})")
    print(f"stitches      {n_st} stitch points (plan: {sum(res['expected_stitches'])}), "
          f"{allL.size} sewing stitches in {len(res['seams'])} seams "
          f"({', '.join(f'{n} {len(L) + 1}' for n, L in zip(res['seams'], res['stitch_lengths']))})")
    summary = {"log": str(args.log), "protocol": res["protocol"], "commands": res["commands"],
               "d_m": d, "stitch_points": n_st, "expected_stitches": res["expected_stitches"],
               "seams": []}
    for name, L, dev in zip(res["seams"], res["stitch_lengths"], res["deviation"]):
        e = np.abs(L - d) / d if len(L) else np.zeros(1)
        row = {"seam": name, "stitches": int(len(L) + 1 if len(L) else 0),
               "stitch_length_mean_m": float(np.mean(L)) if len(L) else None,
               "stitch_error_max": float(e.max()),
               "deviation_max_m": float(dev.max()) if dev.size else None,
               "deviation_p50_m": float(np.median(dev)) if dev.size else None}
        summary["seams"].append(row)
        print(f"seam {name:<9}stitch length mean {1e3 * row['stitch_length_mean_m']:.4f} mm, "
              f"max |error| {100 * row['stitch_error_max']:.3f} % of d; deviation p50 "
              f"{1e3 * (row['deviation_p50_m'] or 0):.4f} mm, max "
              f"{1e3 * (row['deviation_max_m'] or 0):.4f} mm")
    ok = (allL.size > 0 and float(err.max()) <= tol and
          (allD.size == 0 or float(allD.max()) <= max_dev) and
          n_st == sum(res["expected_stitches"]))
    summary.update({"stitch_error_max": float(err.max()) if err.size else None,
                    "deviation_max_m": float(allD.max()) if allD.size else None, "ok": ok,
                    "stitch_tolerance": tol, "max_deviation_m": max_dev})
    with atomic_write(out / "replay.json", "w") as f:
        json.dump(summary, f, indent=2)
    with atomic_write(out / "stitches.csv", "w") as f:
        f.write("stitch,seam,x,y,z\n")
        for k, (p, s) in enumerate(zip(res["stitch_points"], res["stitch_seam"])):
            f.write(f"{k},{res['seams'][s] if 0 <= s < len(res['seams']) else ''},"
                    f"{p[0]!r},{p[1]!r},{p[2]!r}\n")
    with atomic_write(out / "needle_path.csv", "w") as f:
        f.write("command,x,y,z,phi\n")
        for k, (p, ph) in enumerate(zip(res["path"], res["phi"])):
            f.write(f"{k},{p[0]!r},{p[1]!r},{p[2]!r},{ph!r}\n")
    fig = _figure(res, out, tol, max_dev)
    print(f"result        {'OK' if ok else 'NOT MET'}: max stitch error "
          f"{100 * float(err.max()) if err.size else float('nan'):.3f} % (limit {100 * tol:g} %), "
          f"max deviation {1e3 * float(allD.max()) if allD.size else 0.0:.4f} mm "
          f"(limit {1e3 * max_dev:g} mm)")
    print(f"report        {out}/replay.json, stitches.csv, needle_path.csv, {fig.name}")
    return 0 if ok else 1
