"""A controller in a separate process, joined through python-can-remote bound to 127.0.0.1.

The relay (``python -m can_remote -i virtual -c NAME -H 127.0.0.1 -p PORT``) carries python-can's
virtual bus between processes over a loopback websocket; nothing leaves the machine. The mock
controller runs in its own process (``python -m sewtwin.drivers.mockserve``); the streamer here
talks to it through ``can.Bus(interface="remote", channel="ws://127.0.0.1:PORT/")``. Real time
on a possibly busy machine: the margins are stated below (acknowledgement may trail by 60
periods at 100 Hz (25 Hz in CI), dbc buffered 0.5 s, heartbeat timeouts 2 s, following error 5 rad
(skipped periods make the needle's command jump), controller watchdog 100 periods); the protocol logic itself is
tested on simulated time elsewhere.
"""

import os
import socket
import subprocess
import sys
import time

import can
import numpy as np
import pytest

pytest.importorskip("can_remote")

from sewtwin.drivers.busfile import default_bus  # noqa: E402
from sewtwin.drivers.protocols import dbc as D  # noqa: E402
from sewtwin.drivers.protocols.cia402 import Cia402Protocol  # noqa: E402
from sewtwin.drivers.streamer import StreamConfig, Streamer  # noqa: E402
from sewtwin.drivers.testing import sine_trajectory  # noqa: E402


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def relay():
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "can_remote", "-i", "virtual", "-c",
                             f"sewtwin-remote-{port}", "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    end = time.monotonic() + 20
    while time.monotonic() < end:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                break
        except OSError:
            time.sleep(0.05)
    else:
        proc.kill()
        pytest.fail("can_remote server did not start")
    yield f"ws://127.0.0.1:{port}/"
    proc.terminate()
    proc.wait(10)


#: Commands per second. Locally 100 Hz; in CI (shared runners, two busy neighbours allowed)
#: 25 Hz, so the relay's and the scheduler's stalls stay far inside the stated margins
#: (60 periods of acknowledgement lag = 2.4 s, heartbeat 2 s, controller watchdog 4 s).
RATE_HZ = 25.0 if os.environ.get("CI") else 100.0


@pytest.mark.parametrize("protocol", ["dbc", "cia402"])
def test_stream_to_a_controller_in_another_process(relay, protocol):
    import dataclasses

    from sewtwin.drivers.busfile import HostLoss

    bus_cfg = default_bus().with_protocol(protocol)
    # The drives' host-heartbeat consumer gets 1 s: the relay's own jitter is not a lost host.
    bus_cfg = dataclasses.replace(bus_cfg, axes=tuple(
        dataclasses.replace(a, host_loss=HostLoss("quick_stop", 2000)) for a in bus_cfg.axes))
    ctrl = subprocess.Popen([sys.executable, "-m", "sewtwin.drivers.mockserve",
                             "--interface", "remote", "--channel", relay,
                             "--protocol", protocol, "--axes", "9",
                             "--watchdog-periods", "100", "--rate", str(RATE_HZ)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert ctrl.stdout.readline().strip() == "ready"
        bus = can.Bus(interface="remote", channel=relay)
        # dbc buffered 0.5 s (50 samples at 100 Hz): the relay's jitter is absorbed, as
        # designed; the buffer is shorter than the 1 s stream at either rate.
        proto = (D.DbcProtocol(9, axes=list(bus_cfg.axes), buffer_depth=int(RATE_HZ / 2))
                 if protocol == "dbc" else Cia402Protocol(9, axes=list(bus_cfg.axes)))
        # dbc acknowledges with a 4-bit counter: a lag must stay under 16 periods.
        # 100 Hz: the relay is Python over a websocket; at 250 Hz nine axes (~2500 frames/s
        # each way) outrun it on a loaded 2-core machine and its latency grows.
        # cia402 acknowledges by SYNC order, dbc buffered by the 16-bit PLAYED: any lag.
        lag = 60
        # Missed periods are skipped (cia402) or absorbed; this test is about the link.
        cfg = StreamConfig(rate_hz=RATE_HZ, max_ack_lag=lag, heartbeat_timeout=2.0,
                           bringup_timeout=5.0, max_misses=100, following_error=5.0)
        if protocol == "cia402":
            proto.tpdo_lag = lag
        traj = sine_trajectory(1.0, amplitude=0.03)
        st = Streamer(bus, proto, None, cfg)
        from sewtwin.drivers.safety import JointLimits

        st.limits = JointLimits(np.full(9, -1e8), np.full(9, 1e8), np.full(9, 200.0),
                                np.full(9, 2e4))
        plan = st.prepare(traj)
        assert plan.values.shape[1] == 9
        try:
            res = st.run(plan)
        finally:
            bus.shutdown()
        assert res.completed, res.reason
        assert res.last_acked >= len(plan) - 1 - cfg.max_ack_lag
        ctrl.stdin.close()
        out = ctrl.stdout.read()
        got = int(out.split("received ")[1].split()[0])
        sent = sum(1 for *_, hold in res.sent if not hold)
        assert got == sent and sent >= 0.5 * len(plan)       # every set sent arrived
    finally:
        ctrl.kill()
        ctrl.wait(10)
