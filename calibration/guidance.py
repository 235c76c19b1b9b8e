"""What a camera's intrinsics uncertainty costs the pose, and which images would fix it.

:func:`implied_pose_sigma` propagates an intrinsics covariance into T_world_temp for a
nominal fixed-camera session at a working distance: the layout seen by a camera ``d`` from
the template centre along the docs' viewing direction (about 36 deg from vertical), the
positioner stepping joint 1 round the full circle and joint 2 over +-0.5 rad, noise-free
projections. The pose moves by ``dx/dq = -(J_x^T J_x)^-1 J_x^T J_q`` per unit of the
intrinsics ``q = [fx, fy, cx, cy, *dist]`` (``J`` from :func:`cv2.projectPoints`), so its
covariance from the intrinsics alone is ``A cov_q A^T``. This is the figure before the
session's own views refine the intrinsics (``calibrate`` does that by default), so it is an
upper bound for a fixed camera; with the camera on the flange most of it cancels
(docs/calibration.md, capture recipe).

:func:`images_needed` adds hypothetical board views of a few kinds to the calibration's
information matrix (each view's pose eliminated, the same corner noise as the real views)
and finds how many of each kind bring the implied sigma under a target.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from sewtwin.calibration.layout import BoardSpec, MarkerLayout
from sewtwin.calibration.solve import CameraModel
from sewtwin.positioner import forward_kinematics
from sewtwin.transforms import invert_transform

__all__ = ["implied_pose_sigma", "images_needed", "nominal_session", "board_view_kinds",
           "pose_sensitivity"]

MARGIN = 0.8
VIEW_DIRECTION = np.array([0.08, -0.33, 0.45]) / np.linalg.norm([0.08, -0.33, 0.45])


def _project_jac(cam: CameraModel, T_cam_obj, P):
    import cv2

    uv, J = cv2.projectPoints(np.asarray(P, float).reshape(-1, 1, 3),
                              cv2.Rodrigues(np.ascontiguousarray(T_cam_obj[:3, :3]))[0],
                              T_cam_obj[:3, 3], cam.K, cam.dist if len(cam.dist) else None)
    return uv.reshape(-1, 2), J


def _look_at(eye, target) -> np.ndarray:
    z = target - eye
    z = z / np.linalg.norm(z)
    y = np.array([0.0, 0.0, -1.0])
    y = y - (y @ z) * z
    y /= np.linalg.norm(y)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([np.cross(y, z), y, z])
    T[:3, 3] = eye
    return T


def nominal_session(cam: CameraModel, layout: MarkerLayout, dh, T_last_pbase, distance_m,
                    n_views: int = 12):
    """The nominal fixed-camera session: ``T_cam_world`` (4, 4) and per view
    ``(T_world_pbase (4, 4), point indices (k,))``.

    The template's world pose is the identity (its frame is what the pose is expressed in);
    points are kept where their board faces the camera within 60 deg and they project inside
    the image.
    """
    centre = np.array([0.0, 0.0, 0.1])
    T_cw = invert_transform(_look_at(centre + distance_m * VIEW_DIRECTION, centre))
    th = np.column_stack([np.linspace(-np.pi, np.pi, n_views, endpoint=False),
                          0.5 * np.cos(np.arange(n_views) * np.pi / 2)])
    w, h = cam.size if cam.size is not None else (2 * cam.K[0, 2], 2 * cam.K[1, 2])
    items = [(b.T_pbase_board, off, len(b.corners_board()))
             for b, off in zip(layout.boards, layout.board_offsets)]
    items += [(m.T_pbase_marker, off, 4) for m, off in zip(layout.markers, layout.marker_offsets)]
    views = []
    for T_wp in forward_kinematics(dh, th, T_last_pbase):
        T_cp = T_cw @ T_wp
        idx = []
        for T_pi, off, n in items:
            T = T_cp @ T_pi
            if (T[:3, 3] / np.linalg.norm(T[:3, 3])) @ T[:3, 2] > np.cos(np.radians(60)):
                idx.extend(range(off, off + n))
        idx = np.array(idx, int)
        if len(idx) < 6:
            continue
        P = layout.points_pbase[idx]
        if np.any((P @ T_cp[:3, :3].T + T_cp[:3, 3])[:, 2] <= 0.05):
            continue
        uv, _ = _project_jac(cam, T_cp, P)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        if ok.sum() >= 6:
            views.append((T_wp, idx[ok]))
    return T_cw, views


def pose_sensitivity(cam: CameraModel, layout: MarkerLayout, dh, T_last_pbase,
                     distance_m: float) -> np.ndarray:
    """``dx/dq`` (6, 4 + d): T_world_temp ``[omega (rad), v (m)]`` per unit of each intrinsic.

    For the nominal session of :func:`nominal_session` (world axes).
    """
    T_cw, views = nominal_session(cam, layout, dh, T_last_pbase, distance_m)
    if len(views) < 3:
        raise ValueError("Expected a working distance at which the layout is in view")
    nq = 4 + len(cam.dist)
    R_cw = T_cw[:3, :3]
    Jx, Jq = [], []
    for T_wp, idx in views:
        Pw = layout.points_pbase[idx] @ T_wp[:3, :3].T + T_wp[:3, 3]
        _, J = _project_jac(cam, T_cw, Pw)
        Jq.append(J[:, 6:6 + nq])
        # T_world_temp -> (Exp(omega) R, t + v) moves a world point p by omega x p + v, so
        # the camera-frame point by R_cw (-[p]x omega + v); d uv / d p_cam is d uv / d tvec.
        dp = np.zeros((len(Pw), 3, 6))
        dp[:, :, :3] = -np.einsum("ij,njk->nik", R_cw, _skew(Pw))
        dp[:, :, 3:] = R_cw
        Jt = J[:, 3:6].reshape(len(Pw), 2, 3)
        Jx.append(np.einsum("nij,njk->nik", Jt, dp).reshape(-1, 6))
    Jx, Jq = np.concatenate(Jx), np.concatenate(Jq)
    return -np.linalg.solve(Jx.T @ Jx, Jx.T @ Jq)


def _skew(P) -> np.ndarray:
    S = np.zeros((len(P), 3, 3))
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -P[:, 2], P[:, 1], -P[:, 0]
    S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = P[:, 2], -P[:, 1], P[:, 0]
    return S


def implied_pose_sigma(cam: CameraModel, layout: MarkerLayout, dh, T_last_pbase,
                       distance_m: float, cov_q=None) -> tuple[np.ndarray, np.ndarray]:
    """1-sigma of T_world_temp from the intrinsics alone: ((3,) mm, (3,) deg), world axes.

    Parameters
    ----------
    cam : CameraModel
        With ``cov``, or pass ``cov_q``.
    layout, dh, T_last_pbase : the session's marker layout and positioner
    distance_m : float
        Camera to template centre, m.
    cov_q : (4 + d, 4 + d) array_like, optional
        Intrinsics covariance to use instead of ``cam.cov``.
    """
    A = pose_sensitivity(cam, layout, dh, T_last_pbase, distance_m)
    C = np.asarray(cam.cov if cov_q is None else cov_q, float)
    cov = A @ C @ A.T
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    return 1000.0 * sd[3:], np.degrees(sd[:3])


def board_view_kinds(cam: CameraModel, board: BoardSpec) -> dict:
    """A few kinds of extra board image, each a cycle of poses ``T_cam_board`` (4, 4).

    ``tilted``: the board about half the image wide at the image centre, tilted 45 deg
    towards the left, right, top and bottom in turn; ``corners``: the same size, 20 deg
    tilt, its centre a quarter of the image in from each corner in turn; ``frontal``: the
    board face on, filling two thirds of the image width.
    """
    w, h = cam.size if cam.size is not None else (2 * cam.K[0, 2], 2 * cam.K[1, 2])
    f = cam.K[0, 0]
    bw, bh = board.size_m
    Kinv = np.linalg.inv(cam.K)

    def pose(u, v, dist, axis, deg):
        ray = Kinv @ np.array([u, v, 1.0])
        c = ray / np.linalg.norm(ray) * dist
        R = Rotation.from_rotvec(np.radians(deg) * np.asarray(axis, float)).as_matrix()
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = c - R @ np.array([bw / 2, bh / 2, 0.0])
        return T

    d_half = f * bw / (0.5 * w)
    d_frontal = f * bw / (0.67 * w)
    kinds = {
        "tilted": [pose(w / 2, h / 2, d_half, ax, 45) for ax in
                   ((0, 1, 0), (0, -1, 0), (1, 0, 0), (-1, 0, 0))],
        "corners": [pose(u, v, d_half, ax, 20) for (u, v), ax in
                    zip(((w / 4, h / 4), (3 * w / 4, h / 4), (3 * w / 4, 3 * h / 4),
                         (w / 4, 3 * h / 4)),
                        ((1, -1, 0), (1, 1, 0), (-1, 1, 0), (-1, -1, 0)))],
        "frontal": [pose(w / 2, h / 2, d_frontal, (1, 0, 0), 0)],
    }
    return kinds


def _view_information(cam: CameraModel, board: BoardSpec, T_cam_board):
    """Unscaled information (J^T J, poses eliminated) one board view adds to the intrinsics,
    its number of residuals, and its tilt (deg) from face-on."""
    nq = 4 + len(cam.dist)
    uv, J = _project_jac(cam, T_cam_board, board.corners_board())
    w, h = cam.size if cam.size is not None else (2 * cam.K[0, 2], 2 * cam.K[1, 2])
    inside = np.repeat((uv[:, 0] > 10) & (uv[:, 0] < w - 10) & (uv[:, 1] > 10)
                       & (uv[:, 1] < h - 10), 2)
    J = J[inside]
    Jp, Jt = J[:, :6], J[:, 6:6 + nq]
    N = Jt.T @ Jp
    c = T_cam_board[:3, 3] + T_cam_board[:3, :3] @ np.r_[board.size_m[0] / 2,
                                                          board.size_m[1] / 2, 0]
    cos_tilt = abs(T_cam_board[:3, 2] @ c) / np.linalg.norm(c)
    return Jt.T @ Jt - N @ np.linalg.solve(Jp.T @ Jp, N.T), J.shape[0], cos_tilt


def images_needed(cam: CameraModel, board: BoardSpec, layout: MarkerLayout, dh, T_last_pbase,
                  distance_m: float, s2: float, n_residuals: int, n_images: int,
                  target_mm: float, target_deg: float, max_images: int = 200) -> dict:
    """How many more board images of each kind bring the implied sigma under the targets.

    The count aims at :data:`MARGIN` (80 %) of each target.

    Parameters
    ----------
    cam : CameraModel
        The calibration, with ``cov``.
    board : BoardSpec
        The intrinsics board.
    layout, dh, T_last_pbase, distance_m : as :func:`implied_pose_sigma`
    s2 : float
        Residual variance per coordinate of the calibration, px^2.
    n_residuals : int
        Its number of residuals (2 per corner, all views).
    n_images : int
        Its number of views (for ``like_yours``: more images like these, the information
        growing in proportion).
    target_mm, target_deg : float
        1-sigma targets on every world axis.
    max_images : int
        Give up beyond this many.

    Returns
    -------
    dict
        kind (``like_yours`` and those of :func:`board_view_kinds`) -> (n or None when even
        ``max_images`` do not suffice, (sigma_mm (3,), sigma_deg (3,)) with that many, or with
        ``max_images`` when None).
    """
    A = pose_sensitivity(cam, layout, dh, T_last_pbase, distance_m)
    # The calibration reports s^2 (J^T J)^-1 with one pooled residual variance s^2, so its
    # unscaled information is s^2 cov^-1, and adding views changes s^2 too: corners of a
    # board seen obliquely are found less precisely (variance taken as s^2 / cos^4(tilt):
    # 4x at 45 deg, about what 45 deg views rendered by warpsim give), which raises the
    # pooled s^2 for every term.
    info0 = s2 * np.linalg.inv(cam.cov)
    m0 = max(n_residuals, 1)

    def sigma(info_u, sse, m):
        s2_pooled = sse / max(m - len(info_u), 1)
        cov = A @ (s2_pooled * np.linalg.inv(info_u)) @ A.T
        sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
        return 1000.0 * sd[3:], np.degrees(sd[:3])

    def ok(sg):
        # Aim at 80 % of the target: images actually taken are never the nominal ones
        # (rendered checks: the nominal prediction was 12-35 % optimistic).
        return np.all(sg[0] <= MARGIN * target_mm) and np.all(sg[1] <= MARGIN * target_deg)

    # More images like the ones given: the information grows with their number.
    n0 = max(int(n_images), 1)
    mm0, deg0 = sigma(info0, s2 * m0, m0)
    ratio = max(max(mm0) / (MARGIN * target_mm), max(deg0) / (MARGIN * target_deg))
    n_like = max(0, int(np.ceil(n0 * ratio ** 2 - n0)))
    out = {"like_yours": (n_like, (mm0 / np.sqrt((n0 + n_like) / n0),
                                   deg0 / np.sqrt((n0 + n_like) / n0)))}
    for kind, poses in board_view_kinds(cam, board).items():
        views = [_view_information(cam, board, T) for T in poses]

        def at(n):
            info, sse, m = info0.copy(), s2 * m0, m0
            for i in range(n):
                inf_i, m_i, c_i = views[i % len(views)]
                info += inf_i
                sse += m_i * s2 / c_i ** 4
                m += m_i
            return sigma(info, sse, m)

        if not ok(at(max_images)):
            out[kind] = (None, at(max_images))
            continue
        lo, hi = 0, max_images
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if ok(at(mid)):
                hi = mid
            else:
                lo = mid
        n = 0 if ok(at(0)) else hi
        out[kind] = (n, at(n))
    return out
