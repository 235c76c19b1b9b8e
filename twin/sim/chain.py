"""Double-precision kinematics of a serial chain read from a URDF.

pybullet's PyPI wheels run Bullet in single precision: ``getLinkState`` and
``calculateJacobian`` carry about 1e-7 relative error (a link state of a 1 m arm is good to
about 1e-7 m). The twin's IK must hold 1e-9 m and 1e-8 rad, so the chain's kinematics are
evaluated here in float64 from the very same URDF numbers pybullet loads (joint origins,
axes, limits), and pybullet's forward kinematics is used as the independent cross-check
(agreement to its float32 floor; see ``tests/test_sim_ik.py``).

Convention: ``T_a_b`` maps points in frame b into frame a. The chain maps the base link
frame (``base``) to a target link frame: ``T_base_link(q)``. Units: m, rad.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from sewtwin.errors import ConfigError
from sewtwin.sim.urdfread import read_urdf

__all__ = ["ChainJoint", "Chain", "read_chain"]


@dataclass(frozen=True)
class ChainJoint:
    """One URDF joint on the path from the base link to the target link.

    Attributes
    ----------
    name : str
    kind : str
        URDF joint type (``revolute``, ``continuous``, ``prismatic`` or ``fixed``).
    T_parent_joint : (4, 4) ndarray
        The joint's ``<origin>`` (m).
    axis : (3,) ndarray
        Unit axis in the joint frame.
    lower, upper : float
        Position limits (rad or m; +-inf for continuous joints).
    velocity, effort : float
        URDF limits (rad/s, N m); inf when absent.
    child : str
        Child link name.
    """

    name: str
    kind: str
    T_parent_joint: np.ndarray
    axis: np.ndarray
    lower: float
    upper: float
    velocity: float
    effort: float
    child: str


def _floats(text: str | None, n: int, default) -> np.ndarray:
    if text is None:
        return np.array(default, dtype=float)
    vals = np.array([float(x) for x in text.split()], dtype=float)
    if vals.shape != (n,):
        raise ValueError(f"expected {n} numbers, got {text!r}")
    return vals


class Chain:
    """The movable joints and fixed offsets from a URDF's root link to one link.

    Parameters
    ----------
    joints : list of ChainJoint
        From the root outwards.
    base_link, tip_link : str

    Attributes
    ----------
    movable : list of ChainJoint
        The non-fixed joints in order (the IK variables).
    lower, upper, velocity, effort : (k,) ndarray
        Limits of the movable joints.
    """

    def __init__(self, joints: list[ChainJoint], base_link: str, tip_link: str) -> None:
        self.joints = list(joints)
        self.base_link = base_link
        self.tip_link = tip_link
        self.movable = [j for j in self.joints if j.kind != "fixed"]
        self.names = [j.name for j in self.movable]
        self.lower = np.array([j.lower for j in self.movable])
        self.upper = np.array([j.upper for j in self.movable])
        self.velocity = np.array([j.velocity for j in self.movable])
        self.effort = np.array([j.effort for j in self.movable])
        # Pre-multiply the fixed joints into the following origin: fewer products per call.
        self._steps: list[tuple[np.ndarray, np.ndarray | None, bool]] = []
        acc = np.eye(4)
        for j in self.joints:
            acc = acc @ j.T_parent_joint
            if j.kind == "fixed":
                continue
            self._steps.append((acc, j.axis, j.kind == "prismatic"))
            acc = np.eye(4)
        self._tail = acc
        self._axes = np.array([s[1] for s in self._steps]).reshape(-1, 3)
        self._prismatic = np.array([s[2] for s in self._steps], dtype=bool)
        self._eye_k = np.tile(np.eye(4), (self.n, 1, 1))

    @property
    def n(self) -> int:
        """Number of movable joints."""
        return len(self.movable)

    def _check(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (self.n,):
            raise ValueError(f"Expected joint vector with shape ({self.n},), got {q.shape}")
        return q

    def forward(self, q) -> np.ndarray:
        """``T_base_tip(q)``.

        Parameters
        ----------
        q : (k,) array_like, rad (m for prismatic joints)

        Returns
        -------
        (4, 4) ndarray
        """
        return self.frames(q)[1]

    def frames(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Joint frames and the tip pose.

        Returns
        -------
        joint_frames : (k, 4, 4) ndarray
            ``T_base_jointframe`` of each movable joint *before* its motion.
        T_base_tip : (4, 4) ndarray
        """
        q = self._check(q)
        # one scipy call for all joint rotations (per-joint calls dominate the IK's time)
        R = Rotation.from_rotvec(self._axes * np.where(self._prismatic, 0.0, q)[:, None])
        M = self._eye_k.copy()
        M[:, :3, :3] = R.as_matrix()
        M[self._prismatic, :3, 3] = self._axes[self._prismatic] * q[self._prismatic, None]
        T = np.eye(4)
        F = np.empty((self.n, 4, 4))
        for i, (origin, _, _) in enumerate(self._steps):
            T = T @ origin
            F[i] = T
            T = T @ M[i]
        return F, T @ self._tail

    def forward_batch(self, q) -> np.ndarray:
        """``T_base_tip`` for many joint vectors at once.

        Parameters
        ----------
        q : (N, k) array_like

        Returns
        -------
        (N, 4, 4) ndarray
        """
        q = np.asarray(q, dtype=float)
        if q.ndim != 2 or q.shape[1] != self.n:
            raise ValueError(f"Expected joints with shape (N, {self.n}), got {q.shape}")
        N = len(q)
        T = np.tile(np.eye(4), (N, 1, 1))
        M = np.tile(np.eye(4), (N, 1, 1))
        for i, (origin, axis, prismatic) in enumerate(self._steps):
            T = T @ origin
            M[:] = np.eye(4)
            if prismatic:
                M[:, :3, 3] = axis * q[:, i:i + 1]
            else:
                M[:, :3, :3] = Rotation.from_rotvec(axis[None, :] * q[:, i:i + 1]).as_matrix()
            T = T @ M
        return T @ self._tail

    def jacobian(self, q, T_tip_point=None) -> tuple[np.ndarray, np.ndarray]:
        """Geometric Jacobian of a frame fixed on the tip link, in the base frame.

        Parameters
        ----------
        q : (k,) array_like
        T_tip_point : (4, 4) array_like, optional
            The frame (e.g. the needle) in the tip link frame; identity by default.

        Returns
        -------
        J : (6, k) ndarray
            Rows 0-2 linear velocity of the frame origin (m/rad), rows 3-5 angular velocity
            (rad/rad), both in the base frame.
        T_base_point : (4, 4) ndarray
        """
        F, T = self.frames(q)
        if T_tip_point is not None:
            T = T @ np.asarray(T_tip_point, dtype=float)
        axes = np.einsum("kij,kj->ki", F[:, :3, :3], self._axes)
        J = np.zeros((6, self.n))
        pris = self._prismatic
        rev = ~pris
        J[:3, rev] = _cross(axes[rev], T[:3, 3] - F[rev, :3, 3]).T
        J[3:, rev] = axes[rev].T
        J[:3, pris] = axes[pris].T
        return J, T


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # np.cross's axis handling costs more than the arithmetic for (k, 3) arrays
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def read_chain(urdf_path, tip_link: str) -> Chain:
    """Read the kinematic chain from the URDF's root link to ``tip_link``.

    Parameters
    ----------
    urdf_path : path-like
    tip_link : str

    Returns
    -------
    Chain

    Raises
    ------
    ConfigError
        Unreadable or malformed URDF (:func:`sewtwin.sim.urdfread.read_urdf`), or no link
        ``tip_link``.
    """
    path = Path(urdf_path)
    root = read_urdf(path).root  # validated: one line per problem, with the URDF's line
    links = [ln.get("name") for ln in root.findall("link")]
    if tip_link not in links:
        raise ConfigError(f"no link named {tip_link!r}; links are {', '.join(links)}",
                          file=path, field="arm.flange_link")
    by_child: dict[str, ChainJoint] = {}
    parent_of: dict[str, str] = {}
    for j in root.findall("joint"):
        try:
            name, kind = j.get("name"), j.get("type")
            parent, child = j.find("parent").get("link"), j.find("child").get("link")
            o = j.find("origin")
            xyz = _floats(None if o is None else o.get("xyz"), 3, (0, 0, 0))
            rpy = _floats(None if o is None else o.get("rpy"), 3, (0, 0, 0))
            a = j.find("axis")
            axis = _floats(None if a is None else a.get("xyz"), 3, (1, 0, 0))
            lim = j.find("limit")
            lo = float(lim.get("lower", "-inf")) if lim is not None else -np.inf
            hi = float(lim.get("upper", "inf")) if lim is not None else np.inf
            vel = float(lim.get("velocity", "inf")) if lim is not None else np.inf
            eff = float(lim.get("effort", "inf")) if lim is not None else np.inf
        except (AttributeError, ValueError) as e:
            raise ConfigError(f"malformed joint ({e})", file=path,
                              field=f"joint {j.get('name')!r}") from e
        if kind not in ("revolute", "continuous", "prismatic", "fixed"):
            raise ConfigError(f"joint type {kind!r} is not supported in a serial arm",
                              file=path, field=f"joint {name!r}")
        if kind == "continuous":
            lo, hi = -np.inf, np.inf
        T = np.eye(4)
        # URDF rpy: fixed-axis roll about x, then pitch about y, then yaw about z
        T[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()
        T[:3, 3] = xyz
        if kind != "fixed":
            nrm = np.linalg.norm(axis)
            if nrm == 0:
                raise ConfigError("zero joint axis", file=path, field=f"joint {name!r}")
            axis = axis / nrm
        by_child[child] = ChainJoint(name, kind, T, axis, lo, hi, vel, eff, child)
        parent_of[child] = parent
    path_joints = []
    link = tip_link
    seen = set()
    while link in by_child:
        if link in seen:
            raise ConfigError("the joint tree has a cycle", file=path)
        seen.add(link)
        path_joints.append(by_child[link])
        link = parent_of[link]
    return Chain(path_joints[::-1], base_link=link, tip_link=tip_link)
