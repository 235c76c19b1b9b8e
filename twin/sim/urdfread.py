"""Read and validate a URDF file before pybullet or the kinematics see it.

:func:`read_urdf` parses the XML with expat (no DTD, no entities: a URDF needs neither, and
refusing them keeps entity expansion and external entities out) into an ElementTree with the
line of every element, then checks what pybullet and the twin rely on, each problem as one
:class:`sewtwin.errors.ConfigError` naming the URDF file, the element's line and the field::

    arm.urdf:47: joint 'joint_2' limit.velocity: expected a number > 0 (rad/s or m/s), got 0

Checked: a regular file of at most :data:`MAX_URDF_BYTES`; well-formed XML with a
``<robot>`` root; link and joint names present and unique; every joint's parent and child
links exist; every ``<origin>`` has three finite ``xyz`` and ``rpy`` numbers; axes are
finite and non-zero; limits are finite numbers with ``lower < upper`` (``lower == upper``
is refused: a joint that cannot move is a ``fixed`` joint), ``velocity > 0`` and
``effort > 0`` where given, and a revolute or prismatic joint has a ``<limit>``; an
``<inertial>`` has a finite mass >= 0 and all six inertia entries, finite, with a
non-negative diagonal; a ``<geometry>`` holds one shape with its sizes (finite, >= 0) and a
mesh file that exists beside the URDF (``package://`` names are left to pybullet); dynamics
damping and friction are finite and >= 0. What pybullet still refuses is reported with
what pybullet printed.
"""

from __future__ import annotations

import math
import os
import stat
import xml.etree.ElementTree as ET
from pathlib import Path
from xml.parsers import expat

from sewtwin.errors import ConfigError

__all__ = ["UrdfDoc", "read_urdf", "MAX_URDF_BYTES"]

MAX_URDF_BYTES = 16 * 1024 * 1024


class UrdfDoc:
    """A parsed, validated URDF.

    Attributes
    ----------
    root : xml.etree.ElementTree.Element
        The ``<robot>`` element.
    path : Path
    lines : dict
        Element -> 1-based line of its start tag.
    """

    def __init__(self, root: ET.Element, path: Path, lines: dict) -> None:
        self.root, self.path, self.lines = root, path, lines
        self.link_names: set[str] = set()

    def error(self, el, field: str, message: str) -> ConfigError:
        """A ConfigError at element ``el`` (its line) and ``field``."""
        return ConfigError(message, file=self.path, line=self.lines.get(el), field=field)


def _read_bytes(path: Path) -> bytes:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise ConfigError("URDF file not found", file=path) from None
    except OSError as e:
        raise ConfigError(f"cannot read the URDF: {e.strerror or e}", file=path) from None
    if stat.S_ISDIR(st.st_mode):
        raise ConfigError("is a folder; expected a URDF file", file=path)
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError("is not a regular file (a device or a pipe); expected a URDF file",
                          file=path)
    if st.st_size > MAX_URDF_BYTES:
        raise ConfigError(f"URDF file too large: {st.st_size} bytes (at most "
                          f"{MAX_URDF_BYTES} bytes)", file=path)
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_URDF_BYTES + 1)
    except OSError as e:
        raise ConfigError(f"cannot read the URDF: {e.strerror or e}", file=path) from None
    if not data.strip():
        raise ConfigError("empty file; expected a URDF (<robot> ...)", file=path)
    return data


def _parse(path: Path, data: bytes) -> tuple[ET.Element, dict]:
    builder = ET.TreeBuilder()
    lines: dict = {}
    p = expat.ParserCreate()

    def refuse_dtd(*_):
        raise ConfigError("a DOCTYPE (and with it entities) is not allowed in a URDF",
                          file=path, line=p.CurrentLineNumber)

    def start(tag, attrs):
        lines[builder.start(tag, attrs)] = p.CurrentLineNumber

    p.StartDoctypeDeclHandler = refuse_dtd
    p.EntityDeclHandler = refuse_dtd
    p.StartElementHandler = start
    p.EndElementHandler = builder.end
    try:
        p.Parse(data, True)
    except expat.ExpatError as e:
        raise ConfigError(f"cannot read the URDF: XML syntax error: {expat.ErrorString(e.code)}",
                          file=path,
                          line=e.lineno) from None
    return builder.close(), lines


def read_urdf(path) -> UrdfDoc:
    """Read, parse and validate a URDF file.

    Parameters
    ----------
    path : path-like

    Returns
    -------
    UrdfDoc

    Raises
    ------
    ConfigError
        The first problem found, as one line ``urdf:line: element field: what was expected``.
    """
    path = Path(path)
    root, lines = _parse(path, _read_bytes(path))
    doc = UrdfDoc(root, path, lines)
    if root.tag != "robot":
        raise doc.error(root, "", f"expected a <robot> root element, got <{root.tag}>")
    _check_links(doc)
    _check_joints(doc)
    for el in root:  # every <origin>, named by the link or joint that holds it
        owner = f"{el.tag} '{el.get('name')}' " if el.get("name") else f"{el.tag} "
        for o in el.iter("origin"):
            for attr in ("xyz", "rpy"):
                _vector(doc, o, attr, 3, f"{owner}origin.{attr}")
    return doc


def _number(doc: UrdfDoc, el, attr: str, field: str, *, lo: float | None = None,
            strict: bool = False, unit: str = "") -> float | None:
    """The attribute as a finite float (None when absent); >= lo (> lo when strict)."""
    text = el.get(attr)
    if text is None:
        return None
    try:
        x = float(text)
    except ValueError:
        raise doc.error(el, field, f"expected a number, got {text[:40]!r}") from None
    if not math.isfinite(x):
        raise doc.error(el, field, f"expected a finite number, got {text[:40]!r}")
    if lo is not None and (x <= lo if strict else x < lo):
        raise doc.error(el, field, f"expected a number {'>' if strict else '>='} {lo:g}"
                                   f"{' ' + unit if unit else ''}, got {text[:40]}")
    return x


def _vector(doc: UrdfDoc, el, attr: str, n: int, field: str) -> list[float] | None:
    text = el.get(attr)
    if text is None:
        return None
    parts = text.split()
    if len(parts) != n:
        raise doc.error(el, field, f"expected {n} numbers, got {text[:60]!r}")
    try:
        vals = [float(x) for x in parts]
    except ValueError:
        raise doc.error(el, field, f"expected {n} numbers, got {text[:60]!r}") from None
    if not all(math.isfinite(v) for v in vals):
        raise doc.error(el, field, f"expected {n} finite numbers, got {text[:60]!r}")
    return vals


def _check_links(doc: UrdfDoc) -> None:
    seen: dict[str, ET.Element] = {}
    for ln in doc.root.findall("link"):
        name = ln.get("name")
        if not name:
            raise doc.error(ln, "link", "a <link> without a name")
        if name in seen:
            raise doc.error(ln, f"link '{name}'", f"duplicate link name (first at line "
                                                  f"{doc.lines.get(seen[name])})")
        seen[name] = ln
        where = f"link '{name}'"
        for inert in ln.findall("inertial"):
            _check_inertial(doc, inert, where)
        for geo in ln.iter("geometry"):
            _check_geometry(doc, geo, where)
    doc.link_names = set(seen)


def _check_inertial(doc: UrdfDoc, inert, where: str) -> None:
    m = inert.find("mass")
    if m is None or m.get("value") is None:
        raise doc.error(inert if m is None else m, f"{where} inertial.mass",
                        "an <inertial> needs <mass value=...> (kg)")
    _number(doc, m, "value", f"{where} inertial.mass", lo=0.0, unit="kg")
    i = inert.find("inertia")
    entries = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
    if i is None or any(i.get(a) is None for a in entries):
        raise doc.error(inert if i is None else i, f"{where} inertia",
                        "an <inertial> needs <inertia ixx ixy ixz iyy iyz izz> (kg m^2)")
    for a in entries:
        diag = a in ("ixx", "iyy", "izz")
        _number(doc, i, a, f"{where} inertia.{a}", lo=0.0 if diag else None,
                unit="kg m^2" if diag else "")


_SHAPE_ATTRS = {"box": ("size",), "cylinder": ("radius", "length"), "sphere": ("radius",),
                "capsule": ("radius", "length"), "mesh": ("filename",)}


def _check_geometry(doc: UrdfDoc, geo, where: str) -> None:
    shapes = list(geo)
    if len(shapes) != 1:
        raise doc.error(geo, f"{where} geometry", f"expected one shape (box, cylinder, "
                                                  f"sphere or mesh), got {len(shapes)}")
    shape = shapes[0]
    field = f"{where} {shape.tag}"
    if shape.tag not in _SHAPE_ATTRS:
        raise doc.error(shape, field, f"expected box, cylinder, sphere, capsule or mesh, "
                                      f"got <{shape.tag}>")
    for a in _SHAPE_ATTRS[shape.tag]:
        if shape.get(a) is None:
            raise doc.error(shape, f"{field}.{a}", f"a <{shape.tag}> needs {a}=...")
    for a in ("radius", "length"):
        _number(doc, shape, a, f"{field}.{a}", lo=0.0, unit="m")
    for a in ("size", "scale"):
        vals = _vector(doc, shape, a, 3, f"{field}.{a}")
        if a == "size" and vals is not None and min(vals) < 0:
            raise doc.error(shape, f"{field}.size", f"expected sizes >= 0 m, got "
                                                    f"{shape.get(a)!r}")
    if shape.tag == "mesh":
        name = shape.get("filename")
        if "://" not in name:  # package:// and other schemes are pybullet's to find
            mesh = Path(name) if Path(name).is_absolute() else doc.path.parent / name
            if not mesh.is_file():
                raise doc.error(shape, f"{field}.filename", f"mesh file {name[:80]!r} not "
                                                            f"found (beside the URDF)")


_TYPES = ("revolute", "continuous", "prismatic", "fixed", "floating", "planar")


def _check_joints(doc: UrdfDoc) -> None:
    seen: dict[str, ET.Element] = {}
    for j in doc.root.findall("joint"):
        name = j.get("name")
        if not name:
            raise doc.error(j, "joint", "a <joint> without a name")
        where = f"joint '{name}'"
        if name in seen:
            raise doc.error(j, where, f"duplicate joint name (first at line "
                                      f"{doc.lines.get(seen[name])})")
        seen[name] = j
        kind = j.get("type")
        if kind not in _TYPES:
            raise doc.error(j, f"{where} type", f"expected one of {', '.join(_TYPES)}, got "
                                                f"{kind!r}")
        for tag in ("parent", "child"):
            el = j.find(tag)
            link = None if el is None else el.get("link")
            if not link:
                raise doc.error(j, f"{where} {tag}", f"missing <{tag} link=...>")
            if link not in doc.link_names:
                raise doc.error(el, f"{where} {tag}", f"no link named {link[:60]!r}")
        ax = j.find("axis")
        if ax is not None:
            v = _vector(doc, ax, "xyz", 3, f"{where} axis.xyz")
            if v is not None and kind != "fixed" and not any(v):
                raise doc.error(ax, f"{where} axis.xyz", "expected a non-zero axis")
        lim = j.find("limit")
        if lim is None and kind in ("revolute", "prismatic"):
            raise doc.error(j, f"{where} limit", f"a {kind} joint needs <limit lower upper "
                                                 f"effort velocity>")
        if lim is not None:
            _check_limit(doc, lim, where, kind)
        dyn = j.find("dynamics")
        if dyn is not None:
            for a in ("damping", "friction"):
                _number(doc, dyn, a, f"{where} dynamics.{a}", lo=0.0)


def _check_limit(doc: UrdfDoc, lim, where: str, kind: str) -> None:
    unit = "m/s" if kind == "prismatic" else "rad/s"
    lo = _number(doc, lim, "lower", f"{where} limit.lower")
    hi = _number(doc, lim, "upper", f"{where} limit.upper")
    _number(doc, lim, "velocity", f"{where} limit.velocity", lo=0.0, strict=True, unit=unit)
    _number(doc, lim, "effort", f"{where} limit.effort", lo=0.0, strict=True,
            unit="N" if kind == "prismatic" else "N m")
    if kind in ("revolute", "prismatic") and lo is not None and hi is not None:
        if lo > hi:
            raise doc.error(lim, f"{where} limit", f"lower {lo:g} > upper {hi:g}: the limits "
                                                   f"are swapped")
        if lo == hi:
            raise doc.error(lim, f"{where} limit", f"lower == upper ({lo:g}): a joint that "
                                                   f"cannot move; make it type=\"fixed\"")
