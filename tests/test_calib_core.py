"""Calibration core: layout table, bias canary, joint solver accuracy, outliers, coverage."""

import cv2
import numpy as np
import pytest

from sewtwin.calibration.detect import Detector
from sewtwin.calibration.layout import BoardSpec, build_layout, layout_to_yaml, load_layout
from sewtwin.calibration.render import PinholeCamera, project_points, render_view
from sewtwin.calibration.solve import estimate_T_world_temp, pose_error, single_view_average
from sewtwin.calibration.synthetic import (corrupt_views, look_at, make_point_session, make_session)
from sewtwin.errors import CalibrationError, ConfigError
from sewtwin.positioner import paper_table1
from sewtwin.transforms import apply_transform, invert_transform

DH = paper_table1()


@pytest.fixture(scope="module")
def layout():
    return load_layout()


@pytest.fixture(scope="module")
def session(layout):
    # The conditions: 1280x960, f = 1000 px, noise 2 grey levels, blur 0.3-0.8 px,
    # 12 views across the joint range, markers 0.4-0.8 m from the camera.
    return make_session(layout, DH, np.random.default_rng(1234), n_views=12)


def test_layout_points_are_opencv_board_corners(layout):
    rng = np.random.default_rng(1234)
    b = layout.boards[int(rng.integers(len(layout.boards)))]
    off = layout.board_offsets[layout.boards.index(b)]
    cv_corners = np.asarray(b.cv_board().getChessboardCorners(), float)
    got = layout.points_pbase[off:off + len(cv_corners)]
    np.testing.assert_allclose(got, apply_transform(b.T_pbase_board, cv_corners), atol=1e-12)
    # Boards lie face up on the plate: z into the print is -z of pbase.
    np.testing.assert_allclose(b.T_pbase_board[:3, 2], [0, 0, -1], atol=1e-12)
    assert layout.is_planar()


def test_layout_yaml_round_trip(layout, tmp_path):
    f = tmp_path / "l.yaml"
    f.write_text(layout_to_yaml(layout))
    again = load_layout(f)
    np.testing.assert_allclose(again.points_pbase, layout.points_pbase, atol=1e-9)
    assert [b.first_id for b in again.boards] == [b.first_id for b in layout.boards]


def test_layout_duplicate_ids_is_config_error(tmp_path):
    text = load_layout().path.read_text().replace("first_id: 13", "first_id: 5")
    f = tmp_path / "dup.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError, match="duplicate marker id") as e:
        load_layout(f)
    assert str(f) in str(e.value) and "boards[1]" in str(e.value)


def test_layout_bad_dictionary_is_config_error(tmp_path):
    f = tmp_path / "bad.yaml"
    f.write_text(load_layout().path.read_text().replace("DICT_4X4_100", "DICT_9X9_7", 1))
    with pytest.raises(ConfigError, match="ArUco dictionary"):
        load_layout(f)


def test_canary_detected_charuco_corners_are_unbiased():
    """Fails on OpenCV builds whose ChArUco corners are shifted (before 4.14: ~0.5 px)."""
    rng = np.random.default_rng(1234)
    board = BoardSpec("b", "DICT_4X4_100", (9, 7), 0.02, 0.015, 0, np.eye(4))
    lay = build_layout("canary", [board], [])
    cam = PinholeCamera.simple(f_px=1000.0)
    det = Detector(lay)
    errs = []
    centre = np.array([0.09, 0.07, 0.0])
    for _ in range(4):
        eye = centre + np.r_[rng.uniform(-0.15, 0.15, 2), -rng.uniform(0.4, 0.6)]
        T_world_cam = look_at(eye, centre + np.r_[rng.uniform(-0.02, 0.02, 2), 0], up=(0, -1, 0))
        T_cam_board = invert_transform(T_world_cam)
        img = render_view(lay, cam, T_cam_board, supersample=4, blur_sigma_px=0.6,
                          noise_sigma=2.0, rng=rng)
        d = det(img)
        assert len(d) > 30
        errs.append(d.uv - project_points(cam, T_cam_board, lay.points_pbase[d.point_idx]))
    e = np.concatenate(errs)
    bias = np.abs(e.mean(axis=0))
    assert np.all(bias < 0.1), f"ChArUco corners biased by {bias} px (OpenCV {cv2.__version__})"
    assert np.sqrt(np.mean(e ** 2)) < 0.15


def test_joint_solution_meets_accuracy_on_rendered_views(layout, session):
    res = estimate_T_world_temp(layout, session.camera_model, session.views, DH)
    dp, da = pose_error(res.T_world_temp, session.T_world_temp)
    assert session.distances_m.min() >= 0.4 and session.distances_m.max() <= 0.8
    assert dp <= 0.1 and da <= 0.02, (dp, da)
    assert res.rms_px <= 0.1
    assert res.n_views_used == len(session.views)
    assert res.contains(session.T_world_temp, 3.0)


def test_corrupted_views_are_rejected(layout, session):
    rng = np.random.default_rng(1234)
    views, kinds = corrupt_views(session, layout, rng, 0.25)
    res = estimate_T_world_temp(layout, session.camera_model, views, DH)
    dp, da = pose_error(res.T_world_temp, session.T_world_temp)
    assert dp <= 0.5 and da <= 0.1, (dp, da)
    for v, k in zip(res.per_view, kinds):
        if k == "ids":
            assert not v["used"] and "wrong ids" in v["reason"]
        if k == "gross":   # a quarter of its points off by >= 3 px: those points go
            assert v["n_inliers"] <= v["n_points"] - v["n_points"] // 4
    # The naive baseline is ruined by the same views.
    b = pose_error(single_view_average(layout, session.camera_model, views, DH),
                   session.T_world_temp)
    assert b[0] > 5 * dp


def test_three_sigma_region_coverage_point_level(layout):
    """40 seeds, camera pose known only to 0.5 mm / 0.05 deg (and told so)."""
    hits, chi2 = 0, []
    for seed in range(40):
        rng = np.random.default_rng(1234 + seed)
        s = make_point_session(layout, DH, rng, n_views=10, sigma_px=0.08,
                               camera_sigma_m=0.0005, camera_sigma_rad=np.radians(0.05))
        r = estimate_T_world_temp(layout, s.camera_model, s.views, DH,
                                  sigma_extrinsic_m=0.0005, sigma_extrinsic_rad=np.radians(0.05))
        hits += r.contains(s.T_world_temp, 3.0)
        chi2.append(r.mahalanobis2(s.T_world_temp))
    assert hits >= 38
    # Not absurdly inflated either: the mean chi^2 (6 dof) stays near 6.
    assert 2.0 < np.mean(chi2) < 12.0


def test_eye_in_hand_recovers_both_transforms(layout):
    rng = np.random.default_rng(1234)
    s = make_point_session(layout, DH, rng, n_views=10, sigma_px=0.08, eye_in_hand=True)
    r = estimate_T_world_temp(layout, s.camera_model, s.views, DH)
    assert r.mode == "eye_in_hand"
    dp, da = pose_error(r.T_world_temp, s.T_world_temp)
    cp, ca = pose_error(r.T_flange_cam, s.T_flange_cam)
    assert dp < 0.1 and da < 0.02 and cp < 0.5 and ca < 0.1, (dp, da, cp, ca)
    assert r.contains(s.T_world_temp, 3.0)


def test_too_few_views_and_different_sizes(layout, session):
    with pytest.raises(CalibrationError, match="too few usable views"):
        estimate_T_world_temp(layout, session.camera_model, session.views[:2], DH)
    from sewtwin.calibration.detect import Detection
    from sewtwin.calibration.solve import View
    v = session.views[0]
    odd = View("odd", Detection(v.detection.point_idx, v.detection.uv, {}, (640, 480)),
               v.theta, T_world_cam=v.T_world_cam)
    with pytest.raises(CalibrationError, match="different sizes"):
        estimate_T_world_temp(layout, session.camera_model, session.views[:4] + [odd], DH)


def test_eye_in_hand_joint_beats_single_view_average_on_rendered_views(layout):
    """Two rendered eye-in-hand sessions (the issue's image conditions, 12 views each).

    Baseline: single_view_average with T_world_cam_k = T_world_flange_k @ T_flange_cam (the
    true hand-eye), i.e. the mean of T_world_flange_k @ T_flange_cam @ T_cam_temp_k. Measured
    on these seeds: joint (also estimating T_flange_cam) 2.7x better in position, 1.7x in
    rotation; joint told T_flange_cam 2.6x / 3.8x. Over 40 bench seeds a pair of seeds falls
    below 1.57x (position) in 5 % of pairs; rotation of the 12-parameter joint fit has no
    clear factor (5 % of pairs below 0.84x), so it is only required not to lose.
    """
    from sewtwin.calibration.solve import View
    from sewtwin.calibration.synthetic import eye_in_hand_session

    rng = np.random.default_rng(1234)
    joint, told_joint, base = [], [], []
    for _ in range(2):
        s = eye_in_hand_session(layout, DH, rng, n_views=12, T_last_pbase=np.eye(4))
        truth = s["T_world_temp"]
        assert s["distances_m"].min() >= 0.4 and s["distances_m"].max() <= 0.8
        r = estimate_T_world_temp(layout, s["camera"], s["views"], DH)
        assert r.mode == "eye_in_hand" and r.n_views_used == 12
        joint.append(pose_error(r.T_world_temp, truth))
        told = [View(v.name, v.detection, v.theta, T_world_cam=v.T_world_flange @ s["T_flange_cam"])
                for v in s["views"]]
        base.append(pose_error(single_view_average(layout, s["camera"], told, DH), truth))
        told_joint.append(pose_error(
            estimate_T_world_temp(layout, s["camera"], told, DH).T_world_temp, truth))
    joint, told_joint, base = (np.sum(a, axis=0) for a in (joint, told_joint, base))
    assert base[0] >= 1.5 * joint[0], (base, joint)
    assert base[1] >= joint[1], (base, joint)
    assert np.all(base >= 1.5 * told_joint), (base, told_joint)
