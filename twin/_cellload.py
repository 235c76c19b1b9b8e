"""Validate a cell YAML document into :class:`sewtwin.cell.Cell`.

Every error names the file, the line (from the YAML node marks), the field path and what was
expected, e.g. ``cell.yaml:42: segments[0].points_m[3]: expected 3 numbers, got 2``.
"""

from __future__ import annotations

import difflib
import math
import os
from pathlib import Path

import numpy as np

from sewtwin.cell import (AUTO_WEIGHTS, ArmSpec, AutoSpec,
                          Cell, DHRow, KeyPose, PositionerSpec, ProcessSpec, Schedule,
                          SewSegment, TemplateSpec, TransitionSegment)
from sewtwin._numbers import MAX_EXPR_CHARS, eval_angle, magnitude_cap
from sewtwin.errors import ConfigError
from sewtwin.yamlio import YamlDoc, load_yaml

FIT_MODES = ("control", "interpolate", "approximate")
PARAMETRIZATIONS = ("chord", "centripetal")
FEED_METHODS = ("exact", "taylor1", "taylor2")
ORIENTATIONS = ("slerp", "spline")
# Consecutive seam points closer than this are duplicates (a zero chord breaks the fit).
MIN_POINT_SPACING_M = 1e-6


def _show(v, limit: int = 60) -> str:
    """repr of a value from the file, cut short (a message stays one readable line)."""
    r = repr(float(v)) if isinstance(v, np.floating) else repr(v)
    return r if len(r) <= limit else r[:limit] + "..."


class _Ctx:
    def __init__(self, doc: YamlDoc):
        self.doc = doc
        self.file = doc.file
        self.lines = doc.lines

    def err(self, path: str, msg: str, *, key: bool = False) -> ConfigError:
        return self.doc.error(path, msg, key=key)

    # ------------------------------------------------------------- structure
    def mapping(self, v, path: str, allowed: tuple[str, ...], required: tuple[str, ...] = ()):
        if not isinstance(v, dict):
            raise self.err(path, f"expected a mapping with keys {', '.join(allowed)}; "
                                 f"got {type(v).__name__}")
        for k in v:
            if k not in allowed:
                sub = f"{path}.{k}" if path else str(k)
                close = difflib.get_close_matches(str(k), allowed, n=1)
                hint = f"; did you mean '{close[0]}'?" if close else \
                    f"; expected one of {', '.join(allowed)}"
                raise self.err(sub, f"unknown key '{k}'{hint}", key=True)
        for k in required:
            if k not in v:
                raise self.err(path, f"missing required key '{k}'")
        return v

    def seq(self, v, path: str, what: str) -> list:
        if not isinstance(v, list):
            raise self.err(path, f"expected a list of {what}, got {type(v).__name__}")
        return v

    # --------------------------------------------------------------- scalars
    def number(self, v, path: str, *, positive: bool = False, nonneg: bool = False,
               angle: bool = False) -> float:
        if isinstance(v, bool):
            raise self.err(path, f"expected a number, got {_show(v)}")
        if isinstance(v, str) and angle:
            try:
                x = eval_angle(v)
            except ValueError as e:
                raise self.err(path, f"expected a number or an expression of numbers and pi "
                                     f"such as -pi/2 (at most {MAX_EXPR_CHARS} characters), "
                                     f"got {_show(v)}: {e}") from None
        elif isinstance(v, (int, float)):
            x = float(v)
        else:
            raise self.err(path, f"expected a number, got {type(v).__name__} {_show(v)}")
        if not math.isfinite(x):
            raise self.err(path, f"expected a finite number, got {x!r}")
        cap, unit = magnitude_cap(path)
        if abs(x) > cap:
            raise self.err(path, f"expected a number of magnitude at most {cap:g}"
                                 f"{' ' + unit if unit else ''}, got {x!r}")
        if positive and x <= 0:
            raise self.err(path, f"expected a number > 0, got {x!r}")
        if nonneg and x < 0:
            raise self.err(path, f"expected a number >= 0, got {x!r}")
        return x

    def integer(self, v, path: str, *, lo: int | None = None, hi: int | None = None) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.err(path, f"expected an integer, got {_show(v)}")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            rng = f"{lo if lo is not None else '-inf'}..{hi if hi is not None else 'inf'}"
            raise self.err(path, f"expected an integer in {rng}, got {v}")
        return int(v)

    def string(self, v, path: str, choices: tuple[str, ...] | None = None) -> str:
        if not isinstance(v, str) or not v.strip():
            raise self.err(path, f"expected a non-empty string, got {_show(v)}")
        if choices is not None and v not in choices:
            raise self.err(path, f"expected one of {', '.join(choices)}, got {_show(v)}")
        return v

    def vector(self, v, path: str, n: int | None, *, angle: bool = False) -> np.ndarray:
        if not isinstance(v, list):
            raise self.err(path, f"expected a list of {n if n else ''} numbers, "
                                 f"got {type(v).__name__}".replace("of  ", "of "))
        if n is not None and len(v) != n:
            raise self.err(path, f"expected {n} numbers, got {len(v)}")
        return np.array([self.number(x, f"{path}[{i}]", angle=angle) for i, x in enumerate(v)])

    def positive_vector(self, v, path: str, n: int | None, *, angle: bool = False
                        ) -> np.ndarray:
        """:meth:`vector` whose every entry is > 0 (a limit per joint)."""
        x = self.vector(v, path, n, angle=angle)
        bad = np.flatnonzero(x <= 0)
        if bad.size:
            raise self.err(f"{path}[{bad[0]}]", f"expected > 0, got {_show(x[bad[0]])}")
        return x

    def points(self, v, path: str) -> np.ndarray:
        v = self.seq(v, path, "[x, y, z] points in metres")
        return np.array([self.vector(p, f"{path}[{i}]", 3) for i, p in enumerate(v)]
                        ).reshape(-1, 3)

    def quaternion(self, v, path: str) -> np.ndarray:
        q = self.vector(v, path, 4)
        nq = float(np.linalg.norm(q))
        if nq == 0.0:
            raise self.err(path, "expected a unit quaternion [x, y, z, w], got all zeros")
        if abs(nq - 1.0) > 1e-6:
            raise self.err(path, f"expected a unit quaternion [x, y, z, w] (norm 1 within "
                                 f"1e-6), got norm {nq:.9g}")
        return q / nq

    def pose(self, v, path: str) -> np.ndarray:
        from sewtwin.transforms import transform_from_pose

        v = self.mapping(v, path, ("position_m", "quaternion_xyzw"),
                         ("position_m", "quaternion_xyzw"))
        return transform_from_pose(self.vector(v["position_m"], f"{path}.position_m", 3),
                                   self.quaternion(v["quaternion_xyzw"],
                                                   f"{path}.quaternion_xyzw"))


def load(path: Path) -> Cell:
    """Read, parse and validate the cell file at ``path`` (one YAML parse, sewtwin.yamlio)."""
    path = Path(path)
    doc = load_yaml(path, what="cell")
    data = doc.data
    if not isinstance(data, dict):
        raise ConfigError(f"expected a YAML mapping (a cell with name, positioner, process, "
                          f"segments, ...) at the top level, got "
                          f"{'an empty file' if data is None else type(data).__name__}",
                          file=path, line=1)
    return _build(_Ctx(doc), data, path)


def _build(ctx: _Ctx, d: dict, path: Path) -> Cell:
    ctx.mapping(d, "", ("name", "arm", "positioner", "T_world_temp", "T_world_temp_sigma",
                        "template", "process", "segments"),
                ("positioner", "T_world_temp", "process", "segments"))
    name = ctx.string(d.get("name", path.stem), "name")
    arm = _arm(ctx, d.get("arm", {}), path)
    positioner = _positioner(ctx, d["positioner"])
    T_world_temp = ctx.pose(d["T_world_temp"], "T_world_temp")
    template = _template(ctx, d.get("template", {}), path)
    process = _process(ctx, d["process"])
    segments = _segments(ctx, d["segments"], positioner, process)
    return Cell(name=name, path=path, arm=arm, positioner=positioner,
                T_world_temp=T_world_temp, template=template, process=process,
                segments=segments, raw=d, lines=ctx.lines)


def _arm(ctx: _Ctx, v, cell_path: Path) -> ArmSpec:
    from sewtwin.transforms import transform_from_pose

    v = ctx.mapping(v, "arm", ("urdf", "base", "flange_link", "tool", "home_rad",
                               "max_acceleration_rad_per_s2"))
    urdf = ctx.string(v.get("urdf", "builtin:sewtwin_arm.urdf"), "arm.urdf")
    if not (urdf.startswith("builtin:") or urdf.startswith("pybullet_data:")):
        p = Path(urdf)
        urdf = str(p if p.is_absolute() else (cell_path.parent / p).resolve())
    ident = transform_from_pose([0, 0, 0], [0, 0, 0, 1])
    base = ctx.pose(v["base"], "arm.base") if "base" in v else ident
    tool = ctx.pose(v["tool"], "arm.tool") if "tool" in v else ident
    home = ctx.vector(v["home_rad"], "arm.home_rad", None, angle=True) if "home_rad" in v \
        else None
    acc = None
    if "max_acceleration_rad_per_s2" in v:
        key = "arm.max_acceleration_rad_per_s2"
        raw = v["max_acceleration_rad_per_s2"]
        if isinstance(raw, list):
            acc = ctx.positive_vector(raw, key, None)
            if not acc.size:
                raise ctx.err(key, "expected a number > 0 (every joint) or a list of them, one "
                                   "per joint; got an empty list")
        else:
            acc = np.array([ctx.number(raw, key, positive=True)])
    return ArmSpec(urdf=urdf, T_world_base=base,
                   flange_link=ctx.string(v.get("flange_link", "flange"), "arm.flange_link"),
                   T_flange_needle=tool, home=home, max_acceleration=acc)


def _positioner(ctx: _Ctx, v) -> PositionerSpec:
    from sewtwin.transforms import transform_from_pose

    v = ctx.mapping(v, "positioner", ("dh", "pbase", "lower_rad", "upper_rad",
                                      "max_velocity_rad_per_s", "max_acceleration_rad_per_s2"),
                    ("dh",))
    rows = ctx.seq(v["dh"], "positioner.dh", "DH rows")
    if not rows:
        raise ctx.err("positioner.dh", "expected at least one DH row")
    dh = []
    for i, r in enumerate(rows):
        p = f"positioner.dh[{i}]"
        r = ctx.mapping(r, p, ("alpha_rad", "a_m", "d_m", "theta_offset_rad"),
                        ("alpha_rad", "a_m", "d_m"))
        dh.append(DHRow(alpha=ctx.number(r["alpha_rad"], f"{p}.alpha_rad", angle=True),
                        a=ctx.number(r["a_m"], f"{p}.a_m"),
                        d=ctx.number(r["d_m"], f"{p}.d_m"),
                        theta_offset=ctx.number(r.get("theta_offset_rad", 0.0),
                                                f"{p}.theta_offset_rad", angle=True)))
    m = len(dh)
    pbase = ctx.pose(v["pbase"], "positioner.pbase") if "pbase" in v \
        else transform_from_pose([0, 0, 0], [0, 0, 0, 1])
    lower = ctx.vector(v.get("lower_rad", [-math.pi] * m), "positioner.lower_rad", m, angle=True)
    upper = ctx.vector(v.get("upper_rad", [math.pi] * m), "positioner.upper_rad", m, angle=True)
    bad = np.flatnonzero(lower >= upper)
    if bad.size:
        raise ctx.err(f"positioner.upper_rad[{bad[0]}]",
                      f"expected upper > lower ({_show(lower[bad[0]])}), "
                      f"got {_show(upper[bad[0]])}")
    vmax = ctx.positive_vector(v.get("max_velocity_rad_per_s", [1.0] * m),
                               "positioner.max_velocity_rad_per_s", m, angle=True)
    # None without the key: the planner checks hand-written schedules against an
    # acceleration limit only where the cell gives one; sewtwin's own choices (auto) keep
    # within DEFAULT_POSITIONER_ACCELERATION then (PositionerSpec.acceleration_limits)
    amax = None
    if "max_acceleration_rad_per_s2" in v:
        amax = ctx.positive_vector(v["max_acceleration_rad_per_s2"],
                                   "positioner.max_acceleration_rad_per_s2", m, angle=True)
    return PositionerSpec(dh=tuple(dh), T_last_pbase=pbase, lower=lower, upper=upper,
                          max_velocity=vmax, max_acceleration=amax)


def _template(ctx: _Ctx, v, cell_path: Path) -> TemplateSpec:
    from sewtwin.surface import MESH_UNITS, load_mesh_surface

    v = ctx.mapping(v, "template", ("kind", "semi_axes_m", "height_m", "brim_z_m",
                                    "band_height_m", "mesh", "unit"))
    kind = ctx.string(v.get("kind", "ellipsoid_crown"), "template.kind",
                      ("ellipsoid_crown", "mesh"))
    if kind == "mesh":
        for k in ("semi_axes_m", "height_m", "brim_z_m", "band_height_m"):
            if k in v:
                raise ctx.err(f"template.{k}", "only for kind: ellipsoid_crown; a mesh "
                                               "template takes mesh and unit")
        if "mesh" not in v:
            raise ctx.err("template", "missing required key 'mesh' for kind: mesh (an OBJ, "
                                      "STL or PLY file, relative to the cell file)")
        mesh = Path(ctx.string(v["mesh"], "template.mesh"))
        # absolute without resolving links: the loader names a symlink loop as such
        mesh = mesh if mesh.is_absolute() else Path(os.path.abspath(cell_path.parent / mesh))
        unit = ctx.string(v.get("unit", "m"), "template.unit", tuple(MESH_UNITS))
        # Read and check the mesh now: a bad mesh is bad input, reported like any other.
        surface = load_mesh_surface(mesh, unit, cell_file=ctx.file, field="template.mesh",
                                    line=ctx.lines.get("template.mesh"))
        return TemplateSpec(kind=kind, mesh=str(mesh), unit=unit, surface=surface)
    for k in ("mesh", "unit"):
        if k in v:
            raise ctx.err(f"template.{k}", "only for kind: mesh")
    axes = ctx.vector(v.get("semi_axes_m", [0.100, 0.084]), "template.semi_axes_m", 2)
    if np.any(axes <= 0):
        raise ctx.err("template.semi_axes_m", f"expected two lengths > 0, got {axes.tolist()}")
    spec = TemplateSpec(kind=kind, semi_axes=axes,
                        height=ctx.number(v.get("height_m", 0.12), "template.height_m",
                                          positive=True),
                        brim_z=ctx.number(v.get("brim_z_m", 0.03), "template.brim_z_m"),
                        band_height=ctx.number(v.get("band_height_m", 0.025),
                                               "template.band_height_m", nonneg=True))
    if spec.band_height > spec.brim_z:
        # the band hangs from the brim seam down to the pbase origin (the mounting plate)
        raise ctx.err("template.brim_z_m" if "brim_z_m" in v else "template.band_height_m",
                      f"expected brim_z_m >= band_height_m (the band below the brim seam "
                      f"stands on the mounting plate at z = 0): brim_z_m = {spec.brim_z:g} m, "
                      f"band_height_m = {spec.band_height:g} m")
    return spec


def _process(ctx: _Ctx, v) -> ProcessSpec:
    v = ctx.mapping(v, "process", (
        "sampling_time_s", "feed_m_per_s", "stitch_length_m", "needle_rate_per_min",
        "nurbs_degree", "fit", "parametrization", "fit_tolerance_m", "feed_method",
        "orientation", "transition_speed_m_per_s"), ("sampling_time_s", "stitch_length_m"))
    T = ctx.number(v["sampling_time_s"], "process.sampling_time_s", positive=True)
    d = ctx.number(v["stitch_length_m"], "process.stitch_length_m", positive=True)
    if "feed_m_per_s" in v:
        V = ctx.number(v["feed_m_per_s"], "process.feed_m_per_s", positive=True)
        n = 60.0 * V / d
        if "needle_rate_per_min" in v:
            n_given = ctx.number(v["needle_rate_per_min"], "process.needle_rate_per_min",
                                 positive=True)
            if abs(n_given - n) > 1e-9 * n:
                raise ctx.err("process.needle_rate_per_min",
                              f"inconsistent with feed_m_per_s and stitch_length_m: V = d n / 60 "
                              f"needs n = {n:.6g} strokes/min, got {n_given!r}")
    elif "needle_rate_per_min" in v:
        n = ctx.number(v["needle_rate_per_min"], "process.needle_rate_per_min", positive=True)
        V = d * n / 60.0  # paper eq. 2
    else:
        raise ctx.err("process", "missing required key 'needle_rate_per_min' or 'feed_m_per_s' "
                                 "(the feed V = d n / 60)")
    return ProcessSpec(
        T=T, V=V, d=d, n=n,
        degree=ctx.integer(v.get("nurbs_degree", 5), "process.nurbs_degree", lo=1, hi=9),
        fit=ctx.string(v.get("fit", "interpolate"), "process.fit", FIT_MODES),
        parametrization=ctx.string(v.get("parametrization", "centripetal"),
                                   "process.parametrization", PARAMETRIZATIONS),
        tolerance=ctx.number(v.get("fit_tolerance_m", 1e-4), "process.fit_tolerance_m",
                             positive=True),
        feed_method=ctx.string(v.get("feed_method", "exact"), "process.feed_method",
                               FEED_METHODS),
        orientation=ctx.string(v.get("orientation", "spline"), "process.orientation",
                               ORIENTATIONS),
        transition_speed=ctx.number(v.get("transition_speed_m_per_s", 0.05),
                                    "process.transition_speed_m_per_s", positive=True),
    )


PREVIOUS = "previous"


def _start_angles(ctx: _Ctx, v, path: str, m: int):
    """Start angles of a schedule: a vector, or None for ``previous`` (filled in by the plan)."""
    if isinstance(v, str) and v.strip() == PREVIOUS:
        return None
    if isinstance(v, str):
        raise ctx.err(path, f"expected {m} angles or 'previous' (where the previous segment "
                            f"ends), got {v!r}")
    return ctx.vector(v, path, m, angle=True)


def _schedule(ctx: _Ctx, v, path: str, m: int) -> Schedule:
    if v == "auto":
        v = {"auto": None}
    v = ctx.mapping(v, path, ("hold_rad", "linear_rad", "blend_rad", "velocity", "auto"))
    if len(v) != 1:
        raise ctx.err(path, "expected exactly one of hold_rad, linear_rad, blend_rad, velocity, "
                            f"auto; got {len(v)}: {', '.join(v) or 'none'}")
    if "auto" in v:
        return Schedule("auto", None, auto=_auto(ctx, v["auto"], f"{path}.auto"))
    if "hold_rad" in v:
        a = _start_angles(ctx, v["hold_rad"], f"{path}.hold_rad", m)
        return Schedule("hold", a, from_previous=a is None)
    for key, kind in (("linear_rad", "linear"), ("blend_rad", "blend")):
        if key in v:
            lv = ctx.mapping(v[key], f"{path}.{key}", ("from", "to"), ("from", "to"))
            a = _start_angles(ctx, lv["from"], f"{path}.{key}.from", m)
            return Schedule(kind, a,
                            theta_b=ctx.vector(lv["to"], f"{path}.{key}.to", m, angle=True),
                            from_previous=a is None)
    vv = ctx.mapping(v["velocity"], f"{path}.velocity", ("start_rad", "rate_rad_per_s"),
                     ("start_rad", "rate_rad_per_s"))
    a = _start_angles(ctx, vv["start_rad"], f"{path}.velocity.start_rad", m)
    return Schedule("velocity", a,
                    rate=ctx.vector(vv["rate_rad_per_s"], f"{path}.velocity.rate_rad_per_s", m,
                                    angle=True), from_previous=a is None)


def _auto(ctx: _Ctx, v, path: str) -> AutoSpec:
    """``positioner: {auto: {...}}`` options (docs/positioner.md)."""
    v = {} if v is None else v
    v = ctx.mapping(v, path, ("prefer_normal", "cone_deg", "margin_rad", "weights"))
    normal = None
    if "prefer_normal" in v:
        normal = ctx.vector(v["prefer_normal"], f"{path}.prefer_normal", 3)
        nn = float(np.linalg.norm(normal))
        if nn < 1e-9:
            raise ctx.err(f"{path}.prefer_normal", "expected a non-zero direction [x, y, z]")
        normal = normal / nn
    cone = ctx.number(v.get("cone_deg", 30.0), f"{path}.cone_deg", nonneg=True)
    if cone >= 180.0:
        raise ctx.err(f"{path}.cone_deg", f"expected an angle under 180 deg, got {cone!r}")
    weights = dict(AUTO_WEIGHTS)
    w = ctx.mapping(v.get("weights", {}), f"{path}.weights", tuple(AUTO_WEIGHTS))
    for k, x in w.items():
        weights[k] = ctx.number(x, f"{path}.weights.{k}", nonneg=True)
    return AutoSpec(prefer_normal=normal, cone_deg=cone,
                    margin_rad=ctx.number(v.get("margin_rad", 0.5), f"{path}.margin_rad",
                                          positive=True, angle=True),
                    weights=weights)


def _segments(ctx: _Ctx, v, positioner: PositionerSpec, process: ProcessSpec) -> tuple:
    v = ctx.seq(v, "segments", "segments")
    if not v:
        raise ctx.err("segments", "expected at least one sewing segment")
    m = positioner.n_joints
    out: list = []
    names: set[str] = set()
    for i, s in enumerate(v):
        p = f"segments[{i}]"
        if not isinstance(s, dict):
            raise ctx.err(p, f"expected a mapping (a segment), got {type(s).__name__}")
        kind = ctx.string(s.get("kind", "sew"), f"{p}.kind", ("sew", "transition"))
        if kind == "sew":
            ctx.mapping(s, p, ("name", "kind", "positioner", "points_m", "key_poses",
                               "on_surface", "max_projection_m"),
                        ("name", "positioner", "points_m", "key_poses"))
        else:
            ctx.mapping(s, p, ("name", "kind", "positioner", "duration_s", "lift_m", "via_m"),
                        ("name", "positioner"))
        name = ctx.string(s["name"], f"{p}.name")
        if name in names:
            raise ctx.err(f"{p}.name", f"duplicate segment name {_show(name)}; names must be unique")
        names.add(name)
        sched = _schedule(ctx, s["positioner"], f"{p}.positioner", m)
        if sched.from_previous and i == 0:
            raise ctx.err(f"{p}.positioner", "'previous' in the first segment: there is no "
                                             "previous segment to start from; give the angles")
        if kind == "transition":
            if i == 0 or i == len(v) - 1:
                raise ctx.err(p, "a transition must stand between two sewing segments")
            if isinstance(out[-1], TransitionSegment):
                raise ctx.err(p, f"a transition must stand between two sewing segments; "
                                 f"segments[{i - 1}] is a transition too (join them into one)")
            dur, dur_auto = None, s.get("duration_s") == "auto"
            if isinstance(s.get("duration_s"), str) and not dur_auto:
                raise ctx.err(f"{p}.duration_s", f"expected a duration in s (> 0) or auto, "
                                                 f"got {s['duration_s']!r}")
            if "duration_s" in s and not dur_auto:
                dur = ctx.number(s["duration_s"], f"{p}.duration_s", positive=True)
            via = ctx.points(s.get("via_m", []), f"{p}.via_m")
            out.append(TransitionSegment(
                name=name, schedule=sched,
                lift=ctx.number(s.get("lift_m", 0.015), f"{p}.lift_m", nonneg=True),
                via=via, duration=dur, duration_auto=dur_auto))
            continue
        pts = ctx.points(s["points_m"], f"{p}.points_m")
        need = process.degree + 1  # a degree-p NURBS needs p + 1 control points
        if len(pts) < need:
            raise ctx.err(f"{p}.points_m", f"expected at least {need} seam points for a degree "
                                           f"{process.degree} NURBS fit, got {len(pts)}")
        gaps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        if np.all(np.linalg.norm(pts - pts[0], axis=1) < MIN_POINT_SPACING_M):
            raise ctx.err(f"{p}.points_m", "zero-length seam: all points coincide")
        dup = np.flatnonzero(gaps < MIN_POINT_SPACING_M)
        if dup.size:
            j = int(dup[0]) + 1
            raise ctx.err(f"{p}.points_m[{j}]", f"duplicate consecutive seam point (closer than "
                                                f"{MIN_POINT_SPACING_M} m to point {j - 1})")
        on_surface = s.get("on_surface", False)
        if not isinstance(on_surface, bool):
            raise ctx.err(f"{p}.on_surface", f"expected true or false, got {on_surface!r}")
        max_proj = ctx.number(s.get("max_projection_m", 0.005), f"{p}.max_projection_m",
                              positive=True)
        keys, labels, every = _key_poses(ctx, s["key_poses"], f"{p}.key_poses", name, len(pts))
        out.append(SewSegment(name=name, points=pts, key_poses=tuple(keys), schedule=sched,
                              key_labels=tuple(labels), on_surface=on_surface,
                              max_projection=max_proj, key_every=every))
    _check_schedule_continuity(ctx, out)
    return tuple(out)


def _key_poses(ctx: _Ctx, v, path: str, name: str, n_points: int):
    """Key poses of a seam: a list of ``{point, label, normal | quaternion_xyzw}`` (neither:
    the template surface's normal) or ``{every_m: D}``. Returns (keys, labels, every)."""
    if isinstance(v, dict):
        v = ctx.mapping(v, path, ("every_m",), ("every_m",))
        return [], [], ctx.number(v["every_m"], f"{path}.every_m", positive=True)
    kps = ctx.seq(v, path, "key poses (or a mapping {every_m: D})")
    if not kps:
        raise ctx.err(path, "expected at least one key pose")
    keys, labels = [], []
    for k, kp in enumerate(kps):
        kpath = f"{path}[{k}]"
        kp = ctx.mapping(kp, kpath, ("point", "label", "normal", "quaternion_xyzw"), ("point",))
        idx = ctx.integer(kp["point"], f"{kpath}.point", lo=0, hi=n_points - 1)
        if keys and idx <= keys[-1].point:
            raise ctx.err(f"{kpath}.point", f"expected key poses in increasing point order; "
                                            f"point {idx} after {keys[-1].point}")
        has_n, has_q = "normal" in kp, "quaternion_xyzw" in kp
        if has_n and has_q:
            raise ctx.err(kpath, "expected at most one of 'normal' (outward fabric normal) and "
                                 "'quaternion_xyzw' (needle orientation in pbase); with "
                                 "neither the template surface's normal is used")
        if has_n:
            nv = ctx.vector(kp["normal"], f"{kpath}.normal", 3)
            nn = float(np.linalg.norm(nv))
            if nn < 1e-9:
                raise ctx.err(f"{kpath}.normal", "expected a non-zero normal vector")
            keys.append(KeyPose(point=idx, normal=nv / nn))
        elif has_q:
            keys.append(KeyPose(point=idx, q_pbase=ctx.quaternion(
                kp["quaternion_xyzw"], f"{kpath}.quaternion_xyzw")))
        else:
            keys.append(KeyPose(point=idx))
        label = kp.get("label", f"{name}:{idx}")
        # an unquoted key number (label: 1) is a label too; a list or a mapping is a slip
        if isinstance(label, int) and not isinstance(label, bool):
            label = str(label)
        labels.append(ctx.string(label, f"{kpath}.label"))
    return keys, labels, None


def _check_schedule_continuity(ctx: _Ctx, segs: list) -> None:
    # The positioner cannot jump: a segment must start where the previous one ended. The
    # end of a velocity schedule depends on its segment's duration, known only after feed
    # sampling, and 'previous' is resolved then; the planner checks those. Here: given
    # starts against hold/linear/blend ends that are known from the file.
    from sewtwin.cell import JUMP_TOL_RAD, jump_message

    for i in range(1, len(segs)):
        prev, cur = segs[i - 1].schedule, segs[i].schedule
        if cur.from_previous or prev.from_previous:
            continue
        end = prev.theta_a if prev.kind == "hold" else prev.theta_b \
            if prev.kind in ("linear", "blend") else None
        # an auto schedule is chosen to join its neighbours
        if end is not None and cur.kind != "auto" and \
                np.abs(cur.theta_a - end).max() > JUMP_TOL_RAD:
            raise ctx.err(f"segments[{i}].positioner",
                          jump_message(cur.theta_a, end, segs[i - 1].name))
