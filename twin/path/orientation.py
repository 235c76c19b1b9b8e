"""Orientation of the needle along a seam, interpolated between key poses.

The paper marks key poses at a few seam points (Fig. 5) and fills in between with Slerp
(eqs. 12-14). Two methods are offered here:

``slerp``
    The paper's piecewise Slerp: between consecutive keys q_j, q_{j+1} the orientation is
    ``q_j * exp(t * log(q_j^-1 q_{j+1}))`` with ``t = (s - s_j) / (s_{j+1} - s_j)`` (eq. 14),
    which is eq. 12 written through scipy's rotation vectors: it takes the shortest rotation
    (the ``q2 -> -q2`` flip of the paper is implicit) and needs no division by
    ``sin(theta)`` when two keys are nearly identical. The angular velocity is constant on each
    segment and jumps at every interior key.
``spline``
    A C2 rotation spline through the same keys (:class:`scipy.spatial.transform.RotationSpline`):
    angular velocity and acceleration are continuous at the interior keys.

The schedule variable ``s`` must be arc length (m) or time (s), never the raw NURBS parameter
u: u is not proportional to arc length, so an orientation scheduled in u turns at a rate that
follows the curve's parametrisation instead of the feed (docs/paper.md).

Quaternions are scalar-last ``(x, y, z, w)``. A key quaternion ``q`` maps needle-frame vectors
into some frame F (usually pbase: ``R_pbase_needle``); angular velocities are returned in F.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, RotationSpline

__all__ = [
    "frame_from_tangent_normal",
    "make_continuous",
    "KeyPoseInterpolator",
    "omega_at_keys",
    "omega_jump_at_keys",
    "swing_onto_axis",
    "FollowingNormal",
]

METHODS = ("slerp", "spline")

# sin of the smallest angle between tangent and normal that still defines a frame.
_PARALLEL_SIN = 1e-9
# Schedule values this many ulps outside the key range count as on the end key.
_END_ULPS = 64.0


def frame_from_tangent_normal(tangent, normal) -> np.ndarray:
    """Quaternions of the needle frame from the seam tangent and the fabric normal.

    The needle frame (docs/orientation.md, "The needle frame"), its axes expressed in the
    frame of the inputs (pbase)::

        X = -tangent / |tangent|                 (opposite to the motion)
        Z = -normal, made orthogonal to X, unit  (into the fabric)
        Y = Z x X                                (right-handed)

    Pass a tangent that lies in the fabric's tangent plane and Z is exactly -normal (the
    planner projects it there first).

    Parameters
    ----------
    tangent : (n, 3) or (3,) array_like
        Direction of motion along the seam (any length > 0).
    normal : (n, 3) or (3,) array_like
        Outward fabric normal at the same points (any length > 0; need not be exactly
        perpendicular to the tangent).

    Returns
    -------
    (n, 4) or (4,) ndarray
        Scalar-last unit quaternions of ``R_pbase_needle`` (columns X, Y, Z).

    Raises
    ------
    ValueError
        Shapes differ, non-finite input, a zero vector, or tangent and normal parallel
        (within 1e-9 rad) at some row, named in the message.
    """
    t = np.asarray(tangent, dtype=float)
    nrm = np.asarray(normal, dtype=float)
    single = t.ndim == 1
    t, nrm = np.atleast_2d(t), np.atleast_2d(nrm)
    if t.shape != nrm.shape or t.ndim != 2 or t.shape[1] != 3:
        raise ValueError(f"Expected tangent and normal with the same shape (n, 3), got "
                         f"{np.shape(tangent)} and {np.shape(normal)}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(nrm))):
        raise ValueError("Expected finite tangent and normal vectors")
    lt = np.linalg.norm(t, axis=1)
    ln = np.linalg.norm(nrm, axis=1)
    bad = np.flatnonzero((lt == 0) | (ln == 0))
    if bad.size:
        raise ValueError(f"Expected non-zero tangent and normal, row {bad[0]} is zero")
    X = -t / lt[:, None]
    z = -nrm / ln[:, None]
    # Gram-Schmidt: keep X exact (the motion direction), tilt Z into the plane normal to X.
    z = z - np.sum(z * X, axis=1)[:, None] * X
    lz = np.linalg.norm(z, axis=1)
    bad = np.flatnonzero(lz < _PARALLEL_SIN)
    if bad.size:
        raise ValueError(f"Expected a normal not parallel to the tangent, row {bad[0]} is "
                         f"parallel (sin of angle {lz[bad[0]]:.3g})")
    Z = z / lz[:, None]
    Y = np.cross(Z, X)
    q = Rotation.from_matrix(np.stack([X, Y, Z], axis=2)).as_quat()
    return q[0] if single else q


def make_continuous(q) -> np.ndarray:
    """Flip quaternion signs so consecutive samples have a non-negative dot product.

    q and -q are the same rotation; a sign flip between samples looks like a jump to anything
    that interpolates or differentiates quaternion components. The first sample keeps its
    sign.

    Parameters
    ----------
    q : (n, 4) array_like
        Scalar-last quaternions in path order.

    Returns
    -------
    (n, 4) ndarray
        ``q`` with rows multiplied by +-1 so that ``dot(q[i], q[i+1]) >= 0``.
    """
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != 4:
        raise ValueError(f"Expected quaternions with shape (n, 4), got {q.shape}")
    if len(q) < 2:
        return q.copy()
    flips = np.where(np.sum(q[1:] * q[:-1], axis=1) < 0, -1.0, 1.0)
    signs = np.concatenate([[1.0], np.cumprod(flips)])
    return q * signs[:, None]


def _check_s(s) -> tuple[np.ndarray, bool]:
    arr = np.asarray(s, dtype=float)
    scalar = arr.ndim == 0
    arr = np.atleast_1d(arr)
    if arr.ndim != 1:
        raise ValueError(f"Expected s with shape (n,), got {np.shape(s)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("Expected finite schedule values s")
    return arr, scalar


class KeyPoseInterpolator:
    """Orientation through key poses as a function of a schedule variable s.

    Parameters
    ----------
    s_keys : (k,) array_like
        Schedule values of the key poses, strictly increasing: arc length along the seam (m)
        or time (s). Not the raw NURBS parameter u.
    q_keys : (k, 4) array_like
        Scalar-last unit quaternions of the key poses (norm within 1e-6 of 1; they are
        normalised), mapping the needle frame into a frame F (usually pbase).
    method : {"slerp", "spline"}
        ``slerp``: piecewise Slerp (paper eqs. 12-14), shortest path per segment.
        ``spline``: C2 rotation spline (continuous angular velocity and acceleration).

    Raises
    ------
    ValueError
        k < 1, shapes that do not match, non-finite values, non-unit quaternions,
        s_keys not strictly increasing (duplicates included), unknown method.

    Notes
    -----
    Before the first key and after the last key the orientation is held constant (angular
    velocity zero). The keys are made sign-continuous (:func:`make_continuous`) and the
    output takes, at each sample, the sign closer to the chord between its two neighbouring
    keys, so a sorted sweep of s gives sign-continuous quaternions and a sample at ``s_keys[j]``
    returns exactly the (sign-continuous) key ``q_keys[j]``.
    """

    def __init__(self, s_keys, q_keys, method: str = "slerp") -> None:
        if method not in METHODS:
            raise ValueError(f"Expected method one of {METHODS}, got {method!r}")
        s_keys = np.asarray(s_keys, dtype=float)
        q_keys = np.asarray(q_keys, dtype=float)
        if s_keys.ndim != 1 or s_keys.size < 1:
            raise ValueError(f"Expected s_keys with shape (k,), k >= 1, got {s_keys.shape}")
        if q_keys.shape != (s_keys.size, 4):
            raise ValueError(f"Expected q_keys with shape ({s_keys.size}, 4), got {q_keys.shape}")
        if not (np.all(np.isfinite(s_keys)) and np.all(np.isfinite(q_keys))):
            raise ValueError("Expected finite s_keys and q_keys")
        steps = np.diff(s_keys)
        if np.any(steps <= 0):
            j = int(np.flatnonzero(steps <= 0)[0])
            raise ValueError(f"Expected strictly increasing s_keys, s_keys[{j + 1}] = "
                             f"{s_keys[j + 1]!r} <= s_keys[{j}] = {s_keys[j]!r}")
        norms = np.linalg.norm(q_keys, axis=1)
        if np.any(np.abs(norms - 1.0) > 1e-6):
            j = int(np.flatnonzero(np.abs(norms - 1.0) > 1e-6)[0])
            raise ValueError(f"Expected unit quaternions, q_keys[{j}] has norm {norms[j]:.6g}")
        self.method = method
        self.s_keys = s_keys.copy()
        self.q_keys = make_continuous(q_keys / norms[:, None])
        self._rot_keys = Rotation.from_quat(self.q_keys)
        k = s_keys.size
        if k >= 2:
            # Body-frame rotation vector of each segment: the shortest rotation q_j -> q_{j+1}.
            self._seg_rotvec = (self._rot_keys[:-1].inv() * self._rot_keys[1:]).as_rotvec()
            # Slerp's spatial angular rate per unit s on segment j: R_j r_j / (s_{j+1} - s_j).
            self._seg_omega = (self._rot_keys[:-1].apply(self._seg_rotvec)
                               / np.diff(self.s_keys)[:, None])
            if method == "spline":
                self._spline = RotationSpline(self.s_keys, self._rot_keys)

    @property
    def n_keys(self) -> int:
        return int(self.s_keys.size)

    def _snap(self, s: np.ndarray) -> np.ndarray:
        """``s`` with values a few ulps outside the key range moved onto the end keys.

        The seam's sampled length and its last key's arc length come from different sums
        and can differ by an ulp; "one ulp past the last key" must not read as "after the
        last key" (held orientation, zero rate): that turned the needle's angular velocity
        into a step where a transition follows the seam.
        """
        sk = self.s_keys
        tol = _END_ULPS * np.spacing(max(abs(sk[0]), abs(sk[-1]), 1e-300))
        s = np.where((s > sk[-1]) & (s <= sk[-1] + tol), sk[-1], s)
        return np.where((s < sk[0]) & (s >= sk[0] - tol), sk[0], s)

    def _locate(self, s: np.ndarray):
        """Segment index (n,), local t in [0, 1] (n,), and inside-the-key-range mask (n,)."""
        sk = self.s_keys
        j = np.clip(np.searchsorted(sk, s, side="right") - 1, 0, sk.size - 2)
        t = (s - sk[j]) / (sk[j + 1] - sk[j])
        inside = (s >= sk[0]) & (s <= sk[-1])
        return j, t, inside

    def __call__(self, s) -> np.ndarray:
        """Orientation at schedule values s.

        Parameters
        ----------
        s : (n,) array_like, m or s (the unit of ``s_keys``)

        Returns
        -------
        (n, 4) ndarray
            Scalar-last unit quaternions (a scalar ``s`` gives (4,)).
        """
        s, scalar = _check_s(s)
        out = self._quat(self._snap(s))
        return out[0] if scalar else out

    def _quat(self, s: np.ndarray) -> np.ndarray:
        k = self.n_keys
        if k == 1:
            return np.broadcast_to(self.q_keys[0], (s.size, 4)).copy()
        j, t, inside = self._locate(s)
        out = np.empty((s.size, 4))
        if np.any(inside):
            ji, ti = j[inside], t[inside]
            if self.method == "slerp":
                # Eq. 12 as q_j * exp(t * log(q_j^-1 q_{j+1})): same curve, no 1/sin(theta).
                rot = self._rot_keys[ji] * Rotation.from_rotvec(ti[:, None] * self._seg_rotvec[ji])
            else:
                rot = self._spline(s[inside])
            q = rot.as_quat()
            # Sign rule: agree with the chord between the neighbouring keys (nonzero because
            # the keys are sign-continuous), so the sign depends only on s, never on sampling.
            ref = (1.0 - ti)[:, None] * self.q_keys[ji] + ti[:, None] * self.q_keys[ji + 1]
            q *= np.where(np.sum(q * ref, axis=1) < 0, -1.0, 1.0)[:, None]
            out[inside] = q
        out[s < self.s_keys[0]] = self.q_keys[0]
        out[s > self.s_keys[-1]] = self.q_keys[-1]
        # Exactly at a key, return the key itself (the spline reproduces it only to ~1e-16).
        hit = np.searchsorted(self.s_keys, s)
        hit_c = np.minimum(hit, k - 1)
        exact = self.s_keys[hit_c] == s
        out[exact] = self.q_keys[hit_c[exact]]
        return out

    def angular_velocity(self, s, ds_dt=1.0) -> np.ndarray:
        """Angular velocity of the interpolated frame.

        Parameters
        ----------
        s : (n,) array_like, m or s (the unit of ``s_keys``)
        ds_dt : float or (n,) array_like
            Rate of the schedule variable: the path speed V (m/s) when s is arc length, 1
            when s is time. The default 1 gives the rate per unit s (rad/m or rad/s).

        Returns
        -------
        (n, 3) ndarray, rad/s
            Expressed in the frame F the key quaternions map into
            (``dR/dt = [omega]x R``). Zero before the first and after the last key. At an
            interior key slerp returns the value of the segment that starts there.
        """
        s, scalar = _check_s(s)
        s = self._snap(s)
        rate = np.broadcast_to(np.asarray(ds_dt, dtype=float), s.shape)
        if not np.all(np.isfinite(rate)):
            raise ValueError("Expected finite ds_dt")
        w = np.zeros((s.size, 3))
        if self.n_keys >= 2:
            j, _, inside = self._locate(s)
            if np.any(inside):
                ji = j[inside]
                if self.method == "slerp":
                    # d/dt of q_j exp(t r_j) is constant in F: R_j exp(t r_j) r_j = R_j r_j.
                    w[inside] = self._seg_omega[ji]
                else:
                    # RotationSpline's first derivative is in the body frame; rotate it into F.
                    si = s[inside]
                    w[inside] = self._spline(si).apply(self._spline(si, 1))
        w *= rate[:, None]
        return w[0] if scalar else w

    def angular_acceleration(self, s, ds_dt=1.0, d2s_dt2=0.0) -> np.ndarray:
        """Angular acceleration of the interpolated frame.

        Parameters
        ----------
        s : (n,) array_like, m or s (the unit of ``s_keys``)
        ds_dt : float or (n,) array_like
            Rate of the schedule variable (m/s for arc length).
        d2s_dt2 : float or (n,) array_like
            Its rate of change (m/s^2); zero at constant feed.

        Returns
        -------
        (n, 3) ndarray, rad/s^2
            ``d(omega)/dt`` in the frame F the quaternions map into. slerp: zero inside each
            segment apart from the ``d2s_dt2`` term (its rate jumps at the keys instead);
            spline: continuous across the keys to scipy's solver tolerance (about 1e-9
            relative).
        """
        s, scalar = _check_s(s)
        s = self._snap(s)
        rate = np.broadcast_to(np.asarray(ds_dt, dtype=float), s.shape)
        acc = np.broadcast_to(np.asarray(d2s_dt2, dtype=float), s.shape)
        if not (np.all(np.isfinite(rate)) and np.all(np.isfinite(acc))):
            raise ValueError("Expected finite ds_dt and d2s_dt2")
        a = self.angular_velocity(s, 1.0) * acc[:, None]
        if self.n_keys >= 2 and self.method == "spline":
            _, _, inside = self._locate(s)
            if np.any(inside):
                si = s[inside]
                # Spatial = R * body: the omega x omega term of the frame change vanishes.
                a[inside] += self._spline(si).apply(self._spline(si, 2)) * rate[inside, None] ** 2
        return a[0] if scalar else a


def omega_at_keys(interp: KeyPoseInterpolator, V: float = 1.0, *,
                  h: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One-sided angular velocities just before and just after each interior key pose.

    Measured from the interpolated orientations only (second-order one-sided differences of
    the rotation vector of ``R(s) R(s_k)^-1``), so it is an independent check of
    :meth:`KeyPoseInterpolator.angular_velocity`.

    Parameters
    ----------
    interp : KeyPoseInterpolator
        With k >= 3 keys.
    V : float
        Path speed ds/dt (m/s when s is arc length).
    h : float, optional
        Difference step in units of s; default 1e-5 of the shortest key spacing (where the
        O(h^2) truncation and the 1e-16 / h rounding of the rotation vectors balance, about
        1e-10 relative on seam-like keys).

    Returns
    -------
    omega_minus, omega_plus : (k - 2, 3) ndarray, rad/s
        In the frame the quaternions map into.
    """
    sk = interp.s_keys
    if sk.size < 3:
        raise ValueError(f"Expected an interpolator with at least 3 keys, got {sk.size}")
    if h is None:
        h = 1e-5 * float(np.min(np.diff(sk)))
    if not h > 0:
        raise ValueError(f"Expected a positive step h, got {h!r}")
    s0 = sk[1:-1]
    R0 = Rotation.from_quat(interp(s0))

    def r(offset: float) -> np.ndarray:
        return (Rotation.from_quat(interp(s0 + offset)) * R0.inv()).as_rotvec()

    # r(0) = 0, so the one-sided O(h^2) stencils lose their centre term.
    w_plus = (4.0 * r(h) - r(2 * h)) / (2 * h)
    w_minus = (r(-2 * h) - 4.0 * r(-h)) / (2 * h)
    return w_minus * V, w_plus * V


def omega_jump_at_keys(interp: KeyPoseInterpolator, V: float = 1.0, *,
                       h: float | None = None, n_mean: int = 2001) -> np.ndarray:
    """Relative jump of the angular velocity at each interior key pose.

    Parameters
    ----------
    interp : KeyPoseInterpolator
        With k >= 3 keys.
    V : float
        Path speed ds/dt; it cancels in the ratio but is kept so the call reads like the
        physical question.
    h : float, optional
        One-sided difference step (see :func:`omega_at_keys`).
    n_mean : int
        Number of uniform samples between the first and last key for the mean ``|omega|``.

    Returns
    -------
    (k - 2,) ndarray, dimensionless
        ``|omega(s_k+) - omega(s_k-)| / mean |omega|`` with the mean over the key range. A
        slerp path jumps by O(1) (100-180 % on seam-like keys); a C2 spline sits at the
        finite-difference floor.
    """
    w_minus, w_plus = omega_at_keys(interp, V, h=h)
    s = np.linspace(interp.s_keys[0], interp.s_keys[-1], int(n_mean))
    mean = float(np.mean(np.linalg.norm(interp.angular_velocity(s, V), axis=1)))
    if not mean > 0:
        raise ValueError("The orientation does not turn between the keys (mean |omega| = 0)")
    return np.linalg.norm(w_plus - w_minus, axis=1) / mean


def swing_onto_axis(q, z_target) -> np.ndarray:
    """Turn each frame by the smallest rotation that takes its Z axis onto ``z_target``.

    The frame's rotation about the new Z (its twist) stays as close as it can to the
    original's: the swing's axis is perpendicular to both Z axes.

    Parameters
    ----------
    q : (n, 4) array_like
        Scalar-last quaternions ``R_F_frame``.
    z_target : (n, 3) array_like
        Wanted Z axes in F (any length > 0).

    Returns
    -------
    (n, 4) ndarray
        Quaternions of ``R_swing @ R`` with ``R_swing`` the minimal rotation ``z -> z_target``
        (sign-continuous with ``q`` row by row).
    """
    q = np.asarray(q, float)
    R = Rotation.from_quat(q)
    z = R.apply([0.0, 0.0, 1.0])
    zt = np.asarray(z_target, float)
    zt = zt / np.linalg.norm(zt, axis=1, keepdims=True)
    axis = np.cross(z, zt)
    sin = np.linalg.norm(axis, axis=1)
    cos = np.einsum("ij,ij->i", z, zt)
    angle = np.arctan2(sin, cos)
    if np.any(angle > np.pi - 1e-6):
        j = int(np.argmax(angle))
        raise ValueError(f"Expected a target axis not opposite to the frame's Z, row {j} is "
                         f"{np.degrees(angle[j]):.3f} deg away")
    unit = np.where(sin[:, None] > 0, axis / np.where(sin > 0, sin, 1.0)[:, None], 0.0)
    out = (Rotation.from_rotvec(unit * angle[:, None]) * R).as_quat()
    return out * np.where(np.einsum("ij,ij->i", out, q) < 0, -1.0, 1.0)[:, None]


class FollowingNormal:
    """Key-pose orientation whose Z axis follows a normal field along the seam.

    ``R(s) = swing(R_keys(s)) `` with the swing of :func:`swing_onto_axis` onto
    ``-normal(s)``: the key poses set the rotation about the needle's Z (X stays as close to
    the interpolated X as the surface allows); the surface sets Z at every sample.

    Parameters
    ----------
    interp : KeyPoseInterpolator
        Key poses scheduled by arc length s (m).
    normal : callable
        ``normal(s (n,)) -> (n, 3)`` outward unit normals in the interpolator's frame; C2 in
        s (e.g. :class:`sewtwin.path.onsurface.NormalAlongSeam`).
    s_range : (float, float), m
        The seam's arc-length range (the rate is measured one-sided at its ends).
    """

    def __init__(self, interp: KeyPoseInterpolator, normal, s_range) -> None:
        self.interp = interp
        self.normal = normal
        self.s_range = (float(s_range[0]), float(s_range[1]))
        self.s_keys = interp.s_keys
        self.method = interp.method

    def __call__(self, s) -> np.ndarray:
        """Quaternions (n, 4) at arc lengths s (n,), m."""
        s, scalar = _check_s(s)
        out = swing_onto_axis(self.interp(s), -self.normal(s))
        return out[0] if scalar else out

    def angular_velocity(self, s, ds_dt=1.0) -> np.ndarray:
        """Angular velocity (n, 3) rad/s in the interpolator's frame at arc lengths s (n,).

        From the orientations themselves: central differences (step 1e-6 of the seam
        length), second-order one-sided ones within a step of the seam's ends.
        """
        s, scalar = _check_s(s)
        a, b = self.s_range
        h = 1e-6 * max(b - a, 1e-9)
        # every sample's three-point stencil at once: one evaluation of the surface normal
        offsets = np.where((s - h < a)[:, None], [0.0, 1.0, 2.0],
                           np.where((s + h > b)[:, None], [-2.0, -1.0, 0.0], [-1.0, 0.0, 1.0]))
        coef = np.where((s - h < a)[:, None], [-3.0, 4.0, -1.0],
                        np.where((s + h > b)[:, None], [1.0, -4.0, 3.0], [-1.0, 0.0, 1.0]))
        pts = s[:, None] + h * offsets                                 # (n, 3)
        R = Rotation.from_quat(self(pts.ravel()))
        ref = R[1::3]
        w = np.zeros((s.size, 3))
        for k in range(3):
            w += coef[:, k, None] * (R[k::3] * ref.inv()).as_rotvec()
        w /= 2 * h
        w *= np.broadcast_to(np.asarray(ds_dt, float), s.shape)[:, None]
        return w[0] if scalar else w
