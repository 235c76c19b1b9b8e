"""Template surfaces in pbase: closest points, smooth outward normals and ray hits.

Two kinds, one interface (:class:`Surface`):

``MeshSurface``
    A closed triangle mesh read from OBJ, STL or PLY through trimesh (``template: {kind:
    mesh, mesh: FILE, unit: m|mm}``). Closest points come from trimesh's proximity query;
    normals are the mesh's vertex normals interpolated barycentrically over the face that
    holds the point, with the vertices split at creases sharper than
    :data:`CREASE_ANGLE_DEG` (trimesh's ``smooth_shade``). So the normal is continuous
    across the faces of a smooth part of the template (a 256-segment cylinder's face normals
    are 0.70 deg off the true normal; the interpolated ones 0.014 deg), while a rim between a
    side and a cap stays sharp.
``EllipsoidCrownSurface``
    The built-in hat template (:class:`sewtwin.cell.TemplateSpec`, ``ellipsoid_crown``): a
    half ellipsoid crown on an elliptic band, with exact closest points (a bounded
    least-squares solve on each patch, seeded from a grid) and exact normals (the gradient of
    the implicit surface).

:func:`template_surface` gives the surface of a cell's template (cached on the spec).
Errors in a mesh file (unreadable, empty, open or non-manifold, implausible size for its
unit) are :class:`sewtwin.errors.ConfigError` naming ``template.mesh``.

Frames and units: everything is in pbase, metres; normals are unit vectors pointing out of
the template (into the room, the side the seam allowance stands on).
"""

from __future__ import annotations

import stat
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sewtwin.errors import ConfigError

__all__ = ["Surface", "SurfacePoints", "MeshSurface", "EllipsoidCrownSurface",
           "load_mesh_surface", "template_surface", "CREASE_ANGLE_DEG", "MESH_SIZE_RANGE_M",
           "MESH_UNITS", "MESH_MAX_BYTES", "MESH_MAX_FACES"]

#: Faces meeting at more than this angle (deg) keep separate normals at their shared edge.
CREASE_ANGLE_DEG = 30.0
#: A template's largest extent must lie in this range (m); outside it the unit is wrong.
MESH_SIZE_RANGE_M = (0.01, 2.0)
#: Faces in a coplanar group this many times smaller than the largest group at a vertex
#: are left out of that vertex's normal (:func:`_planar_vertex_normals`).
PLANAR_DOMINANCE = 10.0
_FLAT_COS = float(np.cos(1e-4))   # faces within 1e-4 rad of their group's normal
#: Largest mesh file read (bytes), checked before reading: 64 MiB (a binary STL of 1.3
#: million triangles).
MESH_MAX_BYTES = 64 * 2 ** 20
#: Most triangles in a template mesh (a binary STL's header count is checked before reading,
#: other files before processing): 1.31 million took 49 s and 1.3 GB to prepare.
MESH_MAX_FACES = 1_000_000
#: ``template.unit`` -> metres per file unit.
MESH_UNITS = {"m": 1.0, "mm": 1e-3}


@dataclass(frozen=True)
class SurfacePoints:
    """Closest surface points of a batch of query points.

    Attributes
    ----------
    point : (n, 3) ndarray, m
        Closest point on the surface, pbase.
    distance : (n,) ndarray, m
        Distance of each query point from the surface.
    normal : (n, 3) ndarray
        Unit outward normal at ``point`` (smooth across faces).
    """

    point: np.ndarray
    distance: np.ndarray
    normal: np.ndarray


class Surface:
    """Interface of a template surface in pbase (metres)."""

    kind: str = "surface"

    def closest(self, points) -> SurfacePoints:
        """Closest surface points, distances and outward normals of ``points`` (n, 3), m."""
        raise NotImplementedError

    def ray_first_hit(self, origin, dirs) -> np.ndarray:
        """Ray parameter of the first hit of ``origin + lam * dirs`` (inf for a miss).

        Parameters
        ----------
        origin : (3,) array_like, m, pbase
        dirs : (k, 3) array_like
            Ray directions (any length > 0); ``lam`` is in units of these vectors.

        Returns
        -------
        (k,) ndarray
        """
        raise NotImplementedError

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) axis-aligned bounds in pbase, m."""
        raise NotImplementedError

    def triangles(self) -> tuple[np.ndarray, np.ndarray]:
        """A triangle mesh of the surface for drawing: vertices (v, 3) m, faces (f, 3)."""
        raise NotImplementedError


def _as_points(points) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.ndim == 1:
        p = p[None]
    if p.ndim != 2 or p.shape[1] != 3 or not np.all(np.isfinite(p)):
        raise ValueError(f"Expected finite points with shape (n, 3), got {np.shape(points)}")
    return p


# ----------------------------------------------------------------------------- mesh
class MeshSurface(Surface):
    """A closed triangle mesh in pbase (m), see the module docstring.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Watertight, consistently wound, in metres (use :func:`load_mesh_surface` for files).
    source : str, optional
        Where it came from (for messages).
    """

    kind = "mesh"

    def __init__(self, mesh, source: str = "") -> None:
        from trimesh.graph import smooth_shade

        if mesh.volume < 0:
            mesh = mesh.copy()
            mesh.invert()   # outward normals: trimesh's face normals follow the winding
        self.mesh = mesh
        self.source = source
        smooth = smooth_shade(mesh, angle=np.radians(CREASE_ANGLE_DEG), facet_minarea=None)
        order = np.concatenate(smooth.metadata["original_components"]) \
            if "original_components" in smooth.metadata else np.arange(len(mesh.faces))
        if len(order) != len(mesh.faces):
            raise ValueError("internal: smooth shading lost faces")
        inv = np.empty(len(order), dtype=np.intp)
        inv[order] = np.arange(len(order))
        corners = np.asarray(smooth.faces)[inv]          # (f, 3) split-vertex ids
        normals = _planar_vertex_normals(mesh, corners, np.asarray(smooth.vertex_normals))
        # corner normals (f, 3 corners, 3) of the original faces, split at creases only
        self._corner_normals = normals[corners]

    @property
    def bounds(self) -> np.ndarray:
        return np.asarray(self.mesh.bounds, dtype=float)

    def closest(self, points) -> SurfacePoints:
        import trimesh

        p = _as_points(points)
        c, d, tri = trimesh.proximity.closest_point(self.mesh, p)
        return SurfacePoints(point=np.asarray(c, float), distance=np.asarray(d, float),
                             normal=self._normals_on_faces(c, tri))

    def _normals_on_faces(self, c, tri) -> np.ndarray:
        import trimesh

        bary = trimesh.triangles.points_to_barycentric(self.mesh.triangles[tri], c)
        bary = np.clip(bary, 0.0, None)   # rounding can leave a corner weight at -1e-17
        n = np.einsum("nk,nkj->nj", bary, self._corner_normals[tri])
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def ray_first_hit(self, origin, dirs) -> np.ndarray:
        o = np.asarray(origin, float).reshape(3)
        d = np.asarray(dirs, float).reshape(-1, 3)
        lam = np.full(len(d), np.inf)
        if len(d) == 0:
            return lam
        loc, ray, _ = self.mesh.ray.intersects_location(np.broadcast_to(o, d.shape), d,
                                                        multiple_hits=False)
        if len(ray):
            along = np.einsum("ij,ij->i", loc - o, d[ray]) / np.einsum("ij,ij->i", d[ray],
                                                                        d[ray])
            np.minimum.at(lam, ray, along)
        return lam

    def triangles(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.mesh.vertices, float), np.asarray(self.mesh.faces)


def _planar_vertex_normals(mesh, corners: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Vertex normals (v, 3) that ignore much smaller faces beside large ones.

    CAD meshes tessellate a flat face into a few large triangles and the fillet beside it
    into many thin ones; a convex hull of rounded corners has long strips along its edges
    and tiny faces at its corners. An averaged vertex normal on such a border leans toward
    the small faces, and barycentric interpolation spreads the lean over the whole large
    triangle next to it (a rounded box's flat faces read 1.2 deg off mid-face, its edge
    fillets 1.1 deg). Where the faces meet tangentially, the true normal on the border is
    the large faces' own. So at each vertex, faces whose coplanar group (trimesh's facets;
    a lone face is its own group) is smaller than 1/:data:`PLANAR_DOMINANCE` of the largest
    flat group there (two or more faces within 1e-4 rad of one plane) are left out of the
    angle-weighted average; a vertex among lone faces of uneven size (a curved patch) is
    left as it is. Evenly tessellated surfaces (a 256-segment cylinder's side strips, a
    revolved cap's rings, UV and icospheres) keep trimesh's normals.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    corners : (f, 3) int ndarray
        Each original face's vertex ids in the crease-split vertex set.
    normals : (v, 3) ndarray
        Angle-weighted normals of the split vertices (trimesh's).
    """
    nf = len(mesh.faces)
    area = np.asarray(mesh.area_faces, float).copy()
    flat = np.zeros(nf)          # area of the face's coplanar group of two or more faces
    fn = np.asarray(mesh.face_normals)
    for k, faces in enumerate(mesh.facets):
        # trimesh groups nearly coplanar faces (a UV sphere's pole fan is one "facet");
        # only truly flat groups count here
        if np.min(fn[faces] @ mesh.facets_normal[k]) >= _FLAT_COS:
            area[faces] = flat[faces] = mesh.facets_area[k]
    face = np.repeat(np.arange(nf), 3)
    vert = corners.ravel()
    a = area[face]
    best = np.zeros(len(normals))
    np.maximum.at(best, vert, flat[face])     # the largest flat group at each vertex
    small = a * PLANAR_DOMINANCE < best[vert]
    touched = np.unique(vert[small])
    if touched.size == 0:
        return normals
    keep = ~small & np.isin(vert, touched)
    w = np.asarray(mesh.face_angles, float).ravel()[keep]
    acc = np.zeros((len(normals), 3))
    np.add.at(acc, vert[keep], w[:, None] * np.asarray(mesh.face_normals)[face[keep]])
    out = normals.copy()
    out[touched] = acc[touched] / np.linalg.norm(acc[touched], axis=1, keepdims=True)
    return out


def load_mesh_surface(path, unit: str = "m", *, cell_file=None,
                      field: str = "template.mesh", line: int | None = None) -> MeshSurface:
    """Read and check a template mesh (OBJ, STL, PLY) through trimesh.

    Parameters
    ----------
    path : path-like
        The mesh file.
    unit : {"m", "mm"}
        Unit of the file's coordinates; the surface is in metres.
    cell_file, field, line
        Where the error messages point (the cell file's ``template.mesh``).

    Returns
    -------
    MeshSurface

    Raises
    ------
    ConfigError
        One line: file missing or unreadable, no faces, not a closed manifold (edges not
        shared by exactly two faces), inconsistent winding, or a largest extent outside
        :data:`MESH_SIZE_RANGE_M` for the declared unit.
    """
    import trimesh

    path = Path(path)

    def err(msg: str) -> ConfigError:
        return ConfigError(msg, file=cell_file, field=field, line=line)

    if unit not in MESH_UNITS:
        raise err(f"expected unit one of {', '.join(MESH_UNITS)}, got {unit!r}")
    suffix = path.suffix.lower().lstrip(".")
    try:
        st = path.stat()
    except FileNotFoundError:
        raise err(f"mesh file {str(path)!r} not found") from None
    except (OSError, RuntimeError) as e:   # a symlink loop, no permission to look
        raise err(f"cannot read mesh file {str(path)!r}: {e.strerror or e}"
                  if isinstance(e, OSError) else
                  f"cannot read mesh file {str(path)!r}: {e}") from None
    if stat.S_ISDIR(st.st_mode):
        raise err(f"mesh file {str(path)!r} is a folder; expected an OBJ, STL or PLY file")
    if not stat.S_ISREG(st.st_mode):
        raise err(f"mesh file {str(path)!r} is not a regular file (a device or a pipe); "
                  f"expected an OBJ, STL or PLY file")
    if suffix not in ("obj", "stl", "ply"):
        raise err(f"expected an OBJ, STL or PLY mesh file, got {path.name!r}")
    if st.st_size > MESH_MAX_BYTES:
        raise err(f"mesh {path.name!r} is {st.st_size} bytes; at most {MESH_MAX_BYTES} bytes "
                  f"({MESH_MAX_BYTES // 2 ** 20} MiB) are read")
    if suffix == "stl":
        _check_stl_kind(path, st.st_size, err)
    elif suffix == "obj":
        _check_text_start(path, err, "an OBJ is text")
    try:
        # unprocessed first: processing drops faces on non-finite vertices, which then
        # read as holes in the surface
        mesh = trimesh.load(str(path), file_type=suffix, force="mesh", process=False)
    except ImportError as e:
        # trimesh guesses the encoding of text that is not UTF-8 with an optional package;
        # whether it is installed must not change the answer
        raise err(f"cannot read mesh {path.name!r} as {suffix.upper()}: its text is not "
                  f"UTF-8") from e
    except Exception as e:  # trimesh raises many kinds on a bad file; all mean unreadable
        raise err(f"cannot read mesh {path.name!r} as {suffix.upper()} "
                  f"({e.__class__.__name__}: {str(e).splitlines()[0] if str(e) else ''})") \
            from e
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise err(f"mesh {path.name!r} has no faces; expected a closed triangle surface")
    bad = np.flatnonzero(~np.all(np.isfinite(mesh.vertices), axis=1))
    if bad.size:
        raise err(f"mesh {path.name!r} has {bad.size} vertex(es) with non-finite coordinates "
                  f"(nan or inf); expected finite numbers")
    if len(mesh.faces) > MESH_MAX_FACES:
        raise err(f"mesh {path.name!r} has {len(mesh.faces)} triangles; at most "
                  f"{MESH_MAX_FACES} are read (decimate it)")
    mesh.process()
    # The shape alone: an OBJ's texture coordinates (and per-corner normals) split its
    # vertices along UV seams, which then read as holes (pybullet_data's cube.obj: 24 open
    # edges; most textured exports are refused otherwise).
    mesh.merge_vertices(merge_tex=True, merge_norm=True)
    if len(mesh.faces) == 0:
        raise err(f"mesh {path.name!r} has no faces; expected a closed triangle surface")
    _, counts = np.unique(mesh.edges_sorted, axis=0, return_counts=True)
    open_edges = int(np.sum(counts != 2))
    if open_edges:
        raise err(f"mesh {path.name!r} is not a closed manifold surface: {open_edges} edge(s) "
                  f"not shared by exactly two faces; expected a watertight solid")
    if not mesh.is_winding_consistent:
        raise err(f"mesh {path.name!r} has inconsistently oriented faces; expected one "
                  f"winding throughout (outward normals)")
    mesh.apply_scale(MESH_UNITS[unit])
    size = float(np.max(mesh.extents))
    lo, hi = MESH_SIZE_RANGE_M
    if not lo <= size <= hi:
        other = "mm" if unit == "m" else "m"
        raise err(f"mesh {path.name!r} is {size:.6g} m across in unit {unit!r}; expected a "
                  f"template {lo} to {hi} m across: is its unit {other!r}?")
    if abs(mesh.volume) < 1e-12:
        raise err(f"mesh {path.name!r} encloses no volume; expected a solid template")
    return MeshSurface(mesh, source=str(path))


def _check_stl_kind(path: Path, size: int, err) -> None:
    """Refuse an STL that is neither binary (its size matches its header) nor ASCII text.

    trimesh reads anything that fails the binary check as ASCII, and decodes bytes that
    are not UTF-8 only if an optional package is installed; checked here so that garbage
    gets one answer naming the file and what it is not.
    """
    with open(path, "rb") as f:
        head = f.read(84)
    count = int(np.frombuffer(head, dtype="<u4", offset=80)[0]) if len(head) == 84 else 0
    if len(head) == 84 and size == 84 + 50 * count:
        if count > MESH_MAX_FACES:
            raise err(f"mesh {path.name!r} has {count} triangles; at most {MESH_MAX_FACES} "
                      f"are read (decimate it)")
        return
    binary = (f"its {size} bytes do not match the {count} triangles its header gives"
              if len(head) == 84 else f"{size} bytes is shorter than the 84-byte header")
    _check_text_start(path, err, f"not a binary STL ({binary}) nor an ASCII STL")


def _check_text_start(path: Path, err, what: str) -> None:
    """Refuse a file whose first 4 KiB are not UTF-8 text (``what`` says why text)."""
    with open(path, "rb") as f:
        text = f.read(4096)
    try:
        text.decode("utf-8")
    except UnicodeDecodeError as e:
        if e.start < len(text) - 4:     # not a multi-byte character cut at the end
            raise err(f"mesh {path.name!r}: {what}, and byte {e.start} is not UTF-8 "
                      f"text") from None


# ----------------------------------------------------------------------------- analytic
class EllipsoidCrownSurface(Surface):
    """The built-in hat template: half ellipsoid crown on an elliptic band (pbase, m).

    Crown ``(x/a)^2 + (y/b)^2 + ((z - brim_z)/h)^2 = 1`` for ``z >= brim_z``; band
    ``(x/a)^2 + (y/b)^2 = 1`` for ``brim_z - band_height <= z <= brim_z``. The two share
    their normal along the brim seam (both horizontal there), so the normal is continuous.

    Parameters
    ----------
    semi_axes : (2,) array_like, m
    height, brim_z, band_height : float, m
    """

    kind = "ellipsoid_crown"
    _GRID = (256, 64, 16)   # seeds: around, up the crown, up the band

    def __init__(self, semi_axes, height: float, brim_z: float, band_height: float) -> None:
        from scipy.spatial import cKDTree

        self.a, self.b = (float(x) for x in semi_axes)
        self.h, self.z0, self.band = float(height), float(brim_z), float(band_height)
        n_phi, n_beta, n_z = self._GRID
        phi = np.linspace(-np.pi, np.pi, n_phi, endpoint=False)
        beta = np.linspace(0.0, np.pi / 2, n_beta)
        zz = np.linspace(self.z0 - self.band, self.z0, n_z)
        P, B = np.meshgrid(phi, beta, indexing="ij")
        crown = np.stack([P.ravel(), B.ravel()], axis=1)
        P2, Z2 = np.meshgrid(phi, zz, indexing="ij")
        band = np.stack([P2.ravel(), Z2.ravel()], axis=1)
        self._seeds = [(0, crown), (1, band)]
        self._trees = [cKDTree(self._eval(0, crown)), cKDTree(self._eval(1, band))]

    def _eval(self, patch: int, uv: np.ndarray) -> np.ndarray:
        phi, w = uv[:, 0], uv[:, 1]
        if patch == 0:
            return np.stack([self.a * np.cos(w) * np.cos(phi), self.b * np.cos(w) * np.sin(phi),
                             self.z0 + self.h * np.sin(w)], axis=1)
        return np.stack([self.a * np.cos(phi), self.b * np.sin(phi), w], axis=1)

    def _bounds_uv(self, patch: int):
        if patch == 0:
            return (np.array([-np.inf, 0.0]), np.array([np.inf, np.pi / 2]))
        return (np.array([-np.inf, self.z0 - self.band]), np.array([np.inf, self.z0]))

    def normals_at(self, points_on) -> np.ndarray:
        """Outward unit normals (n, 3) at points on the surface (n, 3), m."""
        p = _as_points(points_on)
        g = np.stack([p[:, 0] / self.a ** 2, p[:, 1] / self.b ** 2,
                      np.where(p[:, 2] > self.z0, (p[:, 2] - self.z0) / self.h ** 2, 0.0)],
                     axis=1)
        return g / np.linalg.norm(g, axis=1, keepdims=True)

    def _jac(self, patch: int, uv: np.ndarray) -> np.ndarray:
        """(n, 3, 2) derivatives of the patch map by (phi, w)."""
        phi, w = uv[:, 0], uv[:, 1]
        J = np.zeros((len(uv), 3, 2))
        if patch == 0:
            J[:, 0, 0] = -self.a * np.cos(w) * np.sin(phi)
            J[:, 1, 0] = self.b * np.cos(w) * np.cos(phi)
            J[:, 0, 1] = -self.a * np.sin(w) * np.cos(phi)
            J[:, 1, 1] = -self.b * np.sin(w) * np.sin(phi)
            J[:, 2, 1] = self.h * np.cos(w)
        else:
            J[:, 0, 0] = -self.a * np.sin(phi)
            J[:, 1, 0] = self.b * np.cos(phi)
            J[:, 2, 1] = 1.0
        return J

    def _solve_patch(self, patch: int, p: np.ndarray, uv: np.ndarray) -> np.ndarray:
        # Gauss-Newton (Levenberg-damped) on |S(uv) - p|^2, vectorised over the points. It
        # converges at the rate distance / radius of curvature: a few steps for points
        # within millimetres of the surface, where it is used.
        # Far from the surface (inside a strongly curved part) a full step can overshoot:
        # steps are halved until the distance does not grow. Points a patch is far from
        # converge slowly on it, but then another patch (or nothing within
        # millimetres) is the answer, so 40 steps do.
        lo, hi = self._bounds_uv(patch)
        r = self._eval(patch, uv) - p
        f = np.einsum("nk,nk->n", r, r)
        for _ in range(40):
            J = self._jac(patch, uv)
            A = np.einsum("nki,nkj->nij", J, J) + 1e-18 * np.eye(2)
            g = np.einsum("nki,nk->ni", J, r)
            step = np.linalg.solve(A, g[..., None])[..., 0]
            alpha = np.ones(len(uv))
            for _ in range(40):
                trial = np.clip(uv - alpha[:, None] * step, lo, hi)
                rt = self._eval(patch, trial) - p
                ft = np.einsum("nk,nk->n", rt, rt)
                worse = ft > f
                if not np.any(worse):
                    break
                alpha = np.where(worse, 0.5 * alpha, alpha)
            moved = np.linalg.norm(rt - r, axis=1)      # how far the surface point moved (m)
            uv, r, f = trial, rt, np.minimum(ft, f)
            if np.max(moved) < 1e-13:
                break
        return uv

    def closest(self, points) -> SurfacePoints:
        p = _as_points(points)
        best = np.empty((len(p), 3))
        dist = np.full(len(p), np.inf)
        for patch, (_, uv_seed) in enumerate(self._seeds):
            _, idx = self._trees[patch].query(p)
            uv = self._solve_patch(patch, p, uv_seed[idx].copy())
            c = self._eval(patch, uv)
            d = np.linalg.norm(c - p, axis=1)
            better = d < dist
            dist[better], best[better] = d[better], c[better]
        return SurfacePoints(point=best, distance=dist, normal=self.normals_at(best))

    def ray_first_hit(self, origin, dirs) -> np.ndarray:
        # Faceted (256 around, 64 up: within 0.1 mm of the surface); the calibration
        # renderer has its own exact caster for this shape (calibration.synthetic).
        if getattr(self, "_mesh_surface", None) is None:
            import trimesh

            V, F = self.triangles(256, 64)
            self._mesh_surface = MeshSurface(trimesh.Trimesh(V, F, process=True))
        return self._mesh_surface.ray_first_hit(origin, dirs)

    @property
    def bounds(self) -> np.ndarray:
        return np.array([[-self.a, -self.b, self.z0 - self.band],
                         [self.a, self.b, self.z0 + self.h]])

    def triangles(self, n_around: int = 64, n_up: int = 16) -> tuple[np.ndarray, np.ndarray]:
        phi = np.linspace(-np.pi, np.pi, n_around, endpoint=False)
        rings = [(1, self.z0 - self.band)] + [(0, w) for w in
                                              np.linspace(0, np.pi / 2, n_up)[:-1]]
        V = []
        for patch, w in rings:
            V.append(self._eval(patch, np.stack([phi, np.full_like(phi, w)], axis=1)))
        V.append(np.array([[0.0, 0.0, self.z0 + self.h], [0.0, 0.0, self.z0 - self.band]]))
        V = np.concatenate(V)
        n = n_around
        foot = len(V) - 1
        F = [(foot, (k + 1) % n, k) for k in range(n)]      # bottom lid (closed solid)
        for r in range(len(rings) - 1):
            for k in range(n):
                a0, a1 = r * n + k, r * n + (k + 1) % n
                F += [(a0, a1, a1 + n), (a0, a1 + n, a0 + n)]
        apex, o = len(V) - 2, (len(rings) - 1) * n
        F += [(o + k, o + (k + 1) % n, apex) for k in range(n)]
        return V, np.asarray(F)


def template_surface(template, cell_file=None) -> Surface:
    """The :class:`Surface` of a cell's :class:`sewtwin.cell.TemplateSpec`.

    A mesh template's surface is loaded once when the cell is loaded and kept on the spec;
    a spec built by hand is loaded here (and raises :class:`ConfigError` for a bad mesh).
    """
    cached = getattr(template, "surface", None)
    if cached is not None:
        return cached
    if template.kind == "mesh":
        return load_mesh_surface(template.mesh, getattr(template, "unit", "m"),
                                 cell_file=cell_file)
    if template.kind == "ellipsoid_crown":
        return EllipsoidCrownSurface(template.semi_axes, template.height, template.brim_z,
                                     template.band_height)
    raise ValueError(f"unknown template kind {template.kind!r}")
