"""Malformed cell files: one clear ConfigError naming file, line, field and expectation."""

from __future__ import annotations

import copy
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from sewtwin.cell import BUILTIN_HAT, load_cell
from sewtwin.errors import ConfigError, PlanningError
from sewtwin.plan import plan_cell

HAT = yaml.safe_load(BUILTIN_HAT.read_text())


def _write(tmp_path: Path, doc) -> Path:
    p = tmp_path / "cell.yaml"
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return p


def _mut(fn):
    def make():
        d = copy.deepcopy(HAT)
        fn(d)
        return d
    return make


def _set(path, value):
    def fn(d):
        node = d
        for k in path[:-1]:
            node = node[k]
        node[path[-1]] = value
    return _mut(fn)


def _del(path):
    def fn(d):
        node = d
        for k in path[:-1]:
            node = node[k]
        del node[path[-1]]
    return _mut(fn)


def _dup_point(d):
    pts = d["segments"][0]["points_m"]
    pts.insert(4, list(pts[3]))


def _collapse(d):
    d["segments"][0]["points_m"] = [[0.1, 0.0, 0.03]] * 8


CASES = {
    "missing process": (_del(["process"]), "", "missing required key 'process'"),
    "missing sampling time": (_del(["process", "sampling_time_s"]), "process",
                              "missing required key 'sampling_time_s'"),
    "missing needle rate and feed": (_del(["process", "needle_rate_per_min"]), "process",
                                     "needle_rate_per_min"),
    "wrong type T": (_set(["process", "sampling_time_s"], "fast"), "process.sampling_time_s",
                     "expected a number"),
    "bool as number": (_set(["process", "stitch_length_m"], True), "process.stitch_length_m",
                       "expected a number"),
    "NaN": (_set(["process", "sampling_time_s"], math.nan), "process.sampling_time_s",
            "finite"),
    "inf point": (_mut(lambda d: d["segments"][0]["points_m"][2].__setitem__(1, math.inf)),
                  "segments[0].points_m[2][1]", "finite"),
    "typo key": (_mut(lambda d: d["process"].__setitem__(
        "sampling_tme_s", d["process"].pop("sampling_time_s"))), "process.sampling_tme_s",
        "did you mean 'sampling_time_s'"),
    "unknown key with hint": (_mut(lambda d: d["process"].__setitem__("nurbs_degre", 5)),
                              "process.nurbs_degre", "did you mean 'nurbs_degree'"),
    "too few points": (_mut(lambda d: d["segments"][0].__setitem__(
        "points_m", d["segments"][0]["points_m"][:4])), "segments[0].points_m",
        "at least 6 seam points"),
    "duplicate consecutive points": (_mut(_dup_point), "segments[0].points_m[4]",
                                     "duplicate consecutive seam point"),
    "zero-length segment": (_mut(_collapse), "segments[0].points_m", "zero-length"),
    "zero quaternion": (_set(["T_world_temp", "quaternion_xyzw"], [0, 0, 0, 0]),
                        "T_world_temp.quaternion_xyzw", "all zeros"),
    "non-unit quaternion": (_set(["T_world_temp", "quaternion_xyzw"], [0, 0, 0, 2]),
                            "T_world_temp.quaternion_xyzw", "norm 2"),
    "V <= 0": (_mut(lambda d: d["process"].update(feed_m_per_s=-0.05, needle_rate_per_min=None)
                    or d["process"].pop("needle_rate_per_min")),
               "process.feed_m_per_s", "> 0"),
    "T <= 0": (_set(["process", "sampling_time_s"], 0.0), "process.sampling_time_s", "> 0"),
    "d <= 0": (_set(["process", "stitch_length_m"], -0.003), "process.stitch_length_m", "> 0"),
    "unknown fit mode": (_set(["process", "fit"], "bezier"), "process.fit",
                         "expected one of control, interpolate, approximate"),
    "unknown feed method": (_set(["process", "feed_method"], "rk4"), "process.feed_method",
                            "exact, taylor1, taylor2"),
    "degree not integer": (_set(["process", "nurbs_degree"], 2.5), "process.nurbs_degree",
                           "integer"),
    "wrong vector length": (_set(["T_world_temp", "position_m"], [0.5, 0.0]),
                            "T_world_temp.position_m", "expected 3 numbers, got 2"),
    "bad angle expression": (_set(["segments", 0, "positioner", "hold_rad"], [0, "-pi/"]),
                             "segments[0].positioner.hold_rad[1]", "expression"),
    "two schedules": (_set(["segments", 0, "positioner"], {"hold_rad": [0, 0],
                                                           "linear_rad": {"from": [0, 0],
                                                                          "to": [1, 0]}}),
                      "segments[0].positioner", "exactly one of"),
    "unknown schedule": (_set(["segments", 0, "positioner"], {"spin_rad": [0, 0]}),
                         "segments[0].positioner.spin_rad", "unknown key 'spin_rad'"),
    "schedule joint count": (_set(["segments", 0, "positioner", "hold_rad"], [0, 0, 0]),
                             "segments[0].positioner.hold_rad", "expected 2 numbers"),
    "positioner jump": (_set(["segments", 1, "positioner", "blend_rad", "from"], [0, 0]),
                        "segments[1].positioner", "positioner jump"),
    "key pose out of range": (_mut(lambda d: d["segments"][0]["key_poses"][-1].__setitem__(
        "point", 99)), "segments[0].key_poses[3].point", "integer in 0..9"),
    "key poses out of order": (_mut(lambda d: d["segments"][0]["key_poses"][1].__setitem__(
        "point", 0)), "segments[0].key_poses[1].point", "increasing"),
    "key pose zero normal": (_mut(lambda d: d["segments"][0]["key_poses"][0].__setitem__(
        "normal", [0, 0, 0])), "segments[0].key_poses[0].normal", "non-zero"),
    "key pose both normal and quaternion": (
        _mut(lambda d: d["segments"][0]["key_poses"][0].__setitem__(
            "quaternion_xyzw", [0, 0, 0, 1])), "segments[0].key_poses[0]", "at most one of"),
    "transition first": (_mut(lambda d: d["segments"].insert(0, copy.deepcopy(d["segments"][1]))
                              or d["segments"][0].__setitem__("name", "t0")), "segments[0]",
                         "between two sewing segments"),
    "duplicate names": (_set(["segments", 2, "name"], "crown"), "segments[2].name",
                        "duplicate segment name"),
    "empty segments": (_set(["segments"], []), "segments", "at least one"),
    "limits reversed": (_set(["positioner", "upper_rad"], [-7, 1.75]), "positioner.upper_rad[0]",
                        "upper > lower"),
    "inconsistent V and n": (_mut(lambda d: d["process"].__setitem__("feed_m_per_s", 0.06)),
                             "process.needle_rate_per_min", "inconsistent"),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_malformed_cell_names_field(tmp_path, name):
    make, field, fragment = CASES[name]
    path = _write(tmp_path, make())
    with pytest.raises(ConfigError) as ei:
        load_cell(path)
    e = ei.value
    assert e.file == str(path)
    assert (e.field or "") == field, e.one_line()
    assert fragment in e.message, e.one_line()
    assert e.line is not None and e.line >= 1
    assert "\n" not in e.one_line()


def test_error_line_points_at_the_offending_value(tmp_path):
    text = BUILTIN_HAT.read_text().replace("sampling_time_s: 0.1 ", "sampling_time_s: -0.1 ")
    p = tmp_path / "c.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as ei:
        load_cell(p)
    lineno = next(i for i, ln in enumerate(text.splitlines(), 1) if "sampling_time_s" in ln)
    assert ei.value.line == lineno


def test_yaml_syntax_error_reports_its_line(tmp_path):
    lines = BUILTIN_HAT.read_text().splitlines()
    k = next(i for i, ln in enumerate(lines) if ln.startswith("process:"))
    lines.insert(k + 1, "  sampling_time_s: [0.1")
    p = tmp_path / "c.yaml"
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(ConfigError) as ei:
        load_cell(p)
    assert "YAML syntax error" in ei.value.message
    assert ei.value.line is not None and abs(ei.value.line - (k + 2)) <= 2


@pytest.mark.parametrize("content,fragment", [
    (b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe", "not a text file"),
    (b"t,u,segment\n0,0,crown\n", "expected a YAML mapping"),
    (b"", "empty file"),
])
def test_non_yaml_files(tmp_path, content, fragment):
    p = tmp_path / "c.yaml"
    p.write_bytes(content)
    with pytest.raises(ConfigError, match=fragment):
        load_cell(p)


def test_unreadable_path(tmp_path):
    with pytest.raises(ConfigError, match="cannot read cell file"):
        load_cell(tmp_path / "missing.yaml")
    with pytest.raises(ConfigError, match="cannot read cell file"):
        load_cell(tmp_path)  # a folder


def test_normal_parallel_to_tangent_is_a_planning_error(tmp_path):
    d = copy.deepcopy(HAT)
    # At the front point the seam runs up the crown (+z in pbase): a normal along z is parallel.
    d["segments"][0]["key_poses"][0]["normal"] = [0.0, 0.0, 1.0]
    with pytest.raises(PlanningError) as ei:
        plan_cell(load_cell(_write(tmp_path, d)))
    assert ei.value.field == "segments[0].key_poses[0].normal"
    lean = float(re.search(r"leans ([0-9.]+) deg", ei.value.message).group(1))
    assert 85.0 <= lean <= 90.0


def _run_cli(*args, cwd):
    env = dict(os.environ)
    return subprocess.run([sys.executable, "-m", "sewtwin.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("name", ["NaN", "typo key", "zero quaternion", "too few points"])
def test_cli_bad_cell_exit_2_one_line_no_output(tmp_path, name):
    make, field, _ = CASES[name]
    path = _write(tmp_path, make())
    out = tmp_path / "plan.csv"
    r = _run_cli("plan", str(path), "--out", str(out), cwd=tmp_path)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and field in lines[0]
    assert not out.exists()
    assert not list(tmp_path.glob("*.tmp"))
