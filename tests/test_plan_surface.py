"""Seams on template surfaces: meshes from trimesh, the analytic hat template, bad input.

Oracles: the analytic cylinder and cone the trimesh meshes approximate (distance and inward
normal), the hat template's implicit equation and gradient, trimesh's own proximity query.
"""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from sewtwin.examples.mesh_cells import PICKED_DEG, analytic, mesh, mesh_cell, seam_points
from sewtwin.cell import BUILTIN_HAT, load_cell
from sewtwin.errors import ConfigError, PlanningError
from sewtwin.path.fit import fit_curve
from sewtwin.plan import make_plan
from sewtwin.surface import MeshSurface, template_surface

trimesh = pytest.importorskip("trimesh")


def _z_axes(q):
    return Rotation.from_quat(q).apply([0.0, 0.0, 1.0])


@pytest.mark.parametrize("shape", ["cylinder", "cone"])
def test_mesh_seams_lie_on_the_analytic_surface(tmp_path, shape):
    """8 points 1-2 mm off, no normals, key poses every 2 cm: every sample within 0.1 mm of
    the analytic surface, the needle's Z within 0.5 deg of its inward normal (band seam and
    a seam crossing the faces diagonally)."""
    rng = np.random.default_rng(1234)
    plan = make_plan(load_cell(mesh_cell(tmp_path, shape, rng, ext="stl")))
    sews = [sp for sp in plan.segments if sp.kind == "sew"]
    assert [sp.name for sp in sews] == ["band", "diag"]
    for sp in sews:
        dist, inward = analytic(shape, sp.p_pbase)
        ang = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", _z_axes(sp.q_pbase), inward),
                                           -1, 1)))
        assert dist.max() < 1e-4, (sp.name, dist.max())
        assert ang.max() < 0.5, (sp.name, ang.max())
        # the key poses are every 2 cm of seam (ends included)
        s_keys = np.asarray(sp.stats["key_s_m"])
        assert np.all(np.diff(s_keys) <= 0.02 + 1e-12)
        assert s_keys[0] == 0.0 and abs(s_keys[-1] - sp.samples.length) < 1e-12
    # and in the written trajectory too: pbase quaternion columns
    traj = plan.trajectory
    sew = traj.sewing
    dist, inward = analytic(shape, traj.p_pbase[sew])
    assert dist.max() < 1e-4
    assert np.degrees(np.arccos(np.clip(np.einsum(
        "ij,ij->i", _z_axes(traj.q_pbase[sew]), inward), -1, 1))).max() < 0.5


def test_diagonal_seam_crosses_many_faces(tmp_path):
    rng = np.random.default_rng(1234)
    plan = make_plan(load_cell(mesh_cell(tmp_path, "cylinder", rng, diagonal_only=True)))
    sp = plan.segments[0]
    surf = template_surface(plan.cell.template)
    _, _, tri = trimesh.proximity.closest_point(surf.mesh, sp.p_pbase)
    assert len(np.unique(tri)) > 0.8 * len(tri)    # nearly every sample on its own face
    dist, inward = analytic("cylinder", sp.p_pbase)
    assert dist.max() < 1e-4
    ang = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", _z_axes(sp.q_pbase), inward),
                                       -1, 1)))
    assert ang.max() < 0.5


def test_a_curve_through_the_projected_points_alone_leaves_the_surface():
    """Why the seam is refitted: the degree-5 fit through 8 projected points is off."""
    rng = np.random.default_rng(1234)
    surf = MeshSurface(mesh("cylinder"))
    pts = surf.closest(seam_points("cylinder", rng, PICKED_DEG, 0.08)).point
    fit = fit_curve(pts, degree=5, mode="interpolate", parametrization="centripetal")
    dist, _ = analytic("cylinder", fit.curve.evaluate(np.linspace(0, 1, 400)))
    assert dist.max() > 1e-3


@pytest.mark.parametrize("shape", ["cylinder", "cone"])
def test_mesh_normals_are_smooth_across_faces(shape):
    """Interpolated vertex normals: within 0.05 deg (cylinder; cone 0.2 deg) of the analytic
    normal where face normals are 0.7 deg off (256 segments)."""
    rng = np.random.default_rng(1234)
    m = mesh(shape)
    surf = MeshSurface(m)
    p = seam_points(shape, rng, rng.uniform(0, 360, 300), rng.uniform(0.02, 0.14, 300))
    hit = surf.closest(p)
    _, inward = analytic(shape, hit.point)
    err = np.degrees(np.arccos(np.clip(-np.einsum("ij,ij->i", hit.normal, inward), -1, 1)))
    assert err.max() < (0.05 if shape == "cylinder" else 0.2)
    _, _, tri = trimesh.proximity.closest_point(m, p)
    face = np.degrees(np.arccos(np.clip(-np.einsum("ij,ij->i", m.face_normals[tri], inward),
                                        -1, 1)))
    assert face.max() > 0.5
    # continuity: either side of a shared edge gives the same normal
    edge_pt = m.vertices[m.edges_unique[len(m.edges_unique) // 3]].mean(axis=0)
    n = surf.closest(edge_pt[None] + np.array([[1e-9, 0, 0], [-1e-9, 0, 0]])).normal
    assert np.linalg.norm(n[0] - n[1]) < 1e-6


def test_ply_obj_and_stl_read_alike(tmp_path):
    rng = np.random.default_rng(1234)
    out = {}
    for ext in ("stl", "obj", "ply"):
        d = tmp_path / ext
        d.mkdir()
        plan = make_plan(load_cell(mesh_cell(d, "cone", rng=np.random.default_rng(7), ext=ext)))
        out[ext] = plan.trajectory.p_pbase
    # STL stores single-precision vertices
    assert np.abs(out["stl"] - out["obj"]).max() < 1e-6
    assert np.abs(out["obj"] - out["ply"]).max() < 1e-6   # OBJ text keeps ~8 digits
    del rng


def test_seam_on_the_analytic_hat_template(tmp_path):
    """on_surface on the ellipsoid_crown template: a meridian over the crown."""
    rng = np.random.default_rng(1234)
    d = yaml.safe_load(BUILTIN_HAT.read_text())
    a, b, h, z0 = 0.1, 0.084, 0.12, 0.03
    beta = np.linspace(0.1, 1.3, 8)
    phi = np.radians(30.0)
    on = np.c_[a * np.cos(beta) * np.cos(phi), b * np.cos(beta) * np.sin(phi),
               z0 + h * np.sin(beta)]
    g = np.c_[on[:, 0] / a ** 2, on[:, 1] / b ** 2, (on[:, 2] - z0) / h ** 2]
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    pts = on + g * rng.uniform(0.001, 0.002, (8, 1)) * rng.choice([-1, 1], (8, 1))
    d["segments"] = [{"name": "meridian", "kind": "sew", "positioner": {"hold_rad": [0, 0]},
                      "on_surface": True, "points_m": pts.tolist(),
                      "key_poses": [{"point": 0}, {"point": 4}, {"point": 7}]}]
    path = tmp_path / "hat.yaml"
    path.write_text(yaml.safe_dump(d))
    sp = make_plan(load_cell(path)).segments[0]
    p = sp.p_pbase
    # distance from the ellipsoid (first order: |F - 1| / |grad F|)
    F = (p[:, 0] / a) ** 2 + (p[:, 1] / b) ** 2 + ((p[:, 2] - z0) / h) ** 2
    grad = 2 * np.c_[p[:, 0] / a ** 2, p[:, 1] / b ** 2, (p[:, 2] - z0) / h ** 2]
    dist = np.abs(F - 1) / np.linalg.norm(grad, axis=1)
    assert dist.max() < 2e-5
    n = grad / np.linalg.norm(grad, axis=1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip(-np.einsum("ij,ij->i", _z_axes(sp.q_pbase), n), -1, 1)))
    assert ang.max() < 0.05


def test_key_pose_without_normal_takes_the_surface_normal(tmp_path):
    """On the hat's own crown seam, dropping the normals gives the template's normals."""
    d = yaml.safe_load(BUILTIN_HAT.read_text())
    for kp in d["segments"][0]["key_poses"]:
        kp.pop("normal")
    path = tmp_path / "hat.yaml"
    path.write_text(yaml.safe_dump(d))
    cell = load_cell(path)
    sp = make_plan(cell).segments[0]
    ref = make_plan(load_cell(BUILTIN_HAT)).segments[0]
    s_keys = np.asarray(sp.stats["key_s_m"])
    # the hat file's normals are the analytic ones to 6 decimals
    ang = (Rotation.from_quat(sp.interp(s_keys)).inv()
           * Rotation.from_quat(ref.interp(s_keys))).magnitude()
    assert np.degrees(ang).max() < 1e-3


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "sewtwin.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=300)


def _bad_mesh_cases(tmp_path):
    m = mesh("cylinder")
    cases = {}
    (tmp_path / "empty.stl").write_bytes(b"")
    cases["empty"] = ("empty.stl", "m", "")
    holed = m.copy()
    holed.update_faces(np.arange(len(m.faces)) != 5)
    holed.export(str(tmp_path / "holed.stl"))
    cases["non-manifold"] = ("holed.stl", "m", "not a closed manifold")
    (tmp_path / "garbage.ply").write_bytes(b"ply\nformat nonsense\n\x00\x01\x02")
    cases["unreadable"] = ("garbage.ply", "m", "cannot read")
    mm = m.copy()
    mm.apply_scale(1000.0)
    mm.export(str(tmp_path / "in_mm.stl"))
    cases["mm declared m"] = ("in_mm.stl", "m", "is its unit 'mm'")
    m.export(str(tmp_path / "in_m.stl"))
    cases["m declared mm"] = ("in_m.stl", "mm", "is its unit 'm'")
    cases["missing"] = ("nope.obj", "m", "not found")
    return cases


@pytest.mark.parametrize("case", ["empty", "non-manifold", "unreadable", "mm declared m",
                                  "m declared mm", "missing"])
def test_malformed_mesh_is_one_line_exit_2(tmp_path, case):
    fname, unit, fragment = _bad_mesh_cases(tmp_path)[case]
    cell = mesh_cell(tmp_path, "cylinder", np.random.default_rng(1))
    d = yaml.safe_load(cell.read_text())
    d["template"] = {"kind": "mesh", "mesh": fname, "unit": unit}
    cell.write_text(yaml.safe_dump(d, sort_keys=False))
    out = tmp_path / "plan.csv"
    r = _cli("plan", cell, "--out", out)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert "template.mesh" in lines[0] and fragment in lines[0], lines[0]
    assert f"{cell}:" in lines[0]                      # file and line of the cell file
    assert "Traceback" not in r.stderr and not out.exists()


def test_seam_off_the_surface_is_one_line_exit_2(tmp_path):
    rng = np.random.default_rng(1234)
    cell = mesh_cell(tmp_path, "cylinder", rng)
    d = yaml.safe_load(cell.read_text())
    p = np.asarray(d["segments"][2]["points_m"])
    p[3] *= (0.075 + 0.008) / np.linalg.norm(p[3, :2])   # 8 mm out
    p[3, 2] = d["segments"][2]["points_m"][3][2]
    d["segments"][2]["points_m"] = p.tolist()
    cell.write_text(yaml.safe_dump(d, sort_keys=False))
    with pytest.raises(PlanningError) as ei:
        make_plan(load_cell(cell))
    assert ei.value.field == "segments[2].points_m[3]"
    assert re.search(r"point 3 is 8\.0\d\d mm from the template surface", ei.value.message)
    r = _cli("plan", cell, "--out", tmp_path / "x.csv")
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "points_m[3]" in r.stderr


def test_max_projection_is_honoured(tmp_path):
    rng = np.random.default_rng(1234)
    cell = mesh_cell(tmp_path, "cylinder", rng)
    d = yaml.safe_load(cell.read_text())
    d["segments"][0]["max_projection_m"] = 0.0005     # the points are 1-2 mm off
    cell.write_text(yaml.safe_dump(d, sort_keys=False))
    with pytest.raises(PlanningError, match="max_projection_m"):
        make_plan(load_cell(cell))


def test_mesh_keys_refused_for_the_analytic_template(tmp_path):
    d = yaml.safe_load(BUILTIN_HAT.read_text())
    d["template"]["unit"] = "mm"
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump(d))
    with pytest.raises(ConfigError) as ei:
        load_cell(path)
    assert ei.value.field == "template.unit" and ei.value.line is not None


def test_plan_cli_with_plots_on_a_mesh_cell(tmp_path):
    """plan --compare --plot on a cell with every_m keys and a refitted seam."""
    cell = mesh_cell(tmp_path, "cone", np.random.default_rng(1234))
    figs = tmp_path / "figs"
    r = _cli("plan", cell, "--out", tmp_path / "p.json", "--compare", "--plot", figs)
    assert r.returncode == 0, r.stderr
    for f in ("plan_pbase.png", "orientation_methods.png", "feed_methods.png"):
        assert (figs / f).stat().st_size > 10_000
