"""An independent image simulator for validating calibration: homography-warped boards.

It shares no code with :mod:`sewtwin.calibration.render` (the ray-casting renderer behind
``calibrate rehearse``), so that an error in one cannot hide in both. The recipe is the one
issue 11 used to test the calibration from outside:

1. each ChArUco board is a texture made by OpenCV's ``CharucoBoard.generateImage`` at a fine
   texel (0.1 mm by default);
2. it is warped with :func:`cv2.warpPerspective` (bilinear) through its exact plane-to-image
   homography into an undistorted, ``s x s`` supersampled canvas (painter's order, far
   first), and the template's convex silhouette is painted over boards it hides;
3. lens distortion is applied by :func:`cv2.remap`: every sub-pixel of the distorted image
   looks up its undistorted position (:func:`cv2.undistortPoints`, iterated to 1e-12);
4. the supersampled image is box-averaged to the sensor (:data:`cv2.INTER_AREA` by ``s``),
   blurred (Gaussian, sigma in px) and given Gaussian grey noise.

Pixel convention: OpenCV's (pixel centres on integer coordinates); a sub-pixel ``a`` of the
supersampled image is at sensor coordinate ``(a + 0.5) / s - 0.5``.

Besides the renderer, the module draws the scenes of the bench and the tests: board images
for ``calibrate intrinsics`` (:func:`board_poses`), a fixed-camera session
(:func:`fixed_session`) and a camera-on-the-flange session (:func:`flange_session`), and
writes them as folders the CLI reads (:func:`write_board_folder`, :func:`write_session`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from sewtwin.calibration.layout import BoardSpec, MarkerLayout
from sewtwin.positioner import forward_kinematics

__all__ = ["ISSUE_DIST", "ISSUE_SIZE", "SimCamera", "render_boards", "board_texture",
           "board_poses", "fixed_session", "flange_session", "write_board_folder",
           "write_session", "hat_hull_points", "look_at_cam"]

# Issue 11's camera: 1440 x 1080 px, distortion k1 k2 p1 p2 k3.
ISSUE_SIZE = (1440, 1080)
ISSUE_DIST = (-0.16, 0.085, 4e-4, -3e-4, -0.015)
PAPER, INK, PLATE = 225.0, 30.0, 105.0   # grey levels


@dataclass(frozen=True)
class SimCamera:
    """The true camera: K (3, 3) px, OpenCV distortion (k,), size (width, height) px."""

    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.asarray(ISSUE_DIST, float))
    size: tuple[int, int] = ISSUE_SIZE

    @classmethod
    def issue(cls, f_px: float = 1200.0, c_off_px=(4.3, -3.7)) -> "SimCamera":
        """Issue 11's camera with focal length ``f_px`` and the principal point off centre."""
        w, h = ISSUE_SIZE
        K = np.array([[f_px, 0.0, (w - 1) / 2 + c_off_px[0]],
                      [0.0, f_px * 1.0007, (h - 1) / 2 + c_off_px[1]], [0.0, 0.0, 1.0]])
        return cls(K=K)


@lru_cache(maxsize=16)
def _texture(dictionary: str, squares: tuple, square_m: float, marker_m: float,
             ids: tuple, margin_m: float, texel_m: float):
    import cv2

    board = cv2.aruco.CharucoBoard(squares, square_m, marker_m,
                                   cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco,
                                                                             dictionary)),
                                   np.asarray(ids, np.int32))
    sq = square_m / texel_m
    mg = margin_m / texel_m
    if abs(sq - round(sq)) > 1e-6 or abs(mg - round(mg)) > 1e-6:
        raise ValueError("Expected square and margin sizes that are whole numbers of texels")
    sq, mg = int(round(sq)), int(round(mg))
    img = board.generateImage((squares[0] * sq + 2 * mg, squares[1] * sq + 2 * mg),
                              marginSize=mg, borderBits=1)
    tex = np.where(img > 127, PAPER, INK).astype(np.float32)
    # Texel (i, j) centre -> board metres: ((i + 0.5 - mg) * t, (j + 0.5 - mg) * t).
    A = np.array([[texel_m, 0, (0.5 - mg) * texel_m], [0, texel_m, (0.5 - mg) * texel_m],
                  [0, 0, 1.0]])
    return tex, A


def board_texture(board: BoardSpec, texel_m: float = 1e-4):
    """Texture (th, tw) float32 grey levels of a board and the (3, 3) map texel px -> board m."""
    return _texture(board.dictionary, tuple(board.squares), float(board.square_m),
                    float(board.marker_m), tuple(int(i) for i in board.ids),
                    float(board.margin_m), float(texel_m))


@lru_cache(maxsize=4)
def _distortion_map(K_b: bytes, d_b: bytes, w: int, h: int, s: int):
    """remap tables (h*s, w*s) float32 (distorted sub-pixel -> undistorted canvas sub-pixel)
    and the canvas padding (px, py) they need on each side."""
    import cv2

    K = np.frombuffer(K_b).reshape(3, 3)
    dist = np.frombuffer(d_b)
    # The undistortion is smooth: solve it on every 4th sub-pixel (and the last) and
    # interpolate bilinearly (error ~1e-4 px for the issue's lens), 16x fewer solves.
    step = 4
    ga = np.r_[np.arange(0, w * s, step), w * s - 1]
    gb = np.r_[np.arange(0, h * s, step), h * s - 1]
    uu, vv = np.meshgrid((ga + 0.5) / s - 0.5, (gb + 0.5) / s - 0.5)
    pts = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    g = cv2.undistortPoints(pts, K, dist, None, None, None, crit).reshape(len(gb), len(ga), 2)
    fa = np.interp(np.arange(w * s), ga, np.arange(len(ga))).astype(np.float32)
    fb = np.interp(np.arange(h * s), gb, np.arange(len(gb))).astype(np.float32)
    FA, FB = np.meshgrid(fa, fb)
    xy = np.stack([cv2.remap(np.ascontiguousarray(g[..., i]).astype(np.float64).astype(
        np.float32), FA, FB, cv2.INTER_LINEAR) for i in (0, 1)], axis=-1).astype(float)
    Kc = _canvas_K(K, s, (0, 0))
    mx = Kc[0, 0] * xy[..., 0] + Kc[0, 1] * xy[..., 1] + Kc[0, 2]
    my = Kc[1, 1] * xy[..., 1] + Kc[1, 2]
    px = int(np.ceil(max(0.0, -mx.min(), mx.max() - (w * s - 1)))) + 4
    py = int(np.ceil(max(0.0, -my.min(), my.max() - (h * s - 1)))) + 4
    return (mx + px).astype(np.float32), (my + py).astype(np.float32), (px, py)


def _canvas_K(K, s: int, pad) -> np.ndarray:
    """Camera matrix of the undistorted canvas: supersampled by s, padded by pad sub-pixels."""
    Kc = np.array(K, float) * s
    Kc[2, 2] = 1.0
    Kc[0, 2] = s * (K[0, 2] + 0.5) - 0.5 + pad[0]
    Kc[1, 2] = s * (K[1, 2] + 0.5) - 0.5 + pad[1]
    return Kc


def hat_hull_points(semi_axes=(0.100, 0.084), height: float = 0.12, brim_z: float = 0.03,
                    band_height: float = 0.025, n: int = 48) -> np.ndarray:
    """Surface points (k, 3) m in pbase of the hat template (crown + band), a convex body."""
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    a, b = semi_axes
    pts = [np.column_stack([a * np.cos(phi), b * np.sin(phi), np.full(n, z)])
           for z in (brim_z - band_height, brim_z)]
    for el in np.linspace(0.1, np.pi / 2, 8):
        pts.append(np.column_stack([a * np.cos(el) * np.cos(phi), b * np.cos(el) * np.sin(phi),
                                    np.full(n, brim_z + height * np.sin(el))]))
    return np.concatenate(pts)


def render_boards(camera: SimCamera, items, rng: np.random.Generator, *, supersample: int = 3,
                  blur_px: float = 0.5, noise: float = 2.0, texel_m: float = 1e-4,
                  occluder_cam=None) -> np.ndarray:
    """Render boards seen by ``camera``.

    Parameters
    ----------
    camera : SimCamera
    items : sequence of (BoardSpec, (4, 4) array_like)
        Each board with its pose ``T_cam_board`` (OpenCV board frame in the camera frame, m).
    rng : numpy Generator
        For the noise.
    supersample : int
        Sub-pixels per pixel side.
    blur_px, noise : float
        Gaussian blur sigma (px) and noise sigma (grey levels).
    texel_m : float
        Texture resolution on the board, m.
    occluder_cam : (k, 3) array_like, optional
        Points of a convex opaque body in the camera frame (m); its silhouette is painted
        over the boards (exact for a convex body standing on the boards' plane).

    Returns
    -------
    (h, w) uint8 ndarray
    """
    import cv2

    s = int(supersample)
    w, h = camera.size
    K = np.asarray(camera.K, float)
    dist = np.asarray(camera.dist, float)
    mx, my, pad = _distortion_map(np.ascontiguousarray(K).tobytes(),
                                  np.ascontiguousarray(dist).tobytes(), w, h, s)
    cw, ch = w * s + 2 * pad[0], h * s + 2 * pad[1]
    Kc = _canvas_K(K, s, pad)
    canvas = np.full((ch, cw), PLATE, np.float32)
    order = sorted(((float(np.asarray(T)[2, 3]), b, np.asarray(T, float)) for b, T in items),
                   key=lambda it: -it[0])
    for _, board, T in order:
        R, t = T[:3, :3], T[:3, 3]
        if t @ R[:, 2] <= 0:           # board z points into the print: seen from behind
            continue
        tex, A = board_texture(board, texel_m)
        th, tw = tex.shape
        c = np.array([[-0.5, -0.5, 1], [tw - 0.5, -0.5, 1], [tw - 0.5, th - 0.5, 1],
                      [-0.5, th - 0.5, 1]], float) @ A.T
        pc = np.column_stack([c[:, :2], np.zeros(4)]) @ R.T + t
        # All corners in front of the camera, or a homography warp means nothing.
        if np.any(pc[:, 2] <= 0.05):
            continue
        uv = (pc @ Kc.T)[:, :2] / pc[:, 2:3]
        x0, y0 = (int(max(0, np.floor(uv[:, i].min()) - 2)) for i in (0, 1))
        x1 = int(min(cw, np.ceil(uv[:, 0].max()) + 3))
        y1 = int(min(ch, np.ceil(uv[:, 1].max()) + 3))
        if x1 <= x0 or y1 <= y0:
            continue
        H = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]]) @ Kc \
            @ np.column_stack([R[:, 0], R[:, 1], t]) @ A
        roi = (x1 - x0, y1 - y0)
        warped = cv2.warpPerspective(tex, H, roi, flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        mask = cv2.warpPerspective(np.ones_like(tex), H, roi, flags=cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        sub = canvas[y0:y1, x0:x1]
        canvas[y0:y1, x0:x1] = sub * (1 - mask) + warped
    if occluder_cam is not None:
        P = np.asarray(occluder_cam, float)
        P = P[P[:, 2] > 0.05]
        if len(P):
            uv = (P @ Kc.T)[:, :2] / P[:, 2:3]
            hull = cv2.convexHull(np.round(uv * 16).astype(np.int32))
            cv2.fillConvexPoly(canvas, hull, PLATE * 0.6, lineType=cv2.LINE_AA, shift=4)
    sub = cv2.remap(canvas, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=PLATE)
    img = cv2.resize(sub, (w, h), interpolation=cv2.INTER_AREA).astype(float)
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), float(blur_px), borderType=cv2.BORDER_REPLICATE)
    if noise > 0:
        img = img + rng.normal(0.0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


# ------------------------------------------------------------------ scenes
def look_at_cam(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_world_cam (4, 4) of an OpenCV camera at ``eye`` (m) looking at ``target`` (m)."""
    eye, target, up = (np.asarray(v, float) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    y = (up @ z) * z - up
    y /= np.linalg.norm(y)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([np.cross(y, z), y, z])
    T[:3, 3] = eye
    return T


def _inv(T) -> np.ndarray:
    Ti = np.eye(4)
    Ti[:3, :3] = T[:3, :3].T
    Ti[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return Ti


def _project(camera: SimCamera, T_cam_obj, p) -> np.ndarray:
    import cv2

    T = np.asarray(T_cam_obj, float)
    uv, _ = cv2.projectPoints(np.asarray(p, float).reshape(-1, 1, 3),
                              cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], camera.K, camera.dist)
    return uv.reshape(-1, 2)


def _board_corners(board: BoardSpec) -> np.ndarray:
    sx, sy = board.size_m
    return np.array([[0, 0, 0], [sx, 0, 0], [sx, sy, 0], [0, sy, 0]], float)


def board_poses(camera: SimCamera, board: BoardSpec, rng: np.random.Generator, n: int, *,
                distance_m=(0.35, 0.6), max_tilt_deg: float = 40.0,
                min_tilt_deg: float = 0.0, margin_px: float = 15.0,
                max_tries: int = 20000) -> list:
    """Poses ``T_cam_board`` (4, 4) of ``n`` hand-held board images.

    Each board centre is at a random distance in ``distance_m`` along a random ray inside the
    image, tilted by ``min_tilt_deg .. max_tilt_deg`` about a random in-plane axis and rolled
    +-180 deg; kept only if all four outer corners project ``margin_px`` inside the image.
    """
    out, tries = [], 0
    w, h = camera.size
    Kinv = np.linalg.inv(camera.K)
    while len(out) < n:
        tries += 1
        if tries > max_tries:
            raise RuntimeError(f"could only place {len(out)} of {n} board views")
        uv = np.array([rng.uniform(0.2, 0.8) * w, rng.uniform(0.2, 0.8) * h, 1.0])
        ray = Kinv @ uv
        centre = ray / np.linalg.norm(ray) * rng.uniform(*distance_m)
        tilt = np.radians(rng.uniform(min_tilt_deg, max_tilt_deg))
        ax = rng.uniform(0, 2 * np.pi)
        R_tilt = Rotation.from_rotvec(tilt * np.array([np.cos(ax), np.sin(ax), 0.0]))
        R = (R_tilt * Rotation.from_euler("z", rng.uniform(-np.pi, np.pi))).as_matrix()
        T = np.eye(4)
        T[:3, :3] = R            # board z along camera z (away from the camera) untilted
        sx, sy = board.size_m
        T[:3, 3] = centre - R @ np.array([sx / 2, sy / 2, 0.0])
        uvc = _project(camera, T, _board_corners(board))
        if np.all((uvc[:, 0] > margin_px) & (uvc[:, 0] < w - margin_px)
                  & (uvc[:, 1] > margin_px) & (uvc[:, 1] < h - margin_px)):
            out.append(T)
    return out


def _random_truth(rng, T_nominal) -> np.ndarray:
    """Issue 11's truth: the nominal T_world_temp moved 3-10 mm and turned 0.5-2 deg."""
    d = rng.normal(size=3)
    a = rng.normal(size=3)
    T = np.array(T_nominal, float)
    T[:3, 3] += d / np.linalg.norm(d) * rng.uniform(0.003, 0.010)
    T[:3, :3] = Rotation.from_rotvec(a / np.linalg.norm(a) * np.radians(rng.uniform(0.5, 2.0))
                                     ).as_matrix() @ T[:3, :3]
    return T


def _view_ok(camera, layout, T_cam_pbase, min_boards: int = 2, max_angle_deg: float = 60.0):
    """At least ``min_boards`` boards fully inside the image and facing the camera."""
    w, h = camera.size
    n_ok = 0
    for b in layout.boards:
        T = T_cam_pbase @ b.T_pbase_board
        c = T[:3, 3] + T[:3, :3] @ np.r_[b.size_m[0] / 2, b.size_m[1] / 2, 0]
        if c[2] <= 0.1 or (c / np.linalg.norm(c)) @ T[:3, 2] < np.cos(np.radians(max_angle_deg)):
            continue
        uv = _project(camera, T, _board_corners(b))
        if np.all((uv[:, 0] > 10) & (uv[:, 0] < w - 10) & (uv[:, 1] > 10) & (uv[:, 1] < h - 10)):
            n_ok += 1
    return n_ok >= min_boards


def _render_session_view(camera, layout, T_cam_pbase, rng, hull_pbase, **kw):
    items = [(b, T_cam_pbase @ b.T_pbase_board) for b in layout.boards]
    occ = None if hull_pbase is None else hull_pbase @ T_cam_pbase[:3, :3].T + T_cam_pbase[:3, 3]
    return render_boards(camera, items, rng, occluder_cam=occ, **kw)


def fixed_session(camera: SimCamera, layout: MarkerLayout, dh, T_last_pbase, T_nominal,
                  rng: np.random.Generator, *, n_views: int = 12, theta_lower=(-np.pi, -0.9),
                  theta_upper=(np.pi, 0.9), hull_pbase="hat", **render_kw) -> dict:
    """A fixed camera about 0.6 m from the template, the positioner stepped through its range.

    Parameters
    ----------
    camera : SimCamera
    layout : MarkerLayout
    dh, T_last_pbase : the positioner's DH table and (4, 4) last-frame-to-pbase transform
    T_nominal : (4, 4) array_like
        The cell's T_world_temp; the truth is drawn 3-10 mm and 0.5-2 deg away from it.
    rng : numpy Generator
    n_views : int
    theta_lower, theta_upper : (m,) rad
        Joint range (joint 1 is stratified over it).
    hull_pbase : "hat", (k, 3) array_like or None
        Occluding convex body in pbase (default: the hat template).

    Returns
    -------
    dict
        ``T_world_temp`` truth (4, 4), ``T_world_cam`` (4, 4), ``thetas`` (n, m) rad,
        ``images`` list of (h, w) uint8, ``T_world_cams`` (n, 4, 4).
    """
    hull = hat_hull_points() if isinstance(hull_pbase, str) else hull_pbase
    T_wt = _random_truth(rng, T_nominal)
    centre = T_wt[:3, :3] @ np.array([0, 0, 0.1]) + T_wt[:3, 3]
    eye = centre + np.array([0.08, -0.33, 0.45]) + rng.normal(0, 0.02, 3)
    T_wc = look_at_cam(eye, centre + rng.normal(0, 0.01, 3))
    lo, hi = np.asarray(theta_lower, float), np.asarray(theta_upper, float)
    thetas, images = [], []
    tries = 0
    while len(images) < n_views:
        tries += 1
        if tries > 5000:
            raise RuntimeError(f"could only place {len(images)} of {n_views} views")
        th = lo + (hi - lo) * rng.uniform(size=len(lo))
        th[0] = lo[0] + (hi[0] - lo[0]) * ((len(images) + rng.uniform()) / n_views)
        T_cp = _inv(T_wc) @ T_wt @ forward_kinematics(dh, th, T_last_pbase)
        if not _view_ok(camera, layout, T_cp):
            continue
        images.append(_render_session_view(camera, layout, T_cp, rng, hull, **render_kw))
        thetas.append(th)
    return dict(T_world_temp=T_wt, T_world_cam=T_wc, thetas=np.array(thetas), images=images,
                T_world_cams=np.array([T_wc] * n_views))


def flange_session(camera: SimCamera, layout: MarkerLayout, dh, T_last_pbase, T_nominal,
                   rng: np.random.Generator, *, n_views: int = 12, T_flange_cam=None,
                   radius_m: float = 0.35, height_m: float = 0.42, theta_lower=(-np.pi, -0.9),
                   theta_upper=(np.pi, 0.9), hull_pbase="hat", **render_kw) -> dict:
    """The camera on the arm's flange, each view from its own direction around the template.

    The camera stands ``radius_m`` out and ``height_m`` up from the template centre at an
    azimuth that goes once round the template over the views (+-15 deg jitter), looks at the
    centre and is rolled +-40 deg. Returns the dict of :func:`fixed_session` plus
    ``T_flange_cam`` (4, 4) and ``T_world_flanges`` (n, 4, 4).
    """
    hull = hat_hull_points() if isinstance(hull_pbase, str) else hull_pbase
    T_wt = _random_truth(rng, T_nominal)
    if T_flange_cam is None:
        T_flange_cam = np.eye(4)
        T_flange_cam[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
        T_flange_cam[:3, 3] = [0.03, -0.02, 0.10]
    centre = T_wt[:3, :3] @ np.array([0, 0, 0.1]) + T_wt[:3, 3]
    lo, hi = np.asarray(theta_lower, float), np.asarray(theta_upper, float)
    thetas, images, cams = [], [], []
    tries = 0
    az0 = rng.uniform(0, 2 * np.pi)
    while len(images) < n_views:
        tries += 1
        if tries > 20000:
            raise RuntimeError(f"could only place {len(images)} of {n_views} views")
        th = lo + (hi - lo) * rng.uniform(size=len(lo))
        th[0] = lo[0] + (hi[0] - lo[0]) * ((len(images) + rng.uniform()) / n_views)
        az = az0 + 2 * np.pi * len(images) / n_views + np.radians(rng.uniform(-15, 15))
        eye = centre + np.array([radius_m * np.cos(az), radius_m * np.sin(az), height_m])
        T_wc = look_at_cam(eye, centre + rng.normal(0, 0.02, 3))
        T_wc[:3, :3] = T_wc[:3, :3] @ Rotation.from_euler(
            "z", rng.uniform(-40, 40), degrees=True).as_matrix()
        T_cp = _inv(T_wc) @ T_wt @ forward_kinematics(dh, th, T_last_pbase)
        if not _view_ok(camera, layout, T_cp):
            continue
        images.append(_render_session_view(camera, layout, T_cp, rng, hull, **render_kw))
        thetas.append(th)
        cams.append(T_wc)
    cams = np.array(cams)
    return dict(T_world_temp=T_wt, T_world_cam=None, thetas=np.array(thetas), images=images,
                T_world_cams=cams, T_flange_cam=T_flange_cam,
                T_world_flanges=np.array([T @ _inv(T_flange_cam) for T in cams]))


# ------------------------------------------------------------------ folders
def _pose_node(T) -> dict:
    q = Rotation.from_matrix(np.asarray(T, float)[:3, :3]).as_quat()
    return {"position_m": [float(v) for v in np.asarray(T, float)[:3, 3]],
            "quaternion_xyzw": [float(v) for v in q]}


def _imwrite(path: Path, img) -> None:
    import cv2

    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError(f"could not encode {path}")
    path.write_bytes(buf.tobytes())


def write_board_folder(folder, camera: SimCamera, board: BoardSpec, poses, rng, **render_kw):
    """Render one image per ``T_cam_board`` pose into ``folder`` (board00.png ...)."""
    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    for k, T in enumerate(poses):
        _imwrite(d / f"board{k:02d}.png", render_boards(camera, [(board, T)], rng, **render_kw))
    return d


def write_session(folder, session: dict) -> Path:
    """Write a session's images and its ``views.yaml`` (the documented format) to ``folder``."""
    import yaml

    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    views = []
    for k, (img, th) in enumerate(zip(session["images"], session["thetas"])):
        name = f"view{k:02d}.png"
        _imwrite(d / name, img)
        v = {"file": name, "theta_rad": [float(x) for x in th]}
        if session.get("T_world_flanges") is not None:
            v["T_world_flange"] = _pose_node(session["T_world_flanges"][k])
        views.append(v)
    doc = {}
    if session.get("T_world_cam") is not None:
        doc["camera"] = {"T_world_cam": _pose_node(session["T_world_cam"])}
    doc["views"] = views
    (d / "views.yaml").write_text(yaml.safe_dump(doc, sort_keys=False,
                                                 default_flow_style=None))
    return d
