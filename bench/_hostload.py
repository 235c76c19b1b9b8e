"""What the busy-host benches share: CPU-bound background processes, the steal counter,
the rows written as JSON.

Imported by ``bench/bench_host_jitter.py`` and ``bench/bench_stream_busy.py`` (run as
scripts, so ``bench/`` is on ``sys.path``).
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import time

from sewtwin.fileio import atomic_write


def steal_ticks() -> int:
    """The steal counter of /proc/stat (USER_HZ ticks, all CPUs; 0 where unavailable)."""
    try:
        with open("/proc/stat") as f:
            return int(f.readline().split()[8])
    except (OSError, IndexError, ValueError):
        return 0


@contextlib.contextmanager
def cpu_hogs(n: int, settle_s: float = 0.5):
    """``n`` CPU-bound Python processes for the body (killed after it, even on error);
    ``settle_s`` seconds are given them to start before the body runs."""
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        time.sleep(settle_s)
        yield hogs
    finally:
        for h in hogs:
            h.kill()
            h.wait()


def write_rows(path, rows: list) -> None:
    """Every row as JSON to ``path`` (whole or absent); nothing when ``path`` is None."""
    if path:
        with atomic_write(path) as f:
            json.dump(rows, f, indent=1)
