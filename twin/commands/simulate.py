"""``sewtwin simulate``: prove a cell in the PyBullet twin and write the report."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sewtwin.commands import add_positioner_option, positioner_choice

__all__ = ["register", "run"]

_STAGES = ("plan", "ik", "timing", "clearance")


def register(sub) -> None:
    """Add the ``simulate`` subcommand to an argparse subparsers object."""
    p = sub.add_parser(
        "simulate", help="prove a cell in the PyBullet twin: IK, limits, clearance, run, report",
        description="Plan the cell (or read a planned trajectory), solve IK along the whole "
                    "path, check joint speeds and torques (slowing the feed locally where a "
                    "limit binds), check clearances, execute in pybullet (physics at 1 kHz "
                    "or kinematic replay) and write metrics.json and PNG figures. Exit 0 when "
                    "every check passes, 1 when one fails, 2 on bad input. With no CELL, the "
                    "built-in hat cell.")
    p.add_argument("cell", nargs="?", type=Path, help="cell YAML file (default: built-in hat)")
    p.add_argument("--out", "-o", type=Path, default=Path("sewtwin-report"),
                   help="report folder (default: ./sewtwin-report)")
    p.add_argument("--mode", choices=("physics", "kinematic"), default="physics",
                   help="execution: position control with physics at 1 kHz (default) or "
                        "kinematic replay")
    p.add_argument("--trajectory", type=Path, metavar="FILE",
                   help="use this planned trajectory (.csv/.json) instead of planning")
    add_positioner_option(p)
    p.add_argument("--gui", action="store_true", help="open the pybullet GUI (needs a display)")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Simulate, write the report, print the checks. Returns the exit code."""
    from sewtwin.cell import load_cell
    from sewtwin.errors import ConfigError
    from sewtwin.fileio import check_output
    from sewtwin.report import is_report_folder

    if args.trajectory is not None:
        # a trajectory file carries its positioner angles: nothing would choose them
        for flag, given in (("--positioner", args.positioner != "cell"),
                            ("--transition-budget", args.transition_budget is not None)):
            if given:
                raise ConfigError("expected without --trajectory (the trajectory file's "
                                  "positioner angles are run as they are)", field=flag)
    option, budget = positioner_choice(args)
    # before any work: the report folder must be new, empty or an older report, writable,
    # and must not hold the inputs
    check_output(args.out, inputs=[args.cell, args.trajectory], folder=True,
                 replaceable=is_report_folder)
    cell = load_cell(args.cell)
    report = None
    if args.trajectory is not None:
        from sewtwin.trajectory import read_trajectory

        traj = read_trajectory(args.trajectory)
    else:
        from sewtwin.plan import plan_cell
        from sewtwin.sim.coordinate import apply_positioner_option

        cell, report = apply_positioner_option(cell, option, transition_budget_s=budget)
        traj = plan_cell(cell)
    return _simulate_and_report(args, cell, traj, report)


def _simulate_and_report(args, cell, traj, report=None) -> int:
    import numpy as np
    from tqdm import tqdm

    from sewtwin.plan_checks import located
    from sewtwin.report import write_report
    from sewtwin.sim.simulate import simulate

    # one bar step per stage, then one per executed sample (1 kHz)
    n_samples = int(np.floor((traj.t[-1] - traj.t[0]) * 1000 + 1e-9)) + 1
    bar = tqdm(total=len(_STAGES) + n_samples, desc="simulate", unit="step",
               disable=args.quiet, file=sys.stderr, mininterval=0.5)

    def progress(stage: str, n: int) -> None:
        bar.set_postfix_str(f"{args.mode} run" if stage == "run" else f"{stage} done",
                            refresh=False)
        bar.update(n)

    try:
        with located(cell):  # errors about a field of the cell name its line
            result = simulate(cell, traj, mode=args.mode, gui=args.gui, progress=progress)
    finally:
        bar.close()
    if report:
        result.metrics["coordination"] = report
    files = write_report(result, args.out)
    m = result.metrics
    print(f"cell        {cell.name} ({cell.path})")
    print(f"arm         {cell.arm.urdf}, {len(m['arm']['joints'])} joints; mode {args.mode}")
    print(f"nodes       {m['nodes']}, duration {m['duration_s']:.2f} s "
          f"(planned {m['planned_duration_s']:.2f} s)")
    from sewtwin.sim.coordinate import summary_lines

    for line in summary_lines(report):
        print(line)
    for sd in m["timing"]["slowdowns"]:
        print(f"slow-down   {sd['segment']} t={sd['t_start']:.2f}-{sd['t_end']:.2f} s x"
              f"{sd['factor']:.2f}: {sd['joint']} {sd['reason']}")
    for c in result.checks:
        mark = "PASS" if c.passed else "FAIL"
        print(f"{mark}  {c.name:17s} {c.value:.3g} {c.unit} (limit {c.limit:.3g}): {c.detail}")
    print(f"report      {Path(args.out)}/ ({len(files)} files)")
    if not result.passed:
        failed = ", ".join(c.name for c in result.checks if not c.passed)
        print(f"sewtwin simulate: checks failed: {failed}", file=sys.stderr)
        return 1
    return 0

