"""Trace write/read throughput, against plain ``mcap`` calls on the same bytes.

    PYTHONPATH=src python bench/bench_trace.py [--rows 200000] [--joints 1] [--runs 5]

Prints rows/s (one row = one period = 3 messages), median of the runs:
  write      TraceWriter.write in batches, to a file, incl. close
  baseline   mcap Writer.add_message per message of the same payload bytes, flushing the
             chunk every 0.25 s of log time as the trace does (what a per-message writer costs
             before it has serialised anything)
  read       read_trace
  baseline   mcap reader iter_messages over the same file (records only, no payload decoding)
No timing is asserted; the figures are for reading.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time

import numpy as np
from mcap.reader import make_reader
from mcap.writer import Writer

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
from bilateral import record
from bilateral.trace import TraceWriter, read_trace


def make_rows(n_joints: int, n: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    rows = rng.normal(size=(n, record.stride(n_joints)))
    rows[:, record.index("k")] = np.arange(n)
    rows[:, record.index("t")] = np.arange(n) * 1e-3
    for f in ("wake_latency_ns", "compute_ns", "overruns", "fault", "state"):
        rows[:, record.index(f)] = rng.integers(0, 200, n)
    for side in record.SIDES:
        for j in range(n_joints):
            rows[:, record.index("enc_reg", side, j, n_joints)] = rng.integers(0, 2**32, n)
    return rows


def median_time(fn, runs: int) -> float:
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rows", type=int, default=200_000)
    ap.add_argument("--joints", type=int, default=1)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--batch", type=int, default=5000)
    args = ap.parse_args()
    n, nj = args.rows, args.joints
    rows = make_rows(nj, n)
    tmp = tempfile.mkdtemp(prefix="bench_trace_")
    path = os.path.join(tmp, "trace.mcap")
    base_path = os.path.join(tmp, "baseline.mcap")

    def write_trace() -> None:
        with TraceWriter(path, n_joints=nj, config_name="bench", config_hash="0",
                         config_yaml="") as w:
            for i in range(0, n, args.batch):
                w.write(rows[i:i + args.batch])

    write_trace()
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        msgs = [(c.topic, m.log_time, m.data, m.sequence)
                for _, c, m in reader.iter_messages(log_time_order=False)]

    def write_baseline() -> None:
        with open(base_path, "wb") as f:
            w = Writer(f)
            w.start()
            ids = {}
            for c in summary.channels.values():
                s = summary.schemas[c.schema_id]
                ids[c.topic] = w.register_channel(
                    c.topic, c.message_encoding, w.register_schema(s.name, s.encoding, s.data))
            chunk_start = None
            for topic, t, data, seq in msgs:
                if chunk_start is None:
                    chunk_start = t
                elif t - chunk_start > 250_000_000:
                    w.flush()
                    chunk_start = t
                w.add_message(ids[topic], t, data, t, seq)
            w.finish()

    def read_baseline() -> None:
        with open(path, "rb") as f:
            for _ in make_reader(f).iter_messages(log_time_order=False):
                pass

    t_write = median_time(write_trace, args.runs)
    t_base = median_time(write_baseline, args.runs)
    t_read = median_time(lambda: read_trace(path), args.runs)
    t_rbase = median_time(read_baseline, args.runs)
    assert np.array_equal(read_trace(path).rows, rows)

    size = os.path.getsize(path)
    print(f"trace bench: {n} rows, {nj} joint(s), batch {args.batch}, median of {args.runs}")
    print(f"  file {size / 1e6:.1f} MB, {len(summary.chunk_indexes)} chunks")
    print(f"  write     {n / t_write:12,.0f} rows/s  ({t_write:.3f} s)")
    print(f"  baseline  {n / t_base:12,.0f} rows/s  ({t_base:.3f} s)  mcap add_message x3/row")
    print(f"  ratio     {t_base / t_write:12.1f} x")
    print(f"  read      {n / t_read:12,.0f} rows/s  ({t_read:.3f} s)")
    print(f"  baseline  {n / t_rbase:12,.0f} rows/s  ({t_rbase:.3f} s)  mcap iter_messages")
    print(f"  ratio     {t_rbase / t_read:12.1f} x")
    for p in (path, base_path):
        os.remove(p)
    os.rmdir(tmp)


if __name__ == "__main__":
    main()
