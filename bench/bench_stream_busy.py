"""Streaming on a busy host: completion rate and the gaps the controller sees, beside
python-can's send_periodic, with 0 and with N CPU-bound background processes.

Each configuration runs ``--streams`` streams of a ``--seconds`` smooth motion the way
``sewtwin stream`` runs them: the hot loop in a process of its own
(:mod:`sewtwin.drivers.hotloop`), default settings (heartbeat timeout 125 ms, 3 missed
periods in a row, the mock's 5-period command watchdog, the drives' 150 ms host-loss
timeout), to a mock controller in **another process** (``python -m sewtwin.drivers.mockserve``)
on the ``sewtwin_unix`` loopback bus -- a controller stands apart from the host, as a real
one does. What the controller sees:

- dbc buffered: its play-out ticks (the mock's own clock, a Python process on the same busy
  host: a real controller's timer does not jitter so) and its underruns (ticks with an empty
  buffer before the last sample: the host's jitter reaching the machine); buffer 200 ms
  (50 samples at 250 Hz; 127, the most, at 1 kHz: 127 ms), as ``sewtwin stream``'s default; the arrival gaps of the command sets
  (the host's sending, absorbed by the buffer) are printed too;
- cia402: the SYNC gaps on the wire (the sender's timestamp of each SYNC the drives applied:
  what a drive, timestamping in hardware, sees).

In the same run python-can's ``bus.send_periodic`` sends the same command frame set for the
same time on the same bus type to a listener; its gaps (sender timestamps) are the
baseline. Beside each configuration: the load average when it started, and the steal time of
/proc/stat during it (time the hypervisor did not run this machine's vCPUs, in % of the CPU
time of the configuration's wall time; USER_HZ ticks), so stalls caused by the hypervisor
are told apart from those of the design.

Configurations (bus loads at 1 Mbit/s; FD data phase 2 Mbit/s): six axes at 250 Hz (dbc
buffered, cia402) and 1 kHz (dbc buffered, CAN FD: classic CAN cannot carry it), nine axes
(the hat bus file) at 250 Hz (dbc buffered, cia402) and at 1 kHz, the highest rate the
budget allows (dbc buffered, CAN FD; 1 kHz is also ``--rate``'s upper bound).

Run: ``python bench/bench_stream_busy.py [--streams 10] [--seconds 3] [--background 0 2]
[--quick] [--only TEXT] [--realtime] [--json FILE]``. ``--quick``: 2 streams of 1 s each,
to check that the bench works; timing figures depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time

import can
import numpy as np

import sewtwin.drivers.bus  # noqa: F401  (registers sewtwin_unix)
from sewtwin.drivers.busfile import default_bus
from sewtwin.drivers.hotloop import HotLoopSpec, start
from sewtwin.drivers.protocols.cia402 import Cia402Protocol
from sewtwin.drivers.protocols.dbc import DbcProtocol
from sewtwin.drivers.safety import JointLimits
from sewtwin.drivers.streamer import StreamConfig, Streamer
from sewtwin.drivers.testing import sine_trajectory

from _hostload import cpu_hogs, steal_ticks, write_rows

CONFIGS = [  # name, protocol, axes, rate, buffer (samples), CAN FD
    ("6 axes 250 Hz dbc buffered", "dbc", 6, 250, 50, False),
    ("6 axes 250 Hz cia402", "cia402", 6, 250, 0, False),
    ("6 axes 1 kHz dbc buffered FD", "dbc", 6, 1000, 127, True),
    ("9 axes 250 Hz dbc buffered", "dbc", 9, 250, 50, False),
    ("9 axes 250 Hz cia402", "cia402", 9, 250, 0, False),
    ("9 axes 1 kHz dbc buffered FD", "dbc", 9, 1000, 127, True),
]
DATA_BITRATE = 2_000_000
USER_HZ = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


class _Null:
    state = None

    def send(self, msg, timeout=None):
        raise RuntimeError("planning must not send")

    def recv(self, timeout=None):
        return None

    def shutdown(self):
        pass


def _protocol(kind: str, n: int, buffer: int, fd: bool):
    axes = list(default_bus().with_protocol(kind).axes)[:n]
    if kind == "dbc":
        return DbcProtocol(n, axes=axes, buffer_depth=buffer, fd=fd)
    return Cia402Protocol(n, axes=axes)


def _gaps(ts) -> np.ndarray:
    t = np.asarray(ts, dtype=float)
    return np.diff(t) if len(t) > 1 else np.zeros(0)


def _start_controller(kind, n, rate, fd, channel, report, initial):
    cmd = [sys.executable, "-m", "sewtwin.drivers.mockserve", "--interface", "sewtwin_unix",
           "--channel", channel, "--protocol", kind, "--axes", str(n), "--rate", str(rate),
           "--report", report, "--initial", ",".join(f"{v:.9g}" for v in initial)]
    proc = subprocess.Popen(cmd + (["--fd"] if fd else []), stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    if proc.stdout.readline().strip() != "ready":
        proc.kill()
        raise RuntimeError("mock controller did not start")
    return proc


def run_streams(kind, n, rate, buffer, fd, streams, seconds, realtime=False):
    """Completed count, controller gaps, arrival gaps, underruns, failure reasons, plan."""
    proto = _protocol(kind, n, buffer, fd)
    limits = JointLimits(np.full(n, -1e8), np.full(n, 1e8), np.full(n, 200.0), np.full(n, 2e4))
    cfg = StreamConfig(rate_hz=rate, data_bitrate=DATA_BITRATE, realtime=realtime)
    plan = Streamer(_Null(), proto, limits, cfg).prepare(
        sine_trajectory(seconds, n_axes=6, amplitude=0.03))
    done, ctrl_gaps, wire_gaps, underruns, reasons = 0, [], [], 0, []
    for k in range(streams):
        tmp = tempfile.mkdtemp(prefix="swb")
        report = os.path.join(tmp, "mock.json")
        try:
            ctrl = _start_controller(kind, n, rate, fd, os.path.join(tmp, "c"), report,
                                     proto.to_device(plan.values[0]))
            try:
                spec = HotLoopSpec(plan, proto, limits, cfg, "sewtwin_unix",
                                   os.path.join(tmp, "c"), fd=True if fd else None,
                                   realtime=realtime)
                out = start(spec, lambda m: None, lambda item: None).wait()
            finally:
                ctrl.stdin.close()
                ctrl.wait(30)
            with open(report) as f:
                rec = json.load(f)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        if out["error"] is not None:
            reasons.append(f"{out['error'].__class__.__name__}: {out['error']}")
            continue
        res = out["results"][0]
        done += bool(res.completed)
        if not res.completed:
            reasons.append(res.reason)
        # Steady state: leave out the first and last few sets (start-up and stop).
        wire_gaps.append(_gaps(rec["wire_at"][5:-5]))
        ctrl_gaps.append(_gaps((rec["applied_at"] if kind == "dbc" else rec["wire_at"])[5:-5]))
        # Underruns before the last set the host sent was played (the tick between the last
        # sample and the host's STOP is the end of the stream, not the host's jitter).
        # A stream that did not complete counts every underrun.
        underruns += sum(1 for u in rec["underrun_at"]
                         if u < len(res.sent) or not res.completed)
    cat = (lambda gs: np.concatenate(gs) if gs else np.zeros(0))
    return done, cat(ctrl_gaps), cat(wire_gaps), underruns, reasons, plan


def send_periodic_gaps(kind, n, rate, fd, seconds):
    """Gaps (s, sender timestamps) of python-can's send_periodic for the same frame set."""
    proto = _protocol(kind, n, 0, fd)
    frames = proto.command_frames(0, np.zeros(proto.capabilities.n_values))
    first = frames[0].arbitration_id
    tmp = tempfile.mkdtemp(prefix="swp")
    stamps = []
    try:
        with can.Bus(interface="sewtwin_unix", channel=tmp, fd=fd) as tx, \
                can.Bus(interface="sewtwin_unix", channel=tmp, fd=fd) as rx:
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
            time.sleep(0.05)
            stop.set()
            th.join()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return _gaps(stamps[5:-5])


def _fmt(g, period) -> str:
    if g.size == 0:
        return "-"
    us = 1e6 * g
    return (f"{np.percentile(us, 50):.0f} / {np.percentile(us, 99):.0f} / {us.max():.0f} us "
            f"(p99 {100 * (np.percentile(g, 99) - period) / period:+.0f} %)")


def _stats(g) -> dict:
    if g.size == 0:
        return {}
    return {"p50": float(np.percentile(g, 50)), "p99": float(np.percentile(g, 99)),
            "max": float(g.max()), "n": int(g.size)}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--streams", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--background", type=int, nargs="+", default=[0, 2])
    ap.add_argument("--quick", action="store_true", help="2 streams of 1 s per configuration")
    ap.add_argument("--only", default=None, help="run the configurations whose name has this")
    ap.add_argument("--realtime", action="store_true",
                    help="the hot loop's process under SCHED_FIFO 50 with memory locked")
    ap.add_argument("--json", default=None, help="also write every row here")
    args = ap.parse_args()
    if args.quick:
        args.streams, args.seconds = 2, 1.0
    ncpu = os.cpu_count() or 1
    print(f"machine: {ncpu} cores; load average {os.getloadavg()[0]:.2f}; {args.streams} "
          f"streams of {args.seconds:g} s per configuration"
          f"{'; hot loop SCHED_FIFO 50' if args.realtime else ''}")
    rows = []
    for nbg in args.background:
        with cpu_hogs(nbg):
            print(f"\n## {nbg} CPU-bound background processes")
            print("| configuration (bus load) | completed | controller gap p50 / p99 / max "
                  "(p99 vs period) | underruns | arrival gap p50 / p99 / max | "
                  "send_periodic p50 / p99 / max | load avg | steal |")
            print("| --- | --- | --- | --- | --- | --- | --- | --- |")
            for name, kind, n, rate, buf, fd in CONFIGS:
                if args.only and args.only not in name:
                    continue
                la, s0, t0 = os.getloadavg()[0], steal_ticks(), time.monotonic()
                done, g, w, under, reasons, plan = run_streams(
                    kind, n, rate, buf, fd, args.streams, args.seconds, args.realtime)
                sp = send_periodic_gaps(kind, n, rate, fd, args.seconds)
                wall = time.monotonic() - t0
                steal = steal_ticks() - s0
                steal_pct = 100.0 * steal / (USER_HZ * wall * ncpu)
                P = 1.0 / rate
                print(f"| {name} ({100 * plan.bus_load:.0f} %) | {done}/{args.streams} | "
                      f"{_fmt(g, P)} | {under if kind == 'dbc' else '-'} | "
                      f"{_fmt(w, P) if kind == 'dbc' else '(= controller gap)'} | "
                      f"{_fmt(sp, P)} | {la:.2f} | {steal} ticks, {steal_pct:.1f} % |",
                      flush=True)
                for r in reasons[:3]:
                    print(f"|   failed: {r} | | | | | | | |", flush=True)
                rows.append(dict(background=nbg, configuration=name, completed=done,
                                 streams=args.streams, seconds=args.seconds,
                                 bus_load=plan.bus_load, controller_gap=_stats(g),
                                 arrival_gap=_stats(w), underruns=under,
                                 send_periodic_gap=_stats(sp), load_average=la,
                                 steal_ticks=steal, steal_percent=steal_pct, wall_s=wall,
                                 failures=reasons))
    write_rows(args.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
