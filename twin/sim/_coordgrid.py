"""Grid search for the coordinated-motion optimiser's start (dynamic programming).

The arm's posture cost is far from convex in the positioner angles: joint limits, the arm's
reach and its wrist flips cut the angle space into pieces, and a local optimiser started in
the wrong piece stays there (or, from a hand-written schedule that already fails, has no
feasible start at all). So the start is searched globally. Stages about
``STAGE_SPACING_S`` apart run along every auto segment (transitions in their reference
time); at each, every point of a grid over the positioner's whole range is a candidate.
The arm's IK is solved for all candidates of a stage at once, warm-started from the same
grid point at the previous stage, or flood-filled from solved grid neighbours, so each
candidate stays on one IK branch. Each candidate gets the posture cost of
:mod:`sewtwin.sim.coordinate` (limits, singular value, normal cone); a step between stages
is allowed when the positioner stays within its speed limit and the arm on its branch, and
costs the arm's joint speeds, plus, in transitions, the time the step needs at the joints'
speed limits (what the retiming will have to spend). Dynamic programming picks the cheapest
sequence; a step only reaches grid points a few cells away, so each stage costs O(states).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from sewtwin.cell import AutoSpec, TransitionSegment
from sewtwin.errors import ReachabilityError
from sewtwin.positioner import forward_kinematics

__all__ = ["grid_search", "GridResult", "MAX_STATES", "STAGE_SPACING_S", "KEEP"]

#: Candidate positioner states per stage (the grid over the positioner's range).
MAX_STATES = 1400
#: Time between two stages along a segment (s).
STAGE_SPACING_S = 0.5
#: Fraction of the positioner's speed limit a step between stages may use (the rest is
#: room for accelerating).
SPEED_SHARE = 0.8
#: The cheapest sequence keeps every sewing stage's sigma at least this share of the best
#: worst case (the bottleneck).
KEEP = 0.95
_TOL = 1e-7


def _grid(lower, upper, max_states: int) -> tuple[list[np.ndarray], np.ndarray]:
    """Grid axes over the positioner's ranges and their mesh (S, m), rad.

    Points per joint in proportion to its range, their product about ``max_states``. A
    joint whose range spans more than a turn gets a step dividing 2 pi, aligned to 0, so
    that its angles a turn apart are grid points alike (the positioner's pose repeats every
    turn: :func:`_turn_keys` solves the arm once for them)."""
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    r = upper - lower
    m = len(r)
    scale = (max_states / np.prod(r)) ** (1.0 / m)
    n = np.maximum(3, np.floor(r * scale)).astype(int)
    axes = []
    for lo, hi, k in zip(lower, upper, n):
        if hi - lo > 2.0 * math.pi + 1e-9:
            h = 2.0 * math.pi / max(3, round(2.0 * math.pi * (k - 1) / (hi - lo)))
            axes.append(h * np.arange(math.ceil(lo / h - 1e-9), math.floor(hi / h + 1e-9) + 1))
        else:
            axes.append(np.linspace(lo, hi, k))
    mesh = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, m)
    return axes, mesh


def _turn_keys(axes, mesh) -> np.ndarray:
    """Per grid point (S,): the index of its pose class, the same for points a whole turn
    apart on a joint of more than a turn (their positioner poses are one)."""
    cols = []
    for j, a in enumerate(axes):
        h = a[1] - a[0]
        if a[-1] - a[0] >= 2.0 * math.pi - 1e-9 and \
                abs(2.0 * math.pi / h - round(2.0 * math.pi / h)) < 1e-6:
            per = int(round(2.0 * math.pi / h))
            cols.append(np.mod(np.round(mesh[:, j] / h).astype(int), per))
        else:
            cols.append(np.round((mesh[:, j] - a[0]) / h).astype(int))
    return np.unique(np.column_stack(cols), axis=0, return_inverse=True)[1].ravel()


class _Turns:
    """The grid's pose classes: solve one point of a class, copy to the others."""

    def __init__(self, key: np.ndarray) -> None:
        self.key = key
        _, self.rep, self.inv = np.unique(key, return_index=True, return_inverse=True)
        self.inv = self.inv.ravel()

    def spread(self, idx: np.ndarray, q: np.ndarray, ok: np.ndarray, tried: np.ndarray):
        """Copy the solutions at ``idx`` to the untried points of their classes (in place)."""
        if not len(idx):
            return
        n_keys = len(self.rep)
        src = np.full(n_keys, -1)
        src[self.key[idx]] = idx
        to = np.flatnonzero(~tried & (src[self.key] >= 0))
        q[to], ok[to] = q[src[self.key[to]]], ok[src[self.key[to]]]
        tried[to] = True


def _shift(shape, offset) -> tuple[np.ndarray, np.ndarray]:
    """For a grid offset: (destination indices, their source = destination - offset)."""
    idx = np.arange(int(np.prod(shape))).reshape(shape)
    if any(abs(o) >= n for o, n in zip(offset, shape)):
        # a step longer than the axis (a narrow range, a fast positioner): no pair; a
        # negative stop would wrap the slice round instead
        return np.zeros(0, int), np.zeros(0, int)
    dst = [slice(max(0, o), n + min(0, o)) for o, n in zip(offset, shape)]
    src = [slice(max(0, -o), n - max(0, o)) for o, n in zip(offset, shape)]
    return idx[tuple(dst)].ravel(), idx[tuple(src)].ravel()


class _Stage:
    """One stage: a program node, its candidate positioner states and their arm joints."""

    def __init__(self, node: int, cands: np.ndarray, grid: bool, seg: int) -> None:
        self.node, self.cands, self.grid, self.seg = node, cands, grid, seg
        self.q = np.zeros((len(cands), 0))
        self.ok = np.zeros(len(cands), bool)
        self.cost = np.zeros(len(cands))
        self.sigma = np.zeros(len(cands))


def _pin(cell, prog, i: int, first: bool):
    """The value a fixed neighbour imposes on auto seam i's start (or end), else None."""
    segs = cell.segments
    j = i - 1 if first else i + 1
    if j < 0 or j >= len(segs) or segs[j].schedule.kind == "auto":
        return None
    D = prog.durations[j]
    return segs[j].schedule.at([D if first else 0.0], D)[0]


def _stages(cell, prog, mesh) -> list[_Stage]:
    """Stages in program order: grid stages along auto segments, fixed states elsewhere."""
    stages: list[_Stage] = []
    for i, s in enumerate(cell.segments):
        idx = np.flatnonzero(prog.seg == i)
        if not len(idx):
            continue
        if s.schedule.kind != "auto":
            th = s.schedule.at(prog.local[idx[[0, -1]]], prog.durations[i])
            stages += [_Stage(int(idx[0]), th[:1], False, i),
                       _Stage(int(idx[-1]), th[1:], False, i)]
            continue
        t = prog.local[idx]
        k = max(1, int(round((t[-1] - t[0]) / STAGE_SPACING_S)))
        picks = sorted({int(np.argmin(np.abs(t - x))) for x in np.linspace(t[0], t[-1], k + 1)})
        sew = not isinstance(s, TransitionSegment)
        for j, p in enumerate(picks):
            pin = None
            if sew and j == 0:
                pin = _pin(cell, prog, i, first=True)
            elif sew and j == len(picks) - 1:
                pin = _pin(cell, prog, i, first=False)
            stages.append(_Stage(int(idx[p]), mesh if pin is None else pin[None],
                                 pin is None, i))
    return stages


def _targets(cell, prog, node: int, cands: np.ndarray) -> np.ndarray:
    pos = cell.positioner
    T_wp = cell.T_world_temp @ forward_kinematics(pos.dh, cands, pos.T_last_pbase)
    return T_wp @ prog.T_pbase_needle[node]


def _seed(arm, cell, T: np.ndarray, order: np.ndarray, q_from) -> tuple[int, np.ndarray]:
    """Solve one candidate (tried in ``order``) from ``q_from`` or the cell's home."""
    from sewtwin.sim.coordinate import _first_solution

    home = cell.arm.home
    if q_from is None and home is not None:
        # every candidate from the home in one batch first: one IK each instead of
        # _first_solution's 32 starts each, candidate after candidate (a grid whose middle
        # the arm cannot reach took 11 s)
        H = np.repeat(np.asarray(home, float)[None], len(order), 0)
        q, ok, _ = arm.solve(T[order], H, max_iter=300, max_dq=0.1, damping=1e-3,
                             tol_pos=1e-6, tol_rot=1e-6)
        q, ok2, _ = arm.solve(T[order], q, tol_pos=1e-10, tol_rot=1e-10)
        inside = ok & ok2 & np.all((q >= arm.lower) & (q <= arm.upper), axis=1)
        if inside.any():
            j = int(np.argmax(inside))
            return int(order[j]), q[j]
    for c0 in order:
        try:
            if q_from is None:
                q = _first_solution(arm, cell, T[c0])
            else:
                q, ok, _ = arm.solve(T[c0:c0 + 1], q_from[None], max_iter=200, max_dq=0.05,
                                     damping=1e-4, tol_pos=1e-6, tol_rot=1e-6)
                q, ok, _ = arm.solve(T[c0:c0 + 1], q, tol_pos=_TOL, tol_rot=_TOL)
                if not ok[0]:
                    continue
                q = q[0]
        except ReachabilityError:
            continue
        return int(c0), q
    return -1, np.zeros(arm.n)


def _solve_stage(arm, cell, prog, st: _Stage, prev: _Stage | None, shape,
                 hint=None, turns: _Turns | None = None) -> None:
    """IK for every candidate of a stage, each kept on the branch of its warm start (one
    solve per pose class of ``turns``, copied to the class)."""
    T = _targets(cell, prog, st.node, st.cands)
    S = len(st.cands)
    q = np.zeros((S, arm.n))
    ok = np.zeros(S, bool)
    tried = np.zeros(S, bool)
    turns = turns if st.grid else None
    if prev is not None and prev.grid and st.grid:
        # warm starts only where the previous stage had a solution; the flood tries the
        # rest from their neighbours
        idx = np.arange(S) if turns is None else turns.rep
        idx = idx[prev.ok[idx]]
        qi, oki, _ = arm.solve(T[idx], prev.q[idx], tol_pos=_TOL, tol_rot=_TOL, max_iter=12,
                               patience=4)
        q[idx] = qi
        ok[idx] = oki & (np.abs(qi - prev.q[idx]).max(axis=1) < 0.5)
        tried[idx] = True
        if turns is not None:
            turns.spread(idx, q, ok, tried)
    if not ok.any():
        if prev is not None and prev.ok.any():
            best = int(np.argmin(np.where(prev.ok, prev.cost, np.inf)))
            th0, q_from = prev.cands[best], prev.q[best]
        else:
            th0 = st.cands[len(st.cands) // 2] if hint is None else hint
            q_from = None
        near = np.argsort(np.linalg.norm(st.cands - th0, axis=1))
        # the nearest candidates first, then a spread over the whole grid
        order = np.concatenate([near[:24], near[24::max(1, len(near) // 48)]])
        c0, q0 = _seed(arm, cell, T, order, q_from)
        tried[:] = False
        if c0 >= 0:
            q[c0], ok[c0] = q0, True
    if st.grid:
        _flood(arm, T, q, ok, shape, turns)
    st.q, st.ok = q, ok


def _flood(arm, T, q, ok, shape, turns: _Turns | None = None) -> None:
    """Solve unsolved grid points from solved axis neighbours, wave by wave (in place)."""
    m = len(shape)
    tried = ok.copy()
    if turns is not None:
        turns.spread(np.flatnonzero(ok), q, ok, tried)
    offsets = [tuple(d if a == ax else 0 for a in range(m)) for ax in range(m) for d in (-1, 1)]
    pairs = [_shift(shape, o) for o in offsets]
    while True:
        src = np.full(len(q), -1)
        for dst_i, src_i in pairs:
            take = ~tried[dst_i] & ok[src_i] & (src[dst_i] < 0)
            src[dst_i[take]] = src_i[take]
        front = np.flatnonzero(src >= 0)
        if not len(front):
            return
        if turns is not None:                         # one point per pose class
            front = front[np.unique(turns.key[front], return_index=True)[1]]
        qf, okf, _ = arm.solve(T[front], q[src[front]], tol_pos=_TOL, tol_rot=_TOL,
                               max_iter=12, patience=4)
        okf &= np.abs(qf - q[src[front]]).max(axis=1) < 0.5
        q[front], ok[front] = qf, okf
        tried[front] = True
        if turns is not None:
            turns.spread(front, q, ok, tried)


def _node_cost(arm, st: _Stage, spec: AutoSpec, weight: float, n_world):
    """Posture cost (inf where infeasible) and sigma of every candidate."""
    from sewtwin.sim.coordinate import NORMAL_REF_RAD, singularity_cost

    q = st.q
    m0 = spec.margin_rad
    lo = np.where(np.isfinite(arm.lower), q - arm.lower, np.inf)
    hi = np.where(np.isfinite(arm.upper), arm.upper - q, np.inf)
    w = spec.weights
    c = w["limits"] * np.sum(np.maximum(0, 1 - lo / m0) ** 2 + np.maximum(0, 1 - hi / m0) ** 2,
                             axis=1)
    sigma = arm.sigma_min(q)
    c = c + w["singularity"] * singularity_cost(sigma, arm.best_sigma())[0]
    if spec.prefer_normal is not None and n_world is not None:
        a = np.arccos(np.clip(n_world @ spec.prefer_normal, -1, 1))
        c = c + w["normal"] * (np.maximum(0, a - math.radians(spec.cone_deg))
                               / NORMAL_REF_RAD) ** 2
    inside = np.all((q >= arm.lower) & (q <= arm.upper), axis=1)
    return np.where(st.ok & inside, weight * c, np.inf), sigma


def _edges(a: _Stage, b: _Stage, dt: float, shape, h, vmax, v_arm, w_speed: float,
           w_cycle: float):
    """Yield (dst, src, cost) arrays of the allowed steps from stage a to stage b."""
    def cost(src, dst):
        # only between candidates that both have a solution
        live = np.isfinite(a.cost[src]) & np.isfinite(b.cost[dst])
        src, dst = src[live], dst[live]
        dth = b.cands[dst] - a.cands[src]
        dq = b.q[dst] - a.q[src]
        ok = np.all(np.abs(dth) <= SPEED_SHARE * vmax * dt + 1e-12, axis=1)
        ok &= np.abs(dq).max(axis=1) <= 0.3 + 2.0 * dt
        c = w_speed * np.sum((dq / max(dt, 1e-9)) ** 2, axis=1) * dt
        if w_cycle:
            c = c + w_cycle * np.maximum(np.max(np.abs(dth) / vmax, axis=1),
                                         np.max(np.abs(dq) / v_arm, axis=1))
        return dst[ok], src[ok], c[ok]

    if a.grid and b.grid:
        reach = np.floor(SPEED_SHARE * vmax * dt / h + 1e-9).astype(int)
        for off in itertools.product(*[range(-r, r + 1) for r in reach]):
            dst, src = _shift(shape, off)
            yield cost(src, dst)
    else:
        Sa, Sb = len(a.cands), len(b.cands)
        src, dst = np.repeat(np.arange(Sa), Sb), np.tile(np.arange(Sb), Sa)
        yield cost(src, dst)


@dataclass
class GridResult:
    """What the grid search chose.

    Attributes
    ----------
    theta : (N, m) ndarray, rad
        At every node: linear in time between the chosen stages on auto segments, the
        model's fixed values elsewhere (for :meth:`ThetaModel.fit`).
    q_first : (k,) ndarray, rad
        The arm's joints at the first node (its IK branch).
    bottleneck : float
        The largest smallest singular value over the sewing stages that any feasible
        sequence on the grid reaches (the max-min pass).
    sigma_floor : float
        ``KEEP * bottleneck``: the cheapest sequence was chosen among those that keep every
        sewing stage at least this far from a singularity.
    """

    theta: np.ndarray
    q_first: np.ndarray
    bottleneck: float
    sigma_floor: float


def grid_search(cell, prog, model, arm, hint=None, budgets=None, keep=None) -> GridResult:
    """The cheapest positioner motion on the grid among those that stay far from
    singularities.

    Two passes over the same stages: a max-min (bottleneck) dynamic program finds the
    largest smallest singular value over the sewing stages that any feasible sequence keeps;
    then the cheapest sequence (the posture cost) among those that keep every sewing stage
    within ``KEEP`` of it. Distance to singularities is so ranked first: a sum cost alone
    trades a few poor nodes for many slightly better ones.

    Parameters
    ----------
    cell : sewtwin.cell.Cell
        With its auto schedules.
    prog : sewtwin.sim.coordinate._Program
    model : sewtwin.sim._coordmodel.ThetaModel
    arm : sewtwin.sim.batchkin.BatchArm
    hint : (N, m) ndarray, optional, rad
        The cell's own schedule at every node (feasible or not): where to seed the first
        IK solution of a stage that has no warm start.
    budgets : dict of int to float, optional, s
        Per retimed transition (segment index): the time its positioner may take (its steps
        are limited as if the transition lasted this long instead of its reference
        duration).

    Returns
    -------
    GridResult

    Raises
    ------
    ReachabilityError
        No sequence of grid states keeps the arm on the path within its limits.
    """
    pos = cell.positioner
    specs = {i: (s.schedule.auto or AutoSpec()) if s.schedule.kind == "auto" else AutoSpec()
             for i, s in enumerate(cell.segments)}
    # a finer grid only when the coarse one finds no way: with three joints 1400 states are
    # steps of about 0.6 rad, which can miss every state the arm reaches at some stage
    for states in (MAX_STATES,) + ((4 * MAX_STATES,) if pos.n_joints > 2 else ()):
        axes, mesh = _grid(pos.lower, pos.upper, states)
        shape = tuple(len(a) for a in axes)
        h = np.array([a[1] - a[0] for a in axes])
        stages = _stages(cell, prog, mesh)
        _evaluate(cell, prog, arm, stages, specs, shape, hint, _Turns(_turn_keys(axes, mesh)))
        steps = _step_sets(cell, prog, arm, stages, specs, shape, h, budgets or {})
        bottleneck = _bottleneck(prog, stages, steps)
        if bottleneck >= 0:
            break
    if bottleneck < 0:
        _unreachable(cell, prog, stages)
    floor = (KEEP if keep is None else keep) * bottleneck
    if floor > 0:
        for st in stages:
            if prog.sewing[st.node]:
                st.cost = np.where(st.sigma >= floor, st.cost, np.inf)
    path = _cheapest(stages, steps)
    theta_st = np.array([st.cands[j] for st, j in zip(stages, path)])
    theta = model.theta(np.zeros(model.n_c)).copy()
    for i in model.blocks:
        ks = [k for k, st in enumerate(stages) if st.seg == i]
        # the neighbours' chosen ends bracket a transition's own stages
        ks = sorted(set(ks) | {k - 1 for k in ks[:1] if k > 0} |
                    {k + 1 for k in ks[-1:] if k + 1 < len(stages)})
        idx = np.flatnonzero(prog.seg == i)
        ts = prog.t[[stages[k].node for k in ks]]
        for j in range(pos.n_joints):
            theta[idx, j] = np.interp(prog.t[idx], ts, theta_st[ks, j])
    return GridResult(theta=theta, q_first=stages[0].q[path[0]], bottleneck=float(bottleneck),
                      sigma_floor=float(floor))


def _evaluate(cell, prog, arm, stages, specs, shape, hint=None, turns=None) -> None:
    """IK, node costs and singular values of every candidate of every stage (in place)."""
    pos = cell.positioner
    prev = None
    for k, st in enumerate(stages):
        _solve_stage(arm, cell, prog, st, prev, shape,
                     None if hint is None else hint[st.node], turns)
        t = prog.t[st.node]
        span = 0.5 * ((prog.t[stages[k + 1].node] - t if k + 1 < len(stages) else 0.0)
                      + (t - prog.t[stages[k - 1].node] if k else 0.0))
        n_world = None
        if specs[st.seg].prefer_normal is not None and prog.sewing[st.node]:
            T_wp = cell.T_world_temp @ forward_kinematics(pos.dh, st.cands, pos.T_last_pbase)
            n_world = T_wp[:, :3, :3] @ prog.n_pbase[st.node]
        st.cost, st.sigma = _node_cost(arm, st, specs[st.seg], max(span, 1e-3), n_world)
        prev = st


def _step_sets(cell, prog, arm, stages, specs, shape, h, budgets=None) -> list:
    """Per stage pair: the allowed steps as (dst, src, cost) arrays."""
    vmax = cell.positioner.max_velocity
    budgets = budgets or {}
    out = []
    for k in range(1, len(stages)):
        a, b = stages[k - 1], stages[k]
        dt = prog.t[b.node] - prog.t[a.node]
        for j in {a.seg, b.seg} & set(budgets):
            dt *= budgets[j] / prog.durations[j]   # the transition on its budget's clock
        # in a retimed transition a step costs the time it needs at full joint speed
        w_cycle = max([specs[j].weights["cycle"] for j in range(a.seg, b.seg + 1)
                       if isinstance(cell.segments[j], TransitionSegment)
                       and cell.segments[j].duration_auto] or [0.0])
        w_speed = specs[b.seg].weights["speed"]
        steps = [(d, s_, c) for d, s_, c in _edges(a, b, dt, shape, h, vmax, arm.velocity,
                                                   w_speed, w_cycle)]
        out.append(tuple(np.concatenate([x[j] for x in steps]) for j in range(3)))
    return out


def _bottleneck(prog, stages, steps) -> float:
    """The largest over feasible sequences of the smallest sewing-stage sigma (-1: none)."""
    def score(st):
        ok = np.isfinite(st.cost)
        return np.where(ok, st.sigma if prog.sewing[st.node] else np.inf, -1.0)

    V = score(stages[0])
    for (dst, src, _), b in zip(steps, stages[1:]):
        best = np.full(len(b.cands), -1.0)
        np.maximum.at(best, dst, V[src])
        V = np.minimum(best, score(b))
    return float(V.max())


def _cheapest(stages, steps) -> list[int]:
    """The candidate index per stage of the cheapest feasible sequence."""
    V = stages[0].cost.copy()
    back = []
    for (dst, src, cost), b in zip(steps, stages[1:]):
        tot = V[src] + cost
        order = np.lexsort((tot, dst))               # per destination, cheapest first
        first = order[np.unique(dst[order], return_index=True)[1]]
        best = np.full(len(b.cands), np.inf)
        arg = np.zeros(len(b.cands), int)
        best[dst[first]], arg[dst[first]] = tot[first], src[first]
        V = best + b.cost
        back.append(arg)
    path = [int(np.argmin(V))]
    for arg in reversed(back):
        path.append(int(arg[path[-1]]))
    return path[::-1]


def _unreachable(cell, prog, stages):
    dead = next((k for k, s in enumerate(stages) if not np.isfinite(s.cost).any()), None)
    where = (": every stage has positioner angles that keep the arm within reach and limits, "
             "but no sequence of them within 80 % of the positioner's speed limits keeps the "
             "arm on one IK branch") if dead is None else \
        f": no positioner angle on the grid keeps node {stages[dead].node} (segment " \
        f"'{cell.segments[stages[dead].seg].name}', {float(prog.local[stages[dead].node]):.2f} " \
        f"s into it) within the arm's reach and limits"
    raise ReachabilityError("no positioner motion keeps the arm on its path" + where,
                            file=cell.path,
                            field="segments" if dead is None else f"segments[{stages[dead].seg}]")
