"""Synthetic calibration sessions with ground truth: camera placement, views, corruptions.

Used by the tests, ``bench/bench_calib.py`` and ``sewtwin calibrate rehearse``. A session is
a fixed camera looking down at the template from about 0.6 m, the positioner stepped through
joint angles across its range, and one rendered image per accepted angle
(:func:`sewtwin.calibration.render.render_view`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from sewtwin.calibration.detect import Detection, Detector
from sewtwin.calibration.layout import MarkerLayout
from sewtwin.calibration.render import PinholeCamera, project_points, render_view
from sewtwin.calibration.solve import CameraModel, View, candidate_poses
from sewtwin.positioner import forward_kinematics
from sewtwin.transforms import apply_transform, invert_transform

__all__ = ["Session", "look_at", "make_session", "corrupt_views", "perturb_transform",
           "hat_occluder", "template_occluder", "eye_in_hand_session",
           "view_direction_spread_deg"]


def hat_occluder(semi_axes=(0.100, 0.084), height: float = 0.12, brim_z: float = 0.03,
                 band_height: float = 0.025):
    """Ray caster for the hat template (half-ellipsoid crown on an elliptic band), in pbase.

    Parameters follow :class:`sewtwin.cell.TemplateSpec` (m). Returns
    ``occluder(origin (3,), dirs (k, 3)) -> (k,)``: the ray parameter of the first hit of the
    crown or band (``inf`` for a miss), for :func:`sewtwin.calibration.render.render_view`.
    """
    a, b = float(semi_axes[0]), float(semi_axes[1])
    z0 = brim_z - band_height

    def first_hit(o, d):
        o = np.asarray(o, float)
        lam = np.full(len(d), np.inf)
        # Crown: ellipsoid scaled to the unit sphere, kept where z >= brim_z.
        s = np.array([1 / a, 1 / b, 1 / height])
        oc = (o - [0, 0, brim_z]) * s
        dc = d * s
        A = np.einsum("ij,ij->i", dc, dc)
        B = 2 * dc @ oc
        C = oc @ oc - 1
        disc = B * B - 4 * A * C
        ok = disc >= 0
        sq = np.sqrt(np.where(ok, disc, 0))
        for root in ((-B - sq) / (2 * A), (-B + sq) / (2 * A)):
            z = o[2] + root * d[:, 2]
            hit = ok & (root > 0) & (z >= brim_z)
            lam = np.where(hit, np.minimum(lam, root), lam)
        # Band: elliptic cylinder between the plate and the brim seam.
        A2 = (d[:, 0] / a) ** 2 + (d[:, 1] / b) ** 2
        B2 = 2 * (o[0] * d[:, 0] / a ** 2 + o[1] * d[:, 1] / b ** 2)
        C2 = (o[0] / a) ** 2 + (o[1] / b) ** 2 - 1
        disc = B2 * B2 - 4 * A2 * C2
        ok = (disc >= 0) & (A2 > 0)
        sq = np.sqrt(np.where(ok, disc, 0))
        with np.errstate(divide="ignore", invalid="ignore"):
            for root in ((-B2 - sq) / (2 * A2), (-B2 + sq) / (2 * A2)):
                z = o[2] + root * d[:, 2]
                hit = ok & (root > 0) & (z >= z0) & (z <= brim_z)
                lam = np.where(hit, np.minimum(lam, root), lam)
        return lam

    return first_hit


def template_occluder(template):
    """Ray caster of a cell's template (:class:`sewtwin.cell.TemplateSpec`), in pbase.

    The same call as :func:`hat_occluder`'s result, ``occluder(origin (3,), dirs (k, 3)) ->
    (k,)`` ray parameters of the first hit (``inf`` for a miss): the exact caster above for
    ``ellipsoid_crown``, the mesh's first ray hits (trimesh) for a ``mesh`` template.
    """
    if template.kind == "ellipsoid_crown":
        return hat_occluder(template.semi_axes, template.height, template.brim_z,
                            template.band_height)
    from sewtwin.surface import template_surface

    return template_surface(template).ray_first_hit


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_world_cam of an OpenCV camera (z forward, y down) at ``eye`` looking at ``target``.

    Parameters
    ----------
    eye, target : (3,) array_like, m, world
    up : (3,) array_like
        World direction that appears up in the image.

    Returns
    -------
    (4, 4) ndarray
    """
    eye, target, up = (np.asarray(a, float) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    y = -(up - (up @ z) * z)
    if np.linalg.norm(y) < 1e-9:
        raise ValueError("Expected an up direction not parallel to the viewing direction")
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = eye
    return T


def perturb_transform(T, rng, sigma_m: float, sigma_rad: float) -> np.ndarray:
    """T with a random world-axes rotation (sigma_rad per axis) and shift (sigma_m per axis)."""
    out = np.array(T, float)
    out[:3, :3] = Rotation.from_rotvec(rng.normal(0, sigma_rad, 3)).as_matrix() @ out[:3, :3]
    out[:3, 3] = out[:3, 3] + rng.normal(0, sigma_m, 3)
    return out


@dataclass
class Session:
    """A synthetic session: images, what the solver is told, and the truth.

    Attributes
    ----------
    camera : PinholeCamera
    T_world_temp : (4, 4) ndarray
        The truth.
    T_world_cam : (4, 4) ndarray
        The true camera pose (the solver is told ``T_world_cam_told``).
    T_world_cam_told : (4, 4) ndarray
    thetas : (n, m) ndarray, rad
    images : list of (h, w) uint8 ndarray
    views : list of View
    distances_m : (n, 2) ndarray
        Nearest and farthest visible layout point from the camera per view, m.
    """

    camera: PinholeCamera
    T_world_temp: np.ndarray
    T_world_cam: np.ndarray
    T_world_cam_told: np.ndarray
    thetas: np.ndarray
    images: list
    views: list
    distances_m: np.ndarray
    blur_px: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def camera_model(self) -> CameraModel:
        return CameraModel(self.camera.K, self.camera.dist, self.camera.size)


def _random_truth(rng: np.random.Generator) -> np.ndarray:
    """A true T_world_temp (4, 4) for a synthetic session: the positioner about 0.55 m ahead
    of the arm and 0.25 m up, perturbed by 5 mm and 2 deg (1-sigma per axis)."""
    T0 = np.eye(4)
    T0[:3, 3] = [0.55, 0.0, 0.25]
    return perturb_transform(T0, rng, 0.005, np.radians(2.0))


def _visible_ok(layout, camera, T_cam_pbase, min_cos: float, dist_range) -> tuple[bool, tuple]:
    """Boards facing the camera enough, inside the image, within the distance range."""
    p_cam = apply_transform(T_cam_pbase, layout.points_pbase)
    w, h = camera.size
    n_facing = 0
    for b, off in zip(layout.boards, layout.board_offsets):
        T = T_cam_pbase @ b.T_pbase_board
        c = T[:3, 3] + T[:3, :3] @ np.r_[b.size_m[0] / 2, b.size_m[1] / 2, 0]
        ray = c / np.linalg.norm(c)
        if ray @ T[:3, 2] > min_cos:       # board z points into the print, so along the ray
            n_facing += 1
    if n_facing < 2 or np.any(p_cam[:, 2] <= 0):
        return False, (0, 0)
    uv = project_points(camera, T_cam_pbase, layout.points_pbase)
    inside = (uv[:, 0] > 20) & (uv[:, 0] < w - 20) & (uv[:, 1] > 20) & (uv[:, 1] < h - 20)
    d = np.linalg.norm(p_cam, axis=1)
    ok = inside.mean() > 0.9 and d.min() >= dist_range[0] and d.max() <= dist_range[1]
    return bool(ok), (float(d.min()), float(d.max()))


def make_session(layout: MarkerLayout, dh_rows, rng: np.random.Generator, *, n_views: int = 12,
                 T_world_temp=None, T_last_pbase=None, camera: PinholeCamera | None = None,
                 blur_px=(0.3, 0.8), noise_sigma: float = 2.0, supersample: int = 3,
                 camera_sigma_m: float = 0.0, camera_sigma_rad: float = 0.0,
                 theta_lower=(-np.pi, -0.9), theta_upper=(np.pi, 0.9),
                 dist_range=(0.4, 0.8), min_points: int = 20,
                 occluder="hat", max_tries: int = 400) -> Session:
    """Render a fixed-camera session of ``n_views`` accepted views.

    Parameters
    ----------
    layout : MarkerLayout
    dh_rows : positioner DH table
    rng : numpy Generator
    n_views : int
    T_world_temp : (4, 4) array_like, optional
        The truth; default: the hat cell's nominal pose moved by a few mm and deg.
    camera : PinholeCamera, optional
        Default 1280 x 960, f = 1000 px.
    blur_px : (float, float)
        Per-view Gaussian blur sigma drawn uniformly from this range, px.
    noise_sigma : float
        Grey-level noise.
    camera_sigma_m, camera_sigma_rad : float
        The solver is told a camera pose off the truth by this much (per axis).
    theta_lower, theta_upper : (m,) rad
        Joint range sampled.
    dist_range : (float, float)
        Every layout point of an accepted view lies this far from the camera, m.
    min_points : int
        Views with fewer detected points are re-drawn.
    occluder : "hat", callable or None
        Opaque body hiding markers: the default hat template (:func:`hat_occluder`).

    Returns
    -------
    Session
    """
    camera = camera or PinholeCamera.simple()
    T_last_pbase = np.eye(4) if T_last_pbase is None else np.asarray(T_last_pbase, float)
    if T_world_temp is None:
        T_world_temp = _random_truth(rng)
    T_world_temp = np.asarray(T_world_temp, float)
    centre = apply_transform(T_world_temp, [0.0, 0.0, 0.1])   # pbase origin at theta = 0
    eye = centre + np.array([0.08, -0.33, 0.45]) + rng.normal(0, 0.02, 3)
    T_world_cam = look_at(eye, centre + rng.normal(0, 0.01, 3))
    told = perturb_transform(T_world_cam, rng, camera_sigma_m, camera_sigma_rad)
    detector = Detector(layout)
    if isinstance(occluder, str) and occluder == "hat":
        occluder = hat_occluder()
    lo, hi = np.asarray(theta_lower, float), np.asarray(theta_upper, float)
    thetas, images, views, dists, blurs = [], [], [], [], []
    # Stratify joint 1 over its range so the views spread around the template.
    tries = 0
    while len(views) < n_views:
        tries += 1
        if tries > max_tries:
            raise RuntimeError(f"could only place {len(views)} of {n_views} views")
        th = lo + (hi - lo) * rng.uniform(size=len(lo))
        th[0] = lo[0] + (hi[0] - lo[0]) * ((len(views) + rng.uniform()) / n_views)
        T_cam_pbase = invert_transform(T_world_cam) @ T_world_temp @ forward_kinematics(
            dh_rows, th, T_last_pbase)
        ok, d = _visible_ok(layout, camera, T_cam_pbase, np.cos(np.radians(55)), dist_range)
        if not ok:
            continue
        blur = rng.uniform(*blur_px)
        img = render_view(layout, camera, T_cam_pbase, supersample=supersample,
                          blur_sigma_px=blur, noise_sigma=noise_sigma, rng=rng,
                          occluder=occluder)
        det = detector(img)
        if len(det) < min_points:
            continue
        thetas.append(th)
        images.append(img)
        dists.append(d)
        blurs.append(blur)
        views.append(View(f"view{len(views):02d}", det, th, T_world_cam=told))
    return Session(camera, T_world_temp, T_world_cam, told, np.array(thetas), images, views,
                   np.array(dists), np.array(blurs))


def corrupt_views(session: Session, layout: MarkerLayout, rng: np.random.Generator,
                  fraction: float = 0.2) -> tuple[list, list[str]]:
    """Corrupt a fraction of the views, cycling through three kinds of fault.

    ``ids``: the detected point ids are shifted within the layout (as if markers were
    decoded with wrong ids); ``flip``: the image points are replaced by the projection
    through the view's other IPPE pose (a view that really supports the wrong branch);
    ``gross``: 25 % of the points move by 3-20 px.

    Returns
    -------
    (list of View, list of str)
        The new views and the kind applied per view ("" for untouched).
    """
    views = list(session.views)
    n_bad = int(round(fraction * len(views)))
    idx = rng.choice(len(views), n_bad, replace=False)
    kinds = [""] * len(views)
    cam = session.camera_model
    for j, k in enumerate(idx):
        v = views[k]
        d = v.detection
        kind = ("ids", "flip", "gross")[j % 3]
        if kind == "ids":
            n = len(layout.points_pbase)
            new_idx = (d.point_idx + rng.integers(5, n - 5)) % n
            order = np.argsort(new_idx)
            nd = Detection(new_idx[order], d.uv[order], d.marker_ids, d.image_size)
        elif kind == "flip":
            cs = candidate_poses(layout, cam, d)
            T_alt = cs[-1][0]
            if len(cs) < 2:   # no second branch: fall back to a 10 deg wrong pose
                T_alt = T_alt.copy()
                T_alt[:3, :3] = Rotation.from_euler("x", 10, degrees=True).as_matrix() @ T_alt[:3, :3]
            uv = project_points(session.camera, T_alt, layout.points_pbase[d.point_idx])
            nd = Detection(d.point_idx, uv + rng.normal(0, 0.05, uv.shape), d.marker_ids,
                           d.image_size)
        else:
            uv = d.uv.copy()
            sel = rng.choice(len(uv), max(1, len(uv) // 4), replace=False)
            ang = rng.uniform(0, 2 * np.pi, len(sel))
            mag = rng.uniform(3, 20, len(sel))
            uv[sel] += np.column_stack([np.cos(ang), np.sin(ang)]) * mag[:, None]
            nd = Detection(d.point_idx, uv, d.marker_ids, d.image_size)
        views[k] = View(v.name, nd, v.theta, v.T_world_cam, v.T_world_flange)
        kinds[k] = kind
    return views, kinds


def _facing_points(layout, T_cam_pbase, camera, min_cos: float = 0.35) -> np.ndarray:
    """Indices of layout points on boards/markers facing the camera and inside the image."""
    idx = []
    items = [(b.T_pbase_board, off, len(b.corners_board()))
             for b, off in zip(layout.boards, layout.board_offsets)]
    items += [(m.T_pbase_marker, off, 4) for m, off in zip(layout.markers, layout.marker_offsets)]
    for T_pp, off, n in items:
        T = T_cam_pbase @ T_pp
        ray = T[:3, 3] / np.linalg.norm(T[:3, 3])
        if ray @ T[:3, 2] > min_cos:
            idx.extend(range(off, off + n))
    idx = np.array(idx, int)
    if len(idx) == 0:
        return idx
    uv = project_points(camera, T_cam_pbase, layout.points_pbase[idx])
    w, h = camera.size
    ok = (uv[:, 0] > 5) & (uv[:, 0] < w - 5) & (uv[:, 1] > 5) & (uv[:, 1] < h - 5)
    return idx[ok]


def make_point_session(layout: MarkerLayout, dh_rows, rng: np.random.Generator, *,
                       n_views: int = 12, sigma_px: float = 0.08, T_world_temp=None,
                       T_last_pbase=None, camera: PinholeCamera | None = None,
                       camera_sigma_m: float = 0.0, camera_sigma_rad: float = 0.0,
                       eye_in_hand: bool = False, T_flange_cam=None,
                       theta_lower=(-np.pi, -0.9), theta_upper=(np.pi, 0.9)) -> Session:
    """Like :func:`make_session` but without images: detections are the true projections
    plus Gaussian noise of ``sigma_px`` per coordinate (fast; for statistics of the solver).

    With ``eye_in_hand`` the camera rides on the flange at ``T_flange_cam`` (default: 0.1 m
    ahead of the flange, looking along flange z) and every view has its own arm pose; the
    solver is told ``T_world_flange`` perturbed by ``camera_sigma_*``.
    """
    camera = camera or PinholeCamera.simple()
    T_last_pbase = np.eye(4) if T_last_pbase is None else np.asarray(T_last_pbase, float)
    if T_world_temp is None:
        T_world_temp = _random_truth(rng)
    T_world_temp = np.asarray(T_world_temp, float)
    centre = apply_transform(T_world_temp, [0.0, 0.0, 0.1])
    if T_flange_cam is None:
        T_flange_cam = np.eye(4)
        T_flange_cam[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
        T_flange_cam[:3, 3] = [0.03, -0.02, 0.10]
    T_flange_cam = np.asarray(T_flange_cam, float)
    eye0 = centre + np.array([0.08, -0.33, 0.45]) + rng.normal(0, 0.02, 3)
    T_world_cam0 = look_at(eye0, centre)
    told0 = perturb_transform(T_world_cam0, rng, camera_sigma_m, camera_sigma_rad)
    lo, hi = np.asarray(theta_lower, float), np.asarray(theta_upper, float)
    views, thetas, dists = [], [], []
    tries = 0
    while len(views) < n_views:
        tries += 1
        if tries > 2000:
            raise RuntimeError(f"could only place {len(views)} of {n_views} views")
        th = lo + (hi - lo) * rng.uniform(size=len(lo))
        th[0] = lo[0] + (hi[0] - lo[0]) * ((len(views) + rng.uniform()) / n_views)
        if eye_in_hand:
            az = rng.uniform(-np.pi, np.pi)
            eye = centre + np.array([0.35 * np.cos(az), 0.35 * np.sin(az), 0.42])
            T_wc = look_at(eye, centre + rng.normal(0, 0.02, 3))
            T_wc[:3, :3] = T_wc[:3, :3] @ Rotation.from_euler(
                "z", rng.uniform(-40, 40), degrees=True).as_matrix()
        else:
            T_wc = T_world_cam0
        T_cam_pbase = invert_transform(T_wc) @ T_world_temp @ forward_kinematics(
            dh_rows, th, T_last_pbase)
        ok, d = _visible_ok(layout, camera, T_cam_pbase, np.cos(np.radians(55)), (0.3, 0.9))
        if not ok:
            continue
        idx = _facing_points(layout, T_cam_pbase, camera)
        if len(idx) < 20:
            continue
        uv = project_points(camera, T_cam_pbase, layout.points_pbase[idx])
        uv = uv + rng.normal(0, sigma_px, uv.shape)
        det = Detection(idx, uv, {}, camera.size)
        if eye_in_hand:
            T_wf = T_wc @ invert_transform(T_flange_cam)
            told = perturb_transform(T_wf, rng, camera_sigma_m, camera_sigma_rad)
            views.append(View(f"view{len(views):02d}", det, th, T_world_flange=told))
        else:
            views.append(View(f"view{len(views):02d}", det, th, T_world_cam=told0))
        thetas.append(th)
        dists.append(d)
    s = Session(camera, T_world_temp, T_world_cam0, told0, np.array(thetas), [], views,
                np.array(dists))
    s.T_flange_cam = T_flange_cam
    return s


def view_direction_spread_deg(T_world_cams, layout, views, T_world_pbases) -> tuple[float, float]:
    """Spread of the viewing directions in world: (max pairwise angle, RMS angle to the mean), deg.

    A view's direction is the unit vector from its camera centre to the centroid of its
    detected layout points, in world.

    Parameters
    ----------
    T_world_cams : (n, 4, 4) array_like, m
        Camera pose of each view in world.
    layout : MarkerLayout
    views : sequence of n View
        Their detections give the points used.
    T_world_pbases : (n, 4, 4) array_like, m
        Template frame of each view in world (T_world_temp @ FK(theta_k)).
    """
    d = []
    for T_wc, v, T_wp in zip(T_world_cams, views, T_world_pbases):
        c = apply_transform(T_wp, layout.points_pbase[v.detection.point_idx]).mean(axis=0)
        u = c - T_wc[:3, 3]
        d.append(u / np.linalg.norm(u))
    d = np.array(d)
    pair = np.degrees(np.arccos(np.clip(d @ d.T, -1.0, 1.0)))
    m = d.mean(axis=0)
    m /= np.linalg.norm(m)
    to_mean = np.degrees(np.arccos(np.clip(d @ m, -1.0, 1.0)))
    return float(pair.max()), float(np.sqrt(np.mean(to_mean ** 2)))


def eye_in_hand_session(layout, dh, rng, *, n_views: int, T_last_pbase, blur_px=(0.3, 0.8),
                        noise_sigma: float = 2.0, supersample: int = 3,
                        dist_range=(0.4, 0.8), min_points: int = 20, max_tries: int = 2000):
    """Rendered eye-in-hand session under make_session's image conditions.

    The camera is on the flange at a fixed T_flange_cam; each view has its own arm pose,
    placing the camera 0.35 m out and 0.42 m up from the template centre at a random azimuth
    (full circle), looking at the centre (2 cm jitter) and rolled by +-40 deg. Joint 1 is
    stratified over its range, joint 2 uniform in +-0.9 rad, as in make_session.

    Parameters
    ----------
    layout : MarkerLayout
    dh : positioner DH table
    rng : numpy Generator
    n_views : int
    T_last_pbase : (4, 4) array_like
    blur_px : (float, float)
        Per-view Gaussian blur sigma drawn uniformly from this range, px.
    noise_sigma : float
        Grey-level noise.
    supersample : int
    dist_range : (float, float)
        Every layout point of an accepted view lies this far from the camera, m.
    min_points : int
        Views with fewer detected points are re-drawn.
    max_tries : int

    Returns
    -------
    dict
        T_world_temp (4, 4) truth, T_flange_cam (4, 4) truth, views (list of View with exact
        T_world_flange), T_world_cams (n, 4, 4), T_world_pbases (n, 4, 4), distances_m (n, 2)
        nearest and farthest layout point per view (m), camera (CameraModel).
    """
    camera = PinholeCamera.simple()
    T_world_temp = _random_truth(rng)
    centre = apply_transform(T_world_temp, [0.0, 0.0, 0.1])
    # Same camera mount as make_point_session's eye-in-hand default.
    T_flange_cam = np.eye(4)
    T_flange_cam[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    T_flange_cam[:3, 3] = [0.03, -0.02, 0.10]
    detector, occluder = Detector(layout), hat_occluder()
    lo, hi = np.array([-np.pi, -0.9]), np.array([np.pi, 0.9])
    views, cams, pbases, dists = [], [], [], []
    tries = 0
    while len(views) < n_views:
        tries += 1
        if tries > max_tries:
            raise RuntimeError(f"could only place {len(views)} of {n_views} views")
        th = lo + (hi - lo) * rng.uniform(size=2)
        th[0] = lo[0] + (hi[0] - lo[0]) * ((len(views) + rng.uniform()) / n_views)
        az = rng.uniform(-np.pi, np.pi)
        eye = centre + np.array([0.35 * np.cos(az), 0.35 * np.sin(az), 0.42])
        T_wc = look_at(eye, centre + rng.normal(0, 0.02, 3))
        T_wc[:3, :3] = T_wc[:3, :3] @ Rotation.from_euler(
            "z", rng.uniform(-40, 40), degrees=True).as_matrix()
        T_wp = T_world_temp @ forward_kinematics(dh, th, T_last_pbase)
        T_cp = invert_transform(T_wc) @ T_wp
        ok, d = _visible_ok(layout, camera, T_cp, np.cos(np.radians(55)), dist_range)
        if not ok:
            continue
        img = render_view(layout, camera, T_cp, supersample=supersample,
                          blur_sigma_px=rng.uniform(*blur_px), noise_sigma=noise_sigma,
                          rng=rng, occluder=occluder)
        det = detector(img)
        if len(det) < min_points:
            continue
        views.append(View(f"view{len(views):02d}", det, th,
                          T_world_flange=T_wc @ invert_transform(T_flange_cam)))
        cams.append(T_wc)
        pbases.append(T_wp)
        dists.append(d)
    return dict(T_world_temp=T_world_temp, T_flange_cam=T_flange_cam, views=views,
                T_world_cams=np.array(cams), T_world_pbases=np.array(pbases),
                distances_m=np.array(dists), camera=CameraModel(camera.K, camera.dist,
                                                                camera.size))
