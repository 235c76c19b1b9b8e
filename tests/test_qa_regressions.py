"""Regressions found by testing from the docs alone (the README's cell table, docs/*.md).

Each test is named after the defect it pins. Cells are written here from the README's
table, meshes made with trimesh; oracles: the analytic surfaces those meshes approximate,
scipy's Rotation, trimesh's own queries.
"""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sewtwin.cell import load_cell
from sewtwin.path.transition import plan_transition
from sewtwin.plan import make_plan

trimesh = pytest.importorskip("trimesh")

R_CYL_MM, H_CYL_MM = 75.0, 150.0


def _cylinder_stl(folder):
    m = trimesh.creation.cylinder(radius=R_CYL_MM, height=H_CYL_MM, sections=256)
    m.apply_translation([0.0, 0.0, H_CYL_MM / 2])
    m.export(folder / "cyl.stl")


def _points(P, indent=6):
    return "".join(f"{' ' * indent}- [{p[0]:.7f}, {p[1]:.7f}, {p[2]:.7f}]\n" for p in P)


def _cell(folder, segments: str, name="qa") -> str:
    """A cell from the README's table: shipped arm, the hat's positioner, a mesh in mm."""
    _cylinder_stl(folder)
    text = textwrap.dedent("""\
        name: {name}
        arm:
          urdf: builtin:sewtwin_arm.urdf
          base: {{position_m: [0, 0, 0], quaternion_xyzw: [0, 0, 0, 1]}}
          flange_link: flange
          tool: {{position_m: [0, 0, 0.2], quaternion_xyzw: [0, 0, 0, 1]}}
        positioner:
          dh:
            - {{alpha_rad: -pi/2, a_m: 0.0, d_m: 0.1, theta_offset_rad: 0.0}}
            - {{alpha_rad: pi/2, a_m: 0.0, d_m: 0.0, theta_offset_rad: 0.0}}
          pbase: {{position_m: [0, 0, 0], quaternion_xyzw: [0, 0, 0, 1]}}
          lower_rad: [-6.5, -1.75]
          upper_rad: [6.5, 1.75]
          max_velocity_rad_per_s: [1.0, 1.0]
        T_world_temp: {{position_m: [0.70, -0.30, 0.25], quaternion_xyzw: [0, 0, 0, 1]}}
        template: {{kind: mesh, mesh: cyl.stl, unit: mm}}
        process:
          sampling_time_s: 0.1
          stitch_length_m: 0.003
          needle_rate_per_min: 1000
          nurbs_degree: 5
          fit: interpolate
          parametrization: centripetal
          feed_method: exact
          orientation: spline
          transition_speed_m_per_s: 0.05
        segments:
        """).format(name=name)
    path = folder / "cell.yaml"
    path.write_text(text + segments)
    return path


def _band(rng, z=0.075, start=2.6, n=9, off=(0.001, 0.002)):
    """A closed band around the cylinder: n points picked off the surface, the first again."""
    r = R_CYL_MM / 1000
    a = start + np.linspace(0.0, 2 * np.pi, n + 1)[:-1] + rng.uniform(-0.1, 0.1, n)
    d = rng.uniform(*off, n) * rng.choice([-1.0, 1.0], n)
    P = np.c_[(r + d) * np.cos(a), (r + d) * np.sin(a), np.full(n, z)]
    return np.vstack([P, P[:1]])


def _cylinder_inward(P):
    n = np.c_[P[:, 0], P[:, 1], np.zeros(len(P))]
    return -n / np.linalg.norm(n, axis=1, keepdims=True)


def test_closed_seam_on_surface_key_pose_at_its_first_point(tmp_path):
    """A closed band on a mesh (last point = first) with key poses at its first, a middle
    and its last point: was "two key poses fall on the same place of the fitted seam"
    (the first point was located at the seam's end by a global closest-point search)."""
    rng = np.random.default_rng(1234)
    P = _band(rng)
    seg = (
        "  - name: band\n    kind: sew\n    on_surface: true\n"
        "    positioner: {velocity: {start_rad: [0, 0], rate_rad_per_s: [-0.6, 0]}}\n"
        "    key_poses:\n      - {point: 0}\n      - {point: 4, label: mid}\n"
        "      - {point: 9}\n"
        "    points_m:\n" + _points(P))
    plan = make_plan(load_cell(_cell(tmp_path, seg)))
    sp = plan.segments[0]
    s_keys = np.asarray(sp.stats["key_s_m"])
    L = sp.samples.length
    assert s_keys[0] == 0.0 and abs(s_keys[-1] - L) < 1e-9
    # the middle key sits near its point's place along the band (4/9 of the way round)
    assert abs(s_keys[1] / L - 4 / 9) < 0.05
    # a closed seam: it ends where it starts, and the needle frame is the same there
    assert np.linalg.norm(sp.p_pbase[0] - sp.p_pbase[-1]) < 1e-9
    ang = (Rotation.from_quat(sp.q_pbase[0]).inv() * Rotation.from_quat(sp.q_pbase[-1]))
    assert ang.magnitude() < 1e-3
    z = Rotation.from_quat(sp.q_pbase).apply([0.0, 0.0, 1.0])
    err = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", z, _cylinder_inward(sp.p_pbase)),
                                       -1, 1)))
    assert err.max() < 0.5
    # every calibrated point's reported distance is its distance from the sewn seam
    assert sp.fit.max_residual < 2.5e-3


def _max_angular_rate(orientation, D, n=20001):
    t = np.linspace(0.0, D, n)
    R = Rotation.from_quat(orientation(t))
    return float(np.max((R[1:] * R[:-1].inv()).magnitude() / np.diff(t)))


def test_transition_orientation_continuous_when_the_end_frames_turn_past_half_a_turn():
    """The transition's geodesic between the run-on end frames was the principal log: when
    their relative rotation passed pi (a seam ending with the needle turning fast) it flipped
    and the needle jumped 2.4 rad in one sample (1188 rad/s at T = 2 ms)."""
    q_a = Rotation.from_euler("z", 0.0).as_quat()
    q_b = Rotation.from_euler("z", 3.0).as_quat()       # 172 deg apart ...
    w_a = np.array([0.0, 0.0, -3.3])                     # ... and the seam's rate turns A away
    path = plan_transition([0, 0, 0], [0.05, 0, 0], q_a, [0.1, 0, 0], [0.05, 0, 0], q_b,
                           lift=0.015, speed=0.05, duration=4.0, T=0.1, w_a=w_a,
                           w_b=np.array([0.0, 0.0, 0.67]))
    # the principal relative angle does pass pi on the way (the case that broke)
    rel = [path._principal_log(np.array([t])) for t in np.linspace(0, 4.0, 401)]
    assert max(np.linalg.norm(r) for r in rel) > math.pi - 1e-3
    rate = _max_angular_rate(path.orientation, path.duration)
    assert rate < 3 * 3.3, rate
    # the ends are the seams' frames and rates (scipy, one-sided differences)
    q0, q1 = path.orientation(np.array([0.0, path.duration]))
    assert (Rotation.from_quat(q0).inv() * Rotation.from_quat(q_a)).magnitude() < 1e-12
    assert (Rotation.from_quat(q1).inv() * Rotation.from_quat(q_b)).magnitude() < 1e-12
    h = 1e-6
    Ra = Rotation.from_quat(path.orientation(np.array([0.0, h])))
    w0 = (Ra[1] * Ra[0].inv()).as_rotvec() / h
    assert np.linalg.norm(w0 - w_a) < 1e-3
    # a query one time at a time gives the batch's values (the branch does not depend on
    # which times are asked together)
    t = np.linspace(0.0, path.duration, 57)
    batch = path.orientation(t)
    single = np.array([path.orientation(np.array([x]))[0] for x in t])
    assert np.abs(batch - single).max() < 1e-12


# Picked by hand on the 75 mm cylinder (pbase, m), 1-2 mm off: a helix that ends steeply
# (the needle turns at 3.3 rad/s there) and a closed band.
HELIX = [[-0.0515489, 0.0571049, 0.0291118], [-0.0571293, 0.0456748, 0.0417344],
         [-0.0623863, 0.0389838, 0.0521385], [-0.0698235, 0.0321481, 0.0637982],
         [-0.0735371, 0.0200482, 0.0749193], [-0.0759528, 0.0100250, 0.0878056],
         [-0.0734372, -0.0021556, 0.0982162], [-0.0724809, -0.0105617, 0.1098728]]
BAND = [[-0.0595442, 0.0430847, 0.075], [-0.0724010, -0.0093537, 0.075],
        [-0.0433737, -0.0593708, 0.075], [-0.0000170, -0.0762258, 0.075],
        [0.0513754, -0.0564193, 0.075], [0.0723890, -0.0113442, 0.075],
        [0.0685670, 0.0343003, 0.075], [0.0223116, 0.0697341, 0.075],
        [-0.0256179, 0.0693195, 0.075], [-0.0595442, 0.0430847, 0.075]]


def test_transition_after_a_fast_turning_seam_on_a_mesh_has_no_orientation_jump(tmp_path):
    """End to end: the helix, a lifted transition, the closed band sewn while the positioner
    turns: the planned needle orientation in pbase (the trajectory's pq columns) turned
    2.4 rad in one 5 ms sample inside the transition; now it turns no faster than the
    seams do, and is continuous at both junctions."""
    seg = (
        "  - name: helix\n    kind: sew\n    on_surface: true\n"
        "    positioner: {hold_rad: [0, 0]}\n    key_poses: {every_m: 0.02}\n"
        "    points_m:\n" + _points(HELIX) +
        "  - name: lift\n    kind: transition\n    lift_m: 0.015\n    duration_s: 4.0\n"
        "    positioner: {blend_rad: {from: previous, to: [0.5, 0]}}\n"
        "  - name: band\n    kind: sew\n    on_surface: true\n"
        "    positioner: {velocity: {start_rad: previous, rate_rad_per_s: [-0.6, 0]}}\n"
        "    key_poses: [{point: 1}, {point: 4}, {point: 8}]\n"
        "    points_m:\n" + _points(BAND))
    path = _cell(tmp_path, seg)
    path.write_text(path.read_text().replace("sampling_time_s: 0.1", "sampling_time_s: 0.005"))
    traj = make_plan(load_cell(path)).trajectory
    R = Rotation.from_quat(traj.q_pbase)
    w = (R[1:] * R[:-1].inv()).as_rotvec() / np.diff(traj.t)[:, None]
    rate = np.linalg.norm(w, axis=1)
    in_lift = traj.segment[1:] == "lift"
    seam_rate = rate[~in_lift].max()
    assert rate.max() <= 1.05 * seam_rate, (rate.max(), seam_rate)
    # continuity at the junctions: omega steps there no more than it does from interval to
    # interval just before and just after (a jump would stand out by orders of magnitude)
    steps = np.linalg.norm(np.diff(w, axis=0), axis=1)
    for j in np.flatnonzero(traj.segment[1:] != traj.segment[:-1]):
        around = np.r_[steps[j - 5:j - 1], steps[j + 2:j + 6]].max()
        assert steps[j - 1:j + 2].max() <= 1.5 * around + 1e-6, (j, steps[j - 5:j + 6])


def _rounded_box(b=(0.06, 0.05, 0.04), r=0.012):
    """A box with rounded edges and corners: trimesh's convex hull of 8 icospheres."""
    sph = trimesh.creation.icosphere(subdivisions=4, radius=r)
    b = np.asarray(b)
    pts = [sph.vertices + b * s for s in np.array(np.meshgrid(*[[-1, 1]] * 3)).T.reshape(-1, 3)]
    return trimesh.convex.convex_hull(np.vstack(pts)), b, r


def _rbox_truth(P, b, r):
    """Closest point region and outward normal of the analytic rounded box at points P."""
    q = np.abs(P) - b
    g = np.sign(P) * np.maximum(q, 0.0)
    out = np.linalg.norm(g, axis=1)
    n = np.where(out[:, None] > 1e-12, g / np.where(out > 1e-12, out, 1)[:, None], 0.0)
    face = np.argmax(q, axis=1)
    flat = out < 1e-12
    n[flat] = 0.0
    n[flat, face[flat]] = np.sign(P[flat, face[flat]])
    return (q > 0).sum(axis=1), n


def _mesh_normal_errors(mesh, P, truth):
    from sewtwin.surface import MeshSurface

    hit = MeshSurface(mesh).closest(P)
    region, n = truth(hit.point)
    return region, np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", hit.normal, n), -1, 1)))


def test_mesh_normals_on_flat_faces_beside_fine_fillets_are_the_faces_own():
    """A rounded box (large flat triangles beside thin fillet strips): the interpolated
    normal was 1.2 deg off in the middle of the flat faces and 2.2 deg on the fillets
    (the border vertices' normals leaned toward the small faces and the lean spread over
    the big triangles); the needle's Z is asked to be within 0.5 deg."""
    mesh, b, r = _rounded_box()
    rng = np.random.default_rng(1234)
    # points on the analytic surface: random directions pushed out to it
    P = rng.uniform(-1, 1, (3000, 3)) * (b + r)
    q = np.clip(P, -b, b)
    d = P - q
    d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-300
    P = q + r * d
    region, err = _mesh_normal_errors(mesh, P, lambda X: _rbox_truth(X, b, r))
    assert err[region == 1].max() < 1e-6            # flat faces: exact
    assert err[region == 2].max() < 0.7             # edge fillets (cylinders)
    assert np.percentile(err, 95) < 0.1


def test_mesh_normals_of_a_capsule_and_spheres():
    """The same rule on trimesh's capsule (long side strips, small cap quads: 1.4 deg before,
    now under 0.2) and unchanged where tessellation is even (UV sphere, icosphere)."""
    rng = np.random.default_rng(1234)
    cap = trimesh.creation.capsule(height=0.1, radius=0.04, count=[32, 32])

    def capsule_truth(X):
        axis_pt = np.c_[np.zeros(len(X)), np.zeros(len(X)), np.clip(X[:, 2], -0.05, 0.05)]
        n = X - axis_pt
        return np.zeros(len(X), int), n / np.linalg.norm(n, axis=1, keepdims=True)

    P = rng.uniform([-0.05, -0.05, -0.1], [0.05, 0.05, 0.1], (2000, 3))
    _, err = _mesh_normal_errors(cap, P, capsule_truth)
    assert err.max() < 0.2, err.max()

    def sphere_truth(X):
        return np.zeros(len(X), int), X / np.linalg.norm(X, axis=1, keepdims=True)

    P = rng.normal(size=(2000, 3))
    P = 0.1 * P / np.linalg.norm(P, axis=1, keepdims=True)
    for m, bound in ((trimesh.creation.uv_sphere(radius=0.1, count=[48, 48]), 0.05),
                     (trimesh.creation.icosphere(subdivisions=3, radius=0.1), 0.31)):
        _, err = _mesh_normal_errors(m, P, sphere_truth)
        assert err.max() < bound, err.max()


def _plan_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "sewtwin.cli", "plan", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd, timeout=300)


def _one_line_exit_2(proc, *words):
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


@pytest.mark.parametrize("case", ["folder", "device", "symlink_loop", "random_bytes",
                                  "latin1_obj", "nan_obj", "oversize", "too_many_faces"])
def test_mesh_file_that_is_not_a_mesh_is_one_line(tmp_path, case):
    """A folder or /dev/null was "not found", a symlink loop exit 3 (RuntimeError), random
    bytes named .stl "No module named 'charset_normalizer'", a 3 GiB file was read for 36 s
    (6.4 GB resident) before "has no faces"; now each is one line naming template.mesh, and
    the size is checked before reading."""
    seg = ("  - name: s\n    kind: sew\n    positioner: {hold_rad: [0, 0]}\n"
           "    key_poses: [{point: 0, normal: [0, 1, 0]}]\n    points_m:\n"
           + _points(np.c_[np.linspace(-0.05, 0.05, 6), np.full(6, 0.075), np.full(6, 0.05)]))
    path = _cell(tmp_path, seg)
    name = {"folder": "sub.stl", "device": "/dev/null", "symlink_loop": "loop.stl",
            "random_bytes": "junk.stl", "latin1_obj": "junk.obj", "nan_obj": "nan.obj",
            "oversize": "big.stl", "too_many_faces": "fine.stl"}[case]
    if case == "folder":
        (tmp_path / name).mkdir()
    elif case == "symlink_loop":
        (tmp_path / name).symlink_to(name)
    elif case == "random_bytes":
        (tmp_path / name).write_bytes(np.random.default_rng(1234).bytes(3000))
    elif case == "nan_obj":     # a tetrahedron with one corner at nan: was "not closed"
        (tmp_path / name).write_text("v nan 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0 0 0.1\n"
                                     "f 1 2 3\nf 1 3 4\nf 1 4 2\nf 2 4 3\n")
    elif case == "latin1_obj":
        (tmp_path / name).write_bytes("# caf\xe9\nv 0 0 0\n".encode("latin-1"))
    elif case == "oversize":
        with open(tmp_path / name, "wb") as f:
            f.truncate(300 * 2 ** 20)       # sparse: nothing is written to disk
    elif case == "too_many_faces":          # a binary STL whose size matches its header
        with open(tmp_path / name, "wb") as f:
            f.write(b"\0" * 80 + (1_000_001).to_bytes(4, "little"))
            f.truncate(84 + 50 * 1_000_001)
    path.write_text(path.read_text().replace("mesh: cyl.stl", f"mesh: '{name}'"))
    proc = _plan_cli(path, "--out", tmp_path / "o.csv")
    line = _one_line_exit_2(proc, "cell.yaml:", "template.mesh")
    expect = {"folder": "is a folder", "device": "not a regular file",
              "symlink_loop": "symbolic links", "random_bytes": "not a binary STL",
              "latin1_obj": "byte 5 is not UTF-8", "nan_obj": "1 vertex(es) with non-finite",
              "oversize": "at most 67108864 bytes",
              "too_many_faces": "1000001 triangles; at most 1000000"}[case]
    assert expect in line, line
    assert not (tmp_path / "o.csv").exists()


def _helix_every(tmp_path, every: str):
    seg = ("  - name: helix\n    kind: sew\n    positioner: {hold_rad: [0, 0]}\n"
           f"    key_poses: {{every_m: {every}}}\n    points_m:\n" + _points(HELIX))
    return _cell(tmp_path, seg)


def test_key_poses_every_picometre_is_refused_before_any_work(tmp_path):
    """``every_m: 1.0e-12`` asked for 1e11 key poses: the plan ran out of memory. Now one
    line naming the field and the cap, before fitting."""
    proc = _plan_cli(_helix_every(tmp_path, "1.0e-12"), "--out", tmp_path / "o.csv")
    line = _one_line_exit_2(proc, "cell.yaml:", "segments[0].key_poses.every_m",
                            "more than 20000 per seam")
    # the suggested spacing is the polyline's length over the cap's intervals
    P = np.asarray(HELIX)
    poly = float(np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1)))
    assert f"at least {poly / 19999:.3g} m" in line, line
    assert not (tmp_path / "o.csv").exists()


def test_key_pose_cap_counts_the_fitted_seam(tmp_path):
    """Spacing chosen so the points' polyline asks for exactly the cap (20,000 keys) and the
    fitted curve, longer than its chords, for one more: refused on the fitted length."""
    from sewtwin.errors import PlanningError
    from sewtwin.plan_checks import MAX_KEY_POSES

    P = np.asarray(HELIX)
    poly = float(np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1)))
    cell = load_cell(_helix_every(tmp_path, repr(poly / (MAX_KEY_POSES - 1))))
    with pytest.raises(PlanningError) as e:
        make_plan(cell)
    assert e.value.field == "segments[0].key_poses.every_m"
    assert "at least" not in str(e.value).split("long")[0]   # the fitted length, not a bound


def test_nearest_turn_against_enumerated_turns():
    """Oracle: every whole-turn variant of each joint enumerated and the rule applied by
    hand (within the limits, nearest the reference; nearest overall when none is)."""
    from sewtwin.sim.ik import _nearest_turn

    rng = np.random.default_rng(1234)
    lower = np.array([-2.967, -6.109, -1.0, -np.inf, -0.3])
    upper = np.array([2.967, 6.109, 1.0, np.inf, 0.3])
    revolute = np.array([True, True, True, True, False])
    for _ in range(300):
        q = rng.uniform(-9, 9, 5)
        ref = rng.uniform(-9, 9, 5)
        got, k_near = _nearest_turn(q, ref, revolute, lower, upper)
        for j in range(5):
            if not revolute[j]:
                assert got[j] == q[j] and k_near[j] == 0
                continue
            turns = q[j] + 2 * np.pi * np.arange(-6, 7)
            inside = turns[(turns >= lower[j] - 1e-12) & (turns <= upper[j] + 1e-12)]
            want = inside[np.argmin(np.abs(inside - ref[j]))] if inside.size else q[j]
            assert abs(got[j] - want) < 1e-12
            near = turns[np.argmin(np.abs(turns - ref[j]))]
            assert abs(got[j] + 2 * np.pi * k_near[j] - near) < 1e-9


@pytest.mark.parametrize("jump, rate", [(2.0, 0.4), (3.0, 0.4)])
def test_thinned_ik_keeps_the_wrist_within_its_limits_after_a_jump(jump, rate):
    """Nodes far apart (``sewtwin check`` thins to one node per 0.5 s) after a real jump of
    joint_6: the extrapolated start carried the jump on, joint_6 wound a further turn per
    node (to 8-9 rad, limits +-6.109) and every later node was a joint-limit problem. Now
    one problem where the continuous motion leaves the limits, joint_6 within them after."""
    from sewtwin.sim.ik import solve_path
    from sewtwin.sim.scene import Scene

    cell = load_cell(None)
    with Scene(cell) as sc:
        q_true = np.tile(np.asarray(cell.arm.home, float), (12, 1))
        q_true[:, 5] = 2.0 + np.r_[0.0, rate, 2 * rate, 2 * rate + jump + rate * np.arange(9)]
        poses = np.array([sc.T_world_needle(q) for q in q_true])
        problems = []
        res = solve_path(sc, poses, ["s"] * 12, home=q_true[0], raise_on_failure=False,
                         problems_out=problems, max_step=0.5)
        lo, hi = sc.chain.lower[5], sc.chain.upper[5]
        # the arm reaches every pose (FK of the solution, not the solver's word)
        for q, T in zip(res.q, poses):
            assert np.abs(sc.T_world_needle(q) - T).max() < 1e-9
    kinds = [(p.node, p.kind) for p in problems]
    first_out = int(np.argmax(q_true[:, 5] > hi))
    assert kinds == [(3, "branch_jump"), (first_out, "joint_limit")], kinds
    assert "whole turn away" in problems[1].message
    assert problems[1].amount == pytest.approx(q_true[first_out, 5] - hi, abs=1e-9)
    assert np.all((res.q[:, 5] >= lo) & (res.q[:, 5] <= hi))
    # joint_6 is the true angle modulo a turn, and moves by the true rate after the limit
    turns = (res.q[:, 5] - q_true[:, 5]) / (2 * np.pi)
    assert np.abs(turns - np.round(turns)).max() < 1e-9
    assert np.abs(np.diff(res.q[first_out:, 5]) - rate).max() < 1e-9


def _two_seams(hop: str = "", label: str = "'1'", arm_extra: str = "",
               max_projection: str = "") -> str:
    """Helix, a transition (plus ``hop``), the band: a cell a user writes from the README."""
    return ("  - name: helix\n    kind: sew\n    on_surface: true\n" + max_projection +
            "    positioner: {hold_rad: [0, 0]}\n"
            f"    key_poses: [{{point: 0, label: {label}}}, {{point: 7}}]\n"
            "    points_m:\n" + _points(HELIX) +
            "  - name: lift\n    kind: transition\n    duration_s: 4.0\n"
            "    positioner: {hold_rad: previous}\n" + hop +
            "  - name: band\n    kind: sew\n    on_surface: true\n"
            "    positioner: {hold_rad: previous}\n    key_poses: {every_m: 0.05}\n"
            "    points_m:\n" + _points(BAND))


@pytest.mark.parametrize("case", ["two_transitions", "label_list", "label_bool",
                                  "acceleration_count", "tiny_projection"])
def test_cell_slips_are_one_line(tmp_path, case):
    """Slips in a cell written from the README's table: two transitions in a row were exit 3
    (KeyError: 2); a label [a] or true was taken as text; two acceleration limits for a
    six-joint arm passed the plan; max_projection_m 1e-9 read "at most 0.000 mm"."""
    kw = {"two_transitions": dict(hop="  - name: lift2\n    kind: transition\n"
                                      "    positioner: {hold_rad: previous}\n"),
          "label_list": dict(label="[a]"), "label_bool": dict(label="true"),
          "acceleration_count": {}, "tiny_projection": dict(
              max_projection="    max_projection_m: 1.0e-9\n")}[case]
    path = _cell(tmp_path, _two_seams(**kw))
    if case == "acceleration_count":
        path.write_text(path.read_text().replace(
            "  flange_link: flange\n", "  flange_link: flange\n"
            "  max_acceleration_rad_per_s2: [3.0, 3.0]\n"))
    proc = _plan_cli(path, "--out", tmp_path / "o.csv")
    field, words = {
        "two_transitions": ("segments[2]:", "segments[1] is a transition too"),
        "label_list": ("segments[0].key_poses[0].label:", "expected a non-empty string"),
        "label_bool": ("segments[0].key_poses[0].label:", "got True"),
        "acceleration_count": ("arm.max_acceleration_rad_per_s2:", "or 6 (one per movable"),
        "tiny_projection": ("segments[0].points_m[", "at most 1e-06 mm (max_projection_m)"),
    }[case]
    _one_line_exit_2(proc, "cell.yaml:", field, words)
    assert not (tmp_path / "o.csv").exists()


def test_cell_as_written_from_the_readme_plans_with_an_unquoted_label(tmp_path):
    """The same cell with none of the slips plans, and ``label: 1`` (unquoted) is the key's
    label '1' (the hat's own labels are quoted numbers)."""
    plan = make_plan(load_cell(_cell(tmp_path, _two_seams(label="1"))))
    assert [sp.name for sp in plan.segments] == ["helix", "lift", "band"]
    assert plan.segments[0].stats["key_labels"][0] == "1"


@pytest.mark.parametrize("every", ["inf", "-inf", "nan", "0"])
def test_check_every_must_be_finite_and_positive(every):
    """``sewtwin check --every inf`` was exit 3 (OverflowError converting it to a count)."""
    proc = subprocess.run([sys.executable, "-m", "sewtwin.cli", "check", f"--every={every}"],
                          capture_output=True, text=True, timeout=300)
    _one_line_exit_2(proc, "--every:", "positive, finite number of seconds")


def _box_cell(tmp_path, seams: str):
    box = trimesh.creation.box(extents=[0.2, 0.12, 0.1])
    box.apply_translation([0.0, 0.0, 0.05])
    box.export(tmp_path / "box.stl")
    path = _cell(tmp_path, seams)
    path.write_text(path.read_text().replace("{kind: mesh, mesh: cyl.stl, unit: mm}",
                                             "{kind: mesh, mesh: box.stl, unit: m}"))
    return path


def _sew(name, P, hold="[0, 0]"):
    return (f"  - name: {name}\n    kind: sew\n    on_surface: true\n"
            f"    positioner: {{hold_rad: {hold}}}\n    key_poses: {{every_m: 0.02}}\n"
            "    points_m:\n" + _points(P))


def test_seam_around_a_box_edge_is_refused_naming_the_point(tmp_path):
    """A seam on_surface around a box's vertical edge planned without a word, the needle
    turning 90 deg in one sample (25 rad/s at T = 0.05 s). Now refused at the point nearest
    the edge; the same seam split at the edge plans, each part's needle Z the face's inward
    normal (trimesh's face normal)."""
    from sewtwin.errors import PlanningError

    P = np.array([[0.1, -0.04, 0.05], [0.1, 0.0, 0.05], [0.1, 0.04, 0.05], [0.1, 0.06, 0.05],
                  [0.08, 0.06, 0.05], [0.04, 0.06, 0.05], [0.0, 0.06, 0.05]])
    with pytest.raises(PlanningError) as e:
        make_plan(load_cell(_box_cell(tmp_path, _sew("corner", P))))
    assert e.value.field == "segments[0].points_m[3]"
    assert "turns 90.0 deg" in str(e.value)
    a = np.c_[np.full(6, 0.1), np.linspace(-0.04, 0.058, 6), np.full(6, 0.05)]
    b = np.c_[np.linspace(0.098, 0.0, 6), np.full(6, 0.06), np.full(6, 0.05)]
    seams = (_sew("a", a) + "  - name: hop\n    kind: transition\n    duration_s: 2.0\n"
             "    positioner: {hold_rad: previous}\n" + _sew("b", b, "previous"))
    plan = make_plan(load_cell(_box_cell(tmp_path, seams)))
    for sp, inward in zip((plan.segments[0], plan.segments[2]), ([-1, 0, 0], [0, -1, 0])):
        z = Rotation.from_quat(sp.q_pbase).apply([0.0, 0.0, 1.0])
        assert np.degrees(np.arccos(np.clip(z @ np.array(inward, float), -1, 1))).max() < 0.01


def test_check_plot_into_a_file_is_refused_before_the_work(tmp_path):
    """``sewtwin check --plot afile`` printed the whole check, then "afile: File exists"
    (exit 2, no field). Now one line naming --plot, before the cell is planned (nothing is
    printed on stdout)."""
    (tmp_path / "afile").write_text("keep")
    for target in ("afile", "afile/sub"):
        proc = subprocess.run([sys.executable, "-m", "sewtwin.cli", "check", "--plot",
                               str(tmp_path / target)], capture_output=True, text=True,
                              timeout=300)
        _one_line_exit_2(proc, "--plot:", "afile")
        assert proc.stdout == ""
    assert (tmp_path / "afile").read_text() == "keep"


def _textured_obj(mesh) -> str:
    """OBJ text of ``mesh`` with a texture coordinate per face corner (as DCC tools export
    it: every vertex split along the UV seams) and per-corner normals."""
    lines = [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in mesh.vertices]
    rng = np.random.default_rng(1234)
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in rng.uniform(0, 1, (3 * len(mesh.faces), 2))]
    lines += [f"vn {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.face_normals]
    for k, (a, b, c) in enumerate(mesh.faces + 1):
        t = 3 * k + 1
        lines.append(f"f {a}/{t}/{k + 1} {b}/{t + 1}/{k + 1} {c}/{t + 2}/{k + 1}")
    return "\n".join(lines) + "\n"


def test_textured_obj_is_a_closed_template(tmp_path):
    """An OBJ with texture coordinates (pybullet_data's cube.obj, sphere_smooth.obj, most
    exports) was "not a closed manifold surface: 24 edge(s) ...": trimesh keeps vertices
    apart where their UVs differ. Now read as its shape: the same faces and normals as the
    untextured mesh (trimesh's, and the analytic sphere's within the untextured bound)."""
    from sewtwin.surface import load_mesh_surface

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    (tmp_path / "tex.obj").write_text(_textured_obj(sphere))
    # the same numbers without texture coordinates or normals
    (tmp_path / "plain.obj").write_text("".join(
        ln + "\n" for ln in _textured_obj(sphere).splitlines() if ln.startswith("v ")) + "".join(
        f"f {a} {b} {c}\n" for a, b, c in sphere.faces + 1))
    plain = load_mesh_surface(tmp_path / "plain.obj")
    tex = load_mesh_surface(tmp_path / "tex.obj")
    assert len(tex.mesh.faces) == len(sphere.faces)
    assert abs(tex.mesh.volume / sphere.volume - 1) < 1e-8   # 9 decimals written
    P = np.random.default_rng(1234).normal(size=(500, 3))
    P = 0.1 * P / np.linalg.norm(P, axis=1, keepdims=True)
    n_tex, n_plain = tex.closest(P).normal, plain.closest(P).normal
    assert np.abs(n_tex - n_plain).max() < 1e-12
    err = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", n_tex, P / 0.1), -1, 1)))
    assert err.max() < 0.31


def test_auto_transition_timing_without_any_auto_positioner_segment(tmp_path):
    """`duration_s: auto` on the hat's transition, every positioner schedule written by hand:
    nothing to optimise, only the transition is timed (was exit 3, a reshape of an empty
    coefficient vector). The retimed transition is shorter than the hand-written 4 s and the
    seams are sampled exactly as before."""
    from importlib.resources import files

    from sewtwin.cli import main
    from sewtwin.trajectory import read_trajectory

    text = (files("sewtwin") / "examples" / "hat.yaml").read_text()
    assert text.count("duration_s: 4.0") == 1
    cell = tmp_path / "hat_auto.yaml"
    cell.write_text(text.replace("duration_s: 4.0", "duration_s: auto"))
    hand, auto = tmp_path / "hand.csv", tmp_path / "auto.csv"
    assert main(["plan", str(files("sewtwin") / "examples" / "hat.yaml"), "--out", str(hand)]) == 0
    assert main(["plan", str(cell), "--out", str(auto)]) == 0
    a, h = read_trajectory(auto), read_trajectory(hand)
    ta = np.ptp(a.t[a.segment == "crown-to-brim"])
    th = np.ptp(h.t[h.segment == "crown-to-brim"])
    assert ta < th - 0.1, (ta, th)
    for seg in ("crown", "brim"):
        np.testing.assert_allclose(a.p_pbase[a.segment == seg], h.p_pbase[h.segment == seg],
                                   atol=1e-12)
