"""Bus opening (python-can conventions, clear errors) and the bus-load arithmetic."""

import can
import pytest

from sewtwin.drivers.bus import FrameSpec, bus_load, frame_bits, open_bus
from sewtwin.errors import HardwareInitError


def test_open_virtual_bus_passes_only_given_arguments():
    with open_bus("virtual", "bus-test-a") as a, open_bus("virtual", "bus-test-a") as b:
        a.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
        msg = b.recv(timeout=1.0)
    assert msg is not None and msg.arbitration_id == 0x123 and bytes(msg.data) == b"\x01\x02"


def test_environment_variables_fill_in_what_was_not_given(monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "bus-test-env")
    with open_bus() as bus, can.Bus(interface="virtual", channel="bus-test-env") as peer:
        assert bus.channel_info.endswith("bus-test-env")
        peer.send(can.Message(arbitration_id=0x42, data=b"", is_extended_id=False))
        assert bus.recv(timeout=1.0).arbitration_id == 0x42


def test_config_file_is_honoured(monkeypatch, tmp_path):
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    (tmp_path / "can.ini").write_text("[default]\ninterface = virtual\nchannel = bus-test-ini\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(can.util, "CONFIG_FILES", ["can.ini"])
    with open_bus() as bus:
        assert bus.channel_info.endswith("bus-test-ini")


def test_unknown_interface_is_one_clear_error_from_the_original():
    with pytest.raises(HardwareInitError) as err:
        open_bus("no_such_interface", "x")
    assert "no_such_interface" in str(err.value) and "\n" not in str(err.value)
    assert isinstance(err.value.__cause__, can.CanError)


def test_channel_that_cannot_open_is_a_hardware_init_error():
    # No SocketCAN here (and no device of that name where there is): the open must fail.
    with pytest.raises(HardwareInitError) as err:
        open_bus("socketcan", "sewtwin_nosuch0")
    assert "sewtwin_nosuch0" in str(err.value)
    assert err.value.__cause__ is not None


@pytest.mark.parametrize("length, extended, expected", [
    # Davis et al. 2007 worst case: g + 8s + 13 + floor((g + 8s - 1) / 4), g = 34 / 54
    (8, False, 34 + 64 + 13 + (34 + 64 - 1) // 4),   # 135 bits
    (0, False, 34 + 13 + 33 // 4),                    # 55 bits
    (8, True, 54 + 64 + 13 + (54 + 64 - 1) // 4),    # 160 bits
])
def test_classic_frame_bits_match_the_worst_case_formula(length, extended, expected):
    assert frame_bits(length, extended) == (expected, 0)


def test_classic_8_byte_frame_is_135_bits():
    assert frame_bits(8)[0] == 135


def test_bus_load_adds_frame_rates():
    frames = [FrameSpec("a", 8, 1000.0), FrameSpec("b", 0, 500.0)]
    assert bus_load(frames, 500_000) == pytest.approx((135 * 1000 + 55 * 500) / 500_000)


def test_fd_data_phase_is_faster_with_brs():
    slow = bus_load([FrameSpec("fd", 64, 1000, fd=True, brs=False)], 1_000_000, 5_000_000)
    fast = bus_load([FrameSpec("fd", 64, 1000, fd=True, brs=True)], 1_000_000, 5_000_000)
    nominal, data = frame_bits(64, fd=True)
    assert slow == pytest.approx((nominal + data) * 1000 / 1e6)
    assert fast == pytest.approx(nominal * 1000 / 1e6 + data * 1000 / 5e6)
    with pytest.raises(ValueError):
        frame_bits(9, fd=True)
