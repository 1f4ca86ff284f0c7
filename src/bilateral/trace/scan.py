"""The damage-tolerant scan of a trace: one sequential pass, stepping over damage.

``TraceScan`` reads the file front to back and needs no index, so it also reads files that
lost their summary in a crash.  It checks every record's framing (an opcode that is not a
record, a length that runs past the file, a chunk failing to decompress or its CRC), and where
a record cannot be right it searches for the next offset where a record plausibly starts.
What the records mean (channels, metadata, chunk contents to rows) is its base class,
``ChunkDecoder`` (``decode``).  Every place stepped over is a ``Problem``;
``bilateral.trace.check`` builds its report on them.
"""

from __future__ import annotations

import contextlib
import io
import os
import struct
from collections.abc import Iterator

import numpy as np
from mcap.opcode import Opcode
from mcap.records import Schema
from zlib_ng.zlib_ng import crc32  # SIMD; the indexed read checks the same CRCs with zlib's

from .decode import RECORD_HEAD, ChunkDecoder, ChunkInfo, Problem, op_name, parse_exact
from .format import FOOTER_TAIL, INDEX_ENTRY, LEN_BYTES, MAGIC

_CHUNK_FIXED = struct.Struct("<QQQII")  # start, end, uncompressed size, CRC, compression length
_COMPRESSIONS = {b"zstd": "zstd", b"lz4": "lz4", b"": ""}
# A Schema, Channel or Metadata record this large is a corrupted length, not a record; the
# limit keeps the reader from loading most of a file to find that out.
_SMALL_RECORD_LIMIT = 64 << 20
_RESYNC_WINDOW = 1 << 20
_RESYNC_OPS = np.zeros(256, bool)
_RESYNC_OPS[1:16] = True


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


class TraceScan(ChunkDecoder):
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
        super().__init__()
        self.source = source
        self.path = (str(getattr(source, "name", "<stream>")) if hasattr(source, "read")
                     else os.fspath(source))
        self.complete = False
        self.footer_ok = False
        self.truncated_at: int | None = None
        self.size: int | None = None
        self.data_end: tuple[int, int] | None = None
        self.chunks: list[ChunkInfo] = []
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
            if size is None or size < 8 + FOOTER_TAIL or not f.seekable():
                return False
            f.seek(size - FOOTER_TAIL)
            tail = f.read(FOOTER_TAIL)
            if tail[:9] != RECORD_HEAD.pack(Opcode.FOOTER, 20) or tail[-8:] != MAGIC:
                return False
            summary_start = struct.unpack_from("<Q", tail, 9)[0]
            stop = size - FOOTER_TAIL
            if not 8 < summary_start < stop or stop - summary_start > _SMALL_RECORD_LIMIT:
                return False
            f.seek(summary_start)
            data = f.read(stop - summary_start)
        except (OSError, ValueError, io.UnsupportedOperation):
            return False
        pos, found = 0, []
        while pos + 9 <= len(data):
            op, length = RECORD_HEAD.unpack_from(data, pos)
            if pos + 9 + length > len(data):
                break
            if op in (Opcode.SCHEMA, Opcode.CHANNEL):
                rec = parse_exact(op, data[pos + 9:pos + 9 + length])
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
            op, length = RECORD_HEAD.unpack(head)
            end = pos + 9 + length
            if not 0 < op < 16:
                why = f"opcode 0x{op:02x} is not an MCAP record"
            elif size is not None and end > size:
                why = (f"{op_name(op)} record length {length} runs past the end of the file "
                       f"({size} bytes)")
            elif length > _SMALL_RECORD_LIMIT and op != Opcode.CHUNK:
                why = f"{op_name(op)} record length {length} is implausibly large"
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
            found = self._resync(f, pos, op, length, end, why)
            if found is None:
                break
            pos = found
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
        found = self._search(f, pos + 1, size)
        if found is None:
            if 0 < op < 16 and end > size:
                self._truncated(pos, f"{op_name(op)} record at byte {pos} needs {9 + length} "
                                     f"bytes, {size - pos} remain")
                if info is not None:
                    info.what = f"cut off by the end of the file at byte {size}"
            else:
                self.problems.append(Problem(pos, size - pos, f"{why}; no readable record "
                                                              "follows up to the end of the file"))
            return None
        f.seek(found)
        op_found = RECORD_HEAD.unpack(f.read(9))[0]
        f.seek(found)  # _plausible left the stream elsewhere
        self.problems.append(Problem(pos, found - pos, f"{why}; skipped {found - pos} bytes to "
                                                       f"the {op_name(op_found)} record at byte "
                                                       f"{found}"))
        return found

    def _search(self, f, start: int, size: int) -> int | None:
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
        op, length = RECORD_HEAD.unpack(f.read(9))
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
        return parse_exact(op, f.read(length)) is not None

    def _truncated(self, pos: int, detail: str) -> None:
        self.truncated_at = self.size
        self.problems.append(Problem(pos, None if self.size is None else self.size - pos,
                                     f"file truncated at byte {self.size}: {detail}"))

    def _check_tail(self, f, pos: int) -> None:
        """After DataEnd: whether the file still ends in a Footer and the closing magic."""
        size = self.size
        if size is None:
            return
        if size - pos >= FOOTER_TAIL:
            f.seek(size - FOOTER_TAIL)
            tail = f.read(FOOTER_TAIL)
            if tail[:9] == RECORD_HEAD.pack(Opcode.FOOTER, 20) and tail[-8:] == MAGIC:
                self.footer_ok = True
                return
        if size - pos <= _SMALL_RECORD_LIMIT:
            # bytes appended after a complete file are not a truncation: find its real end
            f.seek(pos)
            rest = f.read(size - pos)
            j = rest.find(RECORD_HEAD.pack(Opcode.FOOTER, 20))
            while j >= 0:
                if rest[j + FOOTER_TAIL - 8:j + FOOTER_TAIL] == MAGIC:
                    end = pos + j + FOOTER_TAIL
                    self.footer_ok = True
                    self.problems.append(Problem(end, size - end, (
                        f"{size - end} bytes follow the closing magic at byte {end}")))
                    return
                j = rest.find(RECORD_HEAD.pack(Opcode.FOOTER, 20), j + 1)
        self.truncated_at = size
        self.problems.append(Problem(pos, size - pos, (
            f"file truncated at byte {size}: the summary section after DataEnd has no Footer "
            "and closing magic")))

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

                # bounded by the stated size, as zstd's: a damaged frame cannot balloon
                lz = lz4.frame.LZ4FrameDecompressor()
                data = lz.decompress(raw, max_length=usize)
                if not lz.eof:
                    raise ValueError("the frame does not end within the chunk's stated size")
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
        if crc and crc32(data) != crc:
            self._bad(info, f"chunk fails its CRC check (stored 0x{crc:08x}, "
                            f"data 0x{crc32(data):08x})")
            return None, None
        return None, (info, data, {})

    def _small_record(self, f, pos: int, op: int, length: int) -> str | None:
        body = f.read(length)
        rec = parse_exact(op, body)
        if rec is None:
            return f"{op_name(op)} record does not parse"
        if op in (Opcode.SCHEMA, Opcode.CHANNEL):
            self._define(rec, pos)
        elif op == Opcode.METADATA:
            self._metadata(rec, pos)
        # Header, attachments and summary-section records carry nothing the rows need.
        return None
