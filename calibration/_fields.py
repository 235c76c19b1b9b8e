"""Field validation for the calibration's YAML files (camera, views.yaml, marker layout).

Every reader loads its file with :func:`sewtwin.yamlio.load_yaml` and checks fields through
these helpers, so a bad value is one line ``file:line: field.path: what was expected`` that
names the exact element (``dist_coeffs[2]``, ``views[3].theta_rad[1]``).
"""

from __future__ import annotations

import math

import numpy as np

from sewtwin._numbers import eval_angle
from sewtwin.transforms import transform_from_pose
from sewtwin.yamlio import YamlDoc

__all__ = ["number", "numbers", "pose", "angle", "mapping", "known_keys"]



def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def number(doc: YamlDoc, path: str, v, *, lo: float | None = None, positive: bool = False,
           what: str = "a number") -> float:
    """A finite number at ``path`` (optionally >= ``lo`` or > 0)."""
    if not _is_num(v):
        raise doc.error(path, f"expected {what}, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise doc.error(path, f"expected {what} (finite), got {v}")
    if positive and v <= 0:
        raise doc.error(path, f"expected {what} > 0, got {v}")
    if lo is not None and v < lo:
        raise doc.error(path, f"expected {what} >= {lo:g}, got {v}")
    return v


def numbers(doc: YamlDoc, path: str, v, shape: tuple, what: str = "") -> np.ndarray:
    """A nested list of finite numbers of ``shape`` (``None`` in shape: any length)."""
    desc = what or ("a list of " + " x ".join("n" if s is None else str(s) for s in shape)
                    + " numbers")

    def walk(node, p, dims):
        if not dims:
            return number(doc, p, node)
        n = dims[0]
        if not isinstance(node, list) or (n is not None and len(node) != n):
            got = f"{len(node)} items" if isinstance(node, list) else repr(node)
            raise doc.error(p, f"expected {desc}, got {got}")
        return [walk(c, f"{p}[{i}]", dims[1:]) for i, c in enumerate(node)]

    return np.asarray(walk(v, path, tuple(shape)), float)


def angle(doc: YamlDoc, path: str, v) -> float:
    """An angle in rad: a number or an expression of numbers and ``pi`` (``pi/2``,
    ``50/360*pi``; :func:`sewtwin._numbers.eval_angle`, as in the cell file)."""
    if _is_num(v):
        return number(doc, path, v, what="an angle in rad")
    if isinstance(v, str):
        # The cell file's angle expressions (README: `-pi/2`, `50/360*pi`), one parser for both.
        try:
            value = eval_angle(v)
        except ValueError:
            value = None
        if value is not None and math.isfinite(value):
            return float(value)
    raise doc.error(path, f"expected an angle in rad (a number or an expression of pi like "
                          f"pi/2 or 50/360*pi), got {v!r}")


def pose(doc: YamlDoc, path: str, node) -> np.ndarray:
    """``{position_m: [x, y, z], quaternion_xyzw: [x, y, z, w]}`` -> (4, 4) transform, m."""
    if not isinstance(node, dict):
        raise doc.error(path, "expected {position_m: [x, y, z], quaternion_xyzw: [x, y, z, w]}")
    known_keys(doc, path, node, ("position_m", "quaternion_xyzw"), required=True)
    p = numbers(doc, f"{path}.position_m", node["position_m"], (3,), "3 numbers (m)")
    q = numbers(doc, f"{path}.quaternion_xyzw", node["quaternion_xyzw"], (4,),
                "4 numbers x, y, z, w")
    if abs(np.linalg.norm(q) - 1) > 1e-6:
        raise doc.error(f"{path}.quaternion_xyzw",
                        f"expected a unit quaternion, got norm {float(np.linalg.norm(q)):.9g}")
    return transform_from_pose(p, q / np.linalg.norm(q))


def mapping(doc: YamlDoc, path: str, node, what: str) -> dict:
    """``node`` if it is a mapping, else an error saying what was expected."""
    if not isinstance(node, dict):
        raise doc.error(path, f"expected {what}, got {type(node).__name__} {node!r}"[:200])
    return node


def known_keys(doc: YamlDoc, path: str, node: dict, keys, *, required: bool = False,
               need=()) -> None:
    """Refuse keys not in ``keys`` (typos), and missing ones (all if ``required``)."""
    for k in node:
        if k not in keys:
            sub = f"{path}.{k}" if path else str(k)
            raise doc.error(sub, f"unknown key {k!r}; expected one of {', '.join(keys)}",
                            key=True)
    for k in (keys if required else need):
        if k not in node:
            raise doc.error(path, f"missing key {k!r}")
