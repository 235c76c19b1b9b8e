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
    "ArmSpec", "DHRow", "PositionerSpec", "TemplateSpec", "Schedule", "AutoSpec", "KeyPose",
    "SewSegment", "TransitionSegment", "ProcessSpec", "Cell", "load_cell", "BUILTIN_HAT",
    "JUMP_TOL_RAD", "format_angles", "jump_message",
]

BUILTIN_HAT = Path(__file__).with_name("examples") / "hat.yaml"

#: Positioner joint acceleration limit (rad/s^2) when the cell gives none
#: (``positioner.max_acceleration_rad_per_s2``): a two-axis positioner with a light
#: template reaches 1 rad/s in half a second.
DEFAULT_POSITIONER_ACCELERATION = 2.0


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
    max_acceleration : (1,) or (k,) ndarray or None, rad/s^2
        Joint acceleration limits (URDFs carry none); one value for every joint or one per
        joint. None: :data:`sewtwin.sim.coordinate.DEFAULT_ARM_ACCELERATION` where used.
    """

    urdf: str
    T_world_base: np.ndarray
    flange_link: str
    T_flange_needle: np.ndarray
    home: np.ndarray | None = None
    max_acceleration: np.ndarray | None = None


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
    max_acceleration : (m,) ndarray or None, rad/s^2
        Joint acceleration limits from the cell file; None when it gives none (hand-written
        schedules are then not checked for acceleration; sewtwin's own choices keep within
        :data:`DEFAULT_POSITIONER_ACCELERATION`, see :attr:`acceleration_limits`).
    """

    dh: tuple[DHRow, ...]
    T_last_pbase: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    max_velocity: np.ndarray
    max_acceleration: np.ndarray | None = None

    @property
    def acceleration_limits(self) -> np.ndarray:
        """Joint acceleration limits (m,) in rad/s^2, the default where the cell gives none."""
        if self.max_acceleration is None:
            return np.full(len(self.dh), DEFAULT_POSITIONER_ACCELERATION)
        return np.asarray(self.max_acceleration, dtype=float)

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
class AutoSpec:
    """Options of an automatic positioner schedule (``positioner: {auto: {...}}``).

    sewtwin chooses theta(t) to keep the arm in a good posture (docs/positioner.md);
    :mod:`sewtwin.sim.coordinate` resolves it into a ``spline`` schedule.

    Attributes
    ----------
    prefer_normal : (3,) ndarray or None
        Preferred world direction (unit) of the outward fabric normal at the needle.
    cone_deg : float, deg
        With ``prefer_normal``: the normal may lean this far from it at no cost (default 30).
    margin_rad : float, rad
        Joint-limit margin beyond which the limit term costs nothing (default 0.5).
    weights : dict
        Weights of the cost terms ``limits``, ``singularity``, ``speed``, ``acceleration``,
        ``normal``, ``cycle`` (defaults in :data:`AUTO_WEIGHTS`).
    """

    prefer_normal: np.ndarray | None = None
    cone_deg: float = 30.0
    margin_rad: float = 0.5
    weights: dict = field(default_factory=lambda: dict(AUTO_WEIGHTS))


#: Default weights of the coordinated-motion cost terms (docs/positioner.md).
AUTO_WEIGHTS = {"limits": 1.0, "singularity": 1.0, "speed": 1.0, "acceleration": 1.0,
                "normal": 1.0, "cycle": 1.0}


@dataclass(frozen=True)
class Schedule:
    """Positioner joint schedule over one segment (local time t from the segment start).

    kind ``"hold"``: theta(t) = theta_a. ``"linear"``: theta_a -> theta_b over the segment's
    duration (the paper's transition). ``"velocity"``: theta(t) = theta_a + rate * t.
    ``"blend"``: theta_a -> theta_b by the quintic Hermite polynomial whose joint speeds at the
    ends are ``v_start`` and ``v_end`` and accelerations ``a_start`` and ``a_end`` (the
    neighbouring segments', set by the planner; zero by default), so the positioner's speed
    never steps. ``"auto"``: chosen by :mod:`sewtwin.sim.coordinate` (options in ``auto``),
    which replaces it by a ``"spline"``: theta(t) = ``spline(t)``, a C2 curve of the
    segment's local time.

    ``from_previous``: the start ``theta_a`` is where the previous segment's schedule ends
    (the cell file's ``previous``); the planner fills it in with :meth:`resolve` once the
    previous segment's duration is known. This class is the one place that evaluates a
    schedule (:meth:`at`, :meth:`velocity`, :meth:`acceleration`, :meth:`derivative`,
    :meth:`end`).

    Attributes
    ----------
    kind : {"hold", "linear", "velocity", "blend", "auto", "spline"}
    theta_a : (m,) ndarray or None, rad
        None while ``from_previous`` is unresolved, and for ``auto``.
    theta_b : (m,) ndarray or None, rad
    rate : (m,) ndarray or None, rad/s
    v_start, v_end : (m,) ndarray or None, rad/s
        End speeds of a blend (None: zero).
    a_start, a_end : (m,) ndarray or None, rad/s^2
        End accelerations of a blend (None: zero).
    from_previous : bool
    auto : AutoSpec or None
    spline : callable or None
        ``spline(t)`` -> (n, m) rad, ``spline.derivative(k)`` its k-th derivative
        (scipy ``BSpline``/``PPoly``), for kind ``"spline"``.
    """

    kind: str
    theta_a: np.ndarray | None
    theta_b: np.ndarray | None = None
    rate: np.ndarray | None = None
    v_start: np.ndarray | None = None
    v_end: np.ndarray | None = None
    from_previous: bool = False
    a_start: np.ndarray | None = None
    a_end: np.ndarray | None = None
    auto: AutoSpec | None = None
    spline: object = None

    @property
    def resolved(self) -> bool:
        """True when the start angles are known."""
        return self.theta_a is not None

    def resolve(self, theta_previous_end) -> "Schedule":
        """This schedule starting at ``theta_previous_end`` (m,) rad (for ``previous``)."""
        from dataclasses import replace

        return replace(self, theta_a=np.array(theta_previous_end, dtype=float))

    def _start(self) -> np.ndarray:
        if self.kind == "auto":
            raise self._unresolved()
        if self.theta_a is None:
            raise ValueError("schedule starts at 'previous' and is not resolved yet")
        return self.theta_a

    def _blend(self, duration: float):
        from scipy.interpolate import BPoly

        m = len(self.theta_a)
        z = np.zeros(m)
        va = z if self.v_start is None else self.v_start
        vb = z if self.v_end is None else self.v_end
        aa = z if self.a_start is None else self.a_start
        ab = z if self.a_end is None else self.a_end
        y = np.stack([np.stack([self.theta_a, va, aa], axis=1),
                      np.stack([self.theta_b, vb, ab], axis=1)], axis=1)
        # y[j, end, order]: one quintic per joint through value, speed and acceleration
        return [BPoly.from_derivatives([0.0, duration], y[j]) for j in range(m)]

    def retimed(self, law, duration: float) -> "Schedule":
        """This schedule (over a reference ``duration``, s) on the clock of a time law.

        Parameters
        ----------
        law : callable
            ``tau = law(t, nu)``: reference time (s) at time t (s), its rate and its
            acceleration (nu = 1, 2), with ``law.duration`` (s).
        duration : float, s
            The reference duration this schedule runs over.

        Returns
        -------
        Schedule
            A ``spline`` schedule: theta(tau(t)) with theta' tau' and
            theta'' tau'^2 + theta' tau'' as its derivatives.
        """
        curve = _RetimedCurve(self, duration, law)
        return Schedule("spline", curve(np.array([0.0]))[0], spline=curve)

    def _unresolved(self):
        return ValueError("an auto positioner schedule must be resolved first "
                          "(sewtwin.sim.coordinate.coordinate_cell)")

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
        if self.kind == "spline":
            return np.asarray(self.spline(np.clip(t, 0.0, duration)), dtype=float)
        raise ValueError(f"unknown schedule kind {self.kind!r}")

    def end(self, duration: float) -> np.ndarray:
        """Joint angles (m,) rad where the schedule ends, after ``duration`` s."""
        if self.kind in ("linear", "blend"):
            return np.array(self.theta_b, dtype=float)   # exactly, not through the polynomial
        return self.at([duration], duration)[0]

    def velocity(self, t, duration: float) -> np.ndarray:
        """Joint velocities (n, m) in rad/s at local times ``t`` (n,) in s."""
        return self.derivative(t, duration, 1)

    def acceleration(self, t, duration: float) -> np.ndarray:
        """Joint accelerations (n, m) in rad/s^2 at local times ``t`` (n,) in s.

        ``linear`` and ``velocity`` are 0 inside the segment (their speed steps at its ends).
        """
        return self.derivative(t, duration, 2)

    def derivative(self, t, duration: float, order: int) -> np.ndarray:
        """``order``-th time derivative (n, m) (rad/s^order) at local times ``t`` (n,) s."""
        theta_a = self._start()
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if order == 0:
            return self.at(t, duration)
        m = len(theta_a)
        zero = np.zeros((len(t), m))
        if self.kind == "hold":
            return zero
        if self.kind == "linear":
            if order > 1:
                return zero
            v = (self.theta_b - theta_a) / duration if duration > 0 else np.zeros(m)
            return np.broadcast_to(v, (len(t), m)).copy()
        if self.kind == "velocity":
            return np.broadcast_to(self.rate, (len(t), m)).copy() if order == 1 else zero
        tc = np.clip(t, 0.0, duration)
        if self.kind == "blend":
            return np.column_stack([p.derivative(order)(tc) for p in self._blend(duration)])
        if self.kind == "spline":
            return np.asarray(self.spline.derivative(order)(tc), dtype=float)
        raise ValueError(f"unknown schedule kind {self.kind!r}")


class _RetimedCurve:
    """theta(tau(t)) of a schedule run on a time law, with its first two derivatives."""

    def __init__(self, sched: Schedule, duration: float, law, order: int = 0) -> None:
        self.sched, self.duration, self.law, self.order = sched, duration, law, order

    def __call__(self, t) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        tau = self.law(t)
        d = [self.sched.derivative(tau, self.duration, k) for k in range(self.order + 1)]
        if self.order == 0:
            return d[0]
        r1 = self.law(t, 1)[:, None]
        if self.order == 1:
            return d[1] * r1
        if self.order == 2:
            return d[2] * r1 ** 2 + d[1] * self.law(t, 2)[:, None]
        raise ValueError(f"Expected a derivative order up to 2, got {self.order}")

    def derivative(self, k: int = 1) -> "_RetimedCurve":
        return _RetimedCurve(self.sched, self.duration, self.law, self.order + k)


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
        Duration; None: from the path length and ``ProcessSpec.transition_speed``. With a
        ``time_law`` it is the duration of the reference transition that the law retimes.
    duration_auto : bool
        ``duration_s: auto``: the shortest duration the limits allow (resolved by
        :mod:`sewtwin.sim.coordinate` into a ``time_law``).
    time_law : callable or None
        ``tau = time_law(t, nu=0)``: the reference transition's local time (s) at local time
        t (s) and its derivatives (``nu`` 1, 2); ``time_law.duration`` the retimed duration
        (s). tau' = 1 at both ends, so the speeds join the seams'.
    """

    name: str
    schedule: Schedule
    lift: float
    via: np.ndarray
    duration: float | None = None
    kind: str = "transition"
    duration_auto: bool = False
    time_law: object = None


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
