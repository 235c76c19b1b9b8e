"""Synthetic trajectories for tests, benchmarks and mock demos (no planner needed), and the
small pieces the streaming tests share."""

from __future__ import annotations

import numpy as np

from sewtwin.trajectory import Trajectory

__all__ = ["sine_trajectory", "HostCrash", "crash_at", "stream_to_mock"]


def sine_trajectory(duration: float = 2.0, n_axes: int = 6, amplitude: float = 0.15,
                    T: float = 0.1, offset=None) -> Trajectory:
    """Smooth joint motion that starts and ends at rest, sampled at ``T``.

    ``q_j(t) = offset_j + amplitude * sin(pi f t + j) * sin^2(pi t / duration)``... shaped so
    that velocity and acceleration vanish at both ends.

    Parameters
    ----------
    duration : float, s
    n_axes : int
    amplitude : float, rad
    T : float, s
        Sampling period of the trajectory (the planner's 0.1 s).
    offset : (n_axes,) array, optional, rad

    Returns
    -------
    Trajectory
        With ``joints`` (n, n_axes); needle poses are a matching smooth line (world frame).
    """
    t = np.arange(0.0, duration + 1e-9, T)
    if t[-1] < duration - 1e-9:
        t = np.append(t, duration)
    env = np.sin(np.pi * t / duration) ** 2
    phase = np.arange(n_axes)
    q = amplitude * np.sin(np.pi * t[:, None] / duration * 2 + phase) * env[:, None]
    if offset is not None:
        q = q + np.asarray(offset, dtype=float)
    n = len(t)
    p = np.column_stack([0.5 + 0.05 * env * np.sin(2 * np.pi * t / duration),
                         0.1 * env, 0.3 + 0.02 * env])
    ang = 0.2 * env
    qw = np.column_stack([np.zeros(n), np.sin(ang / 2), np.zeros(n), np.cos(ang / 2)])
    return Trajectory(t=t, u=t / duration, segment=np.array(["sine"] * n), sewing=np.ones(n, bool),
                      p_pbase=p, p_world=p, q_world=qw, theta=np.zeros((n, 2)),
                      feed=np.full(n, 0.01), needle_rate=np.full(n, 300.0), joints=q)


class HostCrash(Exception):
    """The host process dying mid-stream (raised by :func:`crash_at`'s callback)."""


def crash_at(index: int):
    """A ``progress`` callback for :meth:`Streamer.run` that raises :class:`HostCrash` once
    plan sample ``index`` was sent: the host falls silent without a stop."""
    def progress(idx, total, late):
        if idx >= index:
            raise HostCrash
    return progress


def stream_to_mock(streamer, plan, mock, bus, log=None):
    """Start ``mock``, run ``plan`` on ``streamer``; close ``log``, ``mock`` and ``bus``
    whatever happens. The :class:`StreamResult`."""
    mock.start()
    try:
        return streamer.run(plan)
    finally:
        if log is not None:
            log.close()
        mock.close()
        bus.shutdown()
