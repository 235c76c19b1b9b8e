"""End to end: the pybullet twin's camera renders the markers, `sewtwin calibrate` solves."""

import shutil

import numpy as np
import yaml

from sewtwin.calibration.intrinsics import CameraIntrinsics, save_intrinsics
from sewtwin.calibration.layout import load_layout
from sewtwin.calibration.render import PinholeCamera
from sewtwin.calibration.solve import pose_error
from sewtwin.calibration.synthetic import look_at
from sewtwin.cell import load_cell
from sewtwin.cli import main
from sewtwin.sim.camera import (projection_matrix, render_calibration_session, twin_calibration_views,
                             view_matrix)
from sewtwin.transforms import invert_transform


def test_view_and_projection_matrices_match_opencv_projection():
    """A world point through pybullet's matrices lands where cv2.projectPoints puts it."""
    import cv2

    rng = np.random.default_rng(1234)
    cam = PinholeCamera.simple(f_px=1000.0)
    T_world_cam = look_at([0.3, -0.4, 0.8], [0.0, 0.0, 0.2])
    p_world = rng.uniform(-0.1, 0.1, (20, 3)) + [0, 0, 0.2]
    V = np.array(view_matrix(T_world_cam)).reshape(4, 4).T
    P = np.array(projection_matrix(cam.K, cam.size)).reshape(4, 4).T
    clip = (P @ V @ np.c_[p_world, np.ones(len(p_world))].T).T
    ndc = clip[:, :2] / clip[:, 3:4]
    w, h = cam.size
    uv_gl = np.c_[(ndc[:, 0] + 1) / 2 * w - 0.5, (1 - ndc[:, 1]) / 2 * h - 0.5]
    T = invert_transform(T_world_cam)
    uv_cv, _ = cv2.projectPoints(p_world, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], cam.K, None)
    np.testing.assert_allclose(uv_gl, uv_cv.reshape(-1, 2), atol=1e-6)


def test_twin_images_to_sewtwin_calibrate_write(tmp_path, capsys):
    rng = np.random.default_rng(1234)
    cell = load_cell()
    layout = load_layout()
    cam = PinholeCamera.simple()
    T_world_cam, th = twin_calibration_views(cell, 8, rng)
    img_dir = tmp_path / "img"
    info = render_calibration_session(cell, layout, th, T_world_cam, cam.K, cam.size, img_dir,
                                      use_scene=True, supersample=1)
    assert info["used_scene"]
    # The markers were posed by pybullet's pbase link; it must agree with the DH chain.
    from sewtwin.positioner import forward_kinematics
    np.testing.assert_allclose(info["T_world_pbase"], cell.T_world_temp @ forward_kinematics(
        cell.positioner.dh, th, cell.positioner.T_last_pbase), atol=1e-5)
    save_intrinsics(img_dir / "camera.yaml", CameraIntrinsics(cam.K, cam.dist, cam.size, 0.0))
    cell_copy = tmp_path / "cell.yaml"
    shutil.copy(cell.path, cell_copy)
    before = cell_copy.read_text()
    rc = main(["calibrate", "--images", str(img_dir), "--intrinsics",
               str(img_dir / "camera.yaml"), "--cell", str(cell_copy), "--write",
               "--out", str(tmp_path / "result.yaml")])
    assert rc == 0
    assert "reprojection RMS" in capsys.readouterr().out
    got = load_cell(cell_copy)
    dp, da = pose_error(got.T_world_temp, cell.T_world_temp)
    assert dp <= 1.0 and da <= 0.1, (dp, da)
    # Backup kept, only the T_world_temp block changed, sigma recorded.
    assert (tmp_path / "cell.yaml.bak").read_text() == before
    old, new = before.splitlines(), cell_copy.read_text().splitlines()
    i = next(k for k, ln in enumerate(old) if ln.startswith("T_world_temp:"))
    assert old[:i] == new[:i] and old[i + 3:] == new[i + 6:]
    doc = yaml.safe_load(cell_copy.read_text())
    assert len(doc["T_world_temp_sigma"]["position_mm"]) == 3
