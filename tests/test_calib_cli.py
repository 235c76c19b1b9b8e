"""sewtwin calibrate: solve from a folder, bad input (clear error, nothing written),
intrinsics from ChArUco images, printable sheets."""

import os
import shutil
import stat
import struct

import cv2
import numpy as np
import pytest
import yaml

from sewtwin.calibration.intrinsics import (CameraIntrinsics,
                                    default_intrinsics_board, load_intrinsics, save_intrinsics)
from sewtwin.calibration.layout import build_layout, load_layout
from sewtwin.calibration.render import PinholeCamera, render_view
from sewtwin.calibration.solve import pose_error
from sewtwin.calibration.synthetic import look_at, make_session
from sewtwin.calibration.viewsfile import write_views_yaml
from sewtwin.cell import load_cell
from sewtwin.cli import main
from sewtwin.transforms import invert_transform
from scipy.spatial.transform import Rotation


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """A rendered 6-view session written as a calibration folder, plus its truth."""
    cell = load_cell()
    layout = load_layout()
    s = make_session(layout, cell.positioner.dh, np.random.default_rng(1234), n_views=6,
                     T_world_temp=cell.T_world_temp, supersample=2)
    d = tmp_path_factory.mktemp("calib")
    files = []
    for v, img in zip(s.views, s.images):
        cv2.imwrite(str(d / f"{v.name}.png"), img)
        files.append(f"{v.name}.png")
    write_views_yaml(d, files, s.thetas, T_world_cam=s.T_world_cam,
                     sigma_position_mm=0.2, sigma_rotation_deg=0.02)
    save_intrinsics(d / "camera.yaml", CameraIntrinsics(s.camera.K, s.camera.dist,
                                                        s.camera.size, 0.0))
    return d, s


def _copy(folder, tmp_path):
    d = tmp_path / "imgs"
    shutil.copytree(folder, d)
    return d


def _cell(tmp_path):
    c = tmp_path / "cell.yaml"
    shutil.copy(load_cell().path, c)
    return c, c.read_text()


def test_solve_prints_and_writes_result(folder, tmp_path, capsys):
    d, s = folder
    out = tmp_path / "res.yaml"
    rc = main(["calibrate", "--images", str(d), "--intrinsics", str(d / "camera.yaml"),
               "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "1-sigma position" in text and "6 of 6 views" in text
    doc = yaml.safe_load(out.read_text())
    from sewtwin.transforms import transform_from_pose
    T = transform_from_pose(doc["T_world_temp"]["position_m"],
                            doc["T_world_temp"]["quaternion_xyzw"])
    dp, da = pose_error(T, s.T_world_temp)
    assert dp < 0.1 and da < 0.02
    # The stated camera uncertainty (0.2 mm per axis) is propagated into the result.
    assert min(doc["T_world_temp_sigma"]["position_mm"]) > 0.1


def test_solve_subcommand_form_is_the_same(folder, capsys):
    d, _ = folder
    assert main(["calibrate", "solve", "--images", str(d), "--intrinsics",
                 str(d / "camera.yaml")]) == 0


def _expect_error(args, capsys, cell, before, match):
    rc = main(args + ["--cell", str(cell), "--write"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert match in err, err
    assert cell.read_text() == before
    assert not cell.with_name(cell.name + ".bak").exists()


def test_bad_input_clear_error_nothing_written(folder, tmp_path, capsys):
    d, _ = folder
    cell, before = _cell(tmp_path)
    cam = str(d / "camera.yaml")
    # missing intrinsics
    _expect_error(["calibrate", "--images", str(d)], capsys, cell, before,
                  "missing camera intrinsics")
    _expect_error(["calibrate", "--images", str(d), "--intrinsics", str(tmp_path / "no.yaml")],
                  capsys, cell, before, "cannot read camera intrinsics")
    # too few views
    e = _copy(d, tmp_path / "few")
    doc = yaml.safe_load((e / "views.yaml").read_text())
    doc["views"] = doc["views"][:2]
    (e / "views.yaml").write_text(yaml.safe_dump(doc))
    _expect_error(["calibrate", "--images", str(e), "--intrinsics", cam], capsys, cell, before,
                  "too few usable views")
    # no markers found
    e = _copy(d, tmp_path / "blank")
    for f in e.glob("*.png"):
        cv2.imwrite(str(f), np.full((960, 1280), 128, np.uint8))
    _expect_error(["calibrate", "--images", str(e), "--intrinsics", cam], capsys, cell, before,
                  "no markers")
    # images of different sizes
    e = _copy(d, tmp_path / "sizes")
    f = sorted(e.glob("*.png"))[1]
    cv2.imwrite(str(f), cv2.resize(cv2.imread(str(f), 0), (640, 480)))
    _expect_error(["calibrate", "--images", str(e), "--intrinsics", cam], capsys, cell, before,
                  "640x480")
    # unreadable image
    e = _copy(d, tmp_path / "broken")
    f = sorted(e.glob("*.png"))[2]
    f.write_bytes(b"not a png at all")
    _expect_error(["calibrate", "--images", str(e), "--intrinsics", cam], capsys, cell, before,
                  "unreadable image")
    # a layout with duplicate ids
    lay = tmp_path / "dup.yaml"
    lay.write_text(load_layout().path.read_text().replace("first_id: 26", "first_id: 20"))
    _expect_error(["calibrate", "--images", str(d), "--intrinsics", cam, "--layout", str(lay)],
                  capsys, cell, before, "duplicate marker id")


def test_write_back_keeps_backup_and_comments(folder, tmp_path, capsys):
    d, s = folder
    cell, before = _cell(tmp_path)
    # The folder's camera pose is known to 0.2 mm: the 1-sigma is above the default
    # --max-sigma-mm 0.1, so --write is refused (exit 1, nothing written) unless forced.
    args = ["calibrate", "--images", str(d), "--intrinsics", str(d / "camera.yaml"),
            "--cell", str(cell), "--write"]
    assert main(args) == 1
    assert "NOT written" in capsys.readouterr().out
    assert cell.read_text() == before and not cell.with_name("cell.yaml.bak").exists()
    assert main(args + ["--max-sigma-mm", "0.5", "--max-sigma-deg", "0.05"]) == 0
    assert cell.with_name("cell.yaml.bak").read_text() == before
    new = cell.read_text()
    assert [ln for ln in before.splitlines() if ln.lstrip().startswith("#")] == \
        [ln for ln in new.splitlines() if ln.lstrip().startswith("#")]
    dp, da = pose_error(load_cell(cell).T_world_temp, s.T_world_temp)
    assert dp < 0.1 and da < 0.02
    # A second write replaces the sigma block rather than adding another, and keeps the
    # first backup (the original) as it was: the second backup is numbered.
    first = cell.read_text()
    assert main(args + ["--force"]) == 0
    assert cell.read_text().count("T_world_temp_sigma:") == 1
    assert cell.with_name("cell.yaml.bak").read_text() == before
    assert cell.with_name("cell.yaml.bak.1").read_text() == first


def test_intrinsics_from_rendered_charuco_views(tmp_path, capsys):
    rng = np.random.default_rng(1234)
    board = default_intrinsics_board()
    lay = build_layout("intr", [board], [])
    truth = PinholeCamera.simple(f_px=600.0, size=(640, 480),
                                 dist=[-0.12, 0.05, 0.0005, -0.0003, 0.0])
    d = tmp_path / "intr"
    d.mkdir()
    c = np.array([0.11, 0.07, 0.0])
    for k in range(10):
        eye = c + np.r_[rng.uniform(-0.18, 0.18, 2), -rng.uniform(0.26, 0.4)]
        T = look_at(eye, c + np.r_[rng.uniform(-0.03, 0.03, 2), 0], up=(0, -1, 0))
        T[:3, :3] = T[:3, :3] @ Rotation.from_euler("z", rng.uniform(-30, 30),
                                                    degrees=True).as_matrix()
        img = render_view(lay, truth, invert_transform(T), supersample=2, blur_sigma_px=0.6,
                          noise_sigma=2.0, rng=rng)
        cv2.imwrite(str(d / f"b{k:02d}.png"), img)
    cv2.imwrite(str(d / "z_blank.png"), np.full((480, 640), 128, np.uint8))
    (d / "z_broken.png").write_bytes(b"garbage")
    out = tmp_path / "cam.yaml"
    assert main(["calibrate", "intrinsics", "--images", str(d), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "z_blank.png: 0 corners" in text and "REJECTED" in text
    assert "z_broken.png" in text and "unreadable" in text
    intr = load_intrinsics(out)
    assert intr.size == (640, 480) and intr.rms_px < 0.3
    np.testing.assert_allclose(np.diag(intr.K)[:2], [600, 600], rtol=0.01)
    np.testing.assert_allclose(intr.K[:2, 2], truth.K[:2, 2], atol=3.0)
    # Same distortion field: undistorting with the estimate matches the truth at the edge.
    pts = np.array([[[20.0, 20.0]], [[620.0, 460.0]], [[320.0, 20.0]]])
    a = cv2.undistortPoints(pts, truth.K, truth.dist, P=truth.K)
    b = cv2.undistortPoints(pts, intr.K, intr.dist, P=truth.K)
    assert np.abs(a - b).max() < 1.5


def _png_dpi(path):
    data = path.read_bytes()
    i = data.index(b"pHYs")
    ppx, ppy, unit = struct.unpack(">IIB", data[i + 4:i + 13])
    assert unit == 1
    return ppx * 0.0254


def test_markers_sheets_at_true_scale(tmp_path, capsys):
    out = tmp_path / "sheets"
    assert main(["calibrate", "markers", "--out", str(out), "--dpi", "200"]) == 0
    pdf = out / "markers.pdf"
    assert pdf.read_bytes()[:5] == b"%PDF-"
    pngs = sorted(out.glob("markers_p*.png"))
    assert pngs
    assert abs(_png_dpi(pngs[0]) - 200) < 0.5
    img = cv2.imread(str(pngs[0]), 0)
    # A4 at 200 dpi.
    assert abs(img.shape[1] - 0.210 / 0.0254 * 200) <= 1
    assert abs(img.shape[0] - 0.297 / 0.0254 * 200) <= 1
    # The boards on the page decode, and their squares measure 20 mm.
    layout = load_layout()
    b = layout.boards[0]
    cc, ci, _, _ = cv2.aruco.CharucoDetector(b.cv_board()).detectBoard(img)
    assert ci is not None and len(ci) >= 10
    obj = b.corners_board()[ci.ravel()]
    H, _ = cv2.findHomography(obj[:, :2], cc.reshape(-1, 2))
    scale = np.sqrt(abs(np.linalg.det(H[:2, :2]))) / (200 / 0.0254)
    assert abs(scale - 1) < 0.01


def test_rehearse_passes(capsys):
    assert main(["calibrate", "rehearse", "--views", "10", "--seed", "3"]) == 0
    assert "PASS" in capsys.readouterr().out


# ---------------------------------------------------------------- issue 11 / 12 defects
def _one_line_error(capsys, args, *needles):
    rc = main(args)
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    for n in needles:
        assert n in err, (n, err)
    return err


def _args(d, cam=None):
    return ["calibrate", "--images", str(d), "--intrinsics", str(cam or d / "camera.yaml")]


def test_missing_dist_coeffs_is_an_error_unless_none(folder, tmp_path, capsys):
    d, _ = folder
    doc = yaml.safe_load((d / "camera.yaml").read_text())
    del doc["dist_coeffs"]
    cam = tmp_path / "cam.yaml"
    cam.write_text(yaml.safe_dump(doc))
    _one_line_error(capsys, _args(d, cam), f"{cam}:", "missing dist_coeffs",
                    "dist_coeffs: none")
    # Explicitly undistorted: accepted (the rendered folder has no distortion).
    doc["dist_coeffs"] = "none"
    cam.write_text(yaml.safe_dump(doc))
    assert len(load_intrinsics(cam).dist) == 0
    assert main(_args(d, cam)) == 0


@pytest.mark.parametrize("where, field", [
    ("dist_coeffs", "dist_coeffs[1]"), ("camera_matrix_px", "camera_matrix_px[0][2]"),
    ("image_size_px", "image_size_px[0]"), ("rms_px", "rms_px")])
def test_nan_in_camera_file_names_the_field(folder, tmp_path, capsys, where, field):
    d, _ = folder
    doc = yaml.safe_load((d / "camera.yaml").read_text())
    if where == "dist_coeffs":
        doc[where][1] = float("nan")
    elif where == "camera_matrix_px":
        doc[where][0][2] = float("nan")
    elif where == "image_size_px":
        doc[where][0] = float("nan")
    else:
        doc[where] = float("nan")
    cam = tmp_path / "cam.yaml"
    cam.write_text(yaml.safe_dump(doc, default_flow_style=False))
    err = _one_line_error(capsys, _args(d, cam), field, "nan")
    line = int(err.split(f"{cam}:")[1].split(":")[0])
    assert where in cam.read_text().splitlines()[line - 1] or \
        ".nan" in cam.read_text().splitlines()[line - 1]


@pytest.mark.parametrize("mutate, field", [
    (lambda doc: doc["views"][2]["theta_rad"].__setitem__(0, float("nan")),
     "views[2].theta_rad[0]"),
    (lambda doc: doc["camera"]["T_world_cam"]["position_m"].__setitem__(1, float("nan")),
     "camera.T_world_cam.position_m[1]"),
    (lambda doc: doc["camera"].__setitem__("sigma_position_mm", float("nan")),
     "camera.sigma_position_mm"),
    (lambda doc: doc.__setitem__("theta_sigma_rad", float("nan")), "theta_sigma_rad"),
    (lambda doc: doc["views"][1]["theta_rad"].__setitem__(1, 10.0), "views[1].theta_rad[1]"),
    (lambda doc: doc["views"][1].__setitem__("thetas_rad", [0, 0]), "views[1].thetas_rad"),
])
def test_bad_views_yaml_is_one_line_naming_the_field(folder, tmp_path, capsys, mutate, field):
    d, _ = folder
    e = _copy(d, tmp_path)
    doc = yaml.safe_load((e / "views.yaml").read_text())
    mutate(doc)
    (e / "views.yaml").write_text(yaml.safe_dump(doc, default_flow_style=False))
    err = _one_line_error(capsys, _args(e, d / "camera.yaml"), f"{e / 'views.yaml'}:", field)
    if field.endswith("theta_rad[1]"):
        assert "outside the cell's positioner limits [-1.75, 1.75]" in err


def test_yaml_syntax_errors_are_one_line_with_file_and_line(folder, tmp_path, capsys):
    d, _ = folder
    e = _copy(d, tmp_path)
    (e / "views.yaml").write_text("views:\n  - {file: view00.png, theta_rad: [0, 0]\n"
                                  "  - {file: view01.png}\n")
    _one_line_error(capsys, _args(e, d / "camera.yaml"), f"{e / 'views.yaml'}:3:")
    lay = tmp_path / "lay.yaml"
    lay.write_text("boards:\n  - name: a\n    squares: [9, 3\n    square_m: 0.02\n")
    _one_line_error(capsys, _args(d) + ["--layout", str(lay)], f"{lay}:", "YAML")
    lay.write_text(load_layout().path.read_text().replace("squares: [9, 3]",
                                                          "squares: [9, 4]", 1))
    _one_line_error(capsys, _args(d) + ["--layout", str(lay)], f"{lay}:",
                    "boards[0].squares", "odd number of rows")


def test_truncated_png_prints_only_sewtwins_line(folder, tmp_path, capfd):
    d, _ = folder
    e = _copy(d, tmp_path)
    f = e / "view03.png"
    f.write_bytes(f.read_bytes()[:5000])
    rc = main(_args(e, d / "camera.yaml"))
    out, err = capfd.readouterr()
    assert rc == 2
    assert err.strip().splitlines() == [err.strip()], err
    assert "libpng" not in err.split("error:", 1)[0] and "view03.png" in err
    assert "truncated or corrupt PNG" in err


def test_unlisted_images_get_a_note_and_bad_angles_are_rejected(folder, tmp_path, capsys):
    d, s = folder
    e = _copy(d, tmp_path)
    shutil.copy(e / "view00.png", e / "extra.png")
    doc = yaml.safe_load((e / "views.yaml").read_text())
    doc["views"][4]["theta_rad"][1] += 0.01     # a joint reading 0.01 rad wrong
    (e / "views.yaml").write_text(yaml.safe_dump(doc))
    out = tmp_path / "r.yaml"
    assert main(_args(e, d / "camera.yaml") + ["--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "not listed in views.yaml" in text and "extra.png" in text
    line = next(ln for ln in text.splitlines() if ln.strip().startswith("view04.png"))
    assert "REJECTED" in line and "wrong joint angle" in line
    res = yaml.safe_load(out.read_text())
    v4 = next(v for v in res["views"] if v["name"] == "view04.png")
    assert v4["used"] is False and "median" in v4["reason"]


def _forced(d, cell):
    return _args(d) + ["--cell", str(cell), "--write", "--force"]


def test_write_follows_symlink_and_keeps_mode(folder, tmp_path, capsys):
    d, _ = folder
    real, before = _cell(tmp_path)
    os.chmod(real, 0o644)
    link = tmp_path / "link.yaml"
    link.symlink_to(real.name)
    assert main(_forced(d, link)) == 0
    assert link.is_symlink() and os.readlink(link) == real.name
    assert real.read_text() != before
    assert stat.S_IMODE(real.stat().st_mode) == 0o644
    assert (tmp_path / "cell.yaml.bak").read_text() == before


def test_write_refuses_a_read_only_cell(folder, tmp_path, capsys):
    d, _ = folder
    cell, before = _cell(tmp_path)
    os.chmod(cell, 0o444)
    _one_line_error(capsys, _forced(d, cell), "read-only")
    assert cell.read_text() == before and not (tmp_path / "cell.yaml.bak").exists()


def test_write_out_of_disk_is_one_line_and_nothing_written(folder, tmp_path, capsys,
                                                          monkeypatch):
    import errno

    import sewtwin.calibration.cellfile as cf

    d, _ = folder
    cell, before = _cell(tmp_path)

    class Full:
        def __init__(self, *a, **k):
            pass

        def __enter__(self):
            raise OSError(errno.ENOSPC, "No space left on device")

        def __exit__(self, *a):
            return False

    monkeypatch.setattr(cf, "atomic_write", Full)
    _one_line_error(capsys, _forced(d, cell), "No space left on device", "nothing was written")
    assert cell.read_text() == before
    assert not list(tmp_path.glob("cell.yaml.bak*"))
    assert not list(tmp_path.glob(".cell*"))


def test_out_never_replaces_an_input(folder, tmp_path, capsys):
    d, _ = folder
    e = _copy(d, tmp_path)
    before = (e / "views.yaml").read_text()
    _one_line_error(capsys, _args(e, d / "camera.yaml") + ["--out", str(e / "views.yaml")],
                    "would replace the input")
    assert (e / "views.yaml").read_text() == before


def test_help_gives_every_option_a_text_and_default(capsys):
    for sub, opts in ((["calibrate"], ["--min-views", "--max-sigma-mm", "--max-sigma-deg",
                                       "--intrinsics-mode"]),
                      (["calibrate", "intrinsics"], ["--squares", "--square-m", "--marker-m",
                                                     "--dictionary", "--min-corners",
                                                     "--min-views", "--distance-m"]),
                      (["calibrate", "markers"], ["--dpi"]),
                      (["calibrate", "rehearse"], ["--views", "--seed", "--corrupt"])):
        with pytest.raises(SystemExit):
            main(sub + ["--help"])
        text = " ".join(capsys.readouterr().out.split())
        for o in opts:
            i = text.rindex(o + " ")
            assert "(default:" in text[i:i + 400], (sub, o)
