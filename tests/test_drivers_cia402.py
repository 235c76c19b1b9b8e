"""CiA 402 behaviour against drives written on canopen's LocalNode (on simulated time).

Bring-up from every state, so a second stream to powered drives works; 0x6061 read back;
CiA 301's 0x1019 rule; SDO errors that name drive, object and abort code; heartbeats required;
the drives' own reaction to a lost host (0x1016 / 0x6007); EMCY warnings shown, not fatal.
"""

import numpy as np
import pytest

from sewtwin.drivers.bus import open_bus
from sewtwin.drivers.clock import SimClock
from sewtwin.drivers.mock import FaultSpec
from sewtwin.drivers.mock_cia402 import MockCia402Controller
from sewtwin.drivers.protocols.cia402 import Cia402Protocol
from sewtwin.drivers.streamer import StreamConfig, Streamer
from sewtwin.drivers.testing import HostCrash, crash_at, sine_trajectory
from sewtwin.errors import HardwareInitError

STATES = ["NOT READY TO SWITCH ON", "SWITCH ON DISABLED", "READY TO SWITCH ON", "SWITCHED ON",
          "OPERATION ENABLED", "QUICK STOP ACTIVE", "FAULT"]


def _setup(channel, proto=None, **mock_kw):
    clock = SimClock()
    bus = open_bus("virtual", channel)
    proto = proto or Cia402Protocol(6)
    st = Streamer(bus, proto, None, StreamConfig(rate_hz=250, bringup_timeout=1.0), clock=clock)
    plan = st.prepare(sine_trajectory(1.0, amplitude=0.03))
    mock = MockCia402Controller(channel, n_axes=6, initial=plan.values[0], clock=clock, **mock_kw)
    mock.start()
    return clock, bus, st, plan, mock


@pytest.mark.parametrize("state", STATES)
def test_bring_up_from_any_state_and_a_second_stream_to_powered_drives(state):
    clock, bus, st, plan, mock = _setup(f"402-state-{state}", initial_state=state)
    try:
        res = st.run(plan)
        assert res.completed, res.reason
        assert all(d.state == "SWITCHED ON" for d in mock.drives)   # left after a stream
        res2 = st.run(plan)                                         # drives still powered
        assert res2.completed, res2.reason
        got = np.array([r[3] for r in mock.received[-len(plan):]])
        assert np.max(np.abs(got - plan.values)) <= 0.5e-7 + 1e-12
    finally:
        mock.close()
        bus.shutdown()


def test_a_drive_that_stays_out_of_csp_is_refused_before_enabling():
    clock, bus, st, plan, mock = _setup("402-nocsp", refuse_csp=True)
    try:
        with pytest.raises(HardwareInitError, match=r"drive 1: modes of operation display "
                                                    r"0x6061 reads 0, expected 8"):
            st.run(plan)
        assert not mock.received and all(d.state != "OPERATION ENABLED" for d in mock.drives)
    finally:
        mock.close()
        bus.shutdown()


def test_sdo_abort_names_the_drive_the_object_and_the_abort_code():
    class WrongOrder(Cia402Protocol):          # writes 0x1019 while 0x1006 != 0
        def _configure(self, k, node, period):
            self._sdo_write(node, 0x1006, None, 4000)
            self._sdo_write(node, 0x1019, None, 240)

    clock, bus, st, plan, mock = _setup("402-sdo", proto=WrongOrder(6))
    try:
        with pytest.raises(HardwareInitError) as e:
            st.run(plan)
        msg = str(e.value)
        assert "drive 1: SDO write 0x1019 = 240 aborted with 0x08000022" in msg, msg
        assert "\n" not in msg
    finally:
        mock.close()
        bus.shutdown()


def test_a_drive_without_heartbeat_is_refused():
    clock, bus, st, plan, mock = _setup("402-silent", silent={4})
    try:
        with pytest.raises(HardwareInitError, match=r"drive\(s\) \[4\] send no heartbeat"):
            st.run(plan)
    finally:
        mock.close()
        bus.shutdown()


def test_drives_quick_stop_when_the_host_falls_silent():
    # SYNC monitoring off in the mock: the heartbeat consumer (0x1016) and 0x6007 act alone.
    clock, bus, st, plan, mock = _setup("402-hostloss", watchdog_periods=10 ** 6)
    try:
        with pytest.raises(HostCrash):
            st.run(plan, progress=crash_at(50))
        t_lost = clock.now()
        assert all(d.state == "OPERATION ENABLED" for d in mock.drives)
        clock.sleep(0.10)
        assert not mock.host_loss_reactions                 # 150 ms not yet over
        clock.sleep(0.08)
        assert sorted(mock.host_loss_reactions) == [(i, 3) for i in range(1, 7)]
        assert all(d.state == "QUICK STOP ACTIVE" for d in mock.drives)
        assert clock.now() - t_lost <= 0.18 + 1e-9
        # what the host wrote: consumer of node 127 for 150 ms, abort option quick stop
        for d in mock.drives:
            assert d.node.sdo[0x1016][1].raw == (127 << 16) | 150
            assert d.node.sdo[0x6007].raw == 3
    finally:
        mock.close()
        bus.shutdown()


def test_emcy_warning_is_shown_and_the_stream_goes_on():
    clock, bus, st, plan, mock = _setup("402-warn", fault=FaultSpec("emcy-warning", 40, axis=2))
    try:
        res = st.run(plan)
        assert res.completed, res.reason
        assert any("drive 3 EMCY 0x4210 warning" in w for w in res.warnings), res.warnings
    finally:
        mock.close()
        bus.shutdown()
