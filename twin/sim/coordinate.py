"""Coordinated motion: sewtwin chooses the positioner's motion and the transitions' timing.

A cell's ``positioner: {auto: {...}}`` (or ``--positioner auto``) leaves theta(t) to sewtwin;
``duration_s: auto`` leaves a transition's timing to it. :func:`coordinate_cell` resolves
both and returns an ordinary cell (``spline`` schedules, transition time laws, the arm's IK
start) that :func:`sewtwin.plan.plan_cell` plans like any other. docs/positioner.md has the
cost, the method and the figures that chose it.

Order of work, and why:

1. **Plan the needle on the fabric.** The feed is planned in pbase, so each node's time and
   needle pose ``T_pbase_needle`` do not depend on theta: one plan with every schedule held
   fixes them (and the transitions' lifted paths, timed by their reference durations).
   Whatever theta does, the needle moves at V relative to the fabric, exactly as planned.
2. **Search a grid** of positioner angles per node (dynamic programming, :mod:`._coordgrid`)
   for the start: the arm's cost is far from convex in theta (joint limits, reach, wrist
   flips), so a local optimiser needs a start in the right basin. Skipped when the cell's
   own schedule is a feasible start.
3. **Optimise a spline.** theta(t) of each auto seam is a clamped cubic B-spline in the
   seam's time (C2); transitions blend between their neighbours' states (a quintic through
   theta, theta' and theta'' at both ends: C2 across). The cost (:class:`_Cost`) is
   integrated over the program's nodes; its gradient comes from the arm's Jacobian
   (``dq/dtheta = J^-1 xi_theta``, xi the needle's twist per unit positioner angle) and the
   Jacobian's derivative (for the smallest singular value). Positioner position, speed and
   acceleration limits are linear constraints on the spline's control polygon (its convex
   hull bounds the curve and its derivatives). scipy's SLSQP.
4. **Retime the transitions** whose duration is ``auto``: the arm's and the positioner's
   joint path along the planned transition is fixed, only its timing is free; the shortest
   smooth timing within every joint's speed and acceleration limit comes from
   :func:`sewtwin.sim.timeopt.time_optimal_law`, joining the seams' speeds.
5. **Return the resolved cell**, its report (cost terms, margins, singular values, timings)
   and the arm's start (the optimiser's first node: the twin follows the same IK branch).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
from scipy import sparse
from scipy.interpolate import CubicSpline
from scipy.optimize import minimize
from threadpoolctl import threadpool_limits

from sewtwin.cell import AutoSpec, Cell, Schedule, SewSegment, TransitionSegment
from sewtwin.errors import PlanningError, ReachabilityError
from sewtwin.positioner import forward_kinematics, joint_frames
from sewtwin.sim._coordmodel import KNOT_SPACING_S, ThetaModel
from sewtwin.transforms import invert_transform

__all__ = ["coordinate_cell", "Coordination", "make_auto", "needs_coordination",
           "apply_positioner_option", "summary_lines",
           "DEFAULT_ARM_ACCELERATION", "KNOT_SPACING_S", "SPEED_REF", "ACCEL_REF",
           "NORMAL_REF_RAD", "singularity_cost"]

#: Arm joint acceleration limit (rad/s^2) for retimed transitions when the cell gives none
#: (``arm.max_acceleration_rad_per_s2``): a cobot controller's default joint acceleration
#: (Universal Robots' movej, 1.4 rad/s^2). A sewing head with fabric under it gains little
#: from its arm's hardware limit: on the hat the transition takes 2.1 s at 1.4 rad/s^2
#: (bound by the positioner as much as the arm) against 1.64 s at 5 rad/s^2.
DEFAULT_ARM_ACCELERATION = 1.4
#: Cost scales (docs/positioner.md): a joint speed of SPEED_REF costs 1 per second, and so
#: do an acceleration of ACCEL_REF and the fabric normal NORMAL_REF_RAD outside its cone.
SPEED_REF = 1.0
ACCEL_REF = 1.0
NORMAL_REF_RAD = 0.1
#: With ``prefer_normal`` the optimiser first holds the cone as a constraint at its nodes,
#: this far inside it (rad) so that the nodes between them stay inside too; where no motion
#: it finds can, the cone is the soft ``normal`` term alone.
CONE_ROOM_RAD = math.radians(0.5)
#: An IK step this large (rad) between two cost evaluations at one node is a branch change.
_BRANCH_JUMP = 1.0
#: An IK batch solved from interpolated joints that lands this far (rad) from them has left
#: their branch somewhere (:func:`_solve_near`).
_GUESS_JUMP = 0.3
#: SLSQP iterations on the posture cost (it converges in 55-60 on the example cells; at 30
#: the hat's and the tilt-rotate cell's cycle, margin and sigma are within 0.3 % of the
#: converged run's after the lift, at half the time: bench/bench_coordinate.py).
COST_ITERATIONS = 30
#: The grid search and the posture optimiser run on every THIN_STRIDE-th node (:func:`_thin`).
THIN_STRIDE = 2


def arm_acceleration_limits(cell: Cell, k: int) -> np.ndarray:
    """The arm's joint acceleration limits (k,) rad/s^2 for retimed transitions:
    ``arm.max_acceleration_rad_per_s2`` (one for every joint or one per joint), else
    :data:`DEFAULT_ARM_ACCELERATION`.

    Raises
    ------
    PlanningError
        The cell gives neither 1 nor k values.
    """
    a = cell.arm.max_acceleration
    if a is None:
        return np.full(k, DEFAULT_ARM_ACCELERATION)
    a = np.asarray(a, float).ravel()
    if len(a) not in (1, k):
        raise PlanningError(f"expected 1 or {k} arm acceleration limits, got {len(a)}",
                            file=cell.path, field="arm.max_acceleration_rad_per_s2")
    return np.broadcast_to(a, (k,)).copy()


def singularity_cost(sigma, sigma_best):
    """The singularity term per second and its derivative in sigma.

    ``(sigma_best / sigma - 1)^2``: zero in the arm's best posture, about the relative
    shortfall squared near it, and growing as ``1/sigma^2`` towards a singularity, so the
    worst nodes weigh most.

    Parameters
    ----------
    sigma : (N,) array_like
        Smallest singular values of the arm's Jacobian.
    sigma_best : float
        The largest the arm reaches anywhere (:meth:`BatchArm.best_sigma`).

    Returns
    -------
    cost, dcost_dsigma : (N,) ndarray
    """
    sigma = np.maximum(np.asarray(sigma, float), 1e-12)
    r = sigma_best / sigma
    return (r - 1.0) ** 2, -2.0 * (r - 1.0) * r / sigma


@dataclass
class Coordination:
    """A resolved cell and what the optimiser did.

    Attributes
    ----------
    cell : Cell
        Every ``auto`` schedule replaced by a ``spline`` (seams) or ``blend`` (transitions),
        every ``duration_s: auto`` by a time law, ``arm.home`` by the optimiser's first node.
    report : dict
        JSON-ready: per segment what was chosen, the cost before and after, the smallest
        joint-limit margin and singular value over the program, timings (s).
    paths : dict
        Per retimed transition (segment index): ``(path, S, vmax, amax)``, the joint path
        ``path(s, nu)`` over reference time [0, S] and the limits its timing respected (for
        benches comparing timings).
    """

    cell: Cell
    report: dict = field(default_factory=dict)
    paths: dict = field(default_factory=dict)


def needs_coordination(cell: Cell) -> bool:
    """True when a segment's positioner is ``auto`` or a transition's duration is."""
    return any(s.schedule.kind == "auto" or getattr(s, "duration_auto", False)
               for s in cell.segments)


def make_auto(cell: Cell) -> Cell:
    """``--positioner auto``: every segment's positioner ``auto``, every transition timed
    ``auto``; a segment's own auto options are kept.

    Parameters
    ----------
    cell : Cell

    Returns
    -------
    Cell
    """
    segs = []
    for s in cell.segments:
        sched = s.schedule if s.schedule.kind == "auto" else Schedule("auto", None,
                                                                      auto=AutoSpec())
        s = replace(s, schedule=sched)
        if isinstance(s, TransitionSegment):
            s = replace(s, duration_auto=True, time_law=None)
        segs.append(s)
    return replace(cell, segments=tuple(segs))


def apply_positioner_option(cell: Cell, option: str | None, progress=None,
                            transition_budget_s: float | None = None):
    """What ``--positioner`` and ``--transition-budget`` do in the commands: resolve the
    cell's auto parts.

    Parameters
    ----------
    cell : Cell
    option : {"cell", "auto", "max-min"} or None
        ``auto``: choose the positioner everywhere (:func:`make_auto`); ``max-min``: the same,
        first maximising the worst-case distance to singularities while sewing (the grid
        search's max-min pass, then the cost with every sewing node kept within 95 % of
        it); ``cell`` or None: only what the cell file marks ``auto``.
    progress : callable(str), optional
    transition_budget_s : float, optional, s
        With ``auto`` or ``max-min``: the start is the grid search, whose positioner steps
        in every retimed transition are limited to what this many seconds allow
        (:func:`coordinate_cell`).

    Returns
    -------
    cell : Cell
        Resolved (unchanged when nothing is auto).
    report : dict or None
        :attr:`Coordination.report`, None when nothing was resolved.

    Raises
    ------
    ValueError
        ``transition_budget_s`` without ``auto`` or ``max-min`` (the commands check their
        options first: :func:`sewtwin.commands.positioner_choice`).
    """
    every = option in ("auto", "max-min")
    if transition_budget_s is not None and not every:
        raise ValueError(f"Expected a transition budget with option 'auto' or 'max-min', "
                         f"got {option!r}")
    if not every and not needs_coordination(cell):
        return cell, None
    from sewtwin.plan_checks import located

    start = "max-min" if option == "max-min" else "auto"
    if transition_budget_s is not None and start == "auto":
        start = "grid"
    with located(cell):                # an error naming a segment gets its line
        co = coordinate_cell(cell, every_segment=every, progress=progress, start=start,
                             transition_budget_s=transition_budget_s)
    return co.cell, co.report


def summary_lines(report: dict) -> list[str]:
    """Human-readable lines of a coordination report (the commands print them)."""
    if not report:
        return []
    out = []
    before, after = report.get("cost_before"), report.get("cost_after")
    opt = report.get("optimiser", {})
    if after:
        out.append(f"positioner  auto: cost {before['total']:.3f} -> {after['total']:.3f} "
                   f"(start: {report.get('start')}; SLSQP {opt.get('iterations')} iterations, "
                   f"{report['timings_s']['total']:.2f} s)")
        out.append(f"            limit margin {before['margin']:.3f} -> {after['margin']:.3f} rad, "
                   f"sigma_min sewing {before['sigma_min_sewing']:.3f} -> "
                   f"{after['sigma_min_sewing']:.3f}")
        held = opt.get("normal_cone_held")
        if held is not None:
            out.append(f"            fabric normal {after['normal_max_deg']:.2f} deg at most from "
                       f"prefer_normal at the optimiser's nodes ("
                       + ("cone held as a constraint)" if held else
                          "no motion found within the cone: soft term only)"))
    lift = report.get("lift") or {}
    if "sigma_after" in lift:
        out.append(f"            worst posture lifted: sigma_min sewing "
                   f"{lift['sigma_before']:.3f} -> {lift['sigma_after']:.3f} "
                   f"({'kept' if lift.get('kept') else 'not kept'}"
                   f"{': ' + lift['reason'] if 'reason' in lift else ''})")
    for tr in report.get("transitions", []):
        out.append(f"transition  {tr['name']}: {tr['reference_duration_s']:.3f} s -> "
                   f"{tr['duration_s']:.3f} s (shortest within the limits; bound by "
                   f"{tr['binding']})")
        if "sampled_ratio" in tr:
            out.append(f"            the spline through its samples reaches "
                       f"{tr['sampled_ratio']:.3f} of a joint limit (no timing holds it there)")
    return out


# --------------------------------------------------------------------------- program
@dataclass
class _Program:
    """The program's nodes with the needle on the fabric fixed (step 1).

    Without time laws every transition runs at its reference timing and ``local`` is the
    node's time in its segment. With the laws of retimed transitions kept (``laws``), a
    transition's nodes sit at its law's times and ``local`` is the *reference* time
    ``tau(t)`` there, the clock its positioner schedule runs on; ``rate`` and ``rate_d`` are
    ``dtau/dt`` and ``d2tau/dt2`` (1 and 0 elsewhere) for the chain rule.
    """

    t: np.ndarray                   # (N,) s, global
    seg: np.ndarray                 # (N,) segment index
    local: np.ndarray               # (N,) s, the segment's schedule clock (reference)
    T_pbase_needle: np.ndarray      # (N, 4, 4)
    n_pbase: np.ndarray             # (N, 3) outward fabric normal at the needle
    sewing: np.ndarray              # (N,) bool
    durations: list                 # per segment, s: what its schedule runs over (reference)
    plan: object                    # the placeholder Plan
    weights: np.ndarray             # (N,) s, trapezoid weights of the time integral
    rate: np.ndarray = None         # (N,) dtau/dt
    rate_d: np.ndarray = None       # (N,) d2tau/dt2, 1/s
    clock: list = None              # per segment, s: its duration on the program's clock


def _placeholder(cell: Cell, laws: bool = False) -> Cell:
    """The cell with every schedule held at zero and auto durations at their reference
    (their time laws kept with ``laws``)."""
    zero = np.zeros(cell.positioner.n_joints)
    segs = []
    for s in cell.segments:
        s = replace(s, schedule=Schedule("hold", zero))
        if isinstance(s, TransitionSegment):
            s = replace(s, duration_auto=False,
                        time_law=s.time_law if laws else None)
        segs.append(s)
    return replace(cell, segments=tuple(segs))


def _program(cell: Cell, laws: bool = False) -> _Program:
    from sewtwin.plan import make_plan

    plan = make_plan(_placeholder(cell, laws))
    traj = plan.trajectory
    pos = cell.positioner
    zero = np.zeros((1, pos.n_joints))
    T_world_pbase0 = cell.T_world_temp @ forward_kinematics(pos.dh, zero, pos.T_last_pbase)[0]
    T_pn = invert_transform(T_world_pbase0) @ traj.T_world_needle
    index = {s.name: i for i, s in enumerate(cell.segments)}
    seg = np.array([index[str(n)] for n in traj.segment])
    clock = [sp.duration for sp in plan.segments]
    durations = list(clock)
    starts = np.concatenate([[0.0], np.cumsum(clock)[:-1]])
    local = traj.t - starts[seg]
    rate, rate_d = np.ones(len(traj.t)), np.zeros(len(traj.t))
    for i, sp in enumerate(plan.segments):
        law = cell.segments[i].time_law if laws and sp.kind == "transition" else None
        if law is None:
            continue
        idx = seg == i
        durations[i] = sp.path.duration
        rate[idx], rate_d[idx] = law(local[idx], 1), law(local[idx], 2)
        local[idx] = law(local[idx])
    w = np.zeros(len(traj.t))
    dt = np.diff(traj.t)
    w[:-1] += dt / 2
    w[1:] += dt / 2
    return _Program(t=traj.t, seg=seg, local=local, T_pbase_needle=T_pn,
                    n_pbase=-T_pn[:, :3, 2], sewing=traj.sewing, durations=durations,
                    plan=plan, weights=w, rate=rate, rate_d=rate_d, clock=clock)


def _thin_index(prog: _Program, stride: int) -> np.ndarray:
    """Indices of the nodes :func:`_thin` keeps (every ``stride``-th, every segment's ends)."""
    keep = np.zeros(len(prog.t), bool)
    keep[::stride] = True
    edge = np.flatnonzero(np.diff(prog.seg))
    keep[edge] = keep[edge + 1] = True
    keep[[0, -1]] = True
    return np.flatnonzero(keep)


def _thin(prog: _Program, stride: int) -> _Program:
    """The program on every ``stride``-th node (and every segment's first and last): what
    the grid search and the posture optimiser evaluate. theta is a spline with knots 0.5-1 s
    apart and the arm's posture changes smoothly, so nodes 0.2 s apart cost the same to a
    few per mille at half the IK work; everything after the optimiser (the retiming, the
    lift, the twin) runs on every node."""
    if stride <= 1:
        return prog
    idx = _thin_index(prog, stride)
    t = prog.t[idx]
    w = np.zeros(len(t))
    w[:-1] += np.diff(t) / 2
    w[1:] += np.diff(t) / 2
    return replace(prog, t=t, seg=prog.seg[idx], local=prog.local[idx],
                   T_pbase_needle=prog.T_pbase_needle[idx], n_pbase=prog.n_pbase[idx],
                   sewing=prog.sewing[idx], weights=w,
                   rate=None if prog.rate is None else prog.rate[idx],
                   rate_d=None if prog.rate_d is None else prog.rate_d[idx])


def _densify(arm, cell, prog_thin, prog, model, c, q_thin) -> np.ndarray:
    """The arm's joints (N, k) at every node of ``prog`` from the optimiser's at the thinned
    nodes: interpolated, then solved at the full program's targets (one batch; node by node
    where the batch loses a node)."""
    if len(prog_thin.t) == len(prog.t):
        return q_thin
    theta = model.theta(c)
    T = _needle_targets(cell, prog, theta)
    Q = _solve_near(arm, T, CubicSpline(prog_thin.t, q_thin, axis=0)(prog.t))
    if Q is not None:
        return Q
    Q, solved = _follow(arm, T, q_thin[0])
    if solved < len(T):
        raise ReachabilityError(f"the chosen positioner motion loses the arm at node {solved} "
                                f"(segment '{cell.segments[prog.seg[solved]].name}')",
                                file=cell.path, field=f"segments[{prog.seg[solved]}]")
    return Q


# --------------------------------------------------------------------------- cost
@dataclass
class _Terms:
    total: float
    limits: float
    singularity: float
    speed: float
    acceleration: float
    normal: float
    cycle: float
    margin: float
    sigma_min_sewing: float
    normal_max_deg: float
    transition_estimate_s: list


def _needle_targets(cell: Cell, prog: _Program, theta: np.ndarray) -> np.ndarray:
    """``T_world_needle`` (N, 4, 4) at every node for positioner angles theta (N, m)."""
    pos = cell.positioner
    T_wp = cell.T_world_temp @ forward_kinematics(pos.dh, theta, pos.T_last_pbase)
    return T_wp @ prog.T_pbase_needle


class _Cost:
    """The posture cost of a positioner motion and its gradient (docs/positioner.md)."""

    def __init__(self, cell: Cell, prog: _Program, model: ThetaModel, arm) -> None:
        self.cell, self.prog, self.model, self.arm = cell, prog, model, arm
        N = len(prog.t)
        self.w = prog.weights
        specs = []
        for i in prog.seg:
            s = cell.segments[i].schedule
            specs.append(s.auto if s.kind == "auto" and s.auto is not None else AutoSpec())
        self.margin0 = np.array([sp.margin_rad for sp in specs])
        keys = ("limits", "singularity", "speed", "acceleration", "normal", "cycle")
        self.wt = {k: np.array([sp.weights[k] for sp in specs]) for k in keys}
        prefer = np.array([sp.prefer_normal if sp.prefer_normal is not None else np.zeros(3)
                           for sp in specs])
        self.prefer = np.where(prog.sewing[:, None], prefer, 0.0)
        self.has_prefer = np.linalg.norm(self.prefer, axis=1) > 0
        self.cone = np.radians([sp.cone_deg for sp in specs])
        self.D1, self.D2 = _difference_matrices(prog.t)
        self.q: np.ndarray | None = None     # IK warm starts (the last good evaluation)
        self.evaluations = 0
        self.failures = 0
        self.finite_lo = np.isfinite(arm.lower)
        self.finite_hi = np.isfinite(arm.upper)
        self.sigma_best = arm.best_sigma()
        # retimed transitions: their estimated duration is a cost (the cycle time)
        pos = cell.positioner
        self.v_all = np.concatenate([arm.velocity, pos.max_velocity])
        self.a_all = np.concatenate([arm_acceleration_limits(cell, arm.n),
                                     pos.acceleration_limits])
        self.retimed = []
        for i, s in enumerate(cell.segments):
            if isinstance(s, TransitionSegment) and s.duration_auto:
                idx = np.flatnonzero(prog.seg == i)
                idx = np.concatenate([idx[:1] - 1, idx, idx[-1:] + 1])   # the seam ends too
                w_c = s.schedule.auto.weights["cycle"] if s.schedule.kind == "auto" and \
                    s.schedule.auto is not None else AutoSpec().weights["cycle"]
                self.retimed.append((idx, w_c))

    # -------------------------------------------------------------- kinematics
    def targets(self, theta: np.ndarray) -> np.ndarray:
        return _needle_targets(self.cell, self.prog, theta)

    def twists(self, theta: np.ndarray, p_needle: np.ndarray) -> np.ndarray:
        """Needle twist per unit positioner angle, world, (N, 6, m)."""
        pos = self.cell.positioner
        m = pos.n_joints
        F = joint_frames(pos.dh, theta, pos.T_last_pbase)
        R_wt, p_wt = self.cell.T_world_temp[:3, :3], self.cell.T_world_temp[:3, 3]
        z = F[:, :m, :3, 2] @ R_wt.T
        o = F[:, :m, :3, 3] @ R_wt.T + p_wt
        X = np.empty((len(theta), 6, m))
        X[:, :3, :] = np.swapaxes(np.cross(z, p_needle[:, None, :] - o), 1, 2)
        X[:, 3:, :] = np.swapaxes(z, 1, 2)
        return X

    def solve(self, theta: np.ndarray):
        """IK at every node from the last accepted joints: (q, good, (J, T, z))."""
        T = self.targets(theta)
        q, ok, _, jac = self.arm.solve(T, self.q, max_iter=25, tol_pos=1e-9, tol_rot=1e-9,
                                       with_jacobian=True)
        good = bool(ok.all()) and float(np.abs(q - self.q).max()) < _BRANCH_JUMP
        return q, good, jac

    # -------------------------------------------------------------- the cost
    def terms(self, q: np.ndarray, theta: np.ndarray, *, gradient: bool, jac=None):
        arm, w = self.arm, self.w
        N, k = q.shape
        gq = np.zeros((N, k))
        gth = np.zeros_like(theta)
        # joint limits: a hinge, zero beyond the margin, quadratic inside it
        m0 = self.margin0[:, None]
        lo = np.where(self.finite_lo, q - arm.lower, np.inf)
        hi = np.where(self.finite_hi, arm.upper - q, np.inf)
        h_lo, h_hi = np.maximum(0.0, 1.0 - lo / m0), np.maximum(0.0, 1.0 - hi / m0)
        wl = (w * self.wt["limits"])[:, None]
        c_lim = float(np.sum(wl * (h_lo ** 2 + h_hi ** 2)))
        gq += wl * (-2.0 * h_lo / m0 + 2.0 * h_hi / m0)
        # singularity: against the arm's best smallest singular value
        if gradient:
            sigma, dsig = arm.sigma_min(q, gradient=True, jac=jac)
        else:
            sigma = arm.sigma_min(q, jac=jac)
        self._sigma, self._dsig = sigma, (dsig if gradient else None)
        ws = w * self.wt["singularity"]
        f, df = singularity_cost(sigma, self.sigma_best)
        c_sing = float(np.sum(ws * f))
        if gradient:
            gq += (ws * df)[:, None] * dsig
        # joint speeds and accelerations (finite differences over the node times)
        qd, qdd = self.D1 @ q, self.D2 @ q
        wv = (w * self.wt["speed"])[:, None] / SPEED_REF ** 2
        wa = (w * self.wt["acceleration"])[:, None] / ACCEL_REF ** 2
        c_v = float(np.sum(wv * qd ** 2))
        c_a = float(np.sum(wa * qdd ** 2))
        gq += self.D1.T @ (2.0 * wv * qd) + self.D2.T @ (2.0 * wa * qdd)
        # fabric normal within a cone of the preferred direction
        c_n, n_max = 0.0, 0.0
        if self.has_prefer.any():
            c_n, n_max, g = self._normal(theta, gradient)
            gth += g
        c_t, t_est = self._cycle(q, theta, gq, gth)
        total = c_lim + c_sing + c_v + c_a + c_n + c_t
        margin = float(np.min(np.minimum(lo, hi)))
        sew = self.prog.sewing
        terms = _Terms(total, c_lim, c_sing, c_v, c_a, c_n, c_t, margin,
                       float(sigma[sew].min()) if sew.any() else float(sigma.min()), n_max,
                       t_est)
        return terms, gq, gth

    def _cycle(self, q, theta, gq, gth, p: float = 8.0, eps: float = 1e-4):
        """Estimated duration of each retimed transition; adds its gradient to gq, gth in
        place.

        Per joint, its path length L over the transition moved at its speed and
        acceleration limits, ``T_j = sqrt((L/v)^2 + 4 L/a)`` (s): ``2 sqrt(L/a)`` for a
        short move that never reaches full speed, about ``L/v`` for a long one; the
        transition's estimate is the p-norm over the joints (a smooth maximum)."""
        total, times = 0.0, []
        k = q.shape[1]
        v, acc = self.v_all, self.a_all
        for idx, w_c in self.retimed:
            X = np.column_stack([q[idx], theta[idx]])
            d = np.diff(X, axis=0)
            a = np.sqrt(d ** 2 + eps ** 2)                   # smooth |d|
            L = a.sum(axis=0)                                # (k + m,) rad
            Tj = np.sqrt((L / v) ** 2 + 4.0 * L / acc)
            T = float(np.sum(Tj ** p) ** (1.0 / p))
            total += w_c * T
            times.append(T)
            dT_dL = (Tj / T) ** (p - 1) * (L / v ** 2 + 2.0 / acc) / Tj
            g = dT_dL[None, :] * d / a                       # d T / d (X[i+1] - X[i])
            gX = np.zeros_like(X)
            gX[1:] += g
            gX[:-1] -= g
            gq[idx] += w_c * gX[:, :k]
            gth[idx] += w_c * gX[:, k:]
        return total, times

    def _normal(self, theta, gradient):
        pos = self.cell.positioner
        idx = np.flatnonzero(self.has_prefer)
        T_wp = self.cell.T_world_temp @ forward_kinematics(pos.dh, theta[idx], pos.T_last_pbase)
        n = np.einsum("nij,nj->ni", T_wp[:, :3, :3], self.prog.n_pbase[idx])
        p = self.prefer[idx]
        cosa = np.clip(np.sum(n * p, axis=1), -1.0, 1.0)
        alpha = np.arccos(cosa)
        over = np.maximum(0.0, alpha - self.cone[idx]) / NORMAL_REF_RAD
        wn = self.w[idx] * self.wt["normal"][idx]
        cost = float(np.sum(wn * over ** 2))
        g = np.zeros_like(theta)
        if gradient and np.any(over > 0):
            X = self.twists(theta[idx], T_wp[:, :3, 3])      # axes in rows 3-5
            z = np.swapaxes(X[:, 3:, :], 1, 2)               # (n, m, 3)
            dn = np.cross(z, n[:, None, :])                  # dn/dtheta_j = z_j x n
            sin_a = np.maximum(np.sin(alpha), 1e-9)
            dalpha = -np.einsum("nmk,nk->nm", dn, p) / sin_a[:, None]
            g[idx] = (wn * 2.0 * over / NORMAL_REF_RAD)[:, None] * dalpha
        return cost, float(np.degrees(alpha.max())), g

    def __call__(self, c: np.ndarray):
        """Cost and gradient at coefficients c (the function SLSQP minimises)."""
        out = self.evaluate(c)
        return out[0], out[1]

    def cone_constraint(self, c: np.ndarray):
        """``cone - room - alpha`` at the sewing nodes with a preferred normal (n,) and its
        Jacobian (n, n_c): alpha the fabric normal's angle from ``prefer_normal`` (rad).
        theta alone sets it (the needle's pbase normal is fixed), so no IK is needed."""
        pos = self.cell.positioner
        idx = np.flatnonzero(self.has_prefer)
        theta = self.model.theta(c)
        T_wp = self.cell.T_world_temp @ forward_kinematics(pos.dh, theta[idx], pos.T_last_pbase)
        n = np.einsum("nij,nj->ni", T_wp[:, :3, :3], self.prog.n_pbase[idx])
        p = self.prefer[idx]
        alpha = np.arccos(np.clip(np.sum(n * p, axis=1), -1.0, 1.0))
        X = self.twists(theta[idx], T_wp[:, :3, 3])
        z = np.swapaxes(X[:, 3:, :], 1, 2)                   # (n, m, 3) joint axes
        dn = np.cross(z, n[:, None, :])                      # dn/dtheta_j = z_j x n
        dalpha = -np.einsum("nmk,nk->nm", dn, p) / np.maximum(np.sin(alpha), 1e-9)[:, None]
        jac = np.einsum("nm,nmc->nc", dalpha, self.model.M[idx])
        return self.cone[idx] - CONE_ROOM_RAD - alpha, -jac

    def sigma_constraint(self, c: np.ndarray, floor: float):
        """``sigma_i - floor`` at the sewing nodes (n_sew,) and its Jacobian (n_sew, n_c)."""
        _, _, sig, dsig = self.evaluate(c)
        return sig - floor, dsig

    def evaluate(self, c: np.ndarray):
        """(cost, gradient, sigma at sewing nodes, its Jacobian), cached for the last c."""
        key = c.tobytes()
        if getattr(self, "_key", None) == key:
            return self._out
        self.evaluations += 1
        theta = self.model.theta(c)
        q, good, (J, T, z) = self.solve(theta)
        sew = self.prog.sewing
        if not good:
            self.failures += 1
            # out of reach or a branch change: steer the line search back
            d = c - self._c_last
            out = (1e6 + 1e3 * float(d @ d), 2e3 * d, np.full(int(sew.sum()), -1.0),
                   np.zeros((int(sew.sum()), len(c))))
        else:
            terms, gq, gth = self.terms(q, theta, gradient=True, jac=(J, z))
            self.q, self._c_last, self.last = q, c.copy(), terms
            X = self.twists(theta, T[:, :3, 3])
            G = np.linalg.solve(J, X) if J.shape[2] == 6 else np.linalg.pinv(J) @ X
            self.G = G                       # dq/dtheta (N, k, m) at the accepted point
            gth = gth + np.einsum("nkm,nk->nm", G, gq)
            grad = np.einsum("nmc,nm->c", self.model.M, gth)
            dsig = np.einsum("nk,nkm,nmc->nc", self._dsig[sew], G[sew], self.model.M[sew])
            out = (terms.total, grad, self._sigma[sew], dsig)
        self._key, self._out = key, out
        return out

    def start(self, c: np.ndarray, q: np.ndarray) -> _Terms:
        """Set the warm start (joints (N, k) at coefficients c) and return its terms."""
        self.q, self._c_last = q.copy(), c.copy()
        theta = self.model.theta(c)
        self.last = self.terms(q, theta, gradient=False)[0]
        return self.last


def _cone_overshoot(cell: Cell, prog: _Program, theta: np.ndarray) -> float:
    """Largest angle (rad) by which the fabric normal leaves its ``prefer_normal`` cone at
    the sewing nodes of auto seams (<= 0: inside everywhere; -inf: no cone)."""
    pos = cell.positioner
    worst = -np.inf
    for i, s in enumerate(cell.segments):
        spec = s.schedule.auto if s.schedule.kind == "auto" else None
        if spec is None or spec.prefer_normal is None:
            continue
        idx = np.flatnonzero((prog.seg == i) & prog.sewing)
        T_wp = cell.T_world_temp @ forward_kinematics(pos.dh, theta[idx], pos.T_last_pbase)
        n = np.einsum("nij,nj->ni", T_wp[:, :3, :3], prog.n_pbase[idx])
        alpha = np.arccos(np.clip(n @ spec.prefer_normal, -1.0, 1.0))
        worst = max(worst, float((alpha - math.radians(spec.cone_deg)).max(initial=-np.inf)))
    return worst


def _difference_matrices(t: np.ndarray) -> tuple[sparse.csr_matrix, sparse.csr_matrix]:
    """First and second derivative (N, N) by three-point differences on uneven times."""
    N = len(t)
    D1 = sparse.lil_matrix((N, N))
    D2 = sparse.lil_matrix((N, N))
    for i in range(N):
        a, b = (i - 1, i + 1) if 0 < i < N - 1 else ((0, 1) if i == 0 else (N - 2, N - 1))
        c = i if 0 < i < N - 1 else (1 if i == 0 else N - 2)
        h1, h2 = t[c] - t[c - 1], t[c + 1] - t[c]
        if 0 < i < N - 1:
            D1[i, c - 1] = -h2 / (h1 * (h1 + h2))
            D1[i, c] = (h2 - h1) / (h1 * h2)
            D1[i, c + 1] = h1 / (h2 * (h1 + h2))
        else:
            D1[i, a] = -1.0 / (t[b] - t[a])
            D1[i, b] = 1.0 / (t[b] - t[a])
        D2[i, c - 1] = 2.0 / (h1 * (h1 + h2))
        D2[i, c] = -2.0 / (h1 * h2)
        D2[i, c + 1] = 2.0 / (h2 * (h1 + h2))
    return D1.tocsr(), D2.tocsr()


# --------------------------------------------------------------------------- IK helpers
def _arm(cell: Cell):
    from sewtwin.sim.batchkin import BatchArm
    from sewtwin.sim.chain import read_chain
    from sewtwin.sim.scene import resolve_urdf

    chain = read_chain(resolve_urdf(cell.arm.urdf, cell.path), cell.arm.flange_link)
    return BatchArm(chain, cell.arm.T_world_base, cell.arm.T_flange_needle)


def _follow(arm, T_world_needle: np.ndarray, q_first: np.ndarray,
            stride: int = 4) -> tuple[np.ndarray, int]:
    """IK along the nodes from q_first, on one branch.

    Every ``stride``-th node is solved in turn (each warm-started by the previous two), then
    the nodes between in one batch from the interpolated key nodes; where the batch loses a
    node or jumps branch, node by node instead.

    Returns the joints (N, k) and the number of nodes solved before the first failure.
    """
    N = len(T_world_needle)
    if stride > 1 and N > 2 * stride:
        key = np.unique(np.append(np.arange(0, N, stride), N - 1))
        Qk, solved = _follow_nodes(arm, T_world_needle[key], q_first)
        if solved == len(key):
            Q = _solve_near(arm, T_world_needle, CubicSpline(key, Qk, axis=0)(np.arange(N)))
            if Q is not None and np.abs(np.diff(Q, axis=0)).max() < 0.5:
                return Q, N
    return _follow_nodes(arm, T_world_needle, q_first)


def _solve_near(arm, T_world_needle: np.ndarray, q0: np.ndarray) -> np.ndarray | None:
    """IK of every pose (N, 4, 4) in one batch from the guess ``q0`` (N, k): the joints
    (N, k), or None when a node fails or lands more than ``_GUESS_JUMP`` from its guess."""
    Q, ok, _ = arm.solve(T_world_needle, q0, tol_pos=1e-10, tol_rot=1e-10)
    if ok.all() and np.abs(Q - q0).max() < _GUESS_JUMP:
        return Q
    return None


def _follow_nodes(arm, T_world_needle: np.ndarray, q_first: np.ndarray):
    """IK node by node from q_first, each node warm-started by the previous two."""
    N = len(T_world_needle)
    Q = np.empty((N, arm.n))
    prev = np.asarray(q_first, float)
    for i in range(N):
        q0 = prev if i < 2 else 2 * Q[i - 1] - Q[i - 2]
        q, ok, _ = arm.solve(T_world_needle[i:i + 1], q0[None], tol_pos=1e-10, tol_rot=1e-10)
        if not ok[0] or (i and np.abs(q[0] - Q[i - 1]).max() > 0.5):
            q, ok, _ = arm.solve(T_world_needle[i:i + 1], prev[None], max_iter=200,
                                 max_dq=0.05, damping=1e-4)
            q, ok, _ = arm.solve(T_world_needle[i:i + 1], q, tol_pos=1e-10, tol_rot=1e-10)
            if not ok[0] or (i and np.abs(q[0] - Q[i - 1]).max() > 0.5):
                Q[i:] = Q[i - 1] if i else prev
                return Q, i
        Q[i] = q[0]
        prev = q[0]
    return Q, N


def _first_solution(arm, cell: Cell, T: np.ndarray) -> np.ndarray:
    """IK of one pose from the cell's home (or from spread starts without one)."""
    return _first_solutions(arm, cell, T)[0]


def _first_solutions(arm, cell: Cell, T: np.ndarray) -> list[np.ndarray]:
    """Distinct IK solutions (k,) of one pose within the arm's limits: the home's first
    when it works, then by widest joint-limit margin (from 32 spread starts)."""
    home = cell.arm.home
    starts = [np.asarray(home, float)] if home is not None else []
    lo = np.where(np.isfinite(arm.lower), arm.lower, -np.pi)
    hi = np.where(np.isfinite(arm.upper), arm.upper, np.pi)
    rng = np.random.default_rng(0)                 # fixed: the same cell, the same branch
    starts += [(lo + hi) / 2] + [rng.uniform(lo, hi) for _ in range(31)]
    S = np.array(starts)
    q, ok, _ = arm.solve(np.repeat(T[None], len(S), 0), S, max_iter=300, max_dq=0.1,
                         damping=1e-3, tol_pos=1e-6, tol_rot=1e-6)
    q, ok, _ = arm.solve(np.repeat(T[None], len(S), 0), q, tol_pos=1e-10, tol_rot=1e-10)
    inside = ok & np.all((q >= arm.lower) & (q <= arm.upper), axis=1)
    if not inside.any():
        raise ReachabilityError("the first node of the program is out of the arm's reach "
                                "for the chosen positioner start", file=cell.path,
                                field="arm")
    cand = np.flatnonzero(inside)
    order = list(cand[np.argsort(-arm.margins(q[cand]).min(axis=1), kind="stable")])
    if home is not None and inside[0]:
        order = [0] + [c for c in order if c != 0]
    out: list[np.ndarray] = []
    for c in order:
        if all(np.abs(q[c] - o).max() > 0.1 for o in out):
            out.append(q[c])
    return out


# --------------------------------------------------------------------------- main
def coordinate_cell(cell: Cell, *, every_segment: bool = False, progress=None,
                    start: str = "auto", lift: bool = True,
                    transition_budget_s: float | None = None) -> Coordination:
    """Resolve a cell's ``auto`` positioner schedules and ``auto`` transition durations.

    Parameters
    ----------
    cell : Cell
    every_segment : bool
        ``--positioner auto``: choose the positioner everywhere and time every transition
        (:func:`make_auto`).
    progress : callable(str), optional
        Called with the name of each finished step.
    start : {"auto", "grid", "max-min", "own"}
        The optimiser's start: ``auto`` (``--positioner auto``) the cell's own schedules
        when the arm follows them within its limits (no grid search: the hat's optimum is
        the same from both starts, at half the time), else ``grid``, the grid search's
        cheapest motion; ``max-min`` its cheapest among the motions keeping every sewing stage within 95 %
        of the best worst-case singular value, which the optimiser then keeps as a floor
        (``--positioner max-min``); ``own`` the cell's own schedules (for comparisons).
    lift : bool
        Finally lift the worst sewing posture at the transitions' fixed timing
        (:mod:`._coordlift`).
    transition_budget_s : float, optional
        The grid search limits every retimed transition's positioner steps to what this
        many seconds allow (``bench/bench_pareto.py`` sweeps it).

    Returns
    -------
    Coordination

    When the ``grid`` or ``max-min`` start's motion cannot be timed within the limits, the
    ``auto`` start is used instead and ``report["start"]`` says why.

    Raises
    ------
    ReachabilityError
        No positioner motion on the grid keeps the arm within reach and limits.
    PlanningError, ConfigError
        From planning the needle's path or reading the arm's URDF.
    """
    # hundreds of 3x3 and 6x6 products per call: BLAS threads only spin (on the hat 9.1 s
    # of CPU for 6.9 s of wall with two threads, 5.3 s for 5.8 s with one)
    with threadpool_limits(limits=1, user_api="blas"):
        try:
            return _coordinate(cell, every_segment, progress, start, lift, transition_budget_s)
        except PlanningError as e:
            if start not in ("grid", "max-min"):
                raise
            # the grid's motion can be one no timing keeps within the limits next to the
            # seams' ends (seen on the hat with its positioner ranges widened): the default
            # start is still a motion, and the report says why it was taken
            co = _coordinate(cell, every_segment, progress, "auto", lift, None)
            co.report["start"] = (f"{co.report.get('start', 'auto')} (the {start} start "
                                  f"failed: {e})")
            return co


def _coordinate(cell, every_segment, progress, start, lift, transition_budget_s):
    t0, c0 = time.perf_counter(), time.process_time()
    original = cell
    if every_segment:
        cell = make_auto(cell)
    report: dict = {"timings_s": {}, "cpu_s": {}}

    def stamp(step):
        report["timings_s"][step] = time.perf_counter() - t0
        report["cpu_s"][step] = time.process_time() - c0

    if not needs_coordination(cell):
        return Coordination(cell=cell, report=report)
    tick = (lambda s: None) if progress is None else progress
    prog_full = _program(cell)
    cell = _resolve_previous(cell, prog_full)
    arm = _arm(cell)
    prog = _thin(prog_full, THIN_STRIDE)
    model = ThetaModel(cell, prog)
    stamp("program")
    tick("program")
    if start not in ("auto", "grid", "max-min", "own"):
        raise ValueError(f"Expected start 'auto', 'grid', 'max-min' or 'own', got {start!r}")
    budgets = None if transition_budget_s is None else {
        i: float(transition_budget_s) for i, s in enumerate(cell.segments)
        if isinstance(s, TransitionSegment) and s.duration_auto}
    c, q, floor = _start(cell, original, prog, model, arm, report, start, budgets)
    stamp("start")
    tick("start")
    c, q = _optimise(cell, prog, model, arm, c, q, report, floor)
    model_full = ThetaModel(cell, prog_full)
    q = _densify(arm, cell, prog, prog_full, model_full, c, q)
    prog, model = prog_full, model_full
    stamp("optimise")
    tick("optimise")
    resolved = _resolve(cell, prog, model, c, q)
    paths: dict = {}
    resolved = _retime(resolved, arm, q, model.theta(c), prog, report, paths)
    stamp("retime")
    tick("retime")
    if lift:
        resolved = _lift(cell, resolved, arm, c, q, prog, report, paths)
        stamp("lift")
    stamp("total")
    tick("lift")
    return Coordination(cell=resolved, report=report, paths=paths)


def _lift(cell, resolved, arm, c, q, prog, report, paths) -> Cell:
    """Step 6: the worst sewing posture lifted at the transitions' fixed timing
    (:mod:`._coordlift`), the transitions retimed for the lifted path; the lifted motion is
    kept only when its cycle is no longer (within 0.5 %)."""
    from sewtwin.sim._coordlift import lift_worst_posture

    laws = {i: s.time_law for i, s in enumerate(resolved.segments)
            if isinstance(s, TransitionSegment) and s.time_law is not None
            and s.schedule.kind != "auto"}
    fixed = replace(cell, segments=tuple(
        replace(s, duration_auto=False, time_law=laws.get(i), duration=prog.durations[i])
        if isinstance(s, TransitionSegment) else s for i, s in enumerate(cell.segments)))
    prog2 = _program(fixed, laws=True)
    model2 = ThetaModel(fixed, prog2)
    if model2.n_c != len(c):
        return resolved                       # another layout: nothing to start from
    q2 = _transfer_joints(arm, model2, c, q, prog, prog2)
    if q2 is None:
        report["lift"] = {"skipped": "the arm's joints did not carry over to the timed nodes"}
        return resolved
    v_arm = arm.velocity
    # the limits the retiming kept (raised where the seams' own ends need more)
    a_arm = np.max([arm_acceleration_limits(cell, arm.n)] +
                   [p[3][:arm.n] for p in paths.values()], axis=0)
    margin = min(min(s.schedule.auto.margin_rad if s.schedule.kind == "auto" and
                     s.schedule.auto is not None else AutoSpec().margin_rad
                     for s in cell.segments), float(arm.margins(q2).min()))
    # on the thinned nodes, as the optimiser (the retiming below and the twin check every node)
    prog2t = _thin(prog2, THIN_STRIDE)
    model2t = ThetaModel(fixed, prog2t)
    c2, q2t, info = lift_worst_posture(fixed, prog2t, model2t, arm, c,
                                       q2[_thin_index(prog2, THIN_STRIDE)], v_arm=v_arm,
                                       a_arm=a_arm, margin_floor=max(margin, 1e-3))
    try:
        q2 = _densify(arm, fixed, prog2t, prog2, model2, c2, q2t)
    except ReachabilityError as e:
        info.update(kept=False, reason=str(e))
        report["lift"] = info
        return resolved
    report["lift"] = info
    if info["sigma_after"] <= info["sigma_before"] + 1e-6:
        info["kept"] = False
        return resolved
    if report.get("optimiser", {}).get("normal_cone_held"):
        out = _cone_overshoot(fixed, prog2, model2.theta(c2))
        if out > 0.0:
            # the lift knows the cone only through its cost's tie-breaker
            info.update(kept=False, reason=f"the fabric normal leaves its cone by "
                                           f"{math.degrees(out):.2f} deg")
            return resolved
    before = {tr["name"]: tr["duration_s"] for tr in report.get("transitions", [])}
    rep2: dict = {}
    paths2: dict = {}
    lifted = _resolve(cell, prog2, model2, c2, q2)
    try:
        lifted = _retime(lifted, arm, q2, model2.theta(c2), prog2, rep2, paths2)
    except (PlanningError, ReachabilityError) as e:
        info.update(kept=False, reason=str(e))
        return resolved
    slower = [tr for tr in rep2.get("transitions", [])
              if tr["duration_s"] > before.get(tr["name"], np.inf) * 1.005]
    info["kept"] = not slower
    if slower:
        info["reason"] = "retimed longer: " + ", ".join(
            f"{tr['name']} {tr['duration_s']:.3f} s" for tr in slower)
        return resolved
    # nor may its seams' ends need more of the arm than before: where they do, the
    # transition's limits are raised to match (the tilt-rotate cell's joint 6 to 2.5
    # rad/s^2, a peak past the hand-written schedule's)
    raised = {tr["name"]: tr.get("limits_raised", {}) for tr in report.get("transitions", [])}
    a_arm0 = dict(zip(arm.names, arm_acceleration_limits(cell, arm.n)))
    harder = [(tr["name"], j, a) for tr in rep2.get("transitions", [])
              for j, a in tr.get("limits_raised", {}).items()
              if a > 1.005 * raised.get(tr["name"], {}).get(j, a_arm0.get(j, np.inf))]
    if harder:
        info.update(kept=False, reason="its seams' ends need more acceleration: " + ", ".join(
            f"{j} {a:.3f} rad/s^2 in {n}" for n, j, a in harder))
        return resolved
    report["transitions"] = rep2.get("transitions", [])
    paths.clear()
    paths.update(paths2)
    return lifted


def _transfer_joints(arm, model2, c, q, prog, prog2):
    """The arm's joints at the timed program's nodes (N2, k) from those at the reference
    nodes: seams' nodes are the same, transitions' are interpolated on their reference
    clock and solved again. None when a node loses the arm or changes branch."""
    N2 = len(prog2.t)
    x1 = prog.t.copy()
    x2 = prog2.t.copy()
    # one clock on which both programs agree: seams' own times, transitions' reference
    for p_, x in ((prog, x1), (prog2, x2)):
        start = 0.0
        for i, D in enumerate(p_.durations):
            idx = p_.seg == i
            x[idx] = start + p_.local[idx]
            start += D
    q0 = CubicSpline(x1, q, axis=0)(x2)
    T = _needle_targets(model2.cell, prog2, model2.theta(c))
    Q, ok, _ = arm.solve(T, q0, tol_pos=1e-10, tol_rot=1e-10)
    if not ok.all() or np.abs(Q - q0).max() > _BRANCH_JUMP or len(Q) != N2:
        return None
    return Q


def _resolve_previous(cell: Cell, prog: _Program) -> Cell:
    """Fixed schedules starting at ``previous`` take their predecessor's end."""
    segs = list(cell.segments)
    for i, s in enumerate(segs):
        if not s.schedule.from_previous:
            continue
        prev = segs[i - 1].schedule if i else None
        if prev is None or prev.kind == "auto":
            raise PlanningError("'previous' after an auto segment: give the angles, or make "
                                "this segment auto too", file=cell.path,
                                field=f"segments[{i}].positioner")
        segs[i] = replace(s, schedule=s.schedule.resolve(prev.end(prog.durations[i - 1])))
    return replace(cell, segments=tuple(segs))


def _start(cell, original, prog, model, arm, report, start="auto", budgets=None):
    """A feasible start (coefficients, joints) and the singular-value floor to keep.

    ``auto``: the cell's own schedules when the arm follows them within its limits, else
    ``grid``: the grid search's cheapest motion; ``max-min``: the grid's cheapest among
    those that keep every sewing stage within ``KEEP`` of the best worst case (that floor is
    kept); ``own``: the cell's own schedules."""
    from sewtwin.sim import _coordgrid

    hint = _own_theta(original, prog)
    if model.n_c == 0:
        # nothing auto but transition durations: the cell's own schedule is the motion, and
        # the twin judges the arm's limits along it (no grid search can change it)
        return _own_motion(cell, prog, model, arm, report) + (None,)
    own = _own_start(cell, prog, model, arm, hint) if start in ("own", "auto") else None
    if own is not None:
        report["start"] = "the cell's own schedule"
        return own + (None,)
    if start == "own":
        raise PlanningError("the cell's own positioner schedule gives no feasible start",
                            file=cell.path, field="segments")
    floor_share = _coordgrid.KEEP if start == "max-min" else 0.0
    grid = _coordgrid.grid_search(cell, prog, model, arm, hint, budgets, floor_share)
    report["grid"] = {"bottleneck_sigma": grid.bottleneck, "sigma_floor": grid.sigma_floor}
    c = model.fit(grid.theta)
    T = _needle_targets(cell, prog, model.theta(c))
    Q2, solved = _follow(arm, T, grid.q_first)
    if solved < len(T):
        # the spline through the grid's piecewise-linear path can cut a corner the arm
        # cannot follow: the cell's own schedule, when feasible, is still a start
        own = _own_start(cell, prog, model, arm, hint)
        if own is not None:
            report["start"] = (f"the cell's own schedule (the grid's path, fitted, lost the "
                               f"arm at node {solved})")
            return own + (None,)
        raise ReachabilityError(
            f"no positioner motion found that keeps the arm on its path: after the grid "
            f"search the spline loses the arm at node {solved} (segment "
            f"'{cell.segments[prog.seg[solved]].name}')", file=cell.path,
            field=f"segments[{prog.seg[solved]}]")
    report["start"] = "grid search" + (" (max-min)" if floor_share else "")
    return c, Q2, (grid.sigma_floor if floor_share else None)


def _own_motion(cell, prog, model, arm, report):
    """(no coefficients, joints (N, k)) along the cell's own schedules, the first pose's
    branch that the arm follows farthest."""
    c = np.zeros(0)
    T = _needle_targets(cell, prog, model.theta(c))
    best = None
    for q_first in _first_solutions(arm, cell, T[0])[:8]:
        Q, solved = _follow(arm, T, q_first)
        if best is None or solved > best[1]:
            best = (Q, solved)
        if solved == len(T):
            break
    Q, solved = best
    if solved < len(T):
        i = int(prog.seg[solved])
        raise ReachabilityError(f"the arm cannot follow the cell's own positioner schedule: it "
                                f"loses the needle at node {solved} (segment "
                                f"'{cell.segments[i].name}', {float(prog.local[solved]):.2f} s "
                                f"into it)", file=cell.path, field=f"segments[{i}]")
    report["start"] = "the cell's own schedule (nothing auto but transition durations)"
    return c, Q


def _own_start(cell, prog, model, arm, hint):
    """(coefficients, joints (N, k)) fitted to the cell's own schedule ``hint`` (N, m) when
    the arm follows it within its limits, else None."""
    if hint is None:
        return None
    c = model.fit(hint)
    if not _within_positioner_limits(cell, model, c):
        # a hand-written schedule past the positioner's range or speed (e.g. a brim turned
        # further than a narrower range allows) is no start: SLSQP needs a feasible one
        return None
    T = _needle_targets(cell, prog, model.theta(c))
    try:
        firsts = _first_solutions(arm, cell, T[0])
    except ReachabilityError:
        return None
    # with a home its branch only (the twin follows it); without, every distinct branch of
    # the first pose in turn, as the twin's IK tries them (a redundant arm's widest-margin
    # start can wander out of range where another does not)
    for q_first in firsts[:1] if cell.arm.home is not None else firsts[:8]:
        Q, solved = _follow(arm, T, q_first)
        if solved == len(T) and np.all((Q >= arm.lower) & (Q <= arm.upper)):
            return c, Q
    return None


def _within_positioner_limits(cell, model, c, tol: float = 1e-6) -> bool:
    """Whether coefficients c keep the optimiser's linear constraints (the positioner's
    range, speed and acceleration on the control polygons, the joins)."""
    retimed = {i for i, s in enumerate(cell.segments)
               if isinstance(s, TransitionSegment) and s.duration_auto}
    (A, a), (E, e), bounds = model.linear_constraints(retimed)
    lo = np.array([-np.inf if b[0] is None else b[0] for b in bounds])
    hi = np.array([np.inf if b[1] is None else b[1] for b in bounds])
    return bool(np.all(c >= lo - tol) and np.all(c <= hi + tol)
                and (not len(A) or np.min(A @ c + a) >= -tol)
                and (not len(E) or np.max(np.abs(E @ c + e)) <= tol))


def _own_theta(cell: Cell, prog: _Program) -> np.ndarray | None:
    """theta (N, m) at every node from the cell's hand-written schedules (None when a
    segment has none): the planner's own schedules on the program's clock (the nodes do not
    depend on theta)."""
    from sewtwin.plan import resolve_schedules

    if any(s.schedule.kind == "auto" for s in cell.segments):
        return None
    fixed = replace(cell, segments=tuple(
        replace(s, duration_auto=False, time_law=None) if isinstance(s, TransitionSegment)
        else s for s in cell.segments))
    try:
        scheds = resolve_schedules(fixed, prog.durations)
    except PlanningError:
        return None
    theta = np.empty((len(prog.t), cell.positioner.n_joints))
    for i, sched in enumerate(scheds):
        idx = prog.seg == i
        theta[idx] = sched.at(prog.local[idx], prog.durations[i])
    return theta


def _optimise(cell, prog, model, arm, c0, q0, report, sigma_floor=None):
    """SLSQP from a feasible start; with a singular-value floor that it cannot keep, again
    without it."""
    if model.n_c == 0:
        # no auto segment (only `duration_s: auto` transitions): nothing to optimise
        report["optimiser"] = {"method": "none", "variables": 0}
        return c0, q0
    floors = [] if sigma_floor is None else [sigma_floor]
    cones = [True, False] if _Cost(cell, prog, model, arm).has_prefer.any() else [False]
    for floor, cone in ((f, k) for f in floors + [None] for k in cones):
        out = _slsqp(cell, prog, model, arm, c0, q0, floor, cone)
        if out is not None:
            break
    else:
        raise PlanningError("the coordinated-motion optimiser found no feasible motion: no "
                            "step from its start kept the positioner within its limits and "
                            "the arm on its path", file=cell.path, field="segments")
    c, q, res, cost, before, after = out
    report["optimiser"] = {"method": "SLSQP", "iterations": int(res.nit),
                           "sigma_floor": floor,
                           "normal_cone_held": cone if cones[0] else None,
                           "evaluations": cost.evaluations,
                           "ik_failures": cost.failures, "message": str(res.message),
                           "variables": int(model.n_c)}
    report["cost_before"] = before.__dict__
    report["cost_after"] = after.__dict__
    return c, q


def _slsqp(cell, prog, model, arm, c0, q0, sigma_floor, cone=False):
    """One SLSQP run (with ``cone``: the preferred normal's cone held at the sewing nodes);
    None when no evaluated point met every constraint."""
    cost = _Cost(cell, prog, model, arm)
    before = cost.start(c0, q0)
    retimed = {i for i, s in enumerate(cell.segments)
               if isinstance(s, TransitionSegment) and s.duration_auto}
    (A, a), (E, e), bounds = model.linear_constraints(retimed)
    cons = []
    if len(A):
        cons.append({"type": "ineq", "fun": lambda x: A @ x + a, "jac": lambda x: A})
    if len(E):
        cons.append({"type": "eq", "fun": lambda x: E @ x + e, "jac": lambda x: E})
    if sigma_floor is not None:
        # keep every sewing node as far from a singularity as the grid's worst case allows
        cons.append({"type": "ineq",
                     "fun": lambda x: cost.sigma_constraint(x, sigma_floor)[0],
                     "jac": lambda x: cost.sigma_constraint(x, sigma_floor)[1]})
    if cone:
        cons.append({"type": "ineq", "fun": lambda x: cost.cone_constraint(x)[0],
                     "jac": lambda x: cost.cone_constraint(x)[1]})
    lo = np.array([b[0] if b[0] is not None else -np.inf for b in bounds])
    hi = np.array([b[1] if b[1] is not None else np.inf for b in bounds])
    x0 = np.clip(c0, lo, hi)
    best = {"f": np.inf, "x": None, "q": None}
    tol = 1e-6

    def feasible(x):
        ok = bool(np.all(x >= lo - tol) and np.all(x <= hi + tol))
        if len(A):
            ok &= bool(np.min(A @ x + a) >= -tol)
        if len(E):
            ok &= bool(np.max(np.abs(E @ x + e)) <= tol)
        if sigma_floor is not None:
            ok &= bool(np.min(cost.sigma_constraint(x, sigma_floor)[0]) >= -tol)
        if cone:
            ok &= bool(np.min(cost.cone_constraint(x)[0]) >= -tol)
        return ok

    def fun(x):
        f, g = cost(x)
        if f < 1e5 and f < best["f"] and feasible(x):
            best.update(f=f, x=x.copy(), q=cost.q.copy())
        return f, g

    fun(x0)
    res = minimize(fun, x0, jac=True, method="SLSQP", bounds=bounds, constraints=cons,
                   options={"maxiter": COST_ITERATIONS, "ftol": 1e-5})
    if best["x"] is None:
        return None
    c, q = best["x"], best["q"]
    after = cost.start(c, q)
    return c, q, res, cost, before, after


def _resolve(cell, prog, model, c, q) -> Cell:
    """The cell with the chosen curves as schedules and the optimiser's first node as the
    arm's IK start."""
    curves = model.curves(c)
    segs = list(cell.segments)
    for i, s in enumerate(segs):
        if i in curves:
            start = np.atleast_2d(curves[i](np.array([0.0])))[0]
            s = replace(s, schedule=Schedule("spline", start, spline=curves[i]))
        if isinstance(s, TransitionSegment):
            s = replace(s, duration=prog.durations[i])
        segs[i] = s
    arm = replace(cell.arm, home=q[0].copy())
    return replace(cell, segments=tuple(segs), arm=arm)


def _retime(cell, arm, q, theta, prog, report, paths=None) -> Cell:
    """Time-optimal laws for the transitions whose duration is auto.

    The law keeps every joint within its limits along the continuous path; what the twin
    and a controller execute is a spline through the samples every T, which can pass a
    limit between them (measured on the hat: 6.2 rad/s^2 against 5). So the samples' spline
    (:func:`sewtwin.sim.feasibility.joint_spline`, with the seams' nodes on both sides) is
    checked too, and the limits tightened by what it passes, until it holds.

    A transition joins its seams at their own speeds and accelerations; where a seam's end
    already accelerates a joint harder than its limit, no timing can keep the limit there,
    and that joint's limit is raised to what the ends need (reported as
    ``limits_raised``)."""
    if not any(isinstance(s, TransitionSegment) and s.duration_auto for s in cell.segments):
        return cell
    # the transitions' lifted paths do not depend on theta: the program's placeholder plan
    # has them (planning the resolved cell at its reference timing would check the
    # reference's speeds against the limits, which the retiming is there to meet)
    plan = prog.plan
    segs = list(cell.segments)
    pos = cell.positioner
    a_arm = arm_acceleration_limits(cell, arm.n)
    vmax = np.concatenate([arm.velocity, pos.max_velocity])
    amax = np.concatenate([a_arm, pos.acceleration_limits])
    names = list(arm.names) + [f"positioner {j + 1}" for j in range(pos.n_joints)]
    report["transitions"] = []
    for i, s in enumerate(segs):
        if not (isinstance(s, TransitionSegment) and s.duration_auto):
            continue
        D = plan.segments[i].path.duration
        near = np.flatnonzero((prog.seg >= i - 1) & (prog.seg <= i + 1))
        path = _joint_path(cell, arm, plan, i, prog, q, near)
        a_lim, a_ends, spans, first = _feasible_accelerations(path, D, vmax, amax, cell, i)
        sol, sampled = _timed_within_samples(cell, prog, i, path, D, q, theta, vmax, a_lim,
                                             a_ends, spans, first=first)
        segs[i] = replace(s, time_law=sol.law)
        if paths is not None:
            paths[i] = (path, D, vmax, a_lim)
        kind, col = sol.binding.split()
        entry = {"name": s.name, "reference_duration_s": D, "duration_s": sol.duration,
                 "binding": f"{names[int(col)]} {kind}", "limit_ratio": sol.ratio}
        if sampled is not None:
            entry["sampled_ratio"] = sampled
        raised = {names[j]: float(a_lim[j]) for j in np.flatnonzero(a_lim > amax)}
        if raised:
            entry["limits_raised"] = raised
        report["transitions"].append(entry)
    return replace(cell, segments=tuple(segs))


#: Knot spans of a transition's b(s) tried in turn (None: the law's default, 24): next to
#: its pinned ends a cubic b bends only span by span, and a path whose acceleration rises
#: close to an end (a slow positioner) needs finer spans, not higher limits.
LAW_SPANS = (None, 48, 96)


def _feasible_accelerations(path, D, vmax, amax, cell, i):
    """The acceleration limits (d,) a timing of the path can keep: ``amax``, raised for an
    arm joint whose seams already need more at the transition's ends (there the timing is
    pinned to the seams' speed and acceleration); what the ends need (d,); the knot spans
    of the law that keeps them (None: the default); and that law (the retiming's first)."""
    from sewtwin.sim.timeopt import time_optimal_law

    def spans_for(a):
        for n in LAW_SPANS:
            try:
                return time_optimal_law(path, D, vmax, a, n_spans=n), n
            except ValueError:
                pass
        return None, None

    ends = np.concatenate([np.linspace(0.0, 0.1 * D, 41), np.linspace(0.9 * D, D, 41)])
    need = np.abs(np.asarray(path(ends, 2))).max(axis=0)
    # the positioner's limits are hard (the plan refuses a schedule past them): what its
    # ends pin is the acceleration at the ends themselves (b = 1, b' = 0), not the blend's
    # inside the window, which raised them past the limit on a slow positioner
    k = len(amax) - cell.positioner.n_joints
    need[k:] = np.abs(np.asarray(path(np.array([0.0, D]), 2))).max(axis=0)[k:]
    if np.all(need <= amax):
        sol, n = spans_for(amax)
        if sol is not None:
            return amax, need, n, sol
    # a quarter above what the ends need: room for the samples' spline to be tightened
    a = np.where(need > amax, 1.25 * need, amax)
    for _ in range(6):
        sol, n = spans_for(a)
        if sol is not None:
            return a, need, n, sol
        a = np.where(a > amax, a * 1.25, a) if np.any(a > amax) else a * 1.25
    raise PlanningError(f"transition '{cell.segments[i].name}': no timing keeps the joints "
                        f"within their speed and acceleration limits, even with the limits "
                        f"raised to what the seams' ends need ({np.round(a, 3).tolist()} "
                        f"rad/s^2)", file=cell.path, field=f"segments[{i}].duration_s")


def _timed_within_samples(cell, prog, i, path, D, q, theta, vmax, amax, a_ends,
                          spans=None, first=None):
    """The time-optimal law, tightened until the spline through its samples (and the seams'
    nodes either side) keeps the limits too; never below what the ends need (``a_ends``),
    where no timing can help.

    Where no timing keeps them (the law's limits are those of the continuous path; the
    samples' spline bends between samples on its own), the law with the arm held and the
    positioner's samples passing least, else the law whose samples pass least, is taken:
    its continuous timing is within the limits (the positioner's schedule is what the plan
    checks).

    ``first``, when given, is the law at (``vmax``, ``amax``, ``spans``) already solved
    (:func:`_feasible_accelerations`).

    Returns
    -------
    sol : TimingSolution
    sampled_ratio : float or None
        None when the samples' spline holds every limit, else its largest ratio to one.
    """
    from sewtwin.sim.timeopt import time_optimal_law

    k = len(vmax) - cell.positioner.n_joints
    v_eff, a_eff = vmax.copy(), amax.copy()
    last = np.inf
    ok = prev = None                   # limits the law kept; the last that failed
    best = None                        # (positioner's worst ratio, law) with the arm's held
    closest = None                     # (worst ratio, law) of any
    for it in range(12):
        try:
            sol = (first if it == 0 and first is not None else
                   time_optimal_law(path, D, v_eff, a_eff, n_spans=spans))
        except ValueError as e:
            if ok is None:
                raise PlanningError(f"transition '{cell.segments[i].name}': {e}",
                                    file=cell.path, field=f"segments[{i}].duration_s") from e
            # tightened past what the path next to its pinned ends allows
            break
        if not _sane(sol, D):
            if ok is None:
                raise PlanningError(f"transition '{cell.segments[i].name}': no timing keeps "
                                    f"its joints within their limits (the law's duration is "
                                    f"{sol.duration:g} s)", file=cell.path,
                                    field=f"segments[{i}].duration_s")
            break
        ok = (v_eff, a_eff)
        rv, ra = _sampled_ratios(cell, prog, i, path, sol.law, q, theta, vmax, amax)
        worst = max(rv.max(), ra.max())
        held = _held(rv, ra, a_eff, a_ends)
        if held.all():
            # within the limits, or past them only where the seams' ends pin the timing;
            # each tightening took a little more than its step needed: win some back
            return _relaxed(sol, ok, prev, lambda v, a: _held_law(
                cell, prog, i, path, D, q, theta, vmax, amax, a_ends, v, a, spans)), None
        if held[:k].all():
            pos_worst = max(rv[k:].max(), ra[k:].max())
            if best is None or pos_worst < best[0]:
                best = (pos_worst, sol)
        if closest is None or worst < closest[0]:
            closest = (worst, sol)
        prev = (v_eff, a_eff)
        if worst > last - 1e-4:
            # the column passing its limit does not bind the law (the samples' spline
            # bends between them on its own): slow every joint instead
            v_eff, a_eff = v_eff / (worst * 1.002), a_eff / (worst * 1.002) ** 2
        else:
            # tighten what the samples' spline passes, by a little more than it passes
            v_eff = v_eff / np.where(rv > 1.0, rv * 1.002, 1.0)
            a_eff = a_eff / np.where(ra > 1.0, ra * 1.002, 1.0)
        a_eff = np.maximum(a_eff, 1.01 * a_ends)
        last = worst
    if best is not None:
        return best[1], float(best[0])
    # the arm's samples' spline cannot be held either (a redundant arm's joints next to a
    # seam's end): the law closest to it, its continuous timing within the limits; the
    # report gives the ratio (the arm's acceleration limit is a default, not the URDF's)
    return closest[1], float(closest[0])


def _sane(sol, D: float) -> bool:
    """A law's duration is finite and not absurd (a near-zero b(s) from a degenerate
    linear program would ask for billions of samples)."""
    return bool(np.isfinite(sol.duration) and 0.0 < sol.duration <= 1e3 * max(D, 1.0))


def _held_law(cell, prog, i, path, D, q, theta, vmax, amax, a_ends, v_eff, a_eff, spans):
    """The law at limits (v_eff, a_eff) when its samples' spline holds every limit (as in
    :func:`_timed_within_samples`), else None."""
    from sewtwin.sim.timeopt import time_optimal_law

    try:
        sol = time_optimal_law(path, D, v_eff, a_eff, n_spans=spans)
    except ValueError:
        return None
    if not _sane(sol, D):
        return None
    rv, ra = _sampled_ratios(cell, prog, i, path, sol.law, q, theta, vmax, amax)
    return sol if _held(rv, ra, a_eff, a_ends).all() else None


def _held(rv, ra, a_eff, a_ends) -> np.ndarray:
    """Per joint column (d,): its samples' spline keeps the speed limit, and the
    acceleration limit or is past it only where the seams' ends pin the timing (the law's
    limit ``a_eff`` already at what the ends need, ``a_ends``)."""
    pinned = (ra > 1.0 + 1e-6) & (a_eff <= 1.01 * a_ends * (1 + 1e-9))
    return (rv <= 1.0 + 1e-6) & (pinned | (ra <= 1.0 + 1e-6))


def _relaxed(sol, held, failed, try_law, steps: int = 2):
    """``sol`` (kept at limits ``held``) or a faster law half way (geometrically) towards
    the limits ``failed`` whose samples passed them, bisected ``steps`` times."""
    if failed is None:
        return sol
    lo, hi = held, failed
    for _ in range(steps):
        mid = (np.sqrt(lo[0] * hi[0]), np.sqrt(lo[1] * hi[1]))
        cand = try_law(*mid)
        if cand is not None and cand.duration < sol.duration:
            sol, lo = cand, mid
        else:
            hi = mid
    return sol


def _sampled_ratios(cell, prog, i, path, law, q, theta, vmax, amax):
    """Per joint column (the arm's, then the positioner's): largest speed and acceleration
    over the limit of the spline the twin builds through the retimed transition's samples
    and three seam nodes each side."""
    from sewtwin.path.transition import transition_times
    from sewtwin.sim.feasibility import joint_spline

    tk = transition_times(law.duration, cell.process.T)
    Xt = path(law(tk))
    prev = np.flatnonzero(prog.seg == i - 1)[-3:]
    nxt = np.flatnonzero(prog.seg == i + 1)[:3]
    t0 = prog.t[prev[-1]]
    t_all = np.concatenate([prog.t[prev] - t0, tk, law.duration + prog.local[nxt]])
    X_all = np.concatenate([np.column_stack([q[prev], theta[prev]]), Xt,
                            np.column_stack([q[nxt], theta[nxt]])])
    sew = np.concatenate([np.ones(len(prev), bool), np.zeros(len(tk), bool),
                          np.ones(len(nxt), bool)])
    # the positioner's columns too: its axes are driven through the same samples' spline
    # (unchecked, the hat's theta1 passed its 2 rad/s^2 by 8 % between samples)
    sp = joint_spline(t_all, X_all, sew)
    tt = np.linspace(0.0, law.duration, 2001)
    rv = np.abs(sp(tt, 1)).max(axis=0) / vmax
    ra = np.abs(sp(tt, 2)).max(axis=0) / amax
    return rv, ra


def _joint_path(cell, arm, plan, i, prog, q, near, per_second: int = 50):
    """The arm's and positioner's joints along transition i in its reference time: a
    CubicSpline s -> (k + m,) joints.

    Each dense point is solved in one batch, warm-started by interpolating the optimiser's
    joints at the nodes around it (the same branch)."""
    from sewtwin.plan import resolve_schedules   # the planner's own blend
    from sewtwin.transforms import transforms_from_poses

    sp = plan.segments[i]
    D = sp.path.duration
    n = max(20, int(math.ceil(D * per_second)))
    tau = np.linspace(0.0, D, n + 1)
    # every schedule on its own (reference) clock
    unlawed = replace(cell, segments=tuple(
        replace(s, time_law=None) if isinstance(s, TransitionSegment) else s
        for s in cell.segments))
    sched = resolve_schedules(unlawed, prog.durations)[i]
    theta = sched.at(tau, D)
    pos = cell.positioner
    T_pn = transforms_from_poses(sp.path.position(tau), sp.path.orientation(tau))
    T = cell.T_world_temp @ forward_kinematics(pos.dh, theta, pos.T_last_pbase) @ T_pn
    # the nodes around it on the reference clock of the transition (0 at its start)
    t0 = prog.t[prog.seg == i - 1][-1]
    x = np.where(prog.seg[near] == i - 1, prog.t[near] - t0,
                 np.where(prog.seg[near] == i, prog.local[near], D + prog.local[near]))
    q0 = CubicSpline(x, q[near], axis=0)(tau)
    Q, ok, _ = arm.solve(T, q0, tol_pos=1e-10, tol_rot=1e-10)
    if not ok.all() or np.abs(np.diff(Q, axis=0)).max() > 0.5:
        Q, solved = _follow(arm, T, q0[0])
        if solved < len(T):
            raise ReachabilityError(f"the arm loses the transition '{cell.segments[i].name}' "
                                    f"at tau = {tau[solved]:.3f} s", file=cell.path,
                                    field=f"segments[{i}]")
    return CubicSpline(tau, np.column_stack([Q, theta]), axis=0)
