"""Issue 11: the workflow users follow, on independently rendered images.

Board images and sessions come from sewtwin.calibration.warpsim (homography-warped ChArUco
textures, the issue's lens, blur and noise; no code shared with calibrate rehearse's
renderer). Intrinsics are made by `sewtwin calibrate intrinsics` from 15 board images; the
sessions are solved by `sewtwin calibrate`. Two seeds here, 40 in
bench/bench_calib_intrinsics.py (figures in docs/calibration.md).
"""

import contextlib
import io
import math
import re
import shutil

import cv2
import numpy as np
import pytest
import yaml

from sewtwin.calibration import warpsim as W
from sewtwin.calibration.guidance import implied_pose_sigma, pose_sensitivity
from sewtwin.calibration.intrinsics import (CameraIntrinsics, default_intrinsics_board,
                                            intrinsics_covariance, load_intrinsics,
                                            save_intrinsics)
from sewtwin.calibration.layout import load_layout
from sewtwin.calibration.solve import CameraModel, _err6, estimate_T_world_temp, pose_error
from sewtwin.calibration.viewsfile import load_session
from sewtwin.cell import load_cell
from sewtwin.cli import main
from sewtwin.transforms import transform_from_pose

SEEDS = (1234, 1235)
SS = 2   # supersampling of the test images (the bench uses the issue's 3)


def _cli(args):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(args)
    return rc, out.getvalue()


@pytest.fixture(scope="module")
def world():
    return load_cell(), load_layout(), W.SimCamera.issue(), default_intrinsics_board()


@pytest.fixture(scope="module")
def seeds(world, tmp_path_factory):
    """Per seed: folders of 15 board images, a fixed-camera and a flange session, their
    truths, and the camera file written by `sewtwin calibrate intrinsics`."""
    cell, layout, cam, board = world
    pos = cell.positioner
    out = []
    for seed in SEEDS:
        rng = np.random.default_rng(seed)
        d = tmp_path_factory.mktemp(f"s{seed}")
        W.write_board_folder(d / "boards", cam, board, W.board_poses(cam, board, rng, 15), rng,
                             supersample=SS)
        rc, text = _cli(["calibrate", "intrinsics", "--images", str(d / "boards"), "--out",
                         str(d / "cam.yaml"), "--distance-m", "0.56"])
        assert rc == 0, text
        fixed = W.fixed_session(cam, layout, pos.dh, pos.T_last_pbase, cell.T_world_temp, rng,
                                supersample=SS)
        flange = W.flange_session(cam, layout, pos.dh, pos.T_last_pbase, cell.T_world_temp,
                                  rng, supersample=SS)
        W.write_session(d / "fixed", fixed)
        W.write_session(d / "flange", flange)
        save_intrinsics(d / "exact.yaml", CameraIntrinsics(cam.K, cam.dist, cam.size))
        intr = load_intrinsics(d / "cam.yaml")
        views = {(name, c): load_session(d / name, layout, camera_matrix=K, dist=dist).views
                 for name in ("fixed", "flange")
                 for c, K, dist in (("cam", intr.K, intr.dist), ("exact", cam.K, cam.dist))}
        out.append(dict(dir=d, fixed=fixed, flange=flange, advice=text, views=views,
                        cam=CameraModel(intr.K, intr.dist, intr.size, intr.cov),
                        exact=CameraModel(cam.K, cam.dist, cam.size)))
    return out


def _solve(d, folder, camfile, tmp_path, *extra):
    res = tmp_path / f"{folder}-{camfile}.yaml"
    rc, text = _cli(["calibrate", "--images", str(d / folder), "--intrinsics",
                     str(d / camfile), "--out", str(res), *extra])
    assert rc == 0, text
    doc = yaml.safe_load(res.read_text())
    T = transform_from_pose(doc["T_world_temp"]["position_m"],
                            doc["T_world_temp"]["quaternion_xyzw"])
    return T, np.array(doc["covariance_rad_m"]), doc, text


def test_camera_file_covariance_is_opencvs(world, seeds, tmp_path):
    """The written covariance's diagonal is cv2.calibrateCameraExtended's std devs squared,
    and the intrinsics' errors against the truth are of that size."""
    _, _, cam, board = world
    for s in seeds:
        intr = load_intrinsics(s["dir"] / "cam.yaml")
        assert intr.param_names == ["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"]
        det = cv2.aruco.CharucoDetector(board.cv_board())
        obj, img = [], []
        for f in sorted((s["dir"] / "boards").glob("*.png")):
            cc, ci, _, _ = det.detectBoard(cv2.imread(str(f), 0))
            o, p = board.cv_board().matchImagePoints(cc, ci)
            obj.append(o)
            img.append(p)
        _, K, dist, rv, tv, sd, _, _ = cv2.calibrateCameraExtended(obj, img, cam.size, None,
                                                                   None)
        np.testing.assert_allclose(intr.K, K, rtol=1e-9)
        np.testing.assert_allclose(np.sqrt(np.diag(intr.cov)), sd.ravel()[:9], rtol=1e-4)
        cov, _ = intrinsics_covariance(obj, img, K, dist.ravel(), rv, tv)
        np.testing.assert_allclose(intr.cov, cov, rtol=1e-6, atol=1e-300)
        q_true = np.r_[cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2], cam.dist]
        z = (CameraModel(intr.K, intr.dist).params - q_true) / intr.sigma
        assert np.all(np.abs(z) < 4), z
        assert 0.1 < intr.sigma[0] < 1.0     # fx is known to some tenths of a px


def test_fixed_camera_sigma_includes_the_intrinsics(world, seeds, tmp_path):
    """Honest: with the intrinsics' uncertainty included, the truth is within 3 sigma on every
    axis (refine, the default, through the CLI; propagate); taken as exact, it is far
    outside. Refining also makes the pose more accurate."""
    cell, layout, _, _ = world
    pos = cell.positioner
    worst = {"refine": 0.0, "propagate": 0.0, "fixed": 0.0}
    err = {"refine": np.zeros(2), "fixed": np.zeros(2)}
    for s in seeds:
        truth = s["fixed"]["T_world_temp"]
        T, C, doc, _ = _solve(s["dir"], "fixed", "cam.yaml", tmp_path)
        assert doc["covariance_order"][0] == "rot_x_rad" and doc["intrinsics_mode"] == "refine"
        worst["refine"] = max(worst["refine"], np.abs(_err6(T, truth) / np.sqrt(np.diag(C))).max())
        err["refine"] += pose_error(T, truth)
        for mode in ("propagate", "fixed"):
            r = estimate_T_world_temp(layout, s["cam"], s["views"]["fixed", "cam"], pos.dh,
                                      pos.T_last_pbase, intrinsics=mode)
            z = np.abs(_err6(r.T_world_temp, truth) / np.sqrt(np.diag(r.cov)))
            worst[mode] = max(worst[mode], z.max())
            if mode == "fixed":
                err["fixed"] += pose_error(r.T_world_temp, truth)
    assert worst["refine"] < 3.0 and worst["propagate"] < 3.0, worst
    assert worst["fixed"] > 10.0, worst      # the defect of the issue: 12-60 sigma
    assert np.all(err["refine"] < 0.8 * err["fixed"]), err


def test_flange_recipe_meets_the_accuracy_with_15_board_images(seeds, tmp_path):
    """The capture recipe (camera on the flange, views going round the template) reaches
    <= 0.1 mm and <= 0.02 deg with intrinsics from 15 images (40 seeds of the bench: max 0.009 mm)."""
    for s in seeds:
        T, C, doc, _ = _solve(s["dir"], "flange", "cam.yaml", tmp_path)
        dp, da = pose_error(T, s["flange"]["T_world_temp"])
        assert dp <= 0.05 and da <= 0.01, (dp, da)
        assert doc["mode"] == "eye_in_hand"
        Tf = transform_from_pose(doc["T_flange_cam"]["position_m"],
                                 doc["T_flange_cam"]["quaternion_xyzw"])
        assert pose_error(Tf, s["flange"]["T_flange_cam"])[0] < 1.0
        z = np.abs(_err6(T, s["flange"]["T_world_temp"]) / np.sqrt(np.diag(C)))
        assert z.max() < 3.0


def test_exact_intrinsics_not_worse_than_before(world, seeds):
    """A camera file without covariance: the estimator is the one before issue 11 plus the
    view test, which leaves clean sessions alone."""
    cell, layout, cam, _ = world
    pos = cell.positioner
    for s in seeds:
        for name in ("fixed", "flange"):
            views = s["views"][name, "exact"]
            now = estimate_T_world_temp(layout, s["exact"], views, pos.dh, pos.T_last_pbase)
            before = estimate_T_world_temp(layout, s["exact"], views, pos.dh, pos.T_last_pbase,
                                           intrinsics="fixed", view_rms_factor=math.inf)
            truth = s[name]["T_world_temp"]
            e_now, e_before = pose_error(now.T_world_temp, truth), \
                pose_error(before.T_world_temp, truth)
            assert e_now[0] <= e_before[0] + 1e-6 and e_now[1] <= e_before[1] + 1e-6
            assert e_now[0] <= 0.02 and e_now[1] <= 0.005, e_now
            assert now.n_views_used == 12 and now.contains(truth)


def test_intrinsics_advice_and_sensitivity(world, seeds):
    """`calibrate intrinsics` prints the implied pose sigma and how many images of which kind
    would meet the target; the sensitivity model agrees with re-solving the session."""
    cell, layout, cam, board = world
    pos = cell.positioner
    s = seeds[0]
    text = s["advice"]
    assert "pose uncertainty these intrinsics imply" in text
    intr = load_intrinsics(s["dir"] / "cam.yaml")
    cm = CameraModel(intr.K, intr.dist, intr.size, intr.cov)
    mm, deg = implied_pose_sigma(cm, layout, pos.dh, pos.T_last_pbase, 0.56)
    assert f"{mm[0]:.3f}" in text
    if max(mm) > 0.1 or max(deg) > 0.02:
        assert "ABOVE the target" in text and "add " in text and "on the flange" in text
    # Model vs measurement: move fx and cx by 0.5 px and re-solve the fixed session.
    ex = CameraModel(cam.K, cam.dist, cam.size)
    A = pose_sensitivity(ex, layout, pos.dh, pos.T_last_pbase, 0.56)
    views = s["views"]["fixed", "exact"]
    r0 = estimate_T_world_temp(layout, ex, views, pos.dh, pos.T_last_pbase)
    for i, (a, b) in ((0, (0, 0)), (2, (0, 2))):
        K = cam.K.copy()
        K[a, b] += 0.5
        r = estimate_T_world_temp(layout, CameraModel(K, cam.dist, cam.size), views, pos.dh,
                                  pos.T_last_pbase)
        moved = 2 * pose_error(r.T_world_temp, r0.T_world_temp)[0]
        model = 1000 * np.linalg.norm(A[3:, i])
        assert 0.5 * model < moved < 2.0 * model, (i, moved, model)


def test_more_images_like_these_meet_the_advice(world, seeds, tmp_path):
    """Calibrate on the first 8 board images with a target just under what they imply; take
    as many more images (from the same hand-held set) as the advice's `like_yours` count says:
    recalibrated, the implied sigma meets the target."""
    cell, layout, cam, board = world
    pos = cell.positioner
    s = seeds[0]
    files = sorted((s["dir"] / "boards").glob("*.png"))

    def calibrate_on(images, name):
        """Copy these images into their own folder, calibrate: (folder, implied sigmas)."""
        d = tmp_path / name
        d.mkdir()
        for f in images:
            shutil.copy(f, d / f.name)
        rc, _ = _cli(["calibrate", "intrinsics", "--images", str(d), "--out",
                      str(tmp_path / f"{name}.yaml")])
        assert rc == 0
        i = load_intrinsics(tmp_path / f"{name}.yaml")
        return d, implied_pose_sigma(CameraModel(i.K, i.dist, i.size, i.cov), layout,
                                     pos.dh, pos.T_last_pbase, 0.6)

    d8, (mm8, deg8) = calibrate_on(files[:8], "c8")
    t_mm, t_deg = max(mm8) / 1.05, max(deg8) / 1.05
    rc, text = _cli(["calibrate", "intrinsics", "--images", str(d8), "--out",
                     str(tmp_path / "c8.yaml"), "--target-sigma-mm", f"{t_mm:.6f}",
                     "--target-sigma-deg", f"{t_deg:.6f}"])
    assert rc == 0 and "ABOVE the target" in text
    n = int(re.search(r"add (\d+) images: more images like these", text).group(1))
    assert 1 <= n <= len(files) - 8, text
    _, (mm2, deg2) = calibrate_on(files[:8 + n], "cn")
    assert max(mm2) <= t_mm and max(deg2) <= t_deg, (mm8, mm2, t_mm, deg2, t_deg)
