"""Example cells on CAD-like meshes: a cylinder and a truncated cone made with trimesh.

``python -m sewtwin.examples.mesh_cells DIR [--arm shipped|panda]`` writes ``cylinder.stl``,
``cone.stl`` and a cell for each into DIR: two seams on the side of the template (a band and
a helix crossing the mesh faces diagonally), each given as 8 points picked unevenly and 1-2
mm off the surface, with no normals: ``on_surface: true`` and ``key_poses: {every_m: 0.02}``
do the rest. The positioner turns the template under the needle while it sews (velocity
schedules joined by a blend, with ``previous``).

The meshes come from trimesh's own constructors (256 segments around), not from sewtwin;
tests and ``bench/bench_surface.py`` measure the planned seams against the analytic shapes
(:func:`analytic`).
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import yaml

from sewtwin.cell import BUILTIN_HAT

R_CYL = 0.075          # m
HEIGHT = 0.16          # m
R_CONE = (0.09, 0.06)  # m, bottom and top radius
SECTIONS = 256
# Seam points as a person picks them: unevenly spaced (deg around the axis). A degree-5
# curve through them alone leaves the surface by about 2 mm between them.
#: T_world_temp of the positioner (m) for the Panda cells, per shape.
PANDA_PLACE = {"cylinder": [0.85, -0.1, 0.35], "cone": [0.85, -0.2, 0.25]}
PICKED_DEG = 100.0 + np.array([0.0, 4.0, 25.0, 40.0, 50.0, 75.0, 88.0, 100.0])


def mesh(shape: str):
    """The trimesh mesh of ``shape`` ("cylinder" or "cone"), base at z = 0, axis +z, metres."""
    import trimesh

    if shape == "cylinder":
        m = trimesh.creation.cylinder(radius=R_CYL, height=HEIGHT, sections=SECTIONS)
        m.apply_translation([0, 0, HEIGHT / 2])
        return m
    r0, r1 = R_CONE
    return trimesh.creation.revolve(np.array([[0, 0], [r0, 0], [r1, HEIGHT], [0, HEIGHT]]),
                                    sections=SECTIONS)


def radius(shape: str, z):
    z = np.asarray(z, float)
    if shape == "cylinder":
        return R_CYL + 0 * z
    return R_CONE[0] + (R_CONE[1] - R_CONE[0]) * z / HEIGHT


def analytic(shape: str, p):
    """Distance of points (n, 3) from the analytic side surface (m) and its inward normal."""
    p = np.asarray(p, float)
    r = np.linalg.norm(p[:, :2], axis=1)
    slope = (radius(shape, HEIGHT) - radius(shape, 0.0)) / HEIGHT   # dr/dz
    # side: r - r(z) = 0; outward normal (cos, sin, -slope) / norm; distance along it
    c = np.sqrt(1 + slope ** 2)
    dist = (r - radius(shape, p[:, 2])) / c
    n_out = np.c_[p[:, 0] / r, p[:, 1] / r, -slope * np.ones(len(p))] / c
    return np.abs(dist), -n_out


def seam_points(shape: str, rng, phi_deg, z, off_range=(0.001, 0.002)):
    """Seam points at angles ``phi_deg`` and heights ``z``, each 1-2 mm off the surface."""
    phi = np.radians(np.asarray(phi_deg, float))
    z = np.broadcast_to(np.asarray(z, float), phi.shape)
    off = rng.uniform(*off_range, len(phi)) * rng.choice([-1.0, 1.0], len(phi))
    slope = (radius(shape, HEIGHT) - radius(shape, 0.0)) / HEIGHT
    n = np.c_[np.cos(phi), np.sin(phi), -slope + 0 * phi] / np.sqrt(1 + slope ** 2)
    on = np.c_[radius(shape, z) * np.cos(phi), radius(shape, z) * np.sin(phi), z]
    return on + off[:, None] * n


def mesh_cell(tmp: Path, shape: str, rng, *, ext: str = "stl", arm: str = "shipped",
              turn: bool = True, diagonal_only: bool = False) -> Path:
    """Write a mesh file and a cell with a band seam and a diagonal seam on it.

    The band runs around the side at z = 0.08 m (phi 100..200 deg), the diagonal one rises
    from z = 0.10 to 0.14 m over the next 100 deg, crossing the mesh's faces diagonally.
    Both: 8 points 1-2 mm off the surface, no normals, key poses every 2 cm. With ``turn``
    the positioner turns the template under the needle while it sews (velocity schedules
    joined by a blend and ``previous``); without, it holds still.
    """
    m = mesh(shape)
    mesh_file = tmp / f"{shape}.{ext}"
    m.export(str(mesh_file))
    hat = yaml.safe_load(BUILTIN_HAT.read_text())
    cell = {k: copy.deepcopy(hat[k]) for k in ("arm", "positioner", "T_world_temp", "process")}
    cell["arm"].pop("home_rad")
    if arm == "panda":
        cell["arm"] = {"urdf": "pybullet_data:franka_panda/panda.urdf",
                       "flange_link": "panda_link8",
                       "tool": {"position_m": [0, 0, 0.2], "quaternion_xyzw": [0, 0, 0, 1]}}
        # where the Panda's wrist stays clear of its joint 5/7 limits and the singularity
        # between them along both seams (found by `sewtwin check`; many places are not)
        cell["T_world_temp"] = {"position_m": PANDA_PLACE[shape], "quaternion_xyzw": [0, 0, 0, 1]}
    cell["name"] = f"{shape}-{arm}"
    cell["template"] = {"kind": "mesh", "mesh": mesh_file.name, "unit": "m"}
    phi = PICKED_DEG
    band = seam_points(shape, rng, phi, 0.08)
    # a helix: the height rises with the angle (0.04 m over 100 deg)
    diag = seam_points(shape, rng, phi + 100, 0.10 + 0.04 * (phi - phi[0]) / 100.0)
    tw = cell["T_world_temp"]["position_m"]
    psi = float(np.arctan2(-tw[1], -tw[0]))   # the arm base seen from the positioner
    span = np.radians(100.0)
    V = 0.05

    def length(p):
        return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))

    if turn:
        # theta1 = psi - phi keeps the needle facing the arm while the template turns
        sched = [{"velocity": {"start_rad": [psi - np.radians(phi[0]), 0.0],
                               "rate_rad_per_s": [-span / (length(band) / V), 0.0]}},
                 {"blend_rad": {"from": "previous", "to": [psi - np.radians(phi[-1]), 0.0]}},
                 {"velocity": {"start_rad": "previous",
                               "rate_rad_per_s": [-span / (length(diag) / V), 0.0]}}]
    else:
        sched = [{"hold_rad": [psi - np.radians(200.0), 0.0]}, {"hold_rad": "previous"},
                 {"hold_rad": "previous"}]
    seams = [
        {"name": "band", "kind": "sew", "positioner": sched[0], "on_surface": True,
         "points_m": band.tolist(), "key_poses": {"every_m": 0.02}},
        {"name": "lift", "kind": "transition", "positioner": sched[1]},
        {"name": "diag", "kind": "sew", "positioner": sched[2], "on_surface": True,
         "points_m": diag.tolist(), "key_poses": {"every_m": 0.02}},
    ]
    if diagonal_only:
        seams = [dict(seams[2], positioner=sched[0] if not turn else
                      {"velocity": {"start_rad": [psi - np.radians(200.0), 0.0],
                                    "rate_rad_per_s": [-span / (length(diag) / V), 0.0]}})]
    cell["segments"] = seams
    path = tmp / f"{shape}-{arm}.yaml"
    cell = json.loads(json.dumps(cell, default=float))   # plain floats for the YAML
    path.write_text(yaml.safe_dump(cell, sort_keys=False))
    return path


def main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m sewtwin.examples.mesh_cells",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="folder for the meshes and cells")
    ap.add_argument("--arm", choices=("shipped", "panda"), default="shipped")
    ap.add_argument("--seed", type=int, default=1234)
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for shape in ("cylinder", "cone"):
        print(mesh_cell(args.out, shape, np.random.default_rng(args.seed), arm=args.arm))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
