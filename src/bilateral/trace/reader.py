"""The trace reader: record rows back from an MCAP file, stepping over damage.

The reader scans the file chunk by chunk and locates messages through the message indexes
that follow every chunk, so it never parses a message record in Python and also reads files
that lost their summary in a crash.  It steps over damage (a chunk failing its CRC, a
corrupted record length, a file cut off mid-chunk) and lists what it stepped over as
``Problem`` records; ``bilateral.trace.check`` builds its report on that.
"""

from __future__ import annotations

import contextlib
import functools
import io
import json
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from .. import record
from .format import (
    HEAD_BYTES,
    HEADER_FIELDS,
    INDEX_ENTRY,
    JOINT_FIELDS,
    JOINT_SCHEMA_NAME,
    LEN_BYTES,
    LEVEL_NAMES,
    LOG_SCHEMA_NAME,
    MAGIC,
    MSG_HEADER_SIZE,
    REC_HEAD,
    TIMING_SCHEMA_NAME,
    TOPICS,
    payload_dtype,
    record_bytes,
    record_dtype,
)

# ------------------------------------------------------------------------------------ reader


@dataclass(frozen=True)
class Problem:
    """One damaged place in a trace: first byte, byte count (None when unknown) and what."""

    offset: int
    length: int | None
    what: str

    def __str__(self) -> str:
        where = (f"byte {self.offset}" if not self.length
                 else f"bytes {self.offset}-{self.offset + self.length - 1}")
        return f"{where}: {self.what}"


@dataclass(slots=True)
class ChunkInfo:
    """One Chunk record as the sequential reader met it."""

    offset: int
    length: int | None  # whole record, opcode and length field included; None if unknown
    start_ns: int = 0
    end_ns: int = 0
    ok: bool = False
    what: str = ""      # why it could not be read
    messages: int = 0
    periods: int = 0


@dataclass
class Trace:
    """A trace read back: rows as record.py lays them out, plus events and metadata."""

    n_joints: int
    rows: np.ndarray
    events: list[dict] = field(default_factory=list)
    config_name: str = ""
    config_hash: str = ""
    config_yaml: str = ""
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    summary: dict | None = None
    complete: bool = True  # False when the file has no footer (the writer never closed it)
    problems: list[Problem] = field(default_factory=list)  # damage the reader stepped over

    def column(self, field: str, side: str | None = None, joint: int = 0) -> np.ndarray:
        return self.rows[:, record.index(field, side, joint, self.n_joints)]


_OP_NAMES = {
    Opcode.HEADER: "Header", Opcode.FOOTER: "Footer", Opcode.SCHEMA: "Schema",
    Opcode.CHANNEL: "Channel", Opcode.MESSAGE: "Message", Opcode.CHUNK: "Chunk",
    Opcode.MESSAGE_INDEX: "MessageIndex", Opcode.CHUNK_INDEX: "ChunkIndex",
    Opcode.ATTACHMENT: "Attachment", Opcode.ATTACHMENT_INDEX: "AttachmentIndex",
    Opcode.STATISTICS: "Statistics", Opcode.METADATA: "Metadata",
    Opcode.METADATA_INDEX: "MetadataIndex", Opcode.SUMMARY_OFFSET: "SummaryOffset",
    Opcode.DATA_END: "DataEnd",
}
# Records the reader parses whole.  Their framing is checked by writing the parsed record back
# and comparing bytes: mcap's read functions accept short reads, so parsing alone would take a
# corrupted string length for a record.
_RECORD_TYPES = {
    Opcode.HEADER: Header, Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel,
    Opcode.METADATA: Metadata, Opcode.STATISTICS: Statistics, Opcode.CHUNK_INDEX: ChunkIndex,
    Opcode.METADATA_INDEX: MetadataIndex, Opcode.SUMMARY_OFFSET: SummaryOffset,
    Opcode.ATTACHMENT: Attachment, Opcode.ATTACHMENT_INDEX: AttachmentIndex,
}
_HEAD = struct.Struct("<BQ")
_CHUNK_FIXED = struct.Struct("<QQQII")  # start, end, uncompressed size, CRC, compression length
_COMPRESSIONS = {b"zstd": "zstd", b"lz4": "lz4", b"": ""}
# A Schema, Channel or Metadata record this large is a corrupted length, not a record; the
# limit keeps the reader from loading most of a file to find that out.
_SMALL_RECORD_LIMIT = 64 << 20
_RESYNC_WINDOW = 1 << 20
_RESYNC_OPS = np.zeros(256, bool)
_RESYNC_OPS[1:16] = True
_FOOTER_TAIL = 9 + 20 + len(MAGIC)


def _op_name(op: int) -> str:
    return _OP_NAMES.get(op, f"opcode 0x{op:02x}")


def _parse_exact(op: int, body: bytes):
    """The record ``body`` holds, or None unless it parses to exactly these bytes."""
    cls = _RECORD_TYPES.get(op)
    if cls is None:
        return None
    try:
        rec = cls.read(ReadDataStream(io.BytesIO(body)))
    except Exception:  # noqa: BLE001 - any failure to parse untrusted bytes means "not a record"
        return None
    try:
        return rec if record_bytes(rec)[9:] == body else None
    except Exception:  # noqa: BLE001
        return None


def _size_of(f) -> int | None:
    try:
        return os.fstat(f.fileno()).st_size
    except (AttributeError, OSError, io.UnsupportedOperation):
        pass
    try:
        here = f.tell()
        end = f.seek(0, io.SEEK_END)
        f.seek(here)
        return end
    except (AttributeError, OSError, io.UnsupportedOperation):
        return None


@functools.lru_cache(maxsize=8)
def _joint_columns(n: int) -> dict[str, dict[str, list[int]]]:
    return {side: {f: [record.index(f, side, j, n) for j in range(n)] for f in record.JOINT}
            for side in record.SIDES}


def _assemble_rows(n: int, m: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """record.py rows from the /master, /slave and /loop/timing payloads of the same periods."""
    cols = _joint_columns(n)
    rows = np.empty((len(t), record.stride(n)))
    for f in record.HEADER:
        rows[:, record.index(f)] = t[HEADER_FIELDS[f][0]]
    for side, data in (("master", m), ("slave", s)):
        for f in record.JOINT:
            rows[:, cols[side][f]] = data[JOINT_FIELDS[f][0]]
    return rows


def _join_periods(n: int, m: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rows of the periods all three payload arrays hold, matched by k, in k order."""
    k, im, it = np.intersect1d(m["k"], t["k"], return_indices=True)
    k, i2, js = np.intersect1d(k, s["k"], return_indices=True)
    return _assemble_rows(n, m[im[i2]], s[js], t[it[i2]])


class TraceScan:
    """One sequential pass over a trace file, yielding row blocks chunk by chunk.

    Needs no index, so it also reads files that lost their summary in a crash, and it steps
    over damage instead of stopping at it: a chunk that fails to decompress or fails its size
    or CRC check is skipped; a record whose opcode is invalid or whose length cannot be right
    starts a search for the next offset where a record plausibly starts.  Each is recorded in
    ``problems``.  Metadata, events and schema facts are collected as a side effect, so memory
    besides the caller's rows stays at one chunk (plus a small ``ChunkInfo`` per chunk).

    After iteration: ``problems``, ``chunks`` (a ``ChunkInfo`` per chunk met), ``chunks_read``,
    ``chunks_bad``, ``messages`` (topic -> messages recovered), ``complete`` (DataEnd or Footer
    reached), ``footer_ok``, ``truncated_at`` (file size when a record or the summary section is
    cut off by the end of the file), ``data_end`` ((offset, stored CRC) of DataEnd) and, while
    iterating, ``last_chunk``: the chunk the block just yielded came from (None for periods
    joined across chunks at the end).
    """

    def __init__(self, source):
        self.source = source
        self.path = (str(getattr(source, "name", "<stream>")) if hasattr(source, "read")
                     else os.fspath(source))
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.kinds: dict[int, tuple[str, np.dtype | None]] = {}
        self.n_joints: int | None = None
        self.events: list[dict] = []
        self.metadata: dict[str, dict[str, str]] = {}
        self.config: dict[str, str] = {}
        self.summary: dict | None = None
        self.complete = False
        self.footer_ok = False
        self.truncated_at: int | None = None
        self.size: int | None = None
        self.data_end: tuple[int, int] | None = None
        self.problems: list[Problem] = []
        self.chunks: list[ChunkInfo] = []
        self.chunks_read = 0
        self.chunks_bad = 0
        self.messages: dict[str, int] = {}
        self.last_chunk: ChunkInfo | None = None
        self._loose: dict[str, list[np.ndarray]] = {"master": [], "slave": [], "timing": []}
        self._zstd = None

    def __iter__(self) -> Iterator[np.ndarray]:
        return self.blocks()

    # -- file-level records

    def blocks(self) -> Iterator[np.ndarray]:
        opened = (contextlib.nullcontext(self.source) if hasattr(self.source, "read")
                  else open(self.path, "rb"))  # noqa: SIM115 - entered just below
        with opened as f:
            self.size = _size_of(f)
            # The summary repeats every Schema and Channel record: read them first, so a
            # damaged definition at the start of the file does not make intact chunks
            # undecodable (the data section's own records, read later, take precedence).
            from_summary = self._summary_definitions(f)
            f.seek(0)
            if f.read(8) != MAGIC:
                # A damaged magic still leaves a readable trace when a Header record follows,
                # or when the file's end holds an MCAP footer and summary; anything else is
                # not an MCAP file at all.
                header_follows = (self.size is not None and self.size >= 17
                                  and self._plausible(f, 8) and f.seek(8) == 8
                                  and f.read(1) == bytes([Opcode.HEADER]))
                if not header_follows and not from_summary:
                    raise ValueError(f"{self.path}: not an MCAP file")
                self.problems.append(Problem(0, 8, "the file does not start with the MCAP magic"
                                             + ("" if header_follows else
                                                " and no Header follows; read by its summary")))
                f.seek(8)
            yield from self._records(f)
        block = self._join_loose()
        if block is not None:
            self.last_chunk = None
            yield block

    def _summary_definitions(self, f) -> bool:
        """Define the schemas and channels the summary section holds; False if it has none."""
        size = self.size
        try:
            if size is None or size < 8 + _FOOTER_TAIL or not f.seekable():
                return False
            f.seek(size - _FOOTER_TAIL)
            tail = f.read(_FOOTER_TAIL)
            if tail[:9] != _HEAD.pack(Opcode.FOOTER, 20) or tail[-8:] != MAGIC:
                return False
            summary_start = struct.unpack_from("<Q", tail, 9)[0]
            stop = size - _FOOTER_TAIL
            if not 8 < summary_start < stop or stop - summary_start > _SMALL_RECORD_LIMIT:
                return False
            f.seek(summary_start)
            data = f.read(stop - summary_start)
        except (OSError, ValueError, io.UnsupportedOperation):
            return False
        pos, found = 0, []
        while pos + 9 <= len(data):
            op, length = _HEAD.unpack_from(data, pos)
            if pos + 9 + length > len(data):
                break
            if op in (Opcode.SCHEMA, Opcode.CHANNEL):
                rec = _parse_exact(op, data[pos + 9:pos + 9 + length])
                if rec is not None:
                    found.append((rec, summary_start + pos))
            pos += 9 + length
        # schemas before channels: a channel's kind depends on its schema
        for rec, at in sorted(found, key=lambda r: not isinstance(r[0], Schema)):
            self._define(rec, at)
        return bool(found)

    def _records(self, f) -> Iterator[np.ndarray]:
        size = self.size
        pos = 8
        # The chunk last read and the message indexes met since; decoded at the next record
        # that is not one of its indexes.
        pending: tuple[ChunkInfo, bytes, dict[int, np.ndarray]] | None = None
        while True:
            head = f.read(9)
            if len(head) < 9:
                if head:
                    self._truncated(pos, f"a record header is cut after {len(head)} of 9 bytes")
                break  # otherwise the file ends on a record boundary: incomplete, not damaged
            op, length = _HEAD.unpack(head)
            end = pos + 9 + length
            if not 0 < op < 16:
                why = f"opcode 0x{op:02x} is not an MCAP record"
            elif size is not None and end > size:
                why = (f"{_op_name(op)} record length {length} runs past the end of the file "
                       f"({size} bytes)")
            elif length > _SMALL_RECORD_LIMIT and op != Opcode.CHUNK:
                why = f"{_op_name(op)} record length {length} is implausibly large"
            else:
                why = None
            if why is None and op == Opcode.MESSAGE_INDEX:
                body = f.read(length)
                if length >= 6:
                    cid, n = struct.unpack_from("<HI", body)
                    if n + 6 == length and n % 16 == 0:
                        if pending is not None:
                            pending[2][cid] = np.frombuffer(body, INDEX_ENTRY, offset=6)
                        pos = end
                        continue
                why = "MessageIndex record is malformed"
            if pending is not None:
                yield from self._chunk(*pending)
                pending = None
            if why is None:
                if op == Opcode.CHUNK:
                    why, pending = self._read_chunk(f, pos, length)
                elif op == Opcode.MESSAGE:
                    body = f.read(length)
                    if length >= 22 and struct.unpack_from("<H", body)[0] in self.channels:
                        # A message outside any chunk: decode it as a one-record chunk.
                        yield from self._chunk(None, head + body, {}, pos)
                    else:
                        why = "Message record is malformed or on an undefined channel"
                elif op == Opcode.DATA_END:
                    body = f.read(length)
                    if length == 4:
                        # Only close() writes it, after the summary metadata.
                        self.complete = True
                        self.data_end = (pos, struct.unpack("<I", body)[0])
                        self._check_tail(f, end)
                        break
                    why = "DataEnd record is malformed"
                elif op == Opcode.FOOTER:
                    if length == 20:
                        f.read(length)
                        self.complete = True
                        self.footer_ok = f.read(8) == MAGIC
                        break
                    why = "Footer record is malformed"
                else:
                    why = self._small_record(f, pos, op, length)
            if why is None:
                pos = end
                continue
            pos = self._resync(f, pos, op, length, end, why)
            if pos is None:
                break
        if pending is not None:
            yield from self._chunk(*pending)

    def _resync(self, f, pos: int, op: int, length: int, end: int, why: str) -> int | None:
        """Offset of the next plausible record after the bad one at ``pos`` (None: none left)."""
        size = self.size
        info = None
        if op == Opcode.CHUNK:
            info = ChunkInfo(pos, None)
            self.chunks.append(info)
            self._bad(info, why, report=False)
        if size is None or not getattr(f, "seekable", lambda: False)():
            self.problems.append(Problem(pos, None, f"{why}; the stream cannot be searched for "
                                                    "the next record, reading stops here"))
            return None
        found = self._search(f, pos + 1)
        if found is None:
            if 0 < op < 16 and end > size:
                self._truncated(pos, f"{_op_name(op)} record at byte {pos} needs {9 + length} "
                                     f"bytes, {size - pos} remain")
                if info is not None:
                    info.what = f"cut off by the end of the file at byte {size}"
            else:
                self.problems.append(Problem(pos, size - pos, f"{why}; no readable record "
                                                              "follows up to the end of the file"))
            return None
        f.seek(found)
        op_found = _HEAD.unpack(f.read(9))[0]
        f.seek(found)  # _plausible left the stream elsewhere
        self.problems.append(Problem(pos, found - pos, f"{why}; skipped {found - pos} bytes to "
                                                       f"the {_op_name(op_found)} record at byte "
                                                       f"{found}"))
        return found

    def _search(self, f, start: int) -> int | None:
        size = self.size
        base = start
        while base + 9 <= size:
            f.seek(base)
            win = f.read(_RESYNC_WINDOW + 8)
            n = len(win) - 8  # offsets whose 9-byte record header lies inside the window
            if n <= 0:
                return None
            arr = np.frombuffer(win, np.uint8)
            cand = np.flatnonzero(_RESYNC_OPS[arr[:n]])
            if len(cand):
                lens = arr[cand[:, None] + LEN_BYTES].view("<u8").ravel()
                room = (size - base - 9 - cand).astype(np.uint64)
                for c in cand[lens <= room].tolist():
                    if self._plausible(f, base + c):
                        return base + c
            base += n
        return None

    def _plausible(self, f, off: int) -> bool:
        """Whether a record that parses, with a length that fits its content, starts at off."""
        try:
            return self._plausible_at(f, off)
        except (struct.error, ValueError, OverflowError):
            return False  # a short read near the end of the file: nothing starts there

    def _plausible_at(self, f, off: int) -> bool:
        f.seek(off)
        op, length = _HEAD.unpack(f.read(9))
        if op == Opcode.CHUNK:
            if length < 40:
                return False
            start, stop, usize, _, clen = _CHUNK_FIXED.unpack(f.read(32))
            if clen not in (0, 3, 4):
                return False
            rest = f.read(clen + 8)
            comp = rest[:clen]
            (n,) = struct.unpack_from("<Q", rest, clen)
            return (comp in _COMPRESSIONS and n == length - 40 - clen and start <= stop
                    and usize < 1 << 40 and (comp != b"" or usize == n))
        if op == Opcode.MESSAGE_INDEX:
            if length < 6:
                return False
            cid, n = struct.unpack("<HI", f.read(6))
            return n + 6 == length and n % 16 == 0 and (not self.channels or cid in self.channels)
        if length > _SMALL_RECORD_LIMIT:
            return False
        if op == Opcode.MESSAGE:
            return length >= 22 and struct.unpack("<H", f.read(2))[0] in self.channels
        if op == Opcode.DATA_END:
            return length == 4
        if op == Opcode.FOOTER:
            if length != 20:
                return False
            summary_start, offset_start, _ = struct.unpack("<QQI", f.read(20))
            return (summary_start < off and offset_start < off and f.read(8) == MAGIC)
        return _parse_exact(op, f.read(length)) is not None

    def _truncated(self, pos: int, detail: str) -> None:
        self.truncated_at = self.size
        self.problems.append(Problem(pos, None if self.size is None else self.size - pos,
                                     f"file truncated at byte {self.size}: {detail}"))

    def _check_tail(self, f, pos: int) -> None:
        """After DataEnd: whether the file still ends in a Footer and the closing magic."""
        size = self.size
        if size is None:
            return
        if size - pos >= _FOOTER_TAIL:
            f.seek(size - _FOOTER_TAIL)
            tail = f.read(_FOOTER_TAIL)
            if tail[:9] == _HEAD.pack(Opcode.FOOTER, 20) and tail[-8:] == MAGIC:
                self.footer_ok = True
                return
        if size - pos <= _SMALL_RECORD_LIMIT:
            # bytes appended after a complete file are not a truncation: find its real end
            f.seek(pos)
            rest = f.read(size - pos)
            j = rest.find(_HEAD.pack(Opcode.FOOTER, 20))
            while j >= 0:
                if rest[j + _FOOTER_TAIL - 8:j + _FOOTER_TAIL] == MAGIC:
                    end = pos + j + _FOOTER_TAIL
                    self.footer_ok = True
                    self.problems.append(Problem(end, size - end, (
                        f"{size - end} bytes follow the closing magic at byte {end}")))
                    return
                j = rest.find(_HEAD.pack(Opcode.FOOTER, 20), j + 1)
        self.truncated_at = size
        self.problems.append(Problem(pos, size - pos, (
            f"file truncated at byte {size}: the summary section after DataEnd has no Footer "
            "and closing magic")))

    def _bad(self, info: ChunkInfo, what: str, report: bool = True) -> None:
        info.ok = False
        info.what = what
        self.chunks_bad += 1
        if report:
            self.problems.append(Problem(info.offset, info.length, what))

    def _read_chunk(self, f, pos: int, length: int):
        """(problem with the record framing, pending chunk); neither when the chunk is bad."""
        if length < 40:
            return "Chunk record is too short for a chunk header", None
        start, stop, usize, crc, clen = _CHUNK_FIXED.unpack(f.read(32))
        if clen > 16 or 40 + clen > length:
            return "Chunk header is inconsistent with the record length", None
        rest = f.read(clen + 8)
        comp = bytes(rest[:clen])
        (n,) = struct.unpack_from("<Q", rest, clen)
        if n != length - 40 - clen:
            return (f"Chunk header gives {n} data bytes where the record length leaves "
                    f"{length - 40 - clen}"), None
        info = ChunkInfo(pos, 9 + length, start, stop)
        self.chunks.append(info)
        raw = f.read(n)
        compression = _COMPRESSIONS.get(comp)
        try:
            if compression == "zstd":
                if self._zstd is None:
                    import zstandard

                    # One decompressor for the file: creating one costs a context per chunk.
                    self._zstd = zstandard.ZstdDecompressor()
                data = self._zstd.decompress(raw, max_output_size=usize)
            elif compression == "lz4":
                import lz4.frame

                data = lz4.frame.decompress(raw)
            elif compression == "":
                data = raw
            else:
                self._bad(info, f"chunk compression {comp!r} is not supported")
                return None, None
        except Exception as e:  # noqa: BLE001 - zstd and lz4 raise their own error types
            self._bad(info, f"chunk does not decompress ({compression}: {e})")
            return None, None
        if len(data) != usize:
            self._bad(info, f"chunk decompresses to {len(data)} bytes, its header says {usize}")
            return None, None
        if crc and zlib.crc32(data) != crc:
            self._bad(info, f"chunk fails its CRC check (stored 0x{crc:08x}, "
                            f"data 0x{zlib.crc32(data):08x})")
            return None, None
        return None, (info, data, {})

    def _small_record(self, f, pos: int, op: int, length: int) -> str | None:
        body = f.read(length)
        rec = _parse_exact(op, body)
        if rec is None:
            return f"{_op_name(op)} record does not parse"
        if op in (Opcode.SCHEMA, Opcode.CHANNEL):
            self._define(rec, pos)
        elif op == Opcode.METADATA:
            self._metadata(rec, pos)
        # Header, attachments and summary-section records carry nothing the rows need.
        return None

    def _define(self, rec, pos: int) -> None:
        if isinstance(rec, Schema):
            self.schemas[rec.id] = rec
            return
        try:
            kind = self._kind(rec)
        except ValueError as e:  # UnicodeDecodeError included: a damaged schema text
            self.problems.append(Problem(pos, None, f"channel {rec.topic} is unusable: {e}"))
            if self.kinds.get(rec.id, ("other", None))[1] is not None:
                return  # the summary's copy of it was usable: keep that one
            kind = ("other", None)
        self.channels[rec.id] = rec
        self.kinds[rec.id] = kind

    def _kind(self, c: Channel) -> tuple[str, np.dtype | None]:
        schema = self.schemas.get(c.schema_id)
        name = schema.name if schema else ""
        side = {TOPICS["master"]: "master", TOPICS["slave"]: "slave"}.get(c.topic)
        if side and name == JOINT_SCHEMA_NAME:
            payload = payload_dtype(name, schema.data.decode())
            n = payload["position"].shape[0]
            if self.n_joints not in (None, n):
                raise ValueError("/master and /slave disagree on joint count")
            self.n_joints = n
            return side, record_dtype(payload)
        if c.topic == TOPICS["timing"] and name == TIMING_SCHEMA_NAME:
            return "timing", record_dtype(payload_dtype(name, schema.data.decode()))
        if c.topic == TOPICS["events"] and name == LOG_SCHEMA_NAME:
            return "events", None
        return "other", None

    def _metadata(self, m: Metadata, pos: int) -> None:
        if m.name == "config":
            self.config = dict(m.metadata)
        elif m.name == "summary":
            try:
                self.summary = {k: json.loads(v) for k, v in m.metadata.items()}
            except ValueError as e:
                self.problems.append(Problem(pos, None, f"summary metadata is not JSON: {e}"))
        else:
            self.metadata[m.name] = dict(m.metadata)

    # -- chunk contents

    def _chunk(self, info: ChunkInfo | None, data: bytes, index: dict[int, np.ndarray],
               pos: int | None = None) -> Iterator[np.ndarray]:
        try:
            at = info.offset if info else pos
            per_kind, counts, events = self._decode(data, index, at)
            m, s, t = (per_kind.get(k) for k in ("master", "slave", "timing"))
            rows = None
            if (m is not None and s is not None and t is not None
                    and np.array_equal(m["data"]["k"], t["data"]["k"])
                    and np.array_equal(s["data"]["k"], t["data"]["k"])):
                rows = _assemble_rows(self.n_joints, m["data"], s["data"], t["data"])
        except (ValueError, IndexError, struct.error) as e:
            # The chunk passed its CRC (or has none): what is wrong is its content.
            if info is not None:
                self._bad(info, f"chunk content is unreadable: {e}")
            else:
                self.problems.append(Problem(pos, len(data), f"message is unreadable: {e}"))
            return
        for offs in events:
            self._decode_events(data, offs, at)
        total = 0
        for cid, count in counts.items():
            topic = self.channels[cid].topic if cid in self.channels else f"<channel {cid}>"
            self.messages[topic] = self.messages.get(topic, 0) + count
            total += count
        if info is not None:
            self.chunks_read += 1
            info.ok = True
            info.messages = total
        if rows is not None:
            if info is not None:
                info.periods = len(rows)
            self.last_chunk = info
            yield rows
        else:
            # Periods split across chunks (not something TraceWriter produces): join at the end.
            for kind, recs in per_kind.items():
                self._loose[kind].append(np.ascontiguousarray(recs["data"]))

    def _decode(self, data: bytes, index: dict[int, np.ndarray], pos: int):
        """Message records of a chunk by kind, messages per channel and the offsets of its
        events; raises if the chunk is malformed."""
        buf = np.frombuffer(data, np.uint8)
        offsets = self._indexed_offsets(buf, index) if index else None
        if offsets is None:
            offsets = self._walk(data, pos)
        per_kind: dict[str, np.ndarray] = {}
        counts: dict[int, int] = {}
        events = []
        for cid, offs in offsets.items():
            kind, dt = self.kinds.get(cid, ("other", None))
            if kind == "events":
                events.append(offs)
            elif dt is not None and len(offs):
                per_kind[kind] = self._gather(buf, offs, dt, cid)
            counts[cid] = len(offs)
        return per_kind, counts, events

    def _indexed_offsets(self, buf: np.ndarray, index: dict[int, np.ndarray]):
        """Message offsets from the message indexes, or None when they do not cover the chunk.

        The indexes are trusted only if the records they point at account for every byte of
        the chunk; otherwise (a crash cut them off, or the chunk holds other records) the
        chunk is walked record by record.
        """
        out = {}
        starts, ends = [], []
        for cid, entries in index.items():
            offs = np.sort(entries["offset"].astype(np.int64))
            if len(offs) and (offs[0] < 0 or offs[-1] + MSG_HEADER_SIZE > len(buf)):
                return None
            # One gather of every record's opcode, length and channel id.
            heads = buf[offs[:, None] + HEAD_BYTES].view(REC_HEAD)[:, 0]
            # An index under a wrong channel id (a damaged index record) would still cover
            # the chunk, and would hand one topic's messages to another.
            if np.any(heads["op"] != Opcode.MESSAGE) or np.any(heads["chan"] != cid):
                return None
            starts.append(offs)
            ends.append(offs + 9 + heads["len"].astype(np.int64))
            out[cid] = offs
        if not starts:
            return None
        # The records must tile the chunk: each starts where the one before ends.  A sum of
        # lengths would accept a damaged entry repeating another's offset, and drop a period.
        st, en = np.concatenate(starts), np.concatenate(ends)
        order = np.argsort(st, kind="stable")
        st, en = st[order], en[order]
        if st[0] != 0 or en[-1] != len(buf) or np.any(st[1:] != en[:-1]):
            return None
        return out

    def _walk(self, data: bytes, pos: int) -> dict[int, np.ndarray]:
        found: dict[int, list[int]] = {}
        at, end = 0, len(data)
        while at + 9 <= end:
            op, length = _HEAD.unpack_from(data, at)
            if at + 9 + length > end:
                raise ValueError(f"a {_op_name(op)} record at chunk byte {at} runs past the end "
                                 "of the chunk")
            if op == Opcode.MESSAGE:
                if length < 22:
                    raise ValueError(f"a Message record at chunk byte {at} is too short")
                (cid,) = struct.unpack_from("<H", data, at + 9)
                found.setdefault(cid, []).append(at)
            elif op in (Opcode.SCHEMA, Opcode.CHANNEL):
                rec = _parse_exact(op, data[at + 9:at + 9 + length])
                if rec is None:
                    raise ValueError(f"a {_op_name(op)} record at chunk byte {at} does not parse")
                self._define(rec, pos)
            at += 9 + length
        if at != end:
            raise ValueError(f"the chunk ends inside a record header at chunk byte {at}")
        return {cid: np.array(offs, np.int64) for cid, offs in found.items()}

    def _gather(self, buf: np.ndarray, offs: np.ndarray, dt: np.dtype, cid: int) -> np.ndarray:
        size = dt.itemsize
        if offs[-1] + size > len(buf):
            raise ValueError("message runs past the end of its chunk")
        step = int(offs[1] - offs[0]) if len(offs) > 1 else size
        if step >= size and np.all(np.diff(offs) == step):
            # TraceWriter lays periods out at a fixed stride: view them without copying.
            recs = np.ndarray((len(offs),), dtype=dt, buffer=buf, offset=int(offs[0]),
                              strides=(step,))
        else:
            recs = buf[offs[:, None] + np.arange(size)].view(dt).reshape(len(offs))
        if np.any(recs["len"] != size - 9) or np.any(recs["chan"] != cid):
            raise ValueError(f"messages on {self.channels[cid].topic} do not match its schema")
        return recs

    def _decode_events(self, data: bytes, offs: np.ndarray, pos: int) -> None:
        for off in offs.tolist():
            (length,) = struct.unpack_from("<Q", data, off + 1)
            try:
                msg = json.loads(data[off + MSG_HEADER_SIZE:off + 9 + length])
                ts = msg.get("timestamp", {})
                ns = int(ts.get("sec", 0)) * 1_000_000_000 + int(ts.get("nsec", 0))
                level = msg.get("level", 0)
                event = {
                    "t": ns / 1e9,
                    "level": LEVEL_NAMES.get(level, "unknown") if isinstance(level, int)
                    else "unknown",
                    "message": str(msg.get("message", "")),
                    "name": str(msg.get("name", "")),
                }
            except (ValueError, TypeError, AttributeError) as e:
                self.problems.append(Problem(pos, None, f"an event is not a foxglove.Log: {e}"))
                continue
            self.events.append(event)

    def _join_loose(self) -> np.ndarray | None:
        parts = self._loose
        if not any(parts.values()):
            return None
        if not all(parts.values()):
            return None  # a side is missing entirely: no complete period to rebuild
        m, s, t = (np.concatenate(parts[k]) for k in ("master", "slave", "timing"))
        return _join_periods(self.n_joints, m, s, t)


def iter_rows(path) -> Iterator[np.ndarray]:
    """Row blocks of a trace, one per chunk, for summaries in bounded memory.

    Damaged parts are skipped; use ``TraceScan`` directly to learn what was skipped.
    """
    yield from TraceScan(path).blocks()


def read_trace(path) -> Trace:
    """Read a whole trace, stepping over damage (listed in ``Trace.problems``).

    Also reads a file whose writer never closed it (``complete`` False).
    """
    sc = TraceScan(path)
    blocks = list(sc.blocks())
    if sc.n_joints is None:
        raise ValueError(f"{sc.path}: no bilateral/JointSample channel in this file")
    stride = record.stride(sc.n_joints)
    rows = np.concatenate(blocks) if blocks else np.empty((0, stride))
    return Trace(
        n_joints=sc.n_joints,
        rows=rows,
        events=sc.events,
        config_name=sc.config.get("name", ""),
        config_hash=sc.config.get("hash", ""),
        config_yaml=sc.config.get("yaml", ""),
        metadata=sc.metadata,
        summary=sc.summary,
        complete=sc.complete,
        problems=sc.problems,
    )

