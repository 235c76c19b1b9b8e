"""URDF and mesh generators for the twin: the shipped arm, the sewing head, the positioner.

The shipped files in the ``urdf`` package (``sewtwin_arm.urdf``, ``sewing_head.urdf``,
``positioner.urdf`` and the template meshes) are written by :func:`write_shipped`
(``python -m sewtwin.sim.urdfgen``); a test regenerates them and compares, so the files and the
numbers here cannot drift apart. At simulation time the scene writes a positioner URDF for
the cell's own DH table and template (:func:`positioner_urdf`) and merges the sewing head
onto the flange of whichever arm URDF the cell names (:func:`merge_head`).

Frames: every URDF link frame is the frame the rest of sewtwin talks about. The positioner's
link frames are exactly the standard DH frames (``Rz(theta+offset) Tz(d) Tx(a) Rx(alpha)``),
its last link is ``pbase``. The head's ``needle`` link is the needle frame of
docs/orientation.md (Z = -fabric normal, into the template; X opposite to the motion;
Y = Z x X): the housing stands out along -Z, the needle pin crosses the standing seam
allowance along Y. Units: m, kg, kg m^2, rad, rad/s, N m.
"""

from __future__ import annotations

import math
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "ARM_JOINTS", "HEAD_TOOL", "arm_urdf", "head_urdf", "positioner_urdf",
    "template_meshes", "template_parts_xml", "merge_head", "write_shipped", "origin_xyz_rpy",
]

# --------------------------------------------------------------------------- numbers
# The shipped arm: a 6 kg class industrial arm with a spherical wrist (the sizes of the
# common 0.9 m reach class). Joint limits in rad and rad/s, efforts in N m.
#            name      lower     upper   velocity effort
ARM_JOINTS = (
    ("joint_1", -2.967, 2.967, 6.28, 220.0),   # +-170 deg, 360 deg/s
    ("joint_2", -2.000, 2.300, 5.24, 260.0),   # 300 deg/s
    ("joint_3", -2.094, 2.720, 6.28, 130.0),   # -120..156 deg, 360 deg/s
    ("joint_4", -4.712, 4.712, 6.65, 40.0),    # +-270 deg (hollow wrist), 381 deg/s
    ("joint_5", -2.094, 2.094, 6.77, 40.0),    # +-120 deg, 388 deg/s
    ("joint_6", -6.109, 6.109, 10.7, 25.0),    # +-350 deg, 615 deg/s
)
BASE_HEIGHT = 0.20      # floor to joint 1 housing top
SHOULDER = (0.025, 0.20)  # joint 2 axis in link_1 (x offset, height above joint 1 origin)
UPPER_ARM = 0.455       # joint 2 -> joint 3
ELBOW_OFFSET = 0.035    # forearm axis above joint 3
FOREARM = 0.42          # joint 3 -> wrist centre along the forearm
WRIST_TO_FLANGE = 0.08  # wrist centre -> flange face

# The sewing head on the flange: the needle 0.2 m out along the flange axis, needle frame
# axes equal to the flange axes (the paper: the end joint's axis is the tool Z axis).
HEAD_TOOL = np.eye(4)
HEAD_TOOL[2, 3] = 0.20


@dataclass(frozen=True)
class _Box:
    size: tuple[float, float, float]
    xyz: tuple[float, float, float]


@dataclass(frozen=True)
class _Cyl:
    radius: float
    length: float
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)


# Head body in the needle frame (convex boxes): a housing behind the flap's free edge and two
# prongs reaching to 6 mm behind the needle on both sides of the flap (needle side -Y, hook
# side +Y); the flap stands along -Z from the seam, so the prongs straddle it.
_HEAD_PARTS = (
    _Box((0.060, 0.095, 0.160), (0.0, -0.0025, -0.120)),   # housing, Z -0.20..-0.04
    _Box((0.050, 0.042, 0.034), (0.0, -0.029, -0.023)),    # needle-side prong, Z -0.04..-0.006
    _Box((0.050, 0.037, 0.034), (0.0, 0.0265, -0.023)),    # hook-side prong
)
_HEAD_MASS = 3.5
_NEEDLE = _Cyl(0.0008, 0.016, (0.0, -0.004, 0.0), (math.pi / 2, 0.0, 0.0))  # along Y


# --------------------------------------------------------------------------- helpers
def _f(x: float) -> str:
    # repr keeps every bit of a double, so pybullet reads back exactly what we computed
    return repr(float(x))


def _v(v) -> str:
    return " ".join(_f(x) for x in v)


def origin_xyz_rpy(T) -> tuple[np.ndarray, np.ndarray]:
    """URDF ``<origin xyz rpy>`` of a transform.

    Parameters
    ----------
    T : (4, 4) array_like
        ``T_parent_child``.

    Returns
    -------
    xyz : (3,) ndarray, m
    rpy : (3,) ndarray, rad
        URDF roll-pitch-yaw: ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (fixed axes x, y, z).
    """
    T = np.asarray(T, dtype=float)
    rpy = Rotation.from_matrix(T[:3, :3]).as_euler("xyz")
    return T[:3, 3].copy(), rpy


def _origin(xyz=(0, 0, 0), rpy=(0, 0, 0)) -> str:
    return f'<origin xyz="{_v(xyz)}" rpy="{_v(rpy)}"/>'


def _box_inertia(m, size):
    x, y, z = size
    return (m * (y * y + z * z) / 12, m * (x * x + z * z) / 12, m * (x * x + y * y) / 12)


def _cyl_inertia(m, r, h):
    # about the cylinder's own axes, its axis along local z
    t = m * (3 * r * r + h * h) / 12
    return (t, t, m * r * r / 2)


def _inertial(mass, com, diag, rpy=(0.0, 0.0, 0.0)) -> str:
    ixx, iyy, izz = diag
    return (f'<inertial>{_origin(com, rpy)}<mass value="{_f(mass)}"/>'
            f'<inertia ixx="{_f(ixx)}" ixy="0" ixz="0" iyy="{_f(iyy)}" iyz="0" '
            f'izz="{_f(izz)}"/></inertial>')


def _geom(part) -> tuple[str, str]:
    if isinstance(part, _Box):
        return _origin(part.xyz), f'<box size="{_v(part.size)}"/>'
    return _origin(part.xyz, part.rpy), (f'<cylinder radius="{_f(part.radius)}" '
                                         f'length="{_f(part.length)}"/>')


def _shapes(parts, material: str, collide: bool = True) -> str:
    out = []
    for p in parts:
        o, g = _geom(p)
        out.append(f'<visual>{o}<geometry>{g}</geometry><material name="{material}"/></visual>')
        if collide:
            out.append(f"<collision>{o}<geometry>{g}</geometry></collision>")
    return "".join(out)


def _materials() -> str:
    colors = {"orange": "1.0 0.45 0.05 1", "grey": "0.35 0.35 0.38 1",
              "steel": "0.75 0.75 0.78 1", "blue": "0.15 0.3 0.7 1",
              "fabric": "0.85 0.8 0.65 1", "wood": "0.55 0.4 0.25 1", "dark": "0.1 0.1 0.1 1"}
    return "".join(f'<material name="{k}"><color rgba="{v}"/></material>'
                   for k, v in colors.items())


def _pretty(xml: str) -> str:
    root = ET.fromstring(xml)
    ET.indent(root, space="  ")
    return '<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


# --------------------------------------------------------------------------- arm
def _head_links_xml(parent: str | None, T_parent_needle) -> str:
    """The head as links ``head_mount`` (bolted on ``parent``), ``needle``, ``head``.

    ``parent=None`` leaves out the mount joint (the head as its own URDF, root head_mount).
    """
    xyz, rpy = origin_xyz_rpy(T_parent_needle)
    hx = _HEAD_PARTS[0]
    mount = ("" if parent is None else
             f'<joint name="head_mount_joint" type="fixed"><parent link="{parent}"/>'
             f'<child link="head_mount"/>{_origin()}</joint>')
    return (
        f'{mount}<link name="head_mount">{_inertial(0.01, (0, 0, 0), (1e-6, 1e-6, 1e-6))}</link>'
        f'<joint name="needle_joint" type="fixed"><parent link="head_mount"/>'
        f'<child link="needle"/>{_origin(xyz, rpy)}</joint>'
        f'<link name="needle">{_inertial(0.01, (0, 0, 0), (1e-6, 1e-6, 1e-6))}'
        f'{_shapes([_NEEDLE], "steel")}</link>'
        # the head body hangs on the needle frame, so it sits right for any tool transform
        f'<joint name="head_joint" type="fixed"><parent link="needle"/>'
        f'<child link="head"/>{_origin()}</joint>'
        f'<link name="head">{_inertial(_HEAD_MASS, hx.xyz, _box_inertia(_HEAD_MASS, hx.size))}'
        f'{_shapes(_HEAD_PARTS, "blue")}</link>'
    )


def head_urdf(T_mount_needle=None) -> str:
    """The sewing head alone: root link ``head_mount`` (bolted to a flange), ``needle``, ``head``.

    Parameters
    ----------
    T_mount_needle : (4, 4) array_like, optional
        Needle frame in the mount (= flange) frame; :data:`HEAD_TOOL` by default (m).

    Returns
    -------
    str
        URDF text.
    """
    T = HEAD_TOOL if T_mount_needle is None else np.asarray(T_mount_needle, dtype=float)
    return _pretty(f'<robot name="sewtwin_head">{_materials()}{_head_links_xml(None, T)}</robot>')


def arm_urdf() -> str:
    """The shipped six-axis arm ``sewtwin_arm`` with the sewing head after its ``flange``.

    Zero configuration: upper arm vertical, forearm horizontal along base +x, flange z along
    base +x. Reach from the joint 2 axis to the flange face about 0.96 m.

    Returns
    -------
    str
        URDF text.
    """
    J = {name: (lo, hi, v, e) for name, lo, hi, v, e in ARM_JOINTS}

    def joint(name, parent, child, xyz, axis):
        lo, hi, v, e = J[name]
        return (f'<joint name="{name}" type="revolute"><parent link="{parent}"/>'
                f'<child link="{child}"/>{_origin(xyz)}<axis xyz="{_v(axis)}"/>'
                f'<limit lower="{_f(lo)}" upper="{_f(hi)}" velocity="{_f(v)}" '
                f'effort="{_f(e)}"/><dynamics damping="0.5" friction="0.0"/></joint>')

    def link(name, mass, com, inertia, parts, mat):
        return f'<link name="{name}">{_inertial(mass, com, inertia)}{_shapes(parts, mat)}</link>'

    base = _Cyl(0.11, BASE_HEIGHT, (0, 0, BASE_HEIGHT / 2))
    l1 = [_Cyl(0.095, SHOULDER[1], (0, 0, SHOULDER[1] / 2)),
          _Cyl(0.085, 0.20, (SHOULDER[0], 0, SHOULDER[1]), (math.pi / 2, 0, 0))]
    l2 = [_Box((0.09, 0.08, UPPER_ARM), (0, 0.0, UPPER_ARM / 2))]
    l3 = [_Cyl(0.07, 0.14, (0, 0, 0), (math.pi / 2, 0, 0)),
          _Box((0.18, 0.11, 0.10), (0.03, 0, ELBOW_OFFSET))]
    fore = FOREARM - 0.12
    l4 = [_Cyl(0.045, fore - 0.05, ((fore - 0.05) / 2, 0, 0), (0, math.pi / 2, 0))]
    l5 = [_Cyl(0.04, 0.085, (0, 0, 0), (math.pi / 2, 0, 0))]
    l6 = [_Cyl(0.032, 0.015, (0.0075, 0, 0), (0, math.pi / 2, 0))]
    parts = [
        f'<link name="base_link">{_inertial(25.0, (0, 0, 0), _cyl_inertia(25.0, 0.11, 0.2))}'
        f'{_shapes([base], "grey")}</link>',
        joint("joint_1", "base_link", "link_1", (0, 0, BASE_HEIGHT), (0, 0, 1)),
        link("link_1", 12.0, (0, 0, 0.12), _cyl_inertia(12.0, 0.095, 0.25), l1, "orange"),
        joint("joint_2", "link_1", "link_2", (SHOULDER[0], 0, SHOULDER[1]), (0, 1, 0)),
        link("link_2", 8.0, (0, 0, UPPER_ARM / 2), _box_inertia(8.0, l2[0].size), l2, "orange"),
        joint("joint_3", "link_2", "link_3", (0, 0, UPPER_ARM), (0, 1, 0)),
        link("link_3", 5.0, (0.03, 0, ELBOW_OFFSET), _box_inertia(5.0, (0.18, 0.11, 0.1)), l3,
             "orange"),
        joint("joint_4", "link_3", "link_4", (0.12, 0, ELBOW_OFFSET), (1, 0, 0)),
        link("link_4", 3.0, (fore / 2, 0, 0),
             (_cyl_inertia(3.0, 0.045, fore)[2],) + _cyl_inertia(3.0, 0.045, fore)[:2],
             l4, "orange"),
        joint("joint_5", "link_4", "link_5", (fore, 0, 0), (0, 1, 0)),
        link("link_5", 1.5, (0, 0, 0), _cyl_inertia(1.5, 0.04, 0.085), l5, "orange"),
        joint("joint_6", "link_5", "link_6", (WRIST_TO_FLANGE - 0.015, 0, 0), (1, 0, 0)),
        link("link_6", 0.3, (0.0075, 0, 0), (1e-4, 8e-5, 8e-5), l6, "dark"),
        # flange z along link_6 x (the axis of joint 6), flange x pointing down at zero
        f'<joint name="flange_joint" type="fixed"><parent link="link_6"/><child link="flange"/>'
        f'{_origin((0.015, 0, 0), (0, math.pi / 2, 0))}</joint>',
        f'<link name="flange">{_inertial(0.05, (0, 0, 0), (1e-5, 1e-5, 1e-5))}</link>',
        _head_links_xml("flange", HEAD_TOOL),
    ]
    return _pretty(f'<robot name="sewtwin_arm">{_materials()}{"".join(parts)}</robot>')


# --------------------------------------------------------------------------- template
def template_meshes(semi_axes, height: float, brim_z: float, band_height: float,
                    n_around: int = 64, n_up: int = 16) -> dict[str, str]:
    """OBJ meshes of the hat template in pbase: crown + band, and the mounting plate.

    The crown is ``(x/a)^2 + (y/b)^2 + ((z-brim_z)/h)^2 = 1, z >= brim_z``; the band an
    elliptic cylinder from ``brim_z - band_height`` up to the brim seam; the plate the same
    oval from z = 0 to the band's foot. Each mesh is convex, so pybullet's convex-hull
    collision shape is the exact (faceted) solid.

    Parameters
    ----------
    semi_axes : (2,) array_like, m
    height, brim_z, band_height : float, m
    n_around, n_up : int
        Facets around the oval and rings up the crown.

    Returns
    -------
    dict
        ``{"template_shell.obj": text, "template_plate.obj": text}``.
    """
    a, b = (float(x) for x in semi_axes)
    if not (a > 0 and b > 0 and height > 0 and band_height >= 0 and brim_z >= band_height):
        raise ValueError("Expected positive semi_axes and height, 0 <= band_height <= brim_z")
    phi = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    z_foot = brim_z - band_height

    def solid(rings, top):
        # rings: list of (scale, z) from bottom to top; top: apex z or None (flat lid)
        v = [(0.0, 0.0, rings[0][1])]
        for s, z in rings:
            v += [(s * a * math.cos(p), s * b * math.sin(p), z) for p in phi]
        v.append((0.0, 0.0, top if top is not None else rings[-1][1]))
        f = []
        n = n_around
        for k in range(n):                      # bottom cap, facing -z
            f.append((1, 2 + (k + 1) % n, 2 + k))
        for r in range(len(rings) - 1):
            o0, o1 = 2 + r * n, 2 + (r + 1) * n
            for k in range(n):
                k1 = (k + 1) % n
                f += [(o0 + k, o0 + k1, o1 + k1), (o0 + k, o1 + k1, o1 + k)]
        apex, o = len(v), 2 + (len(rings) - 1) * n
        for k in range(n):
            f.append((o + k, o + (k + 1) % n, apex))
        lines = ["# generated by sewtwin.sim.urdfgen.template_meshes (m, pbase frame)"]
        lines += [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in v]
        lines += [f"f {i} {j} {k}" for i, j, k in f]
        return "\n".join(lines) + "\n"

    lat = np.linspace(0, np.pi / 2, n_up + 1)[:-1]
    shell = [(1.0, z_foot)] + [(math.cos(t), brim_z + height * math.sin(t)) for t in lat]
    plate = [(1.0, 0.0), (1.0, z_foot)]
    return {"template_shell.obj": solid(shell, brim_z + height),
            "template_plate.obj": solid(plate, None)}


# --------------------------------------------------------------------------- positioner
_LINK_RADIUS = 0.015     # m: the drawn DH link bodies (d along z, a along x)
_MOUNT_RADIUS = 0.02     # m: the post from the last link to the template
_MOUNT_FLANGE = (0.045, 0.006)  # m: radius and thickness of the plate under the template


def _segment_cylinder(p0, p1, radius: float):
    """A cylinder from point p0 to p1 (3,), m, in the link frame; None when shorter than 1 mm."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    d = p1 - p0
    length = float(np.linalg.norm(d))
    if length < 1e-3:
        return None
    z = d / length
    # rotation taking the cylinder's local z onto d (smallest one)
    axis = np.cross([0.0, 0.0, 1.0], z)
    ang = math.atan2(float(np.linalg.norm(axis)), float(z[2]))
    rv = axis / np.linalg.norm(axis) * ang if np.linalg.norm(axis) > 1e-12 else \
        np.array([math.pi, 0.0, 0.0]) * (z[2] < 0)
    with warnings.catch_warnings():
        # a cylinder along x is pitch pi/2: a gimbal-locked but exact roll-pitch-yaw
        warnings.simplefilter("ignore", UserWarning)
        rpy = Rotation.from_rotvec(rv).as_euler("xyz")
    return _Cyl(radius, length, tuple((p0 + p1) / 2), tuple(rpy))


def template_parts_xml(parts) -> str:
    """Visual and collision elements of the template on the pbase link.

    Parameters
    ----------
    parts : sequence of (visual_file, collision_file or None, material)
        Mesh files (absolute, or relative to the URDF) in pbase coordinates, metres.
    """
    out = ""
    for visual, collision, mat in parts:
        out += (f'<visual>{_origin()}<geometry><mesh filename="{visual}" scale="1 1 1"/>'
                f'</geometry><material name="{mat}"/></visual>')
        if collision is not None:
            out += (f'<collision>{_origin()}<geometry><mesh filename="{collision}" '
                    f'scale="1 1 1"/></geometry></collision>')
    return out


def positioner_urdf(dh_rows, T_last_pbase=None, *, pedestal_height: float = 0.25,
                    mesh_dir: str | None = None, name: str = "sewtwin_positioner",
                    template_parts=None, mount=None) -> str:
    """A URDF for a revolute positioner given by a standard DH table, carrying the template.

    Link ``link_0`` is the positioner base (frame temp), link ``link_i`` is DH frame i, and the
    last link ``pbase`` is ``T_last_pbase`` on the last DH frame; joint ``joint_i`` turns
    about the z axis of DH frame i-1, so pybullet's forward kinematics of ``pbase`` equals
    ``sewtwin.positioner.forward_kinematics``. Every DH row's offsets are drawn as bodies
    (``d`` along z_{i-1} on the turning link, ``a`` along x_i), so the mechanism is one piece
    from the turntable to the last frame; the ``mount`` post joins the last frame to the
    template. All of them are collision shapes too.

    Parameters
    ----------
    dh_rows : (m, 4) array_like or sequence of DHRow
        ``[alpha (rad), a (m), d (m), theta_offset (rad)]``.
    T_last_pbase : (4, 4) array_like, optional
    pedestal_height : float, m
        Height of the temp origin above the floor (the pedestal drawn under link_0).
    mesh_dir : str, optional
        Directory holding the hat template's ``template_shell.obj`` and
        ``template_plate.obj`` (absolute or relative to the URDF).
    name : str
    template_parts : sequence of (visual_file, collision_file, material), optional
        Any other template (see :func:`template_parts_xml`); overrides ``mesh_dir``.
    mount : ((3,), (3,)) array_like, optional
        End points of the mount post in pbase coordinates (m): the last DH frame's origin and
        the template point it holds; a flange plate sits at the template end.

    Returns
    -------
    str
        URDF text.
    """
    if hasattr(dh_rows, "__len__") and len(dh_rows) and hasattr(dh_rows[0], "alpha"):
        table = np.array([[r.alpha, r.a, r.d, r.theta_offset] for r in dh_rows], dtype=float)
    else:
        table = np.asarray(dh_rows, dtype=float)
    if table.ndim != 2 or table.shape[1] != 4 or len(table) < 1:
        raise ValueError(f"Expected a DH table with shape (m, 4), got {table.shape}")
    T_last = np.eye(4) if T_last_pbase is None else np.asarray(T_last_pbase, dtype=float)

    def rz(t):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("z", t).as_matrix()
        return T

    def fixed_part(alpha, a, d):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("x", alpha).as_matrix()
        T[:3, 3] = (a, 0.0, d)   # Tz(d) Tx(a) Rx(alpha): translation (a, 0, d), then Rx
        return T

    m = len(table)
    ped = _Cyl(0.08, pedestal_height, (0, 0, -pedestal_height / 2))
    parts = [f'<link name="link_0">{_inertial(40.0, (0, 0, 0), (1, 1, 1))}'
             f'{_shapes([ped], "grey")}</link>']
    for i, (alpha, a, d, off) in enumerate(table, start=1):
        # Rz(theta + offset) = Rz(offset) Rz(theta): the offset goes into the joint origin
        xyz, rpy = origin_xyz_rpy(rz(off))
        # Generic link bodies: a turntable on the first joint, a small hub on the others,
        # and the row's offset d along the joint axis.
        if i == 1:
            body = [_Cyl(0.09, 0.02, (0, 0, 0.01))]
        else:
            body = [_Cyl(0.012, 0.06, (0, 0, 0))]
        post = _segment_cylinder((0, 0, 0), (0, 0, d), _LINK_RADIUS)
        body += [post] if post is not None else []
        parts.append(
            f'<joint name="joint_{i}" type="revolute"><parent link="link_{i - 1}"/>'
            f'<child link="link_{i}_rot"/>{_origin(xyz, rpy)}<axis xyz="0 0 1"/>'
            f'<limit lower="-1e3" upper="1e3" velocity="5" effort="500"/></joint>'
            f'<link name="link_{i}_rot">{_inertial(2.0, (0, 0, 0), (0.01, 0.01, 0.01))}'
            f'{_shapes(body, "steel")}</link>')
        # DH frame i itself, a fixed child of the turning link, so that every DH frame is a
        # link pybullet reports (the next joint hangs on it with an identity origin)
        fx, fr = origin_xyz_rpy(fixed_part(alpha, a, d))
        arm = _segment_cylinder((-a, 0, 0), (0, 0, 0), _LINK_RADIUS)
        parts.append(
            f'<joint name="frame_{i}" type="fixed"><parent link="link_{i}_rot"/>'
            f'<child link="link_{i}"/>{_origin(fx, fr)}</joint>'
            f'<link name="link_{i}">{_inertial(0.01, (0, 0, 0), (1e-5, 1e-5, 1e-5))}'
            f'{_shapes([arm], "steel") if arm is not None else ""}</link>')
    xyz, rpy = origin_xyz_rpy(T_last)
    if template_parts is None and mesh_dir is not None:
        template_parts = [(f"{mesh_dir}/template_shell.obj", f"{mesh_dir}/template_shell.obj",
                           "fabric"),
                          (f"{mesh_dir}/template_plate.obj", f"{mesh_dir}/template_plate.obj",
                           "wood")]
    tpl = template_parts_xml(template_parts or [])
    if mount is not None:
        p0, p1 = (np.asarray(x, float) for x in mount)
        post = _segment_cylinder(p0, p1, _MOUNT_RADIUS)
        if post is not None:
            u = (p1 - p0) / np.linalg.norm(p1 - p0)
            fl = _segment_cylinder(p1 - u * _MOUNT_FLANGE[1], p1, _MOUNT_FLANGE[0])
            tpl += _shapes([post, fl], "steel")
    parts.append(
        f'<joint name="pbase_joint" type="fixed"><parent link="link_{m}"/>'
        f'<child link="pbase"/>{_origin(xyz, rpy)}</joint>'
        f'<link name="pbase">{_inertial(1.5, (0, 0, 0.06), (0.01, 0.01, 0.01))}{tpl}</link>')
    return _pretty(f'<robot name="{name}">{_materials()}{"".join(parts)}</robot>')


# --------------------------------------------------------------------------- merging
def merge_head(arm_path, flange_link: str, T_flange_needle, out_path) -> Path:
    """Write a copy of an arm URDF with the sewing head fixed on ``flange_link``.

    Relative and ``package://`` mesh file names are made absolute (the copy lives elsewhere).

    Parameters
    ----------
    arm_path : path-like
        The arm URDF.
    flange_link : str
        Link to mount the head on.
    T_flange_needle : (4, 4) array_like, m
        Needle frame in the flange frame.
    out_path : path-like
        Where to write the merged URDF.

    Returns
    -------
    Path
        ``out_path``.

    Raises
    ------
    ValueError
        ``flange_link`` is not a link of the URDF, or the URDF already has a ``needle`` link.
    xml.etree.ElementTree.ParseError
        The file is not XML.
    """
    arm_path = Path(arm_path)
    tree = ET.parse(arm_path)
    root = tree.getroot()
    names = {ln.get("name") for ln in root.iter("link")}
    if flange_link not in names:
        raise ValueError(f"no link named {flange_link!r}")
    if {"needle", "head", "head_mount"} & names:
        raise ValueError("the URDF already has a sewing head (needle/head/head_mount link)")
    for mesh in root.iter("mesh"):
        fn = mesh.get("filename", "")
        if fn.startswith("package://"):
            # pybullet looks for package:// files next to the URDF; the copy lives elsewhere
            cand = arm_path.parent / fn[len("package://"):]
            if cand.exists():
                mesh.set("filename", str(cand.resolve()))
        elif fn and "://" not in fn and not Path(fn).is_absolute():
            mesh.set("filename", str((arm_path.parent / fn).resolve()))
    head = ET.fromstring(f"<r>{_materials()}{_head_links_xml(flange_link, T_flange_needle)}</r>")
    existing = {mat.get("name") for mat in root.findall("material")}
    for el in head:
        if el.tag == "material" and el.get("name") in existing:
            continue
        root.append(el)
    out_path = Path(out_path)
    tree.write(out_path, encoding="unicode", xml_declaration=True)
    return out_path


# --------------------------------------------------------------------------- shipped files
def _hat_table():
    return np.array([[-np.pi / 2, 0.0, 0.1, 0.0], [np.pi / 2, 0.0, 0.0, 0.0]])


def shipped_files() -> dict[str, str]:
    """Text of every generated file shipped in the ``urdf`` package, by relative path."""
    files = {"sewtwin_arm.urdf": arm_urdf(), "sewing_head.urdf": head_urdf()}
    for k, v in template_meshes((0.100, 0.084), 0.12, 0.03, 0.025).items():
        files[k] = v
    files["positioner.urdf"] = positioner_urdf(_hat_table(), pedestal_height=0.25,
                                               mesh_dir=".")
    return files


def write_shipped(directory=None) -> list[Path]:
    """Write :func:`shipped_files` into ``directory`` (default: the ``urdf`` package)."""
    if directory is None:
        import importlib.resources

        directory = Path(str(importlib.resources.files("sewtwin.urdf")))
    directory = Path(directory)
    out = []
    for rel, text in shipped_files().items():
        p = directory / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
        out.append(p)
    return out


if __name__ == "__main__":  # pragma: no cover
    for p in write_shipped():
        print(f"wrote {p}")
