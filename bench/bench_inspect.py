"""`bilateral inspect` on long traces: time and peak memory, against reading alone.

    python bench/bench_inspect.py [--hours 1] [--runs 3] [--keep DIR]

Makes a 1 kHz trace of ``--hours`` (paper-experiment at T = 1 ms; an hour is 3.6 M periods)
and one a tenth as long, then runs each of these in a fresh process, ``--runs`` times:

  inspect    `bilateral inspect TRACE --json` (the whole summary, as a user runs it)
  plot       the same with `--plot` (the streamed min/max envelope and the figure)
  read       trace.iter_rows over the file and nothing else (the decoding baseline)
  import     `import bilateral.inspect.report` and exit (the memory every process starts with)
  check      (with --check, once) trace.check.check: the indexed read by mcap's own library
             plus the sequential one

and prints the median wall time and peak RSS of each, the inspect/read time ratio, and the
peak RSS of the long trace against the short one (bounded memory: about 1x, not 10x).
No figure is asserted anywhere; they are for reading.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PY = sys.executable

CHILD = r"""
import resource, sys, time
what, path = sys.argv[1], sys.argv[2]
t0 = time.perf_counter()
if what in ("inspect", "plot"):
    import contextlib, io, os, tempfile
    from bilateral.cli import main
    extra = ["--plot", os.path.join(tempfile.mkdtemp(), "p.png")] if what == "plot" else []
    with contextlib.redirect_stdout(io.StringIO()):
        rc = main(["inspect", path, "--json", *extra])
    assert rc == 0, rc
elif what == "check":
    from bilateral.trace import check as trace_check
    assert not trace_check.check(path).damaged
elif what == "read":
    from bilateral.trace import iter_rows
    n = sum(len(b) for b in iter_rows(path))
else:
    import bilateral.inspect.report
dt = time.perf_counter() - t0
print(dt, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def make_trace(path: Path, seconds: float) -> None:
    if path.exists():
        return
    t0 = time.perf_counter()
    subprocess.run([PY, "-m", "bilateral.cli", "simulate", "paper-experiment",
                    "--set", "period=0.001", "--set", f"duration={seconds:g}",
                    "--out", str(path), "-q"], check=True, stdout=subprocess.DEVNULL)
    print(f"made {path.name}: {seconds:g} s at 1 kHz, {path.stat().st_size / 1e6:.0f} MB, "
          f"in {time.perf_counter() - t0:.1f} s", flush=True)


def measure(what: str, path: Path, runs: int) -> tuple[float, float]:
    times, rss = [], []
    for _ in range(runs):
        out = subprocess.run([PY, "-c", CHILD, what, str(path)], check=True,
                             capture_output=True, text=True).stdout.split()
        times.append(float(out[0]))
        rss.append(int(out[1]) / 1024)  # KiB -> MiB
    return statistics.median(times), statistics.median(rss)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--keep", help="directory to keep (and reuse) the traces in")
    ap.add_argument("--check", action="store_true",
                    help="also time `inspect --check`'s integrity check (once, long trace)")
    args = ap.parse_args()
    tmp = None
    if args.keep:
        d = Path(args.keep)
        d.mkdir(parents=True, exist_ok=True)
    else:
        tmp = tempfile.TemporaryDirectory()
        d = Path(tmp.name)
    seconds = args.hours * 3600
    long_, short = d / f"inspect-{seconds:g}s.mcap", d / f"inspect-{seconds / 10:g}s.mcap"
    make_trace(long_, seconds)
    make_trace(short, seconds / 10)

    res = {}
    for name, path in (("long", long_), ("short", short)):
        for what in ("inspect", "plot", "read", "import"):
            res[name, what] = measure(what, path, args.runs)
    periods = round(seconds * 1000)
    print(f"\nmedian of {args.runs} fresh processes each, 1 kHz traces")
    print(f"{'':24}{'time s':>9}{'peak RSS MiB':>14}")
    for name, label in (("long", f"{periods / 1e6:g} M periods"),
                        ("short", f"{periods / 1e7:g} M periods")):
        for what in ("inspect", "plot", "read", "import"):
            t, r = res[name, what]
            print(f"{label + ' ' + what:24}{t:9.2f}{r:14.0f}")
    ti, ri = res["long", "inspect"]
    tr, _ = res["long", "read"]
    _, r_short = res["short", "inspect"]
    _, r_import = res["long", "import"]
    tp, rp = res["long", "plot"]
    _, rp_short = res["short", "plot"]
    print(f"\ninspect {periods / 1e6:g} M periods: {ti:.2f} s (goal < 10 s), "
          f"{periods / ti / 1e6:.2f} M periods/s")
    print(f"inspect / read-only time: {ti / tr:.2f}x")
    print(f"peak RSS, {periods / 1e6:g} M vs {periods / 1e7:g} M periods: {ri:.0f} vs "
          f"{r_short:.0f} MiB ({ri / r_short:.2f}x for 10x the periods); "
          f"{ri - r_import:.0f} MiB above the import baseline")
    print(f"with --plot: {tp:.2f} s, peak RSS {rp:.0f} vs {rp_short:.0f} MiB "
          f"({rp / rp_short:.2f}x for 10x the periods)")
    if args.check:
        tc, rc = measure("check", long_, 1)
        print(f"integrity check alone ({periods / 1e6:g} M periods, both reads): {tc:.1f} s, "
              f"peak RSS {rc:.0f} MiB")
    if tmp:
        tmp.cleanup()


if __name__ == "__main__":
    os.environ.setdefault("PYTHONHASHSEED", "0")
    main()
