"""Named regressions of issue 12 for ``sewtwin plan`` (and the cell as simulate reads it).

Each case is a mutant of the hat cell that once broke the contract (a traceback, a hang, a
silent acceptance, a message without a line); each must now be exit 2 with one line
``cell.yaml:LINE: FIELD: what was expected`` and nothing written, or (for 1e-4) plan.
"""

from __future__ import annotations

import json
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from _contract import assert_contract, run_cli, written
from sewtwin.cell import BUILTIN_HAT, load_cell
from sewtwin.errors import ConfigError
from sewtwin.plan_checks import MAX_SAMPLES, MAX_SEAM_POINTS

HAT = BUILTIN_HAT.read_text()
LINES = HAT.splitlines()


def _line_of(text: str) -> int:
    return next(i for i, ln in enumerate(LINES, 1) if text in ln)


def _mutant(tmp_path: Path, old: str, new: str, count: int = 1) -> Path:
    assert old in HAT, old
    p = tmp_path / "cell.yaml"
    p.write_text(HAT.replace(old, new, count))
    return p


def _plan_error(tmp_path: Path, cell: Path, seconds: float = 60.0) -> str:
    t0 = time.process_time()
    rc, err, _ = run_cli(["plan", cell, "--out", tmp_path / "t.json"], seconds=seconds)
    line = assert_contract(rc, err, command="plan", files=[cell])
    assert line is not None, "accepted"
    assert written(tmp_path, keep={"cell.yaml"}) == set()
    assert time.process_time() - t0 < seconds
    return line.split("error: ", 1)[1]


SAMPLING = "sampling_time_s: 0.1"
HOLD = "hold_rad: [0, -pi/2]"
RATE = "rate_rad_per_s: [50/360*pi, 0]"


@pytest.mark.parametrize("name, old, new, where, fragment", [
    ("int_400_digits", SAMPLING, "sampling_time_s: 1" + "0" * 400,
     "process.sampling_time_s", "integer too large (401 digits"),
    ("int_5000_digits", SAMPLING, "sampling_time_s: 1" + "0" * 5000,
     "process.sampling_time_s", "integer too large (5001 digits"),
    ("angle_400_digits", HOLD, "hold_rad: [0, '-" + "9" * 400 + "']",
     "segments[0].positioner.hold_rad[1]", "at most 100 characters"),
    ("angle_3000_minus", HOLD, "hold_rad: [0, '" + "-" * 3000 + "pi']",
     "segments[0].positioner.hold_rad[1]", "at most 100 characters"),
    ("angle_100k_terms", HOLD, "hold_rad: [0, '" + "0+" * 100000 + "0']",
     "segments[0].positioner.hold_rad[1]", "at most 100 characters"),
    ("angle_overflow", HOLD, "hold_rad: [0, 'pi*1e308*10']",
     "segments[0].positioner.hold_rad[1]", "expected a finite number"),
    ("angle_division_by_zero", HOLD, "hold_rad: [0, 'pi/0']",
     "segments[0].positioner.hold_rad[1]", "division by zero"),
    ("duration_1e300", "duration_s: 4.0", "duration_s: 1.0e+300",
     "segments[1].duration_s", "magnitude at most 1e+09"),
    ("sampling_1e300", SAMPLING, "sampling_time_s: 1.0e+300",
     "process.sampling_time_s", "magnitude at most 1e+09"),
    ("point_1e300", "[0.1000000, 0.0000000, 0.0300000]", "[1.0e+300, 0, 1.0e+300]",
     "segments[0].points_m[0][0]", "magnitude at most 1000 m"),
    ("brim_z_negative", "brim_z_m: 0.03", "brim_z_m: -10",
     "template.brim_z_m", "expected brim_z_m >= band_height_m"),
])
def test_bad_numbers_are_one_line(tmp_path, name, old, new, where, fragment):
    cell = _mutant(tmp_path, old, new)
    msg = _plan_error(tmp_path, cell)
    assert msg.startswith(f"{cell}:{_line_of(old)}: {where}: "), msg
    assert fragment in msg, msg


@pytest.mark.parametrize("old, new", [
    (SAMPLING, "sampling_time_s: 1.0e-9"),
    ("needle_rate_per_min: 1000", "needle_rate_per_min: 1.0e-12"),
])
def test_sample_count_is_capped_before_the_work(tmp_path, old, new):
    cell = _mutant(tmp_path, old, new)
    t0 = time.process_time()
    msg = _plan_error(tmp_path, cell)
    assert time.process_time() - t0 < 5.0  # was 28 GiB / 271 PiB requested, or a hang
    assert f"more than {MAX_SAMPLES}" in msg and f"{cell}:" in msg and ": process: " in msg


def test_transition_duration_beyond_the_sample_cap(tmp_path):
    cell = _mutant(tmp_path, "duration_s: 4.0", "duration_s: 1.0e+8")
    msg = _plan_error(tmp_path, cell)
    assert msg.startswith(f"{cell}:{_line_of('duration_s: 4.0')}: segments[1].duration_s: ")
    assert f"more than {MAX_SAMPLES}" in msg


def test_seam_points_are_capped_before_the_fit(tmp_path):
    n = MAX_SEAM_POINTS + 1
    phi = np.linspace(0.0, np.pi / 2, n)
    pts = "\n".join(f"      - [{0.1 * np.cos(f):.7f}, 0.0, {0.03 + 0.12 * np.sin(f):.7f}]"
                    for f in phi)
    start = HAT.index("    points_m:")
    end = HAT.index("    key_poses:")
    cell = tmp_path / "cell.yaml"
    cell.write_text(HAT[:start] + "    points_m:\n" + pts + "\n" + HAT[end:])
    t0 = time.process_time()
    msg = _plan_error(tmp_path, cell)
    assert time.process_time() - t0 < 30.0
    assert f"segments[0].points_m: {n} seam points; at most {MAX_SEAM_POINTS}" in msg


def test_points_1e300_print_no_numpy_warning(tmp_path):
    cell = _mutant(tmp_path, "[0.1000000, 0.0000000, 0.0300000]", "[1.0e+300, 0, 1.0e+300]")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a numpy RuntimeWarning would fail here
        rc, err, _ = run_cli(["plan", cell, "--out", tmp_path / "t.json"])
    assert rc == 2 and len(err.strip().splitlines()) == 1, err


def test_hold_beyond_the_positioner_limit(tmp_path):
    text = HAT.replace(HOLD, "hold_rad: [0, -3.0]").replace("from: [0, -pi/2]",
                                                             "from: [0, -3.0]")
    cell = tmp_path / "cell.yaml"
    cell.write_text(text)
    msg = _plan_error(tmp_path, cell)
    assert msg.startswith(f"{cell}:{_line_of(HOLD)}: segments[0].positioner.hold_rad[1]: ")
    assert "below its lower limit -1.75 rad (positioner.lower_rad[1])" in msg


def test_rate_above_the_positioner_speed_limit(tmp_path):
    cell = _mutant(tmp_path, RATE, "rate_rad_per_s: [100, 0]")
    msg = _plan_error(tmp_path, cell)
    assert msg.startswith(f"{cell}:{_line_of(RATE)}: "
                          f"segments[2].positioner.velocity.rate_rad_per_s[0]: ")
    assert "100 rad/s; its limit is 1 rad/s" in msg


def test_velocity_schedule_running_past_a_limit(tmp_path):
    cell = _mutant(tmp_path, RATE, "rate_rad_per_s: [0.9, 0]")
    msg = _plan_error(tmp_path, cell)
    assert ": segments[2].positioner.velocity: " in msg and "above its upper limit 6.5" in msg


def test_blend_too_fast_for_the_positioner(tmp_path):
    cell = _mutant(tmp_path, "duration_s: 4.0", "duration_s: 0.3")
    msg = _plan_error(tmp_path, cell)
    assert ": segments[1].positioner.blend_rad: " in msg and "its limit is 1 rad/s" in msg


def test_implausible_needle_speed(tmp_path):
    cell = _mutant(tmp_path, "duration_s: 4.0", "duration_s: 1.0e-9")
    msg = _plan_error(tmp_path, cell)
    assert msg.startswith(f"{cell}:{_line_of('duration_s: 4.0')}: segments[1].duration_s: ")
    assert "m/s is plausible" in msg


def test_duplicated_key_is_refused(tmp_path):
    cell = _mutant(tmp_path, SAMPLING, SAMPLING + "\n  sampling_time_s: 0.2")
    msg = _plan_error(tmp_path, cell)
    n = _line_of(SAMPLING)
    assert msg.startswith(f"{cell}:{n + 1}: process.sampling_time_s: duplicate key "
                          f"'sampling_time_s' (first at line {n})"), msg


def test_planning_errors_name_the_line(tmp_path):
    old = "normal: [0.901127, 0.000000, 0.433555]"
    cell = _mutant(tmp_path, old, "normal: [0, 0, 1]")
    msg = _plan_error(tmp_path, cell)
    assert msg.startswith(f"{cell}:{_line_of(old)}: segments[0].key_poses[1].normal: ")


def test_messages_print_plain_numbers(tmp_path):
    cell = _mutant(tmp_path, "upper_rad: [6.5, 1.75]", "upper_rad: [6.5, -2]")
    msg = _plan_error(tmp_path, cell)
    assert "expected upper > lower (-1.75), got -2.0" in msg and "np." not in msg
    with pytest.raises(ConfigError) as ei:
        raise ConfigError(f"got {np.float64(7.0)!r} of {[np.int64(3)]}", file="f.yaml", line=2)
    assert ei.value.one_line() == "f.yaml:2: got 7.0 of [3]"


def test_1e_minus_4_is_a_float_in_metre_and_angle_fields(tmp_path):
    text = HAT.replace("fit_tolerance_m: 0.0001", "fit_tolerance_m: 1e-4") \
        .replace("stitch_length_m: 0.003", "stitch_length_m: 3e-3") \
        .replace(HOLD, "hold_rad: [0, -1.5707963267948966e0]")
    cell = tmp_path / "cell.yaml"
    cell.write_text(text)
    c = load_cell(cell)
    assert c.process.tolerance == 1e-4 and c.process.d == 3e-3
    rc, err, _ = run_cli(["plan", cell, "--out", tmp_path / "t.json"])
    assert rc == 0, err
    meta = json.loads((tmp_path / "t.json").read_text())["meta"]
    assert meta["stitch_length_m"] == 3e-3


@pytest.mark.parametrize("name, text, fragment", [
    ("recursive_alias", "loop: &a [*a]\n", "recursive alias *a"),
    ("deep_nesting", "a: " + "[" * 5000 + "]" * 5000 + "\n", "nesting deeper than 50"),
    ("alias_bomb", 'l0: &l0 ["lol"]\n' + "".join(
        f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 9) + "]\n" for i in range(1, 10)),
     "more than 1000000 YAML nodes"),
])
def test_yaml_bombs_are_one_line(tmp_path, name, text, fragment):
    cell = tmp_path / "cell.yaml"
    cell.write_text(HAT + text)
    t0 = time.process_time()
    msg = _plan_error(tmp_path, cell)
    assert time.process_time() - t0 < 10.0
    assert fragment in msg, msg
    assert int(msg[len(str(cell)) + 1:].split(":", 1)[0]) > len(LINES)  # the added lines


def test_huge_file_is_refused_before_reading(tmp_path):
    cell = tmp_path / "cell.yaml"
    with open(cell, "wb") as f:
        f.write(HAT.encode())
        f.truncate(50 * 1024 * 1024)  # 50 MB (sparse: nothing to write)
    t0 = time.process_time()
    rc, err, _ = run_cli(["plan", cell, "--out", tmp_path / "t.json"])
    assert time.process_time() - t0 < 2.0  # was 150 s
    line = assert_contract(rc, err, command="plan", files=[cell], need_line=False)
    assert "cell file too large: 52428800 bytes (at most 4194304 bytes" in line


def test_yaml_syntax_error_names_file_and_line(tmp_path):
    cell = _mutant(tmp_path, "  nurbs_degree: 5", "  nurbs_degree: [5")
    msg = _plan_error(tmp_path, cell)
    assert msg.startswith(f"{cell}:") and "YAML syntax error" in msg
    assert "<unicode string>" not in msg


def test_plan_and_its_checks_import_no_pybullet():
    import subprocess
    import sys

    code = ("import sys\nfrom sewtwin.cell import load_cell\nfrom sewtwin.plan import "
            "plan_cell\nplan_cell(load_cell())\nprint('pybullet' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0 and r.stdout.strip() == "False", r.stderr
