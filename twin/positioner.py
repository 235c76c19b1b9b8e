"""Kinematics of the template positioner: a serial chain of revolute joints in standard DH.

The paper models its two-axis template mechanism with standard Denavit-Hartenberg parameters
(Table 1, :func:`paper_table1`). Joint ``i`` contributes
``A_i = Rz(theta_i + offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i)`` and the chain maps the template
reference frame pbase into the positioner base frame temp::

    T_temp_pbase(theta) = A_1(theta_1) A_2(theta_2) ... A_m(theta_m) T_last_pbase

Everything here is vectorised over a leading sample axis n (no Python loop over samples; the
only loop runs over the m joints). Frames follow the project convention: ``T_a_b`` maps points
in frame b into frame a. Units: m, rad, s.

With Table 1 at ``theta = [0, -pi/2]`` (the paper's pose for key points 1-4) the pbase z axis
maps to temp ``-x`` and pbase x to temp ``+z``: the template is tilted so the hat's front
(pbase +x) faces up.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = [
    "dh_transform",
    "dh_transforms",
    "dh_table",
    "paper_table1",
    "joint_frames",
    "forward_kinematics",
    "jacobian",
    "frame_velocity",
    "point_velocity",
]


def dh_transform(alpha: float, a: float, d: float, theta: float) -> np.ndarray:
    """One standard DH link transform ``Rz(theta) Tz(d) Tx(a) Rx(alpha)``.

    Parameters
    ----------
    alpha : float, rad
        Twist about the new x axis.
    a : float, m
        Link length along the new x axis.
    d : float, m
        Offset along the previous z axis.
    theta : float, rad
        Joint angle about the previous z axis (offset already added).

    Returns
    -------
    (4, 4) ndarray
        ``T_{i-1}_{i}``: maps points in link frame i into link frame i-1.
    """
    return dh_transforms(alpha, a, d, np.array([float(theta)]))[0]


def dh_transforms(alpha: float, a: float, d: float, theta) -> np.ndarray:
    """Batch of standard DH link transforms for one link at n joint angles.

    Parameters
    ----------
    alpha : float, rad
    a : float, m
    d : float, m
    theta : (n,) array_like, rad

    Returns
    -------
    (n, 4, 4) ndarray
        ``Rz(theta_k) Tz(d) Tx(a) Rx(alpha)`` for each k.
    """
    theta = np.asarray(theta, dtype=float).reshape(-1)
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = np.cos(alpha), np.sin(alpha)
    # The closed form of the product (a textbook identity); the tests check it against the
    # product of scipy rotations and translations.
    T = np.zeros((theta.size, 4, 4))
    T[:, 0, 0] = ct
    T[:, 0, 1] = -st * ca
    T[:, 0, 2] = st * sa
    T[:, 0, 3] = a * ct
    T[:, 1, 0] = st
    T[:, 1, 1] = ct * ca
    T[:, 1, 2] = -ct * sa
    T[:, 1, 3] = a * st
    T[:, 2, 1] = sa
    T[:, 2, 2] = ca
    T[:, 2, 3] = d
    T[:, 3, 3] = 1.0
    return T


def dh_table(dh_rows) -> np.ndarray:
    """Normalise a DH table to an ``(m, 4)`` array ``[alpha, a, d, theta_offset]``.

    Parameters
    ----------
    dh_rows : sequence of objects with attributes ``alpha, a, d, theta_offset``
        (:class:`sewtwin.cell.DHRow`), or an ``(m, 4)`` array_like ``[alpha (rad), a (m),
        d (m), theta_offset (rad)]``.

    Returns
    -------
    (m, 4) float ndarray

    Raises
    ------
    ValueError
        Empty table, wrong shape or non-finite entries.
    """
    if isinstance(dh_rows, np.ndarray):
        table = np.asarray(dh_rows, dtype=float)
    elif isinstance(dh_rows, Sequence) and len(dh_rows) and hasattr(dh_rows[0], "alpha"):
        table = np.array([[r.alpha, r.a, r.d, getattr(r, "theta_offset", 0.0)]
                          for r in dh_rows], dtype=float)
    else:
        table = np.asarray(dh_rows, dtype=float)
    if table.ndim != 2 or table.shape[1] != 4 or table.shape[0] < 1:
        raise ValueError(f"Expected a DH table with shape (m, 4), m >= 1, got {table.shape}")
    if not np.all(np.isfinite(table)):
        raise ValueError("Expected finite DH parameters")
    return table


def paper_table1() -> np.ndarray:
    """The paper's Table 1 for the two-axis template mechanism.

    Returns
    -------
    (2, 4) ndarray
        Rows ``[alpha (rad), a (m), d (m), theta_offset (rad)]``:
        ``[-pi/2, 0, 0.1, 0]`` and ``[pi/2, 0, 0, 0]``.
    """
    return np.array([[-np.pi / 2, 0.0, 0.1, 0.0],
                     [np.pi / 2, 0.0, 0.0, 0.0]])


def _theta_batch(theta, m: int) -> tuple[np.ndarray, bool]:
    """Joint angles as (n, m) and whether the caller passed a single (m,) vector."""
    th = np.asarray(theta, dtype=float)
    single = th.ndim == 1
    th = np.atleast_2d(th)
    if th.ndim != 2 or th.shape[1] != m:
        raise ValueError(f"Expected joint angles with shape ({m},) or (n, {m}), "
                         f"got {np.shape(theta)}")
    if not np.all(np.isfinite(th)):
        raise ValueError("Expected finite joint angles")
    return th, single


def _last_pbase(T_last_pbase) -> np.ndarray:
    if T_last_pbase is None:
        return np.eye(4)
    T = np.asarray(T_last_pbase, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"Expected T_last_pbase with shape (4, 4), got {T.shape}")
    return T


def joint_frames(dh_rows, theta, T_last_pbase=None) -> np.ndarray:
    """Poses of every DH frame of the chain in temp, from the base to pbase.

    Parameters
    ----------
    dh_rows : DH table, see :func:`dh_table` (m rows)
    theta : (n, m) array_like, rad
    T_last_pbase : (4, 4) array_like, optional
        pbase in the last DH frame (identity by default).

    Returns
    -------
    (n, m + 2, 4, 4) ndarray
        Index 0 is the base (identity), index i is ``T_temp_i`` for link i = 1..m, and index
        m + 1 is ``T_temp_pbase``.
    """
    table = dh_table(dh_rows)
    m = table.shape[0]
    th, _ = _theta_batch(theta, m)
    n = th.shape[0]
    frames = np.empty((n, m + 2, 4, 4))
    frames[:, 0] = np.eye(4)
    for i, (alpha, a, d, offset) in enumerate(table):
        frames[:, i + 1] = frames[:, i] @ dh_transforms(alpha, a, d, th[:, i] + offset)
    frames[:, m + 1] = frames[:, m] @ _last_pbase(T_last_pbase)
    return frames


def forward_kinematics(dh_rows, theta, T_last_pbase=None) -> np.ndarray:
    """Forward kinematics of the positioner: ``T_temp_pbase(theta)``.

    Parameters
    ----------
    dh_rows : sequence of :class:`sewtwin.cell.DHRow` or (m, 4) array_like
        ``[alpha (rad), a (m), d (m), theta_offset (rad)]`` per joint, base first.
    theta : (m,) or (n, m) array_like, rad
        Joint angles.
    T_last_pbase : (4, 4) array_like, optional
        The template reference frame pbase in the last DH frame (identity by default).

    Returns
    -------
    (4, 4) or (n, 4, 4) ndarray
        ``T_temp_pbase``: maps points in pbase into the positioner base frame temp (m).

    Raises
    ------
    ValueError
        Malformed DH table, joint angles of the wrong shape, or non-finite input.
    """
    table = dh_table(dh_rows)
    th, single = _theta_batch(theta, table.shape[0])
    T = joint_frames(table, th, T_last_pbase)[:, -1]
    return T[0] if single else T


def jacobian(dh_rows, theta, T_last_pbase=None) -> np.ndarray:
    """Geometric Jacobian of the pbase origin in temp.

    Joint i turns about the z axis of DH frame i-1 (through its origin), so column i is
    ``[z_{i-1} x (o_pbase - o_{i-1}); z_{i-1}]``.

    Parameters
    ----------
    dh_rows : DH table, see :func:`forward_kinematics` (m rows)
    theta : (m,) or (n, m) array_like, rad
    T_last_pbase : (4, 4) array_like, optional

    Returns
    -------
    (6, m) or (n, 6, m) ndarray
        Rows 0-2: linear velocity of the pbase origin per unit joint rate (m/rad);
        rows 3-5: angular velocity per unit joint rate (rad/rad), both in temp.
    """
    table = dh_table(dh_rows)
    m = table.shape[0]
    th, single = _theta_batch(theta, m)
    F = joint_frames(table, th, T_last_pbase)
    z = F[:, :m, :3, 2]          # (n, m, 3) joint axes z_0..z_{m-1}
    o = F[:, :m, :3, 3]          # (n, m, 3) points on those axes
    p = F[:, m + 1, :3, 3]       # (n, 3) pbase origin
    J = np.empty((th.shape[0], 6, m))
    J[:, :3, :] = np.swapaxes(np.cross(z, p[:, None, :] - o), 1, 2)
    J[:, 3:, :] = np.swapaxes(z, 1, 2)
    return J[0] if single else J


def frame_velocity(dh_rows, theta, theta_dot, T_last_pbase=None) -> tuple[np.ndarray, np.ndarray]:
    """Velocity of the pbase frame in temp caused by the positioner joints moving.

    Parameters
    ----------
    dh_rows : DH table, see :func:`forward_kinematics` (m rows)
    theta : (n, m) array_like, rad
        Joint angles (a single (m,) vector gives (3,) results).
    theta_dot : (n, m) array_like, rad/s
        Joint velocities, same shape as ``theta``.
    T_last_pbase : (4, 4) array_like, optional

    Returns
    -------
    v_origin : (n, 3) ndarray, m/s
        Velocity of the pbase origin, expressed in temp.
    omega : (n, 3) ndarray, rad/s
        Angular velocity of pbase relative to temp, expressed in temp
        (``dR_temp_pbase/dt = [omega]x R_temp_pbase``).
    """
    table = dh_table(dh_rows)
    th, single = _theta_batch(theta, table.shape[0])
    thd, _ = _theta_batch(theta_dot, table.shape[0])
    if thd.shape != th.shape:
        raise ValueError(f"Expected theta_dot with the shape of theta {th.shape}, got {thd.shape}")
    twist = np.einsum("nij,nj->ni", jacobian(table, th, T_last_pbase), thd)
    v, w = twist[:, :3], twist[:, 3:]
    return (v[0], w[0]) if single else (v, w)


def point_velocity(dh_rows, theta, theta_dot, p_pbase, T_last_pbase=None, *,
                   v_pbase=None) -> np.ndarray:
    """Velocity in temp of points fixed in pbase (fabric points) while the positioner turns.

    Parameters
    ----------
    dh_rows : DH table, see :func:`forward_kinematics` (m rows)
    theta : (n, m) array_like, rad
    theta_dot : (n, m) array_like, rad/s
    p_pbase : (n, 3) array_like, m
        One point per sample, in pbase (a single (3,) point is used for every sample).
    T_last_pbase : (4, 4) array_like, optional
    v_pbase : (n, 3) array_like, m/s, optional
        Velocity of the point relative to the template, in pbase (the needle's feed
        velocity ``C'(u) du/dt``). Default: the point is fixed on the template.

    Returns
    -------
    (n, 3) ndarray, m/s
        ``v_origin + omega x (R_temp_pbase p_pbase) + R_temp_pbase v_pbase``, in temp.
        Rotate by ``R_world_temp`` for the world frame (the speed is the same: T_world_temp
        is fixed).
    """
    table = dh_table(dh_rows)
    th, single = _theta_batch(theta, table.shape[0])
    v, w = frame_velocity(table, th, theta_dot, T_last_pbase)
    p = np.asarray(p_pbase, dtype=float)
    if p.shape == (3,):
        p = np.broadcast_to(p, (th.shape[0], 3))
    if p.shape != (th.shape[0], 3):
        raise ValueError(f"Expected p_pbase with shape (3,) or ({th.shape[0]}, 3), got {p.shape}")
    R = forward_kinematics(table, th, T_last_pbase)[:, :3, :3]
    out = v + np.cross(w, np.einsum("nij,nj->ni", R, p))
    if v_pbase is not None:
        vr = np.asarray(v_pbase, dtype=float)
        if vr.shape == (3,):
            vr = np.broadcast_to(vr, p.shape)
        if vr.shape != p.shape:
            raise ValueError(f"Expected v_pbase with shape (3,) or {p.shape}, got {vr.shape}")
        out = out + np.einsum("nij,nj->ni", R, vr)
    return out[0] if single else out
