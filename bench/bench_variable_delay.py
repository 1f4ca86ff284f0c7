"""Time of the variable-delay analysis for the rig preset with d in [0, 3] each way.

    python bench/bench_variable_delay.py [--repeats 3]

Prints, as medians of the repeats:
- the LMI (common quadratic Lyapunov function, Clarabel) per exact-analysis mode, timeout
  3 samples each way (16 age pairs on one 20-state system): the solve alone, and the whole
  per-mode check (matrices, reduction, scaling, solve, numpy verification).  At the preset's
  3 ms, released-free has an unstable constant pair, so the check stops before the LMI there
  (it is not timed); at 1 ms every mode runs it and is certified.
- the constant-pair scan: exact T_max of every mode for all 16 pairs (limits.find_limit).
"""

from __future__ import annotations

import argparse
import statistics
import time

from bilateral import config
from bilateral.analysis import variable_delay as vd
from bilateral.analysis.linear_loop import LinearLoop

RANGE = (0, 3)
MAX_AGE = (3, 3)


def median_time(fn, repeats):
    ts, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), out


def lmi_only(loop, T, mode):
    pairs = vd.age_pairs(RANGE, RANGE, MAX_AGE)
    mats, e = vd.mode_matrices(loop, T, mode, pairs, MAX_AGE)
    pre, _ = vd.precondition(vd.balance(vd.reduce(mats, e))[0])
    return lambda: vd.solve_lmi(pre)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    for sets in ([], ["period=0.001"]):
        cfg = config.load("paper-experiment", sets)
        loop = LinearLoop.from_config(cfg)
        T = cfg.period
        print(f"paper-experiment{' --set ' + ' '.join(sets) if sets else ''} "
              f"(T = {T * 1e3:g} ms), ages in [0, 3] x [0, 3], {vd.SOLVER}:")
        for mode in loop.modes():
            full, out = median_time(
                lambda mode=mode, loop=loop, T=T: vd.switched_mode(loop, T, mode, RANGE, RANGE,
                                                                   MAX_AGE, search_cycles=False),
                args.repeats)
            if out["status"] == vd.MODE_UNSTABLE:
                print(f"  {mode:<17} {out['age_pairs']} pairs, {out['states']} states: "
                      f"{out['status']} (age pair {tuple(out['worst_age_pair'])}); no LMI, "
                      f"{full * 1e3:.0f} ms")
                continue
            solve, _ = median_time(lmi_only(loop, T, mode), args.repeats)
            print(f"  {mode:<17} {out['age_pairs']} pairs, {out['states']} states: "
                  f"LMI solve {solve:6.2f} s, whole check {full:6.2f} s: {out['status']}")
    cfg = config.load("paper-experiment")
    loop = LinearLoop.from_config(cfg)
    scan, rows = median_time(lambda: vd.constant_pairs(loop, cfg.period, RANGE, RANGE),
                             args.repeats)
    print(f"constant-pair scan, {len(rows)} pairs x {len(loop.modes())} modes (exact T_max): "
          f"{scan:.2f} s ({scan / len(rows) / len(loop.modes()) * 1e3:.0f} ms per "
          f"find_limit)")


if __name__ == "__main__":
    main()
