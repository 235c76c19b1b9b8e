"""Run a mock controller in a process of its own, on any python-can bus.

The usual way on one host is sewtwin's loopback interface ``sewtwin_unix``
(:mod:`sewtwin.drivers.unixbus`: Unix-domain sockets, no network address)::

    python -m sewtwin.drivers.mockserve --channel cell --protocol dbc --axes 9 [--fd] &
    sewtwin stream --interface sewtwin_unix --channel cell [--fd]

python-can-remote's server bound to the loopback address works too (slower: it relays about
100 command sets per second)::

    python -m can_remote -i virtual -c cell -H 127.0.0.1 -p 54701 &
    python -m sewtwin.drivers.mockserve --interface remote --channel ws://127.0.0.1:54701/ \\
        --protocol cia402 --axes 9 &
    sewtwin stream --interface remote --channel ws://127.0.0.1:54701/ --protocol cia402

The mock prints ``ready`` on stdout once it listens and runs until SIGTERM/SIGINT or stdin
closes; then it prints one summary line and, with ``--report FILE``, writes what it received
(JSON: ``received`` command sets, ``values`` their device values (rad), ``events``,
``applied_at`` controller times (s, its ``perf_counter``) of every applied set, ``wire_at`` the sender's timestamps (s, epoch) of the
frame that completed each set or of each SYNC, ``underruns`` and ``underrun_at``, the sets
played at each). ``--initial`` gives its
starting position (device values, comma separated, rad); the streamer requires the controller
to stand at the first command. The process lowers its timer slack and asks for a short
scheduler slice (:func:`sewtwin.drivers.clock.tune_thread`), as the hot loop does.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    """Entry point: parse options, start the mock, wait for a stop."""
    import can
    import numpy as np

    import sewtwin.drivers.bus  # noqa: F401  (registers the sewtwin_unix interface)
    from sewtwin.drivers.busfile import HAT_BUS, load_bus
    from sewtwin.drivers.clock import tune_thread
    from sewtwin.drivers.mock import FaultSpec
    from sewtwin.drivers.safety import JointLimits

    p = argparse.ArgumentParser("python -m sewtwin.drivers.mockserve")
    p.add_argument("--interface", default="sewtwin_unix")
    p.add_argument("--channel", required=True)
    p.add_argument("--protocol", choices=("dbc", "cia402"), default="dbc")
    p.add_argument("--axes", type=int, default=9)
    p.add_argument("--bus-file", default=str(HAT_BUS), help="node ids / counts per rad (cia402)")
    p.add_argument("--rate", type=float, default=250.0)
    p.add_argument("--fd", action="store_true", help="open the bus in CAN FD mode")
    p.add_argument("--feedback-divider", type=int, default=1)
    p.add_argument("--report", default=None, help="write what was received here (JSON)")
    p.add_argument("--initial", default=None, help="start position, comma separated (rad)")
    p.add_argument("--velocity", type=float, default=200.0, help="servo speed limit, rad/s")
    p.add_argument("--acceleration", type=float, default=3e4, help="servo limit, rad/s^2")
    p.add_argument("--watchdog-periods", type=int, default=5)
    p.add_argument("--fault", default=None)
    p.add_argument("--fault-at", type=int, default=60)
    args = p.parse_args(argv)
    n = args.axes
    initial = (np.array([float(x) for x in args.initial.split(",")]) if args.initial
               else np.zeros(n))
    limits = JointLimits(np.full(n, -1e9), np.full(n, 1e9), np.full(n, args.velocity / 1.5),
                         np.full(n, args.acceleration / 1.5))
    tuning = tune_thread()                 # inherited by the mock's threads
    bus = can.Bus(interface=args.interface, channel=args.channel,
                  **({"fd": True} if args.fd else {}))
    fault = FaultSpec(args.fault, args.fault_at) if args.fault else None
    kw = dict(n_axes=n, initial=initial, limits=limits, rate_hz=args.rate, fault=fault,
              watchdog_periods=args.watchdog_periods, bus=bus,
              feedback_divider=args.feedback_divider)
    if args.protocol == "cia402":
        from sewtwin.drivers.mock_cia402 import MockCia402Controller

        cfg = load_bus(args.bus_file).with_protocol("cia402")
        axes = cfg.axes[:n]
        mock = MockCia402Controller(args.channel, node_ids=[a.node_id for a in axes],
                                    counts_per_rad=[a.counts_per_rad for a in axes], **kw)
    else:
        from sewtwin.drivers.mock import MockController

        mock = MockController(args.channel, **kw)
    done = threading.Event()
    for sg in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sg, lambda *a: done.set())
    mock.start()
    print("ready", flush=True)
    threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
    done.wait()
    mock.close()
    if args.report:
        import json

        from sewtwin.fileio import atomic_write

        rec = {"received": len(mock.received), "events": list(mock.events),
               "applied_at": list(mock.applied_at), "wire_at": list(mock.wire_at),
               "underruns": int(getattr(mock, "underruns", 0)),
               "underrun_at": list(getattr(mock, "underrun_at", [])), "tuning": tuning,
               "values": [[float(x) for x in v] for *_, v in mock.received]}
        with atomic_write(args.report) as f:
            json.dump(rec, f)
    print(f"received {len(mock.received)} command sets; events: "
          f"{', '.join(mock.events[-6:]) or 'none'}", flush=True)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
