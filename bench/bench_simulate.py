"""Whole `bilateral simulate paper-experiment` (30 s, 10 000 periods): process start, config,
C loop, trace writing and summary, against a bare `python -c pass` start in the same run.

    python bench/bench_simulate.py
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time

REPEATS = 7


def median_time(cmd, cwd):
    times = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        subprocess.run(cmd, cwd=cwd, check=True, stdout=subprocess.DEVNULL)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main():
    with tempfile.TemporaryDirectory() as d:
        base = median_time([sys.executable, "-c", "pass"], d)
        imp = median_time([sys.executable, "-c",
                           "import bilateral.cli, bilateral.sim, bilateral.trace"], d)
        sim = median_time([sys.executable, "-m", "bilateral.cli", "simulate", "paper-experiment",
                           "-q", "--out", os.path.join(d, "t.mcap")], d)
        size = os.path.getsize(os.path.join(d, "t.mcap"))
    print(f"python -c pass                      {base * 1e3:7.1f} ms")
    print(f"import bilateral (numpy, scipy...)  {imp * 1e3:7.1f} ms")
    print(f"bilateral simulate paper-experiment {sim * 1e3:7.1f} ms  (trace {size / 1e6:.2f} MB)")
    print(f"simulate / bare start               {sim / base:7.1f} x")
    print(f"simulate - imports                  {(sim - imp) * 1e3:7.1f} ms for 10 000 periods")


if __name__ == "__main__":
    main()
