"""MCAP traces of a run: schemas, writer, reader.

A trace holds, per control period, one ``/master`` and one ``/slave`` message
(``bilateral/JointSample``) and one ``/loop/timing`` message (``bilateral/LoopTiming``), all
three ``ros1``-encoded so Foxglove plots them without plugins while every payload stays a
fixed-size little-endian struct that numpy reads in bulk.  Events go to ``/events`` as
JSON ``foxglove.Log``.  The resolved config is the ``config`` metadata record, the caller's run
summary the ``summary`` record written at close.

Writing goes around ``mcap.writer.Writer``: its ``add_message`` costs about 3 us a message in
Python, which alone caps a trace at ~100 k periods/s before any serialisation.  Here the
message records of a whole batch are one numpy structured array (one ``tobytes()`` per batch),
and a chunk's message indexes are built the same way; the rare records (header, schemas,
channels, chunks, metadata, summary, footer) are serialised with ``mcap.records`` so the
container details stay the library's.  The reader scans the file chunk by chunk and locates
messages through the message indexes that follow every chunk, so it never parses a message
record in Python and also reads files that lost their summary in a crash.  It steps over
damage (a chunk failing its CRC, a corrupted record length, a file cut off mid-chunk) and lists
what it stepped over as ``Problem`` records; ``bilateral.trace_check`` builds its report on that.
"""

from __future__ import annotations

import contextlib
import functools
import io
import json
import math
import os
import re
import struct
import zlib
from dataclasses import dataclass, field
from typing import Any, BinaryIO, Iterator

import numpy as np
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from . import record

__all__ = [
    "TraceWriter",
    "Trace",
    "TraceScan",
    "Problem",
    "ChunkInfo",
    "read_trace",
    "iter_rows",
    "joint_sample_schema",
    "loop_timing_schema",
    "LOG_SCHEMA",
    "TOPICS",
]

_MAGIC = b"\x89MCAP0\r\n"
_LIBRARY = "bilateral.trace/1"

TOPICS = {"master": "/master", "slave": "/slave", "timing": "/loop/timing", "events": "/events"}
_JOINT_SCHEMA_NAME = "bilateral/JointSample"
_TIMING_SCHEMA_NAME = "bilateral/LoopTiming"
_LOG_SCHEMA_NAME = "foxglove.Log"

# Message field name, ros1 type and unit comment for every record.py field.  Names are what a
# Foxglove user sees in the plot panel, so they spell out what the short record names mean.
_JOINT_FIELDS = {
    "q": ("position", "float64", "rad: true plant position (simulation only, NaN on hardware)"),
    "v": ("velocity", "float64", "rad/s: true plant velocity (simulation only)"),
    "q_meas": ("position_measured", "float64", "rad: unwrapped measured position"),
    "v_est": ("velocity_estimate", "float64", "rad/s: velocity the controller used"),
    "enc_reg": ("encoder_count", "uint32", "counts: raw encoder counter register, after wrap"),
    "tau": ("controller_output", "float64",
            "plant input units (V on the rig): eq. 18 output before saturation"),
    "command": ("command", "float64", "plant input units (V on the rig): after saturation"),
    "applied": ("applied", "float64",
                "plant input units (V on the rig): command acting on the plant this period"),
    "f_ext": ("external_force", "float64",
              "plant force units: true external force at the sample (operator or wall)"),
    "f_meas": ("measured_force", "float64",
               "plant force units: force sensor reading converted to plant units"),
    "f_star": ("exogenous_force", "float64",
               "plant force units: exogenous force F*(t), the operator profile on the master"),
}
_HEADER_FIELDS = {
    "k": ("k", "uint64", "period index"),
    "t": ("t", "float64", "s: sample time (virtual in lock-step, monotonic in real time)"),
    "wake_latency_ns": ("wake_latency_ns", "int64", "ns: how late the loop woke this period"),
    "compute_ns": ("compute_ns", "int64", "ns: read, update and write time"),
    "overruns": ("overruns", "uint64", "count: cumulative overruns"),
    "fault": ("fault", "uint32", "fault word, bit set; 0 means none"),
    "state": ("state", "uint8", "loop lifecycle state code"),
}
# A field added to record.py must get a message field here, or traces would drop it silently.
if set(_JOINT_FIELDS) != set(record.JOINT) or set(_HEADER_FIELDS) != set(record.HEADER):
    raise RuntimeError("bilateral.trace field tables are out of step with bilateral.record")

_ROS1_NUMPY = {
    "bool": "u1", "uint8": "u1", "int8": "i1", "uint16": "<u2", "int16": "<i2",
    "uint32": "<u4", "int32": "<i4", "uint64": "<u8", "int64": "<i8",
    "float32": "<f4", "float64": "<f8",
}

_LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}
_LEVEL_NAMES = {v: k for k, v in _LEVELS.items()}
_LEVEL_NAMES[0] = "unknown"

# foxglove.Log as Foxglove's JSON schema defines it (the core fields; Foxglove recognises the
# schema by its name, the text documents the payload).
LOG_SCHEMA = {
    "title": "foxglove.Log",
    "description": "A log message",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
            },
            "description": "Timestamp of log message",
        },
        "level": {
            "title": "foxglove.LogLevel",
            "description": "Log level",
            "oneOf": [
                {"title": "UNKNOWN", "const": 0, "description": "Unknown log level"},
                {"title": "DEBUG", "const": 1, "description": "Debug log level"},
                {"title": "INFO", "const": 2, "description": "Info log level"},
                {"title": "WARNING", "const": 3, "description": "Warning log level"},
                {"title": "ERROR", "const": 4, "description": "Error log level"},
                {"title": "FATAL", "const": 5, "description": "Fatal log level"},
            ],
        },
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}

_RESERVED_METADATA = ("config", "summary")

# Message record prefix, see the MCAP spec: opcode, record length, channel id, sequence,
# log_time, publish_time.  Kept as a numpy dtype so a batch of messages is one array.
_MSG_HEADER = [("op", "u1"), ("len", "<u8"), ("chan", "<u2"), ("seq", "<u4"),
               ("log_time", "<u8"), ("publish_time", "<u8")]
_MSG_HEADER_SIZE = 31
_INDEX_ENTRY = np.dtype([("log_time", "<u8"), ("offset", "<u8")])
_LEN_BYTES = np.arange(1, 9)  # where a record's u64 length sits after its opcode
_REC_HEAD = np.dtype([("op", "u1"), ("len", "<u8"), ("chan", "<u2")])  # a message's first bytes
_HEAD_BYTES = np.arange(_REC_HEAD.itemsize)


# ----------------------------------------------------------------------------------- schemas


def joint_sample_schema(n_joints: int) -> str:
    """ros1msg text of ``bilateral/JointSample`` for ``n_joints`` joints."""
    lines = [
        f"# One side (master or slave) of one control period, {n_joints} joint(s).",
        "# Fixed-length arrays, indexed by joint.",
        "# period index; joins /master, /slave and /loop/timing",
        "uint64 k",
    ]
    for f in record.JOINT:
        name, typ, comment = _JOINT_FIELDS[f]
        lines += [f"# {comment}", f"{typ}[{n_joints}] {name}"]
    return "\n".join(lines) + "\n"


def loop_timing_schema() -> str:
    """ros1msg text of ``bilateral/LoopTiming``."""
    lines = ["# Timing and status of one control period."]
    for f in record.HEADER:
        name, typ, comment = _HEADER_FIELDS[f]
        lines += [f"# {comment}", f"{typ} {name}"]
    return "\n".join(lines) + "\n"


_FIELD_RE = re.compile(r"(\w+)(?:\[(\d+)\])?\s+(\w+)")


def _schema_dtype(text: str) -> np.dtype:
    """Payload dtype of a flat ros1msg schema with scalars and fixed arrays only.

    The reader derives the layout from the schema stored in the file rather than from this
    module's tables, so a trace decodes by what it says it contains.
    """
    fields = []
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        m = _FIELD_RE.fullmatch(line)
        if m is None or m.group(1) not in _ROS1_NUMPY:
            raise ValueError(f"unsupported ros1msg field in trace schema: {raw!r}")
        typ, count, name = m.groups()
        if count is None:
            fields.append((name, _ROS1_NUMPY[typ]))
        else:
            fields.append((name, _ROS1_NUMPY[typ], (int(count),)))
    return np.dtype(fields)


def _payload_dtype(schema_name: str, text: str) -> np.dtype:
    """Payload dtype of a JointSample or LoopTiming schema, checked to hold every field the
    rows need (a schema damaged in the file must not pass for a valid one)."""
    dt = _schema_dtype(text)
    if schema_name == _JOINT_SCHEMA_NAME:
        need = {"k"} | {name for name, _, _ in _JOINT_FIELDS.values()}
        shapes = {dt[name].shape for name, _, _ in _JOINT_FIELDS.values() if name in dt.names}
        if len(shapes) != 1 or len(next(iter(shapes))) != 1:
            raise ValueError(f"{schema_name} schema has joint fields of different lengths")
    else:
        need = {name for name, _, _ in _HEADER_FIELDS.values()}
    missing = need - set(dt.names or ())
    if missing:
        raise ValueError(f"{schema_name} schema lacks {', '.join(sorted(missing))}")
    return dt


def _record_dtype(payload: np.dtype) -> np.dtype:
    return np.dtype(_MSG_HEADER + [("data", payload)])


def _record_bytes(rec) -> bytes:
    b = RecordBuilder()
    rec.write(b)
    return b.end()


def _time_ns(t: float) -> int:
    t = float(t)
    if not math.isfinite(t) or t < 0:
        raise ValueError(f"trace time must be finite and >= 0, got {t!r}")
    return round(t * 1e9)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"summary value of type {type(o).__name__} is not JSON serialisable")


# ------------------------------------------------------------------------------------ writer


class TraceWriter:
    """Writes one run to an MCAP file.

    ``write`` takes numpy row batches as record.py lays them out; ``log`` adds an event;
    ``close`` (or leaving the ``with`` block) writes the summary metadata and the MCAP summary
    section.  Nothing here reads a clock: the same calls give the same bytes.
    """

    def __init__(
        self,
        path,
        *,
        n_joints: int,
        config_name: str,
        config_hash: str,
        config_yaml: str,
        metadata: dict[str, dict[str, str]] | None = None,
        chunk_seconds: float = 0.25,
        compression: str = "zstd",
        chunk_bytes: int = 1024 * 1024,
    ):
        if int(n_joints) != n_joints or n_joints < 1:
            raise ValueError(f"n_joints must be a positive integer, got {n_joints!r}")
        if not (chunk_seconds > 0 and math.isfinite(chunk_seconds)):
            raise ValueError(f"chunk_seconds must be > 0, got {chunk_seconds!r}")
        if chunk_bytes < 1:
            raise ValueError(f"chunk_bytes must be >= 1, got {chunk_bytes!r}")
        compression = "" if compression in ("none", None) else compression
        if compression == "zstd":
            import zstandard

            # Level 3 is what mcap's own writer uses; one compressor object avoids
            # re-creating its context for every chunk.
            self._compress = zstandard.ZstdCompressor(level=3).compress
        elif compression == "lz4":
            import lz4.frame

            self._compress = lz4.frame.compress
        elif compression == "":
            self._compress = bytes
        else:
            raise ValueError(f"compression must be 'zstd', 'lz4' or 'none', got {compression!r}")
        metadata = dict(metadata or {})
        for name, values in metadata.items():
            if name in _RESERVED_METADATA:
                raise ValueError(f"metadata name {name!r} is reserved by the trace writer")
            if not all(isinstance(k, str) and isinstance(v, str) for k, v in values.items()):
                raise TypeError(f"metadata {name!r} must map str to str")

        self.n_joints = n = int(n_joints)
        self._stride = record.stride(n)
        self._compression = compression
        # Truncating keeps the bound <= chunk_seconds even where the product is not exact.
        self._limit_ns = int(chunk_seconds * 1e9)
        self._chunk_bytes = int(chunk_bytes)
        self.samples_written = 0
        self._closed = False

        self._build_layout(n)

        if hasattr(path, "write"):
            self._file: BinaryIO = path
            self._owns_file = False
        else:
            self._file = open(os.fspath(path), "wb")
            self._owns_file = True
        self._pos = 0
        self._data_crc = 0

        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._message_counts: dict[int, int] = {}
        self._t_min: int | None = None
        self._t_max: int | None = None
        self._last_sample_ns = 0
        self._events = 0
        self._reset_pending()

        try:
            self._emit(_MAGIC)
            self._emit(_record_bytes(Header(profile="", library=_LIBRARY)))
            joint = self._add_schema(_JOINT_SCHEMA_NAME, "ros1msg", joint_sample_schema(n))
            timing = self._add_schema(_TIMING_SCHEMA_NAME, "ros1msg", loop_timing_schema())
            log = self._add_schema(
                _LOG_SCHEMA_NAME, "jsonschema", json.dumps(LOG_SCHEMA, indent=2))
            self._ch_master = self._add_channel(TOPICS["master"], "ros1", joint)
            self._ch_slave = self._add_channel(TOPICS["slave"], "ros1", joint)
            self._ch_timing = self._add_channel(TOPICS["timing"], "ros1", timing)
            self._ch_events = self._add_channel(TOPICS["events"], "json", log)
            self._add_metadata(
                "config", {"name": config_name, "hash": config_hash, "yaml": config_yaml})
            for name, values in metadata.items():
                self._add_metadata(name, dict(values))
            self._file.flush()
        except BaseException:
            if self._owns_file:
                self._file.close()
            raise

    # -- layout

    def _build_layout(self, n: int) -> None:
        self._joint_payload = _schema_dtype(joint_sample_schema(n))
        self._timing_payload = _schema_dtype(loop_timing_schema())
        self._joint_rec = _record_dtype(self._joint_payload)
        self._timing_rec = _record_dtype(self._timing_payload)
        # One period = master, slave and timing records back to back, so a batch serialises
        # with a single tobytes() and each message is a fixed slice of it.
        self._triple = np.dtype(
            [("m", self._joint_rec), ("s", self._joint_rec), ("t", self._timing_rec)])
        self._row_bytes = self._triple.itemsize
        self._rec_offset = {"m": 0, "s": self._joint_rec.itemsize,
                            "t": 2 * self._joint_rec.itemsize}
        self._cols = {
            side: {f: np.array([record.index(f, side, j, n) for j in range(n)])
                   for f in record.JOINT}
            for side in record.SIDES
        }
        self._hcols = {f: record.index(f) for f in record.HEADER}

    # -- low-level output

    def _emit(self, data) -> None:
        self._file.write(data)
        self._data_crc = zlib.crc32(data, self._data_crc)
        self._pos += len(data)

    def _add_schema(self, name: str, encoding: str, text: str) -> int:
        s = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=text.encode())
        self._schemas.append(s)
        self._emit(_record_bytes(s))
        return s.id

    def _add_channel(self, topic: str, encoding: str, schema_id: int) -> int:
        c = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=encoding,
                    schema_id=schema_id, metadata={})
        self._channels.append(c)
        self._emit(_record_bytes(c))
        return c.id

    def _add_metadata(self, name: str, values: dict[str, str]) -> None:
        data = _record_bytes(Metadata(name=name, metadata=values))
        self._metadata_indexes.append(MetadataIndex(offset=self._pos, length=len(data), name=name))
        self._emit(data)

    # -- chunking

    def _reset_pending(self) -> None:
        self._parts: list = []
        self._p_size = 0
        self._p_lo = 0
        self._p_hi = 0
        self._p_index: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}

    def _pending_add(self, data, channel_times: dict[int, np.ndarray],
                     channel_offsets: dict[int, np.ndarray], lo: int, hi: int) -> None:
        if not self._parts:
            self._p_lo, self._p_hi = lo, hi
        else:
            self._p_lo, self._p_hi = min(self._p_lo, lo), max(self._p_hi, hi)
        base = self._p_size
        for cid, times in channel_times.items():
            self._p_index.setdefault(cid, []).append((times, channel_offsets[cid] + base))
        self._parts.append(data)
        self._p_size += len(data)

    def _finish_chunk(self) -> None:
        if not self._parts:
            return
        data = b"".join(self._parts)
        comp = self._compress(data)
        chunk = Chunk(compression=self._compression, data=comp,
                      message_start_time=self._p_lo, message_end_time=self._p_hi,
                      uncompressed_crc=zlib.crc32(data), uncompressed_size=len(data))
        chunk_start = self._pos
        chunk_rec = _record_bytes(chunk)
        self._emit(chunk_rec)

        index_start = self._pos
        offsets: dict[int, int] = {}
        parts = []
        length = 0
        for cid in sorted(self._p_index):
            pieces = self._p_index[cid]
            times = np.concatenate([p[0] for p in pieces])
            offs = np.concatenate([p[1] for p in pieces])
            if len(times) > 1 and np.any(times[1:] < times[:-1]):
                order = np.argsort(times, kind="stable")
                times, offs = times[order], offs[order]
            entries = np.empty(len(times), _INDEX_ENTRY)
            entries["log_time"] = times
            entries["offset"] = offs
            body = entries.tobytes()
            head = struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 6 + len(body), cid, len(body))
            offsets[cid] = index_start + length
            parts += [head, body]
            length += len(head) + len(body)
        self._emit(b"".join(parts))

        self._chunk_indexes.append(ChunkIndex(
            message_start_time=self._p_lo, message_end_time=self._p_hi,
            chunk_start_offset=chunk_start, chunk_length=len(chunk_rec),
            message_index_offsets=offsets, message_index_length=length,
            compression=self._compression, compressed_size=len(comp),
            uncompressed_size=len(data)))
        self._reset_pending()
        # Hand the chunk to the OS now: a crash of this process then loses only what is pending.
        self._file.flush()

    def _count(self, cid: int, n: int, lo: int, hi: int) -> None:
        self._message_counts[cid] = self._message_counts.get(cid, 0) + n
        self._t_min = lo if self._t_min is None else min(self._t_min, lo)
        self._t_max = hi if self._t_max is None else max(self._t_max, hi)

    # -- public

    def write(self, rows: np.ndarray) -> None:
        """Append periods; ``rows`` is ``(n, record.stride(n_joints))`` float64."""
        if self._closed:
            raise ValueError("trace writer is closed")
        rows = np.asarray(rows, dtype=np.float64)
        if rows.ndim == 1:
            rows = rows.reshape(1, -1)
        if rows.ndim != 2 or rows.shape[1] != self._stride:
            raise ValueError(
                f"rows must have shape (n, {self._stride}) for {self.n_joints} joint(s), "
                f"got {rows.shape}")
        n = len(rows)
        if n == 0:
            return

        # Validate everything before touching writer state, so a rejected batch leaves a file
        # that still closes cleanly.
        t = rows[:, self._hcols["t"]]
        if not np.all(np.isfinite(t)) or np.any(t < 0):
            raise ValueError("row times t must be finite and >= 0")
        t_ns = np.rint(t * 1e9)
        if np.any(t_ns >= 2.0**63):
            raise ValueError("row times t are too large for a nanosecond log_time")
        t_ns = t_ns.astype(np.int64)

        buf = np.empty(n, self._triple)
        for f in record.HEADER:
            name, typ, _ = _HEADER_FIELDS[f]
            buf["t"]["data"][name] = self._exact(rows[:, self._hcols[f]], typ, f)
        k = buf["t"]["data"]["k"]
        seq = (k & np.uint64(0xFFFFFFFF)).astype(np.uint32)
        for key, side, cid in (("m", "master", self._ch_master), ("s", "slave", self._ch_slave)):
            rec = buf[key]
            data = rec["data"]
            data["k"] = k
            for f in record.JOINT:
                name, typ, _ = _JOINT_FIELDS[f]
                cols = rows[:, self._cols[side][f]]
                data[name] = cols if typ == "float64" else self._exact(cols, typ, f"{side}.{f}")
            self._fill_header(rec, cid, self._joint_rec.itemsize, seq, t_ns)
        self._fill_header(buf["t"], self._ch_timing, self._timing_rec.itemsize, seq, t_ns)
        blob = memoryview(buf.tobytes())

        rb = self._row_bytes
        cids = ((self._ch_master, "m"), (self._ch_slave, "s"), (self._ch_timing, "t"))
        i = 0
        while i < n:
            if self._parts:
                room = (self._chunk_bytes - self._p_size) // rb
                if room < 1:
                    self._finish_chunk()
                    continue
                lo, hi = self._p_lo, self._p_hi
            else:
                room = max(1, self._chunk_bytes // rb)
                lo = hi = int(t_ns[i])
            seg = t_ns[i:i + room]
            span = (np.maximum(np.maximum.accumulate(seg), hi)
                    - np.minimum(np.minimum.accumulate(seg), lo))
            over = span > self._limit_ns
            j = int(np.argmax(over)) if over.any() else len(seg)
            if j == 0:
                self._finish_chunk()
                continue
            times = t_ns[i:i + j].astype(np.uint64)
            rel = np.arange(j, dtype=np.uint64) * np.uint64(rb)
            s_lo, s_hi = int(seg[:j].min()), int(seg[:j].max())
            self._pending_add(
                blob[i * rb:(i + j) * rb],
                {cid: times for cid, _ in cids},
                {cid: rel + np.uint64(self._rec_offset[key]) for cid, key in cids},
                s_lo, s_hi)
            for cid, _ in cids:
                self._count(cid, j, s_lo, s_hi)
            i += j
            if i < n:
                # The next row would break a bound: end the chunk now rather than on the
                # next call, so it reaches the disk as early as possible.
                self._finish_chunk()
        self.samples_written += n
        self._last_sample_ns = int(t_ns[-1])

    @staticmethod
    def _fill_header(rec: np.ndarray, cid: int, size: int, seq: np.ndarray,
                     t_ns: np.ndarray) -> None:
        rec["op"] = Opcode.MESSAGE
        rec["len"] = size - 9
        rec["chan"] = cid
        rec["seq"] = seq
        rec["log_time"] = t_ns
        rec["publish_time"] = t_ns

    @staticmethod
    def _exact(values: np.ndarray, typ: str, what: str) -> np.ndarray:
        """``values`` cast to the ros1 integer type, refusing anything the cast would change."""
        dt = np.dtype(_ROS1_NUMPY[typ])
        if dt.kind == "f":
            return values
        with np.errstate(invalid="ignore", over="ignore"):
            out = values.astype(dt)
            ok = np.array_equal(out.astype(np.float64), values)
        if not ok:
            raise ValueError(f"{what} must hold integers representable as {typ}")
        return out

    def log(self, t: float, level: str, message: str, name: str = "bilateral") -> None:
        """Append an event at time ``t`` s; ``level`` is debug|info|warning|error|fatal."""
        if self._closed:
            raise ValueError("trace writer is closed")
        try:
            lvl = _LEVELS[level.lower()]
        except (KeyError, AttributeError):
            raise ValueError(f"level must be one of {', '.join(_LEVELS)}, got {level!r}") from None
        ns = _time_ns(t)
        payload = json.dumps(
            {"timestamp": {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000},
             "level": lvl, "message": str(message), "name": str(name), "file": "", "line": 0},
            separators=(",", ":"), ensure_ascii=False).encode()
        seq = self._events & 0xFFFFFFFF
        rec = struct.pack("<BQHIQQ", Opcode.MESSAGE, 22 + len(payload), self._ch_events,
                          seq, ns, ns) + payload
        if self._parts and (
            max(self._p_hi, ns) - min(self._p_lo, ns) > self._limit_ns
            or self._p_size + len(rec) > self._chunk_bytes
        ):
            self._finish_chunk()
        self._pending_add(rec, {self._ch_events: np.array([ns], np.uint64)},
                          {self._ch_events: np.zeros(1, np.uint64)}, ns, ns)
        self._count(self._ch_events, 1, ns, ns)
        self._events += 1

    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        """Write a metadata record now, e.g. a fact learned mid-run.

        ``config`` and ``summary`` are the writer's own.  Writing the same name twice keeps
        both records; the trace reader reports the last one.
        """
        if self._closed:
            raise ValueError("trace writer is closed")
        if not isinstance(name, str) or not name:
            raise ValueError(f"metadata name must be a non-empty string, got {name!r}")
        if name in _RESERVED_METADATA:
            raise ValueError(f"metadata name {name!r} is reserved by the trace writer")
        values = dict(values)
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in values.items()):
            raise TypeError(f"metadata {name!r} must map str to str")
        # Metadata is a top-level record: it must not land between a chunk and that chunk's
        # message indexes, where readers expect only indexes, so the open chunk ends first.
        self._finish_chunk()
        self._add_metadata(name, values)
        self._file.flush()

    def flush(self) -> None:
        """End the chunk in progress and hand it to the OS (e.g. when the loop goes idle)."""
        if not self._closed:
            self._finish_chunk()

    def close(self, summary: dict | None = None) -> None:
        """Finish the file: pending chunk, ``summary`` metadata, MCAP summary section, footer.

        Values of ``summary`` are stored as JSON strings.  Closing twice is a no-op.
        """
        if self._closed:
            return
        try:
            self._finish_chunk()
            if summary is not None:
                self._add_metadata("summary", {
                    str(k): json.dumps(v, sort_keys=True, default=_json_default)
                    for k, v in summary.items()})
            self._write_summary()
            self._file.flush()
        finally:
            self._closed = True
            if self._owns_file:
                self._file.close()

    def _write_summary(self) -> None:
        self._emit(_record_bytes(DataEnd(data_section_crc=self._data_crc)))
        start = self._pos
        b = RecordBuilder()
        offsets = []

        def group(opcode: int, records) -> None:
            g = b.count
            for r in records:
                r.write(b)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=start + g,
                                         group_length=b.count - g))

        group(Opcode.SCHEMA, self._schemas)
        group(Opcode.CHANNEL, self._channels)
        group(Opcode.STATISTICS, [Statistics(
            message_count=sum(self._message_counts.values()),
            schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=0,
            metadata_count=len(self._metadata_indexes),
            chunk_count=len(self._chunk_indexes),
            message_start_time=self._t_min or 0,
            message_end_time=self._t_max or 0,
            channel_message_counts=dict(sorted(self._message_counts.items())))])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        offset_start = start + b.count
        for o in offsets:
            o.write(b)
        data = b.end()
        crc = zlib.crc32(data)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, start, offset_start), crc)
        self._file.write(data)
        self._file.write(_record_bytes(
            Footer(summary_start=start, summary_offset_start=offset_start, summary_crc=crc)))
        self._file.write(_MAGIC)

    def __enter__(self) -> "TraceWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc is None:
            self.close()
            return False
        # Keep the file readable and say in it why it ends here; the original exception is
        # what the caller needs to see, so a failure while closing only annotates it.
        try:
            if not self._closed:
                self.log(self._last_sample_ns / 1e9, "error",
                         f"trace ended by exception: {exc_type.__name__}: {exc}")
            self.close()
        except Exception as close_exc:  # noqa: BLE001
            if hasattr(exc, "add_note"):  # Python >= 3.11
                exc.add_note(f"bilateral.trace: closing the trace also failed: {close_exc!r}")
        return False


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
_FOOTER_TAIL = 9 + 20 + len(_MAGIC)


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
        return rec if _record_bytes(rec)[9:] == body else None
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
        rows[:, record.index(f)] = t[_HEADER_FIELDS[f][0]]
    for side, data in (("master", m), ("slave", s)):
        for f in record.JOINT:
            rows[:, cols[side][f]] = data[_JOINT_FIELDS[f][0]]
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
                  else open(self.path, "rb"))
        with opened as f:
            self.size = _size_of(f)
            if f.read(8) != _MAGIC:
                # A damaged magic still leaves a readable trace when a Header record follows;
                # anything else is not an MCAP file at all.
                if not (self.size is not None and self.size >= 17 and self._plausible(f, 8)
                        and f.seek(8) == 8 and f.read(1) == bytes([Opcode.HEADER])):
                    raise ValueError(f"{self.path}: not an MCAP file")
                self.problems.append(Problem(0, 8, "the file does not start with the MCAP magic"))
                f.seek(8)
            yield from self._records(f)
        block = self._join_loose()
        if block is not None:
            self.last_chunk = None
            yield block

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
                            pending[2][cid] = np.frombuffer(body, _INDEX_ENTRY, offset=6)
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
                        self.footer_ok = f.read(8) == _MAGIC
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
                lens = arr[cand[:, None] + _LEN_BYTES].view("<u8").ravel()
                room = (size - base - 9 - cand).astype(np.uint64)
                for c in cand[lens <= room].tolist():
                    if self._plausible(f, base + c):
                        return base + c
            base += n
        return None

    def _plausible(self, f, off: int) -> bool:
        """Whether a record that parses, with a length that fits its content, starts at off."""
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
            return (summary_start < off and offset_start < off and f.read(8) == _MAGIC)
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
            if tail[:9] == _HEAD.pack(Opcode.FOOTER, 20) and tail[-8:] == _MAGIC:
                self.footer_ok = True
                return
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
        self.channels[rec.id] = rec
        try:
            self.kinds[rec.id] = self._kind(rec)
        except ValueError as e:
            self.kinds[rec.id] = ("other", None)
            self.problems.append(Problem(pos, None, f"channel {rec.topic} is unusable: {e}"))

    def _kind(self, c: Channel) -> tuple[str, np.dtype | None]:
        schema = self.schemas.get(c.schema_id)
        name = schema.name if schema else ""
        side = {TOPICS["master"]: "master", TOPICS["slave"]: "slave"}.get(c.topic)
        if side and name == _JOINT_SCHEMA_NAME:
            payload = _payload_dtype(name, schema.data.decode())
            n = payload["position"].shape[0]
            if self.n_joints not in (None, n):
                raise ValueError("/master and /slave disagree on joint count")
            self.n_joints = n
            return side, _record_dtype(payload)
        if c.topic == TOPICS["timing"] and name == _TIMING_SCHEMA_NAME:
            return "timing", _record_dtype(_payload_dtype(name, schema.data.decode()))
        if c.topic == TOPICS["events"] and name == _LOG_SCHEMA_NAME:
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
        covered = 0
        out = {}
        for cid, entries in index.items():
            offs = np.sort(entries["offset"].astype(np.int64))
            if len(offs) and (offs[0] < 0 or offs[-1] + _MSG_HEADER_SIZE > len(buf)):
                return None
            # One gather of every record's opcode, length and channel id.
            heads = buf[offs[:, None] + _HEAD_BYTES].view(_REC_HEAD)[:, 0]
            # An index under a wrong channel id (a damaged index record) would still cover
            # the chunk, and would hand one topic's messages to another.
            if np.any(heads["op"] != Opcode.MESSAGE) or np.any(heads["chan"] != cid):
                return None
            covered += int(heads["len"].sum()) + 9 * len(offs)
            out[cid] = offs
        return out if covered == len(buf) else None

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
                msg = json.loads(data[off + _MSG_HEADER_SIZE:off + 9 + length])
                ts = msg.get("timestamp", {})
                ns = int(ts.get("sec", 0)) * 1_000_000_000 + int(ts.get("nsec", 0))
                level = msg.get("level", 0)
                event = {
                    "t": ns / 1e9,
                    "level": _LEVEL_NAMES.get(level, "unknown") if isinstance(level, int)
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


_Scanner = TraceScan  # the name this class had before it tolerated damage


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
