"""``--transition-budget S``: the grid search's transitions limited to a time budget.

On the tilt-rotate example cell the unbudgeted ``max-min`` motion turns the positioner
further in the transition than a short budget allows; with the budget the grid keeps the
transition's positioner move within what the budget allows at the positioner's speed limit. Bad budgets are one line, exit 2,
nothing written.
"""

from __future__ import annotations

import numpy as np
import pytest

from sewtwin.cell import load_cell
from sewtwin.cli import main
from sewtwin.plan import plan_cell
from sewtwin.sim.coordinate import apply_positioner_option



@pytest.fixture(scope="module")
def tilt():
    from pathlib import Path

    import sewtwin

    # the example cells ship inside the package (twin/ is sewtwin/)
    return load_cell(Path(sewtwin.__file__).parent / "examples" / "tilt_rotate.yaml")


def _transition_move(cell):
    """|theta change| (m,) rad across the one transition, and the plan."""
    traj = plan_cell(cell)
    idx = np.flatnonzero(np.asarray(traj.segment) == "crown-to-brim")
    return np.abs(traj.theta[idx[-1] + 1] - traj.theta[idx[0] - 1]), traj


def test_budget_bounds_the_transition_move(tilt):
    budget = 0.5
    free, _ = apply_positioner_option(tilt, "max-min")
    cell, rep = apply_positioner_option(tilt, "max-min", transition_budget_s=budget)
    assert rep["start"].startswith("grid search")
    vmax = np.asarray(cell.positioner.max_velocity, float)
    # the grid's steps keep within the speed limit on the budget's clock; the fitted spline
    # may cut a grid corner by a fraction of a step
    bound = vmax * budget + 0.05
    move_free, _ = _transition_move(free)
    move, traj = _transition_move(cell)
    assert move_free[0] > bound[0], "the free motion must need more than the budget allows"
    assert np.all(move <= bound), (move, bound)
    # the chosen motion still keeps every positioner limit and sews the same program
    lo, hi = np.asarray(cell.positioner.lower), np.asarray(cell.positioner.upper)
    assert np.all(traj.theta >= lo - 1e-9) and np.all(traj.theta <= hi + 1e-9)
    assert rep["transitions"][0]["limit_ratio"] <= 1.0 + 1e-6


@pytest.mark.parametrize("argv, expected", [
    (["plan", "--transition-budget", "2"], "--transition-budget: expected with --positioner"),
    (["plan", "--positioner", "auto", "--transition-budget", "-1"],
     "--transition-budget: expected a positive, finite number of seconds, got -1.0"),
    (["plan", "--positioner", "max-min", "--transition-budget", "inf"],
     "--transition-budget: expected a positive, finite number of seconds, got inf"),
    (["check", "--positioner", "auto", "--transition-budget", "0"],
     "--transition-budget: expected a positive, finite number of seconds, got 0.0"),
])
def test_bad_budget_is_one_line(argv, expected, tmp_path, capsys):
    out = tmp_path / "plan.csv"
    if argv[0] == "plan":
        argv = argv + ["--out", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and expected in err, err
    assert not out.exists()


def test_untimeable_grid_motion_falls_back_to_auto():
    """The hat with its positioner ranges widened by 0.75 rad: max-min's motion has no timing
    within the limits next to the seams' ends; the default start is used and says why."""
    from dataclasses import replace

    from sewtwin.cell import BUILTIN_HAT

    hat = load_cell(BUILTIN_HAT)
    pos = hat.positioner
    wide = replace(hat, positioner=replace(pos, lower=np.asarray(pos.lower) - 0.75,
                                           upper=np.asarray(pos.upper) + 0.75))
    cell, rep = apply_positioner_option(wide, "max-min")
    assert "the max-min start failed" in rep["start"]
    assert "crown-to-brim" in rep["start"]
    traj = plan_cell(cell)
    lo, hi = np.asarray(cell.positioner.lower), np.asarray(cell.positioner.upper)
    assert np.all(traj.theta >= lo - 1e-9) and np.all(traj.theta <= hi + 1e-9)
    assert rep["transitions"][0]["limit_ratio"] <= 1.0 + 1e-6


@pytest.mark.parametrize("extra, flag", [(["--positioner", "auto"], "--positioner"),
                                         (["--positioner", "max-min", "--transition-budget",
                                           "2"], "--positioner"),
                                         (["--transition-budget", "2"], "--transition-budget")])
def test_positioner_options_refused_with_a_trajectory(extra, flag, tmp_path, capsys):
    """A trajectory file carries its positioner angles: choosing them is refused, before any
    work (the trajectory file need not even exist), and no report is written."""
    out = tmp_path / "report"
    argv = ["simulate", "--trajectory", str(tmp_path / "t.csv"), "--out", str(out)] + extra
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"sewtwin simulate: error: {flag}:"), err
    assert not out.exists()
