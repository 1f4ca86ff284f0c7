"""The trace writer: batches of record rows to MCAP chunks.

Writing goes around ``mcap.writer.Writer``: its ``add_message`` costs about 3 us a message in
Python, which alone caps a trace at ~100 k periods/s before any serialisation.  Here the
message records of a whole batch are one numpy structured array (one ``tobytes()`` per batch),
and a chunk's message indexes are built the same way (``container``, the base class, which
also writes the rare records: schemas, channels, chunks, metadata, summary, footer).  This
module holds what is bilateral's: the topics and their layout, row and event encoding, the
chunk bounds, and the run's metadata.
"""

from __future__ import annotations

import json
import math
import os
import struct
from typing import Literal

import numpy as np
from mcap.opcode import Opcode
from mcap.records import Header

from .. import record
from ..errors import BilateralError
from .container import McapContainer, compressor
from .encoding import RowEncoder, log_payload
from .format import (
    HEADER_FIELDS,
    JOINT_FIELDS,
    JOINT_SCHEMA_NAME,
    LIBRARY,
    LOG_SCHEMA,
    LOG_SCHEMA_NAME,
    MAGIC,
    RESERVED_METADATA,
    TIMING_SCHEMA_NAME,
    TOPICS,
    joint_sample_schema,
    json_default,
    loop_timing_schema,
    record_bytes,
    record_dtype,
    time_ns,
)

# ------------------------------------------------------------------------------------ writer


class TraceWriteError(BilateralError):
    """The trace file could not be written (a full disk, an I/O error): the run must stop
    safely and say where the partial trace is."""


class _Guarded:
    """The trace's file, with every OSError turned into one TraceWriteError that names it."""

    def __init__(self, f, name: str):
        self._f, self._name = f, name

    def _fail(self, e: OSError):
        raise TraceWriteError(f"writing the trace {self._name} failed: "
                              f"{e.strerror or e}") from e

    def write(self, data) -> None:
        try:
            self._f.write(data)
        except OSError as e:
            self._fail(e)

    def flush(self) -> None:
        try:
            self._f.flush()
        except OSError as e:
            self._fail(e)

    def close(self) -> None:
        try:
            self._f.close()
        except OSError as e:
            self._fail(e)


class TraceWriter(McapContainer):
    """Writes one run to an MCAP file.

    ``compress_threads`` > 0 compresses the chunks on that many worker threads, for a caller
    that is not real time (``simulate``): the bytes are the same, but a chunk reaches the file
    later, so the run keeps 0 (its crash bound is the chunk in progress).

    ``write`` takes numpy row batches as record.py lays them out, encoded by the C encoder
    (``encoder="c"``, rt_ext/trace_encode.c, GIL released) or the numpy reference
    (``encoder="python"``), which give the same bytes; ``log`` adds an event;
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
        encoder: Literal["c", "python"] = "c",
        compress_threads: int = 0,
    ):
        if int(n_joints) != n_joints or n_joints < 1:
            raise ValueError(f"n_joints must be a positive integer, got {n_joints!r}")
        if not (chunk_seconds > 0 and math.isfinite(chunk_seconds)):
            raise ValueError(f"chunk_seconds must be > 0, got {chunk_seconds!r}")
        if chunk_bytes < 1:
            raise ValueError(f"chunk_bytes must be >= 1, got {chunk_bytes!r}")
        if encoder not in ("c", "python"):
            raise ValueError(f"encoder must be 'c' or 'python', got {encoder!r}")
        compression = "" if compression in ("none", None) else compression
        compress = compressor(compression)
        metadata = dict(metadata or {})
        for name, values in metadata.items():
            if name in RESERVED_METADATA:
                raise ValueError(f"metadata name {name!r} is reserved by the trace writer")
            if not all(isinstance(k, str) and isinstance(v, str) for k, v in values.items()):
                raise TypeError(f"metadata {name!r} must map str to str")

        self.n_joints = n = int(n_joints)
        self._stride = record.stride(n)
        self.samples_written = 0
        self._closed = False

        self._build_layout(n)

        file: _Guarded
        if hasattr(path, "write"):
            file = _Guarded(path, getattr(path, "name", "<stream>"))
            self._owns_file = False
        else:
            # closed by close(), since _owns_file
            file = _Guarded(open(os.fspath(path), "wb"), os.fspath(path))  # noqa: SIM115
            self._owns_file = True
        # Truncating keeps the bound <= chunk_seconds even where the product is not exact.
        super().__init__(file, compression, compress, limit_ns=int(chunk_seconds * 1e9),
                         chunk_bytes=int(chunk_bytes), compress_threads=int(compress_threads))
        self._last_sample_ns = 0
        self._events = 0

        try:
            self._emit(MAGIC)
            self._emit(record_bytes(Header(profile="", library=LIBRARY)))
            joint = self._add_schema(JOINT_SCHEMA_NAME, "ros1msg", joint_sample_schema(n))
            timing = self._add_schema(TIMING_SCHEMA_NAME, "ros1msg", loop_timing_schema())
            log = self._add_schema(
                LOG_SCHEMA_NAME, "jsonschema", json.dumps(LOG_SCHEMA, indent=2))
            self._ch_master = self._add_channel(TOPICS["master"], "ros1", joint)
            self._ch_slave = self._add_channel(TOPICS["slave"], "ros1", joint)
            self._ch_timing = self._add_channel(TOPICS["timing"], "ros1", timing)
            self._ch_events = self._add_channel(TOPICS["events"], "json", log)
            self._c_encoder = self._make_c_encoder(n) if encoder == "c" else None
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
        self._encoder = RowEncoder(n)
        self._joint_rec = record_dtype(self._encoder.joint_payload)
        self._timing_rec = record_dtype(self._encoder.timing_payload)
        # One period = master, slave and timing records back to back, so a batch serialises
        # with a single tobytes() and each message is a fixed slice of it.
        self._triple = np.dtype(
            [("m", self._joint_rec), ("s", self._joint_rec), ("t", self._timing_rec)])
        self._row_bytes = self._triple.itemsize
        self._rec_offset = {"m": 0, "s": self._joint_rec.itemsize,
                            "t": 2 * self._joint_rec.itemsize}
        self._t_col = record.index("t")
        # the C encoder's output, reused batch after batch (its rows are copied into the
        # chunk buffer before write() returns)
        self._scratch = bytearray(0)

    def _make_c_encoder(self, n: int):
        """The C encoder (rt_ext/trace_encode.c) of these rows, its program built from the
        same tables (trace.format) the Python encoder reads; and what each field is called in
        the error that refuses a value."""
        from .. import _rt

        types = {"float64": _rt.TRACE_F64, "uint64": _rt.TRACE_U64, "int64": _rt.TRACE_I64,
                 "uint32": _rt.TRACE_U32, "uint8": _rt.TRACE_U8}
        messages, self._c_names = [], []
        for side, cid in (("master", self._ch_master), ("slave", self._ch_slave)):
            fields = [(record.index("k"), types["uint64"])]
            names = [("k", "uint64")]
            for f in record.JOINT:
                _, typ, _ = JOINT_FIELDS[f]
                for j in range(n):
                    fields.append((record.index(f, side, j, n), types[typ]))
                    names.append((f"{side}.{f}", typ))
            messages.append((cid, fields))
            self._c_names.append(names)
        fields, names = [], []
        for f in record.HEADER:
            _, typ, _ = HEADER_FIELDS[f]
            fields.append((record.index(f), types[typ]))
            names.append((f, typ))
        messages.append((self._ch_timing, fields))
        self._c_names.append(names)
        enc = _rt.TraceEncoder(record.index("k"), record.index("t"), messages)
        if enc.row_bytes != self._row_bytes:
            raise RuntimeError("the C trace encoder's row is not the trace's layout")
        return enc

    def _c_refusal(self, e: ValueError) -> ValueError:
        """The C encoder's (row, message, field) as the Python encoder words it."""
        if not (e.args and isinstance(e.args[0], tuple)):
            return e
        _row, m, f = e.args[0]
        if m < 0:
            return ValueError({-1: "row times t must be finite and >= 0",
                               -2: "row times t are too large for a nanosecond log_time",
                               -3: "k must hold integers representable as uint64"}[f])
        what, typ = self._c_names[m][f]
        return ValueError(f"{what} must hold integers representable as {typ}")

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
        if self._c_encoder is not None:
            rows = np.ascontiguousarray(rows)
            need = n * self._row_bytes
            if len(self._scratch) < need:
                self._scratch = bytearray(need)
            try:
                blob = memoryview(self._scratch)[:self._c_encoder.encode(rows, self._scratch)]
            except ValueError as e:
                raise self._c_refusal(e) from None
            # the C checked t; these are the same times it wrote
            t_ns = np.rint(rows[:, self._t_col] * 1e9).astype(np.int64)
        else:
            blob, t_ns = self._encode_python(rows)

        rb = self._row_bytes
        cids = ((self._ch_master, "m"), (self._ch_slave, "s"), (self._ch_timing, "t"))
        i = 0
        while i < n:
            if self._p_count:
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

    def _encode_python(self, rows: np.ndarray) -> tuple[memoryview, np.ndarray]:
        """The reference encoder, numpy throughout: the message records of ``rows`` and their
        times in ns (what the C encoder gives, byte for byte; tests/test_trace.py)."""
        t = rows[:, self._t_col]
        if not np.all(np.isfinite(t)) or np.any(t < 0):
            raise ValueError("row times t must be finite and >= 0")
        t_ns = np.rint(t * 1e9)
        if np.any(t_ns >= 2.0**63):
            raise ValueError("row times t are too large for a nanosecond log_time")
        t_ns = t_ns.astype(np.int64)
        buf = np.empty(len(rows), self._triple)
        self._encoder.fill(rows, buf["m"]["data"], buf["s"]["data"], buf["t"]["data"])
        k = buf["t"]["data"]["k"]
        seq = (k & np.uint64(0xFFFFFFFF)).astype(np.uint32)
        for key, cid in (("m", self._ch_master), ("s", self._ch_slave)):
            self._fill_header(buf[key], cid, self._joint_rec.itemsize, seq, t_ns)
        self._fill_header(buf["t"], self._ch_timing, self._timing_rec.itemsize, seq, t_ns)
        return memoryview(buf.tobytes()), t_ns

    @staticmethod
    def _fill_header(rec: np.ndarray, cid: int, size: int, seq: np.ndarray,
                     t_ns: np.ndarray) -> None:
        rec["op"] = Opcode.MESSAGE
        rec["len"] = size - 9
        rec["chan"] = cid
        rec["seq"] = seq
        rec["log_time"] = t_ns
        rec["publish_time"] = t_ns

    def log(self, t: float, level: str, message: str, name: str = "bilateral") -> None:
        """Append an event at time ``t`` s; ``level`` is debug|info|warning|error|fatal."""
        if self._closed:
            raise ValueError("trace writer is closed")
        ns = time_ns(t)
        payload = log_payload(ns, level, message, name)
        seq = self._events & 0xFFFFFFFF
        rec = struct.pack("<BQHIQQ", Opcode.MESSAGE, 22 + len(payload), self._ch_events,
                          seq, ns, ns) + payload
        if self._p_count and (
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
        if name in RESERVED_METADATA:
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
            self._land_chunks()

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
                    str(k): json.dumps(v, sort_keys=True, default=json_default)
                    for k, v in summary.items()})
            self._write_summary()
            self._file.flush()
        finally:
            self._closed = True
            if self._pool is not None:   # closing failed: the chunks in flight are dropped
                self._close_pool(cancel=True)
            if self._owns_file:
                self._file.close()

    def __enter__(self) -> TraceWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> Literal[False]:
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

