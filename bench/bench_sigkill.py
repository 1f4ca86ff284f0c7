"""How much of a run a SIGKILL loses: the bound on trace loss in docs/traces.md, measured.

    python bench/bench_sigkill.py [--runs 10] [--config paper-experiment]

Each run starts `bilateral run CONFIG --duration 0`, waits a random 1.5-4 s, asks the loop
over the control socket how many periods it has done, SIGKILLs the process at once, and
reads the staging file it left with the damage-tolerant reader.  Lost = periods the loop had
done (at the status reply, so a slight underestimate: the kill follows within about a
millisecond) minus the periods in the trace.  Prints each run and the median and maximum,
in periods and seconds.
"""

from __future__ import annotations

import argparse
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bilateral import config
from bilateral.rt.control_client import request
from bilateral.trace.reader import iter_rows


def status(path: str) -> dict:
    return request(path, {"cmd": "status"}, timeout=5)["status"]


def one(cfg_name: str, d: Path, i: int, rng: random.Random) -> tuple[int, int]:
    sock = str(d / f"s{i}.sock")
    out = d / f"k{i}.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "bilateral.cli", "run", cfg_name,
                             "--duration", "0", "--out", str(out), "--socket", sock, "-q"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        end = time.monotonic() + 30
        while not Path(sock).exists() and time.monotonic() < end:
            time.sleep(0.05)
        time.sleep(rng.uniform(1.5, 4.0))
        done = status(sock)["periods"]
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    last = -1
    for rows in iter_rows(str(out) + ".partial"):
        if len(rows):
            last = max(last, int(rows[:, 0].max()))
    return done, last + 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--config", default="paper-experiment")
    args = ap.parse_args()
    T = config.load(args.config).period
    rng = random.Random(1)
    lost = []
    with tempfile.TemporaryDirectory() as td:
        for i in range(args.runs):
            done, kept = one(args.config, Path(td), i, rng)
            lost.append(done - kept)
            print(f"run {i}: loop at {done} periods, trace kept {kept}: lost {done - kept} "
                  f"({(done - kept) * T * 1e3:.0f} ms)")
    print(f"lost per SIGKILL over {args.runs} runs at T = {T * 1e3:g} ms: median "
          f"{statistics.median(lost):.0f} periods ({statistics.median(lost) * T:.3f} s), "
          f"max {max(lost)} periods ({max(lost) * T:.3f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
