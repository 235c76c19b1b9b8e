"""``sewtwin check``, IK that fails fast and says why (issue 10 fix 5), the slow-down reason
(fix 2), the positioner's mount (fix 7) and mesh templates in the twin."""

from __future__ import annotations

import re
import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import yaml

from sewtwin.examples.mesh_cells import mesh_cell
from sewtwin.cell import BUILTIN_HAT, load_cell
from sewtwin.errors import ConfigError, ReachabilityError
from sewtwin.plan import plan_cell


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "sewtwin.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=600)


def _moved_hat(tmp_path, x):
    d = yaml.safe_load(BUILTIN_HAT.read_text())
    d["T_world_temp"]["position_m"] = [x, -0.3, 0.25]
    p = tmp_path / "far.yaml"
    p.write_text(yaml.safe_dump(d, sort_keys=False))
    return p


def test_check_passes_on_the_hat(tmp_path):
    r = _cli("check", "--plot", tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert re.search(r"checked\s+\d+ nodes \(10 at key poses", r.stdout)
    assert "OK" in r.stdout and "PROBLEM" not in r.stdout
    assert (tmp_path / "check_cell.png").stat().st_size > 10_000


def test_check_names_segment_node_and_distance_out_of_reach(tmp_path):
    """The template moved 0.5 m away: every problem line names the node, the segment and
    how far the needle stays from its target; exit 1."""
    r = _cli("check", _moved_hat(tmp_path, 1.2))
    assert r.returncode == 1, r.stdout + r.stderr
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("PROBLEM")]
    assert lines
    reach = [ln for ln in lines if "out of reach" in ln]
    assert reach, lines
    for ln in reach:
        m = re.search(r"node (\d+) \((crown|crown-to-brim|brim), t [\d.]+ s\): out "
                      r"of reach: the needle stops ([\d.]+) mm short", ln)
        assert m, ln
        assert float(m.group(3)) > 0
    assert "from a singularity" in reach[0]


def test_reach_distance_is_the_true_gap():
    """Oracle: a target straight out along the stretched arm is out of reach by exactly the
    overshoot (the chain's own forward kinematics gives the stretched tip)."""
    from sewtwin.sim.ik import diagnose_node
    from sewtwin.sim.scene import Scene

    cell = load_cell(BUILTIN_HAT)
    with Scene(cell) as sc:
        ch = sc.chain
        q = np.zeros(ch.n)
        q[1] = np.pi / 2 - 0.3   # a pose whose tip we can push outwards
        T = ch.forward(q) @ sc.T_flange_needle
        base_origin = ch.frames(np.zeros(ch.n))[0][1, :3, 3]
        u = T[:3, 3] - base_origin
        u /= np.linalg.norm(u)
        T_far = T.copy()
        T_far[:3, 3] += 0.5 * u
        pr = diagnose_node(ch, T_far, q, sc.T_flange_needle, node=7, segment="x")
    assert pr.kind == "reach"
    assert 0.0 < pr.amount < 0.5
    assert pr.message.startswith("node 7 (x): out of reach")


def test_joint_limit_problem_names_joint_and_amount(tmp_path):
    from sewtwin.sim.ik import solve_path
    from sewtwin.sim.scene import Scene

    cell = load_cell(BUILTIN_HAT)
    traj = plan_cell(cell)
    with Scene(cell) as sc:
        ch = sc.chain
        full = solve_path(sc, traj.T_world_needle, traj.segment, home=cell.arm.home, t=traj.t)
        j = int(np.argmin(np.minimum(full.q - ch.lower, ch.upper - full.q).min(axis=0)))
        i = int(np.argmin(np.minimum(full.q[:, j] - ch.lower[j], ch.upper[j] - full.q[:, j])))
        # tighten that joint's limit so node i needs it 0.05 rad past the new limit
        near_upper = ch.upper[j] - full.q[i, j] < full.q[i, j] - ch.lower[j]
        if near_upper:
            ch.upper[j] = full.q[i, j] - 0.05
        else:
            ch.lower[j] = full.q[i, j] + 0.05
        problems = []
        solve_path(sc, traj.T_world_needle, traj.segment, home=cell.arm.home, t=traj.t,
                   raise_on_failure=False, problems_out=problems)
    lim = [p for p in problems if p.kind == "joint_limit"]
    assert lim, [p.message for p in problems]
    assert all(p.joint == ch.names[j] for p in lim)
    worst = max(lim, key=lambda p: p.amount)
    assert worst.amount == pytest.approx(0.05, abs=2e-3)
    assert f"joint limit: {ch.names[j]}" in worst.message and "rad past its" in worst.message


@pytest.mark.parametrize("fault", ["locked", "nan"])
def test_ik_refuses_a_broken_chain_at_once(tmp_path, fault):
    """A joint with lower == upper or a NaN origin: one ConfigError naming the joint, before
    any node is tried (it used to re-seed at every node for minutes)."""
    from sewtwin.sim.ik import solve_path
    from sewtwin.sim.scene import Scene

    cell = load_cell(BUILTIN_HAT)
    traj = plan_cell(cell)
    with Scene(cell) as sc:
        jnt = sc.chain.movable[2]
        if fault == "locked":
            sc.chain.lower[2] = sc.chain.upper[2] = 0.3
            object.__setattr__(jnt, "lower", 0.3)
            object.__setattr__(jnt, "upper", 0.3)
        else:
            jnt.T_parent_joint[0, 3] = np.nan
        with pytest.raises(ConfigError) as ei:
            solve_path(sc, traj.T_world_needle, traj.segment, home=cell.arm.home)
    assert jnt.name in ei.value.message
    assert ("locked" in ei.value.message) == (fault == "locked")


def test_simulate_reports_the_same_messages(tmp_path):
    """simulate's IK failure uses the check's words: exit 2, one line, node and mm."""
    r = _cli("simulate", _moved_hat(tmp_path, 1.2), "--out", tmp_path / "rep", "--quiet")
    assert r.returncode == 2, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert "IK problem(s)" in last and re.search(r"out of reach: the needle stops [\d.]+ mm",
                                                 last)


def test_slowdown_names_the_binding_limit():
    """Fix 2: intervals slowed for their neighbour report the neighbour's limit."""
    from sewtwin.sim.feasibility import limit_name, spread_binding

    k, src = spread_binding([1.0, 1.0, 2.0, 1.0, 1.3, 1.2, 1.0])
    assert k.tolist() == [1.0, 2.0, 2.0, 2.0, 1.3, 1.3, 1.2]
    assert src.tolist() == [0, 2, 2, 2, 4, 4, 5]
    names = ["j1", "j2"]
    assert limit_name(1, names, 2) == ("j2", "joint speed")
    assert limit_name(3, names, 2) == ("positioner joint 2", "positioner speed")
    assert limit_name(4, names, 2) == ("j1", "joint torque")


def test_slowdown_reason_on_a_real_run():
    """A low speed limit on one arm joint: every slow-down names that joint and reason."""
    from sewtwin.sim.feasibility import time_scale
    from sewtwin.sim.ik import solve_path
    from sewtwin.sim.scene import Scene

    cell = load_cell(BUILTIN_HAT)
    traj = plan_cell(cell)
    with Scene(cell) as sc:
        ik = solve_path(sc, traj.T_world_needle, traj.segment, home=cell.arm.home, t=traj.t)
        qd = np.abs(np.diff(ik.q, axis=0) / np.diff(traj.t)[:, None]).max(axis=0)
        lim = np.array(sc.chain.velocity, float)
        lim[3] = 0.5 * qd[3]           # joint 4 binds, nothing else comes close
        res = time_scale(sc, traj, ik.q, velocity_limits=lim)
    assert res.slowdowns
    assert all(sd["joint"] == sc.chain.names[3] and sd["reason"] == "joint speed"
               for sd in res.slowdowns), res.slowdowns


def test_positioner_is_drawn_in_one_piece_with_a_mount(tmp_path):
    """Fix 7: the DH offsets are bodies and a post joins the last link to the template."""
    from sewtwin.sim.urdfgen import positioner_urdf

    T_last = np.eye(4)
    T_last[2, 3] = 0.12    # template 12 cm above the last DH frame
    xml = positioner_urdf([[-np.pi / 2, 0.05, 0.1, 0.0], [np.pi / 2, 0.0, 0.0, 0.0]], T_last,
                          mount=([0, 0, -0.12], [0, 0, 0]))
    root = ET.fromstring(xml)
    cyl = {ln.get("name"): [c.find("geometry/cylinder") for c in ln.findall("collision")]
           for ln in root.iter("link")}
    lengths = lambda name: sorted(float(c.get("length")) for c in cyl[name] if c is not None)
    assert 0.1 in lengths("link_1_rot")          # d = 0.1 along the first axis
    assert 0.05 in lengths("link_1")             # a = 0.05 along x_1
    post = lengths("pbase")
    assert any(abs(x - 0.12) < 1e-12 for x in post)   # the mount post


def test_mesh_template_in_the_twin(tmp_path):
    """The mesh is the template's collision shape: the needle tip pushed 1 cm into the
    cylinder reads as penetration against pbase; the mount and DH links are there."""
    import pybullet as p

    from sewtwin.sim.scene import Scene

    cell = load_cell(mesh_cell(tmp_path, "cylinder", np.random.default_rng(1)))
    with Scene(cell) as sc:
        sc.set_positioner([0.0, 0.0])
        shapes = p.getCollisionShapeData(sc.positioner_id, sc.pbase_link_index,
                                         physicsClientId=sc.client)
        assert shapes and any(s[2] == p.GEOM_MESH for s in shapes)
        probe = p.createMultiBody(0, p.createCollisionShape(p.GEOM_SPHERE, radius=0.001,
                                                            physicsClientId=sc.client),
                                  basePosition=(sc.T_world_pbase([0, 0]) @
                                                [0.065, 0.0, 0.08, 1.0])[:3].tolist(),
                                  physicsClientId=sc.client)
        pts = p.getClosestPoints(probe, sc.positioner_id, 0.05, -1, sc.pbase_link_index,
                                 physicsClientId=sc.client)
        assert pts and min(pt[8] for pt in pts) < -0.005   # 1 cm inside the side wall


@pytest.mark.parametrize("shape,arm", [("cylinder", "shipped"), ("cone", "panda")])
def test_mesh_cell_simulates(tmp_path, shape, arm):
    """The must-show cells (band + diagonal seam on a trimesh mesh, positioner turning) pass
    with the shipped arm and with pybullet_data's Franka Panda."""
    cell = mesh_cell(tmp_path, shape, np.random.default_rng(1234), arm=arm)
    r = _cli("simulate", cell, "--out", tmp_path / "rep", "--quiet", "--mode", "kinematic")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "FAIL" not in r.stdout


def test_template_occluder_of_a_mesh(tmp_path):
    """The calibration renderer's occlusion on a mesh template: first hits of rays."""
    from sewtwin.examples.mesh_cells import mesh
    from sewtwin.calibration.synthetic import template_occluder

    cell = load_cell(mesh_cell(tmp_path, "cylinder", np.random.default_rng(1)))
    occ = template_occluder(cell.template)
    o = np.array([0.5, 0.0, 0.08])
    d = np.array([[-1.0, 0.0, 0.0], [-2.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    lam = occ(o, d)
    assert lam[0] == pytest.approx(0.5 - 0.075, abs=1e-4)   # unit ray: distance
    assert lam[1] == pytest.approx((0.5 - 0.075) / 2, abs=1e-4)
    assert np.isinf(lam[2])
    assert mesh("cylinder").is_watertight
