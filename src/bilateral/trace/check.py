"""Damage reports for trace files, and recovery of what a damaged trace still holds.

``check`` reads a trace two independent ways: through its index with mcap's own library
(footer, summary, chunk indexes, every indexed chunk decompressed and CRC-checked by
``mcap.stream_reader.breakup_chunk``) and front to back without the index with
``bilateral.trace.TraceScan``, which steps over damage.  Two readers that agree on every chunk
and on the rows it holds make a clean report trustworthy; where they differ, the file or one
reader is wrong and the report says so.  ``recover`` writes what the sequential read recovered
to a new, complete, indexed trace.
"""

from __future__ import annotations

import hashlib
import io
import itertools
import json
import os
import struct
import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Chunk, Footer, Message, Metadata
from mcap.stream_reader import breakup_chunk

from .. import record
from .format import TOPICS, payload_dtype
from .reader import Problem, TraceScan, _assemble_rows, _join_periods
from .writer import TraceWriter

__all__ = ["check", "recover", "CheckReport", "BadChunk"]

_MAGIC = b"\x89MCAP0\r\n"
_FOOTER_TAIL = 9 + 20 + len(_MAGIC)
_CRC_BLOCK = 4 << 20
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
            shown = ", ".join(f"{a}-{b}" if a != b else f"{a}" for a, b in self.k_gaps[:8])
            more = f" and {len(self.k_gaps) - 8} more" if len(self.k_gaps) > 8 else ""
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


# ---------------------------------------------------------------------- the indexed read


@dataclass
class _ChunkRead:
    offset: int
    length: int
    ok: bool = False
    what: str = ""
    digest: bytes | None = None


@dataclass
class _IndexRead:
    usable: bool = False  # a summary with chunk indexes that parsed
    header_ok: bool = False
    footer_ok: bool = False
    summary_ok: bool = False
    summary_crc_ok: bool | None = None
    chunks: list[_ChunkRead] = field(default_factory=list)
    messages: dict[str, int] = field(default_factory=dict)
    expected: dict[str, int] | None = None
    metadata: dict[str, dict[str, str]] | None = None
    loose_digest: bytes | None = None
    summary_start: int = 0
    problems: list[Problem] = field(default_factory=list)


def _digest(rows: np.ndarray) -> bytes:
    return hashlib.blake2b(np.ascontiguousarray(rows).tobytes(), digest_size=16).digest()


def _crc_of(f, start: int, stop: int) -> int:
    crc = 0
    f.seek(start)
    left = stop - start
    while left > 0:
        block = f.read(min(_CRC_BLOCK, left))
        if not block:
            break
        crc = zlib.crc32(block, crc)
        left -= len(block)
    return crc


def _read_footer(f, size: int) -> Footer | None:
    if size < 8 + _FOOTER_TAIL:
        return None
    f.seek(size - _FOOTER_TAIL)
    tail = f.read(_FOOTER_TAIL)
    if tail[-8:] != _MAGIC or tail[:9] != struct.pack("<BQ", Opcode.FOOTER, 20):
        return None
    return Footer.read(ReadDataStream(io.BytesIO(tail[9:29])))


def _indexed_read(path: str, size: int) -> _IndexRead:
    out = _IndexRead()
    with open(path, "rb") as f:
        try:
            reader = SeekingReader(f, validate_crcs=True)
            out.header_ok = reader.get_header() is not None
        except Exception as e:  # noqa: BLE001 - mcap raises McapError, struct.error, ...
            out.problems.append(Problem(0, None, f"no valid MCAP magic and Header: {e}"))
            reader = None
        footer = _read_footer(f, size)
        if footer is None:
            out.problems.append(Problem(max(size - _FOOTER_TAIL, 0), None,
                                        "no Footer and closing magic at the end of the file"))
            return out
        if reader is None:
            # mcap's reader insists on the magic where the stream stands; the closing magic
            # lets it read the index of a file whose opening magic or Header is damaged.
            f.seek(size - len(_MAGIC))
            reader = SeekingReader(f, validate_crcs=True)
        out.footer_ok = True
        out.summary_start = footer.summary_start
        if footer.summary_start == 0:
            out.problems.append(Problem(size - _FOOTER_TAIL, None,
                                        "the Footer points at no summary section"))
            return out
        if not 8 < footer.summary_start <= size - _FOOTER_TAIL:
            out.problems.append(Problem(size - _FOOTER_TAIL, None,
                                        f"the Footer's summary start {footer.summary_start} "
                                        "lies outside the file"))
            return out
        if footer.summary_crc:
            # The summary CRC covers the summary section and the Footer up to the CRC field.
            crc = _crc_of(f, footer.summary_start, size - len(_MAGIC) - 4)
            out.summary_crc_ok = crc == footer.summary_crc
            if not out.summary_crc_ok:
                out.problems.append(Problem(
                    footer.summary_start, size - footer.summary_start,
                    f"summary section fails its CRC (stored 0x{footer.summary_crc:08x}, "
                    f"data 0x{crc:08x})"))
        try:
            summary = reader.get_summary()
        except Exception as e:  # noqa: BLE001
            out.problems.append(Problem(footer.summary_start, None,
                                        f"summary section does not parse: {type(e).__name__}: {e}"))
            return out
        if summary is None:
            return out
        out.summary_ok = out.summary_crc_ok is not False
        out.usable = True
        _read_indexed_chunks(f, size, summary, out)
        _read_indexed_metadata(f, size, summary, out)
        st = summary.statistics
        if st is None:
            out.problems.append(Problem(footer.summary_start, None,
                                        "summary section has no Statistics record"))
        else:
            out.expected = {}
            for cid, n in st.channel_message_counts.items():
                ch = summary.channels.get(cid)
                topic = ch.topic if ch else f"<channel {cid}>"
                out.expected[topic] = out.expected.get(topic, 0) + n
            for what, said, seen in (
                    ("chunks", st.chunk_count, len(summary.chunk_indexes)),
                    ("metadata records", st.metadata_count, len(summary.metadata_indexes)),
                    ("messages", st.message_count, sum(st.channel_message_counts.values()))):
                if said != seen:
                    out.problems.append(Problem(footer.summary_start, None,
                                                f"Statistics count {said} {what}, the summary "
                                                f"holds {seen}"))
    return out


def _read_indexed_chunks(f, size: int, summary, out: _IndexRead) -> None:
    kinds: dict[int, tuple[str, np.dtype | None]] = {}
    n_joints = None
    for cid, ch in summary.channels.items():
        schema = summary.schemas.get(ch.schema_id)
        name = schema.name if schema else ""
        kind = {TOPICS["master"]: "master", TOPICS["slave"]: "slave",
                TOPICS["timing"]: "timing"}.get(ch.topic)
        want = "bilateral/LoopTiming" if kind == "timing" else "bilateral/JointSample"
        if kind and name == want:
            try:
                dt = payload_dtype(name, schema.data.decode())
            except ValueError as e:
                out.problems.append(Problem(0, None, f"schema of {ch.topic} is unusable: {e}"))
                continue
            kinds[cid] = (kind, dt)
            if kind != "timing":
                n = dt["position"].shape[0]
                if n_joints not in (None, n):
                    out.problems.append(Problem(0, None, "/master and /slave schemas in the "
                                                         "summary disagree on joint count"))
                    kinds[cid] = ("other", None)
                n_joints = n_joints or n
        else:
            kinds[cid] = ("other", None)
    loose: dict[str, list[np.ndarray]] = {"master": [], "slave": [], "timing": []}
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        res = _ChunkRead(ci.chunk_start_offset, ci.chunk_length)
        out.chunks.append(res)
        try:
            messages = _indexed_chunk_messages(f, size, ci)
        except Exception as e:  # noqa: BLE001 - decompressors and mcap raise their own types
            res.what = str(e) if isinstance(e, _IndexMismatch) else f"{type(e).__name__}: {e}"
            continue
        per_channel: dict[int, list[Message]] = {}
        for m in messages:
            per_channel.setdefault(m.channel_id, []).append(m)
        mismatch = _message_index_mismatch(f, size, ci, per_channel)
        if mismatch:
            out.problems.append(Problem(ci.chunk_start_offset + ci.chunk_length,
                                        ci.message_index_length, mismatch))
        payloads = {}
        try:
            for cid, msgs in per_channel.items():
                kind, dt = kinds.get(cid, ("other", None))
                if dt is not None:
                    if any(len(m.data) != dt.itemsize for m in msgs):
                        raise _IndexMismatch(f"a message on {summary.channels[cid].topic} does "
                                             "not match its schema")
                    payloads[kind] = np.frombuffer(b"".join(m.data for m in msgs), dt)
        except _IndexMismatch as e:
            res.what = str(e)
            continue
        m, s, t = (payloads.get(k) for k in ("master", "slave", "timing"))
        split = False
        if (m is not None and s is not None and t is not None
                and np.array_equal(m["k"], t["k"]) and np.array_equal(s["k"], t["k"])):
            try:
                res.digest = _digest(_assemble_rows(n_joints, m, s, t))
            except ValueError as e:
                res.what = f"its messages do not assemble into rows: {e}"
                continue
        elif payloads:
            split = True
        res.ok = True
        if split:
            for kind, p in payloads.items():
                loose[kind].append(p)
        for cid, msgs in per_channel.items():
            ch = summary.channels.get(cid)
            topic = ch.topic if ch else f"<channel {cid}>"
            out.messages[topic] = out.messages.get(topic, 0) + len(msgs)
    if all(loose.values()):
        try:
            out.loose_digest = _digest(_join_periods(
                n_joints, *(np.concatenate(loose[k]) for k in ("master", "slave", "timing"))))
        except ValueError as e:
            out.problems.append(Problem(0, None, f"periods split across chunks do not join: {e}"))


class _IndexMismatch(Exception):
    pass


def _indexed_chunk_messages(f, size: int, ci) -> list[Message]:
    off = ci.chunk_start_offset
    if off + ci.chunk_length > size:
        raise _IndexMismatch(f"the chunk index says the chunk ends at byte "
                             f"{off + ci.chunk_length}, past the end of the file")
    f.seek(off)
    op, length = struct.unpack("<BQ", f.read(9))
    if op != Opcode.CHUNK:
        raise _IndexMismatch(f"the chunk index points at opcode 0x{op:02x}, not a Chunk")
    if 9 + length != ci.chunk_length:
        raise _IndexMismatch(f"the Chunk record length {length} disagrees with the chunk "
                             f"index ({ci.chunk_length - 9})")
    chunk = Chunk.read(ReadDataStream(io.BytesIO(f.read(length))))
    if (chunk.compression, len(chunk.data), chunk.uncompressed_size) != (
            ci.compression, ci.compressed_size, ci.uncompressed_size):
        raise _IndexMismatch("the Chunk header disagrees with its chunk index")
    records = breakup_chunk(chunk, validate_crc=True)
    return [r for r in records if isinstance(r, Message)]


def _message_index_mismatch(f, size: int, ci, per_channel: dict[int, list[Message]]) -> str:
    """Why the chunk's message indexes do not list exactly its messages ('' if they do)."""
    if set(ci.message_index_offsets) != set(per_channel):
        return (f"message indexes of the chunk at byte {ci.chunk_start_offset} cover channels "
                f"{sorted(ci.message_index_offsets)}, the chunk holds {sorted(per_channel)}")
    for cid, at in ci.message_index_offsets.items():
        if not 0 <= at <= size - 15:
            return f"the chunk index puts the message index of channel {cid} at byte {at}"
        f.seek(at)
        op, length, got_cid, n = struct.unpack("<BQHI", f.read(15))
        if (op != Opcode.MESSAGE_INDEX or got_cid != cid or n + 6 != length or n % 16
                or at + 9 + length > size):
            return f"message index at byte {at} is not the one for channel {cid}"
        entries = np.frombuffer(f.read(n), np.dtype([("t", "<u8"), ("o", "<u8")]))
        times = np.sort(np.array([m.log_time for m in per_channel[cid]], np.uint64))
        if len(entries) != len(times) or not np.array_equal(np.sort(entries["t"]), times):
            return (f"message index at byte {at} lists {len(entries)} messages on channel "
                    f"{cid}, the chunk holds {len(times)} with other times")
    return ""


def _read_indexed_metadata(f, size: int, summary, out: _IndexRead) -> None:
    out.metadata = {}
    for mi in summary.metadata_indexes:
        if not 0 <= mi.offset <= size - 9:
            out.problems.append(Problem(mi.offset, None, f"metadata index entry {mi.name!r} "
                                                         "points past the end of the file"))
            continue
        f.seek(mi.offset)
        head = f.read(9)
        op, length = struct.unpack("<BQ", head)
        try:
            if (op != Opcode.METADATA or 9 + length != mi.length
                    or mi.offset + mi.length > size):
                raise _IndexMismatch("no Metadata record of the indexed length there")
            m = Metadata.read(ReadDataStream(io.BytesIO(f.read(length))))
            if m.name != mi.name:
                raise _IndexMismatch(f"the record is named {m.name!r}, the index says "
                                     f"{mi.name!r}")
        except Exception as e:  # noqa: BLE001
            out.problems.append(Problem(mi.offset, mi.length,
                                        f"metadata index entry {mi.name!r} is wrong: "
                                        f"{type(e).__name__}: {e}"))
            continue
        out.metadata[m.name] = dict(m.metadata)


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


def _sequential_read(path: str):
    sc = TraceScan(path)
    runs = _Runs()
    digests: dict[int | None, bytes] = {}
    periods = 0
    t_span = [np.inf, -np.inf]
    for rows in sc:
        key = sc.last_chunk.offset if sc.last_chunk is not None else None
        digests[key] = _digest(rows)
        periods += len(rows)
        runs.add(rows[:, _K])
        if len(rows):
            t_span = [min(t_span[0], float(rows[:, _T].min())),
                      max(t_span[1], float(rows[:, _T].max()))]
    return sc, runs, digests, periods, (t_span if periods else None)


# ------------------------------------------------------------------------------- check


def _check(path) -> tuple[CheckReport, TraceScan]:
    path = os.fspath(path)
    size = os.path.getsize(path)
    rep = CheckReport(path=path, size=size)
    sc, runs, digests, periods, t_span = _sequential_read(path)
    ix = _indexed_read(path, size)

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
                crc = _crc_of(f, 0, at)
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
    for c in ix.chunks:
        if not c.ok:
            seen = scan_chunks.get(c.offset)
            if seen is not None and seen.ok:
                # the chunk itself reads; what is damaged is the index's account of it, and
                # no period is lost for that
                problems.append(Problem(c.offset, c.length, f"the summary's index of this "
                                                            f"chunk is wrong: {c.what}"))
                continue
            b = bad.setdefault(c.offset, BadChunk(c.offset, c.length))
            b.length = b.length or c.length
            b.reasons.append(f"indexed read: {c.what}")
            if c.offset not in scan_chunks:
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
            elif s_ok and digests.get(off) != i.digest:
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
    return rep, sc


def check(path) -> CheckReport:
    """Read ``path`` through its index and sequentially, and report every sign of damage."""
    return _check(path)[0]


# ------------------------------------------------------------------------------- recover


def _loss_text(rep: CheckReport) -> str:
    lost = []
    if rep.k_gaps:
        ranges = ", ".join(f"{a}-{b}" if a != b else f"{a}" for a, b in rep.k_gaps[:8])
        more = f" and {len(rep.k_gaps) - 8} more ranges" if len(rep.k_gaps) > 8 else ""
        lost.append(f"{rep.periods_missing} periods (k {ranges}{more})")
    if rep.periods_expected is not None:
        outside = rep.periods_expected - rep.periods - rep.periods_missing
        if outside > 0:
            lost.append(f"{outside} periods before k {rep.k_first} or after k {rep.k_last} "
                        f"(its Statistics count {rep.periods_expected})")
    elif rep.k_first:
        lost.append(f"{rep.k_first} periods before k {rep.k_first} (every run starts at k 0)")
    if rep.metadata_lost:
        lost.append("metadata record(s) " + ", ".join(rep.metadata_lost))
    if rep.bad_chunks:
        lost.append(f"{len(rep.bad_chunks)} unreadable chunk(s) at byte(s) "
                    + ", ".join(str(b.offset) for b in rep.bad_chunks[:8])
                    + (" ..." if len(rep.bad_chunks) > 8 else ""))
    if rep.truncated_at is not None:
        after = (f" after k {rep.k_last} (t {rep.t_last:.6g} s)" if rep.k_last is not None
                 else "")
        lost.append(f"whatever followed{after}: the file is cut off at byte {rep.truncated_at}")
    elif not rep.data_end:
        lost.append("whatever the writer had not yet written (it never closed the file)")
    return "; ".join(lost) if lost else "nothing"


def recover(path, out_path, *, verify: bool = True) -> CheckReport:
    """Write every period and event ``path`` still holds to a new, complete trace.

    The new file keeps the config and other metadata records and the run summary when they
    survived, adds a ``recovery`` metadata record and one event saying what was lost, and is
    closed properly, so it is indexed and checks clean (``verify`` re-checks it and raises
    ``RuntimeError`` if not).  Returns the report on the damaged file.
    """
    path, out_path = os.fspath(path), os.fspath(out_path)
    if os.path.abspath(path) == os.path.abspath(out_path):
        raise ValueError("recover needs an output path other than the damaged file")
    rep, sc = _check(path)
    if sc.n_joints is None:
        raise ValueError(f"{path}: no bilateral/JointSample channel survived; nothing to recover")
    lost = _loss_text(rep)
    source = os.path.basename(path)
    meta = dict(sc.metadata)
    meta["recovery"] = {
        "source": source,
        "source_bytes": str(rep.size),
        "source_damaged": str(rep.damaged).lower(),
        "lost": lost,
        "problems": "\n".join(str(p) for p in rep.problems),
    }
    events = sorted(sc.events, key=lambda e: e["t"])
    cfg = sc.config
    with TraceWriter(out_path, n_joints=sc.n_joints, config_name=cfg.get("name", ""),
                     config_hash=cfg.get("hash", ""), config_yaml=cfg.get("yaml", ""),
                     metadata=meta) as w:
        first = True
        i = 0

        def log(e: dict) -> None:
            level = e["level"] if e["level"] in ("debug", "info", "warning", "error",
                                                  "fatal") else "info"
            w.log(e["t"], level, e["message"], e["name"] or "bilateral")

        # A second pass for the rows: the first one (inside _check) kept only their digests,
        # so memory stays at one chunk however long the run.
        written = np.zeros(0, bool)   # by k: a period seen twice (a duplicated chunk) once
        for rows in TraceScan(path):
            k = rows[:, _K].astype(np.int64)
            if len(k) and k.max() >= len(written):
                grown = max(int(k.max()) + 1, 2 * len(written))
                written = np.concatenate([written, np.zeros(grown - len(written), bool)])
            fresh = ~written[k] if len(k) else np.zeros(0, bool)
            _, first_of = np.unique(k, return_index=True)
            once = np.zeros(len(k), bool)
            once[first_of] = True
            keep = fresh & once
            written[k[keep]] = True
            rows = rows[keep]
            if not len(rows):
                continue
            if first:
                first = False
                t0 = float(rows[0, _T]) if len(rows) else 0.0
                w.log(min(t0, events[0]["t"]) if events else t0,
                      "warning" if rep.damaged else "info",
                      (f"recovered from damaged trace {source}: lost {lost}" if rep.damaged
                       else f"copied from trace {source}, which checked clean"),
                      "bilateral.trace.check")
            t = rows[:, _T]
            start = 0
            ordered = len(t) < 2 or bool(np.all(np.diff(t) >= 0))
            # Each event goes in before the first period at or after its time, as it was
            # logged in the run.
            while i < len(events) and ordered and events[i]["t"] <= t[-1]:
                cut = int(np.searchsorted(t, events[i]["t"], "left"))
                if cut > start:
                    w.write(rows[start:cut])
                    start = cut
                log(events[i])
                i += 1
            w.write(rows[start:])
        if first:
            w.log(events[0]["t"] if events else 0.0, "warning",
                  f"recovered from damaged trace {source}: no complete period survived; "
                  f"lost {lost}", "bilateral.trace.check")
        for e in events[i:]:
            log(e)
        w.close(sc.summary)
    if verify:
        out = check(out_path)
        if out.damaged:
            raise RuntimeError(f"recovered trace {out_path} does not check clean:\n"
                               + "\n".join(out.lines()))
    return rep
