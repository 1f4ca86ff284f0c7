"""What a trace says happened: `bilateral inspect`'s summary, computed in one streamed pass.

``inspect_trace`` reads the file once: the batches go to the trace summary
(trace_summary.py) and to whatever else was asked for (the plot's envelope, the CSV export
of csv_export.py); ``format_report`` (report_text.py) turns the result into text.  Memory is
bounded by the batch size: an hour at 1 kHz streams through the same few megabytes as a 30 s
run.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator

import numpy as np

from .. import trace
from .csv_export import CsvExport
from .report_text import format_report
from .trace_summary import Context, TraceSummary, context, dig

__all__ = ["BATCH_ROWS", "CsvExport", "batched", "format_report", "inspect_trace"]

BATCH_ROWS = 16384            # rows per analysis batch: amortises numpy call overhead


def batched(blocks: Iterable[np.ndarray], rows: int = BATCH_ROWS) -> Iterator[np.ndarray]:
    """Chunk-sized blocks regrouped into batches of about ``rows`` rows."""
    parts, n = [], 0
    for b in blocks:
        if not len(b):
            continue
        parts.append(b)
        n += len(b)
        if n >= rows:
            yield parts[0] if len(parts) == 1 else np.concatenate(parts)
            parts, n = [], 0
    if parts:
        yield parts[0] if len(parts) == 1 else np.concatenate(parts)


def _tapped(scan: trace.TraceScan, observe: Callable) -> Iterator[np.ndarray]:
    for block in scan.blocks():
        observe(scan, block)
        yield block


def inspect_trace(path, makers: Iterable[Callable] = (),
                  observe: Callable[[trace.TraceScan, np.ndarray], None] | None = None,
                  ) -> tuple[dict, TraceSummary, list]:
    """Summarise the trace at ``path`` in one pass.

    Returns the report dict, the accumulator (the plots want its histogram) and the sinks:
    each of ``makers`` is called as ``maker(n_joints, measured)`` at the first batch, and what
    it returns (``update(rows)``, optionally ``close()``: the plot envelope, the CSV export)
    sees the same batches, so every output costs one read of the file.  ``observe(scan,
    block)``, if given, sees every block as the scan yields it, before the batching
    (``inspect --check``'s sequential read: ``trace.check.Check.feed``).
    """
    path = str(path)
    scan = trace.TraceScan(path)
    acc: TraceSummary | None = None
    ctx: Context | None = None
    sinks: list = []
    blocks = scan.blocks() if observe is None else _tapped(scan, observe)
    try:
        for rows in batched(blocks, BATCH_ROWS):
            if acc is None:
                # metadata and channels precede the first chunk in every TraceWriter file
                ctx = context(scan, path)
                acc = TraceSummary(ctx, rows)
                sinks = [m(ctx.n_joints, not acc.truth) for m in makers]
            acc.update(rows)
            for s in sinks:
                s.update(rows)
    finally:
        for s in sinks:
            if hasattr(s, "close"):
                s.close()
    if scan.n_joints is None:
        raise ValueError(f"{path}: no bilateral/JointSample channel in this file")
    if acc is None or ctx is None:   # set together, at the first batch
        raise ValueError(f"{path}: the trace holds no complete period")
    # the summary metadata comes after the last chunk: refresh what only it can say
    ctx.stored_summary, ctx.complete = scan.summary, scan.complete
    startup = dig(scan.summary, "startup")
    if not ctx.startup and isinstance(startup, dict):
        ctx.startup = {k: str(v) for k, v in startup.items()}
    return acc.result(scan.events, getattr(scan, "problems", ())), acc, sinks
