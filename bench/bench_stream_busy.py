"""Streaming on a busy host: completion rate and the gaps the controller sees, beside
python-can's send_periodic, with 0 and with N CPU-bound background processes.

Each configuration runs ``--streams`` streams of a ``--seconds`` smooth motion through the hot
loop in its own process (:mod:`sewtwin.drivers.hotloop`, as ``sewtwin stream`` runs it), to
the mock controller in that same child process: the dbc controller playing from its buffer
(``--buffer``), or the CiA 402 drives applying each SYNC. The controller-side gap is the
time between consecutive command sets as the controller applied them (dbc: its play-out
ticks; cia402: SYNCs). In the same run python-can's ``bus.send_periodic`` sends the same
frame set for the same time to a listener in another thread; its gaps are the baseline.

Configurations (bus loads at 1 Mbit/s): six axes at 250 Hz (dbc buffered, cia402), six axes
at 1 kHz (dbc, feedback every 2nd command, no buffer: the buffered layout does not fit
classic CAN at 1 kHz), nine axes (the hat bus file) at 250 Hz (dbc buffered, cia402) and at
500 Hz (dbc, no buffer: the highest rate nine axes fit classic CAN).

Run: ``python bench/bench_stream_busy.py [--streams 10] [--seconds 3] [--background 0 2]``.
Timing figures depend on the machine and its load: the script prints the load average.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time

import can
import numpy as np

from sewtwin.drivers.busfile import default_bus
from sewtwin.drivers.hotloop import HotLoopSpec, start
from sewtwin.drivers.protocols.cia402 import Cia402Protocol
from sewtwin.drivers.protocols.dbc import DbcProtocol
from sewtwin.drivers.safety import JointLimits
from sewtwin.drivers.streamer import StreamConfig, Streamer
from sewtwin.drivers.testing import sine_trajectory

CONFIGS = [  # name, protocol, axes, rate, divider, buffer
    ("6 axes 250 Hz dbc buffered", "dbc", 6, 250, 1, 25),
    ("6 axes 250 Hz cia402", "cia402", 6, 250, 1, 0),
    ("6 axes 1 kHz dbc div 2", "dbc", 6, 1000, 2, 0),
    ("9 axes 250 Hz dbc buffered", "dbc", 9, 250, 1, 25),
    ("9 axes 250 Hz cia402", "cia402", 9, 250, 1, 0),
    ("9 axes 500 Hz dbc", "dbc", 9, 500, 1, 0),
]


class _Null:
    state = None

    def send(self, msg, timeout=None):
        raise RuntimeError("planning must not send")

    def recv(self, timeout=None):
        return None

    def shutdown(self):
        pass


def _protocol(kind: str, n: int, buffer: int):
    bus = default_bus().with_protocol(kind)
    axes = list(bus.axes) if n == 9 else None
    if kind == "dbc":
        return DbcProtocol(n, axes=axes, buffer_depth=buffer)
    return Cia402Protocol(n, axes=axes)


def _gaps(ts) -> np.ndarray:
    t = np.asarray(ts, dtype=float)
    return np.diff(t) if len(t) > 1 else np.zeros(0)


def run_streams(name, kind, n, rate, divider, buffer, streams, seconds, channel_base,
                realtime=False):
    """(completed count, controller gaps (s) of all streams, reasons of the failures)."""
    proto = _protocol(kind, n, buffer)
    limits = JointLimits(np.full(n, -1e8), np.full(n, 1e8), np.full(n, 200.0), np.full(n, 2e4))
    cfg = StreamConfig(rate_hz=rate, feedback_divider=divider, max_bus_load=0.70,
                       realtime=realtime)
    planner = Streamer(_Null(), proto, limits, cfg)
    plan = planner.prepare(sine_trajectory(seconds, n_axes=6, amplitude=0.03))
    done, gaps, reasons = 0, [], []
    for k in range(streams):
        channel = f"{channel_base}-{k}"
        mock = {"kind": kind, "clock": "real",
                "kwargs": dict(n_axes=n, initial=proto.to_device(plan.values[0]),
                               limits=limits, rate_hz=rate, feedback_divider=divider)}
        if kind == "cia402":
            mock["kwargs"].update(counts_per_rad=proto.counts, node_ids=proto.node_ids)
        spec = HotLoopSpec(plan, proto, limits, cfg, "virtual", channel, mock=mock,
                           realtime=realtime)
        hot = start(spec, lambda m: None, lambda item: None)
        out = hot.wait()
        if out["error"] is not None:
            reasons.append(f"{out['error'].__class__.__name__}: {out['error']}")
            continue
        res = out["results"][0]
        if res.completed:
            done += 1
        else:
            reasons.append(res.reason)
        at = out["mock"]["applied_at"]
        gaps.append(_gaps(at[5:-5]))
    return done, np.concatenate(gaps) if gaps else np.zeros(0), reasons, plan


def send_periodic_gaps(kind, n, rate, seconds):
    """Gaps (s) of python-can's send_periodic for the same command frame set (listener)."""
    proto = _protocol(kind, n, 0)
    frames = proto.command_frames(0, np.zeros(proto.capabilities.n_values))
    first = frames[0].arbitration_id
    ch = f"busy-periodic-{os.getpid()}"
    stamps = []
    with can.Bus(interface="virtual", channel=ch) as tx, \
            can.Bus(interface="virtual", channel=ch) as rx:
        stop = threading.Event()

        def listen():
            while not stop.is_set():
                m = rx.recv(0.01)
                if m is not None and m.arbitration_id == first:
                    stamps.append(m.timestamp)
        th = threading.Thread(target=listen, daemon=True)
        th.start()
        tasks = [tx.send_periodic(f, 1.0 / rate) for f in frames]
        time.sleep(seconds)
        for t in tasks:
            t.stop()
        stop.set()
        th.join()
    return _gaps(stamps[5:-5])


def _row(g, period) -> str:
    if g.size == 0:
        return "-"
    us = 1e6 * g
    return (f"{np.percentile(us, 50):.0f} / {np.percentile(us, 99):.0f} / {us.max():.0f} us "
            f"(p99 {100 * (np.percentile(g, 99) - period) / period:+.0f} % of the period)")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--streams", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--background", type=int, nargs="+", default=[0, 2])
    ap.add_argument("--only", default=None, help="run the configurations whose name has this")
    ap.add_argument("--realtime", action="store_true",
                    help="the hot loop's process under SCHED_FIFO 50 with memory locked")
    args = ap.parse_args()
    print(f"machine: {os.cpu_count()} cores; load average {os.getloadavg()}"
          f"{'; hot loop SCHED_FIFO 50' if args.realtime else ''}")
    for nbg in args.background:
        hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
                for _ in range(nbg)]
        try:
            time.sleep(0.5)
            print(f"\n## {nbg} CPU-bound background processes (load average "
                  f"{os.getloadavg()[0]:.1f})")
            print("| configuration | completed | controller gap p50 / p99 / max | "
                  "send_periodic p50 / p99 / max |")
            print("| --- | --- | --- | --- |")
            for name, kind, n, rate, div, buf in CONFIGS:
                if args.only and args.only not in name:
                    continue
                done, g, reasons, plan = run_streams(name, kind, n, rate, div, buf,
                                                     args.streams, args.seconds,
                                                     f"busy-{nbg}-{kind}-{n}-{rate}",
                                                     args.realtime)
                sp = send_periodic_gaps(kind, n, rate, args.seconds)
                P = 1.0 / rate
                print(f"| {name} (load {100 * plan.bus_load:.0f} %) | {done}/{args.streams} | "
                      f"{_row(g, P)} | {_row(sp, P)} |", flush=True)
                for r in reasons[:3]:
                    print(f"|   failed: {r} | | | |")
        finally:
            for h in hogs:
                h.kill()
                h.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
