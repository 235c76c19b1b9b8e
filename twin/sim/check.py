"""``sewtwin check`` as a library call: a quick reach and limit check of a cell.

Order of work, and why: plan the cell (every planning error surfaces first, with its
field); pick a thinned set of nodes (every key pose, every segment's ends, one node every
``every_s`` seconds), so the check stays fast on long programs; solve IK along that set with
the twin's solver and collect every problem with its node, segment, joint and amount
(:class:`sewtwin.sim.ik.NodeProblem`: mm out of reach, which joint past which limit by how
much, distance to the nearest singularity); check the positioner's joints against the cell's
limits at every sample (cheap). Nothing is executed; ``sewtwin simulate`` proves the rest
and reports IK problems in the same words.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

__all__ = ["CheckResult", "check_cell", "check_nodes", "CHECK_EVERY_S"]

#: Spacing of the thinned nodes between key poses (s of planned time).
CHECK_EVERY_S = 0.5


@dataclass
class CheckResult:
    """What :func:`check_cell` found.

    Attributes
    ----------
    plan : sewtwin.plan.Plan
    nodes : (c,) int ndarray
        Indices of the checked nodes in the trajectory.
    key_nodes : (k,) int ndarray
        The nodes nearest each key pose (a subset of ``nodes``).
    problems : list of sewtwin.sim.ik.NodeProblem
        Arm problems, then positioner limit problems, in node order each.
    q : (c, k) ndarray, rad
        Arm joints at the checked nodes (the closest found where a node fails).
    limit_margin : float, rad
        Smallest distance of an arm joint to its limit over the checked nodes.
    singular : (float, int)
        Smallest first-order joint distance to a singularity (rad) and its node.
    timings_s : dict
    """

    plan: object
    nodes: np.ndarray
    key_nodes: np.ndarray
    problems: list
    q: np.ndarray
    limit_margin: float
    singular: tuple
    timings_s: dict = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        return not self.problems


def check_nodes(plan, every_s: float = CHECK_EVERY_S) -> tuple[np.ndarray, np.ndarray]:
    """The thinned node set: key poses, segment ends and one node every ``every_s`` s.

    Returns
    -------
    nodes : (c,) int ndarray
        Sorted unique trajectory indices.
    key_nodes : (k,) int ndarray
        The node nearest each key pose.
    """
    traj = plan.trajectory
    n = len(traj)
    T = float(traj.meta.get("sampling_time_s", np.median(np.diff(traj.t)) if n > 1 else 1.0))
    step = max(1, int(round(every_s / T)))
    picks = set(range(0, n, step)) | {n - 1}
    keys = []
    for sp in plan.segments:
        sl = traj.segment_slice(sp.name)
        picks |= {sl.start, sl.stop - 1}
        if sp.kind == "sew":
            s_keys = np.asarray(sp.stats.get("key_s_m", []), float)
            # the segment's samples in the trajectory (a seam right after a seam shares
            # its first sample with the previous one and starts one later)
            s_seg = sp.samples.s[-(sl.stop - sl.start):]
            for sk in s_keys:
                keys.append(sl.start + int(np.argmin(np.abs(s_seg - sk))))
    picks |= set(keys)
    return np.array(sorted(picks), dtype=int), np.array(sorted(set(keys)), dtype=int)


def check_cell(cell, *, plan=None, every_s: float = CHECK_EVERY_S) -> CheckResult:
    """Plan a cell and check reach and joint limits at a thinned set of nodes.

    Parameters
    ----------
    cell : sewtwin.cell.Cell
    plan : sewtwin.plan.Plan, optional
        Planned from the cell when None.
    every_s : float, s
        Spacing of the checked nodes between the key poses.

    Returns
    -------
    CheckResult

    Raises
    ------
    ConfigError, PlanningError
        Bad input (the CLI's exit 2).
    """
    from sewtwin.plan import make_plan
    from sewtwin.sim.ik import MAX_JOINT_STEP, singularity_measure, solve_path
    from sewtwin.sim.scene import Scene

    timings = {}
    t0 = time.perf_counter()
    if plan is None:
        plan = make_plan(cell)
    timings["plan_s"] = time.perf_counter() - t0
    traj = plan.trajectory
    nodes, key_nodes = check_nodes(plan, every_s)
    gap = int(np.max(np.diff(nodes))) if len(nodes) > 1 else 1
    problems: list = []
    t1 = time.perf_counter()
    with Scene(cell) as sc:
        timings["scene_s"] = time.perf_counter() - t1
        t1 = time.perf_counter()
        res = solve_path(sc, traj.T_world_needle[nodes], traj.segment[nodes],
                         home=cell.arm.home, t=traj.t[nodes], raise_on_failure=False,
                         max_step=MAX_JOINT_STEP * gap, node_ids=nodes, problems_out=problems)
        chain, T_tool = sc.chain, sc.T_flange_needle
        ok = np.isfinite(res.pos_err)
        singular = (math.inf, -1)
        for i in np.flatnonzero(ok):
            d = singularity_measure(chain, res.q[i], T_tool)[1]
            if d < singular[0]:
                singular = (float(d), int(nodes[i]))
        timings["ik_s"] = time.perf_counter() - t1
    problems += _positioner_problems(cell, traj)
    margin = np.minimum(res.q - chain.lower, chain.upper - res.q)[ok]
    return CheckResult(plan=plan, nodes=nodes, key_nodes=key_nodes, problems=problems,
                       q=res.q, limit_margin=float(margin.min()) if margin.size else math.nan,
                       singular=singular, timings_s=timings)


def _positioner_problems(cell, traj) -> list:
    from sewtwin.sim.ik import NodeProblem, past_limit

    pos = cell.positioner
    out = []
    past = np.maximum(pos.lower - traj.theta, traj.theta - pos.upper)
    for i in np.flatnonzero(np.any(past > 1e-12, axis=1)):
        j = int(np.argmax(past[i]))
        _, text = past_limit(traj.theta[i, j], pos.lower[j], pos.upper[j])
        out.append(NodeProblem(
            int(i), str(traj.segment[i]), "joint_limit", float(past[i, j]),
            f"positioner joint {j + 1}", math.nan, math.nan,
            f"node {i} ({traj.segment[i]}, t {traj.t[i]:.3f} s): joint limit: positioner "
            f"joint {j + 1} at {text}"))
    return out
