"""The bus file: the shipped hat file, every key checked, one line per mistake."""

import math

import pytest

from sewtwin.cli import main
from sewtwin.drivers.busfile import HAT_BUS, load_bus
from sewtwin.errors import ConfigError

GOOD = HAT_BUS.read_text()


def test_hat_bus_names_nine_axes_in_stream_order():
    bus = load_bus(HAT_BUS)
    assert [a.column for a in bus.axes] == [f"q{i}" for i in range(1, 7)] + \
        ["theta1", "theta2", "needle"]
    assert [a.node_id for a in bus.axes] == list(range(1, 10))
    assert [a.dbc_slot for a in bus.axes] == list(range(1, 10))
    needle = bus.axes[-1]
    assert needle.counts_per_rad == pytest.approx(16384 / (2 * math.pi))
    assert needle.penetration_rad == 2.0
    assert bus.axes[6].limits == {"max_acceleration_rad_s2": 10.0}
    assert all(a.host_loss.reaction == "quick_stop" and a.host_loss.timeout_ms == 150
               for a in bus.axes)


def _write(tmp_path, text):
    p = tmp_path / "bus.yaml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("old, new, field, expect", [
    ("node_id: 3, dbc_slot: 3}", "node_id: 300, dbc_slot: 3}", "nodes.joint_3.node_id",
     "expected an integer in 1..127"),
    ("node_id: 3, dbc_slot: 3}", "node_id: 2, dbc_slot: 3}", "nodes.joint_3.node_id",
     "already used by joint_2"),
    ("dbc_slot: 9 ", "dbc_slot: 10 ", "nodes.needle.dbc_slot", "1..9"),
    ("gear_ratio: 1.0", "gear_ratio: -1.0", "nodes.needle.gear_ratio", "> 0"),
    ("sign: 1\n", "sign: 2\n", "defaults.sign", "1 or -1"),
    ("reaction: quick_stop", "reaction: explode", "defaults.host_loss.reaction",
     "quick_stop"),
    ("penetration_rad: 2.0", "penetration_rad: 4.0", "nodes.needle.penetration_rad",
     "expected a number in"),
    ("counts_per_rad: 1.0e+7", "counts_per_rad: abc", "defaults.counts_per_rad",
     "expected a number"),
    ("heartbeat_ms: 50          # drive", "hartbeat_ms: 50          # drive",
     "defaults.hartbeat_ms", "did you mean 'heartbeat_ms'"),
    ("protocol: dbc ", "protocol: canfd ", "master.protocol", "dbc, cia402"),
])
def test_malformed_bus_file_is_one_line_with_file_line_and_field(tmp_path, old, new, field,
                                                                   expect):
    assert old in GOOD
    path = _write(tmp_path, GOOD.replace(old, new, 1))
    with pytest.raises(ConfigError) as e:
        load_bus(path)
    msg = e.value.one_line()
    assert "\n" not in msg and e.value.field == field and expect in msg, msg
    line = next(i for i, t in enumerate(path.read_text().splitlines(), 1) if new.strip() in t)
    assert e.value.line == line and msg.startswith(f"{path}:{line}: "), msg


@pytest.mark.parametrize("text, expect", [
    ("nodes: [1, 2]\n", "nodes: expected a mapping"),
    ("a: &a [*a]\nnodes: {j: {role: arm, dbc_slot: 1, node_id: 1}}\n", "alias"),
    ("nodes:\n  j: {role: arm, dbc_slot: 1, node_id: 1}\n  j: {role: arm, dbc_slot: 2}\n",
     "duplicate key"),
    ("nodes:\n  j: {role: arm, index: 2, dbc_slot: 1, node_id: 1}\n", "numbered 1..1"),
    ("nodes:\n  j: {role: arm, dbc_slot: 1, node_id: 1, protocol: cia402}\n"
     "  k: {role: arm, index: 2, dbc_slot: 2, node_id: 2}\n", "one protocol"),
    ("nodes:\n  j: {role: arm, node_id: 1}\n", "dbc_slot"),
    ("nodes:\n  j: {role: arm, dbc_slot: 1, sdo: [{index: 0x6060, value: 1}]}\n",
     "written by sewtwin itself"),
    ("nodes: {j: {role: arm, dbc_slot: 1, eds: nosuch.eds}}\n", "not found"),
    ("nodes: {j: [1, 2\n", "bus.yaml:"),
])
def test_structural_mistakes_are_refused(tmp_path, text, expect):
    with pytest.raises(ConfigError) as e:
        load_bus(_write(tmp_path, text))
    assert expect in e.value.one_line() and "\n" not in e.value.one_line()


def test_cli_bad_bus_file_exits_2_one_line_and_sends_nothing(tmp_path, capsys):
    import can

    from sewtwin.drivers.testing import sine_trajectory

    good = tmp_path / "t.csv"
    sine_trajectory(1.0, amplitude=0.05).write(good)
    bad = _write(tmp_path, GOOD.replace("node_id: 7", "node_id: seven"))
    with can.Bus(interface="virtual", channel="bus-bad", receive_own_messages=False) as ear:
        code = main(["stream", str(good), "--bus", str(bad), "--interface", "virtual",
                     "--channel", "bus-bad", "--no-progress", "--log", str(tmp_path / "x.log")])
        assert ear.recv(timeout=0.05) is None
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert f"{bad}:" in err[0] and "nodes.positioner_1.node_id" in err[0]


def test_scaling_sign_and_offset_reach_the_device_values():
    import numpy as np

    from sewtwin.drivers.protocols.cia402 import Cia402Protocol

    text = GOOD.replace("joint_2: {role: arm, index: 2, node_id: 2, dbc_slot: 2}",
                        "joint_2: {role: arm, index: 2, node_id: 2, dbc_slot: 2, sign: -1, "
                        "zero_offset_rad: 0.25, counts_per_rad: 1000}")
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "b.yaml"
        p.write_text(text)
        bus = load_bus(p).with_protocol("cia402")
    proto = Cia402Protocol(9, axes=list(bus.axes))
    q = np.linspace(-0.5, 0.5, 9)
    q[8] = 1234.5
    frames = proto.command_frames(0, q)
    import struct

    counts = [struct.unpack("<Hi", bytes(f.data))[1] for f in frames[:9]]
    assert counts[1] == round(-(q[1] - 0.25) * 1000)
    assert counts[0] == round(q[0] * 1e7)
    assert counts[8] == round(1234.5 * 16384 / (2 * math.pi))
    assert np.allclose(proto.from_device(proto.to_device(q)), q)
