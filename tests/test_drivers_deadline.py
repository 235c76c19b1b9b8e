"""Issue 9 on simulated time: a busy host does not reach the machine.

dbc buffered mode: the controller plays commands from a K-sample buffer on its own clock, so a
host that is away for a few periods costs nothing (no underrun, no fault); the host never sends
late command sets back to back, it catches up by at most one extra set per second period.
cia402: SYNC stays regular; a missed period is skipped (never sent late), so a drive sees one
longer SYNC gap and the target of its own time. More missed periods in a row than
``max_misses`` is a controlled stop. The stall is made by the test (the clock jumps while the
host is "away"), not by the machine's load.
"""

import can
import cantools
import numpy as np
import pytest

from sewtwin.drivers.bus import open_bus
from sewtwin.drivers.clock import SimClock
from sewtwin.drivers.framelog import FrameLog
from sewtwin.drivers.mock import MockController
from sewtwin.drivers.mock_cia402 import MockCia402Controller
from sewtwin.drivers.protocols import dbc as D
from sewtwin.drivers.protocols.cia402 import Cia402Protocol
from sewtwin.drivers.streamer import StreamConfig, Streamer
from sewtwin.drivers.testing import HostCrash, crash_at, sine_trajectory

P = 1 / 250


def _run(channel, proto, mock_cls, tmp_path, stall_at=(), stall_periods=3.6, **cfg):
    clock = SimClock()
    bus = open_bus("virtual", channel)
    log = FrameLog(tmp_path / f"{channel}.log")
    st = Streamer(bus, proto, None, StreamConfig(rate_hz=250, **cfg), log, clock=clock)
    plan = st.prepare(sine_trajectory(2.0, amplitude=0.03))
    mock = mock_cls(channel, n_axes=6, initial=plan.values[0], clock=clock)
    mock.start()
    done = set()

    def away(idx, total, late):                 # the host is busy elsewhere for a while
        if any(idx >= s and s not in done for s in stall_at):
            done.add(next(s for s in stall_at if idx >= s and s not in done))
            clock.sleep(stall_periods * P)
    try:
        res = st.run(plan, progress=away)
    finally:
        log.close()
        mock.close()
        bus.shutdown()
    frames = [m for m in can.LogReader(str(tmp_path / f"{channel}.log"))]
    return st, plan, res, mock, frames


def test_dbc_buffer_absorbs_a_busy_host(tmp_path):
    proto = D.DbcProtocol(6, buffer_depth=5)
    st, plan, res, mock, frames = _run("dl-dbc", proto, MockController, tmp_path,
                                       stall_at=(100, 250))
    assert res.completed, res.reason
    assert res.missed >= 6 and res.max_missed_in_a_row == 3
    assert mock.underruns == 0 and res.underruns == 0          # the buffer absorbed it
    got = np.array([r[3] for r in mock.received])
    assert len(got) == len(plan)                               # every sample played, none skipped
    assert np.max(np.abs(got - plan.values)) <= 0.5e-6 + 1e-12
    # The controller's play-out is regular: one sample per tick, in order.
    assert [r[1] for r in mock.received] == [i % 16 for i in range(len(plan))]
    # Never more than two command sets in one period (the catch-up), never three.
    t = np.array([m.timestamp for m in frames if not m.is_rx and m.arbitration_id == D.JOINT_CMD])
    per = np.floor((t - t[0]) / P + 0.01)
    _, counts = np.unique(per, return_counts=True)
    assert counts.max() <= 2
    # cantools decodes the buffer reports: level stays above zero.
    db = cantools.database.load_file(str(D.DBC_PATH))
    ss = [db.decode_message(m.arbitration_id, m.data) for m in frames
          if m.is_rx and m.arbitration_id == D.STREAM_STATUS]
    assert len(ss) >= len(plan) - 1
    assert min(s["LEVEL"] for s in ss[10:-10]) >= 1 and res.buffer_min_level >= 1
    assert [s["PLAYED"] for s in ss[:5]] == [0, 1, 2, 3, 4]


def test_cia402_skips_a_missed_period_instead_of_sending_it_late(tmp_path):
    st, plan, res, mock, frames = _run("dl-402", Cia402Protocol(6), MockCia402Controller,
                                       tmp_path, stall_at=(100,))
    assert res.completed, res.reason
    assert res.missed == 3 and res.max_missed_in_a_row == 3
    idx = [i for _, i, _, hold in res.sent if i >= 0 and not hold]
    jumps = np.diff(idx)
    assert sorted(set(jumps)) == [1, 4] and list(jumps).count(4) == 1   # 3 samples skipped
    sync = np.array([m.timestamp for m in frames if not m.is_rx and m.arbitration_id == 0x080])
    gaps = np.diff(sync)
    # What a drive sees: SYNC every period, one longer gap, never two SYNCs back to back.
    assert gaps.min() >= 0.5 * P
    assert np.count_nonzero(gaps > 1.5 * P) == 1 and gaps.max() <= 4.5 * P
    got = np.array([r[3] for r in mock.received])
    sent = np.array([v for _, _, v, _ in res.sent])
    assert np.max(np.abs(got[: len(sent)] - sent)) <= 0.5e-7 + 1e-12


@pytest.mark.parametrize("proto_name", ["dbc", "cia402"])
def test_more_misses_in_a_row_than_allowed_is_a_controlled_stop(proto_name, tmp_path):
    # dbc with a 2-sample buffer: 2 + 0 misses allowed... max_misses + K in all.
    proto = D.DbcProtocol(6, buffer_depth=2) if proto_name == "dbc" else Cia402Protocol(6)
    mock_cls = MockController if proto_name == "dbc" else MockCia402Controller
    st, plan, res, mock, frames = _run(f"dl-stop-{proto_name}", proto, mock_cls, tmp_path,
                                       stall_at=(100,), stall_periods=4.0,
                                       max_misses=2 if proto_name == "cia402" else 0)
    # (cia402: kept under the drives' own SYNC timeout of 5 periods, which would stop them
    # first: max_misses x period must stay below it.)
    assert not res.completed and res.fault_kind == "deadline", res.reason
    assert "3 periods missed in a row (allowed 2;" in res.reason
    assert res.stop_sent


def test_dbc_buffered_controller_stops_itself_when_the_host_is_lost(tmp_path):
    # The host stops sending (crash): the buffer runs dry and the controller faults UNDERRUN
    # after the buffered samples plus 4 empty ticks.
    clock = SimClock()
    bus = open_bus("virtual", "dl-lost")
    proto = D.DbcProtocol(6, buffer_depth=5)
    st = Streamer(bus, proto, None, StreamConfig(rate_hz=250), clock=clock)
    plan = st.prepare(sine_trajectory(2.0, amplitude=0.03))
    mock = MockController("dl-lost", n_axes=6, initial=plan.values[0], clock=clock)
    mock.start()
    try:
        with pytest.raises(HostCrash):
            st.run(plan, progress=crash_at(100))
        t_lost = clock.now()
        played = len(mock.received)
        clock.sleep(20 * P)
        assert mock.state == "FAULT" and mock.fault_code == "UNDERRUN"
        assert len(mock.received) - played <= 7
    finally:
        mock.close()
        bus.shutdown()


def test_dbc_deep_buffer_absorbs_a_100_ms_stall(tmp_path):
    # K = 40 (160 ms at 250 Hz): the 16-bit PLAYED of STREAM_STATUS acknowledges, so the
    # 4-bit ACK's ambiguity does not limit the depth.
    proto = D.DbcProtocol(6, buffer_depth=40)
    st, plan, res, mock, frames = _run("dl-deep", proto, MockController, tmp_path,
                                       stall_at=(150,), stall_periods=25.6)
    assert res.completed, res.reason
    assert res.max_missed_in_a_row == 25 and mock.underruns == 0
    got = np.array([r[3] for r in mock.received])
    assert len(got) == len(plan) and np.max(np.abs(got - plan.values)) <= 0.5e-6 + 1e-12
    # following-error and acknowledgement watchdogs stayed armed: feedback of every sample
    assert len(res.feedback_log) >= len(plan) - 1


def _run_shared_stall(tmp_path, channel, stall_s, fault=None):
    """A stall of the whole host: the streamer *and* the controller's process are away for
    ``stall_s`` (the mock takes no SimClock steps meanwhile), as a hypervisor pause or a
    fully loaded machine does to a controller on the same host."""
    from sewtwin.drivers.mock import FaultSpec

    clock = SimClock()
    bus = open_bus("virtual", channel)
    proto = D.DbcProtocol(6, buffer_depth=40)
    st = Streamer(bus, proto, None, StreamConfig(rate_hz=250), clock=clock)
    plan = st.prepare(sine_trajectory(2.0, amplitude=0.03))
    mock = MockController(channel, n_axes=6, initial=plan.values[0], clock=clock,
                          fault=FaultSpec(fault, 100) if fault else None)
    mock.start()
    done = []

    def away(idx, total, late):
        if idx >= 150 and not done:
            done.append(idx)
            clock.remove(mock.poll)
            clock.sleep(stall_s)

    def back():
        # The controller runs again from the host's first check after the stall on: that
        # check sees its STATUS as old as the stall made it.
        if done and done[-1] is not None:
            done.append(None)
            clock.add(mock.poll)
        return None
    st.stop_source = back
    try:
        res = st.run(plan, progress=away)
    finally:
        mock.close()
        bus.shutdown()
    return res, plan, mock


def test_a_stall_shared_with_the_controller_is_not_a_heartbeat_loss(tmp_path):
    # 100 ms with the controller's process held too: on return its last STATUS is up to
    # 150 ms old (> the 125 ms timeout); it is given one heartbeat period to be heard.
    res, plan, mock = _run_shared_stall(tmp_path, "dl-shared", 0.1)
    assert res.completed, res.reason
    assert res.max_missed_in_a_row >= 24 and mock.underruns == 0


def test_a_lost_heartbeat_is_still_caught_after_a_host_stall(tmp_path):
    # The controller's heartbeat stops at set 100 and the host then stalls 100 ms: loss is
    # caught within the timeout plus one heartbeat period (125 + 50 ms) of the last STATUS.
    res, plan, mock = _run_shared_stall(tmp_path, "dl-hb", 0.1, fault="heartbeat-loss")
    assert not res.completed and res.fault_kind == "heartbeat-loss", res.reason
    ms = float(res.reason.split("heartbeat for ")[1].split(" ms")[0])
    assert 125 < ms <= 175 + 1e3 * P, res.reason
