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
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from sewtwin.calibration.detect import Detector
from sewtwin.calibration.intrinsics import read_image
from sewtwin.calibration.layout import MarkerLayout, _pose
from sewtwin.calibration.solve import View
from sewtwin.errors import CalibrationError, ConfigError
from sewtwin.transforms import pose_from_transform

__all__ = ["Session", "load_session", "write_views_yaml"]

_PI = re.compile(r"^\s*(-?)\s*(\d*\.?\d*)\s*\*?\s*pi\s*(?:/\s*(\d+\.?\d*))?\s*$")


def _angle(v, file, field) -> float:
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return float(v)
    if isinstance(v, str):
        m = _PI.match(v)
        if m:
            sign = -1.0 if m.group(1) else 1.0
            k = float(m.group(2)) if m.group(2) else 1.0
            d = float(m.group(3)) if m.group(3) else 1.0
            return sign * k * math.pi / d
    raise ConfigError(f"expected an angle in rad (a number or like pi/2), got {v!r}",
                      file=file, field=field)


def _num(doc, key, default, file, field) -> float:
    v = doc.get(key, default)
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise ConfigError(f"expected a number, got {v!r}", file=file,
                          field=f"{field}.{key}" if field else key) from None
    if not np.isfinite(v) or v < 0:
        raise ConfigError(f"expected a number >= 0, got {v}", file=file,
                          field=f"{field}.{key}" if field else key)
    return v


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
    """

    views: list
    images: list
    sigma_extrinsic_m: float
    sigma_extrinsic_rad: float
    sigma_theta_rad: float
    mode: str


def load_session(folder, layout: MarkerLayout, *, n_joints: int = 2, camera_matrix=None,
                 dist=None, image_size=None) -> Session:
    """Read ``views.yaml`` and every image in ``folder``, and detect the markers.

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

    Returns
    -------
    Session

    Raises
    ------
    sewtwin.errors.ConfigError
        Missing or malformed views.yaml.
    sewtwin.errors.CalibrationError
        Unreadable or missing images, images of different sizes or not matching the
        intrinsics, or no markers found in any image.
    """
    folder = Path(folder)
    vf = folder / "views.yaml"
    if not folder.is_dir():
        raise CalibrationError("image folder not found", file=folder)
    try:
        doc = yaml.safe_load(vf.read_text())
    except OSError:
        raise ConfigError("missing views.yaml: it lists each image with its positioner angles "
                          "theta_rad and the camera pose (see docs/calibration.md)",
                          file=vf) from None
    except yaml.YAMLError as e:
        raise ConfigError(f"not valid YAML: {e}", file=vf) from None
    if not isinstance(doc, dict) or not isinstance(doc.get("views"), list) or not doc["views"]:
        raise ConfigError("expected a mapping with a non-empty list 'views'", file=vf,
                          field="views")
    cam = doc.get("camera") or {}
    arm = doc.get("arm") or {}
    if not isinstance(cam, dict) or not isinstance(arm, dict):
        raise ConfigError("expected mappings", file=vf, field="camera")
    T_cam_default = _pose(cam["T_world_cam"], vf, "camera.T_world_cam") \
        if "T_world_cam" in cam else None
    sig_src = cam if T_cam_default is not None or "T_world_cam" in cam else arm
    detector = Detector(layout, camera_matrix, dist)
    views, images, size = [], [], None
    modes = set()
    for i, node in enumerate(doc["views"]):
        where = f"views[{i}]"
        if not isinstance(node, dict) or not isinstance(node.get("file"), str):
            raise ConfigError("expected {file: NAME, theta_rad: [...]}", file=vf, field=where)
        th = node.get("theta_rad")
        if not isinstance(th, list) or len(th) != n_joints:
            raise ConfigError(f"expected theta_rad: a list of {n_joints} angles", file=vf,
                              field=f"{where}.theta_rad")
        theta = np.array([_angle(v, vf, f"{where}.theta_rad[{j}]") for j, v in enumerate(th)])
        T_wc = _pose(node["T_world_cam"], vf, f"{where}.T_world_cam") \
            if "T_world_cam" in node else T_cam_default
        T_wf = _pose(node["T_world_flange"], vf, f"{where}.T_world_flange") \
            if "T_world_flange" in node else None
        if T_wf is not None:
            T_wc = None
            modes.add("eye_in_hand")
        elif T_wc is not None:
            modes.add("fixed")
        else:
            raise ConfigError("expected a camera pose: camera.T_world_cam for the folder, or "
                              "T_world_cam / T_world_flange for this view", file=vf, field=where)
        path = folder / node["file"]
        img = read_image(path)
        sz = (int(img.shape[1]), int(img.shape[0]))
        if size is None:
            size = sz
        elif sz != size:
            raise CalibrationError(f"images of different sizes: {sz[0]}x{sz[1]} px here, "
                                   f"{size[0]}x{size[1]} px in {images[0].name}", file=path)
        if image_size is not None and sz != tuple(image_size):
            raise CalibrationError(f"image is {sz[0]}x{sz[1]} px but the intrinsics are for "
                                   f"{image_size[0]}x{image_size[1]} px", file=path)
        views.append(View(node["file"], detector(img), theta, T_world_cam=T_wc,
                          T_world_flange=T_wf))
        images.append(path)
    if len(modes) > 1:
        raise ConfigError("mixes fixed-camera views (T_world_cam) with eye-in-hand views "
                          "(T_world_flange)", file=vf, field="views")
    if all(len(v.detection) == 0 for v in views):
        raise CalibrationError(f"no markers of the layout '{layout.name}' found in any of the "
                               f"{len(views)} images (wrong layout file, dictionary, or "
                               f"images?)", file=folder)
    mode = modes.pop()
    src = cam if mode == "fixed" else arm
    field = "camera" if mode == "fixed" else "arm"
    return Session(views=views, images=images,
                   sigma_extrinsic_m=_num(src, "sigma_position_mm", 0.0, vf, field) / 1000.0,
                   sigma_extrinsic_rad=math.radians(_num(src, "sigma_rotation_deg", 0.0, vf,
                                                         field)),
                   sigma_theta_rad=_num(doc, "theta_sigma_rad", 0.0, vf, ""), mode=mode)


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
