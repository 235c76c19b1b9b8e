"""Clocks for the streamer and the mock controllers: the real one, and one a test controls.

:class:`RealClock` is wall time: ``now()`` is ``time.perf_counter()``, ``sleep_until`` sleeps
to the deadline (by default it never spins: a spin costs CPU -- 80 % of one at 1 kHz -- on a
host that also runs the twin, a camera and a GUI; see :func:`tune_thread` for the timer slack
and scheduler slice that make sleeping precise, and ``bench/bench_host_jitter.py`` for how
the two compare on a given host). :class:`SimClock` is simulated time: ``sleep_until``
advances it in small steps and, at each step, lets every registered participant (a mock
controller's ``poll``) run synchronously. With a SimClock the whole exchange -- streamer,
virtual bus, mock -- is deterministic and independent of how busy the machine is, so the
protocol logic (watchdogs, fault detection within N periods, ramps, resume) is tested on time
the test controls. Timing itself belongs in ``bench/``.
"""

from __future__ import annotations

import ctypes
import os
import platform
import struct
import time
from typing import Callable

__all__ = ["Clock", "RealClock", "SimClock", "tune_thread", "SLICE_NS", "TIMER_SLACK_NS"]

#: Timer slack asked for the hot loop's thread (PR_SET_TIMERSLACK; the default is 50 us).
TIMER_SLACK_NS = 1
#: Scheduler slice asked for the hot loop's thread (EEVDF custom slice, sched_setattr's
#: sched_runtime for SCHED_OTHER; 0: leave the default). See docs/drivers.md for the figures
#: behind the choice.
SLICE_NS = 100_000
_PR_SET_TIMERSLACK = 29
#: sched_setattr's system call number per machine (absent: not attempted).
_SCHED_SETATTR = {"x86_64": 314, "aarch64": 274, "riscv64": 274, "armv7l": 380, "i686": 351}


def _libc():
    return ctypes.CDLL(None, use_errno=True)


def tune_thread(slack_ns: int = TIMER_SLACK_NS, slice_ns: int = SLICE_NS) -> str:
    """Make the calling thread's sleeps wake on time, without privileges; what was done.

    Lowers its timer slack to ``slack_ns`` (``prctl(PR_SET_TIMERSLACK)``: the kernel may
    otherwise defer a sleeping thread's wake-up by 50 us to batch timers) and asks the EEVDF
    scheduler (Linux 6.6+; custom slices 6.12+) for a ``slice_ns`` slice (``sched_setattr``
    with SCHED_OTHER and ``sched_runtime``): a short slice gives a waking task an earlier
    virtual deadline, so it preempts a CPU-bound task sooner. Neither needs a capability;
    where one is not supported (another OS, an older kernel) it is skipped and the returned
    phrase says so. Both act on the calling thread only.

    Parameters
    ----------
    slack_ns : int, ns
        Timer slack (0 or less: leave it).
    slice_ns : int, ns
        Scheduler slice, 100 us .. 100 ms (0: leave it).

    Returns
    -------
    str
        e.g. ``"timer slack 1 ns, scheduler slice 0.1 ms"`` or with ``(not supported: ...)``.
    """
    parts = []
    if slack_ns > 0:
        try:
            ok = _libc().prctl(_PR_SET_TIMERSLACK, int(slack_ns), 0, 0, 0) == 0
            parts.append(f"timer slack {int(slack_ns)} ns" if ok else
                         f"timer slack default (prctl: {os.strerror(ctypes.get_errno())})")
        except (OSError, AttributeError) as e:
            parts.append(f"timer slack default (not supported: {e})")
    if slice_ns > 0:
        # The kernel clamps a custom slice to 0.1 .. 100 ms: report what it uses.
        parts.append(_set_slice(min(max(int(slice_ns), 100_000), 100_000_000)))
    return ", ".join(parts) or "default timer slack and scheduler slice"


def _set_slice(slice_ns: int) -> str:
    nr = _SCHED_SETATTR.get(platform.machine())
    if nr is None or not hasattr(os, "sched_getscheduler"):
        return f"scheduler slice default (sched_setattr not supported on {platform.machine()})"
    if os.sched_getscheduler(0) != getattr(os, "SCHED_OTHER", 0):
        return "scheduler slice default (not SCHED_OTHER)"
    # struct sched_attr (VER1, 56 bytes): size, policy, flags, nice, priority, runtime,
    # deadline, period, util_min, util_max.
    nice = os.getpriority(os.PRIO_PROCESS, 0)
    attr = ctypes.create_string_buffer(struct.pack("IIQiIQQQII", 56, 0, 0, nice, 0,
                                                   slice_ns, 0, 0, 0, 0))
    try:
        r = _libc().syscall(nr, 0, attr, 0)
    except (OSError, AttributeError) as e:
        return f"scheduler slice default (not supported: {e})"
    if r != 0:
        return f"scheduler slice default (sched_setattr: {os.strerror(ctypes.get_errno())})"
    return f"scheduler slice {slice_ns / 1e6:g} ms"


class Clock:
    """Interface: ``now()`` (s, monotonic), ``wall()`` (s, epoch), ``sleep_until(t)``."""

    simulated = False

    def now(self) -> float:
        raise NotImplementedError

    def wall(self) -> float:
        raise NotImplementedError

    def sleep_until(self, t: float) -> None:
        raise NotImplementedError

    def sleep(self, dt: float) -> None:
        self.sleep_until(self.now() + dt)

    def delivered(self) -> None:
        """Called after frames were sent: a simulated clock lets the peers see them."""


class RealClock(Clock):
    """Wall time; ``sleep_until`` sleeps to the deadline (then spins ``spin_s``, default 0).

    A spin (``time.sleep(0)``, which releases the GIL) can make wake-ups sharper, but costs
    a CPU (80 % of one at 1 kHz with 0.8 ms) and makes the task CPU-bound to the scheduler;
    which wakes sooner on a busy host is measured by ``bench/bench_host_jitter.py``
    (figures in docs/drivers.md).
    """

    def __init__(self, spin_s: float = 0.0) -> None:
        self.spin_s = float(spin_s)

    def now(self) -> float:
        return time.perf_counter()

    def wall(self) -> float:
        return time.time()

    def sleep_until(self, t: float) -> None:
        spin = self.spin_s
        while True:
            rem = t - time.perf_counter()
            if rem <= 0:
                return
            time.sleep(rem - spin if rem > spin else 0)


class SimClock(Clock):
    """Simulated time, advanced only by ``sleep_until``; participants run at every step.

    Parameters
    ----------
    step : float, s
        Largest time step (participants see time advance at least this finely).
    start : float, s
    """

    simulated = True

    def __init__(self, step: float = 2.5e-4, start: float = 1000.0) -> None:
        self.step = float(step)
        self.t = float(start)
        self._epoch = time.time() - self.t
        self._participants: list[Callable[[float], None]] = []
        self._busy = False

    def add(self, poll: Callable[[float], None]) -> None:
        """Register ``poll(now)``, called at every step (and after every delivery)."""
        self._participants.append(poll)

    def remove(self, poll: Callable[[float], None]) -> None:
        if poll in self._participants:
            self._participants.remove(poll)

    def now(self) -> float:
        return self.t

    def wall(self) -> float:
        return self._epoch + self.t

    def _run(self) -> None:
        if self._busy:                 # a participant's own send does not recurse
            return
        self._busy = True
        try:
            for p in list(self._participants):
                p(self.t)
        finally:
            self._busy = False

    def delivered(self) -> None:
        self._run()

    def sleep_until(self, t: float) -> None:
        while self.t < t:
            self.t = min(t, self.t + self.step)
            self._run()
        if not self._participants:
            return
        self._run()
