"""CAN FD layout of the dbc stream (``--fd``): nine axes in one 32-byte frame each way.

Every frame is decoded with cantools and ``drivers/sewtwin.dbc`` (an independent decoder);
streams run on simulated time (:class:`sewtwin.drivers.clock.SimClock`), so nothing here
depends on how busy the machine is.
"""

import dataclasses
import subprocess
import sys

import can
import cantools
import numpy as np
import pytest

from sewtwin.drivers.bus import open_bus
from sewtwin.drivers.busfile import default_bus
from sewtwin.drivers.clock import SimClock
from sewtwin.drivers.framelog import FrameLog
from sewtwin.drivers.mock import MockController
from sewtwin.drivers.protocols import Feedback
from sewtwin.drivers.protocols import dbc as D
from sewtwin.drivers.replay import decode_log
from sewtwin.drivers.safety import JointLimits
from sewtwin.drivers.streamer import StreamConfig, Streamer
from sewtwin.drivers.testing import sine_trajectory, stream_to_mock
from sewtwin.errors import SafetyError


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(D.DBC_PATH))


def test_fd_frame_round_trip_against_cantools(db):
    rng = np.random.default_rng(1234)
    p = D.DbcProtocol(9, fd=True)
    for _ in range(50):
        v = np.r_[rng.uniform(-8.3, 8.3, 8), rng.uniform(-1.4e8, 1.4e8)]
        counter = int(rng.integers(0, 16))
        (f,) = p.command_frames(counter, v)
        assert f.arbitration_id == D.JOINT_CMD_FD and f.is_fd and f.bitrate_switch
        assert len(f.data) == D.FD_LENGTH
        sig = db.decode_message(f.arbitration_id, f.data, decode_choices=False)
        got = np.array([sig[f"Q{k + 1}"] for k in range(9)])
        assert np.all(np.abs(got - v) <= 0.5e-6 + 1e-9 * np.abs(v))
        assert (sig["COUNTER"], sig["MODE"]) == (counter, D.MODE_TRACK)
        crc = D.crc8(bytes((f.arbitration_id & 0xFF, f.arbitration_id >> 8)) + f.data[:31])
        assert sig["CRC"] == crc
        # cantools-encoded feedback decodes with our codec
        raw = {f"Q{k + 1}_ACT": float(got[k]) for k in range(9)}
        data = bytearray(db.encode_message(D.JOINT_FB_FD, {**raw, "COUNTER": 3, "ACK": counter,
                                                            "CRC": 0}))
        data[31] = D.crc8(bytes((D.JOINT_FB_FD & 0xFF, D.JOINT_FB_FD >> 8)) + bytes(data[:31]))
        p._fb_counter.clear()
        (ev,) = p.decode(can.Message(arbitration_id=D.JOINT_FB_FD, data=bytes(data),
                                     is_fd=True, is_extended_id=False))
        assert isinstance(ev, Feedback) and ev.ack == counter
        assert np.all(np.abs(ev.values - got) <= 1e-9 * np.maximum(1, np.abs(got)))
    ctl = db.decode_message(D.HOST_CONTROL, p._control(1).data)
    assert ctl["FD"] == 1 and ctl["N_AXES"] == 9
    assert db.decode_message(D.HOST_CONTROL, D.DbcProtocol(9)._control(1).data)["FD"] == 0


def test_fd_flipped_bit_and_wrong_length_are_e2e_faults():
    p = D.DbcProtocol(6, fd=True)
    good = D.pack_fd(D.JOINT_FB_FD, [1, 2, 3, 4, 5, 6], 0, 0)
    bad = bytearray(good)
    bad[7] ^= 0x10
    (ev,) = p.decode(can.Message(arbitration_id=D.JOINT_FB_FD, data=bytes(bad), is_fd=True,
                                 is_extended_id=False))
    assert ev.kind == "e2e" and "CRC" in ev.detail
    (ev,) = p.decode(can.Message(arbitration_id=D.JOINT_FB_FD, data=good[:24], is_fd=True,
                                 is_extended_id=False))
    assert ev.kind == "e2e" and "expected 32" in ev.detail
    with pytest.raises(ValueError):
        D.pack_fd(D.JOINT_CMD_FD, [1 << 23], 0, 0)


def _stream(tmp_path, n_axes, rate, fd, buffer_depth=10, seconds=1.0):
    clock = SimClock()
    channel = f"fd-{n_axes}-{rate}-{fd}"
    bus_cfg = default_bus().with_protocol("dbc")
    axes = list(bus_cfg.axes) if n_axes == 9 else None
    proto = D.DbcProtocol(n_axes, axes=axes, buffer_depth=buffer_depth, fd=fd)
    limits = JointLimits(np.full(n_axes, -1e3), np.full(n_axes, 1e3), np.full(n_axes, 50.0),
                         np.full(n_axes, 1e4))
    cfg = StreamConfig(rate_hz=rate, data_bitrate=2_000_000)
    bus = open_bus("virtual", channel)
    path = tmp_path / f"{channel}.log"
    log = FrameLog(path)
    st = Streamer(bus, proto, limits, cfg, log, clock=clock)
    traj = sine_trajectory(seconds, n_axes=6, amplitude=0.05)
    if n_axes == 9:
        traj = dataclasses.replace(
            traj, theta=np.column_stack([traj.joints[:, 0], -traj.joints[:, 1]]))
    plan = st.prepare(traj)
    mock = MockController(channel, n_axes=n_axes, initial=proto.to_device(plan.values[0]),
                          clock=clock, limits=limits)
    res = stream_to_mock(st, plan, mock, bus, log)
    return proto, plan, res, mock, path, bus_cfg


def test_nine_axes_at_1khz_over_can_fd(tmp_path, db):
    proto, plan, res, mock, path, bus_cfg = _stream(tmp_path, 9, 1000, True, seconds=0.6)
    assert res.completed, res.reason
    assert plan.bus_load <= 0.70
    frames = list(can.LogReader(str(path)))
    cmd = [m for m in frames if m.arbitration_id == D.JOINT_CMD_FD]
    fb = [m for m in frames if m.arbitration_id == D.JOINT_FB_FD]
    assert len(cmd) == len(res.sent) and len(fb) >= len(plan)
    assert all(m.is_fd and len(m.data) == 32 for m in cmd + fb)
    assert not any(D.JOINT_CMD <= m.arbitration_id <= D.JOINT_CMD + 4 for m in frames)
    # What went out, decoded by cantools, is the plan within half a quantum per axis.
    sent = np.array([proto.to_device(v) for _, idx, v, hold in res.sent if idx >= 0])
    dec = np.array([[db.decode_message(m.arbitration_id, m.data)[f"Q{k + 1}"]
                     for k in range(9)] for m in cmd[:len(sent)]])
    assert np.max(np.abs(dec - sent)) <= 0.5e-6 + 1e-9
    assert np.max(np.abs(proto.from_device(sent) - plan.values)) <= 0.5e-6 + 1e-9
    # The mock received every sample, in order, and it played from its buffer.
    got = np.array([v for _, _, _, v in mock.received[:len(plan)]])
    assert np.max(np.abs(got - sent)) <= 0.5e-6 + 1e-9
    # No underrun while the host fed the buffer; the controller may count the one tick
    # between playing the last sample and the host's STOP (it holds the last target).
    assert res.underruns == 0 and mock.underruns <= 1
    # The log replays: the command sets decoded from it are the plan's.
    logged = decode_log(path, bus_cfg)
    assert np.max(np.abs(logged.values[:len(plan)] - plan.values)) <= 0.5e-6 + 1e-9


def test_six_axes_fd_with_velocity_feedback(tmp_path):
    clock = SimClock()
    proto = D.DbcProtocol(6, buffer_depth=0, fd=True, velocity_feedback=True)
    bus = open_bus("virtual", "fd-vel")
    st = Streamer(bus, proto, None, StreamConfig(rate_hz=1000, data_bitrate=5_000_000),
                  clock=clock)
    plan = st.prepare(sine_trajectory(1.0, amplitude=0.01))
    mock = MockController("fd-vel", n_axes=6, initial=plan.values[0], clock=clock)
    res = stream_to_mock(st, plan, mock, bus)
    assert res.completed, res.reason
    assert mock.fd and mock.velocity_fb and len(mock.received) == len(res.sent)
    # Speeds came back in JOINT_VEL_FD: the last feedback's speeds are the servo's (rest).
    assert st._last_fb.velocities is not None and st._last_fb.velocities.shape == (6,)
    assert np.all(np.abs(st._last_fb.velocities) < 1e-3)


def test_classic_can_refusal_names_its_limit_and_suggests_fd():
    proto = D.DbcProtocol(9, axes=list(default_bus().with_protocol("dbc").axes),
                          buffer_depth=100)
    limits = JointLimits(np.full(9, -1e3), np.full(9, 1e3), np.full(9, 1e3), np.full(9, 1e5))
    st = Streamer(None, proto, limits, StreamConfig(rate_hz=1000))
    traj = sine_trajectory(0.5, n_axes=6, amplitude=0.01)
    with pytest.raises(SafetyError) as e:
        st.prepare(traj)
    assert "classic CAN" in e.value.message and "--fd" in e.value.message
    fd = Streamer(None, D.DbcProtocol(9, axes=proto.axes, buffer_depth=100, fd=True), None,
                  StreamConfig(rate_hz=1000, data_bitrate=2_000_000))
    assert fd.bus_load() <= 0.70 < st.bus_load()


def test_cli_refuses_1khz_without_fd_in_one_line():
    out = subprocess.run([sys.executable, "-m", "sewtwin.cli", "stream", "--mock",
                          "--mock-clock", "sim", "--rate", "1000", "--no-progress"],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 2
    err = [line for line in out.stderr.splitlines() if line.strip()]
    assert len(err) == 1 and "classic CAN" in err[0] and "--fd" in err[0], out.stderr
