"""Closed-loop speed of the C core against its Python twin and scipy.signal.lsim.

    python bench/bench_loop.py

Prints medians of several repetitions measured in this run, and the ratios.  Not a test:
no pass/fail, because the machines are shared and noisy.
"""

from __future__ import annotations

import platform
import statistics
import time

import numpy as np
from scipy import signal

from bilateral import _rt, config, model, record, reference

REPEATS = 5


def median_rate(fn, n):
    rates = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        fn()
        rates.append(n / (time.perf_counter() - t0))
    return statistics.median(rates)


def c_rate(spec, n, batch=4096):  # sim.BATCH: a batch of records stays in cache
    loop = _rt.Loop(spec)
    stride = loop.stride
    out = np.empty(batch * stride)

    def go():
        loop.reset()
        left = n
        while left:
            k = min(batch, left)
            loop.run(out, k)
            left -= k

    return median_rate(go, n)


def twin_rate(spec, n):
    loop = reference.Loop(spec)
    out = np.empty(n * loop.stride)

    def go():
        loop.reset()
        loop.run(out, n)

    return median_rate(go, n)


def lsim_rate(cfg, n):
    p = cfg.plant.master
    a, b = model.side_matrices(p.mass, p.damping, 0.0, 0.0)
    sys_ = signal.StateSpace(a, b.reshape(2, 1), np.eye(2), np.zeros((2, 1)))
    t = np.arange(n) * cfg.period
    u = np.sin(t)
    return median_rate(lambda: signal.lsim(sys_, u, t, interp=False), n)


def main():
    print(f"machine: {platform.machine()} {platform.processor() or ''} "
          f"python {platform.python_version()}")
    for preset in ("paper-simulation", "paper-experiment"):
        cfg = config.load(preset)
        spec = model.loop_spec(cfg)
        c = c_rate(spec, 3_000_000)
        py = twin_rate(spec, 30_000)
        ls = lsim_rate(cfg, 300_000)
        print(f"\n{preset} (1 joint per side, {record.stride(1)} values a record)")
        print(f"  C loop          {c / 1e6:8.2f} M periods/s   ({1e9 / c:6.1f} ns a period)")
        print(f"  Python twin     {py / 1e6:8.4f} M periods/s   ({1e9 / py:6.0f} ns a period)")
        print(f"  scipy lsim      {ls / 1e6:8.4f} M steps/s     (plant alone, one side)")
        print(f"  C / twin        {c / py:8.1f} x")
        print(f"  C / lsim        {c / ls:8.1f} x")

    # Subnormals: a plant velocity decaying through the subnormal range (v0 = 1e-305 on a
    # free motor) with the loop's software flush on, and with it off.
    cfg = config.load("paper-experiment", ["plant.master.v0=1e-305", "plant.slave.v0=1e-305",
                                           "controller.kp=0", "controller.kd=0",
                                           "operator.stiffness=0", "operator.damping=0",
                                           "operator.force={type: none}",
                                           "sensors.force=null", "sensors.encoder=null",
                                           "controller.velocity=exact",
                                           "controller.filter_cutoff=null"])
    spec = model.loop_spec(cfg)
    on = c_rate(spec, 40_000, batch=40_000)
    spec_off = dict(spec, flush_tiny=0)
    off = c_rate(spec_off, 40_000, batch=40_000)
    print("\nsubnormal states (free motors, v0 = 1e-305, 40 000 periods)")
    print(f"  flush on        {on / 1e6:8.2f} M periods/s")
    print(f"  flush off       {off / 1e6:8.2f} M periods/s")
    print(f"  on / off        {on / off:8.1f} x")


if __name__ == "__main__":
    main()
