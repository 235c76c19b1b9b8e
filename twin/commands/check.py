"""``sewtwin check``: plan a cell and check reach and joint limits quickly, no execution."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from sewtwin.commands import add_positioner_option, positioner_choice, positive_seconds

__all__ = ["register", "run"]


def register(sub) -> None:
    """Add the ``check`` subcommand to an argparse subparsers object."""
    p = sub.add_parser(
        "check", help="plan a cell and check reach and joint limits at the key poses and a "
                      "thinned set of nodes (seconds, no execution)",
        description="Load and plan the cell, then solve IK at every key pose, every "
                    "segment's ends and one node every --every seconds, and check the arm's "
                    "and the positioner's joint limits. Every problem is printed on one line "
                    "with its node, segment, time, joint and amount (mm out of reach, rad past "
                    "a limit, distance to the nearest singularity). Exit 0 when there is "
                    "none, 1 when there are problems, 2 on bad input. With no CELL, the "
                    "built-in hat cell.")
    p.add_argument("cell", nargs="?", type=Path, help="cell YAML file (default: built-in hat)")
    p.add_argument("--plot", type=Path, metavar="DIR",
                   help="draw the template, seams, key-pose frames and positioner into "
                        "DIR/check_cell.png")
    p.add_argument("--every", type=float, default=None, metavar="S",
                   help="spacing of the checked nodes between key poses, s (default 0.5)")
    add_positioner_option(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Check the cell, print the problems. Returns the exit code."""
    from sewtwin.cell import load_cell
    from sewtwin.errors import ConfigError
    from sewtwin.sim.check import CHECK_EVERY_S, check_cell

    t0 = time.perf_counter()
    positive_seconds(args.every, "--every")
    every = CHECK_EVERY_S if args.every is None else args.every
    option, budget = positioner_choice(args)
    if args.plot is not None:
        from sewtwin.fileio import check_output

        check_output(args.plot, inputs=[args.cell], folder=True,
                     replaceable=lambda p: True, field="--plot")  # figures go beside others
    cell = load_cell(args.cell)
    from sewtwin.sim.coordinate import apply_positioner_option, summary_lines

    cell, report = apply_positioner_option(cell, option, transition_budget_s=budget)
    res = check_cell(cell, every_s=every)
    traj = res.plan.trajectory
    print(f"cell        {cell.name} ({cell.path})")
    print(f"plan        {len(traj)} nodes, {traj.t[-1] - traj.t[0]:.2f} s, "
          f"{len(res.plan.segments)} segments")
    for line in summary_lines(report):
        print(line)
    print(f"checked     {len(res.nodes)} nodes ({len(res.key_nodes)} at key poses, one every "
          f"{every:g} s, segment ends) with {cell.arm.urdf}")
    for p in res.problems:
        print(f"PROBLEM     {p.message}")
    if args.plot is not None:
        from sewtwin.check_plots import plot_check

        try:
            print(f"figure      {plot_check(res, cell, args.plot)}")
        except OSError as e:
            raise ConfigError(f"cannot write the figure into {str(args.plot)!r}: "
                              f"{e.strerror or e}", field="--plot") from None
    dt = time.perf_counter() - t0
    if res.problems:
        print(f"sewtwin check: {len(res.problems)} problem(s) ({dt:.2f} s)", file=sys.stderr)
        return 1
    sd, sn = res.singular
    print(f"OK          reach and joint limits at every checked node; smallest arm joint "
          f"margin {res.limit_margin:.4f} rad; nearest singularity {sd:.3g} rad away "
          f"(node {sn}) ({dt:.2f} s)")
    return 0
