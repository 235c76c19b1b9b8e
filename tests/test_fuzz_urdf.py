"""Fuzz the arm URDF (issue 12): mutants of the shipped sewtwin_arm.urdf.

In-process (fast): load the mutant the way ``sewtwin simulate`` does (cell -> Scene: URDF
validation, kinematic chain, pybullet load) and solve IK on the first nodes of the hat's
plan, under a generous time bound. Contract: it loads (and IK succeeds or fails with a
ReachabilityError), or a ConfigError of one line naming the URDF file and its line (or the
cell file, line and ``arm.urdf``). Then the named regressions through the CLI, and two
subprocess runs for the whole path (no pybullet print on the terminal).
"""

from __future__ import annotations

import re
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from _contract import assert_contract, examples, run_cli, time_bound, written
from sewtwin.cell import BUILTIN_HAT, load_cell
from sewtwin.errors import ConfigError, ReachabilityError

ROOT = Path(__file__).resolve().parents[1]
ARM = ROOT / "urdf" / "sewtwin_arm.urdf"
ARM_TEXT = ARM.read_text()
HAT_TEXT = BUILTIN_HAT.read_text()
ODD = ["0", "-1", "nan", "inf", "-inf", "1e308", "", "abc", "1 2", "0 0 0", "nan 0 0",
       "1e-9", "-12", "1 1 1 1", "0.0 0.0 nan", "1e400", "+", "0x10"]


def _cell_for(d: Path, urdf_text: str, urdf_spec: str | None = None) -> Path:
    (d / "arm.urdf").write_text(urdf_text)
    cell = d / "cell.yaml"
    cell.write_text(HAT_TEXT.replace("builtin:sewtwin_arm.urdf", urdf_spec or str(d / "arm.urdf")))
    return cell


@pytest.fixture(scope="module")
def plan_csv(tmp_path_factory):
    """The hat's plan as a trajectory file (simulate --trajectory skips planning)."""
    from sewtwin.plan import plan_cell

    p = tmp_path_factory.mktemp("plan") / "hat.csv"
    plan_cell(load_cell()).write(p)
    return p


@pytest.fixture(scope="module")
def first_nodes():
    from sewtwin.plan import plan_cell

    traj = plan_cell(load_cell())
    return traj.T_world_needle[:12], traj.segment[:12], traj.t[:12]


# --------------------------------------------------------------------------------- mutants
def _elements():
    root = ET.fromstring(ARM_TEXT)
    out = []
    for i, el in enumerate(root.iter()):
        for a in el.attrib:
            out.append((i, a))
    return out


ATTRS = _elements()
N_ELEMENTS = sum(1 for _ in ET.fromstring(ARM_TEXT).iter())


def _mutant(data) -> str:
    op = data.draw(st.sampled_from(["attr", "attr", "attr", "drop", "double", "swap",
                                    "cut", "junk"]), label="op")
    if op in ("cut", "junk"):
        pos = data.draw(st.integers(0, len(ARM_TEXT)), label="pos")
        if op == "cut":
            return ARM_TEXT[:pos]
        junk = data.draw(st.sampled_from(["<", "&x;", "<!DOCTYPE r>", "</robot>", "\x00",
                                          "<joint>", '"']), label="junk")
        return ARM_TEXT[:pos] + junk + ARM_TEXT[pos:]
    root = ET.fromstring(ARM_TEXT)
    els = list(root.iter())
    if op == "attr":
        i, a = data.draw(st.sampled_from(ATTRS), label="attr")
        els[i].set(a, data.draw(st.one_of(st.sampled_from(ODD),
                                          st.floats(allow_nan=True).map(repr)), label="value"))
    elif op == "swap":
        lims = [e for e in els if e.tag == "limit"]
        e = data.draw(st.sampled_from(lims), label="limit")
        lo, hi = e.get("lower"), e.get("upper")
        e.set("lower", hi)
        e.set("upper", data.draw(st.sampled_from([lo, hi]), label="upper"))
    else:
        parents = {c: p for p in root.iter() for c in p}
        i = data.draw(st.integers(1, N_ELEMENTS - 1), label="element")
        el, parent = els[i], parents[els[i]]
        if op == "drop":
            parent.remove(el)
        else:
            parent.insert(list(parent).index(el), ET.fromstring(ET.tostring(el)))
    return ET.tostring(root, encoding="unicode")


def _load_contract(cell: Path, urdf: Path, first_nodes) -> None:
    from sewtwin.sim.ik import solve_path
    from sewtwin.sim.scene import Scene

    try:
        with time_bound(120):
            c = load_cell(cell)
            with Scene(c) as sc:
                T, seg, t = first_nodes
                try:
                    solve_path(sc, T, seg, home=c.arm.home, t=t)
                except ReachabilityError as e:
                    assert "\n" not in e.one_line()
    except ConfigError as e:
        line = e.one_line()
        assert "\n" not in line and "np.float" not in line, line
        assert re.match(re.escape(str(urdf)) + r":\d+: ", line) or \
            re.match(re.escape(str(cell)) + r":\d+: arm\.", line), line


@settings(derandomize=True, database=None, deadline=None, max_examples=examples(60),
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzz_urdf_mutants_load_or_one_line(data, first_nodes):
    text = _mutant(data)
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        cell = _cell_for(d, text)
        _load_contract(cell, d / "arm.urdf", first_nodes)


# -------------------------------------------------------------------- named regressions
URDF_CASES = {
    "velocity_0": (('velocity="6.28"', 'velocity="0"'), "limit.velocity: expected a number > 0"),
    "effort_0": (('effort="220.0"', 'effort="0"'), "limit.effort: expected a number > 0"),
    "mass_negative": (('<mass value="25.0" />', '<mass value="-12" />'),
                      "inertial.mass: expected a number >= 0 kg, got -12"),
    "mass_nan": (('<mass value="25.0" />', '<mass value="nan" />'),
                 "inertial.mass: expected a finite number"),
    "inertia_nan": (('ixx="0.15895833333333334"', 'ixx="nan"'), "inertia.ixx"),
    "origin_nan": (('<origin xyz="0.0 0.0 0.2" rpy="0.0 0.0 0.0" />',
                    '<origin xyz="nan 0.0 0.2" rpy="0.0 0.0 0.0" />'),
                   "joint 'joint_1' origin.xyz: expected 3 finite numbers"),
    "lower_above_upper": (('lower="-2.967" upper="2.967"', 'lower="2.967" upper="-2.967"'),
                          "limits are swapped"),
    "lower_equals_upper": (('lower="-2.967" upper="2.967"', 'lower="0.5" upper="0.5"'),
                           "lower == upper"),
    "entity": (('<?xml version="1.0"?>', '<?xml version="1.0"?>\n<!DOCTYPE r [<!ENTITY x '
                                         'SYSTEM "file:///etc/passwd">]>'), "DOCTYPE"),
}


@pytest.mark.parametrize("case", sorted(URDF_CASES))
def test_malformed_urdf_is_one_line_with_its_line(case, tmp_path, plan_csv):
    (old, new), fragment = URDF_CASES[case]
    assert old in ARM_TEXT
    text = ARM_TEXT.replace(old, new, 1)
    cell = _cell_for(tmp_path, text)
    rep = tmp_path / "rep"
    rc, err, secs = run_cli(["simulate", cell, "--trajectory", plan_csv, "--out", rep,
                             "--quiet", "--mode", "kinematic"], seconds=120)
    line = assert_contract(rc, err, command="simulate", files=[tmp_path / "arm.urdf"])
    assert line is not None and fragment in line, line
    # the line is the element's, in the URDF
    n = int(re.match(re.escape(str(tmp_path / "arm.urdf")) + r":(\d+):",
                     line.split("error: ", 1)[1]).group(1))
    assert new.splitlines()[-1].split()[0] in text.splitlines()[n - 1] or case == "entity"
    assert f"(the arm.urdf of {cell}:" in line
    assert written(tmp_path, keep={"arm.urdf", "cell.yaml"}) == set()


@pytest.mark.parametrize("spec, fragment", [
    ("{d}", "is a folder; expected a URDF file"),
    ("/dev/null", "is not a regular file"),
    ("builtin:/etc/passwd", "leaves the builtin folder"),
    ("builtin:../../../../../../etc/passwd", "leaves the builtin folder"),
    ("builtin:../urdf/sewtwin_arm.urdf", "leaves the builtin folder"),
    ("pybullet_data:../../../../etc/passwd", "leaves the pybullet_data folder"),
    ("{d}/none.urdf", "not found"),
])
def test_urdf_spec_stays_in_its_folder_and_is_a_file(spec, fragment, tmp_path, plan_csv):
    cell = _cell_for(tmp_path, ARM_TEXT, spec.format(d=tmp_path))
    rc, err, _ = run_cli(["simulate", cell, "--trajectory", plan_csv, "--out",
                          tmp_path / "rep", "--quiet", "--mode", "kinematic"])
    line = assert_contract(rc, err, command="simulate", files=[cell])
    assert fragment in line and ": arm.urdf: " in line, line
    assert "root:" not in err  # nothing of /etc/passwd is shown


def test_home_rad_of_the_wrong_length_is_refused_at_plan_and_simulate(tmp_path, plan_csv):
    text = HAT_TEXT.replace("home_rad: [-0.4, 0.7, -0.5, 0.0, 1.4, 2.7]",
                            "home_rad: [-0.4, 0.7]")
    cell = tmp_path / "cell.yaml"
    cell.write_text(text)
    for args in (["plan", cell, "--out", tmp_path / "t.csv"],
                 ["simulate", cell, "--trajectory", plan_csv, "--out", tmp_path / "rep",
                  "--quiet", "--mode", "kinematic"]):
        rc, err, _ = run_cli(args)
        line = assert_contract(rc, err, command=args[0], files=[cell])
        assert f"{cell}:17: arm.home_rad: expected 6 joint angles" in line, line
    assert written(tmp_path, keep={"cell.yaml"}) == set()


def test_tiny_effort_limit_is_refused_before_a_billion_step_run(tmp_path, plan_csv):
    cell = _cell_for(tmp_path, ARM_TEXT.replace('effort="220.0"', 'effort="1e-9"', 1))
    rc, err, secs = run_cli(["simulate", cell, "--trajectory", plan_csv, "--out",
                             tmp_path / "rep", "--quiet", "--mode", "kinematic"], seconds=300)
    line = assert_contract(rc, err, command="simulate", files=[cell])
    assert "stretch the program" in line and "joint torque" in line, line


# --------------------------------------------------------------- the whole path, twice
def test_subprocess_malformed_urdf_one_line_no_pybullet_print(tmp_path, plan_csv):
    cell = _cell_for(tmp_path, ARM_TEXT.replace('velocity="6.28"', 'velocity="0"', 1))
    r = subprocess.run([sys.executable, "-m", "sewtwin.cli", "simulate", str(cell),
                        "--trajectory", str(plan_csv), "--out", str(tmp_path / "rep"),
                        "--quiet", "--mode", "kinematic"], capture_output=True, text=True,
                       timeout=600)
    assert_contract(r.returncode, r.stderr, command="simulate", files=[tmp_path / "arm.urdf"])
    assert r.stdout == "" and "pybullet" not in r.stderr


def test_subprocess_valid_mutant_runs_to_a_report(tmp_path, plan_csv):
    # the arm with a slower joint 1: loads, simulates (slowing down where it binds), reports
    cell = _cell_for(tmp_path, ARM_TEXT.replace('velocity="6.28"', 'velocity="3.0"', 1))
    r = subprocess.run([sys.executable, "-m", "sewtwin.cli", "simulate", str(cell),
                        "--trajectory", str(plan_csv), "--out", str(tmp_path / "rep"),
                        "--quiet", "--mode", "kinematic"], capture_output=True, text=True,
                       timeout=900)
    assert r.returncode in (0, 1), r.stderr
    assert "Traceback" not in r.stderr and "pybullet build time" not in r.stdout + r.stderr
    assert (tmp_path / "rep" / "metrics.json").is_file()


def test_ik_failing_at_every_node_fails_fast_not_a_hang(tmp_path, plan_csv):
    # a joint that can hardly move: IK fails at every node (it used to re-seed at each one;
    # lower == upper and NaN origins, which hung for minutes, are now refused at load)
    import time

    cell = _cell_for(tmp_path, ARM_TEXT.replace('lower="-2.967" upper="2.967"',
                                                'lower="0.5" upper="0.500001"', 1))
    t0 = time.process_time()
    rc, err, _ = run_cli(["simulate", cell, "--trajectory", plan_csv, "--out",
                          tmp_path / "rep", "--quiet", "--mode", "kinematic"], seconds=600)
    assert time.process_time() - t0 < 120.0  # 8.6 s wall at load average 9.6
    line = assert_contract(rc, err, command="simulate", files=[cell], need_line=False)
    assert "joint_1" in line and "past its lower limit" in line, line
