"""The loop over the virtual CAN bus against the drive emulator.

    python bench/bench_can.py [--seconds 5]

1. Real time at 1 kHz: the round trip SYNC -> drive TPDO -> controller -> RPDO is the loop's
   own time per period with the can driver (it sends SYNC, waits for both TPDOs, runs eq. 18,
   sends the RPDOs): p50 and p99, and the late TPDOs.  Baseline in the same run: the same
   loop's time per period on the in-process sim driver.
2. Lock-step: periods per second of `simulate` over the bus (the emulator sets the pace),
   against the in-process sim driver.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
import uuid

import numpy as np

from bilateral import config, sim
from bilateral.trace import read_trace

RIG = os.path.join(os.path.dirname(__file__), "..", "hil", "rig.yaml")
CLI = [sys.executable, "-m", "bilateral.cli"]


def emulator(channel, mode):
    p = subprocess.Popen(CLI + ["hil", RIG, "--channel", channel, mode],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(1.5)
    return p


def rt(tmp, seconds, sets):
    out = os.path.join(tmp, f"{uuid.uuid4().hex[:6]}.mcap")
    subprocess.run(CLI + ["run", RIG, "-q", "--duration", str(seconds), "--out", out,
                          "--socket", out + ".sock", *[a for s in sets for a in ("--set", s)]],
                   check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=120)
    t = read_trace(out)
    return t.column("compute_ns") / 1e3, t.summary.get("can", {}), len(t.rows)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        base, _, _ = rt(tmp, a.seconds, ["driver=sim"])
        ch = f"b{uuid.uuid4().hex[:6]}"
        emu = emulator(ch, "--wallclock")
        try:
            comp, stats, n = rt(tmp, a.seconds, [f"can.channel={ch}"])
        finally:
            emu.send_signal(signal.SIGINT)
            emu.wait(10)

        ch = f"b{uuid.uuid4().hex[:6]}"
        emu = emulator(ch, "--lockstep")
        try:
            cfg = config.load(RIG, [f"can.channel={ch}", "duration=5"])
            t0 = time.perf_counter()
            rows = sim.run(cfg, "c")
            bus_rate = len(rows) / (time.perf_counter() - t0)
        finally:
            emu.send_signal(signal.SIGINT)
            emu.wait(10)
        cfg = config.load(RIG, ["driver=sim", "duration=5"])
        t0 = time.perf_counter()
        rows = sim.run(cfg, "c")
        sim_rate = len(rows) / (time.perf_counter() - t0)

    print(f"real time, 1 kHz, {a.seconds:g} s: the loop's time per period (wake to RPDOs sent)")
    print(f"  sim driver (baseline)    p50 {np.percentile(base, 50):7.1f} us"
          f"  p99 {np.percentile(base, 99):7.1f} us")
    print(f"  can driver + emulator    p50 {np.percentile(comp, 50):7.1f} us"
          f"  p99 {np.percentile(comp, 99):7.1f} us"
          f"  (round trip SYNC -> TPDO -> RPDO)")
    print(f"  late TPDOs (after the {config.load(RIG).can.tpdo_wait_us:g} us wait): "
          f"{stats.get('stale')} "
          f"of {2 * n}; periods {n}")
    print(f"lock-step: over the bus {bus_rate:,.0f} periods/s, "
          f"in-process sim {sim_rate:,.0f} periods/s "
          f"({sim_rate / bus_rate:,.0f}x)")


if __name__ == "__main__":
    main()
