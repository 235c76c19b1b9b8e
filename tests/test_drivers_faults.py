"""Every injected fault ends in a controlled stop within 3 periods; resume continues smoothly.

The streamer and the mock run on a :class:`sewtwin.drivers.clock.SimClock`: protocol logic on
time the test controls, so the outcome does not depend on the machine's load.

Each case streams a smooth six-axis motion at 250 Hz to a mock controller (dbc stream or CiA 402
drives) on python-can's virtual bus, injects one fault at command 60 and checks, from the
python-can log and the mock's own decoding: the stop came within 3 control periods (heartbeat
loss: within 3 heartbeat periods), after it only the hold/stop sequence was sent, every frame is
in the log, and resuming continues from the last acknowledged sample without a jump.
"""

import canopen
import cantools
import can
import numpy as np
import pytest

from sewtwin.drivers.bus import open_bus
from sewtwin.drivers.clock import SimClock
from sewtwin.drivers.framelog import FrameLog
from sewtwin.drivers.mock import FaultSpec, FaultyBus, MockController
from sewtwin.drivers.mock_cia402 import MockCia402Controller
from sewtwin.drivers.protocols import dbc as D
from sewtwin.drivers.protocols.cia402 import EDS_PATH, Cia402Protocol
from sewtwin.drivers.safety import JointLimits, limit_violations
from sewtwin.drivers.streamer import StreamConfig, Streamer
from sewtwin.drivers.testing import sine_trajectory

AT = 60
HB = 0.05
P = 1 / 250

KINDS = {
    "dbc": {"drop": "e2e", "delay": "e2e", "duplicate": "e2e", "reorder": "e2e", "stale": "e2e",
            "heartbeat-loss": "heartbeat-loss", "following-error": "following-error",
            "limit-violation": "limit-violation", "estop": "estop", "reboot": "reboot",
            "drop-command": "controller-fault", "send-error": "send-error", "bus-off": "bus-off"},
    "cia402": {"drop": "feedback-timeout", "delay": "feedback-timeout", "duplicate": "e2e",
               "reorder": "feedback-timeout", "stale": "feedback-timeout",
               "heartbeat-loss": "heartbeat-loss", "following-error": "following-error",
               "limit-violation": "limit-violation", "estop": "estop", "reboot": "reboot",
               "drop-command": "controller-fault", "send-error": "send-error", "bus-off": "bus-off"},
}
CASES = [(p, f) for p in ("dbc", "cia402") for f in KINDS[p]]


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(D.DBC_PATH))


@pytest.fixture(scope="module")
def od():
    return canopen.import_od(str(EDS_PATH), 1)


def _read_log(path):
    return list(can.LogReader(str(path)))


def _ramp_ok(rows, last_track, prev_track, limits):
    """Positions after the fault decelerate to rest within the acceleration limits."""
    path = np.vstack([prev_track, last_track, rows])
    vel = np.diff(path, axis=0) / P
    acc = np.diff(vel, axis=0) / P
    q = 1e-6 / P ** 2 * 4                          # quantisation seen as acceleration
    assert np.all(np.abs(acc) <= limits.acceleration + q)
    speed = np.abs(vel[1:])
    assert np.all(np.diff(speed, axis=0) <= 2e-6 / P)
    assert np.all(speed[-1] <= 2e-6 / P)


@pytest.mark.parametrize("proto_name, fault_name", CASES)
def test_fault_stops_within_three_periods_and_resumes(proto_name, fault_name, tmp_path, db, od):
    traj = sine_trajectory(0.8, amplitude=0.03)
    limits = JointLimits.default(6)
    channel = f"faults-{proto_name}-{fault_name}"
    fault = FaultSpec(fault_name, AT, axis=2)
    on_bus = fault_name in ("send-error", "bus-off")
    proto = D.DbcProtocol(6) if proto_name == "dbc" else Cia402Protocol(6)
    raw = open_bus("virtual", channel)
    cmd_ids = ({D.JOINT_CMD + k for k in range(3)} if proto_name == "dbc"
               else {0x200 + i for i in proto.node_ids})
    bus = FaultyBus(raw, fault, cmd_ids) if on_bus else raw
    log1 = FrameLog(tmp_path / "run.log")
    # Simulated time: the exchange is deterministic whatever else runs on the machine.
    clock = SimClock()
    st = Streamer(bus, proto, limits, StreamConfig(rate_hz=250), log1, clock=clock)
    plan = st.prepare(traj)
    Mock = MockController if proto_name == "dbc" else MockCia402Controller
    mock = Mock(channel, n_axes=6, initial=plan.values[0], limits=limits,
                heartbeat_period=HB, fault=None if on_bus else fault, clock=clock)
    mock.start()
    try:
        res = st.run(plan)
        log1.close()

        # --- a controlled stop, reason reported, soon enough
        assert not res.completed
        assert res.fault_kind == KINDS[proto_name][fault_name], res.reason
        assert res.reason.startswith(res.fault_kind) and "\n" not in res.reason
        injected = AT if on_bus else mock.injected_at
        assert injected is not None
        periods = res.fault_seq - injected
        assert periods >= 0
        if fault_name == "heartbeat-loss":
            assert periods * P <= 3 * HB
        else:
            assert periods <= 3

        # --- the log is complete and holds nothing but the hold/stop sequence after the stop
        frames = _read_log(tmp_path / "run.log")
        sent = [m for m in frames if not m.is_rx]
        # Every frame is logged before it is sent (one whose send raised is logged too).
        assert len(sent) == st.frames_sent + st.frames_failed
        assert len(frames) - len(sent) == st.frames_received
        after = [s for s in res.sent if s[0] >= res.fault_seq]
        assert all(hold for *_, hold in after)
        tracking = [s for s in res.sent if not s[3]]
        assert len(tracking) == res.fault_seq
        if proto_name == "dbc":
            first_cmd = min(cmd_ids)
            kinds = []
            for m in sent:
                if m.arbitration_id in cmd_ids:
                    sig = db.decode_message(m.arbitration_id, m.data, decode_choices=False)
                    kinds.append(("cmd", sig["MODE"], m.arbitration_id == first_cmd))
                else:
                    kinds.append((m.arbitration_id, None, False))
            n_track = sum(1 for k in kinds if k[0] == "cmd" and k[1] == D.MODE_TRACK and k[2])
            # On a failing bus the first refused frame is in the log too (logged, then sent).
            assert n_track == res.fault_seq + (1 if on_bus else 0)
            last_track = max(i for i, k in enumerate(kinds) if k[0] == "cmd" and k[1] == D.MODE_TRACK)
            tail = kinds[last_track + 1:]
            assert all((k[0] == "cmd" and k[1] == D.MODE_HOLD) or k[0] == D.STOP for k in tail)
            # The stop frame was always tried (and so logged); stop_sent says whether it left.
            assert bool(tail) and tail[-1][0] == D.STOP
            assert res.stop_sent == (not on_bus)
        else:
            syncs = [i for i, m in enumerate(sent) if m.arbitration_id == 0x080]
            assert len(syncs) >= res.fault_seq
            cut = syncs[res.fault_seq - 1] if res.fault_seq else 0
            tail = sent[cut + 1:]
            assert all(m.arbitration_id in cmd_ids or m.arbitration_id == 0x080 for m in tail)
            cws = [od[0x6040].decode_raw(bytes(m.data[:2])) for m in tail if m.arbitration_id in cmd_ids]
            if res.stop_sent:
                assert cws[-1] == 0x0002                        # quick stop
                assert all(cw == 0x000F for cw in cws[:-6])     # ramp: still enabled
        if len(after) and len(tracking) >= 2:
            _ramp_ok(np.array([s[2] for s in after]), tracking[-1][2], tracking[-2][2], limits)

        # --- resume from the last acknowledged sample without a jump
        mock.clear_fault()
        st.bus = raw
        log2 = FrameLog(tmp_path / "resume.log")
        st.log = log2
        r2 = st.resume(plan, res)
        log2.close()
        assert r2.completed, r2.reason
        assert r2.first_index == max(res.last_acked, 0)
        idx = [i for _, i, _, _ in r2.sent if i >= 0]
        assert idx == list(range(r2.first_index, len(plan)))
        path = np.vstack([r2.start_feedback] + [v for _, _, v, _ in r2.sent])
        assert limit_violations(path, P, limits) == []
        got = np.array([r[3] for r in mock.received[-len(r2.sent):]])
        want = np.array([v for _, _, v, _ in r2.sent])
        assert np.max(np.abs(got - want)) <= 0.5 * proto.capabilities.quantum[0] + 1e-12
    finally:
        mock.close()
        raw.shutdown()


@pytest.mark.parametrize("proto_name", ["dbc", "cia402"])
def test_log_that_cannot_be_written_stops_the_stream(proto_name, tmp_path):
    # Issue 12: a full disk let 12,700 frames out unlogged. The log writer fails after 200
    # frames; the streamer stops within a few periods with only the stop frames after it.
    import errno

    channel = f"faults-logfull-{proto_name}"
    clock = SimClock()
    bus = open_bus("virtual", channel)
    log = FrameLog(tmp_path / "full.log")
    real = log._writer.on_message_received
    count = [0]

    def writer(msg):
        count[0] += 1
        if count[0] > 200:
            raise OSError(errno.ENOSPC, "No space left on device")
        real(msg)
    log._writer.on_message_received = writer
    proto = D.DbcProtocol(6) if proto_name == "dbc" else Cia402Protocol(6)
    st = Streamer(bus, proto, None, StreamConfig(rate_hz=250), log, clock=clock)
    plan = st.prepare(sine_trajectory(2.0, amplitude=0.03))
    Mock = MockController if proto_name == "dbc" else MockCia402Controller
    mock = Mock(channel, n_axes=6, initial=plan.values[0], clock=clock)
    mock.start()
    try:
        import time as _time

        def slow(idx, total, late):          # give the writer thread time to fail
            _time.sleep(0.02)
        res = st.run(plan, progress=slow)
    finally:
        mock.close()
        bus.shutdown()
    assert not res.completed and res.fault_kind == "log-error", res.reason
    assert "No space left" in res.reason
    assert not any(hold for *_, hold in res.sent)         # no ramp: stop frames only
    assert res.stop_sent and res.next_index < len(plan)
    with pytest.raises(Exception, match="CAN log incomplete"):
        log.close()
