"""A python-can bus between processes of one machine, over AF_UNIX stream sockets.

python-can's ``virtual`` interface joins buses inside one process only. This interface,
``sewtwin_unix``, joins them across processes of the same host, and nothing else: Unix-domain
sockets have no network address, so a frame cannot leave the machine. It is
what the busy-host bench and the cross-process tests use to put the controller in a process
of its own, as a real controller is::

    bus = can.Bus(interface="sewtwin_unix", channel="cell")     # any number of processes
    python -m sewtwin.drivers.mockserve --interface sewtwin_unix --channel cell
    sewtwin stream --interface sewtwin_unix --channel cell

Semantics (those of python-can's virtual bus):

- every bus opened on the same ``channel`` receives every frame the others send, in the
  order each sender sent them; a bus does not receive its own frames unless
  ``receive_own_messages``;
- ``msg.timestamp`` of a received frame is the time (``time.time()``) the *sender* handed it
  to ``send`` -- the moment it would be on the wire of a real bus, whose receivers all see it
  at that instant -- not the time the receiving process got round to reading it, so a receiver
  that was not scheduled for a while still sees when each frame went out (as a CAN
  interface's hardware receive timestamp would show);
- CAN FD frames (up to 64 bytes, ``bitrate_switch``, ``error_state_indicator``) need
  ``fd=True``; sending one on a classic bus, or more than 8 bytes without FD, raises
  :class:`can.CanOperationError`, as a classic CAN controller cannot send it;
- no arbitration, no bit timing: the bus load is what the sender's bus-load check says.

Mechanics: ``channel`` names a rendezvous directory (an absolute path, or a name under
``$XDG_RUNTIME_DIR`` or the temporary directory: ``sewtwin-unix-<uid>/<name>``). Each bus
listens on a socket file of its own there and connects to every socket already present, so the
buses form a full mesh of stream connections (no relay process that could stall in between).
Stream sockets, not datagrams: a Unix datagram socket queues only ``net.unix.max_dgram_qlen``
(10 here) datagrams before the sender blocks, while a stream connection buffers up to the
socket buffer (4 MiB asked: ~10 000 frames, seconds of traffic) for a peer that is not
scheduled for a while. Each frame is one record (:data:`RECORD` header + data). A peer that
does not read for longer than its buffers hold (or that died) loses frames, counted in
``overruns`` (a CAN receiver's overrun); a peer that closed is dropped. Files of dead buses
(connection refused) are removed by the next bus that finds them.
"""

from __future__ import annotations

import collections
import errno
import itertools
import os
import select
import socket
import struct
import tempfile
import threading
import time
from pathlib import Path

import can
from can import CanOperationError
from can.typechecking import AutoDetectedConfig

__all__ = ["UnixBus", "INTERFACE", "RECORD", "pack_frame", "unpack_frames", "channel_dir"]

#: The python-can interface name (``can.Bus(interface=INTERFACE, channel=...)``).
INTERFACE = "sewtwin_unix"
#: Header of one frame record: timestamp (s, epoch), identifier, flags, data length.
RECORD = struct.Struct("<dIBB")
_RX, _EXT, _FD, _BRS, _ERR, _RTR, _ESI = 1, 2, 4, 8, 16, 32, 64
_BUF = 4 << 20                      # socket buffers asked for (the kernel caps them)
_PENDING_MAX = 4 << 20              # bytes kept per peer beyond the kernel's buffer
_ACCEPT_EVERY = 0.005               # s: how often send() looks for new peers
_counter = itertools.count()


def pack_frame(msg: can.Message, rx: bool, timestamp: float) -> bytes:
    """One record for ``msg`` (``rx``: it was received, not sent)."""
    flags = ((_RX if rx else 0) | (_EXT if msg.is_extended_id else 0) |
             (_FD if msg.is_fd else 0) | (_BRS if msg.bitrate_switch else 0) |
             (_ERR if msg.is_error_frame else 0) | (_RTR if msg.is_remote_frame else 0) |
             (_ESI if msg.error_state_indicator else 0))
    data = bytes(msg.data)
    return RECORD.pack(timestamp, msg.arbitration_id, flags, len(data)) + data


def unpack_frames(buf: bytearray, channel=None) -> list[can.Message]:
    """The complete records at the front of ``buf`` as messages (consumed from ``buf``)."""
    out = []
    pos = 0
    size = RECORD.size
    while len(buf) - pos >= size:
        ts, fid, flags, n = RECORD.unpack_from(buf, pos)
        if len(buf) - pos < size + n:
            break
        data = bytes(buf[pos + size: pos + size + n])
        pos += size + n
        out.append(can.Message(timestamp=ts, arbitration_id=fid, data=data,
                               is_extended_id=bool(flags & _EXT), is_fd=bool(flags & _FD),
                               bitrate_switch=bool(flags & _BRS),
                               error_state_indicator=bool(flags & _ESI),
                               is_error_frame=bool(flags & _ERR),
                               is_remote_frame=bool(flags & _RTR), is_rx=bool(flags & _RX),
                               dlc=n if not flags & _RTR else None, channel=channel))
    del buf[:pos]
    return out


def channel_dir(channel) -> Path:
    """The rendezvous directory of ``channel`` (an absolute path, or a name).

    Raises
    ------
    ValueError
        A name with characters other than letters, digits and ``._-``.
    """
    text = str(channel)
    if os.path.isabs(text):
        return Path(text)
    if not text or not all(c.isalnum() or c in "._-" for c in text) or text in (".", ".."):
        raise ValueError(f"Expected a channel name of letters, digits and ._- (or an "
                         f"absolute directory), got {text!r}")
    root = os.environ.get("XDG_RUNTIME_DIR") or tempfile.gettempdir()
    return Path(root) / f"sewtwin-unix-{os.getuid()}" / text


class _Peer:
    __slots__ = ("sock", "rbuf", "wbuf")

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.rbuf = bytearray()
        self.wbuf = bytearray()


def _tune(sock: socket.socket) -> None:
    for opt in (socket.SO_SNDBUF, socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, _BUF)
        except OSError:
            pass
    sock.setblocking(False)


class UnixBus(can.BusABC):
    """python-can bus over Unix-domain sockets between the processes of one machine.

    Parameters
    ----------
    channel : str or path
        Rendezvous name or absolute directory; every bus of the same channel sees the others'
        frames (see the module documentation).
    receive_own_messages : bool
        Also receive the frames this bus sends.
    fd : bool
        CAN FD bus: FD frames may be sent (and classic ones).
    preserve_timestamps : bool
        Send ``msg.timestamp`` as given instead of the time of ``send``.
    """

    def __init__(self, channel="sewtwin", receive_own_messages: bool = False,
                 fd: bool = False, preserve_timestamps: bool = False, can_filters=None,
                 **kwargs) -> None:
        self.channel_info = ""
        self._peers: list[_Peer] = []
        self._listen: socket.socket | None = None
        self._path: Path | None = None
        self._rx: collections.deque = collections.deque()
        self._lock = threading.RLock()
        self.receive_own_messages = bool(receive_own_messages)
        self.fd = bool(fd)
        self.preserve_timestamps = bool(preserve_timestamps)
        self._can_protocol = can.CanProtocol.CAN_FD if self.fd else can.CanProtocol.CAN_20
        #: Frames a peer did not read in time and lost (its buffers were full).
        self.overruns = 0
        self._next_accept = 0.0
        self._open = False
        try:
            self._dir = channel_dir(channel)
            self._dir.mkdir(parents=True, exist_ok=True, mode=0o700)
        except (OSError, ValueError) as e:
            raise can.CanInitializationError(f"sewtwin_unix channel {channel!r}: {e}") from e
        self.channel_id = str(channel)
        self.channel_info = f"sewtwin_unix channel {channel} ({self._dir})"
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)
        self._bind()
        self._connect_all()
        self._open = True

    # ------------------------------------------------------------------ set-up
    def _bind(self) -> None:
        path = self._dir / f"{os.getpid()}-{next(_counter)}.sock"
        if len(os.fsencode(str(path))) >= 107:
            raise can.CanInitializationError(
                f"sewtwin_unix: socket path {path} is longer than a Unix socket address "
                f"allows (107 bytes); use a shorter channel directory")
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            sock.bind(str(path))
            sock.listen(64)
        except OSError as e:
            sock.close()
            raise can.CanInitializationError(f"sewtwin_unix: cannot listen on {path}: {e}") from e
        sock.setblocking(False)
        self._listen, self._path = sock, path

    def _connect_all(self) -> None:
        for other in sorted(self._dir.glob("*.sock")):
            if other == self._path:
                continue
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            sock.settimeout(1.0)
            try:
                sock.connect(str(other))
            except (ConnectionRefusedError, FileNotFoundError):
                sock.close()
                try:                               # a dead bus's file: nobody listens
                    other.unlink()
                except OSError:
                    pass
                continue
            except OSError:
                sock.close()
                continue
            _tune(sock)
            self._peers.append(_Peer(sock))

    def _accept(self) -> None:
        while True:
            try:
                sock, _ = self._listen.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            _tune(sock)
            self._peers.append(_Peer(sock))

    def _drop(self, peer: _Peer) -> None:
        if peer in self._peers:
            self._peers.remove(peer)
        try:
            peer.sock.close()
        except OSError:
            pass

    # ------------------------------------------------------------------ sending
    def _check_open(self) -> None:
        if not self._open:
            raise CanOperationError("Cannot operate on a closed bus")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Hand ``msg`` to every other bus of the channel (never blocks).

        Raises
        ------
        can.CanOperationError
            The bus is closed, or the frame cannot exist on it (an FD frame, or more than
            8 bytes, on a classic bus; more than 64 bytes).
        """
        self._check_open()
        n = len(msg.data)
        if (msg.is_fd or n > 8) and not self.fd:
            raise CanOperationError(f"CAN FD frame ({n} bytes) on a classic CAN bus: open "
                                    f"the bus with fd=True")
        if n > 64:
            raise CanOperationError(f"Expected at most 64 data bytes, got {n}")
        ts = msg.timestamp if self.preserve_timestamps else time.time()
        rec = pack_frame(msg, True, ts)
        with self._lock:
            now = time.perf_counter()
            if now >= self._next_accept:
                self._next_accept = now + _ACCEPT_EVERY
                self._accept()
            for peer in list(self._peers):
                self._write(peer, rec)
            if self.receive_own_messages:
                own = unpack_frames(bytearray(rec), self.channel_id)[0]
                own.is_rx = False
                self._rx.append(own)

    def _write(self, peer: _Peer, rec: bytes) -> None:
        try:
            if peer.wbuf:
                del peer.wbuf[:peer.sock.send(peer.wbuf)]
            if not peer.wbuf:
                k = peer.sock.send(rec)
                if k < len(rec):
                    peer.wbuf += rec[k:]          # a partial record: the rest must follow
                return
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:                            # the peer closed (EPIPE, ECONNRESET)
            self._drop(peer)
            return
        # The kernel's buffer toward this peer is full: keep the record, up to a limit, then
        # the peer loses frames (a CAN receiver's overrun); a record is never cut.
        if len(peer.wbuf) + len(rec) <= _PENDING_MAX:
            peer.wbuf += rec
        else:
            self.overruns += 1

    # ------------------------------------------------------------------ receiving
    def _recv_internal(self, timeout):
        self._check_open()
        end = None if timeout is None else time.perf_counter() + timeout
        while True:
            if self._rx:
                return self._rx.popleft(), False
            with self._lock:
                peers = list(self._peers)
                self._flush(peers)
            rem = None if end is None else max(0.0, end - time.perf_counter())
            socks = [self._listen] + [p.sock for p in peers]
            try:
                ready, _, _ = select.select(socks, [], [], rem)
            except (OSError, ValueError):           # a socket closed under us
                ready = []
            if not ready:
                if end is not None and time.perf_counter() >= end:
                    return None, False
                continue
            with self._lock:
                if self._listen in ready:
                    self._accept()
                for peer in peers:
                    if peer.sock in ready:
                        self._read(peer)

    def _flush(self, peers) -> None:
        for peer in peers:
            if peer.wbuf:
                try:
                    del peer.wbuf[:peer.sock.send(peer.wbuf)]
                except (BlockingIOError, InterruptedError):
                    pass
                except OSError:
                    self._drop(peer)

    def _read(self, peer: _Peer) -> None:
        while True:
            try:
                chunk = peer.sock.recv(1 << 16)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                chunk = b""
            if not chunk:
                self._drop(peer)
                break
            peer.rbuf += chunk
            if len(chunk) < (1 << 16):
                break
        self._rx.extend(unpack_frames(peer.rbuf, self.channel_id))

    # ------------------------------------------------------------------ closing
    def shutdown(self) -> None:
        """Close every connection and remove this bus's socket file (safe to call twice)."""
        if not self._open:
            return
        super().shutdown()
        with self._lock:
            self._open = False
            for peer in list(self._peers):
                self._flush([peer])
                self._drop(peer)
            if self._listen is not None:
                self._listen.close()
            if self._path is not None:
                try:
                    self._path.unlink()
                except OSError:
                    pass

    @property
    def peers(self) -> int:
        """Other buses of the channel this bus is connected to."""
        with self._lock:
            self._accept()
            return len(self._peers)

    @staticmethod
    def _detect_available_configs() -> list[AutoDetectedConfig]:
        root = Path(os.environ.get("XDG_RUNTIME_DIR") or tempfile.gettempdir())
        base = root / f"sewtwin-unix-{os.getuid()}"
        try:
            names = sorted(p.name for p in base.iterdir() if p.is_dir())
        except OSError:
            names = []
        return [{"interface": INTERFACE, "channel": n} for n in names]


def register() -> None:
    """Make ``can.Bus(interface="sewtwin_unix")`` work without the package's entry point
    (an editable install made before it was added)."""
    from can.interfaces import BACKENDS

    BACKENDS.setdefault(INTERFACE, (__name__, "UnixBus"))
