"""Coordinated motion: the hand-written (paper's) positioner schedule against ``auto``.

For the built-in hat cell and the tilt-rotate example cell, prints the README's
"Coordinated motion" table: cycle time, smallest joint-limit margin, smallest singular value
of the arm's Jacobian while sewing, arm joint travel, peak joint speed and acceleration
(whole program and while sewing), the needle-feed checks, and how many of the twin's checks
pass, each from ``sewtwin.sim.simulate`` (physics at 1 kHz unless ``--kinematic``). Then the
optimiser's own figures: wall time (with the machine's load average), the start it used, and
the variants that decided the method (the cell's own schedule as the start vs the grid
search, and the grid's singular-value floor). Writes the figure of theta(t) beside the
paper's to ``--figure`` (default docs/img/positioner_auto.png).

    python bench/bench_coordinate.py [--kinematic] [--no-variants] [--figure PATH]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from sewtwin.cell import BUILTIN_HAT, load_cell
from sewtwin.sim.coordinate import coordinate_cell
from sewtwin.sim.feasibility import joint_spline
from sewtwin.sim.simulate import simulate

CELLS = {"hat": BUILTIN_HAT, "tilt_rotate": BUILTIN_HAT.with_name("tilt_rotate.yaml")}


def peaks(traj) -> dict:
    """Peak joint speed / acceleration (rad/s, rad/s^2) of the twin's joint spline."""
    sp = joint_spline(traj.t, traj.joints, traj.sewing)
    tt = np.linspace(traj.t[0], traj.t[-1], 40001)
    i = np.clip(np.searchsorted(traj.t, tt, side="right") - 1, 0, len(traj.t) - 2)
    sew = traj.sewing[i] & traj.sewing[i + 1]
    qd, qdd = np.abs(sp(tt, 1)), np.abs(sp(tt, 2))
    return dict(qd=qd.max(), qdd=qdd.max(), qd_sew=qd[sew].max(), qdd_sew=qdd[sew].max())


def row_values(r) -> dict:
    m = r.metrics
    c = {x.name: x for x in r.checks}
    p = peaks(r.trajectory)
    return dict(cycle=m["duration_s"], margin=m["ik"]["joint_limit_margin_rad"],
                sigma=m["posture"]["sigma_min_sewing"],
                travel=m["posture"]["joint_travel_total_rad"], **p,
                feed=c["feed"].value, feed_jac=c["feed_jacobian"].value,
                stitch=c["stitch_length"].value,
                passed=sum(x.passed for x in r.checks), total=len(r.checks))


def table(name: str, a: dict, b: dict, mode: str) -> None:
    print(f"\n### {name} ({mode}; `python bench/bench_coordinate.py`)")
    print("| figure | paper's schedule | auto | auto / paper |")
    print("| --- | --- | --- | --- |")

    def line(label, key, fmt, unit=""):
        print(f"| {label} | {a[key]:{fmt}}{unit} | {b[key]:{fmt}}{unit} | "
              f"{b[key] / a[key]:.3g}x |")

    line("cycle time", "cycle", ".2f", " s")
    line("smallest joint-limit margin", "margin", ".3f", " rad")
    line("smallest singular value of J, sewing", "sigma", ".3f")
    line("arm joint travel (sum over joints)", "travel", ".2f", " rad")
    line("peak joint speed, whole program", "qd", ".3f", " rad/s")
    line("peak joint acceleration, whole program", "qdd", ".3f", " rad/s^2")
    line("peak joint speed, sewing", "qd_sew", ".3f", " rad/s")
    line("peak joint acceleration, sewing", "qdd_sew", ".3f", " rad/s^2")
    for label, key in (("feed error (measured, of V)", "feed"),
                       ("feed error from J(q) q' (of V)", "feed_jac"),
                       ("stitch length error (of d)", "stitch")):
        print(f"| {label} | {a[key]:.2e} | {b[key]:.2e} | same checks |")
    print(f"| twin checks passed | {a['passed']}/{a['total']} | {b['passed']}/{b['total']} | |")


def figure(results: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(results), 1, figsize=(9, 3.3 * len(results)), squeeze=False)
    for ax, (name, (paper, auto)) in zip(axes[:, 0], results.items()):
        for traj, style, label in ((paper, "--", "paper"), (auto, "-", "auto")):
            for j in range(traj.theta.shape[1]):
                ax.plot(traj.t, traj.theta[:, j], style, color=f"C{j}",
                        label=f"theta{j + 1} {label}")
            tr = ~traj.sewing
            if tr.any():
                ax.axvspan(traj.t[tr][0], traj.t[tr][-1], color="0.85" if label == "auto"
                           else "0.93", zorder=0)
        ax.set_title(f"{name}: positioner joints, the paper's schedule (dashed) and auto; "
                     f"transitions shaded")
        ax.set_xlabel("t (s)")
        ax.set_ylabel("rad")
        ax.legend(fontsize=7, ncol=4)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kinematic", action="store_true", help="kinematic replay (faster)")
    ap.add_argument("--no-variants", action="store_true", help="skip the method variants")
    ap.add_argument("--figure", type=Path, default=Path("docs/img/positioner_auto.png"))
    args = ap.parse_args()
    mode = "kinematic" if args.kinematic else "physics"
    print(f"cpus {os.cpu_count()}, load average at start {os.getloadavg()[0]:.2f}")
    trajs = {}
    for name, path in CELLS.items():
        cell = load_cell(path)
        load0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        co = coordinate_cell(cell, every_segment=True)
        wall = time.perf_counter() - t0
        rep = co.report
        print(f"\n{name}: optimisation {wall:.2f} s wall (load average {load0:.2f} -> "
              f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores), start: {rep['start']}, "
              f"SLSQP {rep['optimiser']['iterations']} iterations / "
              f"{rep['optimiser']['evaluations']} evaluations, steps "
              + ", ".join(f"{k} {v:.2f}" for k, v in rep["timings_s"].items()))
        for tr in rep.get("transitions", []):
            print(f"  transition {tr['name']}: {tr['reference_duration_s']:.3f} -> "
                  f"{tr['duration_s']:.3f} s, bound by {tr['binding']}")
        paper = simulate(cell, mode=mode)
        auto = simulate(co.cell, mode=mode)
        table(name, row_values(paper), row_values(auto), mode)
        trajs[name] = (paper.trajectory, auto.trajectory)
        if not args.no_variants:
            variants(cell)
    print(f"\nwrote {figure(trajs, args.figure)}")


def variants(cell) -> None:
    """The figures that chose the method: start and singular-value floor."""
    from sewtwin.plan import plan_cell
    from sewtwin.sim.coordinate import _arm, _follow

    arm = _arm(cell)
    print("\n| start | floor | optimiser wall s | cost after | margin rad | sigma_min sewing | "
          "cycle s |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for start in ("own", "grid"):
        t0 = time.perf_counter()
        co = coordinate_cell(cell, every_segment=True, start=start)
        wall = time.perf_counter() - t0
        traj = plan_cell(co.cell)
        Q, _ = _follow(arm, traj.T_world_needle, co.cell.arm.home)
        rep = co.report
        floor = rep["optimiser"]["sigma_floor"]
        print(f"| {start} | {'-' if floor is None else f'{floor:.3f}'} | {wall:.1f} | "
              f"{rep['cost_after']['total']:.3f} | {arm.margins(Q).min():.3f} | "
              f"{arm.sigma_min(Q)[traj.sewing].min():.3f} | {traj.t[-1]:.2f} |")


if __name__ == "__main__":
    main()
