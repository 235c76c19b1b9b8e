"""A controller in a process of its own on the ``sewtwin_unix`` loopback bus.

The mock controller runs as ``python -m sewtwin.drivers.mockserve --interface sewtwin_unix``
in another process; the streamer here opens the same channel (a temporary directory of
Unix-domain sockets: nothing can leave the machine). Real time on a possibly busy machine,
so the margins are wide and stated: dbc buffered 100 samples (400 ms at 250 Hz), up to
100 missed periods in a row tolerated, heartbeat timeouts 2 s, the drives' host-heartbeat
consumer 2 s and their SYNC watchdog 100 periods, following error 5 rad (a skipped cia402
period makes the needle's command jump). What is asserted is the link: every command set
sent arrived, in order, with the values sent (within half a quantum). The protocol logic and
the deadline policy are tested on simulated time elsewhere.
"""

import dataclasses
import json
import shutil
import subprocess
import sys
import tempfile

import numpy as np
import pytest

from sewtwin.drivers.bus import open_bus
from sewtwin.drivers.busfile import HostLoss, default_bus
from sewtwin.drivers.protocols import dbc as D
from sewtwin.drivers.protocols.cia402 import Cia402Protocol
from sewtwin.drivers.safety import JointLimits
from sewtwin.drivers.streamer import StreamConfig, Streamer
from sewtwin.drivers.testing import sine_trajectory


@pytest.fixture
def chan():
    d = tempfile.mkdtemp(prefix="swp")
    yield d
    shutil.rmtree(d, ignore_errors=True)


@pytest.mark.parametrize("protocol,rate,fd", [("dbc", 250, False), ("dbc", 250, True),
                                              ("cia402", 100, False)])
def test_stream_to_a_controller_process_on_the_unix_bus(chan, tmp_path, protocol, rate, fd):
    bus_cfg = default_bus().with_protocol(protocol)
    bus_cfg = dataclasses.replace(bus_cfg, axes=tuple(
        dataclasses.replace(a, host_loss=HostLoss("quick_stop", 2000)) for a in bus_cfg.axes))
    report = tmp_path / "mock.json"
    ctrl = subprocess.Popen([sys.executable, "-m", "sewtwin.drivers.mockserve",
                             "--interface", "sewtwin_unix", "--channel", chan,
                             "--protocol", protocol, "--axes", "9", "--rate", str(rate),
                             "--watchdog-periods", "100", "--report", str(report)]
                            + (["--fd"] if fd else []),
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert ctrl.stdout.readline().strip() == "ready"
        bus = open_bus("sewtwin_unix", chan, fd=True if fd else None)
        proto = (D.DbcProtocol(9, axes=list(bus_cfg.axes), buffer_depth=100, fd=fd)
                 if protocol == "dbc" else Cia402Protocol(9, axes=list(bus_cfg.axes)))
        cfg = StreamConfig(rate_hz=rate, max_ack_lag=60, heartbeat_timeout=2.0,
                           bringup_timeout=10.0, max_misses=100, following_error=5.0,
                           data_bitrate=2_000_000)
        if protocol == "cia402":
            proto.tpdo_lag = 60
        limits = JointLimits(np.full(9, -1e8), np.full(9, 1e8), np.full(9, 200.0),
                             np.full(9, 2e4))
        st = Streamer(bus, proto, limits, cfg)
        plan = st.prepare(sine_trajectory(1.0, amplitude=0.03))
        try:
            res = st.run(plan)
        finally:
            bus.shutdown()
        assert res.completed, res.reason
        ctrl.stdin.close()
        assert ctrl.wait(30) == 0
        rec = json.loads(report.read_text())
        sent = np.array([proto.to_device(v) for _, _, v, _ in res.sent])
        got = np.array(rec["values"][: len(sent)])
        # Every set sent arrived, in order (cia402: one per SYNC; skipped periods have none).
        assert rec["received"] >= len(sent) and got.shape == sent.shape
        quantum = (np.full(9, 1e-6) if protocol == "dbc"
                   else 1.0 / np.asarray(proto.counts, dtype=float))
        assert np.all(np.abs(got - sent) <= 0.5 * quantum + 1e-9)
    finally:
        if ctrl.poll() is None:
            ctrl.kill()
            ctrl.wait(10)


def test_cli_streams_over_can_fd_to_a_controller_process(chan, tmp_path):
    """``sewtwin stream --interface sewtwin_unix --fd`` as a user runs it: the hot loop in its
    own process, the mock in another, the log readable and decoded by cantools. Margins: a
    bus file whose heartbeats allow 1.25 s, buffer 100 samples, 1000 missed periods."""
    import can
    import cantools

    from sewtwin.drivers.busfile import HAT_BUS

    text = HAT_BUS.read_text().replace("heartbeat_ms: 50", "heartbeat_ms: 500")
    assert text.count("heartbeat_ms: 500") == 2
    bus_file = tmp_path / "bus.yaml"
    bus_file.write_text(text)
    traj = tmp_path / "t.csv"
    sine_trajectory(1.0, amplitude=0.03).write(traj)
    log = tmp_path / "fd.log"
    ctrl = subprocess.Popen([sys.executable, "-m", "sewtwin.drivers.mockserve",
                             "--channel", chan, "--fd", "--axes", "9",
                             "--watchdog-periods", "100"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert ctrl.stdout.readline().strip() == "ready"
        out = subprocess.run([sys.executable, "-m", "sewtwin.cli", "stream", str(traj),
                              "--bus", str(bus_file), "--interface", "sewtwin_unix",
                              "--channel", chan, "--fd", "--rate", "250", "--buffer", "100",
                              "--max-misses", "1000", "--following-error", "5",
                              "--no-progress", "--log", str(log)],
                             capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stdout + out.stderr
        assert "CAN FD data phase 2000000 bit/s (assumed" in out.stdout
    finally:
        ctrl.stdin.close()
        ctrl.wait(30)
    db = cantools.database.load_file(str(D.DBC_PATH))
    frames = list(can.LogReader(str(log)))
    cmd = [m for m in frames if m.arbitration_id == D.JOINT_CMD_FD and not m.is_rx]
    fb = [m for m in frames if m.arbitration_id == D.JOINT_FB_FD and m.is_rx]
    assert cmd and fb and all(m.is_fd and len(m.data) == D.FD_LENGTH for m in cmd + fb)
    for m in cmd + fb:
        db.decode_message(m.arbitration_id, m.data)          # every frame decodes
