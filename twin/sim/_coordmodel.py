"""The positioner's motion as an affine map of a few spline coefficients.

theta at every node of the program is ``M c + b`` (:class:`ThetaModel`):

- an auto seam: a clamped cubic B-spline of its local time (knots ``KNOT_SPACING_S`` apart),
  so theta is C2 along the seam;
- an auto transition: the quintic Hermite blend through its neighbours' theta, theta' and
  theta'' (C2 across both ends) plus interior cubic B-spline bumps (the basis functions whose
  value and first two derivatives vanish at both ends), so the optimiser can shape the
  positioner's path between the seams without breaking the joins;
- a fixed schedule: constant (``b``); a fixed ``blend`` still takes its end speeds and
  accelerations from its neighbours, as the planner does.

The positioner's limits are linear in c: the control polygon of a B-spline bounds the curve
and its derivatives (position, speed and acceleration limits on the seams); transition nodes
are bounded pointwise (their speeds are left to the retiming when the duration is auto).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.interpolate import BPoly, BSpline

from sewtwin.cell import SewSegment, TransitionSegment
from sewtwin.sim.timeopt import _basis

__all__ = ["ThetaModel", "KNOT_SPACING_S", "TRANSITION_KNOT_SPACING_S", "SumCurve"]

#: Knot spacing (s) of an auto seam's theta(t) spline.
KNOT_SPACING_S = 1.0
#: Knot spacing (s, reference time) of an auto transition's interior bumps.
TRANSITION_KNOT_SPACING_S = 0.5
#: A transition's positions are bounded at its nodes this far inside the positioner's
#: range (rad): between nodes (0.1 s apart, more of the reference clock once retimed) the
#: curve can bulge by about a (dt/2)^2 / 2, a few thousandths at 2 rad/s^2.
TRANSITION_ROOM_RAD = 0.02
#: Share of the positioner's speed and acceleration limits a transition of fixed duration
#: beside an auto seam may use at the optimiser's nodes (0.2 s apart): between them its
#: blend, which takes the seam's end speed, bulges past a limit held at the nodes alone (the
#: hat's blend before an auto brim on a 0.6 rad/s positioner: 0.6016 rad/s).
FIXED_TRANSITION_SHARE = 0.98
#: Share of the positioner's speed limit an auto seam's control polygon may use: SLSQP
#: meets its constraints within about 1e-6, and a seam at its limit plus that read as past it
#: to the twin (it checks node-to-node speeds strictly), which then slowed the seam and broke
#: the feed's Jacobian check where the slow-down starts (hat, positioner at 0.5 rad/s).
SEAM_SHARE = 1.0 - 1e-4


def _clamped_knots(duration: float, spacing: float) -> np.ndarray:
    spans = max(1, math.ceil(duration / spacing - 1e-9))
    return np.concatenate([[0.0] * 3, np.linspace(0.0, duration, spans + 1), [duration] * 3])


def _hermite5(duration: float, tau, nu: int = 0) -> np.ndarray:
    """Quintic Hermite basis (n, 2, 3): weight of (end, derivative order) at tau (n,)."""
    tau = np.clip(np.asarray(tau, float), 0.0, duration)
    out = np.empty((len(tau), 2, 3))
    for e in range(2):
        for o in range(3):
            y = np.zeros((2, 3))
            y[e, o] = 1.0
            bp = BPoly.from_derivatives([0.0, duration], y)
            out[:, e, o] = (bp.derivative(nu) if nu else bp)(tau)
    return out


class SumCurve:
    """A sum of curves t -> (n, m), each with ``derivative(k)``; a schedule's spline."""

    def __init__(self, parts) -> None:
        self.parts = list(parts)

    def __call__(self, t) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, float))
        return sum(np.asarray(p(t), float).reshape(len(t), -1) for p in self.parts)

    def derivative(self, k: int = 1) -> "SumCurve":
        return SumCurve([p.derivative(k) for p in self.parts])


class _Columns:
    """Per-joint scalar curves as one (n, m) curve."""

    def __init__(self, cols) -> None:
        self.cols = list(cols)

    def __call__(self, t) -> np.ndarray:
        return np.column_stack([c(t) for c in self.cols])

    def derivative(self, k: int = 1) -> "_Columns":
        return _Columns([c.derivative(k) for c in self.cols])


class ThetaModel:
    """theta at every node (N, m) as ``M c + b`` of the auto segments' coefficients c.

    Parameters
    ----------
    cell : sewtwin.cell.Cell
    prog : sewtwin.sim.coordinate._Program
    """

    def __init__(self, cell, prog) -> None:
        self.cell, self.prog = cell, prog
        m = self.m = cell.positioner.n_joints
        # segment -> (knots, offset in c, first basis column, basis count)
        self.blocks: dict[int, tuple[np.ndarray, int, int, int]] = {}
        off = 0
        for i, s in enumerate(cell.segments):
            if s.schedule.kind != "auto":
                continue
            D = prog.durations[i]
            if isinstance(s, SewSegment):
                knots = _clamped_knots(D, KNOT_SPACING_S)
                first, count = 0, len(knots) - 4
            else:
                knots = _clamped_knots(D, TRANSITION_KNOT_SPACING_S)
                first, count = 3, max(0, len(knots) - 4 - 6)
            self.blocks[i] = (knots, off, first, count)
            off += count * m
        self.n_c = off
        N = len(prog.t)
        self.M = np.zeros((N, m, off))
        self.b = np.zeros((N, m))
        self.transition_derivs: dict[int, tuple] = {}
        for i, s in enumerate(cell.segments):
            idx = np.flatnonzero(prog.seg == i)
            if isinstance(s, SewSegment):
                M, b = self._seam(i, prog.local[idx], 0)
            else:
                M, b = self._transition(i, prog.local[idx], 0)
                (M1, b1), (M2, b2) = (self._transition(i, prog.local[idx], nu)
                                      for nu in (1, 2))
                if prog.rate is not None:
                    # a time law: theta(tau(t)), so d/dt = tau' d/dtau and
                    # d2/dt2 = tau'^2 d2/dtau2 + tau'' d/dtau
                    r, rd = prog.rate[idx], prog.rate_d[idx]
                    M2, b2 = (r ** 2)[:, None, None] * M2 + rd[:, None, None] * M1, \
                        (r ** 2)[:, None] * b2 + rd[:, None] * b1
                    M1, b1 = r[:, None, None] * M1, r[:, None] * b1
                self.transition_derivs[i] = (idx, (M1, b1), (M2, b2))
            self.M[idx], self.b[idx] = M, b

    @property
    def auto_seams(self) -> list[int]:
        """Indices of the auto sewing segments."""
        return [i for i in self.blocks if isinstance(self.cell.segments[i], SewSegment)]

    def coef_slice(self, i: int, j: int) -> slice:
        """Coefficients of joint j of auto segment i in c."""
        _, off, _, count = self.blocks[i]
        return slice(off + j * count, off + (j + 1) * count)

    def _block_basis(self, i: int, t, nu: int) -> np.ndarray:
        knots, _, first, count = self.blocks[i]
        return _basis(knots, t, nu)[:, first:first + count]

    def _spread(self, i: int, B: np.ndarray) -> np.ndarray:
        """(n, K) basis of block i -> (n, m, n_c) affine rows."""
        M = np.zeros((len(B), self.m, self.n_c))
        for j in range(self.m):
            M[:, j, self.coef_slice(i, j)] = B
        return M

    def _seam(self, i: int, t, nu: int):
        s = self.cell.segments[i]
        if i in self.blocks:
            return self._spread(i, self._block_basis(i, t, nu)), np.zeros((len(t), self.m))
        return np.zeros((len(t), self.m, self.n_c)), \
            s.schedule.derivative(t, self.prog.durations[i], nu)

    def end(self, i: int, at_end: bool, order: int) -> tuple[np.ndarray, np.ndarray]:
        """(M (m, n_c), b (m,)) of the ``order``-th derivative of a seam's theta at its
        start or end."""
        t = [self.prog.durations[i] if at_end else 0.0]
        M, b = self._seam(i, t, order)
        return M[0], b[0]

    def _transition(self, i: int, tau, nu: int):
        s = self.cell.segments[i]
        D = self.prog.durations[i]
        sched = s.schedule
        n = len(tau)
        if sched.kind not in ("auto", "blend"):
            return np.zeros((n, self.m, self.n_c)), sched.derivative(tau, D, nu)
        H = _hermite5(D, tau, nu)
        M = np.zeros((n, self.m, self.n_c))
        b = np.zeros((n, self.m))
        for e, (nb, at_end) in enumerate(((i - 1, True), (i + 1, False))):
            for o in range(3):
                if sched.kind == "blend" and o == 0:
                    Me, be = np.zeros((self.m, self.n_c)), \
                        np.asarray(sched.theta_a if e == 0 else sched.theta_b, float)
                else:
                    Me, be = self.end(nb, at_end, o)
                M += H[:, e, o, None, None] * Me[None]
                b += H[:, e, o, None] * be[None]
        if i in self.blocks:
            M += self._spread(i, self._block_basis(i, tau, nu))
        return M, b

    def theta(self, c) -> np.ndarray:
        """(N, m) rad at every node."""
        return np.einsum("nmc,c->nm", self.M, c) + self.b

    def curves(self, c) -> dict[int, object]:
        """theta(t) of every auto segment (local time, reference time for transitions) as a
        curve with ``derivative(k)``: a BSpline for seams, a quintic blend plus bumps for
        transitions."""
        out = {}
        for i, (knots, _, first, count) in self.blocks.items():
            C = np.zeros((len(knots) - 4, self.m))
            for j in range(self.m):
                C[first:first + count, j] = c[self.coef_slice(i, j)]
            spl = BSpline(knots, C, 3)
            if isinstance(self.cell.segments[i], SewSegment):
                out[i] = spl
                continue
            D = self.prog.durations[i]
            ends = [[self.end(i - 1, True, o), self.end(i + 1, False, o)] for o in range(3)]
            cols = []
            for j in range(self.m):
                y = [[float(ends[o][e][0][j] @ c + ends[o][e][1][j]) for o in range(3)]
                     for e in range(2)]
                cols.append(BPoly.from_derivatives([0.0, D], y))
            out[i] = SumCurve([_Columns(cols), spl])
        return out

    # ---------------------------------------------------------------- constraints
    def linear_constraints(self, retimed: set,
                           transition_share: float = FIXED_TRANSITION_SHARE
                           ) -> tuple[tuple, tuple, list]:
        """Inequalities ``A c + a >= 0``, equalities ``E c + e = 0`` and bounds on c.

        Parameters
        ----------
        retimed : set of int
            Transitions whose duration is auto: their speeds and accelerations are left to
            the retiming, only their positions are bounded here.
        transition_share : float
            Share of the speed and acceleration limits the other transitions' nodes may use
            (their limits hold at the nodes only; a share below 1 leaves room between them).
        """
        pos = self.cell.positioner
        vmax, amax = pos.max_velocity, pos.acceleration_limits
        lo, hi = pos.lower, pos.upper
        rows, rhs = [], []
        bounds = [(None, None)] * self.n_c
        for i in self.auto_seams:
            knots, _, _, K = self.blocks[i]
            # derivative control points: d_k = 3 (c_{k+1} - c_k) / (t_{k+4} - t_{k+1}), ...
            h1 = knots[4:4 + K - 1] - knots[1:1 + K - 1]
            D1 = np.zeros((K - 1, K))
            D1[np.arange(K - 1), np.arange(K - 1)] = -3.0 / h1
            D1[np.arange(K - 1), np.arange(1, K)] = 3.0 / h1
            h2 = knots[4:4 + K - 2] - knots[2:2 + K - 2]
            D2 = np.zeros((K - 2, K - 1))
            D2[np.arange(K - 2), np.arange(K - 2)] = -2.0 / h2
            D2[np.arange(K - 2), np.arange(1, K - 1)] = 2.0 / h2
            for j in range(self.m):
                sl = self.coef_slice(i, j)
                for k in range(sl.start, sl.stop):
                    bounds[k] = (lo[j], hi[j])
                for Dk, lim in ((D1, SEAM_SHARE * vmax[j]), (D2 @ D1, amax[j])):
                    R = np.zeros((len(Dk), self.n_c))
                    R[:, sl] = Dk
                    rows.extend([-R, R])
                    rhs.extend([np.full(len(Dk), lim)] * 2)
        for i, (idx, (M1, b1), (M2, b2)) in self.transition_derivs.items():
            Mt, bt = self.M[idx], self.b[idx]
            # bounded at the nodes, with room for the curve between them
            terms = [(Mt, bt, lo + TRANSITION_ROOM_RAD, hi - TRANSITION_ROOM_RAD)]
            if i not in retimed:
                v_t, a_t = transition_share * vmax, transition_share * amax
                terms += [(M1, b1, -v_t, v_t), (M2, b2, -a_t, a_t)]
            for Mx, bx, lx, hx in terms:
                if not np.any(Mx):
                    continue
                for j in range(self.m):
                    rows.extend([Mx[:, j], -Mx[:, j]])
                    rhs.extend([bx[:, j] - lx[j], hx[j] - bx[:, j]])
        A = np.vstack(rows) if rows else np.zeros((0, self.n_c))
        a = np.concatenate(rhs) if rhs else np.zeros(0)
        E, e = self._joins()
        return (A, a), (E, e), bounds

    def _joins(self) -> tuple[np.ndarray, np.ndarray]:
        """Seams join each other (C2) and a fixed transition beside them (its end value)."""
        segs = self.cell.segments
        rows, rhs = [], []
        auto = set(self.auto_seams)
        for i in range(1, len(segs)):
            a, b = segs[i - 1], segs[i]
            if isinstance(a, SewSegment) and isinstance(b, SewSegment):
                if (i - 1) not in auto and i not in auto:
                    continue
                for o in range(3):
                    Ma, ba = self.end(i - 1, True, o)
                    Mb, bb = self.end(i, False, o)
                    rows.append(Ma - Mb)
                    rhs.append(ba - bb)
                continue
            if isinstance(b, TransitionSegment) and (i - 1) in auto and b.schedule.kind != "auto":
                D = self.prog.durations[i]
                Ms, bs = self.end(i - 1, True, 0)
                rows.append(Ms)
                rhs.append(bs - b.schedule.at([0.0], D)[0])
            if isinstance(a, TransitionSegment) and i in auto and a.schedule.kind != "auto":
                D = self.prog.durations[i - 1]
                Ms, bs = self.end(i, False, 0)
                rows.append(Ms)
                rhs.append(bs - a.schedule.at([D], D)[0])
        if not rows:
            return np.zeros((0, self.n_c)), np.zeros(0)
        return np.vstack(rows), np.concatenate(rhs)

    def fit(self, theta_nodes: np.ndarray) -> np.ndarray:
        """Least-squares coefficients whose auto segments pass near ``theta_nodes`` (N, m),
        meeting the joins exactly (:meth:`linear_constraints`' equalities)."""
        rows = np.isin(self.prog.seg, list(self.blocks))
        # the shape spelled out: with no auto segment (n_c == 0) -1 cannot be inferred
        A = self.M[rows].reshape(int(rows.sum()) * self.m, self.n_c)
        y = (theta_nodes[rows] - self.b[rows]).ravel()
        # a whisper of ridge keeps bumps that no node sees at zero
        A = np.vstack([A, 1e-6 * np.eye(self.n_c)])
        y = np.concatenate([y, np.zeros(self.n_c)])
        E, e = self._joins()
        if not len(E):
            return np.linalg.lstsq(A, y, rcond=None)[0]
        # equality-constrained least squares through its KKT system
        K = np.block([[A.T @ A, E.T], [E, np.zeros((len(E), len(E)))]])
        rhs = np.concatenate([A.T @ y, -e])
        return np.linalg.lstsq(K, rhs, rcond=None)[0][:self.n_c]
