"""Rigid transforms in the project's convention.

``T_a_b`` is a 4x4 homogeneous matrix that maps points in frame b into frame a:
``p_a = T_a_b @ p_b`` and ``T_a_c = T_a_b @ T_b_c``. Quaternions are scalar-last
``(x, y, z, w)`` as in scipy's :class:`~scipy.spatial.transform.Rotation` and pybullet.
Batches lead with n: ``(n, 4, 4)``, ``(n, 3)``, ``(n, 4)``. Lengths in metres.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "transform_from_pose",
    "transforms_from_poses",
    "pose_from_transform",
    "poses_from_transforms",
    "invert_transform",
    "apply_transform",
    "check_transform",
    "check_quaternion",
]


def check_quaternion(q, *, tol: float = 1e-6) -> np.ndarray:
    """Validate a scalar-last unit quaternion.

    Parameters
    ----------
    q : (4,) array_like
        ``(x, y, z, w)``.
    tol : float
        Allowed deviation of the norm from 1.

    Returns
    -------
    (4,) float ndarray, normalised.

    Raises
    ------
    ValueError
        Wrong shape, non-finite values, or a norm farther than ``tol`` from 1.
    """
    q = np.asarray(q, dtype=float)
    if q.shape != (4,):
        raise ValueError(f"Expected quaternion with shape (4,), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError(f"Expected a finite quaternion, got {q.tolist()}")
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > tol:
        raise ValueError(f"Expected a unit quaternion (x, y, z, w), got norm {n:.6g}")
    return q / n


def check_transform(T, *, tol: float = 1e-6) -> np.ndarray:
    """Validate a 4x4 rigid transform (orthonormal rotation, last row 0 0 0 1).

    Parameters
    ----------
    T : (4, 4) array_like

    Returns
    -------
    (4, 4) float ndarray

    Raises
    ------
    ValueError
        Wrong shape, non-finite entries, non-orthonormal rotation or a bad last row.
    """
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"Expected transform with shape (4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError("Expected a finite transform")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > tol or np.linalg.det(R) < 0:
        raise ValueError("Expected a proper rotation in T[:3, :3]")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > tol:
        raise ValueError("Expected last row [0, 0, 0, 1]")
    return T


def transform_from_pose(p, q) -> np.ndarray:
    """4x4 transform from a position and a scalar-last quaternion.

    Parameters
    ----------
    p : (3,) array_like, metres
    q : (4,) array_like, ``(x, y, z, w)``

    Returns
    -------
    (4, 4) ndarray
    """
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(np.asarray(q, dtype=float)).as_matrix()
    T[:3, 3] = np.asarray(p, dtype=float)
    return T


def transforms_from_poses(p, q) -> np.ndarray:
    """Batch version of :func:`transform_from_pose`.

    Parameters
    ----------
    p : (n, 3) array_like, metres
    q : (n, 4) array_like, scalar-last

    Returns
    -------
    (n, 4, 4) ndarray
    """
    p = np.asarray(p, dtype=float).reshape(-1, 3)
    T = np.tile(np.eye(4), (len(p), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(np.asarray(q, dtype=float).reshape(-1, 4)).as_matrix()
    T[:, :3, 3] = p
    return T


def pose_from_transform(T) -> tuple[np.ndarray, np.ndarray]:
    """Position (3,) in metres and scalar-last quaternion (4,) with w >= 0 of a 4x4 transform."""
    T = np.asarray(T, dtype=float)
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    if q[3] < 0:
        q = -q
    return T[:3, 3].copy(), q


def poses_from_transforms(T) -> tuple[np.ndarray, np.ndarray]:
    """Batch of ``(n, 4, 4)`` transforms to positions ``(n, 3)`` and quaternions ``(n, 4)``.

    Quaternion signs are not canonicalised here: callers that need a continuous sign along a
    path should use :func:`sewtwin.path.orientation.make_continuous` (or flip by the dot product).
    """
    T = np.asarray(T, dtype=float)
    return T[:, :3, 3].copy(), Rotation.from_matrix(T[:, :3, :3]).as_quat()


def invert_transform(T) -> np.ndarray:
    """Inverse of a rigid transform: ``T_b_a`` from ``T_a_b``. Shape (4, 4) or (n, 4, 4)."""
    T = np.asarray(T, dtype=float)
    Ti = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    Ti[..., :3, :3] = Rt
    Ti[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    Ti[..., 3, 3] = 1.0
    return Ti


def apply_transform(T, p) -> np.ndarray:
    """Map points: ``p_a = T_a_b @ p_b``.

    Parameters
    ----------
    T : (4, 4) or (n, 4, 4) array_like
    p : (3,) or (n, 3) array_like, metres

    Returns
    -------
    (3,) or (n, 3) ndarray
    """
    T = np.asarray(T, dtype=float)
    p = np.asarray(p, dtype=float)
    return np.einsum("...ij,...j->...i", T[..., :3, :3], p) + T[..., :3, 3]
