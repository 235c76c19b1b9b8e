"""Every frame sent and received, written by python-can's own log writers.

:class:`FrameLog` hands frames to a writer thread through a queue, so the 1 kHz loop never
waits on the disk. The format follows the file name as in ``can.Logger``: ``.log`` (candump,
``T``/``R`` marks the direction), ``.blf``, ``.asc``, ``.csv``, ... and ``can.LogReader`` replays it.
"""

from __future__ import annotations

import copy
import queue
import threading
import time
from pathlib import Path

import can

__all__ = ["FrameLog"]


class FrameLog:
    """A thread-backed python-can log writer.

    Parameters
    ----------
    path : str or path-like
        Output file; its suffix picks the format (``.log``, ``.blf``, ``.asc``, ...).
    channel : str
        Channel name written for every frame (candump needs one; ``.blf``/``.asc`` use 1).
    """

    def __init__(self, path, channel: str = "can0") -> None:
        self.path = Path(path)
        # Binary/ASCII vector formats number their channels; candump and CSV keep the name.
        self.channel = 1 if self.path.suffix.lower() in (".blf", ".asc") else channel
        self.error: BaseException | None = None
        try:
            self._writer = can.Logger(str(self.path))
        except (ValueError, OSError) as e:
            from sewtwin.errors import ConfigError
            raise ConfigError(f"cannot write a CAN log here: {e}", file=self.path) from e
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self.sent = 0
        self.received = 0
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="sewtwin-framelog", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            msg = self._q.get()
            if msg is None:
                break
            if self.error is None:
                try:
                    self._writer.on_message_received(msg)
                except Exception as e:      # reported by close(): a log must not go quiet
                    self.error = e

    @property
    def pending(self) -> int:
        """Frames handed over but not yet written."""
        return self._q.qsize()

    def tx(self, msg: can.Message, timestamp: float | None = None) -> None:
        """Log a frame this side sent (``timestamp`` in s, ``time.time()`` base)."""
        m = copy.copy(msg)
        m.timestamp = time.time() if timestamp is None else timestamp
        m.is_rx = False
        m.channel = self.channel
        self.sent += 1
        self._q.put(m)

    def rx(self, msg: can.Message) -> None:
        """Log a frame this side received."""
        m = copy.copy(msg)
        m.is_rx = True
        m.channel = self.channel
        self.received += 1
        self._q.put(m)

    def close(self) -> None:
        """Flush and close the file (safe to call twice)."""
        if self._closed:
            return
        self._closed = True
        self._q.put(None)
        self._thread.join()
        self._writer.stop()
        if self.error is not None:
            from sewtwin.errors import HardwareOperationError
            raise HardwareOperationError(f"CAN log incomplete: writing failed "
                                         f"({self.error.__class__.__name__}: {self.error})",
                                         file=self.path) from self.error

    def __enter__(self) -> "FrameLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
