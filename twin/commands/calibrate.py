"""``sewtwin calibrate``: T_world_temp from marker images, intrinsics, marker sheets, rehearsal.

Forms::

    sewtwin calibrate --images DIR --intrinsics CAM.yaml [--layout MARKERS.yaml]
                      [--cell CELL.yaml [--write]] [--out RESULT.yaml]
    sewtwin calibrate intrinsics --images DIR --out CAM.yaml [board options]
    sewtwin calibrate markers --out DIR [--layout MARKERS.yaml] [--dpi 300]
    sewtwin calibrate rehearse [--views 12] [--seed 0] [--corrupt 0.2] [--out DIR]

The first form (no subcommand) solves: DIR holds the images and ``views.yaml`` (angles and
camera pose per image, see :mod:`sewtwin.calibration.viewsfile`). Exit 0 on success, 2 on bad input
(nothing is written then), 1 when ``rehearse`` misses its accuracy limits.
"""

from __future__ import annotations

import argparse
import sys

__all__ = ["register"]


def register(subparsers) -> None:
    """Add the ``calibrate`` subcommand (and its own subcommands) to the CLI."""
    p = subparsers.add_parser(
        "calibrate", help="estimate T_world_temp from fiducial images (and related tools)",
        description="Estimate T_world_temp (paper eq. 15) from images of the template's "
                    "markers taken at known positioner angles. Without a subcommand: solve.",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    _solve_args(p)
    p.set_defaults(func=_run_solve, calib_cmd=None)
    sub = p.add_subparsers(dest="calib_cmd", metavar="{solve,intrinsics,markers,rehearse}")
    s = sub.add_parser("solve", help="the default: T_world_temp from an image folder")
    _solve_args(s)
    s.set_defaults(func=_run_solve)

    i = sub.add_parser("intrinsics", help="camera intrinsics from ChArUco board images")
    i.add_argument("--images", required=True, help="folder of board images (png/jpg/bmp/tif)")
    i.add_argument("--out", required=True, help="camera YAML file to write")
    i.add_argument("--squares", type=int, nargs=2, default=[11, 7], metavar=("COLS", "ROWS"))
    i.add_argument("--square-m", type=float, default=0.020)
    i.add_argument("--marker-m", type=float, default=0.015)
    i.add_argument("--dictionary", default="DICT_5X5_100")
    i.add_argument("--min-corners", type=int, default=10)
    i.set_defaults(func=_run_intrinsics)

    m = sub.add_parser("markers", help="printable marker sheets (PDF + PNG) at true scale")
    m.add_argument("--layout", help="marker layout YAML (default: the built-in hat layout)")
    m.add_argument("--out", required=True, help="folder for markers.pdf and markers_pN.png")
    m.add_argument("--dpi", type=float, default=300.0)
    m.add_argument("--with-intrinsics-board", action="store_true",
                   help="also print the default intrinsics ChArUco board")
    m.set_defaults(func=_run_markers)

    r = sub.add_parser("rehearse", help="synthetic views of the built-in cell; prints the "
                                        "error against the truth")
    r.add_argument("--cell", help="cell file (default: the built-in hat cell)")
    r.add_argument("--layout", help="marker layout YAML (default: built-in)")
    r.add_argument("--views", type=int, default=12)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--corrupt", type=float, default=0.0,
                   help="fraction of views to corrupt (wrong ids, flipped pose, gross corners)")
    r.add_argument("--noise", type=float, default=2.0, help="grey-level noise sigma")
    r.add_argument("--blur-max", type=float, default=0.8, help="max blur sigma, px")
    r.add_argument("--out", help="also write the images, views.yaml and camera.yaml here "
                                 "(a folder `sewtwin calibrate --images` can read)")
    r.set_defaults(func=_run_rehearse)


def _solve_args(p) -> None:
    p.add_argument("--images", help="folder with the images and views.yaml")
    p.add_argument("--intrinsics", help="camera YAML (from `sewtwin calibrate intrinsics`)")
    p.add_argument("--layout", help="marker layout YAML (default: the built-in hat layout)")
    p.add_argument("--cell", help="cell file: positioner DH from it; with --write, "
                                  "T_world_temp is written back (backup CELL.yaml.bak)")
    p.add_argument("--write", action="store_true", help="write the result into --cell")
    p.add_argument("--out", help="write the result to this YAML file")
    p.add_argument("--min-views", type=int, default=3)


def _fmt_T(T) -> str:
    from sewtwin.transforms import pose_from_transform

    p, q = pose_from_transform(T)
    rows = "\n".join("    [" + ", ".join(f"{v: .6f}" for v in r) + "]" for r in T)
    return (f"  position_m: [{p[0]:.6f}, {p[1]:.6f}, {p[2]:.6f}]\n"
            f"  quaternion_xyzw: [{q[0]:.8f}, {q[1]:.8f}, {q[2]:.8f}, {q[3]:.8f}]\n"
            f"  matrix:\n{rows}")


def _report(res) -> str:
    lines = ["T_world_temp:", _fmt_T(res.T_world_temp),
             f"1-sigma position (world x, y, z): "
             + ", ".join(f"{v:.4f}" for v in res.sigma_position_mm) + " mm",
             f"1-sigma rotation (about world x, y, z): "
             + ", ".join(f"{v:.5f}" for v in res.sigma_rotation_deg) + " deg",
             f"  of which measurement: pos "
             + ", ".join(f"{1000 * v:.4f}" for v in res.cov_measurement.diagonal()[3:] ** 0.5)
             + " mm; camera/arm pose: pos "
             + ", ".join(f"{1000 * v:.4f}" for v in res.cov_extrinsic.diagonal()[3:] ** 0.5)
             + " mm",
             f"reprojection RMS {res.rms_px:.3f} px over {res.n_points} points in "
             f"{res.n_views_used} of {len(res.per_view)} views ({res.mode} camera)"]
    if res.T_flange_cam is not None:
        lines += ["T_flange_cam:", _fmt_T(res.T_flange_cam)]
    lines.append("views:")
    for v in res.per_view:
        state = "used" if v["used"] else f"REJECTED: {v['reason']}"
        lines.append(f"  {v['name']}: {v['n_points']} points, {v.get('n_inliers', 0)} inliers, "
                     f"rms {v['rms_px']:.3f} px, {state}")
    return "\n".join(lines)


def _result_yaml(res, note: str) -> str:
    import yaml

    from sewtwin.transforms import pose_from_transform

    p, q = pose_from_transform(res.T_world_temp)
    doc = {"T_world_temp": {"position_m": [float(v) for v in p],
                            "quaternion_xyzw": [float(v) for v in q]},
           "T_world_temp_sigma": {"position_mm": [float(v) for v in res.sigma_position_mm],
                                  "rotation_deg": [float(v) for v in res.sigma_rotation_deg]},
           "covariance_rad_m": [[float(v) for v in r] for r in res.cov],
           "reprojection_rms_px": float(res.rms_px),
           "views": [{k: (float(v) if isinstance(v, float) else v) for k, v in e.items()}
                     for e in res.per_view]}
    if res.T_flange_cam is not None:
        p, q = pose_from_transform(res.T_flange_cam)
        doc["T_flange_cam"] = {"position_m": [float(v) for v in p],
                               "quaternion_xyzw": [float(v) for v in q]}
    return f"# {note}\n" + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None)


def _run_solve(args) -> int:
    from datetime import datetime, timezone

    from sewtwin.calibration.cellfile import write_T_world_temp
    from sewtwin.calibration.intrinsics import load_intrinsics
    from sewtwin.calibration.layout import load_layout
    from sewtwin.calibration.solve import CameraModel, estimate_T_world_temp
    from sewtwin.calibration.viewsfile import load_session
    from sewtwin.cell import load_cell
    from sewtwin.errors import ConfigError
    from sewtwin.fileio import atomic_write

    if not args.images:
        raise ConfigError("expected --images DIR (a folder with the images and views.yaml); "
                          "see `sewtwin calibrate --help`", field="--images")
    if not args.intrinsics:
        raise ConfigError("missing camera intrinsics: expected --intrinsics CAM.yaml (make one "
                          "with `sewtwin calibrate intrinsics`)", field="--intrinsics")
    if args.write and not args.cell:
        raise ConfigError("--write needs --cell CELL.yaml", field="--write")
    intr = load_intrinsics(args.intrinsics)
    layout = load_layout(args.layout)
    cell = load_cell(args.cell)
    cam = CameraModel(intr.K, intr.dist, intr.size)
    sess = load_session(args.images, layout, n_joints=cell.positioner.n_joints,
                        camera_matrix=intr.K, dist=intr.dist, image_size=intr.size)
    res = estimate_T_world_temp(layout, cam, sess.views, cell.positioner.dh,
                                cell.positioner.T_last_pbase,
                                sigma_extrinsic_m=sess.sigma_extrinsic_m,
                                sigma_extrinsic_rad=sess.sigma_extrinsic_rad,
                                sigma_theta_rad=sess.sigma_theta_rad, min_views=args.min_views)
    print(_report(res))
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    note = (f"sewtwin calibrate {stamp}, {res.n_views_used} views, rms {res.rms_px:.3f} px")
    if args.out:
        with atomic_write(args.out) as f:
            f.write(_result_yaml(res, note))
        print(f"wrote {args.out}")
    if args.write:
        bak = write_T_world_temp(args.cell, res.T_world_temp, res.sigma_position_mm,
                                 res.sigma_rotation_deg, note)
        print(f"wrote T_world_temp into {args.cell} (backup {bak})")
    return 0


def _image_files(folder):
    from pathlib import Path

    from sewtwin.errors import CalibrationError

    d = Path(folder)
    if not d.is_dir():
        raise CalibrationError("image folder not found", file=d)
    files = sorted(f for f in d.iterdir()
                   if f.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"))
    if not files:
        raise CalibrationError("no images (png, jpg, bmp, tif) in the folder", file=d)
    return files


def _run_intrinsics(args) -> int:
    import numpy as np

    from sewtwin.calibration.intrinsics import calibrate_intrinsics, save_intrinsics
    from sewtwin.calibration.layout import BoardSpec, build_layout

    board = BoardSpec("intrinsics", args.dictionary, tuple(args.squares), args.square_m,
                      args.marker_m, 0, np.eye(4))
    build_layout("intrinsics", [board], [])   # validates the board (ids, sizes)
    files = _image_files(args.images)
    intr = calibrate_intrinsics([(f.name, f) for f in files], board,
                                min_corners=args.min_corners)
    K = intr.K
    print(f"intrinsics from {sum(v['used'] for v in intr.per_view)} of {len(files)} views: "
          f"RMS {intr.rms_px:.3f} px")
    print(f"  fx {K[0, 0]:.2f} fy {K[1, 1]:.2f} cx {K[0, 2]:.2f} cy {K[1, 2]:.2f} px; "
          f"dist " + " ".join(f"{v:.5f}" for v in intr.dist))
    for v in intr.per_view:
        state = "used" if v["used"] else f"REJECTED: {v['reason']}"
        print(f"  {v['name']}: {v['n_corners']} corners, rms {v['rms_px']:.3f} px, {state}")
    save_intrinsics(args.out, intr)
    print(f"wrote {args.out}")
    return 0


def _run_markers(args) -> int:
    from sewtwin.calibration.intrinsics import default_intrinsics_board
    from sewtwin.calibration.layout import load_layout
    from sewtwin.calibration.sheets import write_sheets

    layout = load_layout(args.layout)
    extra = [default_intrinsics_board()] if args.with_intrinsics_board else []
    for f in write_sheets(layout, args.out, dpi=args.dpi, extra=extra):
        print(f"wrote {f}")
    return 0


def _run_rehearse(args) -> int:
    import numpy as np

    from sewtwin.calibration.layout import load_layout
    from sewtwin.calibration.solve import estimate_T_world_temp, pose_error, single_view_average
    from sewtwin.calibration.synthetic import corrupt_views, make_session, template_occluder
    from sewtwin.cell import load_cell

    cell = load_cell(args.cell)
    layout = load_layout(args.layout)
    rng = np.random.default_rng(args.seed)
    dh, T_lp = cell.positioner.dh, cell.positioner.T_last_pbase
    sess = make_session(layout, dh, rng, n_views=args.views, T_world_temp=cell.T_world_temp,
                        T_last_pbase=T_lp, noise_sigma=args.noise,
                        blur_px=(min(0.3, args.blur_max), args.blur_max),
                        occluder=template_occluder(cell.template))
    views = sess.views
    kinds = [""] * len(views)
    if args.corrupt > 0:
        views, kinds = corrupt_views(sess, layout, rng, args.corrupt)
    res = estimate_T_world_temp(layout, sess.camera_model, views, dh, T_lp)
    dp, da = pose_error(res.T_world_temp, sess.T_world_temp)
    bp, ba = pose_error(single_view_average(layout, sess.camera_model, views, dh, T_lp),
                        sess.T_world_temp)
    print(_report(res))
    print(f"synthetic: {len(views)} views 1280x960 f=1000 px, noise {args.noise} grey, blur "
          f"<= {args.blur_max} px, markers {sess.distances_m.min():.2f}-"
          f"{sess.distances_m.max():.2f} m from the camera; corrupted: "
          + (", ".join(f"{v.name}={k}" for v, k in zip(views, kinds) if k) or "none"))
    print(f"error against the truth: {dp:.4f} mm, {da:.5f} deg "
          f"(3-sigma region {'contains' if res.contains(sess.T_world_temp) else 'MISSES'} "
          f"the truth)")
    print(f"baseline (average of single-view solvePnP): {bp:.4f} mm, {ba:.5f} deg")
    if args.out:
        _write_rehearsal(args.out, sess)
    lim = (0.5, 0.1) if args.corrupt > 0 else (0.1, 0.02)
    ok = dp <= lim[0] and da <= lim[1]
    print(f"{'PASS' if ok else 'FAIL'}: limit {lim[0]} mm, {lim[1]} deg")
    return 0 if ok else 1


def _write_rehearsal(out, sess) -> None:
    from pathlib import Path

    import cv2

    from sewtwin.calibration.intrinsics import CameraIntrinsics, save_intrinsics
    from sewtwin.calibration.viewsfile import write_views_yaml

    d = Path(out)
    d.mkdir(parents=True, exist_ok=True)
    files = []
    for v, img in zip(sess.views, sess.images):
        f = f"{v.name}.png"
        if not cv2.imwrite(str(d / f), img):
            from sewtwin.errors import CalibrationError
            raise CalibrationError("could not write image", file=d / f)
        files.append(f)
    write_views_yaml(d, files, sess.thetas, T_world_cam=sess.T_world_cam_told,
                     comment="synthetic session from `sewtwin calibrate rehearse`")
    save_intrinsics(d / "camera.yaml", CameraIntrinsics(sess.camera.K, sess.camera.dist,
                                                        sess.camera.size, 0.0))
    print(f"wrote {len(files)} images, views.yaml and camera.yaml to {d}", file=sys.stderr)
