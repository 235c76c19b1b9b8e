"""Streaming timing: sewtwin's streamer beside python-can's send_periodic, same run, same bus.

For 250 Hz and 1 kHz, six axes, the dbc stream goes to the mock controller on python-can's
virtual bus; a passive listener on the same channel timestamps every JOINT_CMD_1 frame (the
first frame of each command set). The same three frames are then sent by python-can's
``bus.send_periodic`` (one task per identifier) for the same time and timestamped the same way. Lateness of frame k is
``ts_k - (ts_0 + k * period)``; frames/s counts every frame the listener saw from the sender.
The streamer's own deadline lateness (send time minus absolute deadline) is printed too.

``--faults`` adds a table: every injected fault on both protocols, the periods from injection
to the stop, the stop ramp, and whether the resume completed within the limits.

Run: ``python bench/bench_stream.py [--seconds 3] [--realtime] [--faults]``
"""

from __future__ import annotations

import argparse
import threading
import time

import can
import numpy as np

from sewtwin.drivers.bus import open_bus
from sewtwin.drivers.mock import MockController
from sewtwin.drivers.protocols.dbc import JOINT_CMD, DbcProtocol
from sewtwin.drivers.streamer import StreamConfig, Streamer
from sewtwin.drivers.testing import sine_trajectory


class _Listener(threading.Thread):
    def __init__(self, channel: str, first_id: int, from_ids: set[int]) -> None:
        super().__init__(daemon=True)
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.first_id = first_id
        self.from_ids = from_ids
        self.stamps: list[float] = []
        self.count = 0
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            m = self.bus.recv(timeout=0.01)
            if m is None:
                continue
            if m.arbitration_id in self.from_ids:
                self.count += 1
            if m.arbitration_id == self.first_id:
                self.stamps.append(m.timestamp)

    def close(self) -> None:
        self.stop.set()
        self.join()
        self.bus.shutdown()


def _lateness(stamps, period: float) -> np.ndarray:
    ts = np.asarray(stamps)
    return ts - (ts[0] + period * np.arange(len(ts)))


def _fmt(late_s: np.ndarray) -> str:
    us = 1e6 * late_s
    return f"p50 {np.percentile(us, 50):7.0f}  p99 {np.percentile(us, 99):7.0f}  max {us.max():7.0f} us"


def bench(rate: float, seconds: float, realtime: bool) -> dict:
    channel = f"bench-{int(rate)}"
    period = 1.0 / rate
    divider = 1 if rate <= 500 else 2          # 1 kHz: feedback every 2nd period keeps load < 70 %
    traj = sine_trajectory(seconds, amplitude=0.1)
    proto = DbcProtocol(6)
    ids = {JOINT_CMD + k for k in range(3)}
    listener = _Listener(channel, JOINT_CMD, ids)
    listener.start()
    bus = open_bus("virtual", channel)
    # The in-process mock shares the GIL with the streamer: at 1 kHz allow the acknowledgement
    # to trail by up to 8 periods (the default 2 is for a controller on its own CPU).
    st = Streamer(bus, proto, None, StreamConfig(rate_hz=rate, feedback_divider=divider,
                                                 realtime=realtime,
                                                 max_ack_lag=2 if rate <= 500 else 8))
    plan = st.prepare(traj)
    mock = MockController(channel, 6, initial=plan.values[0], rate_hz=rate,
                          feedback_divider=divider)
    mock.start()
    t0 = time.perf_counter()
    res = st.run(plan)
    wall = time.perf_counter() - t0
    mock.close()
    ours = _lateness(listener.stamps, period)
    n_ours = listener.count
    listener.stamps.clear()
    listener.count = 0

    # Baseline: python-can's own periodic sender, the same three frames, the same time.
    frames = proto.command_frames(0, plan.values[0])
    t1 = time.perf_counter()
    # send_periodic cycles one identifier per task: one task per frame of the set.
    tasks = [bus.send_periodic(f, period) for f in frames]
    time.sleep(len(plan) * period)
    for task in tasks:
        task.stop()
    base_wall = time.perf_counter() - t1
    time.sleep(0.05)
    base = _lateness(listener.stamps, period)
    n_base = listener.count
    listener.close()
    bus.shutdown()
    return dict(rate=rate, res=res, ours=ours, base=base, wall=wall, base_wall=base_wall,
                n_ours=n_ours, n_base=n_base, load=plan.bus_load, divider=divider,
                fps_ours=n_ours / wall, fps_base=n_base / base_wall, cmds=len(plan))


def fault_table() -> None:
    """Every injected fault on both protocols at 250 Hz: detection, stop ramp, resume."""
    from sewtwin.drivers.mock import FAULTS, FaultSpec, FaultyBus
    from sewtwin.drivers.mock_cia402 import MockCia402Controller
    from sewtwin.drivers.protocols.cia402 import Cia402Protocol
    from sewtwin.drivers.safety import JointLimits, limit_violations

    print("\nfaults at 250 Hz (6 axes, injected at command 60; periods = first command not sent "
          "- command at which the fault was injected; heartbeat 50 ms)")
    print(f"{'protocol':8} {'fault':16} {'kind':17} {'periods':>7} {'ramp':>5} {'stop':>5} "
          f"{'acked':>5} {'resume':>7} {'jump-free':>9}")
    P = 1 / 250
    for proto_name in ("dbc", "cia402"):
        for name in FAULTS:
            traj = sine_trajectory(0.8, amplitude=0.03)
            limits = JointLimits.default(6)
            ch = f"table-{proto_name}-{name}"
            fault = FaultSpec(name, 60, axis=2)
            on_bus = name in ("send-error", "bus-off")
            proto = DbcProtocol(6) if proto_name == "dbc" else Cia402Protocol(6)
            ids = ({JOINT_CMD + k for k in range(3)} if proto_name == "dbc"
                   else {0x200 + i for i in proto.node_ids})
            raw = open_bus("virtual", ch)
            st = Streamer(FaultyBus(raw, fault, ids) if on_bus else raw, proto, limits,
                          StreamConfig(rate_hz=250))
            plan = st.prepare(traj)
            Mock = MockController if proto_name == "dbc" else MockCia402Controller
            mock = Mock(ch, n_axes=6, initial=plan.values[0], limits=limits,
                        fault=None if on_bus else fault)
            mock.start()
            res = st.run(plan)
            injected = 60 if on_bus else mock.injected_at
            mock.clear_fault()
            st.bus = raw
            r2 = st.resume(plan, res)
            path = np.vstack([r2.start_feedback] + [v for _, _, v, _ in r2.sent])
            smooth = not limit_violations(path, P, limits)
            mock.close()
            raw.shutdown()
            ramp = sum(1 for s in res.sent if s[3])
            print(f"{proto_name:8} {name:16} {str(res.fault_kind):17} "
                  f"{res.fault_seq - injected:7d} {ramp:5d} {'yes' if res.stop_sent else 'no':>5} "
                  f"{res.last_acked:5d} {'ok' if r2.completed else 'FAILED':>7} "
                  f"{'yes' if smooth else 'NO':>9}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--realtime", action="store_true", help="try SCHED_FIFO for the streamer")
    ap.add_argument("--faults", action="store_true", help="also print the fault table")
    args = ap.parse_args()
    print(f"six axes, dbc stream, virtual bus, {args.seconds:g} s per run; lateness from the "
          f"listener's receive timestamps (time.time())")
    for rate in (250.0, 1000.0):
        r = bench(rate, args.seconds, args.realtime)
        res = r["res"]
        print(f"\n{rate:g} Hz  ({r['cmds']} commands, bus load {100 * r['load']:.1f} % at 1 Mbit/s, "
              f"feedback every {r['divider']}; {res.realtime}; completed={res.completed}{'' if res.completed else ': ' + str(res.reason)})")
        print(f"  sewtwin streamer     {_fmt(r['ours'])}   {r['fps_ours']:7.0f} frames/s")
        print(f"  python-can periodic  {_fmt(r['base'])}   {r['fps_base']:7.0f} frames/s")
        print(f"  streamer deadline lateness (send - deadline): {_fmt(res.lateness)}")
        p99o = np.percentile(np.abs(r["ours"]), 99)
        p99b = np.percentile(np.abs(r["base"]), 99)
        print(f"  ratio p99 |lateness| streamer / send_periodic = {p99o / p99b:.2f}; "
              f"frames/s ratio = {r['fps_ours'] / r['fps_base']:.3f}")
    if args.faults:
        fault_table()


if __name__ == "__main__":
    main()
