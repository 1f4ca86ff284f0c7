"""Wake-up latency of the real-time loop against Debian's cyclictest, back to back, 1 kHz.

    python bench/bench_rt.py [--seconds 20]

Needs root (SCHED_FIFO, mlockall) and cyclictest (apt-get install rt-tests).  Prints each
distribution (p50, p99, p99.9 in us, and the count of wake-ups later than 500 us, which is
what this VM's host pauses produce about once a second), the ratios against cyclictest, and
the loop's own cost per period excluding sleep.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import time

import numpy as np

from bilateral import _rt, config, model, record
from bilateral.rt.supervisor import DmaLatencyHold


def pct(hist, p):
    c = np.cumsum(hist)
    return float(np.searchsorted(c, c[-1] * p / 100.0))


def cyclictest(seconds):
    exe = shutil.which("cyclictest")
    if not exe:
        return None
    out = subprocess.run([exe, "-m", "-q", "-p", "80", "--policy=fifo", "-i", "1000", "-t", "1",
                          "-h", "2000", "-D", f"{seconds}s"], capture_output=True, text=True).stdout
    hist = np.zeros(2001)
    for line in out.splitlines():
        m = re.match(r"^(\d+)\s+(\d+)", line)
        if m:
            hist[int(m.group(1))] = int(m.group(2))
        m = re.match(r"# Histogram Overflows: (\d+)", line)
        if m:
            hist[2000] += int(m.group(1))
    return hist


def loop(seconds, spin_us):
    cfg = config.load("paper-experiment", ["period=0.001"])
    lp = _rt.Loop(model.loop_spec(cfg))
    rt = _rt.RealTime(lp, {
        "period_ns": 1_000_000, "priority": 80, "cpu": -1, "spin_ns": int(spin_us * 1000),
        "catch_up": 0, "overrun_limit": 1_000_000, "period_limit_periods": 1_000_000,
        "tmax_ns": 0, "heartbeat_timeout_ns": 0, "max_periods": int(seconds * 1000),
        "stop_periods": 1, "lock_memory": 1, "ring_capacity": 1 << 16})
    dma = DmaLatencyHold(True)
    rt.start()
    stride = record.stride(1)
    buf = np.empty(4096 * stride)
    compute = []
    while True:
        # asked before the drain: once the loop has stopped, an empty drain means the ring is
        # empty for good (a second drain here used to overwrite buf, losing its rows)
        stopped = not rt.status()["running"] and rt.status()["periods"] > 0
        n = rt.drain(buf)
        if n:
            rows = buf[: n * stride].reshape(n, stride)
            compute.append(rows[:, record.index("compute_ns")].copy())
        elif stopped:
            break
        time.sleep(0.01)
    rt.join(-1)
    dma.close()
    hist = np.zeros(_rt.HIST_BINS, dtype=np.uint64)
    rt.histogram(hist)
    return hist.astype(float), np.concatenate(compute)


def describe(name, hist):
    late = hist[500:].sum()
    print(f"  {name:<22} p50 {pct(hist, 50):5.0f}  p99 {pct(hist, 99):5.0f}  p99.9 "
          f"{pct(hist, 99.9):6.0f} us   over 500 us: {int(late)} of {int(hist.sum())}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20)
    ap.add_argument("--spin-us", type=float, default=100)
    a = ap.parse_args()
    print(f"1 kHz, {a.seconds:g} s each, back to back")
    cyc = cyclictest(a.seconds)
    sleep_hist, sleep_cost = loop(a.seconds, 0)
    spin_hist, spin_cost = loop(a.seconds, a.spin_us)
    if cyc is not None:
        describe("cyclictest", cyc)
    describe("loop, sleep", sleep_hist)
    describe(f"loop, spin {a.spin_us:g} us", spin_hist)
    if cyc is not None:
        print(f"  sleep / cyclictest     p50 {pct(sleep_hist, 50) / max(pct(cyc, 50), 1):.2f}x  "
              f"p99 {pct(sleep_hist, 99) / max(pct(cyc, 99), 1):.2f}x")
    else:
        print("  cyclictest not found (apt-get install rt-tests): no ratios")
    for name, c in (("sleep", sleep_cost), ("spin", spin_cost)):
        print(f"  loop cost per period, {name}: median {np.median(c) / 1e3:.2f} us, "
              f"p99 {np.percentile(c, 99) / 1e3:.2f} us (read + update + write + record)")


if __name__ == "__main__":
    main()
