"""Marker images written from docs/calibration.md alone, for the contract tests.

Each ChArUco board of a layout is OpenCV's own board image (``CharucoBoard.generateImage``,
0.1 mm texels), warped by its exact homography ``K [r1 r2 t]`` (a pinhole without
distortion) into an s-times supersampled canvas (pixel centres kept: canvas = s * image +
(s - 1) / 2), then ``INTER_AREA`` to the sensor, a Gaussian blur and grey noise.
"""
import cv2
import numpy as np
from scipy.spatial.transform import Rotation as R


def pose(position, quat):
    """4 x 4 transform from a position (m) and a scalar-last quaternion."""
    T = np.eye(4); T[:3, :3] = R.from_quat(quat).as_matrix(); T[:3, 3] = position; return T

def look_at(eye, target, up=(0, 0, 1)):
    """T_world_cam of an OpenCV camera (z forward, y down the image) at eye aimed at target."""
    z = np.asarray(target, float) - eye; z /= np.linalg.norm(z)
    x = np.cross(z, up); x /= np.linalg.norm(x); y = np.cross(z, x)
    T = np.eye(4); T[:3, :3] = np.column_stack([x, y, z]); T[:3, 3] = eye; return T

def render(K, size, boards, T_cam_pbase, s=3, ppm=10000, rng=None, noise=2.0, blur=0.5):
    """One grey image (h, w) uint8.

    K : (3, 3) px; size : (w, h) px; boards : list of (CharucoBoard, square_m,
    T_pbase_board (4, 4), margin_m); T_cam_pbase : (4, 4) m; ppm : texels per metre.
    """
    w, h = size
    canvas = np.full((h * s, w * s), 150.0)
    A = np.array([[s, 0, (s - 1) / 2], [0, s, (s - 1) / 2], [0, 0, 1.0]])
    for item in boards:
        if isinstance(item[0], np.ndarray):            # (texture, B, T_pbase_item)
            tex, B, T_pb = item
        else:
            board, sq, T_pb, margin = item
            cols, rows = board.getChessboardSize()
            mpx = int(round(margin * ppm))
            tex = board.generateImage((int(round(cols * sq * ppm)) + 2 * mpx,
                                       int(round(rows * sq * ppm)) + 2 * mpx), marginSize=mpx)
            B = np.array([[1 / ppm, 0, (0.5 - mpx) / ppm], [0, 1 / ppm, (0.5 - mpx) / ppm],
                          [0, 0, 1.0]])
        T = T_cam_pbase @ T_pb
        H = A @ K @ np.column_stack([T[:3, 0], T[:3, 1], T[:3, 3]]) @ B
        # Warp into the item's bounding box only (the same pixels, far less work).
        th, tw = tex.shape
        c = H @ np.array([[-0.5, -0.5, 1], [tw - 0.5, -0.5, 1], [tw - 0.5, th - 0.5, 1],
                          [-0.5, th - 0.5, 1]], float).T
        c = c[:2] / c[2]
        x0, y0 = (max(0, int(np.floor(v)) - 2) for v in c.min(axis=1))
        x1, y1 = min(w * s, int(np.ceil(c[0].max())) + 3), min(h * s, int(np.ceil(c[1].max())) + 3)
        if x1 <= x0 or y1 <= y0:
            continue
        Hs = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]]) @ H
        size_box = (x1 - x0, y1 - y0)
        warped = cv2.warpPerspective(tex.astype(np.float32), Hs, size_box, flags=cv2.INTER_LINEAR)
        mask = cv2.warpPerspective(np.ones_like(tex, np.float32), Hs, size_box,
                                   flags=cv2.INTER_LINEAR)
        sub = canvas[y0:y1, x0:x1]
        canvas[y0:y1, x0:x1] = sub * (1 - mask) + warped
    img = cv2.resize(canvas, (w, h), interpolation=cv2.INTER_AREA)
    if blur:
        img = cv2.GaussianBlur(img, (0, 0), blur)
    if rng is not None:
        img = img + rng.normal(0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def marker_item(dictionary, marker_id, size_m, T_pbase_marker, ppm=10000):
    """A single ArUco marker as a render item: its frame at the marker centre (x right, y down
    the print, z into it), side size_m of the black square, a 2-bit white quiet zone.

    Returns (texture uint8, B (3, 3) texel -> marker-frame metres, T_pbase_marker).
    """
    bits = dictionary.markerSize + 2                   # cells across the black square
    cell = int(round(size_m / bits * ppm))
    side = bits * cell
    img = cv2.aruco.generateImageMarker(dictionary, int(marker_id), side, borderBits=1)
    quiet = 2 * cell
    tex = cv2.copyMakeBorder(img, quiet, quiet, quiet, quiet, cv2.BORDER_CONSTANT, value=255)
    m = side / ppm                                     # printed side (rounded to whole cells)
    off = quiet / ppm + m / 2
    B = np.array([[1 / ppm, 0, 0.5 / ppm - off], [0, 1 / ppm, 0.5 / ppm - off], [0, 0, 1.0]])
    return tex, B, T_pbase_marker
