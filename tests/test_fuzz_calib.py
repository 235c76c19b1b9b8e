"""Fuzz `sewtwin calibrate` with mutated camera files and views.yaml (issue 12).

Each case starts from a valid file and mutates it the way a person or a broken tool would:
a value replaced by NaN, inf, a huge or negative number, a string, a list or a mapping, a key
dropped or misspelt, a list cut short or grown, or the text cut or spliced (YAML syntax
errors). The contract: exit 2 with ONE line on stderr (``sewtwin calibrate: error: ...``,
naming the file), no traceback, nothing written. The images are blank, so a file that is
valid after mutation ends in "no markers found" (still exit 2, one line).

Hypothesis with a fixed seed (``derandomize``); ``SEWTWIN_FUZZ_EXAMPLES=N`` runs N cases per
test instead of the default.
"""

import copy
import os

import cv2
import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from _contract import field_paths
from sewtwin.cli import main

N = int(os.environ.get("SEWTWIN_FUZZ_EXAMPLES", "0")) or None
SETTINGS = dict(derandomize=True, deadline=None, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])

CAMERA = {
    "image_size_px": [64, 48],
    "camera_matrix_px": [[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]],
    "dist_coeffs": [-0.1, 0.01, 0.0, 0.0, 0.0],
    "covariance": {"params": ["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"],
                   "matrix": np.diag([0.1, 0.1, 0.1, 0.1, 1e-6, 1e-6, 1e-8, 1e-8,
                                      1e-6]).tolist()},
    "rms_px": 0.05,
}
VIEWS = {
    "camera": {"T_world_cam": {"position_m": [0.7, -0.6, 0.7],
                               "quaternion_xyzw": [0.0, 0.0, 0.0, 1.0]},
               "sigma_position_mm": 0.1, "sigma_rotation_deg": 0.01},
    "theta_sigma_rad": 0.0,
    "views": [{"file": f"v{k}.png", "theta_rad": [0.5 * k, -0.3 + 0.2 * k]} for k in range(3)],
}
BAD_VALUES = [float("nan"), float("inf"), -float("inf"), -1.0, 0.0, 1e308, 10 ** 30, -7,
              "abc", "pi/0", "", None, True, [], {}, [1.0], {"a": 1}, [[float("nan")]]]


@st.composite
def mutated(draw, base):
    """A mutated copy of ``base`` dumped to YAML text (sometimes with raw text damage)."""
    doc = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in field_paths(doc) if p]
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent = doc
        for k in path[:-1]:
            parent = parent[k]
        key = path[-1]
        op = draw(st.sampled_from(["value", "value", "drop", "rename", "shorten", "grow"]))
        if op == "value":
            parent[key] = draw(st.sampled_from(BAD_VALUES))
        elif op == "drop":
            del parent[key]
        elif op == "rename" and isinstance(parent, dict):
            parent[str(key) + "_x"] = parent.pop(key)
        elif op in ("shorten", "grow") and isinstance(parent[key], list):
            parent[key] = parent[key][:-1] if op == "shorten" else parent[key] + [1.0]
    text = yaml.safe_dump(doc, sort_keys=False, default_flow_style=draw(st.booleans()))
    if draw(st.integers(0, 5)) == 0:       # raw damage: cut, or splice junk
        i = draw(st.integers(0, len(text)))
        junk = draw(st.sampled_from(["", "{", "]", ": :", "\t", "&a *a", "\x00", "- - -"]))
        text = text[:i] + junk + (text[i:] if draw(st.booleans()) else "")
    return text


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz")
    for k in range(3):
        cv2.imwrite(str(d / f"v{k}.png"), np.full((48, 64), 128, np.uint8))
    (d / "views.yaml").write_text(yaml.safe_dump(VIEWS, sort_keys=False))
    (d / "cam.yaml").write_text(yaml.safe_dump(CAMERA, sort_keys=False))
    return d


def _check(capsys, args, folder, must_name):
    before = {f.name: f.read_bytes() for f in folder.iterdir()}
    rc = main(args)
    cap = capsys.readouterr()
    err = cap.err.strip()
    assert rc == 2, (rc, cap.out[-500:], err)
    assert len(err.splitlines()) == 1, err
    assert err.startswith("sewtwin calibrate: error: ") and "Traceback" not in err, err
    assert must_name in err or "no markers" in err or "image" in err, err
    assert {f.name: f.read_bytes() for f in folder.iterdir()} == before


def test_valid_files_reach_the_images(folder, capsys):
    """The unmutated files are valid: the run stops only at the blank images."""
    rc = main(["calibrate", "--images", str(folder), "--intrinsics", str(folder / "cam.yaml")])
    assert rc == 2 and "no markers" in capsys.readouterr().err


@settings(max_examples=N or 50, **SETTINGS)
@given(text=mutated(CAMERA))
def test_fuzz_camera_file(folder, capsys, tmp_path_factory, text):
    cam = folder / "fuzz_cam.yaml"
    cam.write_text(text)
    try:
        _check(capsys, ["calibrate", "--images", str(folder), "--intrinsics", str(cam)],
               folder, "fuzz_cam.yaml")
    finally:
        cam.unlink()


@settings(max_examples=N or 50, **SETTINGS)
@given(text=mutated(VIEWS))
def test_fuzz_views_yaml(folder, capsys, tmp_path_factory, text):
    d = tmp_path_factory.mktemp("v")
    for k in range(3):
        (d / f"v{k}.png").write_bytes((folder / f"v{k}.png").read_bytes())
    (d / "views.yaml").write_text(text)
    _check(capsys, ["calibrate", "--images", str(d), "--intrinsics",
                    str(folder / "cam.yaml")], d, "views.yaml")
