"""Damage reports for trace files: ``inspect --check``.

``check`` reads a trace two independent ways: through its index with mcap's own library
(``indexed``: footer, summary, chunk indexes, every indexed chunk decompressed and CRC-checked
by ``mcap.stream_reader.breakup_chunk``) and front to back without the index with
``bilateral.trace.TraceScan``, which steps over damage.  Two readers that agree on every chunk
and on the rows it holds make a clean report trustworthy; where they differ, the file or one
reader is wrong and the report says so.  ``recover`` (``inspect --recover``, in ``recover``)
writes what the sequential read recovered to a new trace.  Neither read imports anything of
the writer's (``writer``, ``container``): a trace is checked by code that did not write it.
"""

from __future__ import annotations

import itertools
import json
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .. import record
from .decode import Problem
from .format import TOPICS
from .indexed import IndexRead, crc_of, indexed_read, rows_digest
from .scan import TraceScan

__all__ = ["BadChunk", "Check", "CheckReport", "SequentialRead", "check"]

_T = record.index("t")
_K = record.index("k")


@dataclass
class BadChunk:
    """A chunk one of the two reads could not use; ``reasons`` says which read and why."""

    offset: int
    length: int | None
    reasons: list[str] = field(default_factory=list)


@dataclass
class CheckReport:
    """What ``check`` found.  ``damaged`` is the verdict; ``lines()`` says why."""

    path: str
    size: int
    damaged: bool = False
    header_ok: bool = False
    data_end: bool = False           # the DataEnd record was reached (the writer closed it)
    data_crc_ok: bool | None = None  # None: no DataEnd, or its CRC is 0 (not computed)
    footer_ok: bool = False
    summary_ok: bool = False
    summary_crc_ok: bool | None = None  # None: no summary, or its CRC is 0
    truncated_at: int | None = None
    n_joints: int | None = None
    chunks_total: int = 0
    chunks_readable: int = 0
    bad_chunks: list[BadChunk] = field(default_factory=list)
    messages: dict[str, int] = field(default_factory=dict)                 # sequential read
    messages_indexed: dict[str, int] | None = None                         # indexed read
    messages_expected: dict[str, int] | None = None                        # Statistics
    periods: int = 0
    periods_expected: int | None = None
    k_first: int | None = None
    k_last: int | None = None
    t_first: float | None = None  # s, first and last recovered sample time
    t_last: float | None = None
    k_gaps: list[tuple[int, int]] = field(default_factory=list)  # inclusive ranges of k
    duplicate_periods: int = 0
    metadata_lost: list[str] = field(default_factory=list)  # records only the index still has
    events: int = 0
    agree: bool | None = None  # None: no usable index to compare with
    disagreements: list[str] = field(default_factory=list)
    problems: list[Problem] = field(default_factory=list)

    @property
    def periods_missing(self) -> int:
        return sum(b - a + 1 for a, b in self.k_gaps)

    def lines(self) -> list[str]:
        out = [f"{self.path}: {self.size:,} bytes: {'DAMAGED' if self.damaged else 'clean'}"]

        def yn(ok, what_ok="ok", what_bad="BAD"):
            return what_ok if ok else what_bad

        crc = {None: "not checked", True: "CRC ok", False: "CRC MISMATCH"}
        out.append(
            "  container: header " + yn(self.header_ok)
            + "; DataEnd " + (f"present ({crc[self.data_crc_ok]})" if self.data_end
                              else "MISSING")
            + "; summary " + (f"ok ({crc[self.summary_crc_ok]})" if self.summary_ok
                              else "present but fails its CRC" if self.summary_crc_ok is False
                              else "MISSING or unreadable")
            + "; footer " + yn(self.footer_ok, "ok", "MISSING"))
        if self.truncated_at is not None:
            out.append(f"  truncated at byte {self.truncated_at}")
        elif not self.data_end and not self.footer_ok:
            out.append("  incomplete: the file ends on a record boundary before DataEnd "
                       "(the writer never closed it)" if not self.problems else
                       "  incomplete: no DataEnd and no Footer were found (see the problems "
                       "below)")
        out.append(f"  chunks: {self.chunks_total} total, {self.chunks_readable} readable, "
                   f"{len(self.bad_chunks)} bad")
        for b in self.bad_chunks:
            size = f" ({b.length} bytes)" if b.length else ""
            out.append(f"    bad chunk at byte {b.offset}{size}: " + "; ".join(b.reasons))
        topics = sorted(set(self.messages) | set(self.messages_expected or {}))
        parts = []
        for t in topics:
            got = self.messages.get(t, 0)
            if self.messages_expected is not None:
                parts.append(f"{t} {got} of {self.messages_expected.get(t, 0)}")
            else:
                parts.append(f"{t} {got}")
        out.append("  messages recovered: " + (", ".join(parts) or "none"))
        line = f"  periods recovered: {self.periods}"
        if self.periods_expected is not None:
            line += f" of {self.periods_expected}"
        if self.k_first is not None:
            line += (f" (k {self.k_first}-{self.k_last}, "
                     f"t {self.t_first:.6g}-{self.t_last:.6g} s)")
        out.append(line)
        if self.k_gaps:
            shown, n_more = k_ranges(self.k_gaps)
            more = f" and {n_more} more" if n_more else ""
            out.append(f"  missing k: {shown}{more} ({self.periods_missing} periods)")
        if self.duplicate_periods:
            out.append(f"  duplicate periods: {self.duplicate_periods}")
        if self.metadata_lost:
            out.append(f"  metadata records lost: {', '.join(self.metadata_lost)}")
        out.append(f"  events recovered: {self.events}")
        if self.agree is None:
            out.append("  indexed and sequential reads: not compared (no usable index)")
        elif self.agree:
            out.append("  indexed and sequential reads: agree")
        else:
            out.append("  indexed and sequential reads: DISAGREE")
            # one per chunk when the index's schema is damaged: the first few say it all
            out += [f"    {d}" for d in self.disagreements[:10]]
            if len(self.disagreements) > 10:
                out.append(f"    ... and {len(self.disagreements) - 10} more (--json lists all)")
        if self.problems:
            out.append("  problems:")
            out += [f"    {p}" for p in self.problems]
        return out

    def to_dict(self) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items()
             if k not in ("bad_chunks", "problems", "k_gaps")}
        d["bad_chunks"] = [{"offset": b.offset, "length": b.length, "reasons": list(b.reasons)}
                           for b in self.bad_chunks]
        d["problems"] = [{"offset": p.offset, "length": p.length, "what": p.what}
                         for p in self.problems]
        d["k_gaps"] = [[a, b] for a, b in self.k_gaps]
        d["periods_missing"] = self.periods_missing
        return d


# ----------------------------------------------------------------------- the sequential read


class _Runs:
    """Which period indexes k were seen, kept as runs so memory follows the gaps, not k."""

    def __init__(self) -> None:
        self.runs: list[tuple[int, int]] = []
        self.dupes = 0

    def add(self, k: np.ndarray) -> None:
        if not len(k):
            return
        d = np.diff(k)
        if np.any(d <= 0):
            u = np.unique(k)
            self.dupes += len(k) - len(u)
            k, d = u, np.diff(u)
        breaks = np.flatnonzero(d != 1)
        starts = np.concatenate(([0], breaks + 1))
        ends = np.concatenate((breaks, [len(k) - 1]))
        self.runs += [(int(k[a]), int(k[b])) for a, b in zip(starts, ends, strict=True)]

    def merged(self) -> list[tuple[int, int]]:
        out: list[list[int]] = []
        for a, b in sorted(self.runs):
            if out and a <= out[-1][1] + 1:
                if a <= out[-1][1]:
                    self.dupes += min(b, out[-1][1]) - a + 1
                out[-1][1] = max(out[-1][1], b)
            else:
                out.append([a, b])
        return [(a, b) for a, b in out]


class SequentialRead:
    """What the sequential read keeps of each block a ``TraceScan`` yields: a digest per
    chunk, the runs of k, the period count and the time span.  Fed by the check's own scan,
    or by the scan of a caller that reads the file anyway (``inspect``'s summary pass), so
    that ``inspect --check`` scans the file once."""

    def __init__(self) -> None:
        self.runs = _Runs()
        self.digests: dict[int | None, bytes] = {}
        self.periods = 0
        self._t = [np.inf, -np.inf]

    def add(self, sc: TraceScan, rows: np.ndarray) -> None:
        """One block, as ``sc`` has just yielded it (``sc.last_chunk`` is its chunk)."""
        key = sc.last_chunk.offset if sc.last_chunk is not None else None
        self.digests[key] = rows_digest(rows)
        self.periods += len(rows)
        self.runs.add(rows[:, _K])
        if len(rows):
            t = rows[:, _T]
            self._t = [min(self._t[0], float(t.min())), max(self._t[1], float(t.max()))]

    @property
    def t_span(self) -> list[float] | None:
        return self._t if self.periods else None


def _sequential_read(path: str) -> tuple[TraceScan, SequentialRead]:
    sc = TraceScan(path)
    seq = SequentialRead()
    for rows in sc:
        seq.add(sc, rows)
    return sc, seq


# ------------------------------------------------------------------------------- check


class Check:
    """The check of one file, its indexed read already under way on a thread of its own
    (its decompression, CRCs and digests release the GIL, so on two cores it costs little
    more than the sequential read beside it).

    ``feed`` takes the blocks of a scan the caller runs over the whole file; ``report(True)``
    then uses that scan as the sequential read.  ``report()`` runs a scan of its own."""

    def __init__(self, path) -> None:
        self.path = os.fspath(path)
        self.size = os.path.getsize(self.path)
        self.fed = SequentialRead()
        self._scan: TraceScan | None = None
        self._stop = threading.Event()
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="check-indexed")
        self._indexed = self._pool.submit(indexed_read, self.path, self.size, self._stop)

    def close(self) -> None:
        """Stop the indexed read if no report wants it (an interrupted or failed command
        then exits at once, not after the read).  Idempotent."""
        self._stop.set()
        self._pool.shutdown(wait=True)

    def feed(self, sc: TraceScan, rows: np.ndarray) -> None:
        self._scan = sc
        self.fed.add(sc, rows)

    def report(self, fed: bool = False) -> tuple[CheckReport, TraceScan]:
        """The report, and the sequential scan it rests on: with ``fed``, the scan whose every
        block went to ``feed`` (iterated to its end: the caller says so), else a new one."""
        try:
            if fed and self._scan is not None:
                sc, seq = self._scan, self.fed
            else:
                sc, seq = _sequential_read(self.path)
            ix = self._indexed.result()
        finally:
            self._pool.shutdown(wait=True)
        return _report(self.path, self.size, sc, seq, ix), sc


def check_with_scan(path) -> tuple[CheckReport, TraceScan]:
    """The report, and the sequential scan it rests on (``recover`` takes metadata from it)."""
    return Check(path).report()


def _report(path: str, size: int, sc: TraceScan, seq: SequentialRead,
            ix: IndexRead) -> CheckReport:
    rep = CheckReport(path=path, size=size)
    runs, digests, periods, t_span = seq.runs, seq.digests, seq.periods, seq.t_span
    rep.header_ok = ix.header_ok
    rep.footer_ok = ix.footer_ok
    rep.summary_ok = ix.summary_ok
    rep.summary_crc_ok = ix.summary_crc_ok
    rep.data_end = sc.data_end is not None
    rep.truncated_at = sc.truncated_at
    rep.n_joints = sc.n_joints
    rep.messages = dict(sc.messages)
    rep.events = len(sc.events)
    rep.periods = periods
    if t_span is not None:
        rep.t_first, rep.t_last = t_span
    merged = runs.merged()
    rep.duplicate_periods = runs.dupes
    if merged:
        rep.k_first, rep.k_last = merged[0][0], merged[-1][1]
        rep.k_gaps = [(a[1] + 1, b[0] - 1) for a, b in itertools.pairwise(merged)]
    problems = list(sc.problems) + ix.problems

    if sc.data_end is not None:
        at, stored = sc.data_end
        if stored:
            with open(path, "rb") as f:
                crc = crc_of(f, 0, at)
            rep.data_crc_ok = crc == stored
            if not rep.data_crc_ok:
                problems.append(Problem(0, at, f"data section fails the DataEnd CRC (stored "
                                               f"0x{stored:08x}, data 0x{crc:08x})"))

    # Chunks: the union of what the index lists and what the sequential read met.
    bad: dict[int, BadChunk] = {}
    scan_chunks = {c.offset: c for c in sc.chunks}
    for c in sc.chunks:
        if not c.ok:
            bad[c.offset] = BadChunk(c.offset, c.length, [f"sequential read: {c.what}"])
    index_chunks = {c.offset: c for c in ix.chunks}
    for ic in ix.chunks:
        if not ic.ok:
            seen = scan_chunks.get(ic.offset)
            if seen is not None and seen.ok:
                # the chunk itself reads; what is damaged is the index's account of it, and
                # no period is lost for that
                problems.append(Problem(ic.offset, ic.length, f"the summary's index of this "
                                                            f"chunk is wrong: {ic.what}"))
                continue
            b = bad.setdefault(ic.offset, BadChunk(ic.offset, ic.length))
            b.length = b.length or ic.length
            b.reasons.append(f"indexed read: {ic.what}")
            if ic.offset not in scan_chunks:
                b.reasons.append("sequential read: no chunk starts there (skipped as damage)")
    rep.bad_chunks = sorted(bad.values(), key=lambda b: b.offset)
    rep.chunks_total = len(set(scan_chunks) | set(index_chunks))
    rep.chunks_readable = sum(1 for c in sc.chunks if c.ok)

    if ix.usable:
        rep.messages_indexed = dict(ix.messages)
        rep.messages_expected = ix.expected
        if ix.expected is not None:
            rep.periods_expected = ix.expected.get(TOPICS["timing"])
        dis = rep.disagreements
        for off in sorted(set(scan_chunks) | set(index_chunks)):
            s, i = scan_chunks.get(off), index_chunks.get(off)
            s_ok, i_ok = bool(s and s.ok), bool(i and i.ok)
            if s_ok != i_ok:
                dis.append(f"chunk at byte {off}: sequential read "
                           f"{'reads it' if s_ok else 'cannot read it'}, indexed read "
                           f"{'reads it' if i_ok else ('cannot' if i else 'does not list it')}")
            elif s_ok and i is not None and digests.get(off) != i.digest:
                dis.append(f"chunk at byte {off}: the two reads give different rows")
        if digests.get(None) != ix.loose_digest:
            dis.append("periods split across chunks: the two reads join different rows")
        if rep.messages != rep.messages_indexed:
            dis.append(f"messages per topic: sequential {rep.messages}, "
                       f"indexed {rep.messages_indexed}")
        if ix.metadata is not None:
            seq_meta = dict(sc.metadata)
            seq_meta["config"] = sc.config
            ix_meta = dict(ix.metadata)
            ix_meta.setdefault("config", {})
            if "summary" in ix_meta:
                ix_summary: dict[str, Any] | str
                try:
                    ix_summary = {k: json.loads(v) for k, v in ix_meta.pop("summary").items()}
                except ValueError:
                    ix_summary = "<not JSON>"
                if ix_summary != sc.summary:
                    dis.append("summary metadata differs between the two reads")
            elif sc.summary is not None:
                dis.append("summary metadata is not in the metadata index")
            if ix_meta != seq_meta:
                dis.append(f"metadata records differ: sequential {sorted(seq_meta)}, "
                           f"indexed {sorted(ix_meta)}")
        rep.agree = not dis
        if rep.messages_expected is not None and rep.messages != rep.messages_expected:
            topics = sorted(set(rep.messages) | set(rep.messages_expected))
            diff = ", ".join(f"{t} {rep.messages.get(t, 0)} of {rep.messages_expected.get(t, 0)}"
                             for t in topics
                             if rep.messages.get(t, 0) != rep.messages_expected.get(t, 0))
            problems.append(Problem(ix.summary_start, None, "messages recovered differ from "
                                                            f"the Statistics counts: {diff}"))
    # metadata the sequential read could not recover (a damaged config record makes a
    # recovered trace nameless, which the period counts alone would not reveal)
    present = {"summary": sc.summary is not None, "config": bool(sc.config)}
    # every trace TraceWriter makes has a config record, whether or not the index read it
    names = ["config"] + [n for n in (ix.metadata or {}) if n != "config"]
    rep.metadata_lost = [n for n in names if not present.get(n, n in sc.metadata)]

    rep.problems = sorted(problems, key=lambda p: p.offset)
    rep.damaged = bool(
        rep.problems or rep.bad_chunks or not rep.header_ok or not rep.data_end
        or rep.data_crc_ok is False or not rep.footer_ok or not rep.summary_ok
        or rep.agree is not True or rep.truncated_at is not None or rep.duplicate_periods)
    return rep


def k_ranges(gaps, limit: int = 8) -> tuple[str, int]:
    """The first ``limit`` gaps of k as "a-b, c" text, and how many more there are."""
    shown = ", ".join(f"{a}-{b}" if a != b else f"{a}" for a, b in gaps[:limit])
    return shown, max(0, len(gaps) - limit)


def check(path) -> CheckReport:
    """Read ``path`` through its index and sequentially, and report every sign of damage."""
    return check_with_scan(path)[0]

