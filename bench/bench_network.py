"""The cost per period of the channel model and of the passivity layer in the C loop, against
the plain loop in the same run (issue 14's goal: under 30 % more).

    python bench/bench_network.py

Variants of paper-experiment, each with the same constant delays (d = 4 each way) so that
only the network model differs: the plain loop; a channel with uniform delays in [0, 4]
and Bernoulli loss each way; the same with Gilbert-Elliott loss; the plain loop with TDPA;
the channel and TDPA together.  Medians of REPEATS runs of N periods each, interleaved so a
load change hits every variant alike.  Not a test: no pass/fail.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from bilateral import _rt, config, model

N = 400_000
REPEATS = 7
BATCH = 4096
BASE = ["controller.delay.forward=4", "controller.delay.backward=4", "duration=1200"]
CHANNEL = ["channel.timeout=0.05", "channel.forward.delay.type=uniform",
           "channel.forward.delay.max=4", "channel.backward.delay.type=uniform",
           "channel.backward.delay.max=4", "channel.forward.loss.type=bernoulli",
           "channel.forward.loss.rate=0.05", "channel.backward.loss.type=bernoulli",
           "channel.backward.loss.rate=0.05"]
GILBERT = [s.replace("bernoulli", "gilbert-elliott") for s in CHANNEL
           if not s.endswith("rate=0.05")] + [
    "channel.forward.loss.p_good_bad=0.01", "channel.forward.loss.p_bad_good=0.3",
    "channel.backward.loss.p_good_bad=0.01", "channel.backward.loss.p_bad_good=0.3"]
VARIANTS = {
    "plain loop (d = 4 + 4)": BASE,
    "channel: uniform [0, 4] + Bernoulli": BASE + CHANNEL,
    "channel: uniform [0, 4] + Gilbert-Elliott": BASE + GILBERT,
    "TDPA": BASE + ["controller.passivity=tdpa"],
    "channel + TDPA": BASE + CHANNEL + ["controller.passivity=tdpa"],
}


def one_run(loop, out) -> float:
    loop.reset()
    left = N
    t0 = time.perf_counter()
    while left:
        k = min(BATCH, left)
        loop.run(out, k)
        left -= k
    return N / (time.perf_counter() - t0)


def main() -> None:
    loops = {}
    for name, sets in VARIANTS.items():
        loop = _rt.Loop(model.loop_spec(config.load("paper-experiment", sets)))
        loops[name] = (loop, np.empty(BATCH * loop.stride))
    rates: dict[str, list[float]] = {name: [] for name in VARIANTS}
    for _ in range(REPEATS):
        for name, (loop, out) in loops.items():
            rates[name].append(one_run(loop, out))
    base = statistics.median(rates["plain loop (d = 4 + 4)"])
    print(f"{N} periods x {REPEATS} runs, medians (paper-experiment, C core, lock-step)")
    print(f"{'variant':44s} {'M periods/s':>12s} {'ns/period':>10s} {'cost vs plain':>14s}")
    for name in VARIANTS:
        r = statistics.median(rates[name])
        print(f"{name:44s} {r / 1e6:12.2f} {1e9 / r:10.1f} {100 * (base / r - 1):+13.1f}%")


if __name__ == "__main__":
    main()
