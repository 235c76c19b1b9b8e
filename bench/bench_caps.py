"""Benchmark: what the plan caps cost and what they bound.

Run: python bench/bench_caps.py [T_S]

- Plan memory: the hat cell planned at sampling time T_S (default 1e-4 s), peak traced
  memory (tracemalloc) per sample: the figure behind plan_checks.MAX_SAMPLES.
- Refusals: cells that once asked for 28 GiB or 271 PiB (sampling_time_s 1e-9,
  needle_rate_per_min 1e-12) or 1e9 samples (a 1e8 s transition), refused by the precheck;
  seconds, and the ratio against planning the plain hat (the baseline, same run).
Timing is wall clock: note the load average printed first.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

from sewtwin.cell import BUILTIN_HAT, load_cell
from sewtwin.errors import SewTwinError
from sewtwin.plan import make_plan


def main() -> int:
    T = float(sys.argv[1]) if len(sys.argv) > 1 else 1e-4
    hat = BUILTIN_HAT.read_text()
    print(f"load average {os.getloadavg()[0]:.2f} (timing figures are wall clock)")
    with tempfile.TemporaryDirectory() as d:
        def cell(old, new):
            p = Path(d) / "cell.yaml"
            p.write_text(hat.replace(old, new))
            return load_cell(p)

        c = cell("sampling_time_s: 0.1", f"sampling_time_s: {T!r}")
        tracemalloc.start()
        t0 = time.perf_counter()
        n = len(make_plan(c).trajectory)
        secs = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        print(f"plan at T = {T:g} s: {n} samples, {secs:.1f} s, peak {peak / 2 ** 20:.0f} MiB "
              f"traced = {peak / n:.0f} B per sample")
        t0 = time.perf_counter()
        make_plan(load_cell())
        base = time.perf_counter() - t0
        print(f"baseline: plan the hat (T = 0.1 s) {base:.3f} s")
        for old, new in (("sampling_time_s: 0.1", "sampling_time_s: 1.0e-9"),
                         ("needle_rate_per_min: 1000", "needle_rate_per_min: 1.0e-12"),
                         ("duration_s: 4.0", "duration_s: 1.0e+8")):
            c = cell(old, new)
            t0 = time.perf_counter()
            try:
                make_plan(c)
                print(f"{new}: ACCEPTED")
                return 1
            except SewTwinError as e:
                dt = time.perf_counter() - t0
                print(f"{new}: refused in {dt * 1e3:.2f} ms ({base / dt:.0f}x faster than the "
                      f"baseline plan): {e.message[:90]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
