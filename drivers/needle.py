"""The needle drive as a position axis: the sewing head's main shaft angle over a program.

Convention (docs/drivers.md, "The needle axis"): the shaft angle ``phi`` (rad) is 0 with the
needle at its top dead centre and grows by 2 pi per stitch. The needle point enters the fabric
at ``phi = penetration_rad`` (mod 2 pi), leaves it at ``2 pi - penetration_rad`` and is out of
the fabric for ``phi`` within ``+-penetration_rad`` of 0 (mod 2 pi). A *stitch point* is where
the needle is when ``phi`` passes ``penetration_rad + 2 pi k``.

Per seam (a contiguous run of sewing samples) the fabric travelled, in stitch lengths, is
``w(t) = integral of needle_rate / 60 dt`` (the plan's needle rate n = 60 feed / d, so
``w = s / d``). The shaft stands at a top dead centre (needle up, zero speed) at the seam's
start and end and throughout the transitions; inside the seam:

- it starts from rest with a cubic ramp over ``phi in [0, penetration]`` (needle out of the
  fabric), ending at the seam's shaft speed 2 pi / d per metre of fabric (C1, and C2 into the
  linear part), so the first penetration already has the nominal speed;
- from the first penetration to the exit of the last stitch ``phi = 2 pi w + const`` exactly:
  every stitch of the seam is one stitch length d;
- the mirror ramp brings it to rest at the next top dead centre after the last stitch.

With ``N = floor(w_L - penetration / 2 pi)`` stitches in a seam of ``w_L`` stitch lengths, the
slack ``w_L - N - penetration / 2 pi`` (< 1 stitch) is split between a short stand-still at
both ends. The largest shaft acceleration is ``4/3 omega^2 / penetration`` (omega = 2 pi n /
60): 7.3e3 rad/s^2 for the hat (1000 strokes/min, penetration 2.0 rad).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["NeedleProfile", "needle_profile", "stitch_length_of"]


@dataclass(frozen=True)
class NeedleProfile:
    """The shaft angle of a whole program as a function of trajectory time.

    Attributes
    ----------
    runs : list of dict
        Per seam: ``t0, t1`` (s), ``segment``, ``w_total`` (stitch lengths), ``stitches`` N,
        ``phi0`` (shaft angle at the seam start, rad), ``w_first`` (fabric travel in stitch
        lengths at the first penetration).
    penetration : float, rad
    d : float, m
        Stitch length.
    """

    runs: list
    penetration: float
    d: float
    _t: np.ndarray
    _w: np.ndarray
    _run_of: np.ndarray

    def __call__(self, t) -> np.ndarray:
        """Shaft angle (rad) at trajectory times ``t`` (m,) s."""
        t = np.asarray(t, dtype=float)
        out = np.zeros(t.shape)
        if not self.runs:
            return out
        flat = t.ravel()
        res = out.ravel()
        for k, r in enumerate(self.runs):
            before = flat >= r["t0"]
            res[before] = r["phi0"]          # later runs overwrite: holds between seams
            inside = (flat >= r["t0"]) & (flat <= r["t1"])
            if inside.any():
                w = np.interp(flat[inside], r["t"], r["w"])
                res[inside] = r["phi0"] + _shaft(w, r, self.penetration)
            after = flat > r["t1"]
            res[after] = r["phi0"] + 2 * math.pi * r["stitches"]
        return out

    @property
    def total_turns(self) -> int:
        return int(sum(r["stitches"] for r in self.runs))


def _ramp_len(pen: float) -> float:
    # Cubic from rest over an angle pen reaching slope 2 pi per stitch length with zero
    # second derivative there: length 1.5 pen / (2 pi) stitch lengths.
    return 1.5 * pen / (2 * math.pi)


def _shaft(w: np.ndarray, run: dict, pen: float) -> np.ndarray:
    """Shaft angle relative to the seam start for fabric travel w (stitch lengths)."""
    n = run["stitches"]
    if n < 1:
        return np.zeros_like(w)
    r = _ramp_len(pen)
    a = 1.5 * pen / r ** 2
    b = -0.5 * pen / r ** 3
    x_a = run["w_hold"]
    lin0 = x_a + r
    lin1 = lin0 + n - pen / math.pi
    end = lin1 + r
    phi = np.empty_like(w)
    u = np.clip(w - x_a, 0.0, r)
    phi[:] = a * u ** 2 + b * u ** 3
    mid = (w > lin0) & (w < lin1)
    phi[mid] = pen + 2 * math.pi * (w[mid] - lin0)
    late = w >= lin1
    v = np.clip(end - w[late], 0.0, r)
    phi[late] = 2 * math.pi * n - (a * v ** 2 + b * v ** 3)
    return phi


def stitch_length_of(trajectory) -> float:
    """Stitch length d (m) of a trajectory: its meta, else 60 feed / needle_rate while sewing.

    Raises
    ------
    ValueError
        No sewing sample with a positive needle rate and no ``stitch_length_m`` in meta.
    """
    d = trajectory.meta.get("stitch_length_m") if isinstance(trajectory.meta, dict) else None
    if isinstance(d, (int, float)) and not isinstance(d, bool) and math.isfinite(d) and d > 0:
        return float(d)
    sew = trajectory.sewing & (trajectory.needle_rate > 0)
    if not sew.any():
        raise ValueError("Expected sewing samples with a positive needle_rate to find the "
                         "stitch length")
    return float(np.median(60.0 * trajectory.feed[sew] / trajectory.needle_rate[sew]))


def needle_profile(t: np.ndarray, sewing: np.ndarray, needle_rate: np.ndarray,
                   segment: np.ndarray | None = None, *, penetration: float = 2.0,
                   d: float = 1.0) -> NeedleProfile:
    """Build the shaft angle of a program from its plan samples.

    Parameters
    ----------
    t : (n,) ndarray, s
        Trajectory times.
    sewing : (n,) bool ndarray
        True while sewing.
    needle_rate : (n,) ndarray, strokes/min
        The plan's needle rate (60 feed / d while sewing, 0 in transitions).
    segment : (n,) str ndarray, optional
        Segment names (for reports).
    penetration : float, rad
        Shaft angle at which the needle enters the fabric, in (0, pi).
    d : float, m
        Stitch length (only for reports: the profile works in stitch lengths).

    Returns
    -------
    NeedleProfile
    """
    t = np.asarray(t, dtype=float)
    sewing = np.asarray(sewing, dtype=bool)
    rate = np.asarray(needle_rate, dtype=float)
    if not 0 < penetration < math.pi:
        raise ValueError(f"Expected a penetration angle in (0, pi) rad, got {penetration}")
    if np.any(rate < 0) or not np.all(np.isfinite(rate)):
        raise ValueError("Expected finite needle rates >= 0")
    runs = []
    phi0 = 0.0
    edges = np.flatnonzero(np.diff(np.r_[0, sewing.astype(int), 0]))
    for i0, i1 in zip(edges[::2], edges[1::2]):         # samples i0 .. i1 - 1 sew
        if i1 - i0 < 2:
            continue
        tt = t[i0:i1]
        nr = rate[i0:i1] / 60.0
        w = np.concatenate([[0.0], np.cumsum(0.5 * (nr[1:] + nr[:-1]) * np.diff(tt))])
        total = float(w[-1])
        n = int(math.floor(total - penetration / (2 * math.pi) + 1e-9))
        n = max(n, 0)
        slack = total - n - penetration / (2 * math.pi)
        run = {"t0": float(tt[0]), "t1": float(tt[-1]), "t": tt, "w": w,
               "segment": str(segment[i0]) if segment is not None else f"seam {len(runs)}",
               "w_total": total, "stitches": n, "phi0": phi0,
               "w_hold": 0.5 * slack if n >= 1 else 0.0}
        run["w_first"] = run["w_hold"] + _ramp_len(penetration)
        runs.append(run)
        phi0 += 2 * math.pi * n
    return NeedleProfile(runs, float(penetration), float(d), t, np.zeros(0), np.zeros(0))
