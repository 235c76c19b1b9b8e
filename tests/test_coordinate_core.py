"""Coordinated motion, the fast parts: batched kinematics, the smooth time-optimal law, the
theta model, the cost's gradient, the cell keys and the planner's hooks."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from sewtwin.cell import BUILTIN_HAT, AutoSpec, Schedule, load_cell
from sewtwin.errors import ConfigError, PlanningError
from sewtwin.plan import make_plan, plan_cell
from sewtwin.sim.timeopt import path_limits_ratio, time_optimal_law


@pytest.fixture(scope="module")
def hat():
    return load_cell(None)


@pytest.fixture(scope="module")
def arm(hat):
    from sewtwin.sim.coordinate import _arm

    return _arm(hat)


# ----------------------------------------------------------------------- batched kinematics
def test_batch_arm_matches_the_chain_and_its_derivatives(hat, arm):
    rng = np.random.default_rng(1234)
    q = rng.uniform(arm.lower, arm.upper, (40, arm.n))
    J, T, (z, _) = arm.jacobian(q)
    for i in range(5):
        J1, T1 = arm.chain.jacobian(q[i], hat.arm.T_flange_needle)   # base = world here
        np.testing.assert_allclose(J[i], J1, atol=1e-14)
        np.testing.assert_allclose(T[i], T1, atol=1e-14)
    # dJ/dq against central differences
    H = arm.hessian(J, z)
    h = 1e-6
    for j in range(arm.n):
        dq = np.zeros(arm.n)
        dq[j] = h
        num = (arm.jacobian(q + dq)[0] - arm.jacobian(q - dq)[0]) / (2 * h)
        np.testing.assert_allclose(H[:, j], num, atol=1e-8)
    # sigma_min against numpy's SVD, its gradient against central differences
    sigma, dsig = arm.sigma_min(q, gradient=True)
    np.testing.assert_allclose(sigma, np.linalg.svd(J, compute_uv=False)[:, -1], atol=1e-12)
    num = np.stack([(arm.sigma_min(q + h * e) - arm.sigma_min(q - h * e)) / (2 * h)
                    for e in np.eye(arm.n)], axis=1)
    np.testing.assert_allclose(dsig, num, atol=2e-6)


def test_batch_ik_round_trip(arm):
    rng = np.random.default_rng(1234)
    q_true = rng.uniform(-1.0, 1.0, (200, arm.n))
    T = arm.forward(q_true)
    q, ok, err = arm.solve(T, q_true + rng.normal(0, 0.05, q_true.shape))
    assert ok.mean() > 0.97                     # a few random poses sit near a singularity
    np.testing.assert_allclose(arm.forward(q[ok]), T[ok], atol=1e-10)
    assert err[ok].max() <= 1e-11


def test_best_sigma_bounds_every_sampled_posture(arm):
    rng = np.random.default_rng(1234)
    q = rng.uniform(arm.lower, arm.upper, (5000, arm.n))
    best = arm.best_sigma()
    assert arm.sigma_min(q).max() <= best + 1e-12
    assert best > 0.9 * arm.sigma_min(q).max()


# ----------------------------------------------------------------------- time-optimal law
def _smooth_path(seed: int = 1234, d: int = 4, S: float = 4.0):
    rng = np.random.default_rng(seed)
    a, w, ph = rng.uniform(0.3, 1.0, d), rng.uniform(0.5, 1.5, d), rng.uniform(0, 6, d)
    s = np.linspace(0, S, 201)
    f = a * np.sin(np.outer(s, w) + ph)
    bc = ((1, a * w * np.cos(ph)), (1, a * w * np.cos(w * S + ph)))
    return CubicSpline(s, f, bc_type=bc), S


def test_time_optimal_law_keeps_limits_and_joins_at_the_reference_speed():
    sp, S = _smooth_path()
    vmax, amax = np.array([1.0, 1.5, 2.0, 1.0]), np.array([2.0, 2.0, 3.0, 2.0])
    sol = time_optimal_law(lambda s, nu: sp(s, nu), S, vmax, amax)
    law = sol.law
    assert sol.duration < S                       # faster than the reference timing
    # an independent check: s(t) differentiated by finite differences, not the law's own
    t = np.linspace(0, law.duration, 20001)
    s = law(t)
    sd, sdd = np.gradient(s, t), np.gradient(np.gradient(s, t), t)
    qd = sp(s, 1) * sd[:, None]
    qdd = sp(s, 1) * sdd[:, None] + sp(s, 2) * sd[:, None] ** 2
    inner = slice(5, -5)
    assert np.all(np.abs(qd[inner]).max(axis=0) <= vmax * (1 + 1e-3))
    assert np.all(np.abs(qdd[inner]).max(axis=0) <= amax * (1 + 1e-2))
    # joins: ds/dt = 1 and d2s/dt2 = 0 at both ends, s from 0 to S
    assert law(np.array([0.0]))[0] == pytest.approx(0.0, abs=1e-12)
    assert law(np.array([law.duration]))[0] == pytest.approx(S, abs=1e-9)
    np.testing.assert_allclose(law(np.array([0.0, law.duration]), 1), 1.0, atol=1e-9)
    np.testing.assert_allclose(law(np.array([0.0, law.duration]), 2), 0.0, atol=1e-6)
    assert path_limits_ratio(lambda x, nu: sp(x, nu), law, vmax, amax)[0] <= 1 + 1e-6


def test_time_optimal_law_is_no_faster_than_toppra_and_close_to_it():
    """toppra's bang-bang optimum bounds any timing of the same path from below."""
    ta = pytest.importorskip("toppra")
    import toppra.algorithm as algo
    import toppra.constraint as constraint

    sp, S = _smooth_path(seed=7)
    vmax, amax = np.array([1.0, 1.5, 2.0, 1.0]), np.array([2.0, 2.0, 3.0, 2.0])
    ours = time_optimal_law(lambda s, nu: sp(s, nu), S, vmax, amax).duration
    path = ta.SplineInterpolator(sp.x, sp(sp.x), bc_type=((1, sp(0, 1)), (1, sp(S, 1))))
    inst = algo.TOPPRA([constraint.JointVelocityConstraint(np.column_stack([-vmax, vmax])),
                        constraint.JointAccelerationConstraint(np.column_stack([-amax, amax]))],
                       path, gridpoints=np.linspace(0, S, 801),
                       parametrizer="ParametrizeConstAccel")
    theirs = inst.compute_trajectory(1.0, 1.0).duration
    assert theirs * (1 - 2e-3) <= ours <= theirs * 1.08


def test_time_optimal_law_refuses_limits_the_ends_already_pass():
    sp, S = _smooth_path()
    with pytest.raises(ValueError, match="no timing"):
        # the reference speed at the ends (ds/dt = 1) already exceeds these
        time_optimal_law(lambda s, nu: sp(s, nu), S, np.full(4, 0.05), np.full(4, 2.0))


# ----------------------------------------------------------------------- cell keys
def _write(tmp_path, text: str) -> Path:
    f = tmp_path / "c.yaml"
    f.write_text(text)
    return f


def test_cell_auto_keys_load(tmp_path):
    text = BUILTIN_HAT.read_text().replace(
        "positioner: {velocity: {start_rad: [0, 0], rate_rad_per_s: [50/360*pi, 0]}}",
        "positioner: {auto: {prefer_normal: [0, 0, 2], cone_deg: 20, margin_rad: 0.4, "
        "weights: {singularity: 2, cycle: 0.5}}}").replace(
        "duration_s: 4.0", "duration_s: auto").replace(
        "  max_velocity_rad_per_s: [1.0, 1.0]",
        "  max_velocity_rad_per_s: [1.0, 1.0]\n  max_acceleration_rad_per_s2: [1.5, 2.5]").replace(
        "  home_rad:", "  max_acceleration_rad_per_s2: 4.0\n  home_rad:")
    c = load_cell(_write(tmp_path, text))
    auto = c.segments[2].schedule
    assert auto.kind == "auto"
    np.testing.assert_allclose(auto.auto.prefer_normal, [0, 0, 1])
    assert auto.auto.cone_deg == 20 and auto.auto.margin_rad == 0.4
    assert auto.auto.weights["singularity"] == 2 and auto.auto.weights["cycle"] == 0.5
    assert auto.auto.weights["speed"] == 1.0
    assert c.segments[1].duration_auto and c.segments[1].duration is None
    np.testing.assert_allclose(c.positioner.acceleration_limits, [1.5, 2.5])
    np.testing.assert_allclose(c.arm.max_acceleration, [4.0])
    # the default positioner acceleration limit
    assert np.all(load_cell(None).positioner.acceleration_limits == 2.0)


@pytest.mark.parametrize("old,new,field", [
    ("duration_s: 4.0", "duration_s: fast", "segments[1].duration_s"),
    ("positioner: {hold_rad: [0, -pi/2]}", "positioner: {auto: {cone_deg: 200}}",
     "segments[0].positioner.auto.cone_deg"),
    ("positioner: {hold_rad: [0, -pi/2]}", "positioner: {auto: {prefer_normal: [0, 0, 0]}}",
     "segments[0].positioner.auto.prefer_normal"),
    ("positioner: {hold_rad: [0, -pi/2]}", "positioner: {auto: {weights: {speeds: 1}}}",
     "segments[0].positioner.auto.weights.speeds"),
    ("positioner: {hold_rad: [0, -pi/2]}", "positioner: {auto: {margin_rad: -1}}",
     "segments[0].positioner.auto.margin_rad"),
    ("  max_velocity_rad_per_s: [1.0, 1.0]",
     "  max_velocity_rad_per_s: [1.0, 1.0]\n  max_acceleration_rad_per_s2: [1.0, 0]",
     "positioner.max_acceleration_rad_per_s2[1]"),
    ("  home_rad:", "  max_acceleration_rad_per_s2: -2\n  home_rad:",
     "arm.max_acceleration_rad_per_s2"),
])
def test_cell_auto_keys_refused_with_their_field(tmp_path, old, new, field):
    text = BUILTIN_HAT.read_text()
    assert old in text
    with pytest.raises(ConfigError) as e:
        load_cell(_write(tmp_path, text.replace(old, new, 1)))
    assert e.value.field == field and e.value.line is not None


def test_positioner_limits_are_checked_on_the_retimed_clock(hat):
    """harden's schedule-vs-limit check sees the retimed speeds: too fast a law is refused."""
    from scipy.interpolate import BPoly

    D = make_plan(hat).segments[1].duration
    law = BPoly.from_derivatives([0.0, 2.5], [[0.0, 1.0, 0.0], [D, 1.0, 0.0]])

    class Law:
        duration = 2.5

        def __call__(self, t, nu=0):
            return law.derivative(nu)(t) if nu else law(t)

    cell = replace(hat, segments=(hat.segments[0], replace(hat.segments[1], time_law=Law()),
                                  hat.segments[2]))
    with pytest.raises(PlanningError, match="joint 2 turns at") as e:
        plan_cell(cell)
    assert e.value.field == "segments[1].positioner.blend_rad"


def test_planner_refuses_unresolved_auto_naming_the_field(hat):
    auto = replace(hat, segments=(replace(hat.segments[0], schedule=Schedule(
        "auto", None, auto=AutoSpec())),) + hat.segments[1:])
    with pytest.raises(PlanningError) as e:
        plan_cell(auto)
    assert e.value.field == "segments[0].positioner"
    timed = replace(hat, segments=(hat.segments[0], replace(hat.segments[1],
                                                            duration_auto=True, duration=None),
                                   hat.segments[2]))
    with pytest.raises(PlanningError) as e:
        plan_cell(timed)
    assert e.value.field == "segments[1].duration_s"


# ----------------------------------------------------------------------- planner hook
def test_a_time_law_retimes_the_reference_transition(hat):
    """The planner samples the reference transition at tau(t): same path on the fabric,
    speeds joining the seams'."""
    ref = make_plan(hat)
    sp_ref = ref.segments[1]
    D = sp_ref.duration
    # a law through the reference: tau' = 1 at the ends, faster in the middle
    from scipy.interpolate import BPoly

    T_new = 3.6
    law = BPoly.from_derivatives([0.0, T_new], [[0.0, 1.0, 0.0], [D, 1.0, 0.0]])

    class Law:
        duration = T_new

        def __call__(self, t, nu=0):
            return law.derivative(nu)(t) if nu else law(t)

    cell = replace(hat, segments=(hat.segments[0], replace(hat.segments[1], time_law=Law()),
                                  hat.segments[2]))
    plan = make_plan(cell)
    sp = plan.segments[1]
    assert sp.duration == pytest.approx(T_new)
    tau = law(sp.t)
    np.testing.assert_allclose(sp.p_pbase, sp_ref.path.position(tau), atol=1e-15)
    np.testing.assert_allclose(sp.theta, sp_ref.schedule.at(tau, D), atol=1e-15)
    # the needle's speed relative to the fabric still leaves and joins at V
    traj = plan.trajectory
    tr = traj.segment_slice(sp.name)
    V = hat.process.V
    assert sp.feed[0] == pytest.approx(V, rel=0.05) and sp.feed[-1] == pytest.approx(V, rel=0.05)
    assert traj.t[tr.stop] - traj.t[tr.start - 1] == pytest.approx(
        T_new + plan.segments[2].t[0], abs=1e-12)
    # the seams are untouched: same samples on the fabric
    np.testing.assert_array_equal(plan.segments[2].p_pbase, ref.segments[2].p_pbase)


def test_blend_takes_the_neighbours_end_accelerations():
    s = Schedule("blend", np.array([0.0, 1.0]), theta_b=np.array([1.0, 0.0]),
                 v_start=np.array([0.2, 0.0]), v_end=np.array([0.0, -0.1]),
                 a_start=np.array([0.3, -0.2]), a_end=np.array([0.0, 0.5]))
    D = 2.0
    np.testing.assert_allclose(s.at([0.0, D], D), [[0, 1], [1, 0]], atol=1e-15)
    np.testing.assert_allclose(s.velocity([0.0, D], D), [[0.2, 0], [0, -0.1]], atol=1e-14)
    np.testing.assert_allclose(s.acceleration([0.0, D], D), [[0.3, -0.2], [0, 0.5]],
                               atol=1e-13)


# ----------------------------------------------------------------------- model and cost
@pytest.fixture(scope="module")
def auto_setup(hat, arm):
    from sewtwin.sim import coordinate as C
    from sewtwin.sim._coordmodel import ThetaModel

    cell = C.make_auto(hat)
    prog = C._program(cell)
    model = ThetaModel(cell, prog)
    return cell, prog, model


def test_theta_model_is_its_curves_and_joins_c2(auto_setup):
    cell, prog, model = auto_setup
    rng = np.random.default_rng(1234)
    c = rng.normal(0, 0.3, model.n_c)
    theta = model.theta(c)
    curves = model.curves(c)
    for i, curve in curves.items():
        idx = np.flatnonzero(prog.seg == i)
        np.testing.assert_allclose(np.atleast_2d(curve(prog.local[idx])), theta[idx],
                                   atol=1e-12)
    # crown end -> transition start and transition end -> brim start: theta, theta', theta''
    D = prog.durations
    for o in range(3):
        a = curves[0].derivative(o)(np.array([D[0]])) if o else curves[0](np.array([D[0]]))
        b = curves[1].derivative(o)(np.array([0.0])) if o else curves[1](np.array([0.0]))
        np.testing.assert_allclose(np.atleast_2d(a), np.atleast_2d(b), atol=1e-9)
        a = curves[1].derivative(o)(np.array([D[1]])) if o else curves[1](np.array([D[1]]))
        b = curves[2].derivative(o)(np.array([0.0])) if o else curves[2](np.array([0.0]))
        np.testing.assert_allclose(np.atleast_2d(a), np.atleast_2d(b), atol=1e-9)


def test_cost_gradient_matches_finite_differences(hat, arm, auto_setup):
    from sewtwin.sim import coordinate as C

    cell, prog, model = auto_setup
    theta0 = make_plan(hat).trajectory.theta
    c0 = model.fit(theta0)
    cost = C._Cost(cell, prog, model, arm)
    T = cost.targets(model.theta(c0))
    Q, solved = C._follow(arm, T, hat.arm.home)
    assert solved == len(T)
    cost.start(c0, Q)
    f0, g = cost(c0)
    rng = np.random.default_rng(1234)
    for _ in range(4):
        d = rng.normal(size=model.n_c)
        d /= np.linalg.norm(d)
        h = 1e-6
        cost._key = None
        fp, _ = cost(c0 + h * d)
        cost._key = None
        fm, _ = cost(c0 - h * d)
        assert (fp - fm) / (2 * h) == pytest.approx(float(g @ d), rel=2e-3, abs=1e-5)


def test_thinned_program_keeps_segment_ends_and_densified_joints_reach_every_node(hat, arm,
                                                                                 auto_setup):
    """The optimiser's every-2nd-node program: the same theta model (coefficients carry
    over), every segment's first and last node kept; joints densified from it put the needle
    on every node's target (FK, independent of the IK) on the same branch."""
    from sewtwin.sim import coordinate as C
    from sewtwin.sim._coordmodel import ThetaModel

    cell, prog, model = auto_setup
    thin = C._thin(prog, 2)
    idx = C._thin_index(prog, 2)
    assert len(thin.t) < 0.6 * len(prog.t)
    for i in range(len(cell.segments)):
        nodes = np.flatnonzero(prog.seg == i)
        assert {nodes[0], nodes[-1]} <= set(idx)
    np.testing.assert_allclose(thin.weights.sum(), prog.weights.sum(), rtol=1e-12)
    model_t = ThetaModel(cell, thin)
    assert model_t.n_c == model.n_c
    c = model.fit(C._own_theta(hat, prog))            # near the paper's schedule
    np.testing.assert_allclose(model_t.theta(c), model.theta(c)[idx], atol=1e-12)
    T_thin = C._needle_targets(cell, thin, model_t.theta(c))
    q_thin, solved = C._follow(arm, T_thin, C._first_solution(arm, cell, T_thin[0]))
    assert solved == len(T_thin)
    Q = C._densify(arm, cell, thin, prog, model, c, q_thin)
    T = C._needle_targets(cell, prog, model.theta(c))
    T_fk = arm.forward(Q)
    np.testing.assert_allclose(T_fk[:, :3, 3], T[:, :3, 3], atol=1e-8)
    np.testing.assert_allclose(T_fk[:, :3, :3], T[:, :3, :3], atol=1e-8)
    np.testing.assert_allclose(Q[idx], q_thin, atol=1e-6)
    assert np.abs(np.diff(Q, axis=0)).max() < 0.3
