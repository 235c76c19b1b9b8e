"""Clocks for the streamer and the mock controllers: the real one, and one a test controls.

:class:`RealClock` is wall time: ``now()`` is ``time.perf_counter()``, ``sleep_until`` sleeps
and then spins for the last ``spin_s``. :class:`SimClock` is simulated time: ``sleep_until``
advances it in small steps and, at each step, lets every registered participant (a mock
controller's ``poll``) run synchronously. With a SimClock the whole exchange -- streamer,
virtual bus, mock -- is deterministic and independent of how busy the machine is, so the
protocol logic (watchdogs, fault detection within N periods, ramps, resume) is tested on time
the test controls. Timing itself belongs in ``bench/``.
"""

from __future__ import annotations

import time
from typing import Callable

__all__ = ["Clock", "RealClock", "SimClock"]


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
    """Wall time; ``sleep_until`` sleeps, then spins for the last ``spin_s`` seconds.

    The spin calls ``time.sleep(0)``, which releases the GIL, so threads of the same process
    keep running.
    """

    def __init__(self, spin_s: float = 0.0008) -> None:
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
