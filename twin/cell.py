"""The cell: everything sewtwin knows about one sewing cell, loaded from a YAML file.

:func:`load_cell` reads a cell file with :func:`sewtwin.yamlio.load_yaml` and validates it into
the frozen dataclasses below. Every number in the file carries its unit in the key name
(``sampling_time_s``, ``position_m``, ``alpha_rad``); inside the program everything is SI.
Frames: ``world`` (arm base), ``temp`` (positioner base), ``pbase`` (template reference frame
after the positioner joints), ``flange`` (arm flange), ``needle`` (TCP). The needle frame is
defined once, in docs/orientation.md ("The needle frame"): Z = -fabric normal (into the
fabric), X opposite to the motion along the seam, Y = Z x X.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "ArmSpec", "DHRow", "PositionerSpec", "TemplateSpec", "Schedule", "KeyPose",
    "SewSegment", "TransitionSegment", "ProcessSpec", "Cell", "load_cell", "BUILTIN_HAT",
    "JUMP_TOL_RAD", "format_angles", "jump_message",
]

BUILTIN_HAT = Path(__file__).with_name("examples") / "hat.yaml"


@dataclass(frozen=True)
class ArmSpec:
    """The six-axis (or more) arm.

    Attributes
    ----------
    urdf : str
        Resolved URDF path (``builtin:NAME`` resolves into the shipped ``urdf/`` folder,
        ``pybullet_data:NAME`` into pybullet's data folder at simulation time; it is then kept
        as that string).
    T_world_base : (4, 4) ndarray
        Pose of the URDF's base link in the world frame (m).
    flange_link : str
        Name of the flange link in the URDF.
    T_flange_needle : (4, 4) ndarray
        Needle (TCP) frame in the flange frame (m).
    home : (k,) ndarray or None, rad
        Joint angles to start IK from.
    """

    urdf: str
    T_world_base: np.ndarray
    flange_link: str
    T_flange_needle: np.ndarray
    home: np.ndarray | None = None


@dataclass(frozen=True)
class DHRow:
    """One standard Denavit-Hartenberg row: ``Rz(theta+offset) Tz(d) Tx(a) Rx(alpha)``.

    Units: alpha and theta_offset in rad, a and d in m.
    """

    alpha: float
    a: float
    d: float
    theta_offset: float = 0.0


@dataclass(frozen=True)
class PositionerSpec:
    """The template positioner (paper Table 1 for the hat cell).

    Attributes
    ----------
    dh : tuple of DHRow
        One row per revolute joint, base (temp) to last frame.
    T_last_pbase : (4, 4) ndarray
        The template reference frame pbase in the last DH frame (identity in the paper).
    lower, upper : (m,) ndarray, rad
        Joint position limits.
    max_velocity : (m,) ndarray, rad/s
        Joint speed limits.
    """

    dh: tuple[DHRow, ...]
    T_last_pbase: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    max_velocity: np.ndarray

    @property
    def n_joints(self) -> int:
        """Number of positioner joints m."""
        return len(self.dh)


@dataclass(frozen=True)
class TemplateSpec:
    """Geometry of the 3D template in pbase (seams on the surface, the twin's collision
    checks and rendering, the calibration renderer's occlusion).

    The built-in hat template is a half ellipsoid (the crown) on an elliptic band (the brim
    band): the brim seam is the ellipse ``x = a cos phi, y = b sin phi, z = brim_z`` and the
    crown surface ``(x/a)^2 + (y/b)^2 + ((z-brim_z)/h)^2 = 1, z >= brim_z``. Below the brim seam
    an elliptic band of height ``band_height`` reaches down to the mounting plate.
    A ``mesh`` template is a closed triangle mesh (OBJ, STL or PLY) in pbase coordinates.

    Attributes
    ----------
    kind : str
        ``"ellipsoid_crown"`` or ``"mesh"``.
    semi_axes : (2,) ndarray, m
        a (front-back, pbase x) and b (side, pbase y) of the brim seam ellipse.
    height : float, m
        Crown height h above the brim seam.
    brim_z : float, m
        Height of the brim seam plane above the pbase origin.
    band_height : float, m
        Height of the band below the brim seam.
    mesh : str or None
        Mesh file (absolute path) for ``kind == "mesh"``.
    unit : {"m", "mm"}
        Unit of the mesh file's coordinates.
    surface : sewtwin.surface.Surface or None
        The loaded surface (set by the cell loader; see :func:`sewtwin.surface.template_surface`).
    """

    kind: str = "ellipsoid_crown"
    semi_axes: np.ndarray = field(default_factory=lambda: np.array([0.100, 0.084]))
    height: float = 0.12
    brim_z: float = 0.03
    band_height: float = 0.025
    mesh: str | None = None
    unit: str = "m"
    surface: object = field(default=None, repr=False, compare=False)


#: Largest positioner jump (rad) accepted where one segment's schedule meets the next.
JUMP_TOL_RAD = 1e-9


def format_angles(theta, tol: float = JUMP_TOL_RAD) -> str:
    """Angles (m,) rad as text with as many decimals as a check at ``tol`` rad resolves."""
    digits = max(1, int(np.ceil(-np.log10(tol))) + 1)
    return "[" + ", ".join(f"{float(x):.{digits}f}" for x in np.atleast_1d(theta)) + "]"


def jump_message(start, previous_end, previous_name: str) -> str:
    """The one-line positioner-jump message (angles to the precision of the check)."""
    d = np.abs(np.asarray(start, float) - np.asarray(previous_end, float))
    j = int(np.argmax(d))
    return (f"positioner jump: this segment starts at {format_angles(start)} rad but segment "
            f"'{previous_name}' ends at {format_angles(previous_end)} rad (joint {j + 1} "
            f"off by {d[j]:.3g} rad, tolerance {JUMP_TOL_RAD:g} rad); write 'previous' to "
            f"start where it ends")


@dataclass(frozen=True)
class Schedule:
    """Positioner joint schedule over one segment (local time t from the segment start).

    kind ``"hold"``: theta(t) = theta_a. ``"linear"``: theta_a -> theta_b over the segment's
    duration (the paper's transition). ``"velocity"``: theta(t) = theta_a + rate * t.
    ``"blend"``: theta_a -> theta_b by the quintic Hermite polynomial whose joint speeds at the
    ends are ``v_start`` and ``v_end`` (the neighbouring segments' speeds, set by the planner)
    and whose accelerations there are zero, so the positioner's speed never steps.

    ``from_previous``: the start ``theta_a`` is where the previous segment's schedule ends
    (the cell file's ``previous``); the planner fills it in with :meth:`resolve` once the
    previous segment's duration is known. This class is the one place that evaluates a
    schedule (:meth:`at`, :meth:`velocity`, :meth:`end`).

    Attributes
    ----------
    kind : {"hold", "linear", "velocity", "blend"}
    theta_a : (m,) ndarray or None, rad
        None only while ``from_previous`` is unresolved.
    theta_b : (m,) ndarray or None, rad
    rate : (m,) ndarray or None, rad/s
    v_start, v_end : (m,) ndarray or None, rad/s
        End speeds of a blend (None: zero).
    from_previous : bool
    """

    kind: str
    theta_a: np.ndarray | None
    theta_b: np.ndarray | None = None
    rate: np.ndarray | None = None
    v_start: np.ndarray | None = None
    v_end: np.ndarray | None = None
    from_previous: bool = False

    @property
    def resolved(self) -> bool:
        """True when the start angles are known."""
        return self.theta_a is not None

    def resolve(self, theta_previous_end) -> "Schedule":
        """This schedule starting at ``theta_previous_end`` (m,) rad (for ``previous``)."""
        from dataclasses import replace

        return replace(self, theta_a=np.array(theta_previous_end, dtype=float))

    def _start(self) -> np.ndarray:
        if self.theta_a is None:
            raise ValueError("schedule starts at 'previous' and is not resolved yet")
        return self.theta_a

    def _blend(self, duration: float):
        from scipy.interpolate import BPoly

        m = len(self.theta_a)
        va = np.zeros(m) if self.v_start is None else self.v_start
        vb = np.zeros(m) if self.v_end is None else self.v_end
        y = np.stack([np.stack([self.theta_a, va, np.zeros(m)], axis=1),
                      np.stack([self.theta_b, vb, np.zeros(m)], axis=1)], axis=1)
        # y[j, end, order]: one quintic per joint through value, speed and zero acceleration
        return [BPoly.from_derivatives([0.0, duration], y[j]) for j in range(m)]

    def at(self, t, duration: float) -> np.ndarray:
        """Joint angles (n, m) in rad at local times ``t`` (n,) in s; ``duration`` in s."""
        theta_a = self._start()
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if self.kind == "hold":
            return np.broadcast_to(theta_a, (len(t), len(theta_a))).copy()
        if self.kind == "linear":
            s = np.clip(t / duration, 0.0, 1.0)[:, None] if duration > 0 else np.ones((len(t), 1))
            return theta_a + s * (self.theta_b - theta_a)
        if self.kind == "velocity":
            return theta_a + t[:, None] * self.rate
        if self.kind == "blend":
            tc = np.clip(t, 0.0, duration)
            return np.column_stack([p(tc) for p in self._blend(duration)])
        raise ValueError(f"unknown schedule kind {self.kind!r}")

    def end(self, duration: float) -> np.ndarray:
        """Joint angles (m,) rad where the schedule ends, after ``duration`` s."""
        if self.kind in ("linear", "blend"):
            return np.array(self.theta_b, dtype=float)   # exactly, not through the polynomial
        return self.at([duration], duration)[0]

    def velocity(self, t, duration: float) -> np.ndarray:
        """Joint velocities (n, m) in rad/s at local times ``t`` (n,) in s."""
        theta_a = self._start()
        t = np.atleast_1d(np.asarray(t, dtype=float))
        m = len(theta_a)
        if self.kind == "hold":
            return np.zeros((len(t), m))
        if self.kind == "linear":
            v = (self.theta_b - theta_a) / duration if duration > 0 else np.zeros(m)
            return np.broadcast_to(v, (len(t), m)).copy()
        if self.kind == "blend":
            tc = np.clip(t, 0.0, duration)
            return np.column_stack([p.derivative()(tc) for p in self._blend(duration)])
        return np.broadcast_to(self.rate, (len(t), m)).copy()


@dataclass(frozen=True)
class KeyPose:
    """A key pose of the needle at a seam point (paper Fig. 5).

    At most one of ``q_pbase`` and ``normal`` is set; with neither, the planner takes the
    template surface's outward normal at the point (:mod:`sewtwin.surface`).

    Attributes
    ----------
    point : int
        Index into the segment's seam points.
    q_pbase : (4,) ndarray or None
        Needle orientation in pbase, scalar-last.
    normal : (3,) ndarray or None
        Outward fabric normal at the point (the direction the seam allowance stands), in
        pbase. The planner builds the needle frame from it (docs/orientation.md): Z = -normal,
        X = -tangent (orthogonalised against Z), Y = Z x X.
    """

    point: int
    q_pbase: np.ndarray | None = None
    normal: np.ndarray | None = None


@dataclass(frozen=True)
class SewSegment:
    """A seam sewn with the needle down.

    Attributes
    ----------
    name : str
    points : (k, 3) ndarray, m
        Calibrated seam points in pbase, in sewing order.
    key_poses : tuple of KeyPose
        In increasing point order (empty when ``key_every`` is set).
    schedule : Schedule
    key_labels : tuple of str
        Label of each key pose (``"1"``..``"10"`` in the hat cell), for plots.
    on_surface : bool
        Project the points onto the template surface and keep the fitted seam on it (within
        :data:`sewtwin.plan.SURFACE_TOLERANCE_M`); the needle's Z follows the surface normal
        at every sample.
    max_projection : float, m
        A point farther than this from the surface is an error (``on_surface`` and key poses
        without a normal).
    key_every : float or None, m
        Key poses every this many metres of seam (normals from the surface) instead of
        ``key_poses``.
    """

    name: str
    points: np.ndarray
    key_poses: tuple[KeyPose, ...]
    schedule: Schedule
    key_labels: tuple[str, ...] = ()
    kind: str = "sew"
    on_surface: bool = False
    max_projection: float = 0.005
    key_every: float | None = None


@dataclass(frozen=True)
class TransitionSegment:
    """Needle lifted, moving from the previous seam's end to the next seam's start.

    Attributes
    ----------
    name : str
    schedule : Schedule
    lift : float, m
        Clearance along the fabric normal at both ends.
    via : (k, 3) ndarray, m
        Extra waypoints in pbase that keep the lifted needle clear of the template.
    duration : float or None, s
        Duration; None: from the path length and ``ProcessSpec.transition_speed``.
    """

    name: str
    schedule: Schedule
    lift: float
    via: np.ndarray
    duration: float | None = None
    kind: str = "transition"


@dataclass(frozen=True)
class ProcessSpec:
    """Sewing process parameters.

    Attributes
    ----------
    T : float, s
        Sampling time (paper: 0.1 s).
    V : float, m/s
        Feed: needle speed relative to the fabric (paper eq. 2: V = d n / 60).
    d : float, m
        Stitch length.
    n : float, strokes/min
        Needle rate at feed V.
    degree : int
        NURBS degree (paper: 5).
    fit : {"control", "interpolate", "approximate"}
    parametrization : {"chord", "centripetal"}
    tolerance : float, m
        Fit tolerance for ``approximate``.
    feed_method : {"exact", "taylor1", "taylor2"}
    orientation : {"slerp", "spline"}
    transition_speed : float, m/s
        Nominal needle speed in transitions (relative to the template).
    """

    T: float
    V: float
    d: float
    n: float
    degree: int = 5
    fit: str = "interpolate"
    parametrization: str = "centripetal"
    tolerance: float = 1e-4
    feed_method: str = "exact"
    orientation: str = "spline"
    transition_speed: float = 0.05


@dataclass(frozen=True)
class Cell:
    """A whole sewing cell.

    Attributes
    ----------
    name : str
    path : Path or None
        The file it was loaded from.
    arm : ArmSpec
    positioner : PositionerSpec
    T_world_temp : (4, 4) ndarray
        Positioner base in the arm base frame (paper eq. 15, from calibration).
    template : TemplateSpec
    process : ProcessSpec
    segments : tuple of SewSegment | TransitionSegment
    raw : dict
        The parsed YAML document (for tools that rewrite the file).
    lines : dict of str to int
        Field path -> 1-based line in ``path`` (:class:`sewtwin.yamlio.YamlDoc`), so errors
        found after loading (planning, simulation) name the line too.
    """

    name: str
    path: Path | None
    arm: ArmSpec
    positioner: PositionerSpec
    T_world_temp: np.ndarray
    template: TemplateSpec
    process: ProcessSpec
    segments: tuple
    raw: dict = field(default_factory=dict)
    lines: dict = field(default_factory=dict, repr=False, compare=False)


def load_cell(path=None) -> Cell:
    """Load and validate a cell file; ``None`` loads the built-in hat cell.

    Raises
    ------
    sewtwin.errors.ConfigError
        One error naming the file, the line where known, the field path and what was
        expected.
    """
    from sewtwin._cellload import load  # the validator lives apart from the types

    return load(BUILTIN_HAT if path is None else Path(path))
