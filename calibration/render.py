"""Synthetic camera images of a marker layout with exact ground truth (OpenCV and numpy).

Each printed board or marker is a plane with a binary texture made by OpenCV's own
``generateImage``/``generateImageMarker`` at an integer number of texels per bit, so every
edge of the pattern falls exactly on a texel boundary. A view is rendered by casting a ray
through every sub-pixel of an ``s x s`` supersampled image (pinhole model, optional
distortion), intersecting it with each plane, reading the texel (nearest, which keeps
edges exact), averaging the ``s x s`` sub-pixels into one pixel (area sampling), then
blurring (Gaussian, sigma in px) and adding Gaussian grey-level noise.

Pixel convention (OpenCV's): pixel (u, v) is centred on the integer coordinates and covers
``[u - 0.5, u + 0.5] x [v - 0.5, v + 0.5]``. The bias canary test relies on this being right.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from sewtwin.calibration.layout import BoardSpec, MarkerLayout, aruco_dictionary

__all__ = ["PinholeCamera", "render_view", "project_points", "WHITE", "BLACK", "BACKGROUND"]

WHITE, BLACK, BACKGROUND = 230.0, 25.0, 110.0   # grey levels of paper, ink and plate


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics of a pinhole camera with OpenCV's distortion model.

    Attributes
    ----------
    K : (3, 3) ndarray
        Camera matrix, px.
    dist : (k,) ndarray
        OpenCV distortion coefficients (k1, k2, p1, p2[, k3...]); zeros for none.
    size : (int, int)
        Image width and height, px.
    """

    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    size: tuple[int, int] = (1280, 960)

    @classmethod
    def simple(cls, f_px: float = 1000.0, size=(1280, 960), dist=None) -> "PinholeCamera":
        """Square pixels, principal point at the image centre."""
        w, h = size
        K = np.array([[f_px, 0, (w - 1) / 2], [0, f_px, (h - 1) / 2], [0, 0, 1.0]])
        return cls(K=K, dist=np.zeros(5) if dist is None else np.asarray(dist, float),
                   size=(int(w), int(h)))

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0))


def project_points(camera: PinholeCamera, T_cam_obj, p_obj) -> np.ndarray:
    """Project points with OpenCV's model: (n, 3) m in frame obj -> (n, 2) px."""
    import cv2

    T = np.asarray(T_cam_obj, float)
    rvec = cv2.Rodrigues(T[:3, :3])[0]
    uv, _ = cv2.projectPoints(np.asarray(p_obj, float).reshape(-1, 1, 3), rvec, T[:3, 3],
                              camera.K, camera.dist)
    return uv.reshape(-1, 2)


# ---------------------------------------------------------------- textures
@dataclass(frozen=True)
class _Texture:
    image: np.ndarray      # (th, tw) float32 grey levels
    texels_per_m: float
    origin_m: tuple[float, float]   # plane coordinates of texel corner (0, 0)


@lru_cache(maxsize=64)
def _board_texture(dictionary: str, squares: tuple, square_m: float, marker_m: float,
                   first_id: int, margin_m: float) -> _Texture:
    bits = aruco_dictionary(dictionary).markerSize + 2  # +2: the marker's black border
    module = marker_m / bits
    # Edges fall on texel boundaries whatever r is (nearest sampling keeps them exact); r > 1
    # only keeps the rounding of square and margin sizes small for odd marker/square ratios.
    tpm = 4 / module
    sq_px = int(round(square_m * tpm))
    mg_px = int(round(margin_m * tpm))
    spec = BoardSpec("t", dictionary, squares, square_m, marker_m, first_id, np.eye(4), margin_m)
    img = spec.cv_board().generateImage((squares[0] * sq_px + 2 * mg_px,
                                         squares[1] * sq_px + 2 * mg_px),
                                        marginSize=mg_px, borderBits=1)
    tpm = sq_px / square_m   # the board's real scale in the texture (exact for squares)
    tex = np.where(img > 127, WHITE, BLACK).astype(np.float32)
    return _Texture(tex, tpm, (-mg_px / tpm, -mg_px / tpm))


@lru_cache(maxsize=256)
def _marker_texture(dictionary: str, mid: int, size_m: float) -> _Texture:
    import cv2

    d = aruco_dictionary(dictionary)
    bits = d.markerSize + 2
    r = 8
    img = cv2.aruco.generateImageMarker(d, mid, bits * r, borderBits=1)
    white = 2 * r   # a white quiet zone of 2 bits around the marker
    img = cv2.copyMakeBorder(img, white, white, white, white, cv2.BORDER_CONSTANT, value=255)
    tpm = bits * r / size_m
    tex = np.where(img > 127, WHITE, BLACK).astype(np.float32)
    o = -size_m / 2 - white / tpm
    return _Texture(tex, tpm, (o, o))


def _planes(layout: MarkerLayout):
    """(T_pbase_plane, texture) for every board and marker of the layout."""
    out = []
    for b in layout.boards:
        out.append((b.T_pbase_board, _board_texture(b.dictionary, tuple(b.squares), b.square_m,
                                                    b.marker_m, b.first_id, b.margin_m)))
    for m in layout.markers:
        out.append((m.T_pbase_marker, _marker_texture(m.dictionary, m.id, m.size_m)))
    return out


# ---------------------------------------------------------------- rays
@lru_cache(maxsize=4)
def _ray_map(K_bytes: bytes, dist_bytes: bytes, w: int, h: int, s: int) -> np.ndarray:
    """Normalised ray coordinates (h*s, w*s, 2) float32 of every sub-pixel centre."""
    import cv2

    K = np.frombuffer(K_bytes).reshape(3, 3)
    dist = np.frombuffer(dist_bytes)
    u = -0.5 + (np.arange(w * s) + 0.5) / s
    v = -0.5 + (np.arange(h * s) + 0.5) / s
    uu, vv = np.meshgrid(u, v)
    pts = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
    xy = cv2.undistortPoints(pts, K, dist, None, None, None, crit)
    return xy.reshape(h * s, w * s, 2).astype(np.float32)


def _rays(camera: PinholeCamera, x0: int, y0: int, x1: int, y1: int, s: int):
    """Normalised rays (x, y) of the sub-pixels of pixel box [x0, x1) x [y0, y1)."""
    if camera.has_distortion:
        m = _ray_map(np.ascontiguousarray(camera.K, float).tobytes(),
                     np.ascontiguousarray(camera.dist, float).tobytes(),
                     camera.size[0], camera.size[1], s)
        r = m[y0 * s:y1 * s, x0 * s:x1 * s]
        return r[..., 0].astype(float), r[..., 1].astype(float)
    K = camera.K
    u = x0 - 0.5 + (np.arange((x1 - x0) * s) + 0.5) / s
    v = y0 - 0.5 + (np.arange((y1 - y0) * s) + 0.5) / s
    uu, vv = np.meshgrid(u, v)
    y = (vv - K[1, 2]) / K[1, 1]
    x = (uu - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return x, y


def render_view(layout: MarkerLayout, camera: PinholeCamera, T_cam_pbase, *,
                supersample: int = 4, blur_sigma_px: float = 0.5, noise_sigma: float = 2.0,
                rng: np.random.Generator | None = None, background: float = BACKGROUND,
                occluder=None) -> np.ndarray:
    """Render one grey image of the layout seen from a camera.

    Parameters
    ----------
    layout : MarkerLayout
    camera : PinholeCamera
    T_cam_pbase : (4, 4) array_like
        Template frame in the camera frame (OpenCV camera: x right, y down, z forward), m.
    supersample : int
        Sub-pixels per pixel side (area sampling).
    blur_sigma_px : float
        Gaussian blur after area sampling, px (0: none).
    noise_sigma : float
        Gaussian noise, grey levels.
    rng : numpy Generator, optional
        Needed when ``noise_sigma > 0``.
    background : float
        Grey level where no marker is seen.
    occluder : callable, optional
        ``occluder(origin_pbase (3,), dirs_pbase (k, 3)) -> (k,) ray parameter`` of the first
        hit of an opaque body (``inf`` for none), in the same units as the ray (rays from the
        camera centre with unit z in the camera frame). Occluded texels turn ``background``.

    Returns
    -------
    (h, w) uint8 ndarray
    """
    import cv2

    if noise_sigma > 0 and rng is None:
        raise ValueError("Expected an rng when noise_sigma > 0")
    s = int(supersample)
    if s < 1:
        raise ValueError(f"Expected supersample >= 1, got {supersample}")
    w, h = camera.size
    T_cam_pbase = np.asarray(T_cam_pbase, float)
    img = np.full((h, w), float(background))
    items = []
    for T_pbase_plane, tex in _planes(layout):
        T = T_cam_pbase @ T_pbase_plane
        R, t = T[:3, :3], T[:3, 3]
        cam_in_plane = -R.T @ t
        if cam_in_plane[2] >= 0:     # seen from behind (plane z points into the print)
            continue
        th, tw = tex.image.shape
        ox, oy = tex.origin_m
        corners = np.array([[ox, oy, 0], [ox + tw / tex.texels_per_m, oy, 0],
                            [ox + tw / tex.texels_per_m, oy + th / tex.texels_per_m, 0],
                            [ox, oy + th / tex.texels_per_m, 0]])
        pc = corners @ R.T + t
        if np.any(pc[:, 2] <= 1e-3):
            continue   # straddles the camera plane: not a useful view of it anyway
        uv = project_points(camera, T, corners)
        # Distortion can bulge edges outward: pad the box.
        x0 = int(np.clip(np.floor(uv[:, 0].min()) - 3, 0, w))
        x1 = int(np.clip(np.ceil(uv[:, 0].max()) + 4, 0, w))
        y0 = int(np.clip(np.floor(uv[:, 1].min()) - 3, 0, h))
        y1 = int(np.clip(np.ceil(uv[:, 1].max()) + 4, 0, h))
        if x1 <= x0 or y1 <= y0:
            continue
        items.append((float(pc[:, 2].mean()), R, t, tex, (x0, y0, x1, y1)))
    # Painter's order (far first): exact for non-overlapping planes, close enough otherwise.
    for _, R, t, tex, (x0, y0, x1, y1) in sorted(items, key=lambda it: -it[0]):
        x, y = _rays(camera, x0, y0, x1, y1, s)
        n = R[:, 2]
        denom = n[0] * x + n[1] * y + n[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = (n @ t) / denom            # depth (z) of the hit point
        # Plane coordinates of the hit, R^T (lam [x, y, 1] - t), by columns: no (k, 3) array.
        xl, yl = x * lam, y * lam
        k_ = tex.texels_per_m
        cu = np.floor(((xl * R[0, 0] + yl * R[1, 0] + lam * R[2, 0]) - (t @ R[:, 0])
                       - tex.origin_m[0]) * k_)
        cv_ = np.floor(((xl * R[0, 1] + yl * R[1, 1] + lam * R[2, 1]) - (t @ R[:, 1])
                        - tex.origin_m[1]) * k_)
        th, tw = tex.image.shape
        ok = (lam > 0) & (cu >= 0) & (cu < tw) & (cv_ >= 0) & (cv_ < th)
        if occluder is not None and np.any(ok):
            T_pbase_cam = np.linalg.inv(T_cam_pbase)
            d_cam = np.stack([x[ok], y[ok], np.ones(int(ok.sum()))], axis=1)
            hit = occluder(T_pbase_cam[:3, 3], d_cam @ T_pbase_cam[:3, :3].T)
            okk = ok.copy()
            okk[ok] = hit > lam[ok]
            ok = okk
        sub = np.empty_like(x)
        base = np.repeat(np.repeat(img[y0:y1, x0:x1], s, axis=0), s, axis=1)
        sub[:] = base
        sub[ok] = tex.image[cv_[ok].astype(np.intp), cu[ok].astype(np.intp)]
        img[y0:y1, x0:x1] = sub.reshape(y1 - y0, s, x1 - x0, s).mean(axis=(1, 3))
    if blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), float(blur_sigma_px),
                               borderType=cv2.BORDER_REPLICATE)
    if noise_sigma > 0:
        img = img + rng.normal(0.0, noise_sigma, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)
