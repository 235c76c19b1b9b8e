"""Keep pybullet's own prints away from the user.

pybullet's C code writes to the process's stdout and stderr file descriptors directly (its
``pybullet build time`` line at import, mesh and URDF warnings while loading), past Python's
``sys.stdout``. :func:`captured_output` points descriptors 1 and 2 at a temporary file for
the duration of a block and hands what was written to the ``sewtwin.sim`` debug log
(``SEWTWIN_DEBUG=1`` shows it); :func:`import_pybullet` imports pybullet inside such a block.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import sys
import tempfile

__all__ = ["captured_output", "import_pybullet", "last_output"]

_log = logging.getLogger("sewtwin.sim")
_last: list[str] = [""]


def _flush_c_stdio() -> None:
    # what C code printf'd may still sit in libc's buffer: flush it into the capture file
    with contextlib.suppress(Exception):
        ctypes.CDLL(None).fflush(None)


@contextlib.contextmanager
def captured_output(what: str = "pybullet"):
    """Send everything written to file descriptors 1 and 2 inside the block to the debug log.

    Parameters
    ----------
    what : str
        Named in the log line.

    Notes
    -----
    Python's own ``sys.stdout``/``sys.stderr`` are flushed first, so nothing printed before
    the block is lost; output printed by Python inside the block is captured too.
    """
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    try:
        saved = [os.dup(1), os.dup(2)]
    except OSError:  # no such descriptors (embedded): nothing to capture
        yield
        return
    with tempfile.TemporaryFile() as tmp:
        try:
            os.dup2(tmp.fileno(), 1)
            os.dup2(tmp.fileno(), 2)
            yield
        finally:
            for stream in (sys.stdout, sys.stderr):
                with contextlib.suppress(Exception):
                    stream.flush()
            _flush_c_stdio()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)
            tmp.seek(0)
            text = tmp.read().decode("utf-8", "replace").strip()
            _last[0] = text
            if text:
                _log.debug("%s printed: %s", what, text)


def last_output() -> str:
    """What the last :func:`captured_output` block captured (for error messages, tests)."""
    return _last[0]


def import_pybullet():
    """``import pybullet`` without its ``pybullet build time`` line on the terminal."""
    if "pybullet" in sys.modules:
        return sys.modules["pybullet"]
    with captured_output("pybullet import"):
        import pybullet
    return pybullet
