"""Benchmark: sewtwin.yamlio.load_yaml against the cell loader's old path and PyYAML's loaders.

Run: python bench/bench_yamlio.py [SEAM_POINTS]

Input: the hat cell with its brim seam replaced by SEAM_POINTS points (default 90,000: a
3.6 MiB file, just under the 4 MiB cap), written one point per line as a scanner export would.
Each loader runs once on the same text (best of 3 for the small hat itself):

  yamlio        sewtwin.yamlio.load_yaml: one libyaml event parse, composed and constructed
                here, with the line map, caps and duplicate-key check
  old path      what twin/_cellload.py did before: yaml.compose + yaml.safe_load, both the
                pure-Python SafeLoader (the baseline)
  safe_load     yaml.safe_load alone (pure Python, no line map)
  CSafeLoader   yaml.load(Loader=yaml.CSafeLoader) (libyaml, no line map, no checks)

Also: the alias bomb (9 levels of 9 aliases) and a 50 MB sparse file, refused; seconds.
Printed: seconds and the ratio old path / yamlio. Timing is wall clock: note the load.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

import yaml

from sewtwin.cell import BUILTIN_HAT
from sewtwin.errors import ConfigError
from sewtwin.yamlio import load_yaml, parse_yaml


def big_cell(n: int) -> str:
    hat = BUILTIN_HAT.read_text()
    start = hat.rindex("    points_m:")
    end = hat.rindex("    key_poses:")
    pts = "".join(f"      - [{0.1 * (i / n):.7f}, {0.05 * ((i * 7919) % n) / n:.7f}, 0.0300000]\n"
                  for i in range(n))
    return hat[:start] + "    points_m:\n" + pts + hat[end:]


def timed(f, repeat: int = 1) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> int:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 90_000
    print(f"load average {os.getloadavg()[0]:.2f} (timing figures are wall clock)")
    with tempfile.TemporaryDirectory() as d:
        for label, text, repeat in (("hat cell", BUILTIN_HAT.read_text(), 3),
                                    (f"hat with {n} seam points", big_cell(n), 1)):
            p = Path(d) / "cell.yaml"
            p.write_text(text)
            size = p.stat().st_size
            t_new = timed(lambda: load_yaml(p, what="cell"), repeat)
            t_old = timed(lambda: (yaml.compose(text, Loader=yaml.SafeLoader),
                                   yaml.safe_load(text)), repeat)
            t_safe = timed(lambda: yaml.safe_load(text), repeat)
            t_c = timed(lambda: yaml.load(text, Loader=yaml.CSafeLoader), repeat) \
                if yaml.__with_libyaml__ else float("nan")
            print(f"{label}: {size / 2 ** 20:.2f} MiB")
            print(f"  yamlio       {t_new:9.3f} s")
            print(f"  old path     {t_old:9.3f} s   (baseline; ratio old / yamlio "
                  f"{t_old / t_new:.1f}x)")
            print(f"  safe_load    {t_safe:9.3f} s")
            print(f"  CSafeLoader  {t_c:9.3f} s")
        bomb = 'l0: &l0 ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]\n' + "".join(
            f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 9) + "]\n" for i in range(1, 10))
        t0 = time.perf_counter()
        try:
            parse_yaml(bomb)
            print("alias bomb: ACCEPTED")
            return 1
        except ConfigError as e:
            print(f"alias bomb refused in {time.perf_counter() - t0:.4f} s: {e.message}")
        sparse = Path(d) / "big.yaml"
        with open(sparse, "wb") as f:
            f.truncate(50 * 1024 * 1024)
        t0 = time.perf_counter()
        try:
            load_yaml(sparse, what="cell")
            return 1
        except ConfigError as e:
            print(f"50 MB file refused in {time.perf_counter() - t0:.4f} s: {e.message}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
