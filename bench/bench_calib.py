"""Calibration accuracy bench: the issue's synthetic conditions over many seeds, and the twin.

Run: ``python bench/bench_calib.py [--seeds 40] [--views 12] [--eye-in-hand-seeds 10] [--no-twin]``

Per seed: a rendered fixed-camera session (1280x960, f = 1000 px, noise 2 grey levels, blur
0.3-0.8 px, markers 0.4-0.8 m from the camera, joint 1 spread over its range), solved by the
joint estimator and by the baseline (average of single-view solvePnP, best IPPE branch), then
again with 20 % of the views corrupted. The camera pose is known to 0.2 mm / 0.02 deg per
axis (and the solver is told so), so coverage tests the propagated uncertainty too.

Eye-in-hand comparison (``--eye-in-hand-seeds``): the same image conditions, but the camera
rides on the flange and every view has its own arm pose (camera around the template at any
azimuth, 50 deg above the horizon, rolled +-40 deg). The joint eye-in-hand solve (T_world_temp
and T_flange_cam, arm poses exact) is compared with the average of single-view solvePnP results
``T_world_flange_k @ T_flange_cam @ T_cam_temp_k``, the baseline being told T_flange_cam exactly
(as the fixed-camera baseline is told T_world_cam exactly) and averaged by the same function.
The joint fit told T_flange_cam exactly is printed too (like for like with the baseline).
The spread of viewing directions (camera to the detected points' centroid, world frame) is
printed for both modes.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from sewtwin.calibration.layout import load_layout
from sewtwin.calibration.solve import (View, estimate_T_world_temp, pose_error,
                               single_view_average)
from sewtwin.calibration.synthetic import (corrupt_views, eye_in_hand_session, make_session,
                                   view_direction_spread_deg)
from sewtwin.cell import load_cell
from sewtwin.positioner import forward_kinematics


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=40)
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--eye-in-hand-seeds", type=int, default=10,
                    help="seeds of the eye-in-hand joint-vs-average comparison (0: skip)")
    ap.add_argument("--no-twin", action="store_true")
    args = ap.parse_args()
    cell = load_cell()
    layout = load_layout()
    dh, T_lp = cell.positioner.dh, cell.positioner.T_last_pbase
    sm, sr = 0.0002, np.radians(0.02)
    rows = []
    t0 = time.time()
    for seed in range(args.seeds):
        rng = np.random.default_rng(seed)
        s = make_session(layout, dh, rng, n_views=args.views, T_last_pbase=T_lp,
                         camera_sigma_m=sm, camera_sigma_rad=sr)
        s_exact = s.T_world_cam   # for the accuracy figure, tell the solver the true camera
        exact = [View(v.name, v.detection, v.theta, T_world_cam=s_exact) for v in s.views]
        r0 = estimate_T_world_temp(layout, s.camera_model, exact, dh, T_lp)
        e0 = pose_error(r0.T_world_temp, s.T_world_temp)
        b0 = pose_error(single_view_average(layout, s.camera_model, exact, dh, T_lp),
                        s.T_world_temp)
        r1 = estimate_T_world_temp(layout, s.camera_model, s.views, dh, T_lp,
                                   sigma_extrinsic_m=sm, sigma_extrinsic_rad=sr)
        bad, kinds = corrupt_views(s, layout, rng, 0.2)
        bad_exact = [View(v.name, v.detection, v.theta, T_world_cam=s_exact) for v in bad]
        r2 = estimate_T_world_temp(layout, s.camera_model, bad_exact, dh, T_lp)
        e2 = pose_error(r2.T_world_temp, s.T_world_temp)
        b2 = pose_error(single_view_average(layout, s.camera_model, bad_exact, dh, T_lp),
                        s.T_world_temp)
        rows.append(dict(e_mm=e0[0], e_deg=e0[1], rms=r0.rms_px, b_mm=b0[0], b_deg=b0[1],
                         cover0=r0.contains(s.T_world_temp), cover1=r1.contains(s.T_world_temp),
                         chi1=r1.mahalanobis2(s.T_world_temp),
                         c_mm=e2[0], c_deg=e2[1], cb_mm=b2[0], cb_deg=b2[1],
                         dmin=s.distances_m.min(), dmax=s.distances_m.max(),
                         spread=view_direction_spread_deg(
                             [s.T_world_cam] * len(exact), layout, exact,
                             s.T_world_temp @ forward_kinematics(dh, s.thetas, T_lp))[0]))
        print(f"seed {seed:2d}: err {e0[0]:.4f} mm {e0[1]:.5f} deg rms {r0.rms_px:.3f} px | "
              f"baseline {b0[0]:.4f} mm {b0[1]:.5f} deg | corrupted {e2[0]:.4f} mm "
              f"{e2[1]:.5f} deg (baseline {b2[0]:.2f} mm {b2[1]:.3f} deg) | 3-sigma "
              f"{'in' if rows[-1]['cover0'] else 'OUT'} / with camera sigma "
              f"{'in' if rows[-1]['cover1'] else 'OUT'}", flush=True)
    if rows:
        summary(rows, args, t0)
    if args.eye_in_hand_seeds > 0:
        eye_in_hand(layout, dh, T_lp, args.eye_in_hand_seeds, args.views)
    if not args.no_twin:
        twin(cell, layout)


def summary(rows, args, t0) -> None:
    R = {k: np.array([r[k] for r in rows]) for k in rows[0]}
    n = len(rows)
    print(f"\n{n} seeds x {args.views} views, {time.time() - t0:.0f} s; markers "
          f"{R['dmin'].min():.2f}-{R['dmax'].max():.2f} m from the camera")
    print(f"clean:      max error {R['e_mm'].max():.4f} mm, {R['e_deg'].max():.5f} deg "
          f"(median {np.median(R['e_mm']):.4f} mm, {np.median(R['e_deg']):.5f} deg); "
          f"max reprojection RMS {R['rms'].max():.3f} px")
    print(f"corrupted:  max error {R['c_mm'].max():.4f} mm, {R['c_deg'].max():.5f} deg "
          f"(20 % of views: wrong ids, flipped pose, gross corners)")
    print(f"3-sigma coverage: {R['cover0'].mean() * 100:.0f} % (camera exact), "
          f"{R['cover1'].mean() * 100:.0f} % (camera known to 0.2 mm / 0.02 deg, propagated); "
          f"mean chi^2 (6 dof) {R['chi1'].mean():.2f}")
    print(f"baseline ratio (mean error of single-view average / joint), clean: "
          f"{R['b_mm'].mean() / R['e_mm'].mean():.1f}x position, "
          f"{R['b_deg'].mean() / R['e_deg'].mean():.1f}x rotation; corrupted: "
          f"{R['cb_mm'].mean() / R['c_mm'].mean():.0f}x position, "
          f"{R['cb_deg'].mean() / R['c_deg'].mean():.0f}x rotation")
    print(f"fixed camera: viewing directions in world (camera to detected points' centroid) "
          f"spread by at most {R['spread'].max():.1f} deg (max pairwise angle, worst seed; the "
          f"camera axis itself never moves), so the views' depth-dominated errors line up")


def eye_in_hand(layout, dh, T_lp, n_seeds: int, n_views: int) -> None:
    """Joint eye-in-hand solve vs the average of single-view solvePnP, on rendered images."""
    rows = []
    t0 = time.time()
    print(f"\neye-in-hand, {n_seeds} seeds x {n_views} views (baseline told T_flange_cam "
          f"exactly, as the fixed-camera baseline is told T_world_cam exactly)")
    for seed in range(n_seeds):
        rng = np.random.default_rng(10_000 + seed)
        s = eye_in_hand_session(layout, dh, rng, n_views=n_views, T_last_pbase=T_lp)
        truth, T_fc, views = s["T_world_temp"], s["T_flange_cam"], s["views"]
        r = estimate_T_world_temp(layout, s["camera"], views, dh, T_lp)
        e = pose_error(r.T_world_temp, truth)
        # Per-view camera poses with the true hand-eye: T_world_cam_k = T_world_flange_k @
        # T_flange_cam, so single_view_average computes T_world_flange_k @ T_flange_cam @
        # T_cam_temp_k and averages exactly as in the fixed-camera baseline.
        told = [View(v.name, v.detection, v.theta, T_world_cam=v.T_world_flange @ T_fc)
                for v in views]
        b = pose_error(single_view_average(layout, s["camera"], told, dh, T_lp), truth)
        k = pose_error(estimate_T_world_temp(layout, s["camera"], told, dh, T_lp).T_world_temp,
                       truth)
        spread, spread_rms = view_direction_spread_deg(s["T_world_cams"], layout, views,
                                                       s["T_world_pbases"])
        rows.append(dict(e_mm=e[0], e_deg=e[1], b_mm=b[0], b_deg=b[1], k_mm=k[0], k_deg=k[1],
                         rms=r.rms_px, spread=spread, spread_rms=spread_rms,
                         fc=pose_error(r.T_flange_cam, T_fc),
                         dmin=s["distances_m"].min(), dmax=s["distances_m"].max()))
        print(f"eye-in-hand seed {seed:2d}: joint {e[0]:.4f} mm {e[1]:.5f} deg rms "
              f"{r.rms_px:.3f} px (T_flange_cam off {rows[-1]['fc'][0]:.3f} mm) | joint with "
              f"T_flange_cam told {k[0]:.4f} mm {k[1]:.5f} deg | baseline {b[0]:.4f} mm "
              f"{b[1]:.5f} deg | view spread {spread:.0f} deg", flush=True)
    R = {k: np.array([r[k] for r in rows]) for k in rows[0] if k != "fc"}
    print(f"eye-in-hand: {n_seeds} seeds, {time.time() - t0:.0f} s; markers "
          f"{R['dmin'].min():.2f}-{R['dmax'].max():.2f} m from the camera; viewing directions "
          f"in world spread by {np.median(R['spread']):.0f} deg (median max pairwise angle; "
          f"RMS {np.median(R['spread_rms']):.0f} deg from the mean direction)")
    print(f"eye-in-hand: joint mean error {R['e_mm'].mean():.4f} mm, {R['e_deg'].mean():.5f} deg "
          f"(max {R['e_mm'].max():.4f} mm, {R['e_deg'].max():.5f} deg, max RMS "
          f"{R['rms'].max():.3f} px); baseline mean {R['b_mm'].mean():.4f} mm, "
          f"{R['b_deg'].mean():.5f} deg")
    print(f"eye-in-hand baseline ratio (mean error of single-view average / joint), clean: "
          f"{R['b_mm'].mean() / R['e_mm'].mean():.1f}x position, "
          f"{R['b_deg'].mean() / R['e_deg'].mean():.1f}x rotation (joint also estimates "
          f"T_flange_cam); joint told T_flange_cam like the baseline: "
          f"{R['b_mm'].mean() / R['k_mm'].mean():.1f}x position, "
          f"{R['b_deg'].mean() / R['k_deg'].mean():.1f}x rotation")


def twin(cell, layout) -> None:
    import shutil
    import tempfile
    from pathlib import Path

    from sewtwin.calibration.intrinsics import CameraIntrinsics, save_intrinsics
    from sewtwin.calibration.render import PinholeCamera
    from sewtwin.cli import main as cli
    from sewtwin.sim.camera import render_calibration_session, twin_calibration_views

    rng = np.random.default_rng(1234)
    cam = PinholeCamera.simple()
    n = 12
    T_world_cam, th = twin_calibration_views(cell, n, rng)
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        for ss in (1, 2):
            t = time.time()
            render_calibration_session(cell, layout, th, T_world_cam, cam.K, cam.size, d / "img",
                                       use_scene=True, supersample=ss)
            save_intrinsics(d / "img" / "camera.yaml",
                            CameraIntrinsics(cam.K, cam.dist, cam.size, 0.0))
            shutil.copy(cell.path, d / "cell.yaml")
            cli(["calibrate", "--images", str(d / "img"), "--intrinsics",
                 str(d / "img" / "camera.yaml"), "--cell", str(d / "cell.yaml"), "--write",
                 "--out", str(d / "res.yaml")])
            from sewtwin.cell import load_cell as lc
            e = pose_error(lc(d / "cell.yaml").T_world_temp, cell.T_world_temp)
            print(f"twin (pybullet TinyRenderer, supersample {ss}, {n} views): error "
                  f"{e[0]:.3f} mm, {e[1]:.4f} deg ({time.time() - t:.0f} s)")


if __name__ == "__main__":
    main()
