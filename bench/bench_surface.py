"""Seams on CAD meshes and the quick check: accuracy against the analytic shapes, timing.

    python bench/bench_surface.py [--simulate] [--seed 1234]

1. Meshes made with trimesh (256 segments around): a cylinder (r = 75 mm) and a truncated
   cone; on each, a band seam and a helix crossing the faces diagonally, 8 points picked
   unevenly 1-2 mm off the surface, no normals, key poses every 2 cm
   (``sewtwin.examples.mesh_cells``). Printed per seam: how far a degree-5 curve through the
   projected points alone leaves the analytic surface (the baseline), how far the planned
   samples are from it, and the needle's Z against the analytic inward normal, with and
   without following the surface between the key poses.
2. Normals: trimesh's face normals vs the interpolated vertex normals, against the analytic.
3. ``sewtwin check`` on the hat and on the hat moved out of reach, against full-path IK
   (every node) as the baseline, same run. Wall and CPU time: the machine is shared, say its
   load beside the figures.
4. ``--simulate``: ``sewtwin simulate`` on every mesh cell with the shipped arm and with
   pybullet_data's Franka Panda.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from sewtwin.cell import BUILTIN_HAT, load_cell
from sewtwin.examples.mesh_cells import analytic, mesh, mesh_cell, seam_points
from sewtwin.path.fit import fit_curve
from sewtwin.plan import make_plan
from sewtwin.surface import MeshSurface


def _angle_deg(q, inward):
    Z = Rotation.from_quat(q).apply([0.0, 0.0, 1.0])
    return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", Z, inward), -1, 1)))


def seams(tmp: Path, seed: int) -> None:
    print("seams on trimesh meshes (256 segments), 8 points 1-2 mm off, key poses every 2 cm")
    print(f"{'shape':9s} {'seam':5s} {'first fit off':>14s} {'planned off':>12s} "
          f"{'Z err':>10s} {'Z err keys only':>16s} {'nodes':>6s} {'plan ms':>8s}")
    for shape in ("cylinder", "cone"):
        cell = load_cell(mesh_cell(tmp, shape, np.random.default_rng(seed)))
        t0 = time.perf_counter()
        plan = make_plan(cell)
        ms = (time.perf_counter() - t0) * 1e3
        surf = MeshSurface(mesh(shape))
        for sp, seg in zip(plan.segments, cell.segments):
            if sp.kind != "sew":
                continue
            first = fit_curve(surf.closest(seg.points).point, degree=5, mode="interpolate",
                              parametrization="centripetal").curve
            off0, _ = analytic(shape, first.evaluate(np.linspace(0, 1, 4000)))
            off, inward = analytic(shape, sp.p_pbase)
            z = _angle_deg(sp.q_pbase, inward)
            z_keys = _angle_deg(sp.interp.interp(sp.samples.s), inward)
            print(f"{shape:9s} {sp.name:5s} {off0.max() * 1e3:11.3f} mm {off.max() * 1e6:9.2f} um "
                  f"{z.max():6.1e} deg {z_keys.max():12.3f} deg {sp.stats['surface_nodes']:6d} "
                  f"{ms:8.0f}")
    print("(limits: planned within 0.1 mm, Z within 0.5 deg; plan ms is the whole cell)")


def normals(seed: int) -> None:
    import trimesh

    print("\nnormals at 2000 random side points, max error against the analytic normal")
    for shape in ("cylinder", "cone"):
        rng = np.random.default_rng(seed)
        m = mesh(shape)
        surf = MeshSurface(m)
        p = seam_points(shape, rng, rng.uniform(0, 360, 2000), rng.uniform(0.02, 0.14, 2000))
        hit = surf.closest(p)
        _, inward = analytic(shape, hit.point)
        interp = np.degrees(np.arccos(np.clip(-np.einsum("ij,ij->i", hit.normal, inward), -1, 1)))
        _, _, tri = trimesh.proximity.closest_point(m, p)
        face = np.degrees(np.arccos(np.clip(-np.einsum("ij,ij->i", m.face_normals[tri], inward),
                                            -1, 1)))
        print(f"  {shape:9s} face normals {face.max():.3f} deg, interpolated {interp.max():.4f} deg")


def _timed(cmd):
    t0 = time.perf_counter()
    c0 = os.times()
    r = subprocess.run(cmd, capture_output=True, text=True)
    c1 = os.times()
    return r, time.perf_counter() - t0, (c1.children_user - c0.children_user
                                          + c1.children_system - c0.children_system)


def check_timing(tmp: Path) -> None:
    print(f"\nsewtwin check (load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
    d = yaml.safe_load(BUILTIN_HAT.read_text())
    d["T_world_temp"]["position_m"] = [1.2, -0.3, 0.25]
    far = tmp / "far.yaml"
    far.write_text(yaml.safe_dump(d, sort_keys=False))
    exe = [sys.executable, "-m", "sewtwin.cli"]
    for name, cell in (("hat", []), ("hat out of reach", [str(far)])):
        r, wall, cpu = _timed(exe + ["check"] + cell)
        n = sum(1 for ln in r.stdout.splitlines() if ln.startswith("PROBLEM"))
        base = [sys.executable, "-c", (
            "import sys; from sewtwin.cell import load_cell; from sewtwin.plan import plan_cell;"
            "from sewtwin.sim.scene import Scene; from sewtwin.sim.ik import solve_path;"
            f"c = load_cell({(cell or [None])[0]!r}); t = plan_cell(c);"
            "s = Scene(c); solve_path(s, t.T_world_needle, t.segment, home=c.arm.home, t=t.t,"
            " raise_on_failure=False)")]
        _, bwall, bcpu = _timed(base)
        print(f"  {name:17s} exit {r.returncode}, {n:2d} problem lines: {wall:5.2f} s wall, "
              f"{cpu:5.2f} s CPU; full-path IK (baseline) {bwall:5.2f} s wall, {bcpu:5.2f} s CPU;"
              f" ratio {bcpu / cpu:.2f}x")


def simulate_all(tmp: Path, seed: int) -> None:
    print(f"\nsewtwin simulate on the mesh cells (load {os.getloadavg()[0]:.1f})")
    for arm in ("shipped", "panda"):
        for shape in ("cylinder", "cone"):
            d = tmp / f"{arm}-{shape}"
            d.mkdir(exist_ok=True)
            cell = mesh_cell(d, shape, np.random.default_rng(seed), arm=arm)
            r, wall, _ = _timed([sys.executable, "-m", "sewtwin.cli", "simulate", str(cell),
                                 "--quiet", "--out", str(d / "rep")])
            fails = [ln.split()[1] for ln in r.stdout.splitlines() if ln.startswith("FAIL")]
            err = r.stderr.strip().splitlines()[-1][:160] if r.returncode == 2 else ""
            print(f"  {arm:8s} {shape:9s} exit {r.returncode} ({wall:.1f} s) "
                  f"{'fails: ' + ', '.join(fails) if fails else ''}{err}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--simulate", action="store_true")
    ap.add_argument("--seed", type=int, default=1234)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        seams(tmp, args.seed)
        normals(args.seed)
        check_timing(tmp)
        if args.simulate:
            simulate_all(tmp, args.seed)


if __name__ == "__main__":
    main()
