"""The loop over the virtual CAN bus against the drive emulator.

    python bench/bench_can.py [--seconds 5] [--runs 3]

1. Real time at 1 kHz: the round trip SYNC -> drive TPDO -> controller -> RPDO is the loop's
   own time per period with the can driver (it sends SYNC, waits for both TPDOs, runs eq. 18,
   sends the RPDOs): p50 and p99, and the late TPDOs.  Baseline in the same run: the same
   loop's time per period on the in-process sim driver.
2. Lock-step: periods per second of `simulate` over the bus (the emulator sets the pace),
   against the in-process sim driver.  The run's fixed costs (drive set-up over SDO, config)
   are removed: the rate is that of a long run minus a short one.

Reference, the same path in the same run: ``bench/vcan_ping.c`` (built here with gcc) sends
SYNC over the hub and times, in C, the two frames that answer it, at 1 kHz; once from a raw C
echo peer (``vcan_ping echo``: the hub and the kernel alone), once from the drive emulator.
The pinger runs at the loop's SCHED_FIFO priority (90), the echo at the emulator's (80).
The ratios emulator / echo (and the loop's round trip / echo) say what the emulator adds to the
path.  The echo's back-to-back round trips per second are the reference for lock-step.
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
M, S = 1, 2   # the rig's drive nodes (hil/rig.yaml: can.master_node, can.slave_node)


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


def build_ping(tmp):
    exe = os.path.join(tmp, "vcan_ping")
    subprocess.run(["gcc", "-O2", "-Wall", "-o", exe,
                    os.path.join(os.path.dirname(__file__), "vcan_ping.c")], check=True)
    return exe


def ping(exe, channel, n, hz):
    """Round trips SYNC -> both TPDO-sized answers (us), timed in C over the hub; a missing
    answer is NaN."""
    from bilateral.bus.can.vbus import BilateralVirtualBus

    bus = BilateralVirtualBus(channel=channel)
    try:
        fd = bus.fileno()
        out = subprocess.run([exe, "ping", str(fd), str(M), str(S), str(n), str(hz)],
                             pass_fds=(fd,), check=True, capture_output=True, text=True,
                             timeout=120, env=dict(os.environ, VCAN_PING_PRIORITY="90")).stdout
    finally:
        bus.shutdown()
    r = np.array([int(x) for x in out.split()], dtype=float) / 1e3
    r[r < 0] = np.nan
    return r


def echo_peer(exe, channel):
    from bilateral.bus.can.vbus import BilateralVirtualBus

    bus = BilateralVirtualBus(channel=channel)
    fd = bus.fileno()
    p = subprocess.Popen([exe, "echo", str(fd), str(M), str(S)], pass_fds=(fd,),
                         env=dict(os.environ, VCAN_PING_PRIORITY="80"))
    return p, bus


def lockstep_rate(channel, seconds):
    """Periods/s of simulate over the bus with the fixed costs removed: (long - short run)."""
    out = []
    for d in (1.0, 1.0 + seconds):
        cfg = config.load(RIG, [f"can.channel={channel}", f"duration={d:g}"])
        t0 = time.perf_counter()
        n = len(sim.run(cfg, "c"))
        out.append((n, time.perf_counter() - t0))
    (n1, t1), (n2, t2) = out
    return (n2 - n1) / (t2 - t1), n2 / t2


def pct(x, q):
    return float(np.nanpercentile(x, q))


def measure(exe, tmp, seconds):
    """One run of every figure: a dict of numbers."""
    n_ping = int(seconds * 1000)
    base, _, _ = rt(tmp, seconds, ["driver=sim"])

    # the raw echo over the hub: 1 kHz, and back to back
    ch = f"b{uuid.uuid4().hex[:6]}"
    peer, peer_bus = echo_peer(exe, ch)
    try:
        time.sleep(0.3)
        echo = ping(exe, ch, n_ping, 1000)
        echo_b2b = ping(exe, ch, 20000, 0)
    finally:
        peer.terminate()
        peer.wait(10)
        peer_bus.shutdown()

    ch = f"b{uuid.uuid4().hex[:6]}"
    emu = emulator(ch, "--wallclock")
    try:
        comp, stats, n = rt(tmp, seconds, [f"can.channel={ch}"])
        emu_ping = ping(exe, ch, n_ping, 1000)
    finally:
        emu.send_signal(signal.SIGINT)
        emu.wait(10)

    ch = f"b{uuid.uuid4().hex[:6]}"
    emu = emulator(ch, "--lockstep")
    try:
        bus_rate, bus_rate_whole = lockstep_rate(ch, seconds)
    finally:
        emu.send_signal(signal.SIGINT)
        emu.wait(10)
    cfg = config.load(RIG, ["driver=sim", "duration=5"])
    t0 = time.perf_counter()
    rows = sim.run(cfg, "c")
    sim_rate = len(rows) / (time.perf_counter() - t0)
    return {
        "base50": np.percentile(base, 50), "base99": np.percentile(base, 99),
        "loop50": np.percentile(comp, 50), "loop99": np.percentile(comp, 99),
        "stale": stats.get("stale", 0), "tpdos": 2 * n, "periods": n,
        "echo50": pct(echo, 50), "echo99": pct(echo, 99),
        "echo_missing": int(np.isnan(echo).sum()),
        "emu50": pct(emu_ping, 50), "emu99": pct(emu_ping, 99),
        "emu_missing": int(np.isnan(emu_ping).sum()), "n_ping": n_ping,
        "emu_echo50": pct(emu_ping, 50) / pct(echo, 50),
        "emu_echo99": pct(emu_ping, 99) / pct(echo, 99),
        "loop_echo50": np.percentile(comp, 50) / pct(echo, 50),
        "loop_echo99": np.percentile(comp, 99) / pct(echo, 99),
        "bus_rate": bus_rate, "bus_rate_whole": bus_rate_whole, "sim_rate": sim_rate,
        "b2b50": pct(echo_b2b, 50), "b2b_rate": 1e6 / np.nanmean(echo_b2b),
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5)
    ap.add_argument("--runs", type=int, default=3, help="print the median of this many runs")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        exe = build_ping(tmp)
        runs = [measure(exe, tmp, a.seconds) for _ in range(a.runs)]
    m = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}

    print(f"median of {a.runs} runs")
    print(f"real time, 1 kHz, {a.seconds:g} s: the loop's time per period (wake to RPDOs sent)")
    print(f"  sim driver (baseline)    p50 {m['base50']:7.1f} us  p99 {m['base99']:7.1f} us")
    print(f"  can driver + emulator    p50 {m['loop50']:7.1f} us  p99 {m['loop99']:7.1f} us"
          f"  (round trip SYNC -> TPDO -> RPDO)")
    print(f"  late TPDOs (after the {config.load(RIG).can.tpdo_wait_us:g} us wait): "
          f"{m['stale']:.0f} of {m['tpdos']:.0f}; periods {m['periods']:.0f}"
          f" (per run: {', '.join(str(r['stale']) for r in runs)})")
    print(f"the same path timed in C (vcan_ping: SYNC -> both answers over the hub), 1 kHz, "
          f"{m['n_ping']:.0f} SYNCs")
    print(f"  raw C echo peer          p50 {m['echo50']:7.1f} us  p99 {m['echo99']:7.1f} us"
          f"  missing {m['echo_missing']:.0f}")
    print(f"  drive emulator           p50 {m['emu50']:7.1f} us  p99 {m['emu99']:7.1f} us"
          f"  missing {m['emu_missing']:.0f}")
    print(f"  ratio emulator / echo    p50 {m['emu_echo50']:7.2f}x  p99 {m['emu_echo99']:7.2f}x")
    print(f"  ratio loop / echo        p50 {m['loop_echo50']:7.2f}x  p99 {m['loop_echo99']:7.2f}x")
    print(f"lock-step: over the bus {m['bus_rate']:,.0f} periods/s (fixed costs removed; "
          f"{m['bus_rate_whole']:,.0f} with them), in-process sim {m['sim_rate']:,.0f} "
          f"periods/s ({m['sim_rate'] / m['bus_rate']:,.0f}x)")
    print(f"  raw C echo back to back (reference): p50 {m['b2b50']:.1f} us per round trip, "
          f"{m['b2b_rate']:,.0f} round trips/s")


if __name__ == "__main__":
    main()
