"""The simulate report: metrics JSON and figures."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sewtwin.cell import load_cell
from sewtwin.report import FIGURES, write_report
from sewtwin.sim.simulate import simulate
from sewtwin.trajectory import read_trajectory


@pytest.fixture(scope="module")
def result():
    return simulate(load_cell(), mode="kinematic")


def test_report_files_and_metrics_round_trip(result, tmp_path):
    import matplotlib.image as mpimg

    files = write_report(result, tmp_path / "rep")
    names = {f.name for f in files}
    assert set(FIGURES) <= names and "metrics.json" in names
    for fig in FIGURES:
        img = mpimg.imread(tmp_path / "rep" / fig)
        assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
        assert img[..., :3].std() > 0.01          # not a blank canvas
    m = json.loads((tmp_path / "rep" / "metrics.json").read_text())
    assert m["passed"] is True
    assert [c["name"] for c in m["checks"]] == [c.name for c in result.checks]
    assert m["ik"]["max_position_error_m"] == result.ik.pos_err.max()
    tr = read_trajectory(tmp_path / "rep" / "trajectory.csv")
    np.testing.assert_allclose(tr.joints, result.ik.q, atol=1e-12)
    np.testing.assert_allclose(tr.p_world, result.trajectory.p_world, atol=1e-12)


def test_snapshot_shows_the_cell(result):
    img = result.series["snapshot"]
    assert isinstance(img, np.ndarray) and img.dtype == np.uint8 and img.shape[2] == 3
    # the orange arm and the fabric-coloured template are in the picture
    r, g, b = (img[..., k].astype(int) for k in range(3))
    orange = (r > 180) & (g > 60) & (g < 150) & (b < 80)
    assert orange.mean() > 0.002
