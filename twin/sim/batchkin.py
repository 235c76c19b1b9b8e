"""Arm kinematics vectorised over many joint vectors: forward kinematics, Jacobian, its
derivative, singular values and a batched Newton IK.

The coordinated-motion optimiser (:mod:`sewtwin.sim.coordinate`) evaluates the arm at every
node of a program for every candidate positioner motion: hundreds of poses per cost
evaluation and thousands per grid search. :class:`sewtwin.sim.chain.Chain` evaluates one
joint vector per call; here the same URDF numbers (the chain's joints, origins and axes) are
evaluated for N joint vectors at once in float64, so one numpy call serves a whole batch.

Frames: ``T_world_needle`` is the needle (tool) frame in the world; the chain's base sits at
``T_world_base`` and the tool at ``T_tip_tool`` on the chain's tip (flange). Jacobians are
geometric, expressed in the world frame: rows 0-2 the needle point's linear velocity (m/rad),
rows 3-5 the angular velocity (rad/rad).

The Jacobian's derivative uses the closed form for revolute joints (column i, joint j):
``dJ_i/dq_j = [z_j x Jv_i; z_j x z_i]`` for j < i and ``[z_i x Jv_j; 0]`` for j >= i
(z the joint axes in world), so the gradient of the smallest singular value is exact:
``d sigma/dq_j = u^T (dJ/dq_j) v``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["BatchArm"]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis of broadcastable (..., 3) arrays."""
    a, b = np.broadcast_arrays(a, b)
    out = np.empty(a.shape)
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


class BatchArm:
    """A serial arm (revolute joints) evaluated on batches of joint vectors.

    Parameters
    ----------
    chain : sewtwin.sim.chain.Chain
        Read from the arm's URDF (base link to flange).
    T_world_base : (4, 4) array_like
        The chain's base link in the world (m).
    T_tip_tool : (4, 4) array_like
        The needle frame on the chain's tip link (m).

    Raises
    ------
    ValueError
        A prismatic joint on the chain (the closed-form Jacobian derivative assumes
        revolute joints).
    """

    def __init__(self, chain, T_world_base, T_tip_tool) -> None:
        self.chain = chain
        self.n = chain.n
        self.names = list(chain.names)
        self.lower = np.asarray(chain.lower, float)
        self.upper = np.asarray(chain.upper, float)
        self.velocity = np.asarray(chain.velocity, float)
        if any(j.kind == "prismatic" for j in chain.movable):
            raise ValueError("BatchArm supports revolute and continuous joints only")
        self.T_world_base = np.asarray(T_world_base, float)
        self.T_tip_tool = np.asarray(T_tip_tool, float)
        # fixed origins pre-multiplied: origin[i] takes the previous moving frame to joint i
        self._oR, self._op, self._axes, self._K, self._K2 = [], [], [], [], []
        self._step = []
        acc = self.T_world_base.copy()
        for j in chain.joints:
            acc = acc @ j.T_parent_joint
            if j.kind == "fixed":
                continue
            a = np.asarray(j.axis, float)
            K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
            self._oR.append(acc[:3, :3].copy())
            self._op.append(acc[:3, 3].copy())
            self._axes.append(a)
            self._K.append(K)
            self._K2.append(K @ K)
            oR = acc[:3, :3]
            # one (3, 11) product per joint: [oR | oR K | oR K^2 | oR a | op]
            self._step.append(np.column_stack([oR, oR @ K, oR @ K @ K, oR @ a, acc[:3, 3]]))
            acc = np.eye(4)
        self._tail = acc @ self.T_tip_tool

    # ------------------------------------------------------------------ kinematics
    def frames(self, q) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Joint axes, joint origins and the needle pose, all in world.

        Parameters
        ----------
        q : (N, k) array_like, rad

        Returns
        -------
        z : (N, k, 3) ndarray
            Unit joint axes.
        o : (N, k, 3) ndarray, m
            A point on each joint axis (the joint frame's origin).
        T_world_needle : (N, 4, 4) ndarray
        """
        q = np.asarray(q, float)
        if q.ndim != 2 or q.shape[1] != self.n:
            raise ValueError(f"Expected joints with shape (N, {self.n}), got {q.shape}")
        N = len(q)
        # R is kept as (3N, 3) rows so that every product with a fixed 3x3 is one BLAS call
        R = np.tile(np.eye(3), (N, 1))
        p = np.zeros((N, 3))
        z = np.empty((N, self.n, 3))
        o = np.empty((N, self.n, 3))
        s, c = np.repeat(np.sin(q), 3, axis=0), np.repeat(1.0 - np.cos(q), 3, axis=0)
        for i in range(self.n):
            # R oR Rot(axis, q) by Rodrigues: R oR (I + sin q K + (1 - cos q) K^2), with
            # every product with the fixed matrices in one BLAS call
            P = R @ self._step[i]                       # (3N, 11)
            p = p + P[:, 10].reshape(N, 3)
            z[:, i] = P[:, 9].reshape(N, 3)
            o[:, i] = p
            R = P[:, 0:3] + s[:, i, None] * P[:, 3:6] + c[:, i, None] * P[:, 6:9]
        T = np.empty((N, 4, 4))
        T[:, :3, :3] = (R @ self._tail[:3, :3]).reshape(N, 3, 3)
        T[:, :3, 3] = p + (R @ self._tail[:3, 3]).reshape(N, 3)
        T[:, 3] = (0.0, 0.0, 0.0, 1.0)
        return z, o, T

    def forward(self, q) -> np.ndarray:
        """Needle poses ``T_world_needle`` (N, 4, 4) at joints ``q`` (N, k) rad."""
        return self.frames(q)[2]

    def jacobian(self, q) -> tuple[np.ndarray, np.ndarray, tuple]:
        """Geometric Jacobians (N, 6, k) in world and the needle poses (N, 4, 4).

        The third value ``(z, o)`` are the joint axes and origins (for :meth:`hessian`).
        """
        z, o, T = self.frames(q)
        J = np.empty((len(T), 6, self.n))
        J[:, :3, :] = np.swapaxes(_cross(z, T[:, None, :3, 3] - o), 1, 2)
        J[:, 3:, :] = np.swapaxes(z, 1, 2)
        return J, T, (z, o)

    def hessian(self, J: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Derivative of the Jacobian: ``H[:, j] = dJ/dq_j``, shape (N, k, 6, k).

        Parameters
        ----------
        J : (N, 6, k) ndarray
            From :meth:`jacobian`.
        z : (N, k, 3) ndarray
            The joint axes from :meth:`jacobian`.
        """
        N, k = J.shape[0], self.n
        Jv = np.swapaxes(J[:, :3, :], 1, 2)                 # (N, k, 3) column i
        zj = z[:, :, None, :]                                # joint j (axis 1)
        zi = z[:, None, :, :]                                # column i (axis 2)
        lower = np.arange(k)[:, None] < np.arange(k)[None, :]      # j < i
        dv = np.where(lower[None, :, :, None], _cross(zj, Jv[:, None, :, :]),
                      _cross(zi, Jv[:, :, None, :]))         # (N, j, i, 3)
        dw = np.where(lower[None, :, :, None], _cross(zj, zi), 0.0)
        H = np.empty((N, k, 6, k))
        H[:, :, :3, :] = np.swapaxes(dv, 2, 3)
        H[:, :, 3:, :] = np.swapaxes(dw, 2, 3)
        return H

    def sigma_min(self, q, *, gradient: bool = False, jac=None):
        """Smallest singular value of the Jacobian (and its gradient in q).

        Parameters
        ----------
        q : (N, k) array_like, rad
        gradient : bool
        jac : tuple, optional
            ``(J, z)`` from :meth:`jacobian` at q, when the caller has them already.

        Returns
        -------
        sigma : (N,) ndarray
            Smallest singular value of J (linear rows m/rad, angular rows rad/rad: a
            characteristic length of 1 m).
        dsigma : (N, k) ndarray
            ``d sigma / dq`` (only with ``gradient=True``).
        """
        if jac is None:
            J, _, (z, _) = self.jacobian(q)
        else:
            J, z = jac
        if not gradient:
            # the eigenvalues of J J^T are sigma^2: half the time of a batched SVD
            lam = np.linalg.eigvalsh(J @ np.swapaxes(J, 1, 2))[:, 0]
            return np.sqrt(np.maximum(lam, 0.0))
        # eigenvectors of J J^T give u; v = J^T u / sigma (a third of a batched SVD's time)
        lam, W = np.linalg.eigh(J @ np.swapaxes(J, 1, 2))
        sigma = np.sqrt(np.maximum(lam[:, 0], 0.0))
        u = W[:, :, 0]
        v = np.einsum("nri,nr->ni", J, u) / np.maximum(sigma, 1e-300)[:, None]
        H = self.hessian(J, z)
        return sigma, np.einsum("nr,njrb,nb->nj", u, H, v)

    def best_sigma(self, samples: int = 2000, climbs: int = 8, steps: int = 40) -> float:
        """The largest smallest singular value the arm reaches anywhere in its joint ranges.

        Found once per arm (cached): ``samples`` seeded uniform joint vectors, then gradient
        ascent from the best ``climbs`` of them (steps of at most 0.05 rad, kept inside the
        limits). The coordinated-motion cost measures a posture's sigma against it.

        Returns
        -------
        float
            sigma_best (linear rows m/rad, angular rad/rad, as :meth:`sigma_min`).
        """
        if getattr(self, "_best_sigma", None) is not None:
            return self._best_sigma
        lo = np.where(np.isfinite(self.lower), self.lower, -np.pi)
        hi = np.where(np.isfinite(self.upper), self.upper, np.pi)
        rng = np.random.default_rng(0)       # fixed: one arm, one figure
        q = rng.uniform(lo, hi, (samples, self.n))
        q = q[np.argsort(self.sigma_min(q))[-climbs:]]
        for _ in range(steps):
            _, g = self.sigma_min(q, gradient=True)
            step = 0.05 * g / np.maximum(np.abs(g).max(axis=1, keepdims=True), 1e-12)
            q = np.clip(q + step, lo, hi)
        self._best_sigma = float(self.sigma_min(q).max())
        return self._best_sigma

    # ------------------------------------------------------------------ inverse kinematics
    def solve(self, T_world_target, q0, *, tol_pos: float = 1e-11, tol_rot: float = 1e-11,
              max_iter: int = 30, max_dq: float = 0.3, damping: float = 0.0,
              patience: int | None = 6, with_jacobian: bool = False):
        """Newton (or damped least squares) IK on a batch, each started at its own ``q0``.

        Parameters
        ----------
        T_world_target : (N, 4, 4) array_like
            Needle poses in world (m).
        q0 : (N, k) array_like, rad
            Starts (warm starts keep each node on its branch).
        tol_pos, tol_rot : float, m and rad
        max_iter : int
        max_dq : float, rad
            Largest joint change per iteration (each row scaled on its own).
        damping : float
            Levenberg-Marquardt damping; 0 is Newton (least norm for k > 6).
        patience : int or None
            Newton from a warm start is quadratic: a row still more than 1e-3 (m + rad) off
            after this many iterations is out of reach (or past a singularity) and is given
            up (ok False) instead of iterating on. None: never.

        Returns
        -------
        q : (N, k) ndarray, rad
        ok : (N,) bool ndarray
            Converged to the tolerances.
        err : (N, 2) ndarray
            Position (m) and rotation (rad) error left.
        jac : tuple, only with ``with_jacobian``
            ``(J, T, z)`` at the returned joints: Jacobians (N, 6, k), needle poses
            (N, 4, 4) and joint axes (N, k, 3), as :meth:`jacobian` gives them (the last
            Newton iteration computed them already).
        """
        Tt = np.asarray(T_world_target, float)
        q = np.array(q0, float)
        N = len(q)
        ok = np.zeros(N, bool)
        err = np.full((N, 2), np.inf)
        active = np.arange(N)
        if with_jacobian:
            J_out, T_out = np.empty((N, 6, self.n)), np.empty((N, 4, 4))
            z_out = np.empty((N, self.n, 3))
        for it in range(max_iter + 1):
            J, T, (z, _) = self.jacobian(q[active])
            if with_jacobian:
                J_out[active], T_out[active], z_out[active] = J, T, z
            e_p = Tt[active, :3, 3] - T[:, :3, 3]
            R_err = np.einsum("nij,nkj->nik", Tt[active, :3, :3], T[:, :3, :3])
            e_r = Rotation.from_matrix(R_err, assume_valid=True).as_rotvec()
            ep, er = np.linalg.norm(e_p, axis=1), np.linalg.norm(e_r, axis=1)
            err[active] = np.column_stack([ep, er])
            done = (ep <= tol_pos) & (er <= tol_rot)
            ok[active[done]] = True
            keep = ~done
            if patience is not None and damping == 0.0 and it >= patience:
                keep &= ep + er < 1e-3
            active, J, e = active[keep], J[keep], np.concatenate([e_p, e_r], axis=1)[keep]
            if not len(active) or it == max_iter:
                break
            if self.n == 6 and damping == 0.0:
                try:
                    dq = np.linalg.solve(J, e[:, :, None])[:, :, 0]
                except np.linalg.LinAlgError:
                    dq = self._dls(J, e, 1e-3)
            else:
                dq = self._dls(J, e, damping)
                if self.n > 6 and it == 0:
                    # redundant arm: least norm alone lets the null space drift node after
                    # node until a joint leaves its range (the iiwa on the hat's brim, 0.5
                    # rad past); pull toward mid-range as the twin's IK does, on the
                    # first iteration only (the pull's second-order pose change would
                    # stall the last Newton steps)
                    dq = dq + self._null_pull(J, q[active])
            big = np.abs(dq).max(axis=1)
            dq *= np.minimum(1.0, max_dq / np.maximum(big, 1e-300))[:, None]
            q[active] += dq
        if with_jacobian:
            if len(active):                  # rows left unconverged moved after their J
                J_out[active], T_out[active], (z_out[active], _) = self.jacobian(q[active])
            return q, ok, err, (J_out, T_out, z_out)
        return q, ok, err

    def _null_pull(self, J: np.ndarray, q: np.ndarray) -> np.ndarray:
        """(N, k) joint step toward mid-range projected on the null space of J (N, 6, k)."""
        from sewtwin.sim.ik import NULL_SPACE_GAIN

        lo = np.where(np.isfinite(self.lower), self.lower, q - np.pi)
        hi = np.where(np.isfinite(self.upper), self.upper, q + np.pi)
        pull = NULL_SPACE_GAIN * ((lo + hi) / 2 - q) / ((hi - lo) / 2) ** 2
        A = J @ np.swapaxes(J, 1, 2) + 1e-12 * np.eye(6)
        y = np.linalg.solve(A, np.einsum("nij,nj->ni", J, pull)[:, :, None])[:, :, 0]
        return pull - np.einsum("nji,nj->ni", J, y)

    @staticmethod
    def _dls(J: np.ndarray, e: np.ndarray, damping: float) -> np.ndarray:
        A = J @ np.swapaxes(J, 1, 2) + (damping ** 2 + 1e-14) * np.eye(6)
        return np.einsum("nji,nj->ni", J, np.linalg.solve(A, e[:, :, None])[:, :, 0])

    def margins(self, q) -> np.ndarray:
        """Distance (N, k) of each joint to its nearer limit (rad; inf for continuous)."""
        q = np.asarray(q, float)
        return np.minimum(q - self.lower, self.upper - q)
