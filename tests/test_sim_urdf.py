"""URDF generation: shipped files, positioner kinematics against the DH chain, the arm."""

from __future__ import annotations

import importlib.resources
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pybullet as p
import pytest
from scipy.spatial.transform import Rotation

from sewtwin.cell import load_cell
from sewtwin.positioner import forward_kinematics
from sewtwin.sim import urdfgen
from sewtwin.sim.chain import read_chain

URDF_DIR = Path(str(importlib.resources.files("sewtwin.urdf")))


def _link_T(body, link, client):
    ls = p.getLinkState(body, link, computeForwardKinematics=True, physicsClientId=client)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(ls[5]).as_matrix()
    T[:3, 3] = ls[4]
    return T


@pytest.fixture
def client():
    c = p.connect(p.DIRECT)
    yield c
    p.disconnect(physicsClientId=c)


def test_shipped_files_are_what_the_generator_writes():
    for rel, text in urdfgen.shipped_files().items():
        assert (URDF_DIR / rel).read_text() == text, \
            f"{rel} is stale: run python -m sewtwin.sim.urdfgen"


def _random_table(rng, m):
    return np.column_stack([rng.uniform(-np.pi, np.pi, m), rng.uniform(-0.2, 0.2, m),
                            rng.uniform(-0.2, 0.2, m), rng.uniform(-np.pi, np.pi, m)])


@pytest.mark.parametrize("which", ["table1", "random"])
def test_positioner_urdf_matches_dh(tmp_path, client, which):
    rng = np.random.default_rng(1234)
    if which == "table1":
        table, T_last = np.array([[-np.pi / 2, 0, 0.1, 0], [np.pi / 2, 0, 0, 0]]), np.eye(4)
        path = URDF_DIR / "positioner.urdf"
    else:
        table = _random_table(rng, 3)
        T_last = np.eye(4)
        T_last[:3, :3] = Rotation.random(random_state=7).as_matrix()
        T_last[:3, 3] = rng.uniform(-0.1, 0.1, 3)
        path = tmp_path / "pos.urdf"
        path.write_text(urdfgen.positioner_urdf(table, T_last))
    m = len(table)
    chain = read_chain(path, "pbase")      # float64 reading of the URDF's numbers
    body = p.loadURDF(str(path), useFixedBase=True, physicsClientId=client)
    joints = [j for j in range(p.getNumJoints(body, physicsClientId=client))
              if p.getJointInfo(body, j, physicsClientId=client)[2] == p.JOINT_REVOLUTE]
    pbase = [j for j in range(p.getNumJoints(body, physicsClientId=client))
             if p.getJointInfo(body, j, physicsClientId=client)[12] == b"pbase"][0]
    assert len(joints) == m and chain.n == m
    worst_chain = worst_pb = 0.0
    for _ in range(50):
        th = rng.uniform(-np.pi, np.pi, m)
        T_dh = forward_kinematics(table, th, T_last)
        worst_chain = max(worst_chain, np.abs(chain.forward(th) - T_dh).max())
        for j, v in zip(joints, th):
            p.resetJointState(body, j, v, physicsClientId=client)
        worst_pb = max(worst_pb, np.abs(_link_T(body, pbase, client) - T_dh).max())
    # The URDF encodes the DH chain exactly (float64 evaluation of its numbers) ...
    assert worst_chain < 1e-12
    # ... and pybullet agrees to its single-precision floor (the PyPI wheel is float32)
    assert worst_pb < 1e-6


def test_arm_urdf_is_a_six_axis_arm_with_the_cell_tool():
    cell = load_cell()
    path = URDF_DIR / "sewtwin_arm.urdf"
    flange = read_chain(path, "flange")
    needle = read_chain(path, "needle")
    assert flange.n == 6 and all(j.kind == "revolute" for j in flange.movable)
    assert np.all(flange.velocity > 0) and np.all(flange.effort > 0)
    assert np.all(flange.lower < flange.upper)
    q0 = np.zeros(6)
    T_fn = np.linalg.inv(flange.forward(q0)) @ needle.forward(q0)
    np.testing.assert_allclose(T_fn, cell.arm.T_flange_needle, atol=1e-15)
    # reach: the farthest flange point from the joint 2 axis over random configurations
    rng = np.random.default_rng(1234)
    F, _ = flange.frames(q0)
    shoulder = F[1, :3, 3]
    reach = max(np.linalg.norm(flange.forward(rng.uniform(flange.lower, flange.upper))[:3, 3]
                               - shoulder) for _ in range(300))
    assert reach >= 0.8
    root = ET.parse(path).getroot()
    for link in root.findall("link"):
        inertial = link.find("inertial")
        assert inertial is not None, link.get("name")
        assert float(inertial.find("mass").get("value")) > 0
        I = inertial.find("inertia")
        diag = [float(I.get(k)) for k in ("ixx", "iyy", "izz")]
        assert min(diag) > 0
        # triangle inequality of principal moments (a physical rigid body)
        assert diag[0] + diag[1] >= diag[2] and diag[1] + diag[2] >= diag[0]


def test_merge_head_puts_the_needle_at_the_tool(tmp_path):
    import pybullet_data

    src = Path(pybullet_data.getDataPath()) / "kuka_iiwa" / "model.urdf"
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [0.3, -0.2, 0.1]).as_matrix()
    T[:3, 3] = [0.01, -0.02, 0.15]
    out = urdfgen.merge_head(src, "lbr_iiwa_link_7", T, tmp_path / "m.urdf")
    fl, nd = read_chain(out, "lbr_iiwa_link_7"), read_chain(out, "needle")
    rng = np.random.default_rng(1234)
    q = rng.uniform(-1, 1, 7)
    np.testing.assert_allclose(np.linalg.inv(fl.forward(q)) @ nd.forward(q), T, atol=1e-12)
    with pytest.raises(ValueError, match="no link"):
        urdfgen.merge_head(src, "nope", T, tmp_path / "x.urdf")


def test_template_meshes_are_closed_and_on_the_surface():
    tpl = urdfgen.template_meshes((0.1, 0.084), 0.12, 0.03, 0.025)
    for text in tpl.values():
        v = np.array([[float(x) for x in ln.split()[1:]] for ln in text.splitlines()
                      if ln.startswith("v ")])
        f = [tuple(int(x) for x in ln.split()[1:]) for ln in text.splitlines()
             if ln.startswith("f ")]
        # closed 2-manifold: every edge used by exactly two faces, in opposite directions
        edges = {}
        for a, b, c in f:
            for e in ((a, b), (b, c), (c, a)):
                edges[e] = edges.get(e, 0) + 1
        assert all(edges.get((b, a), 0) == 1 for (a, b) in edges)
        assert v[:, 2].min() >= -1e-12
    v = np.array([[float(x) for x in ln.split()[1:]] for ln in
                  tpl["template_shell.obj"].splitlines() if ln.startswith("v ")])
    crown = v[v[:, 2] > 0.03 + 1e-9]
    r = (crown[:, 0] / 0.1) ** 2 + (crown[:, 1] / 0.084) ** 2 + ((crown[:, 2] - 0.03) / 0.12) ** 2
    np.testing.assert_allclose(r, 1.0, atol=1e-8)
