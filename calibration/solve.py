"""Estimate T_world_temp (the paper's T_world2temp, eq. 15) from marker views at known angles.

Measurement model of point j (in pbase) seen in view k::

    uv_kj = project(K, dist, T_cam_world_k @ T_world_temp @ T_temp_pbase(theta_k) @ p_j)

with ``T_temp_pbase`` the positioner's DH forward kinematics. With a fixed camera,
``T_world_cam`` is known (from a world-fixed board or the cell file, with a stated
uncertainty); eye-in-hand (camera on the flange), ``T_world_cam_k = T_world_flange_k @
T_flange_cam`` with the arm poses known and ``T_flange_cam`` estimated as well.

The pipeline (:func:`estimate_T_world_temp`):

1. Per view, IPPE (:func:`cv2.solvePnPGeneric`) gives both poses of a planar target (a single
   SQPnP pose for a non-planar one); each becomes a candidate T_world_temp. Eye-in-hand
   first runs :func:`cv2.calibrateHandEye` on the targets' temp frames (static in the world).
2. The planar ambiguity and bad views are settled by consensus: the candidate that the most
   views agree with (within 10 mm and 3 deg) wins; each view keeps its candidate closest to
   it; views that agree with none are set aside.
3. All views are refined jointly by :func:`scipy.optimize.least_squares` on reprojection
   error in px with a robust loss (soft L1, 1 px scale), then points and views whose
   residuals are gross are rejected (with the reason kept) and a plain least-squares fit on
   the inliers gives the estimate.
4. Covariance: ``s^2 (J^T J)^-1`` from the Jacobian at the solution with the residual
   variance s^2, floored by a view-clustered (sandwich) estimate so that errors shared by
   the points of one image are not counted as independent; then the input uncertainty of
   the camera extrinsics (or arm poses) and of the joint angles is propagated through the
   solution's sensitivity ``d x / d c = -(J^T J)^-1 J^T J_c``.

Parameters of T_world_temp: ``R = Exp(omega) R0`` (omega in world axes, rad) and
``t = t0 + v`` (world, m); the reported 1-sigma values are about and along world axes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from sewtwin.calibration.detect import Detection
from sewtwin.calibration.layout import MarkerLayout
from sewtwin.errors import CalibrationError
from sewtwin.positioner import forward_kinematics
from sewtwin.transforms import invert_transform

__all__ = ["View", "CameraModel", "CalibrationResult", "estimate_T_world_temp",
           "pose_error", "single_view_average", "candidate_poses"]


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics used by the solver.

    Attributes
    ----------
    K : (3, 3) ndarray, px
    dist : (d,) ndarray
        OpenCV distortion coefficients (k1 k2 p1 p2 k3 ...).
    size : (int, int) or None
        Image width, height, px.
    cov : (4 + d, 4 + d) ndarray or None
        Covariance of ``[fx, fy, cx, cy, *dist]`` (px^2 for the first four), as written by
        ``sewtwin calibrate intrinsics``; ``None``: the intrinsics are taken as exact.
    """

    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    size: tuple[int, int] | None = None
    cov: np.ndarray | None = None

    @property
    def params(self) -> np.ndarray:
        """``[fx, fy, cx, cy, *dist]`` (4 + d,)."""
        K = np.asarray(self.K, float)
        return np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], np.ravel(self.dist)]

    def with_params(self, q) -> "CameraModel":
        """The same camera with ``[fx, fy, cx, cy, *dist]`` replaced by ``q``."""
        q = np.asarray(q, float)
        K = np.array(self.K, float)
        K[0, 0], K[1, 1], K[0, 2], K[1, 2] = q[:4]
        return CameraModel(K, q[4:].copy(), self.size, self.cov)


@dataclass(frozen=True)
class View:
    """One image's detections and what was known when it was taken.

    Attributes
    ----------
    name : str
        Image name (for reports).
    detection : Detection
    theta : (m,) ndarray, rad
        Positioner joint angles.
    T_world_cam : (4, 4) ndarray or None
        Fixed-camera mode: the camera pose in world (m).
    T_world_flange : (4, 4) ndarray or None
        Eye-in-hand mode: the arm flange pose in world (m).
    """

    name: str
    detection: Detection
    theta: np.ndarray
    T_world_cam: np.ndarray | None = None
    T_world_flange: np.ndarray | None = None


@dataclass
class CalibrationResult:
    """The estimate and its uncertainty.

    Attributes
    ----------
    T_world_temp : (4, 4) ndarray
    cov : (6, 6) ndarray
        Total covariance of ``[omega (rad), v (m)]`` (world axes).
    cov_measurement, cov_intrinsics, cov_extrinsic, cov_theta : (6, 6) ndarray
        Its parts: image measurements, camera intrinsics (the propagated covariance, or with
        ``refine`` what the posterior adds over exact intrinsics), camera extrinsics (or arm
        poses), joint angles.
    sigma_position_mm : (3,) ndarray
        1-sigma along world x, y, z, mm.
    sigma_rotation_deg : (3,) ndarray
        1-sigma about world x, y, z, deg.
    rms_px : float
        Reprojection RMS over the inlier points (per coordinate... see ``rms_kind``), px.
    per_view : list of dict
        name, n_points, n_inliers, rms_px, used (bool), reason (str).
    n_points : int
        Inlier points in the final fit.
    T_flange_cam : (4, 4) ndarray or None
        Eye-in-hand: the estimated camera pose on the flange.
    mode : {"fixed", "eye_in_hand"}
    intrinsics_mode : {"refine", "propagate", "fixed"}
        How the intrinsics entered (``fixed`` when the camera had no covariance).
    camera : CameraModel
        The intrinsics used; refined by the session's views with ``refine``.
    intrinsics_sigma : (4 + d,) ndarray or None
        ``refine``: posterior 1-sigma of ``[fx, fy, cx, cy, *dist]``.
    """

    T_world_temp: np.ndarray
    cov: np.ndarray
    cov_measurement: np.ndarray
    cov_extrinsic: np.ndarray
    cov_theta: np.ndarray
    sigma_position_mm: np.ndarray
    sigma_rotation_deg: np.ndarray
    rms_px: float
    per_view: list
    n_points: int
    T_flange_cam: np.ndarray | None = None
    mode: str = "fixed"
    cov_intrinsics: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))
    intrinsics_mode: str = "fixed"
    camera: "CameraModel | None" = None
    intrinsics_sigma: np.ndarray | None = None

    @property
    def n_views_used(self) -> int:
        return sum(1 for v in self.per_view if v["used"])

    def contains(self, T_true, k: float = 3.0) -> bool:
        """True if each of the 6 error components of ``T_true`` is within k sigma."""
        e = _err6(self.T_world_temp, T_true)
        return bool(np.all(np.abs(e) <= k * np.sqrt(np.diag(self.cov))))

    def mahalanobis2(self, T_true) -> float:
        """Squared Mahalanobis distance of ``T_true`` from the estimate (chi^2, 6 dof)."""
        e = _err6(self.T_world_temp, T_true)
        return float(e @ np.linalg.solve(self.cov, e))


def _err6(T_est, T_true) -> np.ndarray:
    """[omega, v] such that T_true = (Exp(omega) R_est, t_est + v)."""
    w = Rotation.from_matrix(T_true[:3, :3] @ T_est[:3, :3].T).as_rotvec()
    return np.concatenate([w, T_true[:3, 3] - T_est[:3, 3]])


def pose_error(T_est, T_true) -> tuple[float, float]:
    """Position error (mm) and rotation error angle (deg) between two (4, 4) transforms."""
    T_est, T_true = np.asarray(T_est, float), np.asarray(T_true, float)
    dp = 1000.0 * float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]))
    da = float(np.degrees(Rotation.from_matrix(T_est[:3, :3] @ T_true[:3, :3].T).magnitude()))
    return dp, da


def _apply6(T0, x) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix() @ T0[:3, :3]
    T[:3, 3] = T0[:3, 3] + x[3:6]
    return T


# ----------------------------------------------------------------- projection
def _project(cam: CameraModel, T_cam_obj, p_obj) -> np.ndarray:
    import cv2

    rvec = cv2.Rodrigues(np.ascontiguousarray(T_cam_obj[:3, :3]))[0]
    uv, _ = cv2.projectPoints(p_obj.reshape(-1, 1, 3), rvec, T_cam_obj[:3, 3], cam.K, cam.dist)
    return uv.reshape(-1, 2)


class _Problem:
    """Stacked residuals of all views for a parameter vector (and perturbations).

    Parameters ``x``: ``[omega, v]`` of T_world_temp (6), eye-in-hand also ``[omega, v]`` of
    T_flange_cam (6), then, when the intrinsics are refined, ``dq`` (4 + d): the change of
    ``[fx, fy, cx, cy, *dist]`` from the camera file's values.
    """

    def __init__(self, layout, cam, views, dh, T_last_pbase, mode):
        self.cam = cam
        self.q0 = cam.params
        self.mode = mode
        self.dh = dh
        self.T_last_pbase = T_last_pbase
        self.views = views
        self.P = [layout.points_pbase[v.detection.point_idx] for v in views]
        self.uv = [v.detection.uv for v in views]
        self.theta = np.array([v.theta for v in views], float)
        self.FK = forward_kinematics(dh, self.theta, T_last_pbase)
        if mode == "fixed":
            self.T_ext = np.array([v.T_world_cam for v in views], float)
        else:
            self.T_ext = np.array([v.T_world_flange for v in views], float)
        self.masks = [np.ones(len(p), bool) for p in self.P]
        self.active = list(range(len(views)))
        self.n_pose = 6 if mode == "fixed" else 12
        self.refine = False          # intrinsics among the parameters
        self.prior_rows = None       # (4 + d, 4 + d): prior residual = prior_rows @ dq

    @property
    def n_par(self) -> int:
        return self.n_pose + (len(self.q0) if self.refine else 0)

    def camera(self, x) -> CameraModel:
        if not self.refine:
            return self.cam
        return self.cam.with_params(self.q0 + x[self.n_pose:])

    def T_cam_pbase(self, k, x, T0, C0, dext=None, dtheta=None):
        T_wt = _apply6(T0, x[:6])
        T_ext = self.T_ext[k] if dext is None else _apply6(self.T_ext[k], dext)
        FK = self.FK[k] if dtheta is None else forward_kinematics(
            self.dh, self.theta[k] + dtheta, self.T_last_pbase)
        if self.mode == "fixed":
            T_world_cam = T_ext
        else:
            T_world_cam = T_ext @ _apply6(C0, x[6:12])
        return invert_transform(T_world_cam) @ T_wt @ FK

    def residual_view(self, k, x, T0, C0, dext=None, dtheta=None, all_points=False):
        T = self.T_cam_pbase(k, x, T0, C0, dext, dtheta)
        m = slice(None) if all_points else self.masks[k]
        return (_project(self.camera(x), T, self.P[k][m]) - self.uv[k][m]).ravel()

    def intrinsics_jacobian(self, x, T0, C0) -> np.ndarray:
        """d(image residuals)/d[fx, fy, cx, cy, *dist] of the active views, (r, 4 + d)."""
        import cv2

        cam = self.camera(x)
        out = []
        for k in self.active:
            T = self.T_cam_pbase(k, x, T0, C0)
            _, J = cv2.projectPoints(self.P[k][self.masks[k]].reshape(-1, 1, 3),
                                     cv2.Rodrigues(np.ascontiguousarray(T[:3, :3]))[0],
                                     T[:3, 3], cam.K, cam.dist)
            out.append(J[:, 6:6 + len(self.q0)])
        return np.concatenate(out)

    def image_residuals(self, x, T0, C0):
        return np.concatenate([self.residual_view(k, x, T0, C0) for k in self.active])

    def residuals(self, x, T0, C0):
        r = self.image_residuals(x, T0, C0)
        if self.refine:
            r = np.concatenate([r, self.prior_rows @ x[self.n_pose:]])
        return r


def _num_jac(fun, x0, step):
    """Central-difference Jacobian of fun at x0 (fun returns (r,))."""
    f0 = fun(x0)
    J = np.empty((len(f0), len(x0)))
    for i in range(len(x0)):
        dx = np.zeros_like(x0)
        dx[i] = step[i]
        J[:, i] = (fun(x0 + dx) - fun(x0 - dx)) / (2 * step[i])
    return J


# ----------------------------------------------------------------- initial poses
def candidate_poses(layout: MarkerLayout, cam: CameraModel, det: Detection):
    """Per-view PnP solutions T_cam_pbase (both IPPE poses for a planar target).

    Returns
    -------
    list of ((4, 4) ndarray, float)
        Candidate poses with their RMS reprojection error (px), best first.
    """
    import cv2

    P = layout.points_pbase[det.point_idx]
    uv = det.uv.reshape(-1, 1, 2)
    Pc = P - P.mean(axis=0)
    sv = np.linalg.svd(Pc, compute_uv=False)
    planar = sv[-1] < 1e-6 * max(sv[0], 1e-12) or sv[-1] / np.sqrt(len(P)) < 1e-5
    flag = cv2.SOLVEPNP_IPPE if planar else cv2.SOLVEPNP_SQPNP
    try:
        n, rvecs, tvecs, errs = cv2.solvePnPGeneric(P.reshape(-1, 1, 3), uv, cam.K, cam.dist,
                                                    flags=flag)
    except cv2.error:
        return []
    out = []
    for i in range(n):
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rvecs[i])[0]
        T[:3, 3] = np.ravel(tvecs[i])
        out.append((T, float(np.ravel(errs)[i]) if errs is not None else np.nan))
    return sorted(out, key=lambda c: c[1])


def _close(Ta, Tb, tol_mm, tol_deg) -> bool:
    dp, da = pose_error(Ta, Tb)
    return dp <= tol_mm and da <= tol_deg


def _consensus(cands, tol_mm=10.0, tol_deg=3.0):
    """Pick one candidate per view by agreement.

    cands : list (views) of lists of (T, err). Returns (index per view or -1, T_mean).
    """
    flat = [(k, i, T, e) for k, cs in enumerate(cands) for i, (T, e) in enumerate(cs)]
    if not flat:
        return [-1] * len(cands), None
    best, best_key = None, None
    for k, i, T, e in flat:
        support = sum(1 for cs in cands if any(_close(T, Tb, tol_mm, tol_deg) for Tb, _ in cs))
        key = (support, -e)
        if best_key is None or key > best_key:
            best, best_key = T, key
    choice = []
    for cs in cands:
        d = [(pose_error(T, best)[0] / tol_mm + pose_error(T, best)[1] / tol_deg, i)
             for i, (T, _) in enumerate(cs) if _close(T, best, tol_mm, tol_deg)]
        choice.append(min(d)[1] if d else -1)
    chosen = [cands[k][i][0] for k, i in enumerate(choice) if i >= 0]
    T_mean = np.eye(4)
    T_mean[:3, :3] = Rotation.from_matrix(np.array([T[:3, :3] for T in chosen])).mean().as_matrix()
    T_mean[:3, 3] = np.median(np.array([T[:3, 3] for T in chosen]), axis=0)
    return choice, T_mean


# ----------------------------------------------------------------- main entry
INTRINSICS_MODES = ("refine", "propagate", "fixed")


def estimate_T_world_temp(layout: MarkerLayout, camera: CameraModel, views, dh_rows,
                          T_last_pbase=None, *, sigma_extrinsic_m: float = 0.0,
                          sigma_extrinsic_rad: float = 0.0, sigma_theta_rad: float = 0.0,
                          min_views: int = 3, min_points: int = 6,
                          loss: str = "soft_l1", f_scale_px: float = 1.0,
                          point_outlier_px: float = 0.5, view_outlier_fraction: float = 0.3,
                          view_rms_factor: float = 5.0, intrinsics: str = "refine",
                          T_flange_cam0=None) -> CalibrationResult:
    """Estimate T_world_temp jointly from all views, with outlier rejection and 1-sigma.

    Parameters
    ----------
    layout : MarkerLayout
    camera : CameraModel
        With ``cov`` (from ``calibrate intrinsics``) the intrinsics' uncertainty enters the
        estimate as ``intrinsics`` says; without, they are taken as exact.
    views : sequence of View
        All with ``T_world_cam`` (fixed camera) or all with ``T_world_flange`` (eye-in-hand).
    dh_rows : positioner DH table (see :func:`sewtwin.positioner.forward_kinematics`)
    T_last_pbase : (4, 4) array_like, optional
    sigma_extrinsic_m, sigma_extrinsic_rad : float
        1-sigma of each axis of the known camera pose (fixed) or of each arm pose
        (eye-in-hand), position in m and rotation in rad, world axes. Each distinct
        ``T_world_cam`` counts as one independent camera; each arm pose is independent.
    sigma_theta_rad : float
        1-sigma of each joint angle reading, independent per view.
    min_views, min_points : int
        Fewer usable views, or fewer points in a view, is an error / a rejected view.
    loss, f_scale_px : robust loss of :func:`scipy.optimize.least_squares` and its scale (px).
    point_outlier_px : float
        Floor of the point rejection threshold (the threshold is
        ``max(point_outlier_px, 6 * robust sigma)`` on a point's residual norm), px.
    view_outlier_fraction : float
        A view with more than this fraction of outlier points is rejected as a whole
        (wrong ids, a wrong pose, a wrong joint reading).
    view_rms_factor : float
        A view whose robust RMS (``median point residual / sqrt(ln 2)``, the RMS for
        Gaussian noise) exceeds this many times the median over the views is rejected: a
        joint angle or camera pose slightly wrong shifts all its points.
    intrinsics : {"refine", "propagate", "fixed"}
        ``refine``: ``[fx, fy, cx, cy, *dist]`` are estimated together with the pose, the
        camera file's values and covariance acting as a Gaussian prior, so the session's
        own views add what they know about the intrinsics and the reported covariance is the
        joint posterior's. ``propagate``: the camera file's values are used as they are and
        their covariance is carried into the pose's through
        ``dx/dq = -(J^T J)^-1 J^T J_q``. ``fixed``: the intrinsics are taken as exact.
        Without ``camera.cov`` all three are ``fixed``.
    T_flange_cam0 : (4, 4) array_like, optional
        Eye-in-hand: a starting guess instead of :func:`cv2.calibrateHandEye`.

    Returns
    -------
    CalibrationResult

    Raises
    ------
    sewtwin.errors.CalibrationError
        Too few usable views, no consistent initial pose, or inconsistent view data.
    ValueError
        Unknown ``intrinsics`` mode.
    """
    if intrinsics not in INTRINSICS_MODES:
        raise ValueError(f"Expected intrinsics in {INTRINSICS_MODES}, got {intrinsics!r}")
    if camera.cov is None:
        intrinsics = "fixed"
    views = list(views)
    mode, per_view, usable = _check_views(camera, views, min_points, min_views)
    T_last_pbase = np.eye(4) if T_last_pbase is None else np.asarray(T_last_pbase, float)
    uviews = [views[k] for k in usable]
    T0, C0, choice = _initial_pose(layout, camera, uviews, dh_rows, T_last_pbase, mode,
                                   min_views, T_flange_cam0)
    prob = _Problem(layout, camera, uviews, dh_rows, T_last_pbase, mode)
    prob.active = [k for k, c in enumerate(choice) if c >= 0]
    for k, c in enumerate(choice):
        if c < 0:
            per_view[usable[k]]["reason"] = "initial pose agrees with no other view"
    x, reasons = _robust_fit(prob, T0, C0, loss=loss, f_scale_px=f_scale_px,
                             point_outlier_px=point_outlier_px,
                             view_outlier_fraction=view_outlier_fraction,
                             view_rms_factor=view_rms_factor, min_points=min_points,
                             min_views=min_views, refine=intrinsics == "refine")
    # Re-centre on the solution so the covariance is about the estimate.
    T_hat = _apply6(T0, x[:6])
    C_hat = None if C0 is None else _apply6(C0, x[6:12])
    xc = np.r_[np.zeros(prob.n_pose), x[prob.n_pose:]]
    cov = _covariance(prob, xc, T_hat, C_hat, sigma_extrinsic_m, sigma_extrinsic_rad,
                      sigma_theta_rad, propagate=intrinsics == "propagate")
    for j, k in enumerate(usable):
        pv = per_view[k]
        used = j in prob.active
        rk = prob.residual_view(j, xc, T_hat, C_hat, all_points=not used).reshape(-1, 2)
        pv["rms_px"] = float(np.sqrt(np.mean(np.sum(rk ** 2, axis=1))))
        if used:
            pv.update(used=True, n_inliers=int(prob.masks[j].sum()), reason="")
        else:
            pv["reason"] = reasons.get(j, pv["reason"] or "rejected")
    rr = prob.image_residuals(xc, T_hat, C_hat).reshape(-1, 2)
    cov6 = cov["total"][:6, :6]
    cam_hat = prob.camera(xc)
    q_sigma = None
    if prob.refine:
        q_sigma = np.sqrt(np.diag(cov["total"][prob.n_pose:, prob.n_pose:]))
    return CalibrationResult(
        T_world_temp=T_hat, cov=cov6, cov_measurement=cov["measurement"][:6, :6],
        cov_extrinsic=cov["extrinsic"][:6, :6], cov_theta=cov["theta"][:6, :6],
        sigma_position_mm=1000.0 * np.sqrt(np.diag(cov6)[3:]),
        sigma_rotation_deg=np.degrees(np.sqrt(np.diag(cov6)[:3])),
        rms_px=float(np.sqrt(np.mean(np.sum(rr ** 2, axis=1)))), per_view=per_view,
        n_points=len(rr), T_flange_cam=C_hat, mode=mode,
        cov_intrinsics=cov["intrinsics"][:6, :6], intrinsics_mode=intrinsics,
        camera=CameraModel(cam_hat.K, cam_hat.dist, camera.size, camera.cov),
        intrinsics_sigma=q_sigma)


def _check_views(camera, views, min_points, min_views):
    """Mode, per-view report entries and the indices of views with enough points."""
    if not views:
        raise CalibrationError("no views given")
    fixed = all(v.T_world_cam is not None for v in views)
    hand = all(v.T_world_flange is not None for v in views)
    if fixed == hand:
        raise CalibrationError("expected every view to give T_world_cam (fixed camera) or "
                               "every view to give T_world_flange (eye-in-hand), not a mix")
    mode = "fixed" if fixed else "eye_in_hand"
    per_view = [{"name": v.name, "n_points": len(v.detection), "n_inliers": 0,
                 "rms_px": float("nan"), "used": False, "reason": ""} for v in views]
    sizes = {v.detection.image_size for v in views}
    if len(sizes) > 1:
        raise CalibrationError(f"images of different sizes: {sorted(sizes)}; all views must "
                               f"come from one camera")
    if camera.size is not None and sizes and next(iter(sizes)) != tuple(camera.size):
        raise CalibrationError(f"images are {next(iter(sizes))} px but the intrinsics are for "
                               f"{tuple(camera.size)} px")
    usable = []
    for k, v in enumerate(views):
        if len(v.detection) < min_points:
            per_view[k]["reason"] = (f"only {len(v.detection)} marker points found "
                                     f"(need {min_points})")
        else:
            usable.append(k)
    if len(usable) < min_views:
        raise CalibrationError(f"too few usable views: {len(usable)} with >= {min_points} "
                               f"marker points, need {min_views}")
    return mode, per_view, usable


def _initial_pose(layout, camera, uviews, dh_rows, T_last_pbase, mode, min_views,
                  T_flange_cam0):
    """Consensus start: T_world_temp (4, 4), T_flange_cam (4, 4) or None, branch per view."""
    FK = forward_kinematics(dh_rows, np.array([v.theta for v in uviews], float), T_last_pbase)
    pnp = [candidate_poses(layout, camera, v.detection) for v in uviews]
    C0 = None
    if mode == "fixed":
        cands = [[(v.T_world_cam @ T @ invert_transform(F), e) for T, e in cs]
                 for v, cs, F in zip(uviews, pnp, FK)]
    else:
        # The temp frame is static in the world whatever theta is, so it is the hand-eye
        # "target": T_cam_temp_k = T_cam_pbase_k @ T_pbase_temp_k.
        T_cam_temp = [[T @ invert_transform(F) for T, _ in cs] for cs, F in zip(pnp, FK)]
        if T_flange_cam0 is not None:
            C0 = np.asarray(T_flange_cam0, float)
        else:
            C0 = _hand_eye(uviews, T_cam_temp)
        cands = [[(v.T_world_flange @ C0 @ T, e) for T, (_, e) in zip(tc, cs)]
                 for v, tc, cs in zip(uviews, T_cam_temp, pnp)]
    choice, T0 = _consensus(cands)
    if T0 is None or sum(1 for c in choice if c >= 0) < min_views:
        raise CalibrationError(f"no consistent initial pose: fewer than {min_views} views agree "
                               f"on T_world_temp within 10 mm and 3 deg")
    if mode == "eye_in_hand" and T_flange_cam0 is None:
        # Redo the hand-eye start with the consistent branch of every view.
        good = [k for k, c in enumerate(choice) if c >= 0]
        C0 = _hand_eye([uviews[k] for k in good], [[T_cam_temp[k][choice[k]]] for k in good])
        cands = [[(v.T_world_flange @ C0 @ T, e) for T, (_, e) in zip(tc, cs)]
                 for v, tc, cs in zip(uviews, T_cam_temp, pnp)]
        choice, T0 = _consensus(cands)
        if T0 is None:
            raise CalibrationError("no consistent initial pose after hand-eye calibration")
    return T0, C0, choice


def _robust_fit(prob, T0, C0, *, loss, f_scale_px, point_outlier_px, view_outlier_fraction,
                view_rms_factor, min_points, min_views, refine):
    """Robust start, then rounds of point and view rejection and plain least squares.

    Returns the parameters and ``{view index: reason}`` of the rejected views.
    """
    x = np.zeros(prob.n_par)
    sol = least_squares(prob.residuals, x, args=(T0, C0), loss=loss, f_scale=f_scale_px,
                        x_scale=np.full(prob.n_par, 1e-3), method="trf")
    x = sol.x
    reasons: dict[int, str] = {}
    n_views = len(prob.views)
    for _ in range(8):
        # Robust scale from every point of the currently active views.
        r_all = {k: prob.residual_view(k, x, T0, C0, all_points=True).reshape(-1, 2)
                 for k in range(n_views)}
        norms = np.concatenate([np.linalg.norm(r_all[k], axis=1) for k in prob.active])
        sig = 1.4826 * np.median(norms) / np.sqrt(np.log(4.0))  # Rayleigh median -> sigma
        thr = max(point_outlier_px, 6.0 * sig)
        active, reasons, rms = [], {}, {}
        for k in range(n_views):
            nk = np.linalg.norm(r_all[k], axis=1)
            good = nk <= thr
            frac_bad = 1.0 - good.mean()
            if frac_bad > view_outlier_fraction:
                reasons[k] = (f"{100 * frac_bad:.0f} % of its points are off by more than "
                              f"{thr:.2f} px (median {np.median(nk):.2f} px): wrong ids, "
                              f"wrong pose branch or wrong joint angles")
                continue
            if good.sum() < min_points:
                reasons[k] = f"only {good.sum()} inlier points"
                continue
            prob.masks[k] = good
            # Robust RMS (median point residual scaled to an RMS for Gaussian noise): a view
            # shifted as a whole (wrong joint angle) stands out, a few gross points do not.
            rms[k] = float(np.median(nk) / np.sqrt(np.log(2.0)))
            active.append(k)
        if active:
            med = float(np.median([rms[k] for k in active]))
            lim = view_rms_factor * med
            for k in list(active):
                if rms[k] > lim:
                    reasons[k] = (f"robust reprojection RMS {rms[k]:.3f} px is more than "
                                  f"{view_rms_factor:g} x the session's median {med:.3f} px: "
                                  f"a wrong joint angle or camera pose?")
                    active.remove(k)
        if len(active) < min_views:
            raise CalibrationError(f"too few consistent views: {len(active)} of {n_views} "
                                   f"left after outlier rejection, need {min_views}")
        changed = active != prob.active
        prob.active = active
        if refine and not prob.refine:
            # The session's own points now inform the intrinsics, weighed against the
            # camera file's covariance at the session's pixel noise.
            prob.refine = True
            L = np.linalg.cholesky(prob.cam.cov)
            prob.prior_rows = max(sig, 1e-3) * np.linalg.inv(L)
            x = np.r_[x, np.zeros(len(prob.q0))]
            changed = True
        sol = least_squares(prob.residuals, x, args=(T0, C0), loss="linear",
                            x_scale=_x_scale(prob), method="trf")
        x = sol.x
        if not changed:
            break
    return x, reasons


def _x_scale(prob) -> np.ndarray:
    sc = np.full(prob.n_pose, 1e-3)
    if prob.refine:
        sc = np.r_[sc, np.sqrt(np.diag(prob.cam.cov))]
    return sc


def _jac_steps(prob) -> np.ndarray:
    h = np.full(prob.n_pose, 1e-6)
    if prob.refine:
        h = np.r_[h, [1e-4] * 4, [1e-7] * (len(prob.q0) - 4)]
    return h


def _covariance(prob, xc, T_hat, C_hat, sigma_extrinsic_m, sigma_extrinsic_rad,
                sigma_theta_rad, propagate):
    """Covariance of all parameters and its parts (measurement, intrinsics, extrinsic, theta).

    Image rows carry the residual variance ``s^2``; the intrinsics prior (refine) enters as
    its information ``cov_q^-1``. The measurement part is floored by a view-clustered
    sandwich (errors shared by the points of one image are not independent).
    """
    fun = lambda z: prob.image_residuals(z, T_hat, C_hat)  # noqa: E731
    J = _num_jac(fun, xc, _jac_steps(prob))
    r = fun(xc)
    m, p = J.shape
    s2 = max(float(r @ r) / max(m - prob.n_pose, 1), 1e-12)
    prior = np.zeros((p, p))
    if prob.refine:
        n = prob.n_pose
        prior[n:, n:] = np.linalg.inv(prob.cam.cov)
    info = J.T @ J / s2 + prior
    bread = np.linalg.inv(info)
    cov_classic = bread
    meat = np.zeros((p, p))
    row = 0
    for k in prob.active:
        nk = 2 * int(prob.masks[k].sum())
        g = J[row:row + nk].T @ r[row:row + nk] / s2
        meat += np.outer(g, g)
        row += nk
    G = len(prob.active)
    meat *= (G / max(G - 1, 1)) * ((m - 1) / max(m - p, 1))
    cov_cluster = bread @ (meat + prior) @ bread
    cov_meas = _psd_max(cov_classic, cov_cluster)
    S = -bread @ J.T / s2   # d x / d r: x moves by S @ dr when the image residuals move by dr
    cov_q = np.zeros((p, p))
    if propagate:
        A = S @ prob.intrinsics_jacobian(xc, T_hat, C_hat)
        cov_q = A @ prob.cam.cov @ A.T
    elif prob.refine:
        # The intrinsics' share: what the posterior adds over the intrinsics held exact.
        n = prob.n_pose
        held = np.linalg.inv(J[:, :n].T @ J[:, :n] / s2)
        cov_q[:n, :n] = _psd_part(cov_meas[:n, :n] - _psd_max(held, cov_cluster[:n, :n]))
    cov_ext = _propagate_extrinsic(prob, S, xc, T_hat, C_hat, sigma_extrinsic_m,
                                   sigma_extrinsic_rad)
    cov_th = _propagate_theta(prob, S, xc, T_hat, C_hat, sigma_theta_rad)
    total = cov_meas + cov_ext + cov_th + (cov_q if propagate else 0.0)
    return dict(total=total, measurement=cov_meas if propagate else cov_meas - cov_q,
                intrinsics=cov_q, extrinsic=cov_ext, theta=cov_th)


def _psd_part(A) -> np.ndarray:
    w, V = np.linalg.eigh(0.5 * (A + A.T))
    return V @ np.diag(np.maximum(w, 0.0)) @ V.T


def _propagate_extrinsic(prob, S, x0, T_hat, C_hat, sigma_m, sigma_rad) -> np.ndarray:
    p = S.shape[0]
    cov = np.zeros((p, p))
    if sigma_m <= 0 and sigma_rad <= 0:
        return cov
    m = S.shape[1]
    sig_c = np.r_[[sigma_rad] * 3, [sigma_m] * 3]
    groups = _extrinsic_groups(prob) if prob.mode == "fixed" else [[k] for k in prob.active]
    for g in groups:
        Jc = np.zeros((m, 6))
        for i in range(6):
            if sig_c[i] == 0:
                continue
            d = np.zeros(6)
            d[i] = 1e-6
            Jc[:, i] = (_stack(prob, g, x0, T_hat, C_hat, d)
                        - _stack(prob, g, x0, T_hat, C_hat, -d)) / 2e-6
        A = S @ Jc
        cov += A @ np.diag(sig_c ** 2) @ A.T
    return cov


def _propagate_theta(prob, S, x0, T_hat, C_hat, sigma_theta_rad) -> np.ndarray:
    p, m = S.shape
    cov = np.zeros((p, p))
    if sigma_theta_rad <= 0:
        return cov
    mj = prob.theta.shape[1]
    for k in prob.active:
        Jt = np.zeros((m, mj))
        for i in range(mj):
            d = np.zeros(mj)
            d[i] = 1e-6
            Jt[:, i] = (_stack(prob, [k], x0, T_hat, C_hat, None, d)
                        - _stack(prob, [k], x0, T_hat, C_hat, None, -d)) / 2e-6
        A = S @ Jt
        cov += sigma_theta_rad ** 2 * A @ A.T
    return cov


def _psd_max(A, B):
    """A covariance at least as large as both A and B in every direction (eigen max)."""
    L = np.linalg.cholesky(A + 1e-30 * np.eye(len(A)))
    Li = np.linalg.inv(L)
    w, V = np.linalg.eigh(Li @ B @ Li.T)
    return L @ V @ np.diag(np.maximum(w, 1.0)) @ V.T @ L.T


def _extrinsic_groups(prob) -> list[list[int]]:
    """Active views grouped by identical T_world_cam (one camera = one group)."""
    groups: list[list[int]] = []
    for k in prob.active:
        for g in groups:
            if np.allclose(prob.T_ext[g[0]], prob.T_ext[k], atol=1e-12):
                g.append(k)
                break
        else:
            groups.append([k])
    return groups


def _stack(prob, group, x, T0, C0, dext=None, dtheta=None) -> np.ndarray:
    """All active residuals with the views in ``group`` perturbed."""
    return np.concatenate([prob.residual_view(k, x, T0, C0,
                                              dext if k in group else None,
                                              dtheta if k in group else None)
                           for k in prob.active])


def _hand_eye(views, T_cam_temp) -> np.ndarray:
    """T_flange_cam from cv2.calibrateHandEye (best PnP branch of each view)."""
    import cv2

    if len(views) < 3:
        raise CalibrationError(f"eye-in-hand needs at least 3 views, got {len(views)}")
    Rg = [v.T_world_flange[:3, :3] for v in views]
    tg = [v.T_world_flange[:3, 3] for v in views]
    Rt = [tc[0][:3, :3] for tc in T_cam_temp]
    tt = [tc[0][:3, 3] for tc in T_cam_temp]
    R, t = cv2.calibrateHandEye(Rg, tg, Rt, tt, method=cv2.CALIB_HAND_EYE_PARK)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.ravel(t)
    if not np.all(np.isfinite(T)):
        raise CalibrationError("hand-eye calibration failed: the arm poses do not rotate "
                               "enough between views")
    return T


def single_view_average(layout: MarkerLayout, camera: CameraModel, views, dh_rows,
                        T_last_pbase=None) -> np.ndarray:
    """Baseline: average of per-view solvePnP results (best IPPE branch, no joint fit).

    Fixed camera only. Rotation: :meth:`scipy.spatial.transform.Rotation.mean`;
    translation: arithmetic mean. Returns T_world_temp (4, 4).
    """
    Ts = []
    for v in views:
        cs = candidate_poses(layout, camera, v.detection)
        if not cs:
            continue
        F = forward_kinematics(dh_rows, np.asarray(v.theta, float), T_last_pbase)
        Ts.append(v.T_world_cam @ cs[0][0] @ invert_transform(F))
    if not Ts:
        raise CalibrationError("no view gave a pose")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_matrix(np.array([t[:3, :3] for t in Ts])).mean().as_matrix()
    T[:3, 3] = np.mean([t[:3, 3] for t in Ts], axis=0)
    return T
