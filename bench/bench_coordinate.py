"""Coordinated motion: the hand-written (paper's) positioner schedule against ``auto``.

For the built-in hat cell and the tilt-rotate example cell, prints the README's
"Coordinated motion" table: cycle time, smallest joint-limit margin, smallest singular value
of the arm's Jacobian while sewing, arm joint travel, peak joint speed and acceleration
(whole program and while sewing), the needle-feed checks, and how many of the twin's checks
pass, each from ``sewtwin.sim.simulate`` (physics at 1 kHz unless ``--kinematic``). Then the
optimiser's own figures: wall time (with the machine's load average), the start it used, and
the third column ``max-min`` (the grid search's start with its singular-value floor: what
``--positioner max-min`` does), and a fourth, ``max-min`` with ``--transition-budget S``
(``--budget``, default 2.0 s). Writes the figure of theta(t) beside the paper's to
``--figure`` (default docs/img/positioner_auto.png).

Last, per cell, issue 13's targets: each figure of auto (then of the budgeted max-min)
against the paper's, its ratio, what the issue asks and whether it is met (and the
optimisation's CPU time against 5 s).

    python bench/bench_coordinate.py [--kinematic] [--figure PATH] [--cells hat tilt_rotate] [--budget S]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from sewtwin.cell import load_cell
from sewtwin.sim.coordinate import coordinate_cell
from sewtwin.sim.simulate import simulate

from _coordbench import CELLS, peaks, save_figure  # bench/ is the script's folder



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


def table(name: str, cols: dict, mode: str) -> None:
    """Markdown table: one column per schedule, ratios against the first."""
    names = list(cols)
    ref = cols[names[0]]
    print(f"\n### {name} ({mode}; `python bench/bench_coordinate.py`)")
    print("| figure | " + " | ".join(names) + " |")
    print("| --- |" + " --- |" * len(names))

    def line(label, key, fmt, unit=""):
        cells = [f"{ref[key]:{fmt}}{unit}"] + [f"{c[key]:{fmt}}{unit} ({c[key] / ref[key]:.3g}x)"
                                               for c in list(cols.values())[1:]]
        print(f"| {label} | " + " | ".join(cells) + " |")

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
        print(f"| {label} | " + " | ".join(f"{c[key]:.2e}" for c in cols.values()) + " |")
    print("| twin checks passed | " + " | ".join(f"{c['passed']}/{c['total']}"
                                                for c in cols.values()) + " |")


#: Issue 13's targets for auto against the paper's schedule: (label, key, bound on the
#: ratio auto / paper, "<=" or ">="); the joint-limit margin is also asked >= 0.3 rad.
TARGETS = (("cycle time", "cycle", 0.9, "<="),
           ("smallest joint-limit margin", "margin", None, ">="),
           ("smallest singular value of J, sewing", "sigma", 2.0, ">="),
           ("arm joint travel", "travel", 1.0, "<="),
           ("peak joint speed, whole program", "qd", 1.0, "<="),
           ("peak joint acceleration, whole program", "qdd", 1.0, "<="))
MARGIN_TARGET_RAD = 0.3
CPU_TARGET_S = 5.0


def targets(name: str, paper: dict, auto: dict, cpu: float, column: str = "auto") -> None:
    """Each of issue 13's targets: the paper's figure, auto's (or ``column``'s), their ratio,
    met or not."""
    print(f"\n### {name}: issue 13's targets, {column} against the paper's schedule")
    print(f"| target | paper's schedule | {column} | {column} / paper | asked | met |")
    print("| --- | --- | --- | --- | --- | --- |")
    for label, key, bound, sense in TARGETS:
        p, a = float(paper[key]), float(auto[key])
        ratio = a / p
        if bound is None:
            asked, ok = f">= {MARGIN_TARGET_RAD} rad", a >= MARGIN_TARGET_RAD
        else:
            asked = f"{sense} {bound:g}x ({bound * p:.4g})"
            ok = ratio <= bound + 1e-12 if sense == "<=" else ratio >= bound - 1e-12
        print(f"| {label} | {p:.4g} | {a:.4g} | {ratio:.3f} | {asked} | "
              f"{'met' if ok else 'NOT met'} |")
    print(f"| optimisation CPU time ({column}) | - | {cpu:.2f} s | - | < {CPU_TARGET_S:g} s | "
          f"{'met' if cpu < CPU_TARGET_S else 'NOT met'} |")
    print(f"| twin checks passed | {paper['passed']}/{paper['total']} | "
          f"{auto['passed']}/{auto['total']} | - | all | "
          f"{'met' if auto['passed'] == auto['total'] else 'NOT met'} |")


def figure(results: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(results), 1, figsize=(9, 3.3 * len(results)), squeeze=False)
    for ax, (name, (paper, auto, maxmin)) in zip(axes[:, 0], results.items()):
        for traj, style, label in ((paper, "--", "paper"), (auto, "-", "auto"),
                                   (maxmin, ":", "max-min")):
            for j in range(traj.theta.shape[1]):
                ax.plot(traj.t, traj.theta[:, j], style, color=f"C{j}",
                        label=f"theta{j + 1} {label}")
            tr = ~traj.sewing
            if tr.any() and label == "auto":
                ax.axvspan(traj.t[tr][0], traj.t[tr][-1], color="0.88", zorder=0)
        ax.set_title(f"{name}: positioner joints, the paper's schedule (dashed), auto (solid) "
                     f"and max-min (dotted); auto's transition shaded", fontsize=9)
        ax.set_xlabel("t (s)")
        ax.set_ylabel("rad")
        ax.legend(fontsize=7, ncol=4)
    fig.tight_layout()
    return save_figure(fig, path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kinematic", action="store_true", help="kinematic replay (faster)")
    ap.add_argument("--figure", type=Path, default=Path("docs/img/positioner_auto.png"))
    ap.add_argument("--cells", nargs="*", choices=list(CELLS), default=list(CELLS),
                    help="cells to run (default both)")
    ap.add_argument("--budget", type=float, default=2.0, metavar="S",
                    help="transition budget of the fourth column, max-min with "
                         "--transition-budget S (default 2.0 s)")
    args = ap.parse_args()
    budget_label = f"max-min, budget {args.budget:g} s"
    mode = "kinematic" if args.kinematic else "physics"
    print(f"cpus {os.cpu_count()}, load average at start {os.getloadavg()[0]:.2f}")
    trajs = {}
    for name in args.cells:
        cell = load_cell(CELLS[name])
        resolved = {}
        cpu_s = {}
        for label, start, budget in (("auto", "auto", None), ("max-min", "max-min", None),
                                     (budget_label, "max-min", args.budget)):
            load0 = os.getloadavg()[0]
            t0, c0 = time.perf_counter(), time.process_time()
            co = coordinate_cell(cell, every_segment=True, start=start,
                                 transition_budget_s=budget)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            cpu_s[label] = cpu
            rep = co.report
            print(f"\n{name} {label}: optimisation {wall:.2f} s wall, {cpu:.2f} s CPU (load "
                  f"average {load0:.2f} -> {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores), "
                  f"start: {rep['start']}, SLSQP {rep['optimiser']['iterations']} iterations / "
                  f"{rep['optimiser']['evaluations']} evaluations, floor "
                  f"{rep['optimiser']['sigma_floor']}, cost after "
                  f"{rep['cost_after']['total']:.3f}; steps "
                  + ", ".join(f"{k} {v:.2f}" for k, v in rep["timings_s"].items()))
            for tr in rep.get("transitions", []):
                print(f"  transition {tr['name']}: {tr['reference_duration_s']:.3f} -> "
                      f"{tr['duration_s']:.3f} s, bound by {tr['binding']}")
            resolved[label] = co.cell
        runs = {"paper's schedule": simulate(cell, mode=mode)}
        for label, c in resolved.items():
            runs[label] = simulate(c, mode=mode)
        values = {k: row_values(r) for k, r in runs.items()}
        table(name, values, mode)
        targets(name, values["paper's schedule"], values["auto"], cpu_s["auto"])
        targets(name, values["paper's schedule"], values[budget_label], cpu_s[budget_label],
                budget_label)
        trajs[name] = (runs["paper's schedule"].trajectory, runs["auto"].trajectory,
                       runs["max-min"].trajectory)
    print(f"\nwrote {figure(trajs, args.figure)}")


if __name__ == "__main__":
    main()
