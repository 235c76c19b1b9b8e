"""The calibration markers of a layout as textured, visual-only bodies in the pybullet twin.

Each ChArUco board (with its white margin) and each single marker becomes a thin textured
quad (a mesh with explicit uv coordinates, so the texture lands exactly where the layout
says), plus one grey mounting plate under the boards. The bodies have no collision shape and
no mass; :meth:`MarkerBodies.place` moves them all to ``T_world_pbase @ T_pbase_item``.
Textures are PNG files written by OpenCV at an integer number of texels per marker bit.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from sewtwin.transforms import pose_from_transform

__all__ = ["write_texture", "MarkerBodies", "SURFACE_LIFT_M"]

SURFACE_LIFT_M = 0.0002   # m the prints float above the plate, so depth tests never tie


def write_texture(item, path, texels_per_bit: int = 32) -> tuple[float, float, float, float]:
    """Write the texture PNG of a board or marker; return its extent in the item frame.

    Parameters
    ----------
    item : sewtwin.calibration.layout.BoardSpec or MarkerSpec
    path : path-like
    texels_per_bit : int

    Returns
    -------
    (x0, y0, x1, y1) : float, m
        The rectangle the texture covers in the item frame (x right, y down the print).
    """
    import cv2

    from sewtwin.calibration.layout import BoardSpec, aruco_dictionary

    d = aruco_dictionary(item.dictionary)
    bits = d.markerSize + 2
    if isinstance(item, BoardSpec):
        tpm = texels_per_bit * bits / item.marker_m
        sq = int(round(item.square_m * tpm))
        mg = int(round(item.margin_m * tpm))
        img = item.cv_board().generateImage((item.squares[0] * sq + 2 * mg,
                                             item.squares[1] * sq + 2 * mg), marginSize=mg,
                                            borderBits=1)
        tpm = sq / item.square_m
        ext = (-mg / tpm, -mg / tpm, img.shape[1] / tpm - mg / tpm, img.shape[0] / tpm - mg / tpm)
    else:
        side = bits * texels_per_bit
        img = cv2.aruco.generateImageMarker(d, item.id, side, borderBits=1)
        q = 2 * texels_per_bit
        img = cv2.copyMakeBorder(img, q, q, q, q, cv2.BORDER_CONSTANT, value=255)
        tpm = side / item.size_m
        h = item.size_m / 2 + q / tpm
        ext = (-h, -h, h, h)
    if not cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)):
        raise OSError(f"cannot write texture {path}")
    return ext


class MarkerBodies:
    """Visual-only textured bodies for every board and marker of a layout.

    Parameters
    ----------
    client : int
        pybullet physics client id.
    layout : sewtwin.calibration.layout.MarkerLayout
    plate : bool
        Also add a grey mounting plate (5 mm thick, top at the boards' plane) under them.
    texture_dir : path-like, optional
        Where to write the texture PNGs (a temporary folder by default).
    """

    def __init__(self, client: int, layout, *, plate: bool = True, texture_dir=None) -> None:
        import pybullet as p

        self._p = p
        self.client = client
        self._tmp = None
        if texture_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="sewtwin-markers-")
            texture_dir = self._tmp.name
        tdir = Path(texture_dir)
        items = [(f"board_{b.name}", b, b.T_pbase_board) for b in layout.boards]
        items += [(f"marker_{m.id}", m, m.T_pbase_marker) for m in layout.markers]
        self.bodies: list[tuple[int, np.ndarray]] = []
        for name, item, T_pbase_item in items:
            png = tdir / f"{name}.png"
            x0, y0, x1, y1 = write_texture(item, png)
            # Quad in the item frame, lifted against -z (out of the print, towards a viewer).
            z = -SURFACE_LIFT_M
            verts = [[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]]
            # Texture v runs up the image in OpenGL; image row 0 is the print's top (y0).
            uvs = [[0, 1], [1, 1], [1, 0], [0, 0]]
            vis = p.createVisualShape(p.GEOM_MESH, vertices=verts, indices=[0, 2, 1, 0, 3, 2],
                                      uvs=uvs, normals=[[0, 0, -1]] * 4, rgbaColor=[1, 1, 1, 1],
                                      physicsClientId=client)
            body = p.createMultiBody(0, -1, vis, physicsClientId=client)
            tex = p.loadTexture(str(png), physicsClientId=client)
            p.changeVisualShape(body, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1],
                                physicsClientId=client)
            self.bodies.append((body, np.asarray(T_pbase_item, float)))
        if plate and layout.boards:
            pts = layout.points_pbase
            lo, hi = pts.min(axis=0) - 0.02, pts.max(axis=0) + 0.02
            ztop = float(np.median(pts[:, 2]))
            half = [(hi[0] - lo[0]) / 2, (hi[1] - lo[1]) / 2, 0.0025]
            vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half,
                                      rgbaColor=[0.45, 0.42, 0.38, 1], physicsClientId=client)
            body = p.createMultiBody(0, -1, vis, physicsClientId=client)
            T = np.eye(4)
            T[:3, 3] = [(hi[0] + lo[0]) / 2, (hi[1] + lo[1]) / 2, ztop - 0.0025]
            self.bodies.append((body, T))

    def place(self, T_world_pbase) -> None:
        """Move every body to ``T_world_pbase @ T_pbase_item`` ((4, 4), m)."""
        T_world_pbase = np.asarray(T_world_pbase, float)
        for body, T_pi in self.bodies:
            pos, quat = pose_from_transform(T_world_pbase @ T_pi)
            self._p.resetBasePositionAndOrientation(body, pos.tolist(), quat.tolist(),
                                                    physicsClientId=self.client)

    def close(self) -> None:
        """Remove the texture folder (the bodies go with the pybullet client)."""
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None
