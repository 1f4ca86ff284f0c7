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
record in Python and also reads files that lost their summary in a crash.
"""

from __future__ import annotations

import contextlib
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

    def column(self, field: str, side: str | None = None, joint: int = 0) -> np.ndarray:
        return self.rows[:, record.index(field, side, joint, self.n_joints)]


class _Scanner:
    """One sequential pass over a trace file, yielding row blocks chunk by chunk.

    Metadata, events and schema facts are collected as a side effect, so memory besides the
    caller's rows stays at one chunk.
    """

    def __init__(self, source):
        self.source = source
        self.path = (str(getattr(source, "name", "<stream>")) if hasattr(source, "read")
                     else os.fspath(source))
        self._cols: dict[str, dict[str, list[int]]] = {}
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.kinds: dict[int, tuple[str, np.dtype | None]] = {}
        self.n_joints: int | None = None
        self.events: list[dict] = []
        self.metadata: dict[str, dict[str, str]] = {}
        self.config: dict[str, str] = {}
        self.summary: dict | None = None
        self.complete = False
        self._loose: dict[str, list[np.ndarray]] = {"master": [], "slave": [], "timing": []}

    # -- file-level records

    def blocks(self) -> Iterator[np.ndarray]:
        opened = (contextlib.nullcontext(self.source) if hasattr(self.source, "read")
                  else open(self.path, "rb"))
        with opened as f:
            if f.read(8) != _MAGIC:
                raise ValueError(f"{self.path}: not an MCAP file")
            pending: tuple[bytes, dict[int, np.ndarray]] | None = None
            while True:
                head = f.read(9)
                if len(head) < 9:
                    break  # truncated by a crash: keep what is complete
                op, length = struct.unpack("<BQ", head)
                body = f.read(length)
                if len(body) < length:
                    break
                if op == Opcode.MESSAGE_INDEX and pending is not None:
                    cid, _ = struct.unpack_from("<HI", body)
                    pending[1][cid] = np.frombuffer(body, _INDEX_ENTRY, offset=6)
                    continue
                if pending is not None:
                    yield from self._chunk(*pending)
                    pending = None
                if op == Opcode.CHUNK:
                    pending = (self._open_chunk(body), {})
                elif op == Opcode.MESSAGE:
                    # A message outside any chunk: decode it as a one-record chunk.
                    yield from self._chunk(head + body, {})
                elif op in (Opcode.SCHEMA, Opcode.CHANNEL):
                    self._definition(op, body)
                elif op == Opcode.METADATA:
                    self._metadata(Metadata.read(ReadDataStream(io.BytesIO(body))))
                elif op == Opcode.DATA_END:
                    # Only close() writes it, after the summary metadata.
                    self.complete = True
                    break
                elif op == Opcode.FOOTER:
                    break
            if pending is not None:
                yield from self._chunk(*pending)
        block = self._join_loose()
        if block is not None:
            yield block

    def _open_chunk(self, body: bytes) -> bytes:
        chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
        if chunk.compression == "zstd":
            import zstandard

            data = zstandard.ZstdDecompressor().decompress(
                chunk.data, max_output_size=chunk.uncompressed_size)
        elif chunk.compression == "lz4":
            import lz4.frame

            data = lz4.frame.decompress(chunk.data)
        elif chunk.compression == "":
            data = chunk.data
        else:
            raise ValueError(f"{self.path}: unsupported chunk compression {chunk.compression!r}")
        if len(data) != chunk.uncompressed_size or (
                chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc):
            raise ValueError(f"{self.path}: a chunk fails its CRC or size check")
        return data

    def _definition(self, op: int, body: bytes) -> None:
        stream = ReadDataStream(io.BytesIO(body))
        if op == Opcode.SCHEMA:
            s = Schema.read(stream)
            self.schemas[s.id] = s
        else:
            c = Channel.read(stream)
            self.channels[c.id] = c
            self.kinds[c.id] = self._kind(c)

    def _kind(self, c: Channel) -> tuple[str, np.dtype | None]:
        schema = self.schemas.get(c.schema_id)
        name = schema.name if schema else ""
        side = {TOPICS["master"]: "master", TOPICS["slave"]: "slave"}.get(c.topic)
        if side and name == _JOINT_SCHEMA_NAME:
            payload = _schema_dtype(schema.data.decode())
            n = payload["position"].shape[0]
            if self.n_joints not in (None, n):
                raise ValueError(f"{self.path}: /master and /slave disagree on joint count")
            self.n_joints = n
            return side, _record_dtype(payload)
        if c.topic == TOPICS["timing"] and name == _TIMING_SCHEMA_NAME:
            return "timing", _record_dtype(_schema_dtype(schema.data.decode()))
        if c.topic == TOPICS["events"] and name == _LOG_SCHEMA_NAME:
            return "events", None
        return "other", None

    def _metadata(self, m: Metadata) -> None:
        if m.name == "config":
            self.config = dict(m.metadata)
        elif m.name == "summary":
            self.summary = {k: json.loads(v) for k, v in m.metadata.items()}
        else:
            self.metadata[m.name] = dict(m.metadata)

    # -- chunk contents

    def _chunk(self, data: bytes, index: dict[int, np.ndarray]) -> Iterator[np.ndarray]:
        buf = np.frombuffer(data, np.uint8)
        offsets = self._indexed_offsets(buf, index) if index else None
        if offsets is None:
            offsets = self._walk(data)
        per_kind: dict[str, np.ndarray] = {}
        for cid, offs in offsets.items():
            kind, dt = self.kinds.get(cid, ("other", None))
            if kind == "events":
                self._decode_events(data, offs)
            elif dt is not None and len(offs):
                per_kind[kind] = self._gather(buf, offs, dt, cid)
        m, s, t = (per_kind.get(k) for k in ("master", "slave", "timing"))
        if m is None and s is None and t is None:
            return
        if (m is not None and s is not None and t is not None
                and np.array_equal(m["data"]["k"], t["data"]["k"])
                and np.array_equal(s["data"]["k"], t["data"]["k"])):
            yield self._rows(m["data"], s["data"], t["data"])
        else:
            # Periods split across chunks (not something TraceWriter produces): join at the end.
            for kind, recs in per_kind.items():
                self._loose[kind].append(np.ascontiguousarray(recs["data"]))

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
            if len(offs) and (offs[0] < 0 or offs[-1] + 9 > len(buf)):
                return None
            if np.any(buf[offs] != Opcode.MESSAGE):
                return None
            lens = buf[offs[:, None] + _LEN_BYTES].view("<u8")
            covered += int(lens.sum()) + 9 * len(offs)
            out[cid] = offs
        return out if covered == len(buf) else None

    def _walk(self, data: bytes) -> dict[int, np.ndarray]:
        found: dict[int, list[int]] = {}
        pos, end = 0, len(data)
        while pos + 9 <= end:
            op, length = struct.unpack_from("<BQ", data, pos)
            if op == Opcode.MESSAGE:
                (cid,) = struct.unpack_from("<H", data, pos + 9)
                found.setdefault(cid, []).append(pos)
            elif op in (Opcode.SCHEMA, Opcode.CHANNEL):
                self._definition(op, data[pos + 9:pos + 9 + length])
            pos += 9 + length
        return {cid: np.array(offs, np.int64) for cid, offs in found.items()}

    def _gather(self, buf: np.ndarray, offs: np.ndarray, dt: np.dtype, cid: int) -> np.ndarray:
        size = dt.itemsize
        if offs[-1] + size > len(buf):
            raise ValueError(f"{self.path}: message runs past the end of its chunk")
        step = int(offs[1] - offs[0]) if len(offs) > 1 else size
        if step >= size and np.all(np.diff(offs) == step):
            # TraceWriter lays periods out at a fixed stride: view them without copying.
            recs = np.ndarray((len(offs),), dtype=dt, buffer=buf, offset=int(offs[0]),
                              strides=(step,))
        else:
            recs = buf[offs[:, None] + np.arange(size)].view(dt).reshape(len(offs))
        if np.any(recs["len"] != size - 9) or np.any(recs["chan"] != cid):
            raise ValueError(
                f"{self.path}: messages on {self.channels[cid].topic} do not match its schema")
        return recs

    def _decode_events(self, data: bytes, offs: np.ndarray) -> None:
        for off in offs.tolist():
            (length,) = struct.unpack_from("<Q", data, off + 1)
            msg = json.loads(data[off + _MSG_HEADER_SIZE:off + 9 + length])
            ts = msg.get("timestamp", {})
            ns = int(ts.get("sec", 0)) * 1_000_000_000 + int(ts.get("nsec", 0))
            self.events.append({
                "t": ns / 1e9,
                "level": _LEVEL_NAMES.get(msg.get("level", 0), "unknown"),
                "message": msg.get("message", ""),
                "name": msg.get("name", ""),
            })

    def _rows(self, m: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
        n = self.n_joints
        if not self._cols:
            self._cols = {side: {f: [record.index(f, side, j, n) for j in range(n)]
                                 for f in record.JOINT} for side in record.SIDES}
        rows = np.empty((len(t), record.stride(n)))
        for f in record.HEADER:
            rows[:, record.index(f)] = t[_HEADER_FIELDS[f][0]]
        for side, data in (("master", m), ("slave", s)):
            for f in record.JOINT:
                rows[:, self._cols[side][f]] = data[_JOINT_FIELDS[f][0]]
        return rows

    def _join_loose(self) -> np.ndarray | None:
        parts = self._loose
        if not any(parts.values()):
            return None
        if not all(parts.values()):
            return None  # a side is missing entirely: no complete period to rebuild
        m, s, t = (np.concatenate(parts[k]) for k in ("master", "slave", "timing"))
        k, im, it = np.intersect1d(m["k"], t["k"], return_indices=True)
        k, i2, js = np.intersect1d(k, s["k"], return_indices=True)
        return self._rows(m[im[i2]], s[js], t[it[i2]])


def iter_rows(path) -> Iterator[np.ndarray]:
    """Row blocks of a trace, one per chunk, for summaries in bounded memory."""
    yield from _Scanner(path).blocks()


def read_trace(path) -> Trace:
    """Read a whole trace; also reads a file whose writer never closed it (``complete`` False)."""
    sc = _Scanner(path)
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
    )
