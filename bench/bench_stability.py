"""Speed of the exact stability analysis.

    python bench/bench_stability.py

Baselines in the same run: one spectral-radius evaluation (what every scan point costs), and
the 60x60 map on one process (against the pool on every core).
"""

from __future__ import annotations

import os
import statistics
import time

from bilateral import config
from bilateral.analysis import maps as stability_map
from bilateral.analysis import stability

REPEATS = 5


def median_time(fn, repeats=REPEATS):
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def main():
    for preset in ("paper-experiment", "paper-simulation"):
        cfg = config.load(preset)
        loop = stability.LinearLoop.from_config(cfg)
        one = median_time(lambda loop=loop, cfg=cfg:
                          stability.spectral_radius(loop, cfg.period, "released-free"), 50)
        full = median_time(lambda cfg=cfg: stability.limits(cfg))
        print(f"{preset}: exact T_max, all {len(loop.modes())} modes: {full * 1e3:7.1f} ms "
              f"(one spectral radius {one * 1e6:.0f} us; {full / one:.0f} evaluations' worth)")

    cfg = config.load("paper-experiment")
    ax = stability_map.Axis("period", 0.0005, 0.02, 60)
    ay = stability_map.Axis("controller.kp", 0.5, 20, 60)
    t0 = time.perf_counter()
    stability_map.map_2d(cfg, ax, ay)
    pooled = time.perf_counter() - t0
    t0 = time.perf_counter()
    for i in range(ax.n):
        for j in range(ay.n):
            stability_map._point_2d((cfg, ax, ay, i, j))
    serial = time.perf_counter() - t0
    print(f"60x60 map (period x kp), pool of {os.cpu_count()}: {pooled:6.2f} s; "
          f"one process: {serial:6.2f} s; speed-up {serial / pooled:.2f}x")


if __name__ == "__main__":
    main()
