"""What a trace's records mean: channel definitions, metadata, and chunks decoded to rows.

``ChunkDecoder`` is the half of ``TraceScan`` (``scan``) that gives the records it meets their
meaning, while the scan finds them and steps over damage.  A chunk's messages are located
through the message indexes that follow it (or, when those do not account for every byte of
the chunk, by walking its records), and each topic's messages are viewed as one numpy array,
so no message record is parsed in Python.  The payloads are decoded by the schemas stored in
the file.  ``assemble_rows`` and ``join_periods`` turn the ``/master``, ``/slave`` and
``/loop/timing`` payloads of the same periods into record.py rows; the check's indexed read
(``indexed``) builds its rows with them too.  What cannot be decoded becomes a ``Problem``.
The record parsing both halves of the scan use (``RECORD_HEAD``, ``parse_exact``,
``op_name``) lives here as well.
"""

from __future__ import annotations

import functools
import io
import json
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    Header,
    McapRecord,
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
    JOINT_FIELDS,
    JOINT_SCHEMA_NAME,
    LEVEL_NAMES,
    LOG_SCHEMA_NAME,
    MSG_HEADER_SIZE,
    REC_HEAD,
    TIMING_SCHEMA_NAME,
    TOPICS,
    payload_dtype,
    record_bytes,
    record_dtype,
)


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


_OP_NAMES: dict[int, str] = {
    Opcode.HEADER: "Header", Opcode.FOOTER: "Footer", Opcode.SCHEMA: "Schema",
    Opcode.CHANNEL: "Channel", Opcode.MESSAGE: "Message", Opcode.CHUNK: "Chunk",
    Opcode.MESSAGE_INDEX: "MessageIndex", Opcode.CHUNK_INDEX: "ChunkIndex",
    Opcode.ATTACHMENT: "Attachment", Opcode.ATTACHMENT_INDEX: "AttachmentIndex",
    Opcode.STATISTICS: "Statistics", Opcode.METADATA: "Metadata",
    Opcode.METADATA_INDEX: "MetadataIndex", Opcode.SUMMARY_OFFSET: "SummaryOffset",
    Opcode.DATA_END: "DataEnd",
}


class _RecordType(Protocol):
    """An mcap.records class: each has a static ``read`` (their base class declares none)."""

    def read(self, stream: ReadDataStream) -> McapRecord: ...


# Records the reader parses whole.  Their framing is checked by writing the parsed record back
# and comparing bytes: mcap's read functions accept short reads, so parsing alone would take a
# corrupted string length for a record.
_RECORD_TYPES: dict[int, _RecordType] = {
    Opcode.HEADER: Header, Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel,
    Opcode.METADATA: Metadata, Opcode.STATISTICS: Statistics, Opcode.CHUNK_INDEX: ChunkIndex,
    Opcode.METADATA_INDEX: MetadataIndex, Opcode.SUMMARY_OFFSET: SummaryOffset,
    Opcode.ATTACHMENT: Attachment, Opcode.ATTACHMENT_INDEX: AttachmentIndex,
}
RECORD_HEAD = struct.Struct("<BQ")  # every record's opcode and length


def op_name(op: int) -> str:
    return _OP_NAMES.get(op, f"opcode 0x{op:02x}")


def parse_exact(op: int, body: bytes):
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


@functools.lru_cache(maxsize=8)
def _joint_columns(n: int) -> dict[str, dict[str, list[int]]]:
    return {side: {f: [record.index(f, side, j, n) for j in range(n)] for f in record.JOINT}
            for side in record.SIDES}


def assemble_rows(n: int, m: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """record.py rows from the /master, /slave and /loop/timing payloads of the same periods."""
    cols = _joint_columns(n)
    rows = np.empty((len(t), record.stride(n)))
    for f in record.HEADER:
        name = HEADER_FIELDS[f][0]
        # an older trace's timing lacks the optional fields (format.OPTIONAL_HEADER)
        rows[:, record.index(f)] = t[name] if name in (t.dtype.names or ()) else np.nan
    for side, data in (("master", m), ("slave", s)):
        for f in record.JOINT:
            name = JOINT_FIELDS[f][0]
            rows[:, cols[side][f]] = data[name] if name in (data.dtype.names or ()) else np.nan
    return rows


def join_periods(n: int, m: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rows of the periods all three payload arrays hold, matched by k, in k order."""
    k, im, it = np.intersect1d(m["k"], t["k"], return_indices=True)
    k, i2, js = np.intersect1d(k, s["k"], return_indices=True)
    return assemble_rows(n, m[im[i2]], s[js], t[it[i2]])


class ChunkDecoder:
    """Channels, metadata, events and rows from a trace's records, as ``TraceScan`` meets them.

    Holds what the records defined so far (``schemas``, ``channels``, the decoding ``kinds``
    of the channels, ``n_joints``), what they carried (``events``, ``metadata``, ``config``,
    ``summary``) and the account of the chunks decoded (``chunks_read``, ``chunks_bad``,
    ``messages`` per topic, ``last_chunk``, ``problems``).
    """

    def __init__(self) -> None:
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.kinds: dict[int, tuple[str, np.dtype | None]] = {}
        self.n_joints: int | None = None
        self.events: list[dict] = []
        self.metadata: dict[str, dict[str, str]] = {}
        self.config: dict[str, str] = {}
        self.summary: dict | None = None
        self.problems: list[Problem] = []
        self.chunks_read = 0
        self.chunks_bad = 0
        self.messages: dict[str, int] = {}
        self.last_chunk: ChunkInfo | None = None
        self._loose: dict[str, list[np.ndarray]] = {"master": [], "slave": [], "timing": []}

    # -- records

    def _bad(self, info: ChunkInfo, what: str, report: bool = True) -> None:
        info.ok = False
        info.what = what
        self.chunks_bad += 1
        if report:
            self.problems.append(Problem(info.offset, info.length, what))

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
        if schema is None:
            return "other", None
        name = schema.name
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
        """Rows of a chunk (``info``), or of a message outside any chunk at byte ``pos``."""
        at = info.offset if info is not None else pos
        assert at is not None  # a message outside any chunk comes with its offset
        try:
            per_kind, counts, events = self._decode(data, index, at)
            m, s, t = (per_kind.get(k) for k in ("master", "slave", "timing"))
            rows = None
            if (self.n_joints is not None and m is not None and s is not None and t is not None
                    and np.array_equal(m["data"]["k"], t["data"]["k"])
                    and np.array_equal(s["data"]["k"], t["data"]["k"])):
                rows = assemble_rows(self.n_joints, m["data"], s["data"], t["data"])
        except (ValueError, IndexError, struct.error) as e:
            # The chunk passed its CRC (or has none): what is wrong is its content.
            if info is not None:
                self._bad(info, f"chunk content is unreadable: {e}")
            else:
                self.problems.append(Problem(at, len(data), f"message is unreadable: {e}"))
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
            op, length = RECORD_HEAD.unpack_from(data, at)
            if at + 9 + length > end:
                raise ValueError(f"a {op_name(op)} record at chunk byte {at} runs past the end "
                                 "of the chunk")
            if op == Opcode.MESSAGE:
                if length < 22:
                    raise ValueError(f"a Message record at chunk byte {at} is too short")
                (cid,) = struct.unpack_from("<H", data, at + 9)
                found.setdefault(cid, []).append(at)
            elif op in (Opcode.SCHEMA, Opcode.CHANNEL):
                rec = parse_exact(op, data[at + 9:at + 9 + length])
                if rec is None:
                    raise ValueError(f"a {op_name(op)} record at chunk byte {at} does not parse")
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
        if not all(parts.values()) or self.n_joints is None:
            return None  # a side is missing entirely: no complete period to rebuild
        m, s, t = (np.concatenate(parts[k]) for k in ("master", "slave", "timing"))
        return join_periods(self.n_joints, m, s, t)
