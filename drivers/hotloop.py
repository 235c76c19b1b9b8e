"""The hot loop in a process of its own: the streamer, away from the UI, the twin and the disk.

:func:`start` spawns a child process that opens the bus itself, builds the
:class:`sewtwin.drivers.streamer.Streamer` and runs the plan (and a resume, if asked); where
permitted it runs under SCHED_FIFO (``realtime``) with its memory locked (``mlockall``), and
it never writes a file. What the parent needs comes back through pipes:

- every frame, sent and received, as a packed record (:data:`RECORD`: timestamp, identifier,
  flags, length, data) on the *log pipe*, written **before** the frame is sent; the parent's
  thread writes them with python-can's log writers (:class:`sewtwin.drivers.framelog.FrameLog`).
  The pipe is non-blocking: a parent that stops reading (or dies) fills it and the child
  stops the stream (fault ``log-error``) instead of sending unlogged frames;
- progress, feedback sets (for the shadow twin) and warnings on the *UI pipe*, dropped when
  the parent is slow (they are not safety relevant);
- the results (and a mock's record) once, pickled, on the result pipe.

The parent asks for a controlled stop through a shared value (the signal's number); the child ignores
SIGINT, SIGTERM and SIGHUP itself, so a Ctrl-C at the terminal reaches only the parent,
which turns it into that request.

Where SCHED_FIFO or mlockall are not permitted (no CAP_SYS_NICE / CAP_IPC_LOCK, RLIMIT_MEMLOCK
too small) the child runs as an ordinary process and the result says so.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import pickle
import struct
import threading
from dataclasses import dataclass, field

import can

# One frame record format for the log pipe and the sewtwin_unix bus.
from sewtwin.drivers.unixbus import RECORD, pack_frame, unpack_frames

__all__ = ["HotLoopSpec", "HotLoop", "start", "RECORD", "pack_frame", "unpack_frames"]


class _PipeLog:
    """The streamer's log in the child: records to the log pipe, before each send."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.error: BaseException | None = None
        self.sent = 0
        self.received = 0
        self.unlogged = 0

    def _write(self, rec: bytes) -> None:
        if self.error is not None:
            self.unlogged += 1
            return
        try:
            n = os.write(self.fd, rec)
            if n != len(rec):                        # a partial record: the rest must follow
                self._rest(rec[n:])
        except BlockingIOError:
            self.error = OSError(errno.EAGAIN, "the log writer fell behind (log pipe full)")
            self.unlogged += 1
        except OSError as e:
            self.error = e
            self.unlogged += 1

    def _rest(self, rec: bytes) -> None:
        import select

        while rec:
            select.select([], [self.fd], [], 0.05)
            try:
                rec = rec[os.write(self.fd, rec):]
            except BlockingIOError:
                continue

    def tx(self, msg, timestamp=None) -> None:
        self.sent += 1
        self._write(pack_frame(msg, False, msg.timestamp if timestamp is None else timestamp))

    def rx(self, msg) -> None:
        self.received += 1
        self._write(pack_frame(msg, True, msg.timestamp))


class _UiPipe:
    def __init__(self, fd: int) -> None:
        self.fd = fd

    def put(self, item) -> None:
        data = pickle.dumps(item, protocol=pickle.HIGHEST_PROTOCOL)
        try:
            os.write(self.fd, struct.pack("<I", len(data)) + data)
        except (BlockingIOError, OSError):
            pass                                   # UI only: dropped when the parent is slow


@dataclass
class HotLoopSpec:
    """Everything the child needs (pickled to it).

    Attributes
    ----------
    plan, protocol, limits, config
        As for :class:`sewtwin.drivers.streamer.Streamer`.
    interface, channel, bitrate, fd, data_bitrate
        :func:`sewtwin.drivers.bus.open_bus` arguments (the child opens the bus).
    resume : bool
        Resume after a fault (mock only: the fault is cleared first).
    mock : dict or None
        ``{"kind": "dbc"|"cia402", "kwargs": {...}, "clock": "real"|"sim"}``: a mock
        controller in the child, on the virtual channel.
    faulty : FaultSpec or None
        Wrap the bus in :class:`sewtwin.drivers.mock.FaultyBus`.
    realtime : bool
        Try SCHED_FIFO and mlockall.
    """

    plan: object
    protocol: object
    limits: object
    config: object
    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = None
    fd: bool | None = None
    data_bitrate: int | None = None
    resume: bool = False
    mock: dict | None = None
    faulty: object = None
    realtime: bool = False
    feedback: bool = False
    progress_every: int = 25
    extra: dict = field(default_factory=dict)


def _lock_memory() -> str:
    """mlockall(MCL_CURRENT | MCL_FUTURE) where permitted; what happened, one phrase."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.mlockall(1 | 2) == 0:
            return "memory locked"
        return f"memory not locked ({os.strerror(ctypes.get_errno())})"
    except (OSError, AttributeError) as e:
        return f"memory not locked ({e})"


def _child(spec: HotLoopSpec, log_fd: int, ui_fd: int, result_conn, stop, *parent_fds) -> None:
    import signal

    for fd in parent_fds:                          # the parent's read ends
        os.close(fd)
    if threading.current_thread() is threading.main_thread():
        for sg in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None)):
            if sg is not None:
                signal.signal(sg, signal.SIG_IGN)  # the parent turns signals into `stop`
    os.set_blocking(log_fd, False)
    os.set_blocking(ui_fd, False)
    from sewtwin.drivers.bus import open_bus
    from sewtwin.drivers.clock import RealClock, SimClock, tune_thread
    from sewtwin.drivers.streamer import Streamer

    log = _PipeLog(log_fd)
    ui = _UiPipe(ui_fd)
    out: dict = {"results": [], "error": None, "mock": None, "memory": "", "host_loss": [],
                 "tuning": ""}
    mock = bus = None
    try:
        clock = (SimClock() if spec.mock and spec.mock.get("clock") == "sim"
                 else RealClock(spec.config.spin_s))
        if not isinstance(clock, SimClock):
            # Timer slack and scheduler slice for this thread and every thread started from
            # here (the mock's, the bus's): inherited at thread creation.
            out["tuning"] = tune_thread()
        if spec.realtime:
            out["memory"] = _lock_memory()
            try:                                   # threads started from here inherit it
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
            except (AttributeError, PermissionError, OSError):
                pass
        if spec.mock is not None:
            kw = dict(spec.mock["kwargs"], clock=clock)
            if spec.mock["kind"] == "cia402":
                from sewtwin.drivers.mock_cia402 import MockCia402Controller as M
            else:
                from sewtwin.drivers.mock import MockController as M
            mock = M(spec.channel, **kw)
            mock.start()
        bus = open_bus(spec.interface, spec.channel, spec.bitrate, spec.fd, spec.data_bitrate)
        raw = bus
        if spec.faulty is not None:
            from sewtwin.drivers.mock import FaultyBus

            bus = FaultyBus(bus, spec.faulty, spec.extra["command_ids"])
        st = Streamer(bus, spec.protocol, spec.limits, spec.config, log, clock=clock)
        st.warning_sink = lambda line: ui.put(("warning", line))
        if spec.feedback:
            st.feedback_sink = lambda seq, a, c, p: ui.put(("feedback", seq, a, c, p))

        def progress(idx, total, late):
            ui.put(("progress", idx, total, late))

        # The parent's stop request, looked at every period.
        st.stop_source = lambda: (signal.Signals(stop.value).name if stop.value else None)
        res = st.run(spec.plan, progress=progress)
        out["results"].append(res)
        if not res.completed and spec.resume and mock is not None and res.fault_kind != "user":
            mock.clear_fault()
            st.bus = raw
            ui.put(("resume", res.last_acked))
            out["results"].append(st.resume(spec.plan, res, progress=progress))
        out["host_loss"] = list(getattr(spec.protocol, "host_loss_setup", []) or [])
        out["warnings"] = list(st.warnings)
    except BaseException as e:                     # reported by the parent as one line
        out["error"] = e
    finally:
        if bus is not None:
            bus.shutdown()
        if mock is not None:
            mock.close()
            out["mock"] = {"received": mock.received, "events": mock.events,
                           "applied_at": list(getattr(mock, "applied_at", []))}
        out["log_error"] = None if log.error is None else repr(log.error)
        out["unlogged"] = log.unlogged
        try:
            result_conn.send(out)
        except Exception as e:                     # an unpicklable error: send its text
            out["error"] = RuntimeError(f"{e.__class__.__name__}: {e}")
            result_conn.send({k: v for k, v in out.items() if k != "results"} |
                             {"results": []})
        os.close(log_fd)
        os.close(ui_fd)


class HotLoop:
    """The parent's handle: readers of the two pipes, the stop request, the result."""

    def __init__(self, proc, log_r: int, ui_r: int, result_conn, stop, on_frame,
                 on_ui) -> None:
        self.proc = proc
        self.result_conn = result_conn
        self.stop = stop
        self._threads = [threading.Thread(target=self._read_log, args=(log_r, on_frame),
                                          daemon=True),
                         threading.Thread(target=self._read_ui, args=(ui_r, on_ui),
                                          daemon=True)]
        for t in self._threads:
            t.start()

    @staticmethod
    def _drain(fd: int, consume) -> None:
        """Read a pipe to its end; ``consume(buf)`` takes the whole records off the front."""
        buf = bytearray()
        while True:
            chunk = os.read(fd, 1 << 16)
            if not chunk:
                break
            buf += chunk
            consume(buf)
        os.close(fd)

    @classmethod
    def _read_log(cls, fd: int, on_frame) -> None:
        def consume(buf):
            for m in unpack_frames(buf):
                on_frame(m)
        cls._drain(fd, consume)

    @classmethod
    def _read_ui(cls, fd: int, on_ui) -> None:
        def consume(buf):
            # length-prefixed pickles from the child (it is our own forked process)
            while len(buf) >= 4:
                (n,) = struct.unpack_from("<I", buf)
                if len(buf) < 4 + n:
                    break
                item = pickle.loads(bytes(buf[4:4 + n]))
                del buf[:4 + n]
                on_ui(item)
        cls._drain(fd, consume)

    def request_stop(self, signum: int) -> None:
        """Ask the child for a controlled stop (``signum``: the signal that asked)."""
        self.stop.value = int(signum)

    def wait(self) -> dict:
        """The child's result (after it ended and both pipes are read to the end)."""
        out = self.result_conn.recv()
        self.proc.join()
        for t in self._threads:
            t.join()
        return out


class _Box:
    """In-process stand-in for the result pipe and the shared stop value."""

    def __init__(self) -> None:
        self.value = 0
        self._item = None
        self._ready = threading.Event()

    def send(self, item) -> None:
        self._item = item
        self._ready.set()

    def recv(self):
        self._ready.wait()
        return self._item


def start(spec: HotLoopSpec, on_frame, on_ui, inline: bool = False) -> HotLoop:
    """Start the hot loop for ``spec``; ``on_frame(msg)`` gets every frame (log),
    ``on_ui(item)`` every UI item, both from reader threads of the parent.

    ``inline`` runs it in a thread of this process instead (python-can's virtual interface
    exists only inside one process, so a stream to other virtual-bus users of this process
    must stay here); the pipes and the stop request work the same.
    """
    import multiprocessing as mp

    if inline:
        log_r, log_w = os.pipe()
        ui_r, ui_w = os.pipe()
        box = _Box()
        th = threading.Thread(target=_child, args=(spec, log_w, ui_w, box, box),
                              name="sewtwin-hotloop", daemon=True)
        th.start()
        return HotLoop(th, log_r, ui_r, box, box, on_frame, on_ui)

    # fork: the child inherits the pipes and the prepared plan as they are (nothing to
    # pickle); it is started before the parent starts its own threads.
    ctx = mp.get_context("fork")
    log_r, log_w = os.pipe()
    ui_r, ui_w = os.pipe()
    try:
        import fcntl

        fcntl.fcntl(log_w, 1031, 1 << 20)          # F_SETPIPE_SZ: 1 MiB, about 2 s at 1 kHz
    except (ImportError, OSError):
        pass
    parent_conn, child_conn = ctx.Pipe(duplex=False)
    stop = ctx.Value("i", 0)                        # 0, or the number of the stop signal
    proc = ctx.Process(target=_child, args=(spec, log_w, ui_w, child_conn, stop, log_r, ui_r),
                       name="sewtwin-hotloop", daemon=True)
    proc.start()
    os.close(log_w)
    os.close(ui_w)
    child_conn.close()
    return HotLoop(proc, log_r, ui_r, parent_conn, stop, on_frame, on_ui)
