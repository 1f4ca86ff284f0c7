"""The live view's cost and latency: `bilateral run --live` in process, with 0, 1 and 5
subscribed clients, in the same run.

    python bench/bench_live.py [--seconds 10] [--repeats 3]

- latency: sample to client, at live.rate 200 Hz (paper-experiment at 1 kHz: bins of 10
  periods): a message's receive time (CLOCK_MONOTONIC) minus its sample's time (the loop's
  t_start_ns + t).  The "max" message of a bin carries the bin's last sample, so its latency
  is the view's delay behind the loop; the "min" message carries the first (add the bin).
- loop timing with 0, 1 and 5 clients reading everything (and 1 client that subscribes and
  never reads), interleaved, REPEATS times: overruns and wake-latency p99 per run, medians;
  the spread of the 0-client runs is the noise the others are judged against.
Not a test: the machine is shared and pauses 1-30 ms a second.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

from foxglove_client import FoxgloveClient

from bilateral import config
from bilateral.live import LiveOptions
from bilateral.live.decimate import bin_periods
from bilateral.rt.supervisor import RunOptions, Supervisor


def one_run(seconds: float, clients: int, stuck: bool = False) -> dict:
    cfg = config.load("paper-experiment", ["period=0.001", "rt.lock_memory=false",
                                           "live.rate=200"])
    out: dict = {"lat_hi": [], "lat_all": []}
    stop = threading.Event()

    def reader(c: FoxgloveClient) -> None:
        while not stop.is_set():
            c.pump(timeout=0.2)

    def hook(sup: Supervisor) -> None:
        assert sup.live is not None and sup.rt is not None
        t0 = sup.rt.status()["t_start_ns"]
        cs = [FoxgloveClient(sup.live.url) for _ in range(clients)]
        threads = []
        for c in cs:
            c.subscribe()
            if not stuck:
                threads.append(threading.Thread(target=reader, args=(c,), daemon=True))
                threads[-1].start()
        out["clients"], out["threads"], out["t0"] = cs, threads, t0

    with tempfile.TemporaryDirectory() as d:
        opts = RunOptions(out=Path(d) / "r.mcap", duration=seconds, status=False,
                          socket_path=os.path.join(d, "s.sock"), on_running=hook,
                          live=LiveOptions("127.0.0.1", 0))
        sup = Supervisor(cfg, opts, log=lambda m: None)
        sup.run()
    stop.set()
    for th in out.get("threads", []):
        th.join(5)
    loop = sup.result["loop"]
    res = {"overruns": loop["overruns"], "p99": loop["latency_us_p99"],
           "p50": loop["latency_us_p50"], "periods": loop["periods"]}
    if clients and not stuck:
        c = out["clients"][0]
        timing = next(s for s, cid in c.subscriptions.items()
                      if c.channels[cid]["topic"] == "/loop/timing")
        msgs = [m for m in c.messages if m.subscription == timing]
        lat = np.array([(m.received_ns - out["t0"] - m.log_time) / 1e3 for m in msgs])
        # LoopTiming's first field is k: the "max" message of a bin has its last k
        n_bin = bin_periods(cfg.period, cfg.live.rate)
        last = np.array([int.from_bytes(m.payload[:8], "little") % n_bin == n_bin - 1
                         for m in msgs], bool)
        hi = lat[last]
        res["lat_hi"] = np.percentile(hi, [50, 99]).tolist() if len(hi) else None
        res["lat_all"] = np.percentile(lat, [50, 99]).tolist() if len(lat) else None
        res["messages"] = len(lat)
    for c in out.get("clients", []):
        c.close()
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    cases = [("no client", 0, False), ("1 client", 1, False), ("5 clients", 5, False),
             ("1 stuck client", 1, True)]
    runs: dict[str, list[dict]] = {name: [] for name, _, _ in cases}
    for r in range(a.repeats):
        for name, n, stuck in cases:
            res = one_run(a.seconds, n, stuck)
            runs[name].append(res)
            print(f"repeat {r + 1} {name:15s} overruns {res['overruns']:3d}  wake p50 "
                  f"{res['p50']:.0f} us p99 {res['p99']:.0f} us"
                  + (f"  sample->client (bin's last sample) p50 {res['lat_hi'][0]:.0f} us "
                     f"p99 {res['lat_hi'][1]:.0f} us over {res['messages']} messages"
                     if res.get("lat_hi") else ""), flush=True)
    print()
    base = runs["no client"]
    for name, _, _ in cases:
        rs = runs[name]
        ov = [x["overruns"] for x in rs]
        p99 = [x["p99"] for x in rs]
        line = (f"{name:15s} overruns median {statistics.median(ov):g} (range {min(ov)}-"
                f"{max(ov)}), wake p99 median {statistics.median(p99):.0f} us (range "
                f"{min(p99):.0f}-{max(p99):.0f}), p99 / no client "
                f"{statistics.median(p99) / statistics.median([x['p99'] for x in base]):.2f}")
        print(line)
    hi = [x["lat_hi"] for x in runs["1 client"] if x.get("lat_hi")]
    al = [x["lat_all"] for x in runs["1 client"] if x.get("lat_all")]
    if hi:
        print(f"sample -> client at 200 Hz (1 client), medians of {len(hi)} runs: the bin's last "
              f"sample p50 {statistics.median(h[0] for h in hi) / 1e3:.2f} ms, p99 "
              f"{statistics.median(h[1] for h in hi) / 1e3:.2f} ms; every message p50 "
              f"{statistics.median(h[0] for h in al) / 1e3:.2f} ms, p99 "
              f"{statistics.median(h[1] for h in al) / 1e3:.2f} ms")


if __name__ == "__main__":
    main()
