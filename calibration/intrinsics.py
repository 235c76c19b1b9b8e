"""Camera intrinsics from ChArUco board images, and the camera YAML file.

:func:`calibrate_intrinsics` detects the board in every image
(:meth:`cv2.aruco.CharucoDetector.detectBoard`), pairs corners with board points
(:meth:`cv2.aruco.CharucoBoard.matchImagePoints`), runs :func:`cv2.calibrateCamera`, and
rejects views with a reason (unreadable, wrong size, too few or collinear corners, a
reprojection RMS far above the others), re-calibrating without them.

The camera file (YAML) stores ``image_size_px``, ``camera_matrix_px`` (3 x 3 rows),
``dist_coeffs`` (OpenCV order k1 k2 p1 p2 k3 ..., or ``none``), the intrinsics' covariance
(``covariance: {params, matrix}``), ``rms_px`` and per-view errors (docs/calibration.md).
"""

from __future__ import annotations

import contextlib
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from sewtwin.calibration import _fields as F
from sewtwin.calibration.layout import BoardSpec
from sewtwin.errors import CalibrationError
from sewtwin.fileio import atomic_write
from sewtwin.yamlio import load_yaml

__all__ = ["CameraIntrinsics", "calibrate_intrinsics", "save_intrinsics", "load_intrinsics",
           "read_image", "default_intrinsics_board", "intrinsics_covariance",
           "intrinsics_param_names"]


def default_intrinsics_board() -> BoardSpec:
    """An 11 x 7 ChArUco board, 20 mm squares, 15 mm DICT_5X5_100 markers (A4 printable)."""
    return BoardSpec("intrinsics", "DICT_5X5_100", (11, 7), 0.020, 0.015, 0, np.eye(4), 0.01)


@dataclass
class CameraIntrinsics:
    """Calibrated intrinsics.

    Attributes
    ----------
    K : (3, 3) ndarray, px
    dist : (k,) ndarray
        OpenCV distortion coefficients.
    size : (int, int)
        Width, height, px.
    rms_px : float
        RMS reprojection error of calibrateCamera over the kept views, px.
    per_view : list of dict
        ``{name, n_corners, rms_px, used, reason}``.
    cov : (4 + d, 4 + d) ndarray or None
        Covariance of ``[fx, fy, cx, cy, *dist]`` (order :attr:`param_names`).
    n_points : int
        Board corners in the kept views.
    s2_px2 : float
        Residual variance per coordinate behind ``cov``, px^2 (not stored in the file).
    """

    K: np.ndarray
    dist: np.ndarray
    size: tuple[int, int] | None
    rms_px: float = float("nan")
    per_view: list = field(default_factory=list)
    cov: np.ndarray | None = None
    n_points: int = 0
    s2_px2: float = float("nan")
    #: (file, line) of ``image_size_px`` in the camera file it was read from, for errors.
    size_at: tuple | None = field(default=None, compare=False, repr=False)

    @property
    def param_names(self) -> list[str]:
        """Names of the covariance's rows: fx, fy, cx, cy, then the distortion terms."""
        return intrinsics_param_names(len(self.dist))

    @property
    def sigma(self) -> np.ndarray | None:
        """1-sigma of each parameter (px for fx, fy, cx, cy; unitless for distortion)."""
        return None if self.cov is None else np.sqrt(np.diag(self.cov))


_DIST_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4",
               "tx", "ty")


def intrinsics_param_names(n_dist: int) -> list[str]:
    """Parameter order of an intrinsics covariance: fx fy cx cy k1 k2 p1 p2 k3 ... (n_dist)."""
    return ["fx", "fy", "cx", "cy", *_DIST_NAMES[:n_dist]]


def intrinsics_covariance(obj_points, img_points, K, dist, rvecs, tvecs):
    """Covariance of the intrinsics of a :func:`cv2.calibrateCamera` solution.

    The full Jacobian of the reprojection residual with respect to the intrinsics and every
    view's pose comes from :func:`cv2.projectPoints`; the views' poses are eliminated (Schur
    complement of the normal matrix), so the result is the intrinsics' marginal covariance
    ``s^2 (J^T J)^-1`` with ``s^2`` the residual variance per coordinate. Its diagonal is
    what ``cv2.calibrateCameraExtended`` reports as ``stdDeviationsIntrinsics`` (squared).

    Parameters
    ----------
    obj_points, img_points : sequences of (n_k, 3) m and (n_k, 2) px arrays, one per view
    K : (3, 3) array_like, px
    dist : (d,) array_like
    rvecs, tvecs : sequences of (3,) arrays
        Each view's pose from the calibration.

    Returns
    -------
    cov : (4 + d, 4 + d) ndarray
        Order :func:`intrinsics_param_names`.
    s2 : float
        Residual variance per coordinate, px^2.
    """
    import cv2

    K = np.asarray(K, float)
    dist = np.asarray(dist, float).ravel()
    p = 4 + len(dist)
    N_tt = np.zeros((p, p))
    schur = np.zeros((p, p))
    sse, m = 0.0, 0
    for o, uv, rv, tv in zip(obj_points, img_points, rvecs, tvecs):
        o = np.asarray(o, float).reshape(-1, 3)
        proj, J = cv2.projectPoints(o.reshape(-1, 1, 3), np.asarray(rv, float),
                                    np.asarray(tv, float), K, dist)
        r = proj.reshape(-1) - np.asarray(uv, float).reshape(-1)
        sse += float(r @ r)
        m += len(r)
        Jp, Jt = J[:, :6], J[:, 6:6 + p]
        N_tt += Jt.T @ Jt
        N_tp = Jt.T @ Jp
        schur += N_tp @ np.linalg.solve(Jp.T @ Jp, N_tp.T)
    dof = m - p - 6 * len(obj_points)
    if dof <= 0:
        raise CalibrationError(f"too few board corners for the intrinsics' uncertainty: "
                               f"{m // 2} corners for {p + 6 * len(obj_points)} parameters")
    s2 = sse / dof
    info = N_tt - schur
    cov = s2 * np.linalg.inv(info)
    return 0.5 * (cov + cov.T), s2


_MAGIC = ((b"\x89PNG\r\n\x1a\n", "PNG"), (b"\xff\xd8\xff", "JPEG"), (b"BM", "BMP"),
          (b"II*\x00", "TIFF"), (b"MM\x00*", "TIFF"))
MAX_IMAGE_BYTES = 256 * 1024 * 1024


@contextlib.contextmanager
def _stderr_captured():
    """Send file descriptor 2 to a temporary file for the body; yields a function returning
    what was written there. OpenCV's codecs (libpng, libjpeg) print their own errors on fd 2,
    which must not reach the user beside sewtwin's one line."""
    import tempfile

    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield lambda: (tmp.seek(0), tmp.read().decode("utf-8", "replace"))[1]
        finally:
            os.dup2(saved, 2)
            os.close(saved)


def read_image(path) -> np.ndarray:
    """Read an image file as grey uint8 (h, w).

    The bytes are read here, checked for a PNG, JPEG, BMP or TIFF signature, and decoded by
    :func:`cv2.imdecode` with file descriptor 2 captured, so a codec's own messages (libpng's
    "Read Error") become part of sewtwin's one-line error instead of extra output.

    Raises
    ------
    sewtwin.errors.CalibrationError
        Missing, unreadable, empty, too large (over 256 MiB), not an image format OpenCV
        decodes, or truncated/corrupt.
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise CalibrationError("image file not found", file=path)
    try:
        if path.stat().st_size > MAX_IMAGE_BYTES:
            raise CalibrationError(f"image file larger than {MAX_IMAGE_BYTES >> 20} MiB",
                                   file=path)
        data = path.read_bytes()
    except OSError as e:
        raise CalibrationError(f"cannot read image: {e.strerror or e}", file=path) from None
    kind = next((k for m, k in _MAGIC if data.startswith(m)), None)
    if kind is None:
        raise CalibrationError("unreadable image (not a PNG, JPEG, BMP or TIFF file)",
                               file=path)
    with _stderr_captured() as said:
        try:
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
        except cv2.error:
            img = None
        msg = said()
    if img is None or img.size == 0:
        detail = " ".join(msg.split())[:160]
        raise CalibrationError(f"unreadable image (truncated or corrupt {kind}"
                               + (f": {detail}" if detail else "") + ")", file=path)
    if msg.strip() and kind == "PNG":
        # libpng warns but still decodes some damaged files (e.g. a bad CRC).
        raise CalibrationError(f"unreadable image (corrupt PNG: {' '.join(msg.split())[:160]})",
                               file=path)
    return img


def calibrate_intrinsics(images, board: BoardSpec | None = None, *, min_corners: int = 10,
                         max_view_rms_factor: float = 3.0, max_view_rms_px: float = 1.0,
                         min_views: int = 4, flags: int = 0,
                         progress: bool = False) -> CameraIntrinsics:
    """Calibrate a camera from ChArUco board images.

    Parameters
    ----------
    images : sequence of (name, (h, w) uint8 ndarray or path)
    board : BoardSpec, optional
        Default :func:`default_intrinsics_board`.
    min_corners : int
        Views with fewer ChArUco corners are rejected.
    max_view_rms_factor, max_view_rms_px : float
        A view is rejected when its RMS exceeds both ``factor * median`` and the px limit.
    min_views : int
    flags : int
        :func:`cv2.calibrateCamera` flags; the covariance is computed for ``flags == 0``
        only (all of fx, fy, cx, cy and the five distortion terms free).
    progress : bool
        Show a progress bar while the images are read and searched.

    Returns
    -------
    CameraIntrinsics

    Raises
    ------
    sewtwin.errors.CalibrationError
        Fewer than ``min_views`` usable views, or images of different sizes.
    """
    import cv2

    board = board or default_intrinsics_board()
    cvb = board.cv_board()
    det = cv2.aruco.CharucoDetector(cvb)
    per_view, obj, img_pts, names, size = [], [], [], [], None
    images = list(images)
    it = images
    if progress:
        from tqdm import tqdm
        it = tqdm(images, desc="board images", unit="image", leave=False, disable=None)
    for name, im in it:
        entry = {"name": str(name), "n_corners": 0, "rms_px": float("nan"), "used": False,
                 "reason": ""}
        per_view.append(entry)
        if not isinstance(im, np.ndarray):
            try:
                im = read_image(im)
            except CalibrationError as e:
                entry["reason"] = e.message
                continue
        if im.ndim == 3:
            im = cv2.cvtColor(im, cv2.COLOR_BGR2GRAY)
        sz = (int(im.shape[1]), int(im.shape[0]))
        if size is None:
            size = sz
        elif sz != size:
            raise CalibrationError(f"images of different sizes: {name} is {sz[0]}x{sz[1]} px, "
                                   f"the first image is {size[0]}x{size[1]} px")
        cc, ci, _, _ = det.detectBoard(im)
        n = 0 if ci is None else len(ci)
        entry["n_corners"] = n
        if n < min_corners:
            entry["reason"] = f"only {n} ChArUco corners found (need {min_corners})"
            continue
        if cvb.checkCharucoCornersCollinear(ci):
            entry["reason"] = "corners are collinear (board seen edge on or one row only)"
            continue
        o, p = cvb.matchImagePoints(cc, ci)
        obj.append(o.astype(np.float32))
        img_pts.append(p.astype(np.float32))
        names.append(len(per_view) - 1)
    if len(obj) < min_views:
        raise CalibrationError(f"too few usable board views for intrinsics: {len(obj)}, need "
                               f"{min_views}; " + "; ".join(
                                   f"{e['name']}: {e['reason']}" for e in per_view if e['reason']))
    keep = list(range(len(obj)))
    for _ in range(3):
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
            [obj[i] for i in keep], [img_pts[i] for i in keep], size, None, None, flags=flags)
        errs = {}
        for j, i in enumerate(keep):
            uv, _ = cv2.projectPoints(obj[i], rvecs[j], tvecs[j], K, dist)
            errs[i] = float(np.sqrt(np.mean(np.sum((uv.reshape(-1, 2)
                                                    - img_pts[i].reshape(-1, 2)) ** 2, axis=1))))
        med = float(np.median(list(errs.values())))
        lim = max(max_view_rms_factor * med, max_view_rms_px)
        bad = [i for i in keep if errs[i] > lim]
        for i in keep:
            e = per_view[names[i]]
            e["rms_px"] = errs[i]
        if not bad or len(keep) - len(bad) < min_views:
            break
        for i in bad:
            per_view[names[i]]["reason"] = (f"reprojection RMS {errs[i]:.2f} px > {lim:.2f} px "
                                            f"({max_view_rms_factor:g} x median)")
        keep = [i for i in keep if i not in bad]
    for i in keep:
        per_view[names[i]]["used"] = True
        per_view[names[i]]["reason"] = ""
    K, dist = np.asarray(K, float), np.asarray(dist, float).ravel()
    cov, s2 = None, float("nan")
    if flags == 0:
        cov, s2 = intrinsics_covariance([obj[i] for i in keep], [img_pts[i] for i in keep], K,
                                        dist, rvecs, tvecs)
    return CameraIntrinsics(K=K, dist=dist, size=size, rms_px=float(rms), per_view=per_view,
                            cov=cov, n_points=int(sum(len(obj[i]) for i in keep)), s2_px2=s2)


def save_intrinsics(path, intr: CameraIntrinsics) -> None:
    """Write a camera YAML file atomically (format: docs/calibration.md, "Camera file").

    Parameters
    ----------
    path : path-like
    intr : CameraIntrinsics
        ``dist`` of length 0 is written as ``dist_coeffs: none``; ``cov`` (if any) as the
        ``covariance`` block with its parameter order.
    """
    dist = np.ravel(intr.dist)
    doc = {}
    if intr.size is not None:
        doc["image_size_px"] = [int(intr.size[0]), int(intr.size[1])]
    doc.update({
        "camera_matrix_px": [[float(v) for v in row] for row in np.asarray(intr.K)],
        "dist_coeffs": [float(v) for v in dist] if len(dist) else "none",
    })
    if intr.cov is not None:
        doc["covariance"] = {"params": intr.param_names,
                             "matrix": [[float(v) for v in row] for row in intr.cov]}
        doc["sigma"] = {n: float(v) for n, v in zip(intr.param_names, intr.sigma)}
    doc["rms_px"] = float(intr.rms_px)
    if intr.n_points:
        doc["n_points"] = int(intr.n_points)
    if intr.per_view:
        doc["views"] = [{k: (float(v) if isinstance(v, (float, np.floating)) else v)
                         for k, v in e.items()} for e in intr.per_view]
    text = ("# sewtwin camera intrinsics: OpenCV pinhole + distortion k1 k2 p1 p2 k3 ...\n"
            "# covariance: of [fx, fy, cx, cy, k1, ...] (px^2 for fx..cy); sigma = sqrt(diag)\n"
            + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=100))
    with atomic_write(path) as f:
        f.write(text)


CAMERA_KEYS = ("image_size_px", "camera_matrix_px", "dist_coeffs", "covariance", "sigma",
               "rms_px", "n_points", "views")


def load_intrinsics(path) -> CameraIntrinsics:
    """Read a camera YAML file (format: docs/calibration.md, "Camera file").

    Required: ``camera_matrix_px`` (3 x 3, positive focal lengths, last row 0 0 1) and
    ``dist_coeffs`` (4, 5, 8, 12 or 14 numbers, or ``none`` for an undistorted camera).
    Optional: ``image_size_px`` (then images must match), ``covariance`` (``params`` in the
    order fx fy cx cy k1 ...; ``matrix`` symmetric positive definite), and the informational
    ``sigma``, ``rms_px``, ``n_points``, ``views``.

    Raises
    ------
    sewtwin.errors.ConfigError
        Missing file, YAML errors, unknown keys, missing or malformed fields, NaN anywhere
        (one line naming file, line and field).
    """
    doc = load_yaml(path, "camera intrinsics")
    d = F.mapping(doc, "", doc.data, "a mapping with camera_matrix_px and dist_coeffs")
    F.known_keys(doc, "", d, CAMERA_KEYS, need=("camera_matrix_px",))
    K = F.numbers(doc, "camera_matrix_px", d["camera_matrix_px"], (3, 3),
                  "a 3 x 3 list of numbers [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or np.any(K[2] != [0, 0, 1]) or K[1, 0] != 0:
        raise doc.error("camera_matrix_px", "expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] "
                                            "with fx, fy > 0")
    if "dist_coeffs" not in d:
        raise doc.error("", "missing dist_coeffs: give the distortion coefficients k1 k2 p1 "
                            "p2 k3 ..., or write `dist_coeffs: none` for a camera without "
                            "distortion", key=True)
    dv = d["dist_coeffs"]
    if isinstance(dv, str) and dv.strip().lower() == "none":
        dist = np.zeros(0)
    else:
        if not isinstance(dv, list):
            raise doc.error("dist_coeffs", f"expected a list of 4, 5, 8, 12 or 14 numbers or "
                                           f"none, got {dv!r}"[:200])
        dist = F.numbers(doc, "dist_coeffs", dv, (None,))
        if len(dist) not in (4, 5, 8, 12, 14):
            raise doc.error("dist_coeffs", f"expected 4, 5, 8, 12 or 14 coefficients (OpenCV "
                                           f"order k1 k2 p1 p2 k3 ...), got {len(dist)}")
    size = None
    if d.get("image_size_px") is not None:
        sz = F.numbers(doc, "image_size_px", d["image_size_px"], (2,), "[width, height] px")
        if np.any(sz <= 0) or np.any(sz != np.round(sz)) or np.any(sz > 1e6):
            raise doc.error("image_size_px", f"expected [width, height]: whole numbers > 0, "
                                             f"got {d['image_size_px']}")
        size = (int(sz[0]), int(sz[1]))
    cov = _load_covariance(doc, d.get("covariance"), len(dist))
    rms = F.number(doc, "rms_px", d["rms_px"], lo=0.0) if d.get("rms_px") is not None \
        else float("nan")
    views = d.get("views") or []
    if not isinstance(views, list):
        raise doc.error("views", "expected a list (informational per-view errors)")
    size_at = (doc.file, doc.line("image_size_px")) if size is not None else None
    return CameraIntrinsics(K=K, dist=dist, size=size, rms_px=rms, per_view=list(views),
                            cov=cov, size_at=size_at)


def _load_covariance(doc, node, n_dist):
    if node is None:
        return None
    node = F.mapping(doc, "covariance", node, "a mapping {params: [...], matrix: [[...]]}")
    F.known_keys(doc, "covariance", node, ("params", "matrix"), required=True)
    names = intrinsics_param_names(n_dist)
    if node["params"] != names:
        raise doc.error("covariance.params", f"expected {names} (fx fy cx cy and the "
                                             f"{n_dist} distortion terms of dist_coeffs), "
                                             f"got {node['params']!r}"[:300])
    n = len(names)
    C = F.numbers(doc, "covariance.matrix", node["matrix"], (n, n),
                  f"a {n} x {n} list of numbers")
    if not np.allclose(C, C.T, rtol=1e-6, atol=1e-300):
        raise doc.error("covariance.matrix", "expected a symmetric matrix")
    try:
        np.linalg.cholesky(C)
    except np.linalg.LinAlgError:
        raise doc.error("covariance.matrix", "expected a positive definite matrix "
                                             "(every variance > 0)") from None
    return 0.5 * (C + C.T)
