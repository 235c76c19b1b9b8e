"""Inverse kinematics along a whole needle trajectory.

Each node is solved by Newton iterations on the pose error (position in m, rotation vector in
rad, both in world) with the geometric Jacobian of the double-precision chain
(:mod:`sewtwin.sim.chain`), warm-started from the previous node's solution extrapolated
linearly. For more than six joints the step is the least-norm one (``J^T (J J^T)^-1 e``), so
the redundant arm moves as little as possible between nodes and never jumps branch. The first
node starts from the cell's ``arm.home`` (or, without one, from pybullet's
``calculateInverseKinematics``) and is brought to tolerance by damped least squares.

Every node is solved to ``tol_pos`` (1e-12 m by default, below the 1e-9 m the twin promises)
and ``tol_rot`` (1e-12 rad, promise 1e-8 rad); joint limits and the joint step between nodes
are checked. Nodes that fail are collected and raised together as
:class:`sewtwin.errors.ReachabilityError` naming index, segment and reason; nothing is ever
approximated silently.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from sewtwin.errors import ReachabilityError

__all__ = ["IKResult", "NodeProblem", "pose_error", "solve_path", "solve_trajectory",
           "solve_node", "first_node_candidates", "diagnose_node", "check_chain",
           "singularity_measure", "past_limit", "problems_summary", "MAX_JOINT_STEP",
           "MAX_REPORTED"]

# A step larger than this between two nodes (rad, at T = 0.1 s that is 5 rad/s) can only be
# a branch change or a pass near a singularity; it is reported as unreachable.
MAX_JOINT_STEP = 0.5
# Null-space pull of a redundant arm toward mid-range per Newton iteration (rad * rad^2 / rad^2)
NULL_SPACE_GAIN = 0.1
# A solve whose best error has not dropped by STALL_GAIN for STALL_ITERATIONS iterations
# is stuck (out of reach, at a limit or a singularity): it stops there instead of running
# out its iterations, which made an unreachable stretch cost seconds per node.
STALL_ITERATIONS = 10
STALL_GAIN = 0.01
# After a failed node the solver re-seeds (pybullet IK + damped least squares, ~0.1 s) only
# at a segment's first node and every RESEED_EVERY nodes; in between it continues from the
# last configuration, so a long unreachable stretch costs milliseconds per node, not seconds.
RESEED_EVERY = 20
# Problems listed in an error message (all are in ReachabilityError.problems).
MAX_REPORTED = 12


@dataclass(frozen=True)
class IKResult:
    """Joint path and its quality.

    Attributes
    ----------
    q : (n, k) ndarray, rad
    pos_err, rot_err : (n,) ndarray, m and rad
        Pose error of each node (double-precision chain FK).
    iterations : (n,) int ndarray
        Newton iterations per node.
    max_step : float, rad
        Largest joint change between consecutive nodes.
    max_step_node : int
        Node index where it occurs (the step into that node).
    max_step_joint : int
    limit_margin : float, rad
        Smallest distance of any joint to its limits over the path.
    """

    q: np.ndarray
    pos_err: np.ndarray
    rot_err: np.ndarray
    iterations: np.ndarray
    max_step: float
    max_step_node: int
    max_step_joint: int
    limit_margin: float


def pose_error(T_target, T) -> tuple[np.ndarray, np.ndarray]:
    """Position and rotation-vector error of pose ``T`` against ``T_target`` (both (4, 4)).

    Returns
    -------
    e_pos : (3,) ndarray, m
        ``p_target - p`` in the common frame.
    e_rot : (3,) ndarray, rad
        Rotation vector of ``R_target R^T`` (the rotation still to apply, same frame).
    """
    e_p = T_target[:3, 3] - T[:3, 3]
    # the product of two rotations is orthonormal to rounding: skip scipy's SVD clean-up
    e_r = Rotation.from_matrix(T_target[:3, :3] @ T[:3, :3].T, assume_valid=True).as_rotvec()
    return e_p, e_r


def _step(J: np.ndarray, e: np.ndarray, damping: float, pull=None) -> np.ndarray:
    k = J.shape[1]
    if k == 6 and damping == 0.0:
        return np.linalg.solve(J, e)
    A = J @ J.T
    if damping:
        A = A + damping ** 2 * np.eye(6)
    dq = J.T @ np.linalg.solve(A, e)
    if pull is not None and k > 6:
        # redundant arm: move in the null space toward mid-range (keeps joints off their
        # limits) without changing the pose to first order
        dq = dq + pull - J.T @ np.linalg.solve(J @ J.T + 1e-12 * np.eye(6), J @ pull)
    return dq


def solve_node(chain, T_base_target, q0, T_tip_tool=None, *, tol_pos: float = 1e-12,
               tol_rot: float = 1e-12, max_iter: int = 60, max_dq: float = 0.3,
               damping: float = 0.0, pull_scale: float = 1.0
               ) -> tuple[np.ndarray, float, float, int, bool]:
    """Newton / damped least squares for one pose.

    Parameters
    ----------
    chain : sewtwin.sim.chain.Chain
    T_base_target : (4, 4) ndarray
        Target pose of the tool frame in the chain's base frame (m).
    q0 : (k,) ndarray, rad
        Start.
    T_tip_tool : (4, 4) ndarray, optional
        Tool frame on the chain's tip link (the needle on the flange).
    tol_pos, tol_rot : float, m and rad
    max_iter : int
    max_dq : float, rad
        Largest joint change per iteration (keeps far starts on their branch).
    damping : float
        Levenberg-Marquardt damping (m); 0 is pure Newton / least norm.
    pull_scale : float
        Scale of the null-space pull of a redundant arm (the node's time step over the
        nominal one, so the pull is a joint *speed*, not a step per node).

    Returns
    -------
    q : (k,) ndarray
    pos_err, rot_err : float
    iterations : int
    converged : bool
    """
    q = np.array(q0, dtype=float)
    best = (np.inf, q.copy(), np.inf, np.inf)
    mark, mark_it = np.inf, 0
    for it in range(max_iter + 1):
        J, T = chain.jacobian(q, T_tip_tool)
        e_p, e_r = pose_error(T_base_target, T)
        ep, er = float(np.linalg.norm(e_p)), float(np.linalg.norm(e_r))
        if ep + er < best[0]:
            best = (ep + er, q.copy(), ep, er)
        if ep <= tol_pos and er <= tol_rot:
            return q, ep, er, it, True
        if best[0] < (1.0 - STALL_GAIN) * mark:
            mark, mark_it = best[0], it
        if it == max_iter or it - mark_it >= STALL_ITERATIONS:
            break
        pull = None
        # first iteration only: the pull's second-order pose change (~|pull|^2) would stall
        # the last Newton steps
        if chain.n > 6 and it == 0:
            lo = np.where(np.isfinite(chain.lower), chain.lower, q - np.pi)
            hi = np.where(np.isfinite(chain.upper), chain.upper, q + np.pi)
            pull = pull_scale * NULL_SPACE_GAIN * ((lo + hi) / 2 - q) / ((hi - lo) / 2) ** 2
        try:
            dq = _step(J, np.concatenate([e_p, e_r]), damping, pull)
        except np.linalg.LinAlgError:
            dq = _step(J, np.concatenate([e_p, e_r]), 1e-3, pull)
        big = np.abs(dq).max()
        if big > max_dq:
            dq *= max_dq / big
        q = q + dq
    _, q, ep, er = best
    return q, ep, er, max_iter, False


def _seed_first(scene, T_world_target, home) -> np.ndarray:
    """A start for the first node: the cell's home, polished, else pybullet's IK."""
    chain = scene.chain
    T_base = np.linalg.inv(scene.T_world_base) @ T_world_target
    starts = []
    if home is not None:
        starts.append(np.asarray(home, dtype=float))
    starts.append(None)
    for s in starts:
        if s is None:
            s = _pybullet_seed(scene, T_world_target)
        q, ep, er, _, ok = solve_node(chain, T_base, s, scene.T_flange_needle, tol_pos=1e-4,
                                      tol_rot=1e-3, max_iter=400, max_dq=0.1, damping=1e-3)
        # damped steps stall a little above the target; Newton finishes from there
        q, ep, er, _, ok = solve_node(chain, T_base, q, scene.T_flange_needle, max_iter=40)
        if ok and np.all(q >= chain.lower - 1e-12) and np.all(q <= chain.upper + 1e-12):
            return q
    return q


def _finite_limits(chain) -> tuple[np.ndarray, np.ndarray]:
    lo = np.where(np.isfinite(chain.lower), chain.lower, -2 * np.pi)
    hi = np.where(np.isfinite(chain.upper), chain.upper, 2 * np.pi)
    return lo, hi


def first_node_candidates(scene, T_world_target, count: int = 8) -> list[np.ndarray]:
    """Distinct IK solutions of one pose, from pybullet's IK started at spread rest poses.

    Parameters
    ----------
    scene : sewtwin.sim.scene.Scene
    T_world_target : (4, 4) ndarray
        Needle pose in world (m).
    count : int
        Rest poses tried: mid-range, then fixed pseudo-random ones (seeded, reproducible).

    Returns
    -------
    list of (k,) ndarray, rad
        Solutions within the joint limits, polished to the IK tolerance, distinct by
        1e-3 rad.
    """
    chain = scene.chain
    lo, hi = _finite_limits(chain)
    rng = np.random.default_rng(0)   # fixed: the same cell always picks the same branch
    rests = [(lo + hi) / 2] + [rng.uniform(lo, hi) for _ in range(count - 1)]
    T_base = np.linalg.inv(scene.T_world_base) @ T_world_target
    out: list[np.ndarray] = []
    for rest in rests:
        q = _pybullet_seed(scene, T_world_target, rest)
        q, *_ = solve_node(chain, T_base, q, scene.T_flange_needle, tol_pos=1e-4, tol_rot=1e-3,
                           max_iter=400, max_dq=0.1, damping=1e-3)
        q, ep, er, _, ok = solve_node(chain, T_base, q, scene.T_flange_needle, max_iter=40)
        if not ok or np.any(q < chain.lower) or np.any(q > chain.upper):
            continue
        if all(np.abs(q - o).max() > 1e-3 for o in out):
            out.append(q)
    return out


def _pybullet_seed(scene, T_world_target, rest=None) -> np.ndarray:
    import pybullet as p

    from sewtwin.transforms import pose_from_transform

    T_flange = T_world_target @ np.linalg.inv(scene.T_flange_needle)
    pos, quat = pose_from_transform(T_flange)
    lo, hi = _finite_limits(scene.chain)
    if rest is None:
        rest = (lo + hi) / 2
    # pybullet's IK starts from the body's current state: start it at the rest pose
    scene.set_arm(np.clip(rest, lo, hi))
    sol = p.calculateInverseKinematics(
        scene.arm_id, scene.flange_link_index, pos.tolist(), quat.tolist(),
        lowerLimits=lo.tolist(), upperLimits=hi.tolist(), jointRanges=(hi - lo).tolist(),
        restPoses=rest.tolist(), maxNumIterations=200, residualThreshold=1e-6,
        physicsClientId=scene.client)
    idx = [scene.arm_movable.index(j) for j in scene._arm_q_index]
    return np.array(sol)[idx]


@dataclass(frozen=True)
class NodeProblem:
    """Why one node cannot be reached, and by how much.

    Attributes
    ----------
    node : int
        Index of the node in the trajectory.
    segment : str
    kind : {"reach", "joint_limit", "orientation", "branch_jump"}
        ``reach``: the needle's position cannot be reached; ``joint_limit``: the pose is
        reachable only with a joint past its limit; ``orientation``: the position is
        reachable but not the orientation (a wrist limit or a singularity);
        ``branch_jump``: a joint jumps between nodes.
    amount : float
        m (reach: how far the needle stays from the target), rad (joint_limit: how far past
        the limit; branch_jump: the jump; orientation: the orientation left).
    joint : str or None
        The joint concerned.
    sigma_min : float
        Smallest singular value of the 6 x k Jacobian (m/rad rows mixed) at the closest
        configuration found; 0 at a singularity.
    singular_distance : float, rad
        First-order joint distance to the nearest singularity, sigma_min / |d sigma_min / dq|.
    message : str
        The whole line (``node 12 (band, t 1.200 s): ...``).
    q_closest : (k,) ndarray or None, rad
        The closest configuration found (the next node's diagnosis starts there).
    """

    node: int
    segment: str
    kind: str
    amount: float
    joint: str | None
    sigma_min: float
    singular_distance: float
    message: str
    q_closest: np.ndarray | None = None


def check_chain(chain) -> None:
    """Refuse a chain that IK cannot use: fail at once with the joint, not node by node.

    Raises
    ------
    ConfigError
        A non-finite joint origin or axis, or a joint whose lower limit is not below its
        upper one (a locked joint: the arm has fewer degrees of freedom than it claims).
    """
    from sewtwin.errors import ConfigError

    for j in chain.movable:
        if not (np.all(np.isfinite(j.T_parent_joint)) and np.all(np.isfinite(j.axis))):
            raise ConfigError(f"joint {j.name!r} has a non-finite origin or axis in the URDF",
                              field="arm.urdf")
        if not (np.isnan(j.lower) or np.isnan(j.upper)) and not j.lower < j.upper:
            raise ConfigError(f"joint {j.name!r} has lower limit {j.lower:g} rad not below its "
                              f"upper limit {j.upper:g} rad: a locked joint; IK needs every "
                              f"joint of the chain free (make it fixed in the URDF)",
                              field="arm.urdf")
        if np.isnan(j.lower) or np.isnan(j.upper):
            raise ConfigError(f"joint {j.name!r} has a NaN limit in the URDF", field="arm.urdf")


def singularity_measure(chain, q, T_tip_tool=None) -> tuple[float, float]:
    """Smallest singular value of the Jacobian and the joint distance to a singularity.

    Parameters
    ----------
    chain : sewtwin.sim.chain.Chain
    q : (k,) array_like, rad
    T_tip_tool : (4, 4) array_like, optional

    Returns
    -------
    sigma_min : float
        Of the 6 x k geometric Jacobian (rows m/rad and rad/rad).
    distance : float, rad
        ``sigma_min / |grad sigma_min|`` (first order; inf where the gradient vanishes).
    """
    q = np.asarray(q, float)

    def smin(x):
        return float(np.linalg.svd(chain.jacobian(x, T_tip_tool)[0], compute_uv=False)[-1])

    s0 = smin(q)
    h = 1e-6
    g = np.array([(smin(q + h * e) - smin(q - h * e)) / (2 * h) for e in np.eye(len(q))])
    gn = float(np.linalg.norm(g))
    return s0, (s0 / gn if gn > 0 else float("inf"))


def _position_only(chain, p_target, q0, T_tip_tool, lo, hi, iters: int = 60):
    """Closest the needle gets to ``p_target`` from q0 within the limits (damped LS)."""
    q = np.clip(np.asarray(q0, float), lo, hi)
    best = (np.inf, q)
    for _ in range(iters):
        J, T = chain.jacobian(q, T_tip_tool)
        e = p_target - T[:3, 3]
        err = float(np.linalg.norm(e))
        if err < best[0]:
            if best[0] - err < 1e-7 * max(err, 1e-3):
                best = (err, q.copy())
                break   # stalled: at a boundary of the reachable set
            best = (err, q.copy())
        if err < 1e-9:
            break
        Jp = J[:3]
        dq = Jp.T @ np.linalg.solve(Jp @ Jp.T + 1e-6 * np.eye(3), e)
        big = np.abs(dq).max()
        if big > 0.2:
            dq *= 0.2 / big
        q = np.clip(q + dq, lo, hi)
    return best


def diagnose_node(chain, T_base_target, q_near, T_tip_tool=None, *, node: int = 0,
                  segment: str = "?", t: float | None = None) -> NodeProblem:
    """Say why a pose cannot be reached from near ``q_near``, with the amount.

    Three solves, each from ``q_near``: position only within the joint limits (how far out
    of reach); the full pose with the limits lifted (which joint would pass which limit, by
    how much); otherwise the orientation is what fails, reported with the distance to the
    nearest singularity at the closest configuration.

    Parameters
    ----------
    chain : sewtwin.sim.chain.Chain
    T_base_target : (4, 4) ndarray
        Needle target in the chain's base frame (m).
    q_near : (k,) ndarray, rad
        The previous node's solution (or the best start found).
    T_tip_tool : (4, 4) ndarray, optional
    node, segment, t
        For the message.

    Returns
    -------
    NodeProblem
    """
    lo, hi = _finite_limits(chain)
    where = _where(node, segment, t)
    gap, q_pos = _position_only(chain, T_base_target[:3, 3], q_near, T_tip_tool, lo, hi)
    if gap > 1e-6:
        s, d = singularity_measure(chain, q_pos, T_tip_tool)
        return NodeProblem(node, segment, "reach", gap, None, s, d,
                           f"{where}: out of reach: the needle stops {gap * 1e3:.1f} mm short "
                           f"of it within the joint limits (smallest Jacobian singular value "
                           f"{s:.3g}, {d:.3g} rad from a singularity)", q_pos)
    q, ep, er, _, ok = solve_node(chain, T_base_target, q_pos, T_tip_tool, tol_pos=1e-10,
                                  tol_rot=1e-10, max_iter=60, max_dq=0.2, damping=1e-4)
    if ok:
        past = np.maximum(chain.lower - q, q - chain.upper)
        j = int(np.argmax(past))
        if past[j] > 1e-12:
            s, d = singularity_measure(chain, q, T_tip_tool)
            return NodeProblem(node, segment, "joint_limit", float(past[j]), chain.names[j],
                               s, d, f"{where}: joint limit: {chain.names[j]} would need "
                               f"{past_limit(q[j], chain.lower[j], chain.upper[j])[1]}",
                               np.clip(q, lo, hi))
    s, d = singularity_measure(chain, q, T_tip_tool)
    return NodeProblem(node, segment, "orientation", float(er), None, s, d,
                       f"{where}: orientation not reachable: {np.degrees(er):.2f} deg left "
                       f"with the position reached (smallest Jacobian singular value {s:.3g},"
                       f" {d:.3g} rad from a singularity: a wrist limit or singularity)",
                       np.clip(q, lo, hi))


def solve_path(scene, T_world_needle, segments=None, *, home=None, t=None,
               tol_pos: float = 1e-12, tol_rot: float = 1e-12,
               max_step: float = MAX_JOINT_STEP, raise_on_failure: bool = True,
               node_ids=None, problems_out: list | None = None) -> IKResult:
    """Solve IK for every node of a needle path.

    Parameters
    ----------
    scene : sewtwin.sim.scene.Scene
        Supplies the chain, base pose and tool transform.
    T_world_needle : (n, 4, 4) array_like
        Needle poses in world (m).
    segments : (n,) array_like of str, optional
        Segment name per node (for error messages).
    home : (k,) array_like, optional, rad
        Start for the first node (the cell's ``arm.home``). Without one, every distinct
        solution of the first pose found by :func:`first_node_candidates` is followed along
        the path and the best (fewest failures, then widest limit margin) is kept.
    t : (n,) array_like, optional, s
        Node times; a redundant arm's null-space motion is then proportional to the time
        step (a short last step of a seam gets a small share).
    tol_pos, tol_rot : float, m and rad
        Per-node tolerances.
    max_step : float, rad
        Largest joint change allowed between consecutive nodes.
    raise_on_failure : bool
    node_ids : (n,) array_like of int, optional
        Node numbers for the messages (a thinned path keeps its original numbers).
    problems_out : list, optional
        Receives every :class:`NodeProblem` found (also when nothing is raised).

    Returns
    -------
    IKResult

    Raises
    ------
    ConfigError
        The chain has a locked joint or a non-finite origin (:func:`check_chain`).
    ReachabilityError
        Listing the failing nodes: node, segment, time and what fails by how much (out of
        reach by how many mm, which joint past which limit by how much, the orientation left
        and the distance to the nearest singularity, a branch jump).
    """
    T_all = np.asarray(T_world_needle, dtype=float)
    if T_all.ndim != 3 or T_all.shape[1:] != (4, 4):
        raise ValueError(f"Expected T_world_needle with shape (n, 4, 4), got {T_all.shape}")
    n = len(T_all)
    seg = np.asarray(segments if segments is not None else ["?"] * n, dtype=str)
    ids = np.arange(n) if node_ids is None else np.asarray(node_ids, dtype=int)
    tt = None if t is None else np.asarray(t, dtype=float)
    chain = scene.chain
    check_chain(chain)
    T_base_world = np.linalg.inv(scene.T_world_base)
    scale = np.ones(n)
    ratio = np.ones(n)
    if tt is not None and n > 1:
        dt = np.diff(tt)
        scale = np.r_[1.0, dt / np.median(dt)]
        ratio[2:] = dt[1:] / dt[:-1]
    first_of_segment = np.r_[True, seg[1:] != seg[:-1]] if n else np.zeros(0, bool)
    revolute = np.array([j.kind in ("revolute", "continuous") for j in chain.movable])

    def at(i):
        return dict(node=int(ids[i]), segment=str(seg[i]),
                    t=None if tt is None else float(tt[i]))

    def attempt(first):
        Q = np.empty((n, chain.n))
        pe, re, its = np.empty(n), np.empty(n), np.zeros(n, dtype=int)
        problems: list[NodeProblem] = []
        good = np.zeros(n, dtype=bool)
        since_seed = 0
        for i in range(n):
            T_b = T_base_world @ T_all[i]
            prev_ok = i > 0 and good[i - 1]
            if i == 0 or (not prev_ok and (first_of_segment[i] or since_seed >= RESEED_EVERY)):
                q0 = _seed_first(scene, T_all[i], first if i == 0 else Q[i - 1])
                since_seed = -1
            elif not prev_ok or i == 1 or not good[i - 2]:
                q0 = Q[i - 1]
            else:
                # linear extrapolation in time: 1-2 Newton steps finish. (For a redundant
                # arm the start also picks the point on the self-motion manifold, so a
                # short step must not be extrapolated as a long one.) A revolute joint's
                # step counts modulo a turn: a whole turn taken at a limit is no motion,
                # and extrapolated it wound the wrist a further turn at every thinned node.
                q0 = Q[i - 1] + _turn_step(Q[i - 1] - Q[i - 2], revolute) * ratio[i]
            failing = i > 0 and not prev_ok and since_seed > 0
            q, ep, er, it, ok = solve_node(chain, T_b, q0, scene.T_flange_needle,
                                           tol_pos=tol_pos, tol_rot=tol_rot,
                                           max_iter=30 if failing else 60,
                                           pull_scale=float(scale[i]))
            if not ok and not failing:
                q, ep, er, it2, ok = solve_node(chain, T_b, q0, scene.T_flange_needle,
                                                tol_pos=tol_pos, tol_rot=tol_rot, max_iter=200,
                                                max_dq=0.05, damping=1e-4,
                                                pull_scale=float(scale[i]))
                if ok is False:
                    q, ep, er, it3, ok = solve_node(chain, T_b, q, scene.T_flange_needle,
                                                    tol_pos=tol_pos, tol_rot=tol_rot)
                it += it2
            Q[i], pe[i], re[i], its[i] = q, ep, er, it
            since_seed += 1
            if not ok:
                pe[i], re[i] = np.nan, np.nan
                start = problems[-1].q_closest if failing and problems and \
                    problems[-1].q_closest is not None else q0
                pr = diagnose_node(chain, T_b, start, scene.T_flange_needle, **at(i))
                problems.append(pr)
                Q[i] = q0   # carry the start on: the next node continues from it
                continue
            good[i] = True
            # The same pose with each revolute joint a whole turn off: keep the turn the
            # continuous motion (the start) has, or the nearest one within the limits.
            q, k_near = _nearest_turn(q, q0, revolute, chain.lower, chain.upper)
            Q[i] = q
            turned = np.flatnonzero(k_near != 0)
            bad = np.flatnonzero((q < chain.lower - 1e-12) | (q > chain.upper + 1e-12))
            if turned.size or bad.size:
                sm, sd = singularity_measure(chain, q, scene.T_flange_needle)
                info = at(i)

                def limit_problem(j, value, tail=""):
                    past, text = past_limit(value, chain.lower[j], chain.upper[j])
                    problems.append(NodeProblem(
                        info["node"], info["segment"], "joint_limit", past, chain.names[j],
                        sm, sd, f"{_where(**info)}: joint limit: {chain.names[j]} at "
                        f"{text}{tail}"))

                for j in turned:
                    limit_problem(j, q[j] + 2 * np.pi * k_near[j],
                                  f" following the motion (within the limits only a whole "
                                  f"turn away, at {q[j]:.4f} rad)")
                for j in bad:
                    limit_problem(j, q[j])
            if i > 0 and good[i - 1]:
                step = np.abs(q - Q[i - 1])
                step[turned] = 0.0      # reported above as the limit it is
                if step.max() > max_step:
                    j = int(step.argmax())
                    sm, sd = singularity_measure(chain, q, scene.T_flange_needle)
                    info = at(i)
                    problems.append(NodeProblem(
                        info["node"], info["segment"], "branch_jump", float(step[j]),
                        chain.names[j], sm, sd,
                        f"{_where(**info)}: joint {chain.names[j]} jumps {step[j]:.3f} rad "
                        f"from the previous node (> {max_step} rad: a branch change or a "
                        f"singularity; smallest Jacobian singular value {sm:.3g}, {sd:.3g} rad "
                        f"from a singularity)"))
        return Q, pe, re, its, problems

    if home is not None or n == 0:
        Q, pe, re, its, problems = attempt(home)
    else:
        # No home: try every distinct solution of the first pose as the branch and keep the
        # path with the fewest failures, then the widest joint-limit margin.
        best = None
        for q_first in first_node_candidates(scene, T_all[0]) or [None]:
            out = attempt(q_first)
            margin = float(np.min(np.minimum(out[0] - chain.lower, chain.upper - out[0])))
            key = (len(out[4]), -margin)
            if best is None or key < best[0]:
                best = (key, out)
            if not out[4]:
                break   # a clean path: the others cannot have fewer failures
        Q, pe, re, its, problems = best[1]
    if problems_out is not None:
        problems_out.extend(problems)
    if problems and raise_on_failure:
        raise ReachabilityError(problems_summary(problems), field="trajectory")
    steps = np.abs(np.diff(Q, axis=0)) if n > 1 else np.zeros((1, chain.n))
    flat = int(np.nanargmax(steps)) if np.isfinite(steps).any() else 0
    margin = np.minimum(Q - chain.lower, chain.upper - Q)
    return IKResult(q=Q, pos_err=pe, rot_err=re, iterations=its,
                    max_step=float(np.nanmax(steps)), max_step_node=flat // chain.n + 1,
                    max_step_joint=flat % chain.n, limit_margin=float(np.nanmin(margin)))


def past_limit(value: float, lo: float, hi: float) -> tuple[float, str]:
    """How far a joint value lies past its limits [lo, hi], and the words for it.

    Parameters
    ----------
    value, lo, hi : float, rad
        The joint's value and its lower and upper limits.

    Returns
    -------
    past : float, rad
        Distance past the nearer limit (> 0 outside them).
    text : str
        ``"<value> rad outside [lo, hi], <past> rad past its lower|upper limit"``.
    """
    past = float(max(lo - value, value - hi))
    side = "lower" if value < lo else "upper"
    return past, (f"{value:.4f} rad outside [{lo:.4f}, {hi:.4f}], {past:.4f} rad past its "
                  f"{side} limit")


def _turn_step(dq: np.ndarray, revolute: np.ndarray) -> np.ndarray:
    """Joint steps (k,), rad, with each revolute joint's taken modulo a turn, in [-pi, pi)."""
    wrapped = (dq + np.pi) % (2 * np.pi) - np.pi
    return np.where(revolute, wrapped, dq)


def _nearest_turn(q, ref, revolute, lower, upper, tol: float = 1e-12):
    """The same configuration with revolute joints turned by whole turns toward ``ref``.

    Parameters
    ----------
    q, ref : (k,) ndarray, rad (m for prismatic joints)
        A solution and the configuration it should continue (the Newton start).
    revolute : (k,) bool ndarray
    lower, upper : (k,) ndarray
        Joint limits (+-inf where a joint has none).

    Returns
    -------
    q : (k,) ndarray
        Each revolute joint at the value ``q_j + 2 pi m`` within the limits nearest
        ``ref_j`` (unchanged when no turn of it is within them).
    k_near : (k,) int ndarray
        Turns from the returned value to the one nearest ``ref`` ignoring the limits: not 0
        where the continuous motion would leave the limits.
    """
    turn = 2 * np.pi
    with np.errstate(invalid="ignore"):
        m_near = np.round((ref - q) / turn)
        m_lo = np.ceil((lower - tol - q) / turn)
        m_hi = np.floor((upper + tol - q) / turn)
    m = np.where(m_lo <= m_hi, np.clip(m_near, m_lo, m_hi), 0.0)
    m = np.where(revolute & np.isfinite(m), m, 0.0)
    m_near = np.where(revolute & np.isfinite(m_near), m_near, 0.0)
    return q + turn * m, (m_near - m).astype(int)


def _where(node: int, segment: str, t: float | None) -> str:
    return f"node {node} ({segment}" + (f", t {t:.3f} s)" if t is not None else ")")


def problems_summary(problems, limit: int = MAX_REPORTED) -> str:
    """One line for a list of :class:`NodeProblem`: the count, then the first ``limit``."""
    more = f" (+{len(problems) - limit} more)" if len(problems) > limit else ""
    return (f"{len(problems)} IK problem(s): " + "; ".join(p.message for p in problems[:limit])
            + more)


def _reach_estimate(chain, T_tip_tool) -> float:
    """Sum of the link offsets after the first movable joint, tool included (m).

    An upper bound of the distance from the first joint's frame origin to the needle.
    """
    total = 0.0
    first = chain.joints.index(chain.movable[0])
    for j in chain.joints[first + 1:]:
        total += float(np.linalg.norm(j.T_parent_joint[:3, 3]))
    return total + float(np.linalg.norm(np.asarray(T_tip_tool)[:3, 3]))


def solve_trajectory(cell, traj, *, scene=None, **kwargs):
    """Fill a trajectory's arm joints: ``Trajectory`` with ``joints`` (n, k) in rad.

    This is what ``sewtwin plan --joints`` calls. A scene is opened (pybullet DIRECT) when
    none is given.

    Parameters
    ----------
    cell : sewtwin.cell.Cell
    traj : sewtwin.trajectory.Trajectory
    scene : sewtwin.sim.scene.Scene, optional
    **kwargs
        Passed to :func:`solve_path` (``tol_pos``, ``tol_rot``, ``max_step``).

    Returns
    -------
    sewtwin.trajectory.Trajectory

    Raises
    ------
    ReachabilityError, ConfigError
    """
    from sewtwin.sim.scene import Scene

    own = scene is None
    sc = Scene(cell) if own else scene
    try:
        res = solve_path(sc, traj.T_world_needle, traj.segment, home=cell.arm.home,
                         t=traj.t, **kwargs)
    finally:
        if own:
            sc.close()
    return traj.with_joints(res.q)
