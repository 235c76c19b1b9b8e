"""Positioner schedules from 'previous', jump messages, the needle's angular velocity at the
seam/transition junctions (issue 10 fix 1), and the needle orientation in pbase in the
trajectory file (fix 6)."""

from __future__ import annotations

import copy
import re

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from sewtwin.examples.mesh_cells import mesh_cell
from sewtwin.cell import BUILTIN_HAT, format_angles, load_cell
from sewtwin.errors import ConfigError, PlanningError
from sewtwin.path.orientation import KeyPoseInterpolator
from sewtwin.plan import make_plan
from sewtwin.trajectory import read_trajectory


def _hat():
    return yaml.safe_load(BUILTIN_HAT.read_text())


def _write(tmp_path, d, name="cell.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(d, sort_keys=False))
    return p


def _five_segment_hat(tmp_path):
    """The hat with the brim sewn while joint 1 turns, then a transition and a third seam
    that both start from 'previous' (the issue's shape: a seam sewn while the positioner
    turns followed by a transition)."""
    d = _hat()
    brim = d["segments"][2]
    third = copy.deepcopy(d["segments"][0])
    third["name"] = "crown-again"
    third["positioner"] = {"velocity": {"start_rad": "previous", "rate_rad_per_s": [0.0, 0.1]}}
    d["segments"] += [
        {"name": "brim-to-crown", "kind": "transition", "duration_s": 5.0,
         "positioner": {"blend_rad": {"from": "previous", "to": [2.6, -1.2]}}},
        third,
    ]
    assert brim["positioner"]["velocity"]["rate_rad_per_s"]
    return _write(tmp_path, d)


def test_previous_starts_where_the_previous_segment_ends(tmp_path):
    plan = make_plan(load_cell(_five_segment_hat(tmp_path)))
    segs = plan.segments
    for a, b in zip(segs[:-1], segs[1:]):
        start = b.schedule.at([0.0], b.duration)[0]
        assert np.abs(a.schedule.end(a.duration) - start).max() <= 1e-12
    # the brim's velocity schedule ends at start + rate * its own duration (from the fit)
    brim = segs[2]
    rate = brim.schedule.rate
    assert np.allclose(brim.schedule.end(brim.duration), brim.theta[0] + rate * brim.duration,
                       atol=1e-15)
    assert np.allclose(segs[3].schedule.theta_a, brim.theta[0] + rate * brim.duration,
                       atol=1e-12)


def test_hold_from_previous(tmp_path):
    d = _hat()
    d["segments"][2]["positioner"] = {"hold_rad": "previous"}
    plan = make_plan(load_cell(_write(tmp_path, d)))
    assert np.array_equal(plan.segments[2].theta, np.tile([0.0, 0.0], (len(plan.segments[2].t), 1)))


def test_previous_in_the_first_segment_is_refused(tmp_path):
    d = _hat()
    d["segments"][0]["positioner"] = {"hold_rad": "previous"}
    with pytest.raises(ConfigError) as ei:
        load_cell(_write(tmp_path, d))
    assert ei.value.field == "segments[0].positioner" and ei.value.line is not None


def test_bad_previous_word(tmp_path):
    d = _hat()
    d["segments"][2]["positioner"]["velocity"]["start_rad"] = "prev"
    with pytest.raises(ConfigError, match="'previous'") as ei:
        load_cell(_write(tmp_path, d))
    assert ei.value.field == "segments[2].positioner.velocity.start_rad"


def test_jump_message_prints_angles_to_the_checks_precision(tmp_path):
    """The issue's "starts at [1.570796, 6.598744] rad but ... ends at [1.570796, 6.598744]":
    a 3e-7 rad jump must show in the numbers."""
    d = _hat()
    d["segments"].append({"name": "t2", "kind": "transition",
                          "positioner": {"hold_rad": [0.0, 0.0]}})
    d["segments"].append(copy.deepcopy(d["segments"][0]) | {"name": "again"})
    d["segments"][-1]["positioner"] = {"hold_rad": [0.0, 0.0]}
    plan_end = make_plan(load_cell(BUILTIN_HAT)).segments[2]
    end = plan_end.schedule.end(plan_end.duration)
    d["segments"][-2]["positioner"] = {"hold_rad": [float(end[0]) + 3e-7, float(end[1])]}
    d["segments"][-1]["positioner"] = copy.deepcopy(d["segments"][-2]["positioner"])
    with pytest.raises(PlanningError) as ei:
        make_plan(load_cell(_write(tmp_path, d)))
    msg = ei.value.message
    starts, ends = re.findall(r"\[([^\]]+)\]", msg)[:2]
    assert starts != ends, msg
    assert "off by 3e-07 rad" in msg and "tolerance 1e-09 rad" in msg and "'previous'" in msg
    assert format_angles([1.0]) == "[1.0000000000]"


def _omega_fd(R_fn, t0, side, h=1e-6):
    """One-sided second-order angular velocity (spatial) of a rotation-valued function."""
    if side > 0:
        ts = np.array([t0, t0 + h, t0 + 2 * h])
        c = (-3.0, 4.0, -1.0)
    else:
        ts = np.array([t0 - 2 * h, t0 - h, t0])
        c = (1.0, -4.0, 3.0)
    R = R_fn(ts)
    r = (R * R[1].inv()).as_rotvec()
    return (c[0] * r[0] + c[1] * r[1] + c[2] * r[2]) / (2 * h)


def _ulp_seam_cell(tmp_path):
    """A seam whose sampled length comes out one ulp longer than its last key's arc length
    (about 1 seam in 20 does), sewn while joint 1 turns, then a transition."""
    from sewtwin.path.fit import fit_curve

    rng = np.random.default_rng(1234)
    for _ in range(200):
        pts = np.cumsum(rng.normal(0, 0.03, (10, 3)), axis=0)
        c = fit_curve(pts, 5, "interpolate", "centripetal").curve
        if c.cumulative_arc_length(np.array([1.0]))[0] < c.length:
            break
    else:
        raise AssertionError("no such seam found")
    d = _hat()
    q = Rotation.from_rotvec(rng.normal(0, 0.5, (3, 3))).as_quat()
    d["segments"] = [
        {"name": "walk", "kind": "sew", "points_m": pts.tolist(),
         "positioner": {"velocity": {"start_rad": [0.0, 0.0], "rate_rad_per_s": [0.1, 0.0]}},
         "key_poses": [{"point": k, "quaternion_xyzw": qk.tolist()}
                       for k, qk in zip((0, 4, 9), q)]},
        {"name": "hop", "kind": "transition", "duration_s": 6.0,
         "positioner": {"blend_rad": {"from": "previous", "to": [0.0, 0.0]}}},
        copy.deepcopy(_hat()["segments"][0]) | {"positioner": {"hold_rad": [0.0, 0.0]}},
    ]
    return _write(tmp_path, d)


@pytest.mark.parametrize("which", ["hat-five-segments", "mesh-turning", "ulp-seam"])
def test_needle_angular_velocity_is_continuous_at_every_junction(tmp_path, which):
    """Fix 1: the angular velocity of the needle in pbase, measured from the orientations on
    either side of every seam/transition junction, does not step (it stepped 0.396 -> 0
    rad/s when the seam's length came out one ulp past its last key)."""
    if which == "hat-five-segments":
        cell = load_cell(_five_segment_hat(tmp_path))
    elif which == "ulp-seam":
        cell = load_cell(_ulp_seam_cell(tmp_path))
    else:
        cell = load_cell(mesh_cell(tmp_path, "cylinder", np.random.default_rng(1234)))
    plan = make_plan(cell)
    V = cell.process.V
    segs = plan.segments
    checked = 0
    for a, b in zip(segs[:-1], segs[1:]):
        if a.kind == "sew" and b.kind == "transition":
            L = a.samples.s[-1]
            w_seam = _omega_fd(lambda s: Rotation.from_quat(a.interp(s)), L, -1) * V
            w_tr = _omega_fd(lambda t: Rotation.from_quat(b.path.orientation(t)), 0.0, +1)
        elif a.kind == "transition" and b.kind == "sew":
            w_tr = _omega_fd(lambda t: Rotation.from_quat(a.path.orientation(t)),
                             a.duration, -1)
            w_seam = _omega_fd(lambda s: Rotation.from_quat(b.interp(s)), 0.0, +1) * V
        else:
            continue
        checked += 1
        scale = max(np.linalg.norm(w_seam), 1e-3)
        assert np.linalg.norm(w_seam - w_tr) <= 1e-4 * scale + 1e-6, (a.name, b.name, w_seam,
                                                                      w_tr)
    assert checked >= 2


def test_interpolator_end_one_ulp_past_the_last_key():
    """The regression itself: the rate at s_keys[-1] + 1 ulp is the rate at the key."""
    rng = np.random.default_rng(1234)
    s_keys = np.cumsum(rng.uniform(0.02, 0.05, 6))
    q = Rotation.from_rotvec(rng.normal(0, 0.4, (6, 3))).as_quat()
    for method in ("spline", "slerp"):
        it = KeyPoseInterpolator(s_keys, q, method)
        end = s_keys[-1]
        w_at = it.angular_velocity([end], 0.05)[0]
        w_past = it.angular_velocity([np.nextafter(end, np.inf)], 0.05)[0]
        assert np.linalg.norm(w_at) > 0
        assert np.array_equal(w_at, w_past), method
        assert np.array_equal(it([np.nextafter(end, np.inf)])[0], it([end])[0])
        # well after the last key the orientation is held (rate zero)
        assert np.all(it.angular_velocity([end + 1e-6], 0.05) == 0)


def test_trajectory_carries_the_needle_quaternion_in_pbase(tmp_path):
    """Fix 6: pqx..pqw columns: R_pbase_needle, and eq. 18 composes them into the world
    quaternion columns."""
    from sewtwin.positioner import forward_kinematics

    cell = load_cell(BUILTIN_HAT)
    traj = make_plan(cell).trajectory
    out = tmp_path / "plan.csv"
    traj.write(out)
    header = out.read_text().splitlines()[0].split(",")
    assert header[header.index("needle_rate") + 1:][:4] == ["pqx", "pqy", "pqz", "pqw"]
    back = read_trajectory(out)
    assert np.abs(back.q_pbase - traj.q_pbase).max() < 1e-15
    T_tp = forward_kinematics(cell.positioner.dh, back.theta, cell.positioner.T_last_pbase)
    R_world = Rotation.from_matrix(cell.T_world_temp[:3, :3] @ T_tp[:, :3, :3]) \
        * Rotation.from_quat(back.q_pbase)
    err = (R_world.inv() * Rotation.from_quat(back.q_world)).magnitude()
    assert err.max() < 1e-12
    # the needle's Z is -normal at the hat's key poses (one frame definition: docs)
    d = _hat()
    kp = d["segments"][0]["key_poses"][0]
    Z = Rotation.from_quat(back.q_pbase[0]).apply([0, 0, 1])
    assert np.allclose(Z, -np.asarray(kp["normal"]), atol=1e-6)
    # X opposite to the motion along the seam
    X = Rotation.from_quat(back.q_pbase[0]).apply([1, 0, 0])
    motion = back.p_pbase[1] - back.p_pbase[0]
    assert np.dot(X, motion / np.linalg.norm(motion)) < -0.99


def test_one_needle_frame_in_the_docs():
    """Fix 3: README and sewtwin.cell point at the one definition; none says Z is parallel to
    the fabric."""
    from pathlib import Path

    import sewtwin.cell

    root = Path(__file__).resolve().parents[1]
    readme = (root / "README.md").read_text()
    cell_doc = sewtwin.cell.__doc__
    for text in (readme, cell_doc):
        assert "docs/orientation.md" in text
        assert "Z along the head" not in text and "parallel to the fabric, Y" not in text
    orient = (root / "docs" / "orientation.md").read_text()
    assert "**Z = -n**" in orient and "img/needle_frame.png" in orient
    assert (root / "docs" / "img" / "needle_frame.png").is_file()
    assert "../shared" not in readme
