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

import numpy as np

__all__ = ["register"]


_D = argparse.ArgumentDefaultsHelpFormatter


def register(subparsers) -> None:
    """Add the ``calibrate`` subcommand (and its own subcommands) to the CLI."""
    p = subparsers.add_parser(
        "calibrate", help="estimate T_world_temp from fiducial images (and related tools)",
        description="Estimate T_world_temp (paper eq. 15) from images of the template's "
                    "markers taken at known positioner angles. Without a subcommand: solve. "
                    "File formats and the capture recipe: docs/calibration.md.",
        formatter_class=_D)
    _solve_args(p)
    p.set_defaults(func=_run_solve, calib_cmd=None)
    sub = p.add_subparsers(dest="calib_cmd", metavar="{solve,intrinsics,markers,rehearse}")
    s = sub.add_parser("solve", help="the default: T_world_temp from an image folder",
                       formatter_class=_D)
    _solve_args(s)
    s.set_defaults(func=_run_solve)

    i = sub.add_parser("intrinsics", help="camera intrinsics (and their covariance) from "
                                          "ChArUco board images", formatter_class=_D,
                       description="Calibrate the camera from images of a ChArUco board and "
                                   "write the camera file with the intrinsics' covariance; "
                                   "print the T_world_temp uncertainty these intrinsics imply "
                                   "at a working distance and how many more images of which "
                                   "kind would bring it under the target.")
    i.add_argument("--images", required=True,
                   help="folder of board images (png, jpg, bmp, tif)")
    i.add_argument("--out", required=True, help="camera YAML file to write")
    i.add_argument("--squares", type=int, nargs=2, default=[11, 7], metavar=("COLS", "ROWS"),
                   help="board squares: columns and rows (rows must be odd)")
    i.add_argument("--square-m", type=float, default=0.020, help="chessboard square side, m")
    i.add_argument("--marker-m", type=float, default=0.015, help="ArUco marker side, m")
    i.add_argument("--dictionary", default="DICT_5X5_100",
                   help="OpenCV ArUco dictionary of the board's markers (ids from 0)")
    i.add_argument("--min-corners", type=int, default=10,
                   help="images with fewer ChArUco corners found are rejected")
    i.add_argument("--min-views", type=int, default=4,
                   help="fewer usable images is an error (10-20 are recommended)")
    i.add_argument("--distance-m", type=float, default=0.6,
                   help="working distance camera to template for the implied pose "
                        "uncertainty, m")
    i.add_argument("--target-sigma-mm", type=float, default=0.1,
                   help="1-sigma position target the advice aims at, mm")
    i.add_argument("--target-sigma-deg", type=float, default=0.02,
                   help="1-sigma rotation target the advice aims at, deg")
    i.add_argument("--cell", help="cell whose positioner moves the template in the nominal "
                                  "session (default: the built-in hat cell)")
    i.add_argument("--layout", help="marker layout of the nominal session (default: the "
                                    "built-in hat layout)")
    i.set_defaults(func=_run_intrinsics)

    m = sub.add_parser("markers", help="printable marker sheets (PDF + PNG) at true scale",
                       formatter_class=_D)
    m.add_argument("--layout", help="marker layout YAML (default: the built-in hat layout)")
    m.add_argument("--out", required=True, help="folder for markers.pdf and markers_pN.png")
    m.add_argument("--dpi", type=float, default=300.0,
                   help="resolution of the PNG sheets (the PDF is vector-exact)")
    m.add_argument("--with-intrinsics-board", action="store_true",
                   help="also print the default intrinsics ChArUco board (11 x 7, 20 mm "
                        "squares, 15 mm DICT_5X5_100 markers, 10 mm margin)")
    m.set_defaults(func=_run_markers)

    r = sub.add_parser("rehearse", help="synthetic views of the built-in cell; prints the "
                                        "error against the truth", formatter_class=_D)
    r.add_argument("--cell", help="cell file (default: the built-in hat cell)")
    r.add_argument("--layout", help="marker layout YAML (default: built-in)")
    r.add_argument("--views", type=int, default=12, help="number of views to render")
    r.add_argument("--seed", type=int, default=0, help="random seed of the synthetic session")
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
    p.add_argument("--cell", help="cell file: positioner DH and joint limits from it "
                                  "(default: the built-in hat cell); with --write, "
                                  "T_world_temp is written back (backup CELL.yaml.bak)")
    p.add_argument("--write", action="store_true",
                   help="write the result into --cell (refused above --max-sigma-mm or "
                        "--max-sigma-deg unless --force)")
    p.add_argument("--force", action="store_true",
                   help="--write even when the 1-sigma is above the limits")
    p.add_argument("--max-sigma-mm", type=float, default=0.1,
                   help="--write only if the position 1-sigma on every world axis is at "
                        "most this, mm")
    p.add_argument("--max-sigma-deg", type=float, default=0.02,
                   help="--write only if the rotation 1-sigma about every world axis is at "
                        "most this, deg")
    p.add_argument("--out", help="write the result (pose, 1-sigma, covariance, views) to "
                                 "this YAML file")
    p.add_argument("--min-views", type=int, default=3,
                   help="fewer usable views is an error (12 or more are recommended: "
                        "docs/calibration.md, capture recipe)")
    p.add_argument("--intrinsics-mode", choices=("refine", "propagate", "fixed"),
                   default="refine",
                   help="with a covariance in the camera file: refine the intrinsics with the "
                        "session's views (prior: the camera file), or only propagate their "
                        "covariance, or take them as exact")


def _fmt_T(T) -> str:
    from sewtwin.transforms import pose_from_transform

    p, q = pose_from_transform(T)
    rows = "\n".join("    [" + ", ".join(f"{v: .6f}" for v in r) + "]" for r in T)
    return (f"  position_m: [{p[0]:.6f}, {p[1]:.6f}, {p[2]:.6f}]\n"
            f"  quaternion_xyzw: [{q[0]:.8f}, {q[1]:.8f}, {q[2]:.8f}, {q[3]:.8f}]\n"
            f"  matrix:\n{rows}")


def _mm(v) -> str:
    return ", ".join(f"{1000 * float(x):.4f}" for x in v)


def _report(res) -> str:
    sd = lambda C: np.sqrt(np.maximum(np.diag(C), 0.0))  # noqa: E731
    lines = ["T_world_temp:", _fmt_T(res.T_world_temp),
             "1-sigma position (world x, y, z): "
             + ", ".join(f"{v:.4f}" for v in res.sigma_position_mm) + " mm",
             "1-sigma rotation (about world x, y, z): "
             + ", ".join(f"{v:.5f}" for v in res.sigma_rotation_deg) + " deg",
             f"  of which (position, mm): images {_mm(sd(res.cov_measurement)[3:])}; "
             f"intrinsics {_mm(sd(res.cov_intrinsics)[3:])} ({res.intrinsics_mode}); "
             f"camera/arm pose {_mm(sd(res.cov_extrinsic)[3:])}; "
             f"joint angles {_mm(sd(res.cov_theta)[3:])}",
             f"reprojection RMS {res.rms_px:.3f} px over {res.n_points} points in "
             f"{res.n_views_used} of {len(res.per_view)} views ({res.mode} camera)"]
    if res.intrinsics_sigma is not None:
        q = res.camera.params
        lines.append("intrinsics refined by the session: "
                     + ", ".join(f"{n} {float(v):.2f} +- {float(e):.2f}" for n, v, e in
                                 zip(("fx", "fy", "cx", "cy"), q[:4], res.intrinsics_sigma[:4]))
                     + " px")
    if res.T_flange_cam is not None:
        lines += ["T_flange_cam:", _fmt_T(res.T_flange_cam)]
    lines.append("views:")
    for v in res.per_view:
        state = "used" if v["used"] else f"REJECTED: {v['reason']}"
        lines.append(f"  {v['name']}: {v['n_points']} points, {v.get('n_inliers', 0)} inliers, "
                     f"rms {v['rms_px']:.3f} px, {state}")
    return "\n".join(lines)


COV_ORDER = ["rot_x_rad", "rot_y_rad", "rot_z_rad", "pos_x_m", "pos_y_m", "pos_z_m"]


def _result_yaml(res, note: str) -> str:
    import yaml

    from sewtwin.transforms import pose_from_transform

    p, q = pose_from_transform(res.T_world_temp)
    doc = {"T_world_temp": {"position_m": [float(v) for v in p],
                            "quaternion_xyzw": [float(v) for v in q]},
           "T_world_temp_sigma": {"position_mm": [float(v) for v in res.sigma_position_mm],
                                  "rotation_deg": [float(v) for v in res.sigma_rotation_deg]},
           "covariance_order": COV_ORDER,
           "covariance_rad_m": [[float(v) for v in r] for r in res.cov],
           "reprojection_rms_px": float(res.rms_px),
           "mode": res.mode,
           "intrinsics_mode": res.intrinsics_mode}
    if res.T_flange_cam is not None:
        p, q = pose_from_transform(res.T_flange_cam)
        doc["T_flange_cam"] = {"position_m": [float(v) for v in p],
                               "quaternion_xyzw": [float(v) for v in q]}
    if res.intrinsics_sigma is not None:
        K = res.camera.K
        doc["intrinsics_refined"] = {
            "camera_matrix_px": [[float(v) for v in r] for r in K],
            "dist_coeffs": [float(v) for v in res.camera.dist],
            "sigma": [float(v) for v in res.intrinsics_sigma]}
    doc["views"] = [{k: (float(v) if isinstance(v, float) else v) for k, v in e.items()}
                    for e in res.per_view]
    return f"# {note}\n" + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None)


def _write_text(path, text: str, inputs=()) -> None:
    """Write an output file whole (sewtwin.fileio), or fail with one line, nothing written."""
    from sewtwin.errors import OutputError
    from sewtwin.fileio import atomic_write, check_output

    out = check_output(path, inputs=inputs)
    try:
        with atomic_write(out) as f:
            f.write(text)
    except OSError as e:
        raise OutputError(f"cannot write: {e.strerror or e}; nothing was written",
                          file=out, field="--out") from None


def _run_solve(args) -> int:
    from datetime import datetime, timezone

    from sewtwin.calibration.cellfile import write_T_world_temp
    from sewtwin.calibration.intrinsics import load_intrinsics
    from sewtwin.calibration.layout import load_layout
    from sewtwin.calibration.solve import CameraModel, estimate_T_world_temp
    from sewtwin.calibration.viewsfile import load_session
    from sewtwin.cell import load_cell
    from sewtwin.errors import ConfigError

    if not args.images:
        raise ConfigError("expected --images DIR (a folder with the images and views.yaml); "
                          "see `sewtwin calibrate --help`", field="--images")
    if not args.intrinsics:
        raise ConfigError("missing camera intrinsics: expected --intrinsics CAM.yaml (make one "
                          "with `sewtwin calibrate intrinsics`)", field="--intrinsics")
    if args.write and not args.cell:
        raise ConfigError("--write needs --cell CELL.yaml", field="--write")
    for name in ("min_views", "max_sigma_mm", "max_sigma_deg"):
        v = getattr(args, name)
        if not (v > 0 and np.isfinite(v)):
            raise ConfigError(f"expected a number > 0, got {v}",
                              field="--" + name.replace("_", "-"))
    from pathlib import Path

    inputs = [args.intrinsics, args.layout, args.cell, Path(args.images) / "views.yaml"]
    if args.out:
        _write_text_check(args.out, inputs)
    intr = load_intrinsics(args.intrinsics)
    layout = load_layout(args.layout)
    cell = load_cell(args.cell)
    pos = cell.positioner
    cam = CameraModel(intr.K, intr.dist, intr.size, intr.cov)
    sess = load_session(args.images, layout, n_joints=pos.n_joints, camera_matrix=intr.K,
                        dist=intr.dist if len(intr.dist) else None, image_size=intr.size,
                        joint_lower=pos.lower, joint_upper=pos.upper, progress=True,
                        image_size_at=intr.size_at)
    if sess.unlisted:
        more = f" and {len(sess.unlisted) - 5} more" if len(sess.unlisted) > 5 else ""
        print(f"note: {len(sess.unlisted)} image(s) in {args.images} are not listed in "
              f"views.yaml and were not used: {', '.join(sess.unlisted[:5])}{more}")
    if intr.cov is None and args.intrinsics_mode != "fixed":
        print(f"note: {args.intrinsics} has no covariance block: the intrinsics are taken as "
              f"exact and their error is not in the 1-sigma (make the camera file with "
              f"`sewtwin calibrate intrinsics`)")
    res = estimate_T_world_temp(layout, cam, sess.views, pos.dh, pos.T_last_pbase,
                                sigma_extrinsic_m=sess.sigma_extrinsic_m,
                                sigma_extrinsic_rad=sess.sigma_extrinsic_rad,
                                sigma_theta_rad=sess.sigma_theta_rad, min_views=args.min_views,
                                intrinsics=args.intrinsics_mode)
    print(_report(res))
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    note = (f"sewtwin calibrate {stamp}, {res.n_views_used} views, rms {res.rms_px:.3f} px")
    if args.out:
        _write_text(args.out, _result_yaml(res, note), inputs)
        print(f"wrote {args.out}")
    if not args.write:
        return 0
    over = [f"position 1-sigma {max(res.sigma_position_mm):.4f} mm > --max-sigma-mm "
            f"{args.max_sigma_mm:g}"] if max(res.sigma_position_mm) > args.max_sigma_mm else []
    if max(res.sigma_rotation_deg) > args.max_sigma_deg:
        over.append(f"rotation 1-sigma {max(res.sigma_rotation_deg):.5f} deg > "
                    f"--max-sigma-deg {args.max_sigma_deg:g}")
    if over and not args.force:
        print(f"NOT written into {args.cell}: {'; '.join(over)}. Take more views, or more or "
              f"better intrinsics images, or put the camera on the flange "
              f"(docs/calibration.md, capture recipe); --force writes anyway.")
        return 1
    bak = write_T_world_temp(args.cell, res.T_world_temp, res.sigma_position_mm,
                             res.sigma_rotation_deg, note)
    print(f"wrote T_world_temp into {args.cell} (backup {bak})"
          + (f"; forced past: {'; '.join(over)}" if over else ""))
    return 0


def _write_text_check(out, inputs) -> None:
    """--out checks before the work: not an input, not a folder, its folder writable."""
    from sewtwin.fileio import check_output

    check_output(out, inputs=inputs)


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
    from sewtwin.calibration.intrinsics import calibrate_intrinsics
    from sewtwin.calibration.layout import BoardSpec, build_layout, load_layout
    from sewtwin.calibration.solve import CameraModel
    from sewtwin.cell import load_cell
    from sewtwin.errors import ConfigError

    for name in ("square_m", "marker_m", "distance_m", "target_sigma_mm", "target_sigma_deg"):
        v = getattr(args, name)
        if not (v > 0 and np.isfinite(v)):
            raise ConfigError(f"expected a number > 0, got {v}",
                              field="--" + name.replace("_", "-"))
    if args.min_views < 4 or args.min_corners < 4:
        raise ConfigError("expected at least 4", field="--min-views" if args.min_views < 4
                          else "--min-corners")
    board = BoardSpec("intrinsics", args.dictionary, tuple(args.squares), args.square_m,
                      args.marker_m, 0, np.eye(4), 0.01)
    try:
        build_layout("intrinsics", [board], [])   # validates the board (ids, sizes, rows)
    except ConfigError as e:
        raise ConfigError(e.message, field="--squares" if "squares" in (e.field or "")
                          or "rows" in e.message else "--dictionary") from None
    _write_text_check(args.out, [])
    layout = load_layout(args.layout)
    cell = load_cell(args.cell)
    files = _image_files(args.images)
    intr = calibrate_intrinsics([(f.name, f) for f in files], board,
                                min_corners=args.min_corners, min_views=args.min_views,
                                progress=True)
    K = intr.K
    print(f"intrinsics from {sum(v['used'] for v in intr.per_view)} of {len(files)} views: "
          f"RMS {intr.rms_px:.3f} px")
    sg = intr.sigma
    print(f"  fx {K[0, 0]:.2f} +- {sg[0]:.2f}  fy {K[1, 1]:.2f} +- {sg[1]:.2f}  "
          f"cx {K[0, 2]:.2f} +- {sg[2]:.2f}  cy {K[1, 2]:.2f} +- {sg[3]:.2f} px (1-sigma)")
    print("  dist " + " ".join(f"{n} {v:.5f} +- {e:.5f}" for n, v, e in
                               zip(intr.param_names[4:], intr.dist, sg[4:])))
    for v in intr.per_view:
        state = "used" if v["used"] else f"REJECTED: {v['reason']}"
        print(f"  {v['name']}: {v['n_corners']} corners, rms {v['rms_px']:.3f} px, {state}")
    _write_text(args.out, _intrinsics_text(intr), [])
    print(f"wrote {args.out}")
    _print_advice(args, intr, board, layout, cell, CameraModel(K, intr.dist, intr.size,
                                                                intr.cov))
    return 0


def _intrinsics_text(intr) -> str:
    import tempfile
    from pathlib import Path

    from sewtwin.calibration.intrinsics import save_intrinsics

    with tempfile.TemporaryDirectory() as d:
        save_intrinsics(Path(d) / "cam.yaml", intr)
        return (Path(d) / "cam.yaml").read_text()


def _print_advice(args, intr, board, layout, cell, cam) -> None:
    """The pose uncertainty these intrinsics imply, and which images would lower it."""
    from sewtwin.calibration.guidance import MARGIN, images_needed, implied_pose_sigma

    pos = cell.positioner
    try:
        mm, deg = implied_pose_sigma(cam, layout, pos.dh, pos.T_last_pbase, args.distance_m)
    except ValueError:
        print(f"no pose advice: the layout is not in view at --distance-m {args.distance_m:g}")
        return
    ok = max(mm) <= args.target_sigma_mm and max(deg) <= args.target_sigma_deg
    print(f"pose uncertainty these intrinsics imply for a fixed camera {args.distance_m:g} m "
          f"from the template (1-sigma, before the session's views refine them): position "
          + ", ".join(f"{v:.3f}" for v in mm) + " mm, rotation "
          + ", ".join(f"{v:.4f}" for v in deg) + f" deg: {'within' if ok else 'ABOVE'} the "
          f"target {args.target_sigma_mm:g} mm, {args.target_sigma_deg:g} deg")
    if ok:
        return
    need = images_needed(cam, board, layout, pos.dh, pos.T_last_pbase, args.distance_m,
                         intr.s2_px2, 2 * intr.n_points,
                         sum(1 for v in intr.per_view if v["used"]), args.target_sigma_mm,
                         args.target_sigma_deg)
    what = {"like_yours": "more images like these (other positions and tilts across the "
                          "frame)",
            "tilted": "the board about half the image wide at the centre, tilted 45 deg "
                      "towards left, right, top, bottom in turn",
            "corners": "the board about half the image wide, tilted 20 deg, centred a "
                       "quarter of the image in from each corner in turn",
            "frontal": "the board face on, two thirds of the image wide"}
    print(f"  to bring it to {100 * MARGIN:.0f} % of the target (nominal views):")
    for kind, (n, (m2, d2)) in need.items():
        if n is None:
            print(f"  {kind}: even 200 more images ({what[kind]}) leave "
                  f"{max(m2):.3f} mm, {max(d2):.4f} deg")
        else:
            print(f"  add {n} images: {what[kind]} -> {max(m2):.3f} mm, {max(d2):.4f} deg")
    print("  or put the camera on the flange and view the template from several directions "
          "(docs/calibration.md, capture recipe): there the intrinsics' error is absorbed by "
          "T_flange_cam and cancels between directions")


def _run_markers(args) -> int:
    from sewtwin.calibration.intrinsics import default_intrinsics_board
    from sewtwin.calibration.layout import load_layout
    from sewtwin.calibration.sheets import write_sheets

    from sewtwin.errors import ConfigError

    if not (10 <= args.dpi <= 2400):
        raise ConfigError(f"expected a resolution of 10-2400 dpi, got {args.dpi:g}",
                          field="--dpi")
    layout = load_layout(args.layout)
    extra = [default_intrinsics_board()] if args.with_intrinsics_board else []
    try:
        files = write_sheets(layout, args.out, dpi=args.dpi, extra=extra)
    except ValueError as e:
        raise ConfigError(str(e), file=args.layout, field="boards") from None
    for f in files:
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

    from sewtwin.errors import OutputError
    from sewtwin.fileio import atomic_write

    d = Path(out)
    files = []
    try:
        d.mkdir(parents=True, exist_ok=True)
        for v, img in zip(sess.views, sess.images):
            f = f"{v.name}.png"
            ok, buf = cv2.imencode(".png", img)
            with atomic_write(d / f, "wb") as fh:
                fh.write(buf.tobytes())
            files.append(f)
    except OSError as e:
        raise OutputError(f"cannot write: {e.strerror or e}", file=d, field="--out") from None
    write_views_yaml(d, files, sess.thetas, T_world_cam=sess.T_world_cam_told,
                     comment="synthetic session from `sewtwin calibrate rehearse`")
    save_intrinsics(d / "camera.yaml", CameraIntrinsics(sess.camera.K, sess.camera.dist,
                                                        sess.camera.size, 0.0))
    print(f"wrote {len(files)} images, views.yaml and camera.yaml to {d}", file=sys.stderr)
