"""Lift the worst posture at a fixed cycle: the coordinated-motion optimiser's last step.

The posture cost (:class:`sewtwin.sim.coordinate._Cost`) is a sum over the program's nodes:
it trades a few poor nodes for many good ones, so its optimum can still sew a node or two
close to a singularity. After the transitions are timed (their time laws fixed), this step
maximises the smallest singular value of the arm's Jacobian over the sewing nodes,

    maximise  s   subject to   sigma_i(c) >= s             at every sewing node,
                               the arm's joint speeds and accelerations within their limits
                                   (the twin's joint spline through the samples),
                               every joint no nearer its limits than before (a soft-max),
                               the positioner's position, speed and acceleration limits,

over the same spline coefficients c, with the posture cost kept as a small tie-breaker. The
transitions keep their time laws, so the cycle time does not change: the motion only moves
where, within that cycle, the positioner spends its range. Aggregated constraints use the
Kreisselmeier-Steinhauser soft maximum, shifted so that it equals the true maximum at the
start; the limits are enforced exactly afterwards (the transitions are retimed again).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize

__all__ = ["lift_worst_posture", "spline_operators", "soft_max"]

#: Weight of the posture cost against the worst singular value (relative to the start).
TIE_BREAK = 0.01
#: Sharpness of the soft maximum (1 / the units of its argument).
KS_RHO = 60.0
#: Share of the speed and acceleration limits the lifted motion may use at the nodes: what
#: passes between them is left to the retiming that follows, which then need not slow down.
LIMIT_SHARE = 0.98


def spline_operators(t, sewing) -> tuple[np.ndarray, np.ndarray]:
    """Speed and acceleration of the twin's joint spline as linear maps of the node values.

    :func:`sewtwin.sim.feasibility.joint_spline` is linear in the joints, so applying it to
    the identity gives its derivatives' operators: speeds at the nodes and midpoints,
    accelerations just inside both ends of every interval (a cubic's acceleration is linear
    in between, so these bound it).

    Parameters
    ----------
    t : (N,) array_like, s
    sewing : (N,) array_like of bool

    Returns
    -------
    V : (2N - 1, N) ndarray, 1/s
    A : (2N - 2, N) ndarray, 1/s^2
    """
    from sewtwin.sim.feasibility import joint_spline

    t = np.asarray(t, float)
    N = len(t)
    sp = joint_spline(t, np.eye(N), sewing)
    mid = 0.5 * (t[1:] + t[:-1])
    tv = np.sort(np.concatenate([t, mid]))
    eps = 1e-9 * np.diff(t)
    ta = np.concatenate([t[:-1] + eps, t[1:] - eps])
    return sp(tv, 1), sp(ta, 2)


def soft_max(x: np.ndarray, rho: float = KS_RHO) -> tuple[float, np.ndarray]:
    """Kreisselmeier-Steinhauser soft maximum of x (any shape) and its gradient (x's shape).

    ``max(x) <= KS(x) <= max(x) + log(x.size) / rho``.
    """
    m = float(np.max(x))
    e = np.exp(rho * (x - m))
    tot = float(e.sum())
    return m + np.log(tot) / rho, e / tot


def lift_worst_posture(cell, prog, model, arm, c0, q0, *, v_arm, a_arm, margin_floor,
                       max_iter: int = 15):
    """Maximise the smallest sewing singular value at fixed transition timing.

    Parameters
    ----------
    cell : sewtwin.cell.Cell
        Its auto transitions no longer ``duration_auto`` (their time laws fixed in ``prog``).
    prog : sewtwin.sim.coordinate._Program
        Built with the transitions' time laws (the nodes the twin will run).
    model : sewtwin.sim._coordmodel.ThetaModel
        On ``prog``.
    arm : sewtwin.sim.batchkin.BatchArm
    c0 : (n_c,) ndarray
        The start (the posture cost's optimum, re-fitted to ``prog``).
    q0 : (N, k) ndarray, rad
        The arm's joints at c0 (IK warm starts).
    v_arm, a_arm : (k,) ndarray
        Joint speed (rad/s) and acceleration (rad/s^2) limits.
    margin_floor : float, rad
        Every joint keeps at least this distance from its limits.
    max_iter : int
        SLSQP iterations.

    Returns
    -------
    c, q : ndarray
        The best feasible point found (c0, q0 when none beats it).
    info : dict
        ``sigma_before``, ``sigma_after``, ``iterations``, ``evaluations``, ``message``.
    """
    from sewtwin.sim.coordinate import _Cost

    cost = _Cost(cell, prog, model, arm)
    start = cost.start(c0, q0)
    f0 = max(abs(start.total), 1e-9)
    sb = cost.sigma_best
    Vop, Aop = spline_operators(prog.t, prog.sewing)
    sew = prog.sewing
    lo, hi = arm.lower, arm.upper
    fin_lo, fin_hi = np.isfinite(lo), np.isfinite(hi)
    k = arm.n
    (A, a), (E, e), bounds = model.linear_constraints(set(), transition_share=LIMIT_SHARE)
    n_c = model.n_c

    def limits(q, Qc):
        """Soft-max of the arm's speed, acceleration and limit-distance ratios (3,) and
        their Jacobians (3, n_c)."""
        out, jac = [], []
        for op, lim in ((Vop, v_arm), (Aop, a_arm)):
            r = (op @ q) / lim                                   # (n_eval, k)
            x = np.concatenate([r, -r])
            ks, w = soft_max(x)
            W = (w[:len(r)] - w[len(r):]) / lim                  # d ks / d (op q)
            out.append(ks)
            jac.append(np.einsum("nk,nkc->c", op.T @ W, Qc))
        # joint-limit distance: (floor - distance) / floor, soft-max <= 0
        g_lo = np.where(fin_lo, margin_floor - (q - lo), -np.inf)
        g_hi = np.where(fin_hi, margin_floor - (hi - q), -np.inf)
        x = np.concatenate([g_lo, g_hi]) / margin_floor
        ks, w = soft_max(np.where(np.isfinite(x), x, -1e3))
        W = (w[:len(q)] - w[len(q):]) / margin_floor             # d ks / d q
        out.append(ks)
        jac.append(np.einsum("nk,nkc->c", -W, Qc))
        return np.array(out), np.array(jac)

    state = {}

    def evaluate(x):
        key = x.tobytes()
        if state.get("key") == key:
            return state["out"]
        c, s = x[:n_c], x[n_c]
        f, g, sig, dsig = cost.evaluate(c)
        if f >= 1e5:                                  # lost the arm: steer back
            out = (f, np.append(g, 0.0), np.full(int(sew.sum()), -1.0),
                   np.zeros((int(sew.sum()), n_c + 1)), np.full(3, 1e3), np.zeros((3, n_c)))
        else:
            Qc = np.einsum("nkm,nmc->nkc", cost.G, model.M)
            ks, dks = limits(cost.q, Qc)
            obj = -s / sb + TIE_BREAK * f / f0
            gobj = np.append(TIE_BREAK * g / f0, -1.0 / sb)
            dsig_x = np.hstack([dsig, -np.ones((len(sig), 1))])
            out = (obj, gobj, sig - s, dsig_x, ks, dks)
        state.update(key=key, out=out)
        return out

    # the soft maxima are shifted to equal the true maxima at the start; a start already
    # past a limit keeps its level (the retiming that follows enforces the limits)
    sig0 = cost.evaluate(c0)[2]
    q_start = cost.q.copy()
    ks0, _ = limits(q_start, np.einsum("nkm,nmc->nkc", cost.G, model.M))
    true0 = np.array([np.abs(Vop @ q_start / v_arm).max(), np.abs(Aop @ q_start / a_arm).max(),
                      _limit_ratio(q_start, lo, hi, margin_floor)])
    cap = np.maximum(true0, [LIMIT_SHARE, LIMIT_SHARE, 0.0]) + (ks0 - true0)
    x0 = np.append(c0, float(sig0.min()))
    cons = [{"type": "ineq", "fun": lambda x: evaluate(x)[2],
             "jac": lambda x: evaluate(x)[3]},
            {"type": "ineq", "fun": lambda x: cap - evaluate(x)[4],
             "jac": lambda x: np.hstack([-evaluate(x)[5], np.zeros((3, 1))])}]
    if len(A):
        Ax = np.hstack([A, np.zeros((len(A), 1))])
        cons.append({"type": "ineq", "fun": lambda x: Ax @ x + a, "jac": lambda x: Ax})
    if len(E):
        Ex = np.hstack([E, np.zeros((len(E), 1))])
        cons.append({"type": "eq", "fun": lambda x: Ex @ x + e, "jac": lambda x: Ex})
    best = {"s": float(sig0.min()), "x": x0.copy(), "q": q_start}
    tol = 1e-6

    def fun(x):
        # the best point is the one whose smallest sigma (not s, SLSQP's device for it) is
        # largest among those within the limits; iterates are seldom exactly on s
        out = evaluate(x)
        if out[0] < 1e5:
            ok = np.all(out[4] <= cap + 1e-3)
            if len(A):
                ok &= bool(np.min(A @ x[:n_c] + a) >= -tol)
            if len(E):
                ok &= bool(np.max(np.abs(E @ x[:n_c] + e)) <= tol)
            s_true = float(np.min(out[2]) + x[n_c])
            if ok and s_true > best["s"] + 1e-9:
                best.update(s=s_true, x=x.copy(), q=cost.q.copy())
        return out[0], out[1]

    res = minimize(fun, x0, jac=True, method="SLSQP",
                   bounds=list(bounds) + [(0.0, None)], constraints=cons,
                   options={"maxiter": max_iter, "ftol": 1e-6})
    c = best["x"][:n_c]
    info = {"sigma_before": float(sig0.min()), "sigma_after": best["s"],
            "iterations": int(res.nit), "evaluations": cost.evaluations,
            "message": str(res.message)}
    return c, best["q"], info


def _limit_ratio(q, lo, hi, floor) -> float:
    d = np.minimum(np.where(np.isfinite(lo), q - lo, np.inf),
                   np.where(np.isfinite(hi), hi - q, np.inf))
    return float(np.max((floor - d) / floor))
