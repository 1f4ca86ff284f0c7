"""The MCAP container a trace is written in: the records around the messages.

``TraceWriter`` (``writer``) turns rows and events into message records; this base class
frames them as MCAP.  It keeps the file position and the running data-section CRC, gathers
message records into the pending chunk along with their message-index entries, ends a chunk as
a Chunk record followed by its MessageIndex records, and at close writes the summary section
(schemas, channels, statistics, chunk and metadata indexes, summary offsets) and the footer.
The rare records are serialised with ``mcap.records`` so the container details stay the
library's; a chunk's message indexes, thousands of entries, are built as numpy arrays.
"""

from __future__ import annotations

import collections
import struct
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Protocol

import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from zlib_ng.zlib_ng import crc32  # zlib's CRC-32 with SIMD: 15.5 GB/s here, zlib 3.7 GB/s

from .format import INDEX_ENTRY, MAGIC, record_bytes


class Output(Protocol):
    """Where the container's bytes go: a binary file, or one that guards its errors."""

    def write(self, data) -> None: ...

    def flush(self) -> None: ...

    def close(self) -> None: ...


def compressor(compression: str) -> Callable[[bytes | memoryview], bytes]:
    """The chunk compressor for ``zstd``, ``lz4`` or ``""`` (none)."""
    if compression == "zstd":
        import zstandard

        # Level 1: on these records 1.5-1.8x level 3's speed (mcap's own writer's level) for a
        # file 3% larger (bench/bench_trace.py).  One object a writer keeps its context;
        # zstandard's compressor objects are not to be shared between threads, so each
        # worker thread gets its own.
        local = threading.local()

        def compress(data: bytes | memoryview) -> bytes:
            c = getattr(local, "c", None)
            if c is None:
                c = local.c = zstandard.ZstdCompressor(level=1)
            return c.compress(data)

        return compress
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.compress
    if compression == "":
        return bytes
    raise ValueError(f"compression must be 'zstd', 'lz4' or 'none', got {compression!r}")


class McapContainer:
    """An MCAP file being written: data-section records, chunks, summary section, footer.

    Chunks end when the subclass says so (``_finish_chunk``); it decides the bounds from
    ``_limit_ns`` and ``_chunk_bytes`` against the pending chunk's ``_p_lo``, ``_p_hi``,
    ``_p_size`` and ``_p_count`` (records pending).
    """

    def __init__(self, file: Output, compression: str,
                 compress: Callable[[bytes | memoryview], bytes], limit_ns: int,
                 chunk_bytes: int, compress_threads: int = 0) -> None:
        self._file = file
        # Chunks compressed on worker threads (zstandard, lz4 and zlib release the GIL) and
        # written by one more, in order, at most 2 a worker in flight; 0: all in the
        # caller's thread.  The bytes are the same either way.  While chunks are in flight the
        # writing thread alone touches the file and the position, CRC and chunk index; the
        # caller lands them all (_land_chunks) before it writes any record itself.
        self._pool = (ThreadPoolExecutor(compress_threads, thread_name_prefix="trace-zstd")
                      if compress_threads > 0 else None)
        self._lander = (ThreadPoolExecutor(1, thread_name_prefix="trace-write")
                        if compress_threads > 0 else None)
        self._land_failed = False
        self._in_flight: collections.deque = collections.deque()
        self._max_in_flight = 2 * max(1, compress_threads)
        self._compression = compression
        self._compress = compress
        self._limit_ns = limit_ns
        self._chunk_bytes = chunk_bytes
        self._pos = 0
        self._data_crc = 0

        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._message_counts: dict[int, int] = {}
        self._t_min: int | None = None
        self._t_max: int | None = None
        # buffers of chunks on disk, for the next ones (append/pop: safe across threads)
        self._spare_bufs: collections.deque[bytearray] = collections.deque()
        self._reset_pending()

    # -- low-level output

    def _emit(self, data) -> None:
        self._file.write(data)
        self._data_crc = crc32(data, self._data_crc)
        self._pos += len(data)

    def _add_schema(self, name: str, encoding: str, text: str) -> int:
        s = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=text.encode())
        self._schemas.append(s)
        self._emit(record_bytes(s))
        return s.id

    def _add_channel(self, topic: str, encoding: str, schema_id: int) -> int:
        c = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=encoding,
                    schema_id=schema_id, metadata={})
        self._channels.append(c)
        self._emit(record_bytes(c))
        return c.id

    def _add_metadata(self, name: str, values: dict[str, str]) -> None:
        self._land_chunks()   # a top-level record goes after every chunk before it
        data = record_bytes(Metadata(name=name, metadata=values))
        self._metadata_indexes.append(MetadataIndex(offset=self._pos, length=len(data), name=name))
        self._emit(data)

    # -- chunking

    def _reset_pending(self) -> None:
        # The pending chunk's bytes, copied in as they come: one buffer a chunk, taken back
        # once the chunk is on disk, so a long run faults in no fresh pages per chunk.
        spare = self._spare_bufs
        self._buf = spare.pop() if spare else bytearray(self._chunk_bytes)
        self._p_count = 0
        self._p_size = 0
        self._p_lo = 0
        self._p_hi = 0
        self._p_index: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}

    def _pending_add(self, data, channel_times: dict[int, np.ndarray],
                     channel_offsets: dict[int, np.ndarray], lo: int, hi: int) -> None:
        if not self._p_count:
            self._p_lo, self._p_hi = lo, hi
        else:
            self._p_lo, self._p_hi = min(self._p_lo, lo), max(self._p_hi, hi)
        base = self._p_size
        for cid, times in channel_times.items():
            self._p_index.setdefault(cid, []).append((times, channel_offsets[cid] + base))
        end = base + len(data)
        if end > len(self._buf):   # a record larger than the chunk bound: the buffer grows
            self._buf.extend(bytes(end - len(self._buf)))
        self._buf[base:end] = data
        self._p_count += 1
        self._p_size = end

    def _finish_chunk(self) -> None:
        if not self._p_count:
            return
        buf = self._buf
        data = memoryview(buf)[:self._p_size]
        job = (data, self._p_lo, self._p_hi, self._p_index, buf)
        self._reset_pending()
        if self._pool is None or self._lander is None:
            self._write_chunk(job, self._pack(data))
            return
        packed = self._pool.submit(self._pack, data)
        self._in_flight.append(self._lander.submit(self._land_one, job, packed))
        while self._in_flight and (len(self._in_flight) > self._max_in_flight
                                   or self._in_flight[0].done()):
            self._in_flight.popleft().result()   # a failed write raises here

    def _land_one(self, job, packed) -> None:
        """On the writing thread: one chunk, once compressed; none after a failed one, so a
        full disk leaves the file ending at a whole chunk."""
        if self._land_failed:
            raise RuntimeError("an earlier chunk of this trace failed to write")
        try:
            self._write_chunk(job, packed.result())
        except BaseException:
            self._land_failed = True
            raise

    def _land_chunks(self) -> None:
        """Write every chunk still being compressed, in order."""
        while self._in_flight:
            self._in_flight.popleft().result()

    def _close_pool(self, cancel: bool = False) -> None:
        """Land what is in flight (or with ``cancel``, drop it) and stop the threads."""
        try:
            if not cancel:
                self._land_chunks()
        finally:
            for ex in (self._pool, self._lander):
                if ex is not None:
                    ex.shutdown(cancel_futures=cancel)
            self._pool = self._lander = None
            self._in_flight.clear()

    def _pack(self, data: bytes | memoryview) -> tuple[bytes, int]:
        """The compressed chunk and the uncompressed data's CRC (on a worker, or here)."""
        return self._compress(data), crc32(data)

    def _write_chunk(self, job, packed: tuple[bytes, int]) -> None:
        data, p_lo, p_hi, p_index, buf = job
        comp, crc = packed
        # mcap's Chunk.write, written out so the compressed bytes go to the file without the
        # two copies its record builder makes (tests/test_trace.py reads it with mcap)
        name = self._compression.encode()
        head = struct.pack(f"<BQQQQII{len(name)}sQ", Opcode.CHUNK,
                           8 + 8 + 8 + 4 + 4 + len(name) + 8 + len(comp), p_lo, p_hi,
                           len(data), crc, len(name), name, len(comp))
        chunk_start = self._pos
        self._emit(head)
        self._emit(comp)
        chunk_length = len(head) + len(comp)

        index_start = self._pos
        offsets: dict[int, int] = {}
        parts = []
        length = 0
        for cid in sorted(p_index):
            pieces = p_index[cid]
            times = np.concatenate([p[0] for p in pieces])
            offs = np.concatenate([p[1] for p in pieces])
            if len(times) > 1 and np.any(times[1:] < times[:-1]):
                order = np.argsort(times, kind="stable")
                times, offs = times[order], offs[order]
            entries = np.empty(len(times), INDEX_ENTRY)
            entries["log_time"] = times
            entries["offset"] = offs
            body = entries.tobytes()
            head = struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 6 + len(body), cid, len(body))
            offsets[cid] = index_start + length
            parts += [head, body]
            length += len(head) + len(body)
        self._emit(b"".join(parts))

        self._chunk_indexes.append(ChunkIndex(
            message_start_time=p_lo, message_end_time=p_hi,
            chunk_start_offset=chunk_start, chunk_length=chunk_length,
            message_index_offsets=offsets, message_index_length=length,
            compression=self._compression, compressed_size=len(comp),
            uncompressed_size=len(data)))
        # Hand the chunk to the OS now: a crash of this process then loses only what is pending.
        self._file.flush()
        data.release()
        self._spare_bufs.append(buf)

    def _count(self, cid: int, n: int, lo: int, hi: int) -> None:
        self._message_counts[cid] = self._message_counts.get(cid, 0) + n
        self._t_min = lo if self._t_min is None else min(self._t_min, lo)
        self._t_max = hi if self._t_max is None else max(self._t_max, hi)


    def _write_summary(self) -> None:
        self._close_pool()
        self._emit(record_bytes(DataEnd(data_section_crc=self._data_crc)))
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
        crc = crc32(data)
        crc = crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, start, offset_start), crc)
        self._file.write(data)
        self._file.write(record_bytes(
            Footer(summary_start=start, summary_offset_start=offset_start, summary_crc=crc)))
        self._file.write(MAGIC)

