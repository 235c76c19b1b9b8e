"""The ``sewtwin_unix`` python-can interface: a loopback bus between processes (AF_UNIX).

Semantics against python-can's virtual bus (delivery to every other bus of the channel, in
order, not to oneself), sender timestamps, CAN FD rules, clean-up of socket files, and one
frame exchange with a bus in another process. No timing is asserted: every wait is a
generous timeout (10 s) on an event that must happen.
"""

import os
import shutil
import subprocess
import sys
import tempfile
import time

import can
import pytest

import sewtwin.drivers.bus  # noqa: F401  (registers the interface)
from sewtwin.drivers.unixbus import INTERFACE, UnixBus, channel_dir, pack_frame, unpack_frames


@pytest.fixture
def chan():
    # A short absolute directory: a Unix socket address holds at most 107 bytes.
    d = tempfile.mkdtemp(prefix="swu")
    yield d
    shutil.rmtree(d, ignore_errors=True)


def _recv(bus, timeout=10.0):
    m = bus.recv(timeout)
    assert m is not None, "frame not delivered within 10 s"
    return m


def test_every_other_bus_receives_in_order_and_not_its_own(chan):
    with can.Bus(interface=INTERFACE, channel=chan) as a, \
            can.Bus(interface=INTERFACE, channel=chan) as b, \
            can.Bus(interface=INTERFACE, channel=chan) as c:
        assert isinstance(a, UnixBus)
        sent = [can.Message(arbitration_id=0x100 + k, data=bytes([k] * (k % 9)),
                            is_extended_id=False) for k in range(50)]
        for m in sent:
            a.send(m)
        for rx in (b, c):
            got = [_recv(rx) for _ in sent]
            assert [(m.arbitration_id, bytes(m.data)) for m in got] == \
                   [(m.arbitration_id, bytes(m.data)) for m in sent]
            assert all(m.is_rx and not m.is_fd for m in got)
        assert a.recv(0.05) is None                       # not its own frames
        b.send(can.Message(arbitration_id=0x1ABCDE, data=b"\x01", is_extended_id=True))
        for rx in (a, c):
            m = _recv(rx)
            assert m.is_extended_id and m.arbitration_id == 0x1ABCDE


def test_receive_own_messages_and_sender_timestamp(chan):
    with can.Bus(interface=INTERFACE, channel=chan, receive_own_messages=True) as a, \
            can.Bus(interface=INTERFACE, channel=chan) as b:
        t_before = time.time()
        a.send(can.Message(arbitration_id=0x7, data=b"ab", is_extended_id=False))
        t_after = time.time()
        own, other = _recv(a), _recv(b)
        assert not own.is_rx and other.is_rx
        # The receiver sees when the frame went out, not when it read it.
        assert own.timestamp == other.timestamp
        assert t_before <= other.timestamp <= t_after


def test_can_fd_frames_need_an_fd_bus(chan):
    with can.Bus(interface=INTERFACE, channel=chan, fd=True) as a, \
            can.Bus(interface=INTERFACE, channel=chan, fd=True) as b, \
            can.Bus(interface=INTERFACE, channel=chan) as classic:
        payload = bytes(range(64))
        a.send(can.Message(arbitration_id=0x104, data=payload, is_fd=True, bitrate_switch=True,
                           is_extended_id=False))
        m = _recv(b)
        assert m.is_fd and m.bitrate_switch and bytes(m.data) == payload and m.dlc == 64
        with pytest.raises(can.CanOperationError, match="classic"):
            classic.send(can.Message(arbitration_id=1, data=bytes(12), is_fd=True))
        with pytest.raises(can.CanOperationError, match="classic"):
            classic.send(can.Message(arbitration_id=1, data=bytes(8), is_fd=True))
        with pytest.raises(can.CanOperationError, match="64"):
            a.send(can.Message(arbitration_id=1, data=bytes(65), is_fd=True))


def test_socket_files_are_removed_and_stale_ones_cleaned(chan):
    a = can.Bus(interface=INTERFACE, channel=chan)
    assert len(os.listdir(chan)) == 1
    a.shutdown()
    a.shutdown()                                          # twice is fine
    assert os.listdir(chan) == []
    with pytest.raises(can.CanOperationError):
        a.send(can.Message(arbitration_id=1, data=b""))
    # A file nobody listens on (a bus that died): the next bus removes it.
    import socket

    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(os.path.join(chan, "999999-0.sock"))
    s.close()
    with can.Bus(interface=INTERFACE, channel=chan) as b:
        assert os.listdir(chan) == [os.path.basename(str(b._path))]
        assert b.peers == 0


def test_channel_names_and_record_round_trip(tmp_path):
    assert str(channel_dir("/abs/dir")) == "/abs/dir"
    assert channel_dir("cell").name == "cell"
    for bad in ("", "a/b", "..", "x y"):
        with pytest.raises(ValueError):
            channel_dir(bad)
    with pytest.raises(can.CanInitializationError):
        can.Bus(interface=INTERFACE, channel="a b")
    msgs = [can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False),
            can.Message(arbitration_id=0x1FFFFFFF, data=bytes(48), is_fd=True,
                        bitrate_switch=True, error_state_indicator=True)]
    buf = bytearray(b"".join(pack_frame(m, False, 12.5) for m in msgs))
    tail = pack_frame(msgs[0], True, 1.0)
    buf += tail[:5]                                        # an incomplete record stays
    out = unpack_frames(buf)
    assert len(out) == 2 and bytes(buf) == tail[:5]
    for a, b in zip(msgs, out):
        assert a.equals(b, timestamp_delta=None, check_channel=False, check_direction=False)
        assert b.timestamp == 12.5


_ECHO = r"""
import sys, can
import sewtwin.drivers.bus
bus = can.Bus(interface="sewtwin_unix", channel=sys.argv[1], fd=True)
print("ready", flush=True)
while True:
    m = bus.recv(20.0)
    if m is None or m.arbitration_id == 0x7FF:
        break
    bus.send(can.Message(arbitration_id=m.arbitration_id + 1, data=bytes(m.data)[::-1],
                         is_fd=m.is_fd, is_extended_id=False))
bus.shutdown()
"""


def test_a_bus_in_another_process(chan):
    proc = subprocess.Popen([sys.executable, "-c", _ECHO, chan], stdout=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        with can.Bus(interface=INTERFACE, channel=chan, fd=True) as bus:
            for k in range(200):
                data = bytes((k + i) & 0xFF for i in range(64 if k % 2 else 8))
                bus.send(can.Message(arbitration_id=0x200 + 2 * k, data=data,
                                     is_fd=bool(k % 2), is_extended_id=False))
                m = _recv(bus)
                assert m.arbitration_id == 0x201 + 2 * k and bytes(m.data) == data[::-1]
                assert m.is_fd == bool(k % 2)
            bus.send(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))
        assert proc.wait(20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
