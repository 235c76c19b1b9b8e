"""Key-pose orientation: properties, scipy oracles and the paper's eq. 12 written out."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from sewtwin.path.orientation import (
    KeyPoseInterpolator,
    frame_from_tangent_normal,
    make_continuous,
    omega_at_keys,
    omega_jump_at_keys,
)

METHODS = ["slerp", "spline"]


def random_keys(rng, k: int = 7, step: float = 0.8):
    """Increasing arc lengths (m) and keys a random walk apart, given with random signs."""
    s = np.cumsum(rng.uniform(0.02, 0.12, size=k))
    rv = np.cumsum(rng.normal(scale=step, size=(k, 3)), axis=0)
    q = Rotation.from_rotvec(rv).as_quat()
    return s, q * rng.choice([-1.0, 1.0], size=(k, 1))


def same_rotation(q1, q2, atol):
    """Compare quaternions up to the sign of each row."""
    d = np.abs(np.sum(np.asarray(q1) * np.asarray(q2), axis=-1))
    np.testing.assert_allclose(d, 1.0, rtol=0, atol=atol)


def eq12(q1, q2, t):
    """The paper's eq. 12-13 as printed, with the q2 -> -q2 shortest-path flip."""
    if np.dot(q1, q2) < 0:
        q2 = -q2
    theta = np.arccos(np.clip(np.dot(q1, q2), -1, 1))
    return (np.sin((1 - t) * theta) * q1 + np.sin(t * theta) * q2) / np.sin(theta)


@pytest.mark.parametrize("method", METHODS)
def test_unit_norm_sign_continuity_and_keys_hit(method):
    rng = np.random.default_rng(1234)
    for _ in range(5):
        s_keys, q_keys = random_keys(rng)
        interp = KeyPoseInterpolator(s_keys, q_keys, method)
        s = np.linspace(s_keys[0] - 0.01, s_keys[-1] + 0.01, 20001)
        q = interp(s)
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, rtol=0, atol=1e-12)
        assert np.min(np.sum(q[1:] * q[:-1], axis=1)) >= 0.0
        at_keys = interp(s_keys)
        # Exactly the sign-continuous keys, and the same rotations as given.
        np.testing.assert_array_equal(at_keys, interp.q_keys)
        same_rotation(at_keys, q_keys, 1e-15)
        # Samples straddling a key agree with it (no jump in the orientation itself).
        eps = 1e-9
        same_rotation(interp(s_keys[1:-1] + eps), at_keys[1:-1], 1e-12)
        assert np.all(np.sum(interp(s_keys[1:-1] - eps) * at_keys[1:-1], axis=1) > 0)


@pytest.mark.parametrize("method", METHODS)
def test_constant_outside_key_range(method):
    rng = np.random.default_rng(1234)
    s_keys, q_keys = random_keys(rng, k=4)
    interp = KeyPoseInterpolator(s_keys, q_keys, method)
    before = interp(np.array([s_keys[0] - 1.0, s_keys[0] - 1e-6]))
    after = interp(np.array([s_keys[-1] + 1e-6, s_keys[-1] + 5.0]))
    np.testing.assert_array_equal(before, np.tile(interp.q_keys[0], (2, 1)))
    np.testing.assert_array_equal(after, np.tile(interp.q_keys[-1], (2, 1)))
    w = interp.angular_velocity(np.array([s_keys[0] - 1e-3, s_keys[-1] + 1e-3]), 0.05)
    np.testing.assert_array_equal(w, 0.0)


def test_slerp_matches_scipy_slerp_and_paper_eq12():
    rng = np.random.default_rng(1234)
    s_keys, q_keys = random_keys(rng, k=6, step=1.0)
    interp = KeyPoseInterpolator(s_keys, q_keys, "slerp")
    for j in range(len(s_keys) - 1):
        s1, s2 = s_keys[j], s_keys[j + 1]
        ref = Slerp([s1, s2], Rotation.from_quat(q_keys[j:j + 2]))
        s = rng.uniform(s1, s2, size=50)
        q = interp(s)
        same_rotation(q, ref(s).as_quat(), 1e-14)
        # Eq. 14: t = (s - s1) / (s2 - s1), then eq. 12.
        q1 = interp.q_keys[j]
        paper = np.array([eq12(q1, q_keys[j + 1], (x - s1) / (s2 - s1)) for x in s])
        np.testing.assert_allclose(q, paper, rtol=0, atol=1e-13)


def test_slerp_midpoint_is_half_angle_rotation():
    rng = np.random.default_rng(1234)
    for _ in range(20):
        q1 = Rotation.random(random_state=rng.integers(1 << 31))
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = rng.uniform(0.01, 3.1)
        q2 = q1 * Rotation.from_rotvec(angle * axis)
        interp = KeyPoseInterpolator([0.0, 2.0], np.stack([q1.as_quat(), q2.as_quat()]))
        mid = interp(1.0)
        same_rotation(mid, (q1 * Rotation.from_rotvec(0.5 * angle * axis)).as_quat(), 1e-14)


def test_shortest_path_opposite_sign_gives_identical_result():
    rng = np.random.default_rng(1234)
    s_keys, q_keys = random_keys(rng, k=5, step=1.2)
    flipped = q_keys.copy()
    flipped[1:] *= -1.0
    s = np.linspace(s_keys[0], s_keys[-1], 997)
    for method in METHODS:
        a = KeyPoseInterpolator(s_keys, q_keys, method)(s)
        b = KeyPoseInterpolator(s_keys, flipped, method)(s)
        same_rotation(a, b, 1e-14)
    # Shortest path: every slerp sample is within the key-to-key angle of the first key.
    q1 = Rotation.from_quat(q_keys[0])
    q2 = Rotation.from_quat(-q_keys[1])
    interp = KeyPoseInterpolator(s_keys[:2], np.stack([q_keys[0], -q_keys[1]]))
    mid = Rotation.from_quat(interp(np.linspace(s_keys[0], s_keys[1], 101)))
    assert np.max((q1.inv() * mid).magnitude()) <= (q1.inv() * q2).magnitude() + 1e-12
    assert (q1.inv() * q2).magnitude() <= np.pi


@pytest.mark.parametrize("method", METHODS)
def test_near_identical_keys_stay_finite_and_unit(method):
    rng = np.random.default_rng(1234)
    q1 = Rotation.random(random_state=5)
    q2 = q1 * Rotation.from_rotvec(1e-12 * np.array([0.6, 0.0, 0.8]))
    q3 = q2 * Rotation.from_rotvec(rng.normal(size=3) * 0.3)
    quats = Rotation.concatenate([q1, q2, q3]).as_quat()
    interp = KeyPoseInterpolator([0.0, 0.01, 0.05], quats, method)
    s = np.linspace(0.0, 0.01, 1001)
    q = interp(s)
    assert np.all(np.isfinite(q))
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, rtol=0, atol=1e-12)
    assert np.all(np.isfinite(interp.angular_velocity(s, 0.05)))
    if method == "slerp":
        same_rotation(q, np.tile(q1.as_quat(), (len(s), 1)), 1e-12)


@pytest.mark.parametrize("method", METHODS)
def test_angular_velocity_matches_finite_differences(method):
    rng = np.random.default_rng(1234)
    s_keys, q_keys = random_keys(rng)
    interp = KeyPoseInterpolator(s_keys, q_keys, method)
    V = 0.05
    # Stay away from keys (slerp's rate is discontinuous there).
    j = rng.integers(0, len(s_keys) - 1, size=60)
    s = s_keys[j] + rng.uniform(0.05, 0.95, size=60) * np.diff(s_keys)[j]
    h = 1e-6
    dR = Rotation.from_quat(interp(s + h)) * Rotation.from_quat(interp(s - h)).inv()
    w_fd = dR.as_rotvec() / (2 * h) * V
    w = interp.angular_velocity(s, V)
    np.testing.assert_allclose(w, w_fd, rtol=0, atol=1e-7 * np.abs(w).max())
    np.testing.assert_allclose(interp.angular_velocity(s, np.full(60, 2 * V)), 2 * w, rtol=1e-15)


@pytest.mark.parametrize("method", METHODS)
def test_angular_acceleration_matches_finite_differences_of_rate(method):
    rng = np.random.default_rng(1234)
    s_keys, q_keys = random_keys(rng)
    interp = KeyPoseInterpolator(s_keys, q_keys, method)
    j = rng.integers(0, len(s_keys) - 1, size=40)
    s = s_keys[j] + rng.uniform(0.05, 0.95, size=40) * np.diff(s_keys)[j]
    V, A = 0.05, 0.3  # s(t) = s + V t + A t^2 / 2 around t = 0
    h = 1e-5
    a_fd = (interp.angular_velocity(s + V * h + A * h * h / 2, V + A * h)
            - interp.angular_velocity(s - V * h + A * h * h / 2, V - A * h)) / (2 * h)
    a = interp.angular_acceleration(s, V, A)
    np.testing.assert_allclose(a, a_fd, rtol=0, atol=1e-6 * np.abs(a).max())


def test_slerp_rate_is_constant_in_s_per_segment():
    # Scheduled in arc length: equal steps in s turn equal angles (eq. 14 in s, not in u).
    rng = np.random.default_rng(1234)
    s_keys, q_keys = random_keys(rng, k=3)
    interp = KeyPoseInterpolator(s_keys, q_keys, "slerp")
    s = np.linspace(s_keys[0], s_keys[1], 51)
    R = Rotation.from_quat(interp(s))
    steps = (R[1:] * R[:-1].inv()).magnitude()
    np.testing.assert_allclose(steps, steps[0], rtol=1e-9)


def test_spline_rate_is_continuous_at_keys_and_slerp_jumps():
    rng = np.random.default_rng(1234)
    s_keys, q_keys = random_keys(rng, k=8)
    V = 0.05
    spline = KeyPoseInterpolator(s_keys, q_keys, "spline")
    slerp = KeyPoseInterpolator(s_keys, q_keys, "slerp")
    jump_spline = omega_jump_at_keys(spline, V)
    jump_slerp = omega_jump_at_keys(slerp, V)
    assert jump_spline.shape == jump_slerp.shape == (6,)
    assert np.max(jump_spline) < 1e-7
    assert np.min(jump_slerp) > 0.1
    # Analytically: the two polynomial pieces meeting at each key (s_k and the float below).
    inner = s_keys[1:-1]
    below = np.nextafter(inner, -np.inf)
    s_all = np.linspace(s_keys[0], s_keys[-1], 1001)
    for interp, small in ((spline, True), (slerp, False)):
        dw = interp.angular_velocity(inner, V) - interp.angular_velocity(below, V)
        rel = np.linalg.norm(dw, axis=1) / np.linalg.norm(
            interp.angular_velocity(s_all, V), axis=1).mean()
        assert (np.max(rel) < 1e-12) if small else (np.min(rel) > 0.1)
    da = spline.angular_acceleration(inner, V) - spline.angular_acceleration(below, V)
    a_mean = np.linalg.norm(spline.angular_acceleration(s_all, V), axis=1).mean()
    assert np.max(np.linalg.norm(da, axis=1)) / a_mean < 1e-8  # scipy's solver TOL is 1e-9
    # The one-sided differences agree with slerp's analytic per-segment rate.
    w_minus, w_plus = omega_at_keys(slerp, V)
    np.testing.assert_allclose(w_plus, slerp.angular_velocity(s_keys[1:-1], V), atol=1e-9)
    np.testing.assert_allclose(w_minus, slerp.angular_velocity(s_keys[:-2] + 1e-9, V),
                               atol=1e-9)


def test_single_key_is_constant_and_bad_keys_raise():
    q = Rotation.random(random_state=3).as_quat()
    interp = KeyPoseInterpolator([0.2], q[None, :], "spline")
    np.testing.assert_array_equal(interp(np.array([0.0, 0.2, 9.0])), np.tile(q, (3, 1)))
    np.testing.assert_array_equal(interp.angular_velocity(np.array([0.0, 0.2]), 0.05), 0.0)
    with pytest.raises(ValueError, match="k >= 1"):
        KeyPoseInterpolator([], np.zeros((0, 4)))
    with pytest.raises(ValueError, match="strictly increasing"):
        KeyPoseInterpolator([0.0, 0.1, 0.1], np.tile(q, (3, 1)))
    with pytest.raises(ValueError, match="strictly increasing"):
        KeyPoseInterpolator([0.0, 0.2, 0.1], np.tile(q, (3, 1)))
    with pytest.raises(ValueError, match="unit"):
        KeyPoseInterpolator([0.0, 0.1], np.array([q, 2 * q]))
    with pytest.raises(ValueError, match="method"):
        KeyPoseInterpolator([0.0, 0.1], np.array([q, q]), "squad")
    with pytest.raises(ValueError, match="finite"):
        KeyPoseInterpolator([0.0, 0.1], np.array([q, q]))(np.array([np.nan]))


def test_make_continuous_recovers_a_smooth_path():
    rng = np.random.default_rng(1234)
    rv = np.cumsum(rng.normal(scale=0.05, size=(500, 3)), axis=0)
    q = make_continuous(Rotation.from_rotvec(rv).as_quat())
    scrambled = q * rng.choice([-1.0, 1.0], size=(500, 1))
    fixed = make_continuous(scrambled)
    assert np.min(np.sum(fixed[1:] * fixed[:-1], axis=1)) >= 0
    np.testing.assert_array_equal(fixed, q * np.sign(np.dot(scrambled[0], q[0])))


def test_frame_from_tangent_normal_is_the_paper_tool_frame():
    rng = np.random.default_rng(1234)
    t = rng.normal(size=(200, 3)) * rng.uniform(0.1, 10, size=(200, 1))
    nrm = rng.normal(size=(200, 3))
    q = frame_from_tangent_normal(t, nrm)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    R = Rotation.from_quat(q).as_matrix()
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.tile(np.eye(3), (200, 1, 1)),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    t_hat = t / np.linalg.norm(t, axis=1, keepdims=True)
    np.testing.assert_allclose(R[:, :, 0], -t_hat, atol=1e-12)             # X opposite to motion
    np.testing.assert_allclose(np.cross(R[:, :, 2], R[:, :, 0]), R[:, :, 1], atol=1e-12)
    # Independent oracle: X aligned exactly with -t, Z as close as possible to -n.
    for k in range(20):
        ref, _ = Rotation.align_vectors(np.stack([-t[k], -nrm[k]]), [[1, 0, 0], [0, 0, 1]],
                                        weights=[np.inf, 1.0])
        same_rotation(q[k], ref.as_quat(), 1e-10)
    # Exactly perpendicular inputs: the frame's Z is -n itself.
    n_perp = np.cross(t, rng.normal(size=(200, 3)))
    R2 = Rotation.from_quat(frame_from_tangent_normal(t, n_perp)).as_matrix()
    np.testing.assert_allclose(R2[:, :, 2], -n_perp / np.linalg.norm(n_perp, axis=1,
                                                                     keepdims=True), atol=1e-12)
    single = frame_from_tangent_normal(t[0], nrm[0])
    np.testing.assert_allclose(single, q[0], atol=0)


def test_frame_from_tangent_normal_textbook_case_and_parallel_error():
    # Moving along +y over fabric whose normal is +x: X = -y, Z = -x, Y = Z x X = +z.
    R = Rotation.from_quat(frame_from_tangent_normal([0, 2, 0], [3, 0, 0])).as_matrix()
    # Columns X, Y, Z of R_pbase_needle.
    np.testing.assert_allclose(R, [[0, 0, -1], [-1, 0, 0], [0, 1, 0]], rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="row 1 is parallel"):
        frame_from_tangent_normal([[1, 0, 0], [0, 0, 1]], [[0, 1, 0], [0, 0, -2]])
    with pytest.raises(ValueError, match="zero"):
        frame_from_tangent_normal([0, 0, 0], [0, 1, 0])
    with pytest.raises(ValueError, match="shape"):
        frame_from_tangent_normal(np.zeros((2, 3)), np.zeros((3, 3)))
