"""The dbc stream: our struct codecs against cantools' decoder of drivers/sewtwin.dbc."""

import cantools
import numpy as np
import pytest
from crccheck.crc import Crc8Autosar

from sewtwin.drivers.protocols import Feedback, ProtocolFault, Status, get_protocol
from sewtwin.drivers.protocols import dbc as D
from sewtwin.errors import HardwareInitError


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(D.DBC_PATH))


def test_dbc_identifiers_match_the_codec(db):
    names = {m.name: m.frame_id for m in db.messages}
    for k in range(4):
        assert names[f"JOINT_CMD_{k + 1}"] == D.JOINT_CMD + k
        assert names[f"JOINT_FB_{k + 1}"] == D.JOINT_FB + k
    for k in range(3):
        assert names[f"POSE_CMD_{k + 1}"] == D.POSE_CMD + k
        assert names[f"POSE_FB_{k + 1}"] == D.POSE_FB + k
    assert (names["ESTOP"], names["STOP"], names["STATUS"], names["HOST_CONTROL"]) == \
        (D.ESTOP, D.STOP, D.STATUS, D.HOST_CONTROL)
    fd = {"JOINT_CMD_FD": D.JOINT_CMD_FD, "JOINT_FB_FD": D.JOINT_FB_FD,
          "JOINT_VEL_FD": D.JOINT_VEL_FD}
    assert {k: names[k] for k in fd} == fd
    for m in db.messages:
        assert not m.is_extended_frame
        if m.name in fd:
            assert m.is_fd and m.length == D.FD_LENGTH
        else:
            assert not m.is_fd and m.length == 8


def test_crc8_autosar_check_value_and_library_agreement():
    rng = np.random.default_rng(1234)
    assert D.crc8(b"123456789") == 0xDF          # the catalogued CRC-8/AUTOSAR check value
    for _ in range(200):
        data = rng.integers(0, 256, rng.integers(1, 12)).astype(np.uint8).tobytes()
        assert D.crc8(data) == Crc8Autosar.calc(data)


def test_joint_commands_decode_with_cantools(db):
    rng = np.random.default_rng(1234)
    proto = D.DbcProtocol(6)
    for sample in range(40):
        q = rng.uniform(-8.3, 8.3, 6)
        frames = proto.command_frames(sample, q)
        assert len(frames) == 3
        got = {}
        for f in frames:
            sig = db.decode_message(f.arbitration_id, f.data, decode_choices=False)
            assert sig["COUNTER"] == sample % 16 and sig["MODE"] == D.MODE_TRACK
            assert D.check_crc(f.arbitration_id, bytes(f.data))
            got.update(sig)
        decoded = np.array([got[f"Q{j + 1}"] for j in range(6)])
        assert np.max(np.abs(decoded - q)) <= 0.5e-6 + 1e-12


def test_cantools_encoded_feedback_decodes_with_our_codec(db):
    rng = np.random.default_rng(1234)
    proto = D.DbcProtocol(5)
    proto._fb_counter.clear()
    q = rng.uniform(-3, 3, 6)
    q[5] = 0.0                                       # axis 6 does not exist: padding
    events = []
    for k in range(3):
        msg = db.get_message_by_frame_id(D.JOINT_FB + k)
        sig = {f"Q{2 * k + 1}_ACT": q[2 * k], f"Q{2 * k + 2}_ACT": q[2 * k + 1],
               "COUNTER": 7, "ACK": 3, "CRC": 0}
        data = bytearray(msg.encode(sig))
        data[7] = D.crc8(bytes((msg.frame_id & 0xFF, msg.frame_id >> 8)) + bytes(data[:7]))
        import can
        events += proto.decode(can.Message(arbitration_id=msg.frame_id, data=bytes(data),
                                           is_extended_id=False, timestamp=1.0))
    assert len(events) == 1 and isinstance(events[0], Feedback)
    assert events[0].ack == 3
    assert np.max(np.abs(events[0].values - q[:5])) <= 0.5e-6 + 1e-12


def test_pose_commands_decode_with_cantools(db):
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(1234)
    proto = D.DbcProtocol(6, space="pose")
    for sample in range(20):
        p = rng.uniform(-2, 2, 3)
        quat = Rotation.random(random_state=int(rng.integers(1 << 31))).as_quat()
        frames = proto.command_frames(sample, np.r_[p, quat])
        got = {}
        for f in frames:
            got.update(db.decode_message(f.arbitration_id, f.data, decode_choices=False))
        assert np.max(np.abs(np.array([got["X"], got["Y"], got["Z"]]) - p)) <= 0.5e-6 + 1e-12
        rest = np.array([got["QA"], got["QB"], got["QC"]])
        big = np.sqrt(max(0.0, 1 - rest @ rest))
        q = np.insert(rest, got["QDROP"], big)
        assert got["QDROP"] == int(np.argmax(np.abs(quat))) and got["MODE"] == D.MODE_TRACK
        # The same rotation (q and -q are equal): angle between them ~ quantisation only.
        dot = abs(float(np.dot(q, quat)))
        assert 2 * np.arccos(min(1.0, dot)) < 2e-6


def test_a_flipped_bit_fails_the_crc():
    rng = np.random.default_rng(1234)
    proto = D.DbcProtocol(2)
    f = proto.command_frames(3, np.array([0.5, -0.25]))[0]
    for _ in range(50):
        data = bytearray(f.data)
        bit = int(rng.integers(0, 64))
        data[bit // 8] ^= 1 << (bit % 8)
        assert not D.check_crc(f.arbitration_id, bytes(data))
    assert not D.check_crc(f.arbitration_id + 1, bytes(f.data))   # wrong identifier


def test_stop_status_and_control_decode_with_cantools(db):
    import can

    proto = D.DbcProtocol(6)
    stop = proto.stop_frames("fault")[0]
    sig = db.decode_message(stop.arbitration_id, stop.data)
    assert sig["REASON"] == "FAULT" and D.check_crc(stop.arbitration_id, bytes(stop.data))
    ctl = proto.resume_frames()[1]
    sig = db.decode_message(ctl.arbitration_id, ctl.data)
    assert sig["COMMAND"] == "ENABLE" and sig["N_AXES"] == 6
    payload = bytes((D.STATES.index("FAULT"), D.FAULTS.index("LIMIT"), 2, 9))
    data = D.pack_bytes(D.STATUS, payload, 5)
    sig = db.decode_message(D.STATUS, data)
    assert (sig["STATE"], sig["FAULT"], sig["FAULT_AXIS"], sig["BOOT_ID"], sig["COUNTER"]) == \
        ("FAULT", "LIMIT", 2, 9, 5)
    ev = proto.decode(can.Message(arbitration_id=D.STATUS, data=data, is_extended_id=False))
    assert isinstance(ev[0], Status) and ev[0].fault == "LIMIT" and ev[0].axis == 2


def test_feedback_counter_gap_and_repeat_are_e2e_faults():
    import can

    proto = D.DbcProtocol(2)

    def fb(counter):
        data = D.pack_pair(D.JOINT_FB, 10, -10, counter, 1)
        return can.Message(arbitration_id=D.JOINT_FB, data=data, is_extended_id=False)

    assert isinstance(proto.decode(fb(4))[0], Feedback)
    assert isinstance(proto.decode(fb(5))[0], Feedback)
    rep = proto.decode(fb(5))
    assert isinstance(rep[0], ProtocolFault) and "repeated" in rep[0].detail
    gap = proto.decode(fb(8))
    assert isinstance(gap[0], ProtocolFault) and "lost" in gap[0].detail


def test_registry_loads_lazily_and_rejects_unknown_names():
    assert get_protocol("dbc") is D.DbcProtocol
    with pytest.raises(HardwareInitError):
        get_protocol("profibus")
    with pytest.raises(ValueError):
        D.DbcProtocol(10)
    with pytest.raises(ValueError):
        D.pack_pair(D.JOINT_CMD, 1 << 23, 0, 0, 0)


def test_buffer_depth_up_to_127_round_trips_through_cantools(db):
    for k in (1, 50, D.MAX_BUFFER):
        sig = db.decode_message(D.HOST_CONTROL, D.DbcProtocol(9, buffer_depth=k)._control(1).data)
        assert sig["BUFFER_DEPTH"] == k
    assert D.MAX_BUFFER == 127
    with pytest.raises(ValueError, match="buffer depth"):
        D.DbcProtocol(9, buffer_depth=128)
