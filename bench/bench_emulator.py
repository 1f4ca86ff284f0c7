"""How many lock-step periods per second the drive emulator sustains, against a do-nothing
baseline measured in the same run.

    python bench/bench_emulator.py                  # both buses
    python bench/bench_emulator.py --bus virtual    # in-process only
    python bench/bench_emulator.py --periods 5000 --repeats 7

One period = what the controller does over CAN: RPDO to each drive, SYNC, wait for every
drive's TPDO.  The controller is python-can in this process.  Responders:

* ``echo``: answers each SYNC with the same two 8-byte TPDOs and does nothing else (the bus
  and the controller's own cost: the floor);
* ``emulator``: DriveEmulator on paper-experiment (2 drives), lock-step.

``virtual``: python-can's in-process bus, the responder in a thread (what tests/test_hil.py
sees).  ``bilateral``: the project's cross-process bus, the responder in a subprocess (what
the C controller sees); then also ``bilateral simulate`` on hil/rig.yaml (the C loop's can
driver, lock-step) against ``bilateral hil`` if the can driver is built.

Prints medians over the repeats: periods/s and the SYNC -> last-TPDO latency (p50, p99, max)
as the controller measures it.  Not a test: no pass/fail, the machines are shared and noisy.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import textwrap
import threading
import time
import uuid

import can

from bilateral import config
from bilateral.bus.can import protocol as P
from bilateral.hil.can_emulator import DriveEmulator

M, S = 1, 2
SW_OE = P.SW_VALUE["operation enabled"]

ECHO = textwrap.dedent("""
    import struct, sys, can
    bus = can.Bus(interface=sys.argv[1], channel=sys.argv[2])
    frames = [can.Message(arbitration_id=0x180 + n, data=struct.pack("<HIh", 0x27, 0, 0),
                          is_extended_id=False) for n in (1, 2)]
    while True:
        m = bus.recv(0.5)
        if m is None:
            continue
        if m.arbitration_id == 0x000 and m.data[0] == 0x02:   # NMT stop: done
            break
        if m.arbitration_id == 0x080:
            for f in frames:
                bus.send(f)
    bus.shutdown()
""")

EMULATOR = textwrap.dedent("""
    import sys
    from bilateral.hil.can_emulator import main
    sys.exit(main(["paper-experiment", "--interface", sys.argv[1], "--channel", sys.argv[2],
                   "--watchdog-ms", "0", "--heartbeat-ms", "0"]))
""")


class EchoThread:
    def __init__(self, bus):
        self.bus, self._stop = bus, threading.Event()
        self.frames = [can.Message(arbitration_id=P.TPDO1_BASE + n,
                                   data=P.TPDO1.pack(SW_OE, 0, 0), is_extended_id=False)
                       for n in (M, S)]
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()

    def run(self):
        while not self._stop.is_set():
            m = self.bus.recv(0.05)
            if m is not None and m.arbitration_id == P.SYNC:
                for f in self.frames:
                    self.bus.send(f)

    def stop(self):
        self._stop.set()
        self.thread.join(1)


def drive(bus, periods: int) -> tuple[float, list[float]]:
    """The controller's side: returns (periods/s, latencies in us)."""
    want = {P.TPDO1_BASE + M, P.TPDO1_BASE + S}
    lat = []
    send, recv = bus.send, bus.recv

    def mk(cid, data):
        return can.Message(arbitration_id=cid, data=data, is_extended_id=False)

    t_start = time.perf_counter()
    for k in range(periods):
        counter = P.sync_counter(k)
        for n in (M, S):
            send(mk(P.RPDO1_BASE + n, P.RPDO1.pack(P.CW_ENABLE_OPERATION, 0,
                                                  P.sync_counter(k - 1) if k else 0)))
        t0 = time.perf_counter()
        send(mk(P.SYNC, bytes((counter,))))
        got = set()
        while got != want:
            m = recv(2.0)
            if m is None:
                raise RuntimeError(f"period {k}: no TPDO within 2 s")
            if m.arbitration_id in want and m.dlc == 8:
                got.add(m.arbitration_id)
        lat.append((time.perf_counter() - t0) * 1e6)
    return periods / (time.perf_counter() - t_start), lat


def wait_for_boot(bus, timeout=10.0):
    """The subprocess emulator is up once both boot-ups are seen."""
    seen, end = set(), time.monotonic() + timeout
    while seen != {M, S} and time.monotonic() < end:
        m = bus.recv(0.2)
        if m is not None and m.arbitration_id in (P.HEARTBEAT_BASE + M, P.HEARTBEAT_BASE + S):
            seen.add(m.arbitration_id - P.HEARTBEAT_BASE)
    if seen != {M, S}:
        raise RuntimeError("emulator did not boot")


def pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def one_run(bus_kind: str, responder: str, periods: int, cfg) -> dict:
    channel = f"bench-{uuid.uuid4().hex[:8]}"
    info: dict = {}
    if bus_kind == "virtual":
        rbus = can.Bus(interface="virtual", channel=channel)
        ctl = can.Bus(interface="virtual", channel=channel)
        if responder == "echo":
            r = EchoThread(rbus)
        else:
            r = DriveEmulator(cfg, rbus, M, S, watchdog_ms=0, heartbeat_ms=0).start()
            ctl.send(can.Message(arbitration_id=P.NMT, data=[P.NMT_START, 0], is_extended_id=False))
            time.sleep(0.02)
        try:
            rate, lat = drive(ctl, periods)
        finally:
            if responder == "emulator":
                c = r.totals()
                info = {"work_mean": c["sync_work_us_mean"], "work_max": c["sync_work_us_max"]}
            r.stop()
            ctl.shutdown()
            rbus.shutdown()
    else:
        ctl = can.Bus(interface="bilateral", channel=channel)
        code = ECHO if responder == "echo" else EMULATOR
        proc = subprocess.Popen([sys.executable, "-c", code, "bilateral", channel],
                                stderr=subprocess.PIPE)
        try:
            if responder == "emulator":
                wait_for_boot(ctl)
                ctl.send(can.Message(arbitration_id=P.NMT, data=[P.NMT_START, 0],
                                     is_extended_id=False))
            else:
                time.sleep(0.5)   # the echo has no boot-up message
            time.sleep(0.02)
            rate, lat = drive(ctl, periods)
        finally:
            ctl.send(can.Message(arbitration_id=P.NMT, data=[P.NMT_STOP, 0], is_extended_id=False))
            if responder == "emulator":
                proc.terminate()
            try:
                _, err = proc.communicate(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                _, err = proc.communicate()
            ctl.shutdown()
        for line in err.decode().splitlines():
            if "SYNC work mean" in line:
                w = line.split("SYNC work mean ")[1].split()
                info = {"work_mean": float(w[0]), "work_max": float(w[3])}
    return {"rate": rate, "p50": pct(lat, 0.5), "p99": pct(lat, 0.99), "max": max(lat), **info}


def c_controller_run(periods: int) -> dict | None:
    """`bilateral simulate hil/rig.yaml` (C loop, can driver, lock-step) against `bilateral hil`."""
    rig = os.path.join(os.path.dirname(__file__), "..", "hil", "rig.yaml")
    try:
        from bilateral import _rt, sim
        if not hasattr(_rt.Loop, "attach_can"):
            return None
        cfg = config.load(rig)
    except Exception:  # noqa: BLE001 - no rig or no CAN in this build: skip, do not fail
        return None
    channel = f"bench-{uuid.uuid4().hex[:8]}"
    proc = subprocess.Popen([sys.executable, "-c", EMULATOR, "bilateral", channel],
                            stderr=subprocess.PIPE)
    try:
        probe = can.Bus(interface="bilateral", channel=channel)
        wait_for_boot(probe)
        probe.shutdown()
        cfg = config.load(rig, [f"can.channel={channel}"])
        # set-up (SDO, enable) is in the first call; time the second
        sim.run(cfg, n_periods=10)
        t0 = time.perf_counter()
        sim.run(cfg, n_periods=periods)
        total = time.perf_counter() - t0
    finally:
        proc.terminate()
        proc.communicate(timeout=5)
    return {"rate": periods / total, "total_s": total}


def paced_run(responder: str, periods: int, period: float, wait: float) -> dict:
    """Real-time pacing over the bilateral bus: SYNC every ``period`` (busy-wait to the
    deadline, as the loop's spin mode does), TPDOs awaited at most ``wait``; the emulator on
    the wall clock.  Counts the periods whose TPDOs came late and the longest run of them
    (the C driver faults after can.tpdo_missing_limit in a row)."""
    channel = f"bench-{uuid.uuid4().hex[:8]}"
    code = ECHO if responder == "echo" else EMULATOR.replace(
        '"--watchdog-ms", "0", "--heartbeat-ms", "0"', '"--wallclock"')
    ctl = can.Bus(interface="bilateral", channel=channel)
    proc = subprocess.Popen([sys.executable, "-c", code, "bilateral", channel],
                            stderr=subprocess.PIPE)

    def mk(cid, data):
        return can.Message(arbitration_id=cid, data=data, is_extended_id=False)

    want = {P.TPDO1_BASE + M, P.TPDO1_BASE + S}
    late = run = longest = 0
    try:
        if responder == "echo":
            time.sleep(0.5)
        else:
            wait_for_boot(ctl)
        ctl.send(mk(P.NMT, bytes((P.NMT_START, 0))))
        time.sleep(0.02)
        t_next = time.monotonic() + period
        for k in range(periods):
            while time.monotonic() < t_next:
                pass
            t_next = max(t_next + period, time.monotonic())
            for n in (M, S):
                ctl.send(mk(P.RPDO1_BASE + n, P.RPDO1.pack(P.CW_ENABLE_OPERATION, 0,
                                                         P.sync_counter(k - 1) if k else 0)))
            deadline = time.monotonic() + wait
            ctl.send(mk(P.SYNC, bytes((P.sync_counter(k),))))
            got = set()
            while got != want and (left := deadline - time.monotonic()) > 0:
                m = ctl.recv(left)
                if m is not None and m.arbitration_id in want:
                    got.add(m.arbitration_id)
            if got == want:
                run = 0
            else:
                late, run = late + 1, run + 1
                longest = max(longest, run)
                while ctl.recv(0) is not None:   # the late ones are stale next period
                    pass
    finally:
        ctl.send(mk(P.NMT, bytes((P.NMT_STOP, 0))))
        if responder == "emulator":
            proc.terminate()
        try:
            proc.communicate(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
        ctl.shutdown()
    return {"late": late, "longest": longest}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bus", choices=("virtual", "bilateral", "both"), default="both")
    ap.add_argument("--periods", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    cfg = config.load("paper-experiment", ["controller.actuation=next_sample"])
    print(f"python {platform.python_version()}, {os.cpu_count()} CPUs, python-can "
          f"{can.__version__}; {a.periods} periods x {a.repeats} repeats, medians")
    kinds = ("virtual", "bilateral") if a.bus == "both" else (a.bus,)
    for kind in kinds:
        if kind == "bilateral":
            try:
                can.Bus(interface="bilateral", channel=f"probe-{uuid.uuid4().hex[:6]}").shutdown()
            except Exception as e:  # noqa: BLE001 - any failure means: not available
                print(f"bilateral: not available ({e})")
                continue
        res = {}
        for responder in ("echo", "emulator"):
            runs = [one_run(kind, responder, a.periods, cfg) for _ in range(a.repeats)]
            res[responder] = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
        for responder, r in res.items():
            extra = (f"; emulator's own SYNC work mean {r['work_mean']:.0f} us, max "
                     f"{r['work_max']:.0f} us" if "work_mean" in r else "")
            print(f"{kind:9s} {responder:8s} {r['rate']:8.0f} periods/s   SYNC->TPDOs p50 "
                  f"{r['p50']:6.0f} us  p99 {r['p99']:6.0f} us  max {r['max']:7.0f} us{extra}")
        ratio = res["emulator"]["rate"] / res["echo"]["rate"]
        print(f"{kind:9s} emulator / echo rate: {ratio:.2f}")
    if "bilateral" in kinds:
        for responder in ("echo", "emulator"):
            runs = [paced_run(responder, a.periods, 0.001, 600e-6) for _ in range(a.repeats)]
            print(f"bilateral paced 1 kHz, TPDO wait 600 us, {responder:8s}: late periods "
                  f"{statistics.median(r['late'] for r in runs):.0f}/{a.periods} (runs: "
                  f"{', '.join(str(r['late']) for r in runs)}), longest run of late "
                  f"{max(r['longest'] for r in runs)}")
        rates = [c_controller_run(a.periods) for _ in range(a.repeats)]
        if all(rates):
            print(f"bilateral C loop (bilateral simulate hil/rig.yaml) vs emulator subprocess: "
                  f"{statistics.median(r['rate'] for r in rates):.0f} periods/s")
        else:
            print("bilateral C loop: can driver not built, skipped")


if __name__ == "__main__":
    main()
