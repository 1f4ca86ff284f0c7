"""`bilateral identify`'s fit time (issue 17: 10 s of data at 1 kHz in under 1 s), and the
recovery table of docs/identify.md.

    python bench/bench_identify.py [--repeats 5] [--table]

- fit: identify.fit.fit on 10 000 samples of the paper motor (a lock-step identification
  run), against one simulation of the model over the same samples (fit.simulate, a scipy
  lfilter): the fit costs that many model evaluations.  Also with --friction and --delay 10.
- --table: recovery error of gain and time constant over masses 1e-3..10 and time constants
  0.01..10 s, 5 seeds each, as a markdown table.
Medians of REPEATS.  Not a test: the machine is shared.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

from bilateral import config, record, sim
from bilateral.identify import fit

QUANTUM = 2 * math.pi / 4096


def run(mass: float, tau: float, seed: int, duration: float = 10.0):
    K = tau / mass
    cfg = config.load("paper-experiment", [
        "identify.side=master", f"duration={duration}", "period=0.001",
        f"plant.master.gain={K}", f"plant.master.time_constant={tau}",
        f"identify.excitation.amplitude={min(4.0, 60.0 / K)}", f"identify.excitation.seed={seed}",
        f"plant.master.q0={0.37 * QUANTUM * seed}"])
    rows = sim.run(cfg)
    i = record.index
    return rows[:, i("applied", "master", 0, 1)], rows[:, i("q_meas", "master", 0, 1)], K


def timed(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--table", action="store_true")
    a = ap.parse_args()
    u, y, _ = run(0.0629, 1.217, 1)
    one = timed(lambda: fit.simulate(19.34, 1.217, 0.001, u), a.repeats * 20)
    for label, kw in (("plain", {}), ("--friction", {"friction": True}),
                      ("--delay 10", {"delay": 10})):
        t = timed(lambda kw=kw: fit.fit(u, y, 0.001, quantum=QUANTUM, **kw), a.repeats)
        print(f"fit {label:<11} 10 s at 1 kHz: {t * 1e3:7.1f} ms (goal < 1000 ms), "
              f"{t / one:6.0f}x one model simulation ({one * 1e3:.2f} ms)")
    if not a.table:
        return
    masses = (1e-3, 1e-2, 0.1, 1.0, 10.0)
    taus = (0.01, 0.1, 1.0, 10.0)
    print("\n| mass \\ time constant | " + " | ".join(f"{t:g} s" for t in taus) + " |")
    print("|---" * (len(taus) + 1) + "|")
    for m in masses:
        cells = []
        for tau in taus:
            errs = []
            try:
                for seed in range(1, 6):
                    uu, yy, K = run(m, tau, seed)
                    f = fit.fit(uu, yy, 0.001, quantum=QUANTUM)
                    errs.append(max(abs(f.gain / K - 1), abs(f.time_constant / tau - 1)))
                cells.append(f"{100 * max(errs):.2g}%")
            except fit.NotIdentifiable as e:
                cells.append("refused: " + str(e).split(";")[0].split(":")[0][:40])
        print(f"| {m:g} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
