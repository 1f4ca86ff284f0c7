"""The loop over the virtual CAN bus against the drive emulator.

    python bench/bench_can.py [--seconds 5]

1. Real time at 1 kHz: the round trip SYNC -> drive TPDO -> controller -> RPDO, as the loop's
   own compute time per period (it sends SYNC, waits for the TPDOs, runs eq. 18, sends the
   RPDOs), p50 and p99, with late TPDOs counted.  Baseline in the same run: the same loop
   against an echo node that answers each SYNC with fixed TPDOs and no plant work.
2. Lock-step: how many periods per second the emulator sustains.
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

from bilateral import config, record, sim
from bilateral.supervisor import RunOptions, Supervisor
from bilateral.trace import read_trace

RIG = os.path.join(os.path.dirname(__file__), "..", "hil", "rig.yaml")

ECHO = r"""
import os, struct, sys, can
bus = can.Bus(interface="bilateral", channel=sys.argv[1])
fd = bus.fileno()
os.set_blocking(fd, True)
tp = {n: struct.pack("<IB3x8s", 0x180 + n, 8, struct.pack("<HIh", 0x0027, 0, 0)) for n in (1, 2)}
print("ready", flush=True)
while True:
    f = os.read(fd, 16)
    if not f:
        break
    cid = struct.unpack_from("<I", f)[0]
    if cid == 0x080:
        os.write(fd, tp[1]); os.write(fd, tp[2])
"""


def rt_run(channel, seconds, tmp, drives):
    cfg = config.load(RIG, [f"can.channel={channel}", "rt.lock_memory=false",
                            "can.tpdo_missing_limit=1000000", "limits.tracking_error=null"])
    opts = RunOptions(out=os.path.join(tmp, f"{channel}.mcap"), duration=seconds, status=False,
                      socket_path=os.path.join(tmp, f"{channel}.sock"))
    sup = Supervisor(cfg, opts, log=lambda m: None)
    if not drives:
        # the echo node cannot do the SDO set-up: attach the C driver directly instead
        import bilateral.sim as s
        from bilateral.can.drives import Drives

        def attach(cfg_, loop, lockstep):
            d = Drives(cfg_)
            import can
            d.bus = can.Bus(interface="bilateral", channel=channel)
            d.network = None
            loop.attach_can(d.bus, d.bus.fileno(), d.master_nodes, d.slave_nodes,
                            cfg_.can.tpdo_wait_us * 1e-6, 1000000)
            d.info = []
            return d
        s.attach_can, saved = attach, s.attach_can
        try:
            sup.run()
        finally:
            s.attach_can = saved
    else:
        sup.run()
    t = read_trace(opts.out)
    comp = t.column("compute_ns") / 1e3
    return comp, t.summary.get("can", {})


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        ch = f"b{uuid.uuid4().hex[:6]}"
        echo = subprocess.Popen([sys.executable, "-c", ECHO, ch], stdout=subprocess.PIPE, text=True)
        echo.stdout.readline()
        e_comp, _ = rt_run(ch, a.seconds, tmp, drives=False)
        echo.kill()

        ch = f"b{uuid.uuid4().hex[:6]}"
        emu = subprocess.Popen([sys.executable, "-m", "bilateral.cli", "hil", RIG, "--channel", ch,
                                "--wallclock"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        time.sleep(1.5)
        comp, stats = rt_run(ch, a.seconds, tmp, drives=True)
        emu.send_signal(signal.SIGINT)
        emu.wait(5)

        ch = f"b{uuid.uuid4().hex[:6]}"
        emu = subprocess.Popen([sys.executable, "-m", "bilateral.cli", "hil", RIG, "--channel", ch,
                                "--lockstep"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        time.sleep(1.5)
        cfg = config.load(RIG, [f"can.channel={ch}", "duration=5"])
        t0 = time.perf_counter()
        rows = sim.run(cfg, "c")
        lock_rate = len(rows) / (time.perf_counter() - t0)
        emu.send_signal(signal.SIGINT)
        emu.wait(5)

    print(f"real time, 1 kHz, {a.seconds:g} s each (round trip = SYNC -> TPDOs -> eq. 18 -> RPDOs)")
    for name, c in (("echo node (baseline)", e_comp), ("drive emulator", comp)):
        print(f"  {name:<22} p50 {np.percentile(c, 50):6.0f} us  p99 {np.percentile(c, 99):6.0f} us"
              f"  max {c.max():6.0f} us")
    print(f"  emulator / echo        p50 {np.percentile(comp, 50) / np.percentile(e_comp, 50):.2f}x  "
          f"p99 {np.percentile(comp, 99) / np.percentile(e_comp, 99):.2f}x")
    print(f"  late TPDOs (after the {config.load(RIG).can.tpdo_wait_us:g} us wait): "
          f"{stats.get('stale', '?')} of {stats.get('frames_rx', '?')} frames")
    print(f"lock-step: the emulator sustains {lock_rate:,.0f} periods/s")


if __name__ == "__main__":
    main()
