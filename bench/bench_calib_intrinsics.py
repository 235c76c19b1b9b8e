"""Calibration with intrinsics from ``sewtwin calibrate intrinsics``: honest and accurate?

Run: ``python bench/bench_calib_intrinsics.py [--seeds 40] [--jobs 2] [--cache DIR]``

Images come from :mod:`sewtwin.calibration.warpsim`, a renderer that shares no code with the
one behind ``calibrate rehearse`` (ChArUco textures at 0.1 mm warped by
``cv2.warpPerspective`` into 3x supersampled images, lens distortion k1 -0.16 k2 0.085
p1 4e-4 p2 -3e-4 k3 -0.015, blur 0.5 px, noise 2 grey levels, 1440 x 1080, f = 1200 px).
Per seed:

1. 40 hand-held images of the 11 x 7 intrinsics board (0.35-0.6 m, tilted up to 40 deg);
   ``sewtwin calibrate intrinsics`` runs on the first 15 (``cam15``) and on all 40
   (``cam40``) and writes camera files with their covariance.
2. Two sessions of 12 views of the hat layout, the truth T_world_temp drawn 3-10 mm and
   0.5-2 deg from the cell's: ``fixed`` (one camera 0.56 m from the template, pose known) and
   ``flange`` (the camera on the flange, going once round the template, arm poses known,
   T_flange_cam estimated).
3. Each session is read with ``load_session`` (as ``sewtwin calibrate`` does) and solved with
   the camera files and with the exact intrinsics, by the estimator in each intrinsics mode
   and by two named baselines: ``before`` (the estimator as it was: intrinsics taken as exact,
   no view-RMS test: ``intrinsics="fixed", view_rms_factor=inf``) and ``single`` (the average
   of single-view solvePnP, fixed camera only).

Per-seed results are cached as JSON in ``--cache`` (resume by running again; ``--jobs``
seeds run in parallel processes). ``--tables`` prints the Markdown tables of
docs/calibration.md from the cache.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np

CONFIGS = {
    # name: (session, camera, intrinsics mode or baseline)
    "fixed/exact": ("fixed", "exact", "fixed"),
    "fixed/exact/before": ("fixed", "exact", "before"),
    "fixed/cam15/before": ("fixed", "cam15", "before"),
    "fixed/cam15/propagate": ("fixed", "cam15", "propagate"),
    "fixed/cam15/refine": ("fixed", "cam15", "refine"),
    "fixed/cam15/single": ("fixed", "cam15", "single"),
    "fixed/cam40/before": ("fixed", "cam40", "before"),
    "fixed/cam40/refine": ("fixed", "cam40", "refine"),
    "flange/exact": ("flange", "exact", "fixed"),
    "flange/exact/before": ("flange", "exact", "before"),
    "flange/cam15/before": ("flange", "cam15", "before"),
    "flange/cam15/propagate": ("flange", "cam15", "propagate"),
    "flange/cam15/refine": ("flange", "cam15", "refine"),
    "flange/cam40/refine": ("flange", "cam40", "refine"),
}


def run_seed(seed: int, cache: Path) -> dict:
    """Render, calibrate and solve one seed; the result is cached as JSON."""
    out = cache / f"seed{seed:03d}.json"
    if out.exists():
        return json.loads(out.read_text())
    from sewtwin.calibration import warpsim as W
    from sewtwin.calibration.guidance import implied_pose_sigma, pose_sensitivity
    from sewtwin.calibration.intrinsics import (CameraIntrinsics, default_intrinsics_board,
                                                load_intrinsics, save_intrinsics)
    from sewtwin.calibration.layout import load_layout
    from sewtwin.calibration.solve import CameraModel
    from sewtwin.cell import load_cell
    from sewtwin.cli import main as cli

    t0 = time.time()
    cell, layout = load_cell(), load_layout()
    pos = cell.positioner
    cam = W.SimCamera.issue()
    board = default_intrinsics_board()
    rng = np.random.default_rng(20_000 + seed)
    row: dict = {"seed": seed}
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        poses = W.board_poses(cam, board, rng, 40)
        W.write_board_folder(d / "b40", cam, board, poses, rng)
        (d / "b15").mkdir()
        for f in sorted((d / "b40").glob("*.png"))[:15]:
            os.link(f, d / "b15" / f.name)
        cams = {}
        for name, folder in (("cam15", "b15"), ("cam40", "b40")):
            with contextlib.redirect_stdout(io.StringIO()):
                rc = cli(["calibrate", "intrinsics", "--images", str(d / folder), "--out",
                          str(d / f"{name}.yaml"), "--distance-m", "0.56"])
            if rc != 0:
                raise RuntimeError(f"seed {seed}: calibrate intrinsics exit {rc}")
            intr = load_intrinsics(d / f"{name}.yaml")
            cams[name] = CameraModel(intr.K, intr.dist, intr.size, intr.cov)
            q_true = np.r_[cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2], cam.dist]
            row[f"{name}_dq"] = (cams[name].params - q_true).tolist()
            row[f"{name}_sq"] = np.sqrt(np.diag(intr.cov)).tolist()
            mm, deg = implied_pose_sigma(cams[name], layout, pos.dh, pos.T_last_pbase, 0.56)
            row[f"{name}_implied"] = [float(max(mm)), float(max(deg))]
        save_intrinsics(d / "exact.yaml", CameraIntrinsics(cam.K, cam.dist, cam.size))
        cams["exact"] = CameraModel(cam.K, cam.dist, cam.size)
        A = pose_sensitivity(cams["exact"], layout, pos.dh, pos.T_last_pbase, 0.56)
        row["sens_mm_per_px"] = [float(1000 * np.linalg.norm(A[3:, i])) for i in range(4)]
        row["sens_deg_per_px"] = [float(np.degrees(np.linalg.norm(A[:3, i]))) for i in range(4)]
        sessions = {
            "fixed": W.fixed_session(cam, layout, pos.dh, pos.T_last_pbase, cell.T_world_temp,
                                     rng, n_views=12),
            "flange": W.flange_session(cam, layout, pos.dh, pos.T_last_pbase,
                                       cell.T_world_temp, rng, n_views=12)}
        for sname, s in sessions.items():
            W.write_session(d / sname, s)
        row.update(_solve_all(d, sessions, cams, layout, cell))
        row.update(_sensitivity_measured(d, sessions["fixed"], cams["exact"], layout, cell))
    row["seconds"] = time.time() - t0
    out.write_text(json.dumps(row))
    return row


def _solve_all(d, sessions, cams, layout, cell) -> dict:
    from sewtwin.calibration.solve import (_err6, estimate_T_world_temp, pose_error,
                                           single_view_average)
    from sewtwin.calibration.viewsfile import load_session

    pos = cell.positioner
    res, loaded = {}, {}
    for key, (sname, cname, how) in CONFIGS.items():
        cm = cams[cname]
        if (sname, cname) not in loaded:
            loaded[sname, cname] = load_session(
                d / sname, layout, n_joints=pos.n_joints, camera_matrix=cm.K, dist=cm.dist,
                image_size=cm.size, joint_lower=pos.lower, joint_upper=pos.upper)
        views = loaded[sname, cname].views
        truth = sessions[sname]["T_world_temp"]
        if how == "single":
            T = single_view_average(layout, cm, views, pos.dh, pos.T_last_pbase)
            e = pose_error(T, truth)
            res[key] = {"mm": e[0], "deg": e[1]}
            continue
        kw = dict(intrinsics="fixed", view_rms_factor=math.inf) if how == "before" \
            else dict(intrinsics=how)
        r = estimate_T_world_temp(layout, cm, views, pos.dh, pos.T_last_pbase, **kw)
        e6 = _err6(r.T_world_temp, truth)
        sd = np.sqrt(np.diag(r.cov))
        e = pose_error(r.T_world_temp, truth)
        res[key] = {"mm": e[0], "deg": e[1], "z": (e6 / sd).tolist(),
                    "chi2": r.mahalanobis2(truth), "sigma_mm": float(max(r.sigma_position_mm)),
                    "sigma_deg": float(max(r.sigma_rotation_deg)), "rms": r.rms_px,
                    "used": r.n_views_used}
    return res


def _sensitivity_measured(d, s, cam, layout, cell) -> dict:
    """Pose change per px of fx and of cx on the fixed session (re-solved, exact otherwise)."""
    from sewtwin.calibration.solve import CameraModel, estimate_T_world_temp, pose_error
    from sewtwin.calibration.viewsfile import load_session

    pos = cell.positioner
    views = load_session(d / "fixed", layout, n_joints=pos.n_joints, camera_matrix=cam.K,
                         dist=cam.dist).views
    r0 = estimate_T_world_temp(layout, cam, views, pos.dh, pos.T_last_pbase)
    out = {}
    for name, (i, j) in (("fx", (0, 0)), ("cx", (0, 2))):
        K = cam.K.copy()
        K[i, j] += 0.5
        r = estimate_T_world_temp(layout, CameraModel(K, cam.dist, cam.size), views, pos.dh,
                                  pos.T_last_pbase)
        e = pose_error(r.T_world_temp, r0.T_world_temp)
        out[f"meas_{name}"] = [2 * e[0], 2 * e[1]]   # per px
    return out


# ------------------------------------------------------------------ tables
def _stats(rows, key):
    a = [r[key] for r in rows]
    mm, deg = np.array([x["mm"] for x in a]), np.array([x["deg"] for x in a])
    st = {"max_mm": mm.max(), "max_deg": deg.max(), "med_mm": np.median(mm),
          "med_deg": np.median(deg), "mean_mm": mm.mean(), "mean_deg": deg.mean()}
    if "z" in a[0]:
        z = np.abs(np.array([x["z"] for x in a]))
        st["cover_axes"] = (z <= 3).mean(axis=0) * 100
        st["cover_all"] = np.all(z <= 3, axis=1).mean() * 100
        st["max_z"] = z.max()
        st["chi2"] = np.mean([x["chi2"] for x in a])
        st["sigma_mm"] = np.median([x["sigma_mm"] for x in a])
        st["sigma_deg"] = np.median([x["sigma_deg"] for x in a])
    return st


def tables(rows) -> str:
    n = len(rows)
    S = {k: _stats(rows, k) for k in CONFIGS}
    ax = lambda s: " / ".join(f"{v:.0f}" for v in s["cover_axes"])  # noqa: E731
    L = [f"(a) Honest: fixed camera, intrinsics from 15 board images, {n} seeds. 3-sigma "
         f"coverage per axis (rot x / y / z / pos x / y / z, %), required >= 95 %:", "",
         "| estimator | coverage per axis % | all 6 axes % | max abs(error)/sigma | mean chi^2 "
         "(6 dof) | median 1-sigma |", "| --- | --- | --- | --- | --- | --- |"]
    for key, label in (("fixed/cam15/before", "before (intrinsics taken as exact): baseline"),
                       ("fixed/cam15/propagate", "propagate the intrinsics' covariance"),
                       ("fixed/cam15/refine", "refine the intrinsics with the session "
                                              "(default)")):
        s = S[key]
        L.append(f"| {label} | {ax(s)} | {s['cover_all']:.0f} | {s['max_z']:.1f} | "
                 f"{s['chi2']:.1f} | {s['sigma_mm']:.3f} mm, {s['sigma_deg']:.4f} deg |")
    L += ["", f"(b) Accuracy, {n} seeds, required <= 0.1 mm and <= 0.02 deg on every seed "
              f"(the recipe is the camera on the flange):", "",
          "| session | intrinsics | estimator | max error | median error | vs baseline "
          "(mean error ratio) |", "| --- | --- | --- | --- | --- | --- |"]

    def acc(key, label, base):
        s = S[key]
        ratio = ""
        if base:
            b = S[base]
            ratio = (f"{b['mean_mm'] / s['mean_mm']:.1f}x / {b['mean_deg'] / s['mean_deg']:.1f}x "
                     f"vs {base.split('/')[-1]}")
        return (f"| {label} | {s['max_mm']:.3f} mm, {s['max_deg']:.4f} deg | "
                f"{s['med_mm']:.3f} mm, {s['med_deg']:.4f} deg | {ratio} |")
    L += [acc("fixed/cam15/single", "fixed | 15 board images | average of single-view solvePnP",
              None),
          acc("fixed/cam15/before", "fixed | 15 board images | before", "fixed/cam15/single"),
          acc("fixed/cam15/propagate", "fixed | 15 board images | propagate",
              "fixed/cam15/before"),
          acc("fixed/cam15/refine", "fixed | 15 board images | refine", "fixed/cam15/before"),
          acc("fixed/cam40/before", "fixed | 40 board images | before", None),
          acc("fixed/cam40/refine", "fixed | 40 board images | refine", "fixed/cam40/before"),
          acc("flange/cam15/before", "flange | 15 board images | before", None),
          acc("flange/cam15/propagate", "flange | 15 board images | propagate",
              "flange/cam15/before"),
          acc("flange/cam15/refine", "flange | 15 board images | refine",
              "flange/cam15/before"),
          acc("flange/cam40/refine", "flange | 40 board images | refine",
              "flange/cam15/before")]
    L += ["", f"(c) Exact intrinsics (camera file without covariance), {n} seeds: must not be "
              f"worse than before:", "",
          "| session | estimator | max error | median error | 3-sigma all axes % | max "
          "abs(error)/sigma |", "| --- | --- | --- | --- | --- | --- |"]
    for key, label in (("fixed/exact/before", "fixed | before"), ("fixed/exact", "fixed | now"),
                       ("flange/exact/before", "flange | before"),
                       ("flange/exact", "flange | now")):
        s = S[key]
        L.append(f"| {label} | {s['max_mm']:.4f} mm, {s['max_deg']:.4f} deg | "
                 f"{s['med_mm']:.4f} mm, {s['med_deg']:.4f} deg | {s['cover_all']:.0f} | "
                 f"{s['max_z']:.1f} |")
    dq = np.abs(np.array([r["cam15_dq"] for r in rows]))
    sq = np.array([r["cam15_sq"] for r in rows])
    dq40 = np.abs(np.array([r["cam40_dq"] for r in rows]))
    zq = dq / sq
    imp = np.array([r["cam15_implied"] for r in rows])
    imp40 = np.array([r["cam40_implied"] for r in rows])
    sens = np.array([r["sens_mm_per_px"] for r in rows])
    sensd = np.array([r["sens_deg_per_px"] for r in rows])
    mfx = np.array([r["meas_fx"] for r in rows])
    mcx = np.array([r["meas_cx"] for r in rows])
    L += ["", f"Intrinsics from 15 board images: |error| fx {np.median(dq[:, 0]):.2f} px median, "
              f"{dq[:, 0].max():.2f} max; cx {np.median(dq[:, 2]):.2f} / {dq[:, 2].max():.2f} px; "
              f"reported 1-sigma fx {sq[:, 0].min():.2f}-{sq[:, 0].max():.2f} px, cx "
              f"{sq[:, 2].min():.2f}-{sq[:, 2].max():.2f} px; error/sigma RMS per parameter "
              + " ".join(f"{v:.2f}" for v in np.sqrt(np.mean(zq ** 2, axis=0)))
              + f" (1 is honest). 40 images: |error| fx max {dq40[:, 0].max():.2f} px, cx "
              f"{dq40[:, 2].max():.2f} px.",
          f"Implied fixed-camera pose 1-sigma printed by `calibrate intrinsics --distance-m "
          f"0.56`: 15 images {np.median(imp[:, 0]):.3f} mm, {np.median(imp[:, 1]):.4f} deg "
          f"(median); 40 images {np.median(imp40[:, 0]):.3f} mm, "
          f"{np.median(imp40[:, 1]):.4f} deg.",
          f"Sensitivity (fixed camera 0.56 m from the template): per px of fx "
          f"{np.median(sens[:, 0]):.2f} mm (nominal model), {np.median(mfx[:, 0]):.2f} mm, "
          f"{np.median(mfx[:, 1]):.4f} deg (re-solved sessions, median); per px of cx "
          f"{np.median(sens[:, 2]):.2f} mm, {np.median(sensd[:, 2]):.4f} deg (model), "
          f"{np.median(mcx[:, 0]):.2f} mm, {np.median(mcx[:, 1]):.4f} deg (re-solved).",
          f"Time per seed {np.median([r['seconds'] for r in rows]):.0f} s (median, one process)."]
    return "\n".join(L)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=40, help="seeds 0..N-1")
    ap.add_argument("--jobs", type=int, default=1, help="parallel worker processes")
    ap.add_argument("--cache", type=Path,
                    default=Path(tempfile.gettempdir()) / "sewtwin-bench-calib-intrinsics",
                    help="folder of per-seed JSON results (delete it to start over)")
    ap.add_argument("--tables", action="store_true",
                    help="only print the tables from what the cache holds")
    args = ap.parse_args()
    args.cache.mkdir(parents=True, exist_ok=True)
    from tqdm import tqdm

    seeds = list(range(args.seeds))
    t0 = time.time()
    if args.tables:
        rows = [json.loads((args.cache / f"seed{s:03d}.json").read_text()) for s in seeds
                if (args.cache / f"seed{s:03d}.json").exists()]
    elif args.jobs > 1:
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(args.jobs) as ex:
            futs = [ex.submit(run_seed, s, args.cache) for s in seeds]
            rows = [f.result() for f in tqdm(as_completed(futs), total=len(futs),
                                             desc="seeds", unit="seed")]
    else:
        rows = [run_seed(s, args.cache) for s in tqdm(seeds, desc="seeds", unit="seed")]
    rows.sort(key=lambda r: r["seed"])
    for r in rows:
        print(f"seed {r['seed']:2d}: " + " | ".join(
            f"{k} {r[k]['mm']:.3f} mm {r[k]['deg']:.4f} deg" for k in
            ("fixed/cam15/before", "fixed/cam15/refine", "flange/cam15/refine",
             "fixed/exact")))
    print(f"\n{len(rows)} seeds in {time.time() - t0:.0f} s wall ({args.jobs} jobs)\n")
    print(tables(rows))


if __name__ == "__main__":
    main()
