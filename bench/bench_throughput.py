"""Throughput around the loop (issue 16): `simulate` end to end against the loop alone, the
trace writer against the Python reference and against zstd on the same bytes, and the noise.

    python bench/bench_throughput.py [--repeats 3] [--seconds 3000]

- loop: Loop.run alone, paper-experiment at 1 kHz over the very periods the simulate figure
  counts (from 10 s to --seconds: the run's rate changes along it), and paper-simulation.
- simulate: `bilateral simulate paper-experiment --set period=0.001` as a user runs it (a new
  process), with its trace (lz4, the default, and zstd) and without; the fixed costs
  (imports, the gate, start-up) are removed by timing a run of --seconds and one of 10 s:
  (N_long - N_short) / (t_long - t_short).  Against the loop alone, in the same run.  Also
  the CPU time of every thread a period (the child's rusage): what the machine's cores share.
- trace writing: 600 000 rows of that run through TraceWriter with the C encoder (chunks
  compressed in line, and on 2 worker threads as `simulate` does, zstd and lz4), with the
  numpy reference, and zstd level 1 (the writer's) and lz4 compressing the very message
  bytes alone, one thread: the physical limit of a trace written with one core; CRC-32 of
  them with zlib and zlib-ng.
- summary: the run summary (`RunSummary.update`) over those rows, fed in sim.BATCH's 4 096
  rows and in simulate's own batch (SIMULATE_BATCH_BYTES): its fixed Python per batch.
- noise: normal draws a second, the ziggurat (_rt.gauss) against numpy's Generator; and the
  loop's cost of its noise (paper-experiment at its 3 ms with and without
  sensors.force.noise_std).
Medians of REPEATS, interleaved.  Not a test: the machine is shared.
"""

from __future__ import annotations

import argparse
import io
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import zlib

import lz4.frame
import numpy as np
import zstandard
from zlib_ng import zlib_ng

from bilateral import _rt, config, record, sim
from bilateral.cli.simulate import SIMULATE_BATCH_BYTES
from bilateral.inspect import summary
from bilateral.trace import TraceWriter

PY = [sys.executable, "-m", "bilateral.cli"]


def loop_rate(cfg, n: int = 500_000, skip: int = 1000) -> float:
    """Loop.run's periods a second over periods [skip, skip + n) of cfg's run."""
    loop = sim.make_loop(cfg)
    # in batches that stay in cache, as bench_loop.py runs it: a 500 000-row buffer (144 MB)
    # made the loop wait on memory and the baseline ran slower than `simulate` itself
    chunk = min(n, sim.BATCH)
    out = np.empty((chunk, record.stride(cfg.joints)))
    done = 0
    while done < skip:
        m = min(chunk, skip - done)
        loop.run(out[:m], m)
        done += m
    t = time.perf_counter()
    done = 0
    while done < n:
        m = min(chunk, n - done)
        loop.run(out[:m], m)
        done += m
    return n / (time.perf_counter() - t)


def simulate_time(seconds: float, trace: str | None, d: str) -> tuple[float, float]:
    """Wall and CPU seconds (all threads) of one `simulate`; trace: its compression."""
    args = PY + ["simulate", "paper-experiment", "--set", "period=0.001", "--set",
                 f"duration={seconds:g}", "-q"]
    args += ["--out", f"{d}/t.mcap", "--compression", trace] if trace else ["--no-trace"]
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    subprocess.run(args, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def write_rate(rows, **kw) -> float:
    t = time.perf_counter()
    with TraceWriter(io.BytesIO(), n_joints=1, config_name="b", config_hash="b",
                     config_yaml="", chunk_seconds=5.0, **kw) as w:
        for i in range(0, len(rows), sim.BATCH):
            w.write(rows[i:i + sim.BATCH])
    return len(rows) / (time.perf_counter() - t)


def summary_rate(cfg, rows, batch: int) -> float:
    """Rows a second through the run summary, fed `batch` rows at a time."""
    acc = summary.for_config(cfg)
    t = time.perf_counter()
    for i in range(0, len(rows), batch):
        acc.update(rows[i:i + batch])
    return len(rows) / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=3000.0)
    a = ap.parse_args()
    exp = config.load("paper-experiment", ["period=0.001", f"duration={a.seconds:g}"])
    # the noise's cost at the preset's own period: at 1 kHz the noisy force also makes the
    # wall contact chatter, which costs the plant's sub-steps, not the generator
    noisy = config.load("paper-experiment", ["duration=3000"])
    quiet = config.with_overrides(noisy, ["sensors.force.noise_std=0"])
    simu = config.load("paper-simulation", ["duration=1000"])
    rows = sim.run(config.with_overrides(exp, ["duration=600"]), n_periods=600_000)
    sim_batch = SIMULATE_BATCH_BYTES // (8 * record.stride(exp.joints))
    enc = TraceWriter(io.BytesIO(), n_joints=1, config_name="b", config_hash="b",
                      config_yaml="")._c_encoder
    blob = enc.encode(rows)
    z = zstandard.ZstdCompressor(level=1)
    r: dict[str, list[float]] = {k: [] for k in (
        "loop_exp", "loop_sim", "loop_noisy", "loop_quiet", "sim_lz4", "sim_zstd",
        "sim_notrace", "cpu_lz4", "cpu_zstd", "cpu_notrace", "w_c", "w_c2", "w_lz4", "w_py",
        "zstd", "lz4", "crc_zlib", "crc_ng", "zig", "numpy", "sum_small", "sum_big")}
    normals = np.empty(2_000_000)
    gen = np.random.default_rng(1)
    with tempfile.TemporaryDirectory() as d:
        for rep in range(a.repeats):
            # the same periods the long simulate adds to the short one
            r["loop_exp"].append(loop_rate(exp, round(a.seconds * 1000) - 10_000, 10_000))
            r["loop_noisy"].append(loop_rate(noisy))
            r["loop_quiet"].append(loop_rate(quiet))
            r["loop_sim"].append(loop_rate(simu))
            n_long, n_short = round(a.seconds * 1000), 10_000
            for key, trace in (("lz4", "lz4"), ("zstd", "zstd"), ("notrace", None)):
                w_short, c_short = simulate_time(10, trace, d)
                w_long, c_long = simulate_time(a.seconds, trace, d)
                r["sim_" + key].append((n_long - n_short) / (w_long - w_short))
                # CPU-seconds (every thread) a period: what two cores must share
                r["cpu_" + key].append((c_long - c_short) / (n_long - n_short) * 1e9)
            r["w_c"].append(write_rate(rows))
            r["w_c2"].append(write_rate(rows, compress_threads=2))
            r["w_lz4"].append(write_rate(rows, compress_threads=2, compression="lz4"))
            r["w_py"].append(write_rate(rows, encoder="python"))
            r["sum_small"].append(summary_rate(exp, rows, sim.BATCH))
            r["sum_big"].append(summary_rate(exp, rows, sim_batch))
            for key, fn in (("zstd", z.compress), ("lz4", lz4.frame.compress)):
                t = time.perf_counter()
                for i in range(0, len(blob), 1 << 20):
                    fn(blob[i:i + (1 << 20)])
                r[key].append(len(rows) / (time.perf_counter() - t))
            for key, crc in (("crc_zlib", zlib.crc32), ("crc_ng", zlib_ng.crc32)):
                t = time.perf_counter()
                crc(blob)
                r[key].append(len(blob) / (time.perf_counter() - t) / 1e3)   # GB/s, as M/s
            t = time.perf_counter()
            _rt.gauss(1, 2, normals)
            r["zig"].append(len(normals) / (time.perf_counter() - t))
            t = time.perf_counter()
            gen.standard_normal(out=normals)
            r["numpy"].append(len(normals) / (time.perf_counter() - t))
            print(f"repeat {rep + 1}: " + ", ".join(
                f"{k} {v[-1]:.0f} ns" if k.startswith("cpu_") else f"{k} {v[-1] / 1e6:.2f}"
                for k, v in r.items()) + " (M/s; crc GB/s)", flush=True)
    m = {k: statistics.median(v) for k, v in r.items()}
    print()
    print(f"loop alone, paper-experiment 1 kHz, periods 10 s to {a.seconds:g} s: "
          f"{m['loop_exp'] / 1e6:.2f} M periods/s ({1e9 / m['loop_exp']:.0f} ns)")
    print(f"paper-experiment at its 3 ms: {m['loop_noisy'] / 1e6:.2f} M periods/s, without its "
          f"noise {m['loop_quiet'] / 1e6:.2f} M/s: the noise costs "
          f"{1e9 / m['loop_noisy'] - 1e9 / m['loop_quiet']:.0f} ns a period (two draws)")
    print(f"loop alone, paper-simulation: {m['loop_sim'] / 1e6:.2f} M periods/s "
          f"({1e9 / m['loop_sim']:.0f} ns); goal 25 M/s")
    for key in ("lz4", "zstd"):
        print(f"simulate end to end with its trace ({key}): {m['sim_' + key] / 1e6:.2f} M "
              f"periods/s, {m['sim_' + key] / m['loop_exp']:.2f}x the loop (goal 0.25x, 2 M/s); "
              f"{m['cpu_' + key]:.0f} CPU-ns a period over all threads")
    print(f"simulate end to end without a trace: {m['sim_notrace'] / 1e6:.2f} M periods/s, "
          f"{m['sim_notrace'] / m['loop_exp']:.2f}x the loop (goal 0.5x); "
          f"{m['cpu_notrace']:.0f} CPU-ns a period")
    print(f"trace writing, C encoder: {m['w_c'] / 1e6:.2f} M rows/s in line (zstd), "
          f"{m['w_c2'] / 1e6:.2f} M rows/s with 2 compression threads (zstd), "
          f"{m['w_lz4'] / 1e6:.2f} (lz4); Python reference {m['w_py'] / 1e6:.2f} M rows/s "
          f"(C in line / Python {m['w_c'] / m['w_py']:.2f}x)")
    print(f"compression alone on the same bytes, one thread ({len(blob) / len(rows):.0f} bytes "
          f"a row): zstd level 1 {m['zstd'] / 1e6:.2f} M rows/s (C writer in line / zstd "
          f"{m['w_c'] / m['zstd']:.2f}x), lz4 {m['lz4'] / 1e6:.2f} M rows/s")
    print(f"CRC-32 of those bytes: zlib {m['crc_zlib'] / 1e6:.1f} GB/s, zlib-ng (the writer's "
          f"and the sequential read's) {m['crc_ng'] / 1e6:.1f} GB/s "
          f"({m['crc_ng'] / m['crc_zlib']:.1f}x)")
    print(f"run summary: {1e9 / m['sum_small']:.0f} ns a row in sim.BATCH's {sim.BATCH} rows, "
          f"{1e9 / m['sum_big']:.0f} ns in simulate's {sim_batch} "
          f"({m['sum_big'] / m['sum_small']:.2f}x)")
    print(f"normals: ziggurat {m['zig'] / 1e6:.0f} M/s, numpy Generator {m['numpy'] / 1e6:.0f} "
          f"M/s ({m['zig'] / m['numpy']:.2f}x)")


if __name__ == "__main__":
    main()
