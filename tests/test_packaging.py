"""Packaging: one import root.

The repository keeps the design card's top-level folders (twin/, drivers/, calibration/,
urdf/); setuptools' package-dir installs them as ``sewtwin``, ``sewtwin.drivers``,
``sewtwin.calibration`` and ``sewtwin.urdf``, so nothing else lands at the top of
site-packages (a PyPI project called ``drivers`` exists).
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.resources
import sys
from pathlib import Path

import pytest

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    tomllib = pytest.importorskip("tomli")

ROOT = Path(__file__).resolve().parent.parent


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_every_package_folder_is_mapped_under_sewtwin():
    st = _pyproject()["tool"]["setuptools"]
    package_dir = st["package-dir"]
    assert set(package_dir) == {"sewtwin", "sewtwin.drivers", "sewtwin.calibration", "sewtwin.urdf"}
    found = set()
    for name, folder in package_dir.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder).parts
            found.add(".".join((name, *rel)))
    # a nested mapping (sewtwin.drivers under sewtwin) must not be found twice under twin/
    assert found == set(st["packages"]), "pyproject's packages list and the folders disagree"
    assert all(p == "sewtwin" or p.startswith("sewtwin.") for p in st["packages"])


def test_license_is_an_spdx_string():
    project = _pyproject()["project"]
    assert project["license"] == "MIT"
    assert (ROOT / "LICENSE").is_file()


def test_installed_distribution_has_one_top_level_package():
    try:
        files = importlib.metadata.distribution("sewtwin").files
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover
        pytest.skip("sewtwin is not installed")
    tops = set()
    for f in files or ():
        first = f.parts[0]
        if (first in ("..", "__pycache__") or first.endswith((".dist-info", ".pth"))
                or first.startswith("__editable__")):
            continue
        tops.add(first)
    # a non-editable install lists the package files; an editable one only its finder
    assert tops <= {"sewtwin"}, tops


@pytest.mark.parametrize("module", ["sewtwin", "sewtwin.cli", "sewtwin.drivers.streamer",
                                    "sewtwin.calibration.solve", "sewtwin.sim.ik"])
def test_modules_import_under_the_root(module):
    assert importlib.import_module(module).__name__ == module


def test_shipped_data_is_found_under_the_root():
    urdf = importlib.resources.files("sewtwin.urdf")
    assert urdf.joinpath("sewtwin_arm.urdf").is_file()
    assert importlib.resources.files("sewtwin.examples").joinpath("hat.yaml").is_file()
    assert importlib.resources.files("sewtwin.drivers").joinpath("sewtwin.dbc").is_file()
