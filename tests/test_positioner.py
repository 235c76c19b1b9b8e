"""Positioner kinematics against hand-derived matrices, scipy rotations and finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sewtwin.cell import DHRow
from sewtwin.positioner import (
    dh_transform,
    dh_transforms,
    forward_kinematics,
    frame_velocity,
    jacobian,
    paper_table1,
    point_velocity,
)


def table1_by_hand(t1: float, t2: float) -> np.ndarray:
    """Rz(t1) Tz(0.1) Rx(-pi/2) Rz(t2) Rx(pi/2), multiplied out on paper.

    A1 = [[c1, 0, -s1, 0], [s1, 0, c1, 0], [0, -1, 0, 0.1], [0, 0, 0, 1]]
    A2 = [[c2, 0, s2, 0], [s2, 0, -c2, 0], [0, 1, 0, 0], [0, 0, 0, 1]]
    """
    c1, s1, c2, s2 = np.cos(t1), np.sin(t1), np.cos(t2), np.sin(t2)
    return np.array([
        [c1 * c2, -s1, c1 * s2, 0.0],
        [s1 * c2, c1, s1 * s2, 0.0],
        [-s2, 0.0, c2, 0.1],
        [0.0, 0.0, 0.0, 1.0],
    ])


def homogeneous(R: Rotation | None = None, p=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R.as_matrix()
    T[:3, 3] = p
    return T


def test_paper_table1_rows():
    tab = paper_table1()
    np.testing.assert_array_equal(tab, [[-np.pi / 2, 0, 0.1, 0], [np.pi / 2, 0, 0, 0]])


def test_table1_forward_kinematics_matches_hand_derived_matrix():
    rng = np.random.default_rng(1234)
    for t1, t2 in rng.uniform(-np.pi, np.pi, size=(50, 2)):
        T = forward_kinematics(paper_table1(), [t1, t2])
        np.testing.assert_allclose(T, table1_by_hand(t1, t2), rtol=0, atol=1e-15)


def test_dhrow_objects_and_offsets_match_array_table():
    rng = np.random.default_rng(1234)
    rows = [DHRow(alpha=-np.pi / 2, a=0.0, d=0.1, theta_offset=0.3),
            DHRow(alpha=np.pi / 2, a=0.0, d=0.0, theta_offset=-0.2)]
    theta = rng.uniform(-np.pi, np.pi, size=(20, 2))
    T = forward_kinematics(rows, theta)
    T_ref = np.array([table1_by_hand(a + 0.3, b - 0.2) for a, b in theta])
    np.testing.assert_allclose(T, T_ref, rtol=0, atol=1e-15)


def test_dh_transform_is_product_of_scipy_rotations_and_translations():
    rng = np.random.default_rng(1234)
    for alpha, a, d, theta in rng.uniform(-3, 3, size=(30, 4)):
        ref = (homogeneous(Rotation.from_euler("z", theta)) @ homogeneous(p=(0, 0, d))
               @ homogeneous(p=(a, 0, 0)) @ homogeneous(Rotation.from_euler("x", alpha)))
        np.testing.assert_allclose(dh_transform(alpha, a, d, theta), ref, rtol=0, atol=1e-14)


def test_batch_equals_loop_general_chain():
    rng = np.random.default_rng(1234)
    table = rng.uniform(-1, 1, size=(4, 4))
    T_last = homogeneous(Rotation.random(random_state=7), rng.normal(size=3))
    theta = rng.uniform(-np.pi, np.pi, size=(64, 4))
    batch = forward_kinematics(table, theta, T_last)
    assert batch.shape == (64, 4, 4)
    for k in range(len(theta)):
        ref = np.eye(4)
        for i, (al, a, d, off) in enumerate(table):
            ref = ref @ dh_transform(al, a, d, theta[k, i] + off)
        ref = ref @ T_last
        np.testing.assert_allclose(batch[k], ref, rtol=0, atol=1e-14)
        np.testing.assert_allclose(forward_kinematics(table, theta[k], T_last), batch[k],
                                   rtol=0, atol=1e-15)
    np.testing.assert_allclose(dh_transforms(*table[0, :3], theta[:, 0]),
                               [dh_transform(*table[0, :3], t) for t in theta[:, 0]],
                               rtol=0, atol=1e-15)


def test_tilted_pose_presents_front_up():
    # Paper key points 1-4: theta = [0, -pi/2]. pbase z -> temp -x, pbase x -> temp +z.
    T = forward_kinematics(paper_table1(), [0.0, -np.pi / 2])
    np.testing.assert_allclose(T[:3, :3] @ [0, 0, 1], [-1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(T[:3, 3], [0, 0, 0.1], atol=1e-15)


def _fd_twist(table, theta, theta_dot, T_last, h=1e-6):
    """Central differences of FK along theta(t) = theta + t * theta_dot."""
    Tp = forward_kinematics(table, theta + h * theta_dot, T_last)
    Tm = forward_kinematics(table, theta - h * theta_dot, T_last)
    v = (Tp[:, :3, 3] - Tm[:, :3, 3]) / (2 * h)
    # dR R^T over the step is the spatial rotation; its rotation vector / 2h is omega.
    dR = Rotation.from_matrix(Tp[:, :3, :3]) * Rotation.from_matrix(Tm[:, :3, :3]).inv()
    return v, dR.as_rotvec() / (2 * h), Tp, Tm


@pytest.mark.parametrize("which", ["table1", "random"])
def test_frame_velocity_matches_finite_differences(which):
    rng = np.random.default_rng(1234)
    if which == "table1":
        table, T_last = paper_table1(), None
    else:
        table = rng.uniform(-1, 1, size=(3, 4))
        T_last = homogeneous(Rotation.random(random_state=3), rng.normal(size=3) * 0.1)
    m = table.shape[0]
    theta = rng.uniform(-np.pi, np.pi, size=(40, m))
    theta_dot = rng.normal(size=(40, m))
    v, w = frame_velocity(table, theta, theta_dot, T_last)
    v_fd, w_fd, _, _ = _fd_twist(table, theta, theta_dot, T_last)
    np.testing.assert_allclose(v, v_fd, rtol=0, atol=1e-8)
    np.testing.assert_allclose(w, w_fd, rtol=0, atol=1e-8)
    J = jacobian(table, theta, T_last)
    assert J.shape == (40, 6, m)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", J, theta_dot)[:, :3], v, atol=1e-15)


def test_point_velocity_matches_finite_differences_of_mapped_point():
    rng = np.random.default_rng(1234)
    table = paper_table1()
    theta = rng.uniform(-np.pi, np.pi, size=(30, 2))
    theta_dot = rng.normal(size=(30, 2))
    p = rng.normal(size=(30, 3)) * 0.1
    _, _, Tp, Tm = _fd_twist(table, theta, theta_dot, None)
    v_fd = (np.einsum("nij,nj->ni", Tp[:, :3, :3], p) + Tp[:, :3, 3]
            - np.einsum("nij,nj->ni", Tm[:, :3, :3], p) - Tm[:, :3, 3]) / 2e-6
    np.testing.assert_allclose(point_velocity(table, theta, theta_dot, p), v_fd, atol=1e-8)
    # The paper's brim rotation: joint 1 alone at 50/360*pi rad/s turns about temp z, so a
    # point at radius r from that axis moves at r * rate.
    rate = 50 / 360 * np.pi
    pts = point_velocity(table, np.zeros((30, 2)), np.tile([rate, 0.0], (30, 1)), p)
    r = np.hypot(p[:, 0], p[:, 1])  # theta = 0: R_temp_pbase is the identity (hand matrix)
    np.testing.assert_allclose(np.linalg.norm(pts, axis=1), r * rate, rtol=1e-14)


def test_moving_needle_velocity_matches_finite_differences_of_composed_path():
    # A needle on a circle in pbase (speed 0.05 m/s relative to the template) while joint 1
    # turns at the paper's 50/360*pi rad/s and joint 2 sweeps: the world-frame velocity is
    # the positioner's point velocity plus the rotated relative velocity.
    rng = np.random.default_rng(1234)
    table, rate = paper_table1(), np.array([50 / 360 * np.pi, -0.2])
    T_last = homogeneous(Rotation.random(random_state=11), [0.0, 0.0, 0.02])
    r, V = 0.09, 0.05
    t = rng.uniform(0, 10, size=25)

    def p_of(tt):
        a = V / r * tt
        return np.stack([r * np.cos(a), r * np.sin(a), np.full_like(a, 0.03)], axis=1)

    def theta_of(tt):
        return np.array([0.0, -np.pi / 2]) + tt[:, None] * rate

    def world(tt):
        T = forward_kinematics(table, theta_of(tt), T_last)
        return np.einsum("nij,nj->ni", T[:, :3, :3], p_of(tt)) + T[:, :3, 3]

    h = 1e-6
    v_fd = (world(t + h) - world(t - h)) / (2 * h)
    a = V / r * t
    v_rel = V * np.stack([-np.sin(a), np.cos(a), np.zeros_like(a)], axis=1)
    v = point_velocity(table, theta_of(t), np.tile(rate, (25, 1)), p_of(t), T_last,
                       v_pbase=v_rel)
    np.testing.assert_allclose(v, v_fd, rtol=0, atol=1e-9)
    assert np.ptp(np.linalg.norm(v, axis=1)) > 1e-3  # the world speed is not V


def test_bad_arguments_raise_value_error():
    with pytest.raises(ValueError, match="shape"):
        forward_kinematics(paper_table1(), [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="DH table"):
        forward_kinematics(np.zeros((2, 3)), [0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        forward_kinematics(paper_table1(), [np.nan, 0.0])
    with pytest.raises(ValueError, match="theta_dot"):
        frame_velocity(paper_table1(), np.zeros((3, 2)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="p_pbase"):
        point_velocity(paper_table1(), np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((2, 3)))
