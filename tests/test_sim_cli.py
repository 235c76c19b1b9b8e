"""``sewtwin simulate`` exit codes: bad input (2), failing check (1), success (0)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from sewtwin.cell import BUILTIN_HAT
from sewtwin.cli import main

HAT = BUILTIN_HAT.read_text()


def _cell(tmp_path, arm_block=None, temp=None, name="cell.yaml") -> Path:
    text = HAT
    if arm_block is not None:
        i, j = text.index("arm:"), text.index("positioner:")
        text = text[:i] + arm_block + "\n" + text[j:]
    if temp is not None:
        text = text.replace("position_m: [0.70, -0.30, 0.25]", f"position_m: {temp}")
    f = tmp_path / name
    f.write_text(text)
    return f


def _arm(urdf, flange="flange"):
    return f"""arm:
  urdf: {urdf}
  base:
    position_m: [0.0, 0.0, 0.0]
    quaternion_xyzw: [0.0, 0.0, 0.0, 1.0]
  flange_link: {flange}
  tool:
    position_m: [0.0, 0.0, 0.2]
    quaternion_xyzw: [0.0, 0.0, 0.0, 1.0]
"""


def _three_joint_urdf(path: Path) -> Path:
    links = "".join(f'<link name="l{i}"><inertial><mass value="1"/><inertia ixx="0.01" '
                    f'ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>'
                    for i in range(4))
    joints = "".join(f'<joint name="j{i}" type="revolute"><parent link="l{i - 1}"/>'
                     f'<child link="l{i}"/><origin xyz="0 0 0.3"/><axis xyz="0 1 0"/>'
                     f'<limit lower="-3" upper="3" velocity="2" effort="50"/></joint>'
                     for i in range(1, 4))
    path.write_text(f'<?xml version="1.0"?><robot name="three">{links}{joints}</robot>')
    return path


@pytest.mark.parametrize("case", ["missing", "invalid", "flange", "few_joints", "far"])
def test_bad_input_exits_2_with_a_clear_line(tmp_path, capsys, case):
    if case == "missing":
        f = _cell(tmp_path, _arm("no_such_arm.urdf"))
        expect = "not found"
    elif case == "invalid":
        (tmp_path / "bad.urdf").write_text("<robot><link name='a'>")
        f = _cell(tmp_path, _arm("bad.urdf"))
        expect = "cannot read the URDF"
    elif case == "flange":
        f = _cell(tmp_path, _arm("builtin:sewtwin_arm.urdf", flange="tool0"))
        expect = "no link named 'tool0'"
    elif case == "few_joints":
        _three_joint_urdf(tmp_path / "three.urdf")
        f = _cell(tmp_path, _arm("three.urdf", flange="l3"))
        expect = "3 revolute joint(s)"
    else:
        f = _cell(tmp_path, temp="[3.0, 0.0, 0.25]")
        expect = "out of reach"
    code = main(["simulate", str(f), "--out", str(tmp_path / "rep"), "--quiet",
                 "--mode", "kinematic"])
    err = capsys.readouterr().err
    assert code == 2
    lines = [ln for ln in err.splitlines() if ln.startswith("sewtwin simulate: error:")]
    assert len(lines) == 1 and expect in lines[0], err
    assert str(f) in lines[0] or case == "far"
    assert "Traceback" not in err


def test_failing_check_exits_1_and_says_which(tmp_path, capsys):
    # demand more clearance than the head has (about 5 mm): that one check fails
    f = tmp_path / "c.yaml"
    f.write_text(HAT)
    from sewtwin.sim import simulate as sim_mod

    old = dict(sim_mod.LIMITS)
    sim_mod.LIMITS["clearance_m"] = 0.05        # demand 5 cm: the head is closer
    try:
        code = main(["simulate", str(f), "--out", str(tmp_path / "rep"), "--quiet",
                     "--mode", "kinematic"])
    finally:
        sim_mod.LIMITS.update(old)
    out, err = capsys.readouterr()
    assert code == 1
    assert "FAIL  clearance" in out and "checks failed: clearance" in err
    assert (tmp_path / "rep" / "metrics.json").is_file()


def test_console_script_on_the_builtin_cell(tmp_path):
    out = tmp_path / "rep"
    proc = subprocess.run([sys.executable, "-m", "sewtwin.cli", "simulate", "--out", str(out),
                           "--mode", "kinematic", "--quiet"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "PASS  tracking" in proc.stdout
    assert (out / "metrics.json").is_file() and (out / "speed.png").is_file()


def test_gui_without_display_falls_back_to_direct(monkeypatch):
    from sewtwin.cell import load_cell
    from sewtwin.sim.scene import Scene

    monkeypatch.delenv("DISPLAY", raising=False)
    with pytest.warns(UserWarning, match="no display"):
        sc = Scene(load_cell(), gui=True)
    with sc:
        assert sc.gui is False
        import pybullet as p

        assert p.getConnectionInfo(sc.client)["connectionMethod"] == p.DIRECT
    sc.close()   # safe twice
