"""Run a mock controller in a process of its own, on any python-can bus.

For a controller in another process on the same host, relay python-can's virtual bus through
python-can-remote's server, bound to the loopback address only::

    python -m can_remote -i virtual -c cell -H 127.0.0.1 -p 54701 &
    python -m sewtwin.drivers.mockserve --interface remote --channel ws://127.0.0.1:54701/ \\
        --protocol cia402 --axes 9 &
    sewtwin stream --interface remote --channel ws://127.0.0.1:54701/ --protocol cia402

The mock prints ``ready`` on stdout once it listens and runs until SIGTERM/SIGINT or stdin
closes. ``--initial`` gives its starting position (device values, comma separated, rad); the
streamer requires the controller to stand at the first command.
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

    from sewtwin.drivers.busfile import HAT_BUS, load_bus
    from sewtwin.drivers.mock import FaultSpec
    from sewtwin.drivers.safety import JointLimits

    p = argparse.ArgumentParser("python -m sewtwin.drivers.mockserve")
    p.add_argument("--interface", default="remote")
    p.add_argument("--channel", required=True)
    p.add_argument("--protocol", choices=("dbc", "cia402"), default="dbc")
    p.add_argument("--axes", type=int, default=9)
    p.add_argument("--bus-file", default=str(HAT_BUS), help="node ids / counts per rad (cia402)")
    p.add_argument("--rate", type=float, default=250.0)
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
    bus = can.Bus(interface=args.interface, channel=args.channel)
    fault = FaultSpec(args.fault, args.fault_at) if args.fault else None
    kw = dict(n_axes=n, initial=initial, limits=limits, rate_hz=args.rate, fault=fault,
              watchdog_periods=args.watchdog_periods, bus=bus)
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
    print(f"received {len(mock.received)} command sets; events: "
          f"{', '.join(mock.events[-6:]) or 'none'}", flush=True)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
