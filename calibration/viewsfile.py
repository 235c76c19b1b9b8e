"""The image folder of a calibration session: images plus ``views.yaml``.

``views.yaml`` (in the image folder) says what was known when each image was taken::

    camera:                    # fixed camera (omit for eye-in-hand)
      T_world_cam: {position_m: [x, y, z], quaternion_xyzw: [x, y, z, w]}
      sigma_position_mm: 0.5   # 1-sigma per axis of that pose (propagated)
      sigma_rotation_deg: 0.05
    arm:                       # eye-in-hand: 1-sigma of each T_world_flange (optional)
      sigma_position_mm: 0.1
      sigma_rotation_deg: 0.01
    theta_sigma_rad: 0.0       # 1-sigma of each joint angle reading
    views:
      - {file: view00.png, theta_rad: [0.0, -0.5]}
      - {file: view01.png, theta_rad: [1.2, 0.3], T_world_cam: {...}}   # own camera pose
      - {file: view02.png, theta_rad: [1.2, 0.3], T_world_flange: {...}} # eye-in-hand

A view's own ``T_world_cam`` overrides the folder's; each distinct camera pose is one
independent camera for the uncertainty. Angles may be written as numbers or ``pi/2``-style
strings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from sewtwin.calibration import _fields as F
from sewtwin.calibration.detect import Detector
from sewtwin.calibration.intrinsics import read_image
from sewtwin.calibration.layout import MarkerLayout
from sewtwin.calibration.solve import View
from sewtwin.errors import CalibrationError, ConfigError
from sewtwin.transforms import pose_from_transform
from sewtwin.yamlio import load_yaml

__all__ = ["Session", "load_session", "write_views_yaml"]

@dataclass
class Session:
    """A loaded image folder.

    Attributes
    ----------
    views : list of View
        One per image (detections done), in file order.
    images : list of Path
    sigma_extrinsic_m, sigma_extrinsic_rad, sigma_theta_rad : float
        1-sigma inputs for :func:`sewtwin.calibration.solve.estimate_T_world_temp`.
    mode : {"fixed", "eye_in_hand"}
    unlisted : list of str
        Image files in the folder that views.yaml does not list (not used).
    """

    views: list
    images: list
    sigma_extrinsic_m: float
    sigma_extrinsic_rad: float
    sigma_theta_rad: float
    mode: str
    unlisted: list = field(default_factory=list)


def load_session(folder, layout: MarkerLayout, *, n_joints: int = 2, camera_matrix=None,
                 dist=None, image_size=None, joint_lower=None, joint_upper=None,
                 progress: bool = False, image_size_at=None) -> Session:
    """Read ``views.yaml`` and every image it lists in ``folder``, and detect the markers.

    views.yaml is checked whole before any image is read.

    Parameters
    ----------
    folder : path-like
    layout : MarkerLayout
    n_joints : int
        Positioner joints (length of each ``theta_rad``).
    camera_matrix, dist : optional
        Intrinsics for the ChArUco interpolation.
    image_size : (int, int), optional
        Expected (width, height) px (from the intrinsics file).
    image_size_at : (path, int or None), optional
        Where ``image_size`` was read (the camera file and line): a mismatch is then a
        ConfigError naming that field.
    joint_lower, joint_upper : (n_joints,) array_like, rad, optional
        The cell's positioner limits: an angle outside them is a ConfigError of its own.
    progress : bool
        Show a progress bar while the images are read.

    Returns
    -------
    Session

    Raises
    ------
    sewtwin.errors.ConfigError
        Missing or malformed views.yaml (one line: file, line, field, what was expected).
    sewtwin.errors.CalibrationError
        Unreadable or missing images, images of different sizes or not matching the
        intrinsics, or no markers found in any image.
    """
    folder = Path(folder)
    vf = folder / "views.yaml"
    if not folder.is_dir():
        raise CalibrationError("image folder not found", file=folder)
    if not vf.is_file():
        raise ConfigError("missing views.yaml: it lists each image with its positioner angles "
                          "theta_rad and the camera pose (see docs/calibration.md)", file=vf)
    doc = load_yaml(vf, "views")
    specs, sig = _parse_views(doc, n_joints, joint_lower, joint_upper)
    detector = Detector(layout, camera_matrix, dist)
    views, images, size = [], [], None
    it = specs
    if progress:
        from tqdm import tqdm
        it = tqdm(specs, desc="reading images", unit="image", leave=False, disable=None)
    for name, theta, T_wc, T_wf in it:
        path = folder / name
        img = read_image(path)
        sz = (int(img.shape[1]), int(img.shape[0]))
        if size is None:
            size = sz
        elif sz != size:
            raise CalibrationError(f"images of different sizes: {sz[0]}x{sz[1]} px here, "
                                   f"{size[0]}x{size[1]} px in {images[0].name}", file=path)
        if image_size is not None and sz != tuple(image_size) and image_size_at is not None:
            raise ConfigError(f"expected the images' size [{sz[0]}, {sz[1]}] ({path} is "
                              f"{sz[0]}x{sz[1]} px), got [{image_size[0]}, {image_size[1]}]",
                              file=image_size_at[0], line=image_size_at[1],
                              field="image_size_px")
        if image_size is not None and sz != tuple(image_size):
            raise CalibrationError(f"image is {sz[0]}x{sz[1]} px but the intrinsics are for "
                                   f"{image_size[0]}x{image_size[1]} px", file=path)
        views.append(View(name, detector(img), theta, T_world_cam=T_wc, T_world_flange=T_wf))
        images.append(path)
    if all(len(v.detection) == 0 for v in views):
        raise CalibrationError(f"no markers of the layout '{layout.name}' found in any of the "
                               f"{len(views)} images (wrong layout file, dictionary, or "
                               f"images?)", file=folder)
    listed = {p.resolve() for p in images}
    unlisted = sorted(f.name for f in folder.iterdir()
                      if f.suffix.lower() in IMAGE_SUFFIXES and f.resolve() not in listed)
    return Session(views=views, images=images, unlisted=unlisted, **sig)


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
_TOP_KEYS = ("camera", "arm", "theta_sigma_rad", "views")
_VIEW_KEYS = ("file", "theta_rad", "T_world_cam", "T_world_flange")
_SIGMA_KEYS = ("sigma_position_mm", "sigma_rotation_deg")


def _parse_views(doc, n_joints, lower, upper):
    """Check views.yaml whole: ([(file, theta, T_world_cam, T_world_flange)], sigma kwargs)."""
    d = F.mapping(doc, "", doc.data, "a mapping with a list 'views' (docs/calibration.md)")
    F.known_keys(doc, "", d, _TOP_KEYS, need=("views",))
    if not isinstance(d["views"], list) or not d["views"]:
        raise doc.error("views", "expected a non-empty list of {file: NAME, theta_rad: [...]}")
    cam = F.mapping(doc, "camera", d.get("camera") or {}, "a mapping")
    arm = F.mapping(doc, "arm", d.get("arm") or {}, "a mapping")
    F.known_keys(doc, "camera", cam, ("T_world_cam",) + _SIGMA_KEYS)
    F.known_keys(doc, "arm", arm, _SIGMA_KEYS)
    T_cam_default = F.pose(doc, "camera.T_world_cam", cam["T_world_cam"]) \
        if "T_world_cam" in cam else None
    lower = None if lower is None else np.asarray(lower, float)
    upper = None if upper is None else np.asarray(upper, float)
    specs, modes, seen = [], set(), {}
    for i, node in enumerate(d["views"]):
        where = f"views[{i}]"
        node = F.mapping(doc, where, node, "{file: NAME, theta_rad: [...]}")
        F.known_keys(doc, where, node, _VIEW_KEYS, need=("file", "theta_rad"))
        name = node["file"]
        if not isinstance(name, str) or not name.strip():
            raise doc.error(f"{where}.file", f"expected an image file name, got {name!r}")
        if name in seen:
            raise doc.error(f"{where}.file", f"{name} is listed twice (also views[{seen[name]}])")
        seen[name] = i
        th = node["theta_rad"]
        if not isinstance(th, list) or len(th) != n_joints:
            raise doc.error(f"{where}.theta_rad", f"expected a list of {n_joints} joint angles "
                                                   f"(rad), got {th!r}"[:200])
        theta = np.array([F.angle(doc, f"{where}.theta_rad[{j}]", v) for j, v in enumerate(th)])
        for j, a in enumerate(theta):
            if lower is not None and upper is not None and not lower[j] <= a <= upper[j]:
                raise doc.error(f"{where}.theta_rad[{j}]",
                                f"joint {j + 1} angle {a:g} rad is outside the cell's "
                                f"positioner limits [{lower[j]:g}, {upper[j]:g}] rad")
        T_wc = F.pose(doc, f"{where}.T_world_cam", node["T_world_cam"]) \
            if "T_world_cam" in node else T_cam_default
        T_wf = F.pose(doc, f"{where}.T_world_flange", node["T_world_flange"]) \
            if "T_world_flange" in node else None
        if T_wf is not None and "T_world_cam" in node:
            raise doc.error(where, "expected T_world_cam (fixed camera) or T_world_flange "
                                   "(camera on the flange), not both")
        if T_wf is not None:
            T_wc = None
            modes.add("eye_in_hand")
        elif T_wc is not None:
            modes.add("fixed")
        else:
            raise doc.error(where, "expected a camera pose: camera.T_world_cam for the folder, "
                                   "or T_world_cam / T_world_flange for this view")
        if len(modes) > 1:
            raise doc.error(where, "mixes fixed-camera views (T_world_cam) with eye-in-hand "
                                   "views (T_world_flange)")
        specs.append((name, theta, T_wc, T_wf))
    mode = modes.pop()
    src, key = (cam, "camera") if mode == "fixed" else (arm, "arm")
    sig = {k: F.number(doc, f"{key}.{k}", src.get(k, 0.0), lo=0.0) for k in _SIGMA_KEYS}
    return specs, dict(
        sigma_extrinsic_m=sig["sigma_position_mm"] / 1000.0,
        sigma_extrinsic_rad=math.radians(sig["sigma_rotation_deg"]),
        sigma_theta_rad=F.number(doc, "theta_sigma_rad", d.get("theta_sigma_rad", 0.0), lo=0.0),
        mode=mode)


def _pose_node(T) -> dict:
    p, q = pose_from_transform(T)
    return {"position_m": [float(v) for v in p], "quaternion_xyzw": [float(v) for v in q]}


def write_views_yaml(folder, files, thetas, *, T_world_cam=None, T_world_flange=None,
                     sigma_position_mm: float = 0.0, sigma_rotation_deg: float = 0.0,
                     theta_sigma_rad: float = 0.0, comment: str = "") -> Path:
    """Write ``views.yaml`` for images already saved in ``folder`` (see module doc).

    Parameters
    ----------
    files : sequence of str
    thetas : (n, m) array_like, rad
    T_world_cam : (4, 4) array_like, optional
        Fixed camera.
    T_world_flange : (n, 4, 4) array_like, optional
        Eye-in-hand arm poses.
    """
    from sewtwin.fileio import atomic_write

    doc: dict = {}
    views = []
    for k, (f, th) in enumerate(zip(files, np.asarray(thetas, float))):
        v = {"file": str(f), "theta_rad": [float(x) for x in th]}
        if T_world_flange is not None:
            v["T_world_flange"] = _pose_node(np.asarray(T_world_flange)[k])
        views.append(v)
    if T_world_cam is not None:
        doc["camera"] = {"T_world_cam": _pose_node(T_world_cam),
                         "sigma_position_mm": float(sigma_position_mm),
                         "sigma_rotation_deg": float(sigma_rotation_deg)}
    else:
        doc["arm"] = {"sigma_position_mm": float(sigma_position_mm),
                      "sigma_rotation_deg": float(sigma_rotation_deg)}
    doc["theta_sigma_rad"] = float(theta_sigma_rad)
    doc["views"] = views
    out = Path(folder) / "views.yaml"
    with atomic_write(out) as fh:
        fh.write((f"# {comment}\n" if comment else "")
                 + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))
    return out
