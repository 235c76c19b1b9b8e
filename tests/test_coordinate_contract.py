"""Issue 13's contract on cells written from the docs (README cell table, docs/positioner.md).

Each test writes its own cell (the hat's geometry, other limits, other seams), runs the CLI
in-process and judges the output with an independent oracle: the positioner's limits and its
C2 joins from ``plan.csv`` alone (scipy's CubicSpline through the samples, three-point
differences), the needle's pbase position recomputed from its world pose and theta with the
positioner's DH rows written out here, the fabric normal's angle from ``prefer_normal``.
Bad values of every auto key: one line ``file:line: field: ...``, exit 2, nothing written;
an infeasible auto problem: exit 2 with the segment named, never exit 3.
"""

from __future__ import annotations

import copy
import csv
import math
import subprocess
import sys

import numpy as np
import pytest
import yaml
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from _contract import assert_contract, run_cli, written
from sewtwin.cell import BUILTIN_HAT

HAT = yaml.safe_load(BUILTIN_HAT.read_text())


def _brim(n: int = 10) -> dict:
    """The hat with its brim's first n points as the only seam (a short auto problem)."""
    d = copy.deepcopy(HAT)
    brim = d["segments"][2]
    brim["points_m"] = brim["points_m"][:n]
    brim["key_poses"] = [k for k in brim["key_poses"] if k["point"] < n]
    brim["positioner"] = {"auto": {}}
    d["segments"] = [brim]
    return d


def _write(tmp_path, cell: dict, name: str = "cell.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(cell, sort_keys=False))
    return p


def _read_plan(path) -> dict:
    with open(path) as f:
        rows = list(csv.DictReader(f))
    out = {k: np.array([float(r[k]) for r in rows]) for k in rows[0] if k != "segment"}
    out["segment"] = np.array([r["segment"] for r in rows])
    return out


def _plan_ok(tmp_path, cell: dict, *options, name: str = "cell.yaml") -> dict:
    """Write ``cell`` as ``name``, ``sewtwin plan`` it with ``options`` (exit 0 asserted) and
    read the plan output's columns."""
    path = _write(tmp_path, cell, name)
    out = tmp_path / (path.stem + ".csv")
    rc, err, _ = run_cli(["plan", path, "--out", out, *options])
    assert rc == 0, err
    return _read_plan(out)


def _normal_angle_deg(plan: dict, direction) -> np.ndarray:
    """Angle (n,) deg of the outward fabric normal at the needle (-needle Z, from the plan's
    world quaternions) from a world direction."""
    R = Rotation.from_quat(np.column_stack([plan[k] for k in ("qx", "qy", "qz", "qw")]))
    n_world = -R.as_matrix()[:, :, 2]             # needle Z = -(outward fabric normal)
    return np.degrees(np.arccos(np.clip(n_world @ np.asarray(direction, float), -1, 1)))


def _num(x) -> float:
    return float(eval(x, {"pi": math.pi})) if isinstance(x, str) else float(x)


def _pose(p) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(p["quaternion_xyzw"]).as_matrix()
    T[:3, 3] = p["position_m"]
    return T


def _T_world_pbase(cell: dict, theta) -> np.ndarray:
    """Standard DH (README: paper Table 1), written out: Rz(theta) Tz(d) Tx(a) Rx(alpha)."""
    T = _pose(cell["T_world_temp"])
    for row, th in zip(cell["positioner"]["dh"], theta):
        al, a, d = _num(row["alpha_rad"]), _num(row["a_m"]), _num(row["d_m"])
        th = th + _num(row.get("theta_offset_rad", 0.0))
        ct, st, ca, sa = math.cos(th), math.sin(th), math.cos(al), math.sin(al)
        T = T @ np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st],
                          [0.0, sa, ca, d], [0.0, 0.0, 0.0, 1.0]])
    return T @ (_pose(cell["positioner"]["pbase"]) if "pbase" in cell["positioner"] else np.eye(4))


def _assert_plan_keeps_the_contract(cell: dict, plan: dict) -> None:
    """Positioner limits, C2 and exact feed, judged from plan.csv alone."""
    pos = cell["positioner"]
    m = len(pos["dh"])
    th = np.column_stack([plan[f"theta{j + 1}"] for j in range(m)])
    t = plan["t"]
    lo = np.array([_num(x) for x in pos["lower_rad"]])
    hi = np.array([_num(x) for x in pos["upper_rad"]])
    vmax = np.array([_num(x) for x in pos["max_velocity_rad_per_s"]])
    amax = np.array([_num(x) for x in pos.get("max_acceleration_rad_per_s2", [2.0] * m)])
    assert np.all(th >= lo - 1e-9) and np.all(th <= hi + 1e-9)
    # a spline through the samples (what a controller runs) keeps the speed and acceleration
    sp = CubicSpline(t, th, axis=0)
    tt = np.linspace(t[0], t[-1], 20001)
    assert np.all(np.abs(sp(tt, 1)).max(axis=0) <= vmax * (1 + 1e-3))
    assert np.all(np.abs(sp(tt, 2)).max(axis=0) <= amax * (1 + 1e-3))
    # C2 across every join: three-point accelerations at the samples change little from
    # sample to sample (a speed step between segments would show as ~ |dv| / T)
    h1, h2 = np.diff(t)[:-1, None], np.diff(t)[1:, None]
    a3 = 2 * (h1 * th[2:] - (h1 + h2) * th[1:-1] + h2 * th[:-2]) / (h1 * h2 * (h1 + h2))
    assert np.all(np.abs(a3) <= amax * (1 + 1e-3))
    # the needle in pbase from its world pose and theta (eq. 18 inverted)
    p = np.column_stack([plan["px"], plan["py"], plan["pz"]])
    for i in range(0, len(t), 7):
        pw = np.array([plan["x"][i], plan["y"][i], plan["z"][i], 1.0])
        np.testing.assert_allclose((np.linalg.inv(_T_world_pbase(cell, th[i])) @ pw)[:3], p[i],
                                   atol=1e-9)
    # the feed relative to the fabric is V: chords between sewing samples of one seam
    V = _num(cell["process"]["stitch_length_m"]) * _num(cell["process"]["needle_rate_per_min"]) / 60
    sew, seg = plan["sewing"].astype(bool), plan["segment"]
    both = sew[1:] & sew[:-1] & (seg[1:] == seg[:-1]) & (np.diff(t) > 0.05)
    chord = np.linalg.norm(np.diff(p, axis=0), axis=1) / np.diff(t)
    assert np.abs(chord[both] / V - 1).max() < 2e-3           # chord vs arc on a 3 mm step
    np.testing.assert_allclose(plan["feed"][sew], V, rtol=1e-9)


# --------------------------------------------------------------------------- bad values
def _seg(i, **kw):
    def f(d):
        d["segments"][i].update(kw)
    return f


def _auto0(**kw):
    return _seg(0, positioner={"auto": kw})


BAD = {
    "auto is a number": (_seg(0, positioner={"auto": 3}), "segments[0].positioner.auto"),
    "auto unknown key": (_auto0(bogus=1), "segments[0].positioner.auto.bogus"),
    "prefer_normal 2 numbers": (_auto0(prefer_normal=[0, 1]),
                                "segments[0].positioner.auto.prefer_normal"),
    "prefer_normal zero": (_auto0(prefer_normal=[0, 0, 0]),
                           "segments[0].positioner.auto.prefer_normal"),
    "prefer_normal text": (_auto0(prefer_normal=[0, "up", 1]),
                           "segments[0].positioner.auto.prefer_normal[1]"),
    "cone negative": (_auto0(prefer_normal=[0, 0, 1], cone_deg=-5),
                      "segments[0].positioner.auto.cone_deg"),
    "cone 180": (_auto0(prefer_normal=[0, 0, 1], cone_deg=180),
                 "segments[0].positioner.auto.cone_deg"),
    "margin zero": (_auto0(margin_rad=0), "segments[0].positioner.auto.margin_rad"),
    "margin text": (_auto0(margin_rad="wide"), "segments[0].positioner.auto.margin_rad"),
    "weight negative": (_auto0(weights={"limits": -1}),
                        "segments[0].positioner.auto.weights.limits"),
    "weight unknown": (_auto0(weights={"posture": 1}),
                       "segments[0].positioner.auto.weights.posture"),
    "weights a list": (_auto0(weights=[1, 2]), "segments[0].positioner.auto.weights"),
    "duration text": (_seg(1, duration_s="fast"), "segments[1].duration_s"),
    "duration negative": (_seg(1, duration_s=-1.0), "segments[1].duration_s"),
    "positioner acceleration count": (
        lambda d: d["positioner"].update(max_acceleration_rad_per_s2=[1.0]),
        "positioner.max_acceleration_rad_per_s2"),
    "positioner acceleration zero": (
        lambda d: d["positioner"].update(max_acceleration_rad_per_s2=[0.0, 1.0]),
        "positioner.max_acceleration_rad_per_s2[0]"),
    "arm acceleration negative": (
        lambda d: d["arm"].update(max_acceleration_rad_per_s2=-1.0),
        "arm.max_acceleration_rad_per_s2"),
    "arm acceleration count": (
        lambda d: d["arm"].update(max_acceleration_rad_per_s2=[1.0, 2.0]),
        "arm.max_acceleration_rad_per_s2"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_a_bad_auto_value_is_one_line_exit_2_and_nothing_written(tmp_path, case):
    mutate, field = BAD[case]
    d = copy.deepcopy(HAT)
    mutate(d)
    cell = _write(tmp_path, d)
    rc, err, _ = run_cli(["plan", cell, "--out", tmp_path / "plan.csv", "--positioner", "auto"])
    line = assert_contract(rc, err, command="plan", files=[cell])
    assert line is not None and f": {field}: " in line, line
    assert written(tmp_path, keep=[cell.name]) == set()


@pytest.mark.parametrize("command", ["plan", "check", "simulate"])
def test_a_bad_positioner_option_is_exit_2(tmp_path, command):
    out = tmp_path / "out.csv"
    r = subprocess.run([sys.executable, "-c", "import sys; from sewtwin.cli import main; "
                        "sys.exit(main(sys.argv[1:]))", command, "--positioner", "automatic",
                        "--out", str(out)], capture_output=True, text=True, timeout=120)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "--positioner" in lines[0], r.stderr
    assert not out.exists()


# --------------------------------------------------------------------------- infeasible
@pytest.mark.parametrize("width", [0.6, 0.2])
def test_an_infeasible_auto_problem_names_its_segment_never_exit_3(tmp_path, width):
    """A positioner range too narrow to turn the brim under the needle: the arm alone cannot
    go round it. Exit 2, one line with file, line, segment and node; nothing written. (The
    0.2 rad range is narrower than one grid step: it was an exit 3.)"""
    d = _brim()
    d["positioner"]["lower_rad"] = [-width / 2, -1.75]
    d["positioner"]["upper_rad"] = [width / 2, 1.75]
    cell = _write(tmp_path, d)
    rc, err, _ = run_cli(["plan", cell, "--out", tmp_path / "plan.csv"])
    line = assert_contract(rc, err, command="plan", files=[cell])
    assert "segments[0]" in line and "'brim'" in line and "node" in line, line
    assert written(tmp_path, keep=[cell.name]) == set()


# --------------------------------------------------------------------------- outputs
def test_auto_on_the_hat_keeps_the_positioner_limits_in_the_plan_output(tmp_path):
    """The retimed transition's samples too: a spline through them passed theta1's 2 rad/s^2
    by 8 % while the schedule itself kept it."""
    plan = _plan_ok(tmp_path, copy.deepcopy(HAT), "--positioner", "auto")
    _assert_plan_keeps_the_contract(HAT, plan)


def test_auto_seam_after_a_blend_and_a_slow_positioner(tmp_path):
    """Only the brim auto (after the hat's blend_rad transition), the positioner slower than
    the hat's and with an acceleration limit: the brim starts where the blend ends and the
    plan output keeps the limits."""
    d = copy.deepcopy(HAT)
    d["segments"][2]["positioner"] = {"auto": {"margin_rad": 0.4}}
    d["positioner"]["max_velocity_rad_per_s"] = [0.6, 0.6]
    d["positioner"]["max_acceleration_rad_per_s2"] = [0.8, 0.8]
    plan = _plan_ok(tmp_path, d)
    _assert_plan_keeps_the_contract(d, plan)
    brim = np.flatnonzero(plan["segment"] == "brim")
    np.testing.assert_allclose([plan["theta1"][brim[0]], plan["theta2"][brim[0]]], [0, 0],
                               atol=1e-9)


@pytest.mark.parametrize("cone_deg", [5.0, 12.0])
def test_prefer_normal_is_held_within_its_cone_where_the_arm_allows(tmp_path, cone_deg):
    """The brim's fabric normal (horizontal on the band) kept within cone_deg of world -x:
    the arm can sew it there (the positioner turns the cap under the needle)."""
    d = _brim()
    d["segments"][0]["positioner"] = {"auto": {"prefer_normal": [-1, 0, 0],
                                               "cone_deg": cone_deg}}
    plan = _plan_ok(tmp_path, d)
    alpha = _normal_angle_deg(plan, [-1.0, 0.0, 0.0])
    assert alpha[plan["sewing"].astype(bool)].max() <= cone_deg
    # and without the preference the normal wanders well outside that cone
    d["segments"][0]["positioner"] = {"auto": {}}
    plan = _plan_ok(tmp_path, d, name="free.yaml")
    alpha = _normal_angle_deg(plan, [-1.0, 0.0, 0.0])
    assert alpha[plan["sewing"].astype(bool)].max() > cone_deg + 5


def test_two_auto_seams_back_to_back_join_c2(tmp_path):
    """The brim split into two seams sharing a point, both auto: theta, theta' and theta''
    equal at the join (the plan output's samples, three-point differences)."""
    d = copy.deepcopy(HAT)
    b = d["segments"][2]
    a1, a2 = copy.deepcopy(b), copy.deepcopy(b)
    a1.update(name="brim-a", points_m=b["points_m"][:8], key_poses={"every_m": 0.02},
              positioner={"auto": {}})
    a2.update(name="brim-b", points_m=b["points_m"][7:], key_poses={"every_m": 0.02},
              positioner={"auto": {"margin_rad": 0.3}})
    d["segments"] = [a1, a2]
    plan = _plan_ok(tmp_path, d)
    _assert_plan_keeps_the_contract(d, plan)


def test_a_three_joint_positioner_auto_seam(tmp_path):
    """A rotate / rotate / tilt positioner under the hat's brim: the 1400-state grid held no
    state the arm reaches at some stage ("no positioner angle on the grid"); the finer retry
    finds a motion, and the plan output keeps the contract."""
    d = _brim(14)
    d["positioner"] = {
        "dh": [{"alpha_rad": 0.0, "a_m": 0.0, "d_m": 0.05, "theta_offset_rad": 0.0},
               {"alpha_rad": "-pi/2", "a_m": 0.0, "d_m": 0.05, "theta_offset_rad": 0.0},
               {"alpha_rad": "pi/2", "a_m": 0.0, "d_m": 0.0, "theta_offset_rad": 0.0}],
        "lower_rad": [-3.0, -6.5, -1.75], "upper_rad": [3.0, 6.5, 1.75],
        "max_velocity_rad_per_s": [0.5, 1.0, 1.0]}
    plan = _plan_ok(tmp_path, d)
    _assert_plan_keeps_the_contract(d, plan)


def test_a_slow_positioner_keeps_its_node_to_node_speeds(tmp_path):
    """Positioner at 0.5 / 0.4 rad/s, 0.6 / 0.5 rad/s^2 under the hat, `--positioner auto`:
    the brim's theta1 runs at its speed limit. The twin checks speeds node to node strictly;
    SLSQP's 1e-6 on the limit read as past it and the twin slowed the seam (its feed check
    then failed where the slow-down began). Chord speeds of plan.csv within the limits."""
    d = copy.deepcopy(HAT)
    d["positioner"]["max_velocity_rad_per_s"] = [0.5, 0.4]
    d["positioner"]["max_acceleration_rad_per_s2"] = [0.6, 0.5]
    plan = _plan_ok(tmp_path, d, "--positioner", "auto")
    th = np.column_stack([plan["theta1"], plan["theta2"]])
    chord = np.abs(np.diff(th, axis=0)) / np.diff(plan["t"])[:, None]
    assert np.all(chord <= np.array([0.5, 0.4]))
    assert chord[:, 0].max() > 0.49                 # the limit binds: the test can fail


def test_a_redundant_arm_plans_with_auto(tmp_path):
    """pybullet_data's KUKA iiwa (7 joints) under the hat, `--positioner auto`: least-norm IK
    alone let joint 1 drift past its limit along the brim, so the cell's own schedule was no
    start and the grid found no state ("no positioner angle on the grid keeps node 90")."""
    d = copy.deepcopy(HAT)
    d["arm"] = {"urdf": "pybullet_data:kuka_iiwa/model.urdf",
                "base": {"position_m": [0.1, 0.2, 0.2], "quaternion_xyzw": [0, 0, 0, 1]},
                "flange_link": "lbr_iiwa_link_7",
                "tool": {"position_m": [0, 0, 0.2], "quaternion_xyzw": [0, 0, 0, 1]}}
    plan = _plan_ok(tmp_path, d, "--positioner", "auto")
    _assert_plan_keeps_the_contract(d, plan)
