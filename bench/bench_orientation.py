"""Key-pose orientation: angular-velocity jump at the key poses (slerp vs spline) and speed.

Run: ``python bench/bench_orientation.py [--samples 100000] [--repeat 5]``

Prints, for seeded random key poses and for the seams of the built-in hat cell (its sewing
segments' key poses built from ``point:`` and ``normal:`` as the planner does), the relative
jump ``|omega(s_k+) - omega(s_k-)| / mean |omega|`` at every interior key for both methods,
then the evaluation time of quaternions and angular velocity for N samples against scipy's
own ``Slerp`` / ``RotationSpline`` called directly on the same keys (the named baseline).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.spatial.transform import Rotation, RotationSpline, Slerp

from sewtwin.path.orientation import KeyPoseInterpolator, frame_from_tangent_normal, omega_at_keys, \
    omega_jump_at_keys

V = 0.05  # m/s, the paper's feed


def best_time(fn, repeat: int) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def fd_omega(interp, s: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """The obvious way to get omega without an analytic rate: two evaluations."""
    return (interp(s + h) * interp(s - h).inv()).as_rotvec() * (V / (2 * h))


def random_case(rng: np.random.Generator, k: int = 10):
    s = np.cumsum(rng.uniform(0.02, 0.12, size=k))
    rv = np.cumsum(rng.normal(scale=0.6, size=(k, 3)), axis=0)
    return s, Rotation.from_rotvec(rv).as_quat()


def hat_cases():
    """(name, s_keys, q_keys) for each sewing segment of the built-in hat cell."""
    from sewtwin.cell import SewSegment, load_cell
    from sewtwin.path.fit import fit_curve

    cell = load_cell(None)
    proc = cell.process
    out = []
    for seg in cell.segments:
        if not isinstance(seg, SewSegment) or len(seg.key_poses) < 3:
            continue
        fit = fit_curve(seg.points, degree=proc.degree, mode=proc.fit,
                        parametrization=proc.parametrization, tolerance=proc.tolerance)
        u_keys = fit.u_points[[kp.point for kp in seg.key_poses]]
        s_keys = fit.curve.cumulative_arc_length(u_keys)
        tan = fit.curve.derivatives(u_keys, order=1)[1]
        q = []
        for t_k, kp in zip(tan, seg.key_poses):
            if kp.q_pbase is not None:
                q.append(kp.q_pbase)
                continue
            nrm = kp.normal / np.linalg.norm(kp.normal)
            q.append(frame_from_tangent_normal(t_k - np.dot(t_k, nrm) * nrm, nrm))
        out.append((f"hat/{seg.name}", s_keys, np.asarray(q)))
    return out


def report_case(name: str, s_keys: np.ndarray, q_keys: np.ndarray) -> None:
    print(f"\n{name}: {len(s_keys)} keys over {s_keys[-1] - s_keys[0]:.4f} m, V = {V} m/s")
    for method in ("slerp", "spline"):
        interp = KeyPoseInterpolator(s_keys, q_keys, method)
        jump = omega_jump_at_keys(interp, V)
        wm, wp = omega_at_keys(interp, V)
        s = np.linspace(s_keys[0], s_keys[-1], 4001)
        w = np.linalg.norm(interp.angular_velocity(s, V), axis=1)
        print(f"  {method:6s} jump/mean|w|: max {jump.max():.3e}  min {jump.min():.3e}   "
              f"abs jump max {np.linalg.norm(wp - wm, axis=1).max():.3e} rad/s   "
              f"|w| mean {w.mean():.4f} max {w.max():.4f} rad/s")
        print("         per key: " + " ".join(f"{x:.2e}" for x in jump))
        # The analytic rate on both polynomial pieces that meet at each key: at s_k and at
        # the next float below it (no finite differences at all).
        inner = s_keys[1:-1]
        below = np.nextafter(inner, -np.inf)
        wa = interp.angular_velocity(inner, V) - interp.angular_velocity(below, V)
        aa = interp.angular_acceleration(inner, V) - interp.angular_acceleration(below, V)
        a_mean = np.linalg.norm(interp.angular_acceleration(s, V), axis=1).mean()
        print(f"         analytic rate jump |w(s_k) - w(s_k^-)| / mean|w|: max "
              f"{np.linalg.norm(wa, axis=1).max() / w.mean():.3e}   acceleration jump / "
              f"mean|dw/dt|: " + (f"{np.linalg.norm(aa, axis=1).max() / a_mean:.3e}"
                                  if a_mean > 0 else "n/a (zero inside segments)"))
        if method == "spline":
            # Finite-difference floor: the figure must move with the step, not stay put.
            sweep = [(f, omega_jump_at_keys(interp, V, h=f * np.min(np.diff(s_keys))).max())
                     for f in (1e-3, 1e-4, 1e-5, 1e-6)]
            print("         max jump vs step h/min(ds_key): "
                  + "  ".join(f"{f:.0e}: {j:.1e}" for f, j in sweep))


def report_speed(n: int, repeat: int) -> None:
    rng = np.random.default_rng(1234)
    s_keys, q_keys = random_case(rng)
    # Off the ends by more than the difference step, so the baseline stays in its range.
    s = np.sort(rng.uniform(s_keys[0] + 1e-5, s_keys[-1] - 1e-5, size=n))
    rots = Rotation.from_quat(q_keys)
    print(f"\nevaluation time, {n} samples, {len(s_keys)} keys (best of {repeat})")
    base_slerp = Slerp(s_keys, rots)
    base_spline = RotationSpline(s_keys, rots)
    rows = [
        ("slerp  quaternions", KeyPoseInterpolator(s_keys, q_keys, "slerp"),
         lambda f: f(s), lambda: base_slerp(s).as_quat(), "scipy Slerp(s).as_quat()"),
        ("spline quaternions", KeyPoseInterpolator(s_keys, q_keys, "spline"),
         lambda f: f(s), lambda: base_spline(s).as_quat(), "scipy RotationSpline(s).as_quat()"),
        ("slerp  omega", KeyPoseInterpolator(s_keys, q_keys, "slerp"),
         lambda f: f.angular_velocity(s, V), lambda: fd_omega(base_slerp, s),
         "central differences of scipy Slerp"),
        ("spline omega", KeyPoseInterpolator(s_keys, q_keys, "spline"),
         lambda f: f.angular_velocity(s, V), lambda: fd_omega(base_spline, s),
         "central differences of scipy RotationSpline"),
    ]
    for label, interp, ours, base, base_name in rows:
        t_ours = best_time(lambda: ours(interp), repeat)
        t_base = best_time(base, repeat)
        print(f"  {label:20s} {t_ours * 1e3:8.2f} ms  ({t_ours / n * 1e9:6.0f} ns/sample)   "
              f"baseline {base_name}: {t_base * 1e3:8.2f} ms   ratio ours/baseline "
              f"{t_ours / t_base:.2f}")
    # Same curve as scipy's piecewise Slerp: the agreement is part of the figure.
    q_ours = KeyPoseInterpolator(s_keys, q_keys, "slerp")(s)
    d = np.abs(np.sum(q_ours * base_slerp(s).as_quat(), axis=1))
    print(f"  slerp vs scipy Slerp: max |1 - |q_ours . q_scipy|| = {np.abs(1 - d).max():.1e}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=100_000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    rng = np.random.default_rng(1234)
    for i in range(3):
        report_case(f"random keys #{i} (seed 1234)", *random_case(rng))
    try:
        cases = hat_cases()
    except (ImportError, OSError) as e:  # the hat cell or the fitter may not be there yet
        print(f"\nhat cell skipped: {e}")
        cases = []
    for case in cases:
        report_case(*case)
    report_speed(args.samples, args.repeat)


if __name__ == "__main__":
    main()
