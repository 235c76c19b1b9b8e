"""``sewtwin plan``: plan a cell's seams into a trajectory file."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sewtwin.commands import add_positioner_option, positioner_choice
from sewtwin.errors import ConfigError

__all__ = ["register", "run"]


def register(sub) -> None:
    """Add the ``plan`` subcommand to an argparse subparsers object."""
    p = sub.add_parser(
        "plan", help="plan the seams of a cell into a trajectory (CSV or JSON)",
        description="Fit the seams, sample them at constant feed, orient the needle, run the "
                    "positioner schedule and write the trajectory (design.md's format). With "
                    "no CELL, the built-in hat cell.")
    p.add_argument("cell", nargs="?", type=Path, help="cell YAML file (default: built-in hat)")
    p.add_argument("--out", "-o", type=Path, required=True,
                   help="trajectory file to write: .csv or .json")
    p.add_argument("--feed-method", choices=("exact", "taylor1", "taylor2"),
                   help="feed sampling (default: the cell's process.feed_method)")
    p.add_argument("--orientation", choices=("slerp", "spline"),
                   help="orientation between key poses (default: the cell's)")
    p.add_argument("--compare", action="store_true",
                   help="also print every feed method and orientation side by side")
    p.add_argument("--plot", type=Path, metavar="DIR",
                   help="write PNG figures (feed methods, orientation methods, path) to DIR")
    p.add_argument("--joints", action="store_true",
                   help="solve IK in the twin and add q1..qN (rad) to the file")
    add_positioner_option(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Plan and write; print a summary. Returns the exit code."""
    from sewtwin.cell import load_cell
    from sewtwin.plan import make_plan

    from sewtwin.fileio import check_output

    out = Path(args.out)
    if out.suffix.lower() not in (".csv", ".json"):
        raise ConfigError("expected an output file ending in .csv or .json", file=out,
                          field="--out")
    option, budget = positioner_choice(args)
    # before any work: the output must be writable and must not replace the cell
    check_output(out, inputs=[args.cell])
    if args.plot:
        check_output(args.plot, inputs=[args.cell], folder=True,
                     replaceable=lambda p: True, field="--plot")  # figures go beside others
    cell = load_cell(args.cell)
    from sewtwin.sim.coordinate import apply_positioner_option, summary_lines

    cell, report = apply_positioner_option(cell, option, transition_budget_s=budget)
    plan = make_plan(cell, feed_method=args.feed_method, orientation=args.orientation)
    traj = plan.trajectory
    if args.joints:
        from sewtwin.plan_checks import located
        from sewtwin.sim.ik import solve_trajectory  # pybullet only when asked for

        with located(cell):  # errors about a field of the cell name its line
            traj = solve_trajectory(cell, traj)
    traj.write(out)
    s = plan.summary()
    print(f"cell          {cell.name} ({cell.path})")
    print(f"methods       fit={cell.process.fit} feed={traj.meta['feed_method']} "
          f"orientation={traj.meta['orientation']}")
    print(f"samples       {s['samples']}  (T = {cell.process.T:g} s)")
    print(f"duration      {s['duration_s']:.4f} s")
    print(f"path length   {s['path_length_m']:.6f} m  (sewn {s['sewn_length_m']:.6f} m)")
    print(f"max feed err  {s['max_feed_error']:.3e}  (max |dS - V T| / (V T), sewing)")
    print(f"max drift     {s['max_drift_m']:.3e} m")
    print(f"fit residual  {s['max_fit_residual_m']:.3e} m  (max at the calibrated points)")
    for line in summary_lines(report):
        print(line)
    for seg in s["segments"]:
        if seg["kind"] == "sew":
            print(f"  {seg['name']:<14} sew         {seg['samples']:4d} samples "
                  f"{seg['duration_s']:8.3f} s {seg['length_m']:.6f} m  "
                  f"feed err {seg['max_rel_step_error']:.2e}  fit {seg['fit_max_residual_m']:.2e} m")
        else:
            print(f"  {seg['name']:<14} transition  {seg['samples']:4d} samples "
                  f"{seg['duration_s']:8.3f} s {seg['length_m']:.6f} m  "
                  f"max speed {seg['max_speed_m_per_s']:.4f} m/s")
    if args.compare:
        _compare(cell)
    if args.plot:
        from sewtwin.plan_plots import plot_feed_methods, plot_orientation_methods, plot_plan

        args.plot.mkdir(parents=True, exist_ok=True)
        for f in (plot_plan(plan, args.plot), plot_feed_methods(cell, args.plot),
                  plot_orientation_methods(cell, args.plot)):
            print(f"wrote {f}")
    print(f"wrote {out}")
    sys.stdout.flush()
    return 0


def _compare(cell) -> None:
    """Print the paper's methods beside the corrected ones on this cell."""
    from sewtwin.plan import make_plan

    print("compare (sewing segments; step error and drift from Gauss-Legendre arc length):")
    print(f"  {'feed':<8} {'orient':<7} {'samples':>7} {'max |dS-VT|/VT':>15} {'drift m':>10} "
          f"{'chord err':>10} {'omega jump':>10}")
    for feed in ("exact", "taylor1", "taylor2"):
        for orient in ("slerp", "spline"):
            s = make_plan(cell, feed_method=feed, orientation=orient).summary()
            sew = [g for g in s["segments"] if g["kind"] == "sew"]
            print(f"  {feed:<8} {orient:<7} {s['samples']:7d} {s['max_feed_error']:15.3e} "
                  f"{s['max_drift_m']:10.2e} "
                  f"{max(g['max_rel_chord_error'] for g in sew):10.2e} "
                  f"{max(g['max_omega_jump'] for g in sew):10.2e}")
    floor = max(g["chord_error_floor"] for g in s["segments"] if g["kind"] == "sew")
    print(f"  chord error floor kappa^2 (V T)^2 / 24 = {floor:.2e}; omega jump = max "
          f"|w(s_k+) - w(s_k-)| / mean |w| at interior key poses")
