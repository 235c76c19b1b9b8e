"""Coordinated motion end to end: the chosen positioner motion proved in the twin.

The hat with ``--positioner auto`` passes every check of the twin and beats the hand-written
schedule where the issue asks; a cell the hand-written schedule cannot sew (the brim alone,
shortened, with the positioner held: the arm leaves its joint limits) is sewn with ``auto``.
Kinematic execution and one small cell keep these tests short; the second example cell,
``max-min`` and the physics runs are bench/bench_coordinate.py's.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from sewtwin.cell import BUILTIN_HAT, load_cell
from sewtwin.errors import ReachabilityError
from sewtwin.plan import make_plan, plan_cell
from sewtwin.sim.coordinate import coordinate_cell
from sewtwin.sim.simulate import simulate


def _sewing_peaks(traj):
    """Largest joint speed and acceleration while sewing, from the twin's joint spline."""
    from sewtwin.sim.feasibility import joint_spline

    sp = joint_spline(traj.t, traj.joints, traj.sewing)
    tt = np.linspace(traj.t[0], traj.t[-1], 20001)
    i = np.clip(np.searchsorted(traj.t, tt, side="right") - 1, 0, len(traj.t) - 2)
    sew = traj.sewing[i] & traj.sewing[i + 1]
    return np.abs(sp(tt[sew], 1)).max(), np.abs(sp(tt[sew], 2)).max()


class _Baseline:
    """The hand-written schedule's figures from the float64 IK alone (its twin run is
    tests/test_sim_run.py's and the bench's)."""

    def __init__(self, cell):
        from sewtwin.sim.coordinate import _arm, _follow
        from sewtwin.sim.posture import posture_metrics

        arm = _arm(cell)
        traj = plan_cell(cell)
        q, solved = _follow(arm, traj.T_world_needle, cell.arm.home)
        assert solved == len(traj)
        self.trajectory = traj.with_joints(q)
        self.metrics = {"duration_s": float(traj.t[-1]),
                        "ik": {"joint_limit_margin_rad": float(arm.margins(q).min())},
                        "posture": posture_metrics(arm.chain, cell.arm.T_flange_needle, q,
                                                   traj.sewing)}


@pytest.fixture(scope="module")
def runs():
    cell = load_cell(BUILTIN_HAT)
    auto = coordinate_cell(cell, every_segment=True)
    return cell, auto, _Baseline(cell), simulate(auto.cell, mode="kinematic")


def _peaks(traj):
    """Largest joint speed and acceleration over the whole program (the twin's spline)."""
    from sewtwin.sim.feasibility import joint_spline

    sp = joint_spline(traj.t, traj.joints, traj.sewing)
    tt = np.linspace(traj.t[0], traj.t[-1], 20001)
    return np.abs(sp(tt, 1)).max(), np.abs(sp(tt, 2)).max()


def test_auto_passes_every_check_and_beats_the_hand_schedule(runs):
    cell, auto, paper, chosen = runs
    failed = [c.name for c in chosen.checks if not c.passed]
    assert not failed, failed
    pm, am = paper.metrics, chosen.metrics
    # cycle time (the retimed transition) and the joint-limit margin
    assert am["duration_s"] <= 0.9 * pm["duration_s"]
    assert am["ik"]["joint_limit_margin_rad"] >= 0.3
    assert am["ik"]["joint_limit_margin_rad"] > 2 * pm["ik"]["joint_limit_margin_rad"]
    # farther from singularities while sewing (2x is not reached: docs/positioner.md)
    assert am["posture"]["sigma_min_sewing"] >= 1.5 * pm["posture"]["sigma_min_sewing"]
    # less arm motion: travel over the program, peak speed and acceleration over the whole
    # program (the retimed transition included) and, by far, while sewing
    assert am["posture"]["joint_travel_total_rad"] < 0.5 * pm["posture"]["joint_travel_total_rad"]
    for a, p in zip(_peaks(chosen.trajectory), _peaks(paper.trajectory)):
        assert a <= p
    for a, p in zip(_sewing_peaks(chosen.trajectory), _sewing_peaks(paper.trajectory)):
        assert a < 0.5 * p
    # the needle on the fabric is the same as planned: exact feed, same checks, same samples
    for name in ("feed", "feed_jacobian", "stitch_length"):
        assert next(c for c in chosen.checks if c.name == name).passed
    ref = make_plan(cell)
    plan = make_plan(auto.cell)
    for i in (0, 2):
        np.testing.assert_array_equal(plan.segments[i].p_pbase, ref.segments[i].p_pbase)
        np.testing.assert_array_equal(plan.segments[i].t, ref.segments[i].t)


def test_chosen_theta_is_c2_and_within_the_positioner_limits(runs):
    cell, auto, _, _ = runs
    plan = make_plan(auto.cell)            # harden's schedule-vs-limit check runs in here
    pos = cell.positioner
    segs = plan.segments
    for a, b in zip(segs[:-1], segs[1:]):
        for o in range(3):
            ea = a.schedule.derivative([a.duration], a.duration, o)[0]
            eb = b.schedule.derivative([0.0], b.duration, o)[0]
            np.testing.assert_allclose(ea, eb, atol=1e-6 * (1 + 10 * o))
    for sp in segs:
        tt = np.linspace(0, sp.duration, 801)
        th = sp.schedule.at(tt, sp.duration)
        assert np.all(th >= pos.lower - 1e-9) and np.all(th <= pos.upper + 1e-9)
        assert np.all(np.abs(sp.schedule.velocity(tt, sp.duration)) <= pos.max_velocity + 1e-9)
        acc = np.abs(sp.schedule.acceleration(tt, sp.duration))
        assert np.all(acc <= pos.acceleration_limits * (1 + 1e-6))


def _brim_only(path: Path, positioner: dict) -> Path:
    """The hat's brim alone, its first 10 points (7.3 s of sewing), with this positioner."""
    d = yaml.safe_load(BUILTIN_HAT.read_text())
    brim = d["segments"][2]
    brim["points_m"] = brim["points_m"][:10]
    brim["key_poses"] = [k for k in brim["key_poses"] if k["point"] < 10]
    brim["positioner"] = positioner
    d["segments"] = [brim]
    path.write_text(yaml.safe_dump(d))
    return path


def test_a_cell_the_hand_schedule_cannot_sew_is_sewn_with_auto(tmp_path):
    """The brim sewn with the positioner held still: the arm alone must go round the cap and
    leaves its joint limits; with auto the positioner turns the cap."""
    held = load_cell(_brim_only(tmp_path / "held.yaml", {"hold_rad": [0, 0]}))
    with pytest.raises(ReachabilityError, match="joint limit"):
        simulate(held, mode="kinematic")
    cell = load_cell(_brim_only(tmp_path / "auto.yaml", {"auto": {}}))
    co = coordinate_cell(cell)
    # the held schedule is no feasible start, so auto searched the grid
    assert co.report["start"] == "grid search"
    r = simulate(co.cell, mode="kinematic")
    failed = [c.name for c in r.checks if not c.passed]
    assert not failed, failed
    assert r.metrics["ik"]["joint_limit_margin_rad"] >= 0.3
    # the needle on the fabric is the held cell's: same samples, same times
    ref, plan = make_plan(held), make_plan(co.cell)
    np.testing.assert_array_equal(plan.segments[0].p_pbase, ref.segments[0].p_pbase)
    np.testing.assert_array_equal(plan.segments[0].t, ref.segments[0].t)
    # and the positioner turned the cap (the held schedule's theta is constant)
    theta = plan_cell(co.cell).theta
    assert np.ptp(theta[:, 0]) > 1.0
