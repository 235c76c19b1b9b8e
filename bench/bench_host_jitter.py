"""How late a Python loop wakes on this host: spinning against sleeping, timer slack, slice.

The hot loop's timing choices (:mod:`sewtwin.drivers.clock`: sleep, never spin, by default;
timer slack 1 ns; a 0.1 ms EEVDF slice) and its deadline policy (how many missed periods,
how deep a controller buffer) come from these figures. Each variant runs in a fresh process
that sleeps to absolute deadlines ``t0 + i * period`` for ``--seconds`` and records how late
it woke; with 0 and with N CPU-bound background processes. The baseline is the old
``RealClock`` (sleep, then spin the last 0.8 ms) in the same run. Beside each row: the
steal ticks of /proc/stat (time the hypervisor did not run this VM's vCPUs; USER_HZ ticks,
10 ms each) and the load average, so a stall the hypervisor caused is told apart from one
the design caused.

Run: ``python bench/bench_host_jitter.py [--seconds 5] [--background 0 2] [--rate 250 1000]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

from _hostload import cpu_hogs, steal_ticks, write_rows

VARIANTS = {  # name: (spin s, timer slack ns, slice ns)
    "spin 0.8 ms (old RealClock)": (0.0008, 0, 0),
    "sleep": (0.0, 0, 0),
    "sleep, slack 1 ns": (0.0, 1, 0),
    "sleep, slack 1 ns, slice 0.1 ms": (0.0, 1, 100_000),
}

_CHILD = r"""
import json, sys, time
from sewtwin.drivers.clock import RealClock, tune_thread
spin, slack, sl, period, seconds = json.loads(sys.argv[1])
how = tune_thread(slack, sl) if (slack or sl) else "default"
clock = RealClock(spin)
cpu0 = time.process_time()
n = int(seconds / period)
t0 = clock.now() + 0.05
late = []
for i in range(n):
    d = t0 + i * period
    clock.sleep_until(d)
    late.append(clock.now() - d)
print(json.dumps({"late": late, "how": how, "cpu": (time.process_time() - cpu0) / seconds}))
"""


def run_variant(spin, slack, sl, period, seconds) -> dict:
    out = subprocess.run([sys.executable, "-c", _CHILD,
                          json.dumps([spin, slack, sl, period, seconds])],
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def main() -> int:
    import numpy as np

    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--background", type=int, nargs="+", default=[0, 2])
    ap.add_argument("--rate", type=float, nargs="+", default=[250.0, 1000.0])
    ap.add_argument("--json", default=None, help="also write every row here")
    args = ap.parse_args()
    rows = []
    print(f"machine: {os.cpu_count()} cores; load average {os.getloadavg()}")
    for nbg in args.background:
        with cpu_hogs(nbg):
            print(f"\n## {nbg} CPU-bound background processes")
            print("| rate | variant | lateness p50 / p99 / max | > half a period | "
                  "longest stall | CPU | steal ticks | load avg |")
            print("| --- | --- | --- | --- | --- | --- | --- | --- |")
            for rate in args.rate:
                period = 1.0 / rate
                base = None
                for name, (spin, slack, sl) in VARIANTS.items():
                    s0, la = steal_ticks(), os.getloadavg()[0]
                    r = run_variant(spin, slack, sl, period, args.seconds)
                    steal = steal_ticks() - s0
                    late = np.asarray(r["late"])
                    p99 = float(np.percentile(late, 99))
                    base = p99 if base is None else base
                    row = dict(background=nbg, rate=rate, variant=name, how=r["how"],
                               p50=float(np.percentile(late, 50)), p99=p99,
                               max=float(late.max()),
                               missed=float(np.mean(late > 0.5 * period)),
                               cpu=r["cpu"], steal=steal, load=la)
                    rows.append(row)
                    print(f"| {rate:g} Hz | {name} | {1e6 * row['p50']:.0f} / {1e6 * p99:.0f} / "
                          f"{1e6 * row['max']:.0f} us (p99 {p99 / base:.2f}x the spin's) | "
                          f"{100 * row['missed']:.2f} % | {1e3 * row['max']:.1f} ms | "
                          f"{100 * row['cpu']:.0f} % | {steal} | {la:.2f} |", flush=True)
    write_rows(args.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
