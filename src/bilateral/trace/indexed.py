"""The indexed read behind ``inspect --check``: a trace read through its index by mcap's library.

Footer, summary section and its CRC, Statistics, chunk indexes, every indexed chunk
decompressed and CRC-checked by ``mcap.stream_reader.breakup_chunk``, the message indexes of
each chunk and the metadata index are read and checked against each other.  ``check`` compares
the result with the sequential read of ``TraceScan``; the two share only the record layout
(``format``) and the rows assembly (``decode``), never the writer's code.
"""

from __future__ import annotations

import hashlib
import io
import struct
import threading
import zlib
from dataclasses import dataclass, field

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Chunk, Footer, Message, Metadata
from mcap.stream_reader import breakup_chunk

from .decode import Problem, assemble_rows, join_periods
from .format import FOOTER_TAIL, MAGIC, TOPICS, payload_dtype

_CRC_BLOCK = 4 << 20


@dataclass
class ChunkRead:
    """One chunk the summary indexes, as the indexed read found it; ``digest`` of its rows."""

    offset: int
    length: int
    ok: bool = False
    what: str = ""
    digest: bytes | None = None


@dataclass
class IndexRead:
    """What the indexed read found; ``check`` sets it against the sequential read."""

    usable: bool = False  # a summary with chunk indexes that parsed
    header_ok: bool = False
    footer_ok: bool = False
    summary_ok: bool = False
    summary_crc_ok: bool | None = None
    chunks: list[ChunkRead] = field(default_factory=list)
    messages: dict[str, int] = field(default_factory=dict)
    expected: dict[str, int] | None = None
    metadata: dict[str, dict[str, str]] | None = None
    loose_digest: bytes | None = None
    summary_start: int = 0
    problems: list[Problem] = field(default_factory=list)


def rows_digest(rows: np.ndarray) -> bytes:
    # SHA-256 (with the CPU's SHA extensions here 2.6x blake2b's speed), first 16 bytes: the
    # two reads are compared on what they recovered, not guarded against a forger
    return hashlib.sha256(np.ascontiguousarray(rows).data).digest()[:16]


def crc_of(f, start: int, stop: int) -> int:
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
    if size < 8 + FOOTER_TAIL:
        return None
    f.seek(size - FOOTER_TAIL)
    tail = f.read(FOOTER_TAIL)
    if tail[-8:] != MAGIC or tail[:9] != struct.pack("<BQ", Opcode.FOOTER, 20):
        return None
    return Footer.read(ReadDataStream(io.BytesIO(tail[9:29])))


class Cancelled(Exception):
    """The caller no longer wants the read (``indexed_read``'s ``stop`` was set)."""


def indexed_read(path: str, size: int, stop: threading.Event | None = None) -> IndexRead:
    """The read through the index; ``stop``, when set, ends it at the next chunk
    (``Cancelled``)."""
    out = IndexRead()
    with open(path, "rb") as f:
        try:
            reader = SeekingReader(f, validate_crcs=True)
            out.header_ok = reader.get_header() is not None
        except Exception as e:  # noqa: BLE001 - mcap raises McapError, struct.error, ...
            out.problems.append(Problem(0, None, f"no valid MCAP magic and Header: {e}"))
            reader = None
        footer = _read_footer(f, size)
        if footer is None:
            out.problems.append(Problem(max(size - FOOTER_TAIL, 0), None,
                                        "no Footer and closing magic at the end of the file"))
            return out
        if reader is None:
            # mcap's reader insists on the magic where the stream stands; the closing magic
            # lets it read the index of a file whose opening magic or Header is damaged.
            f.seek(size - len(MAGIC))
            reader = SeekingReader(f, validate_crcs=True)
        out.footer_ok = True
        out.summary_start = footer.summary_start
        if footer.summary_start == 0:
            out.problems.append(Problem(size - FOOTER_TAIL, None,
                                        "the Footer points at no summary section"))
            return out
        if not 8 < footer.summary_start <= size - FOOTER_TAIL:
            out.problems.append(Problem(size - FOOTER_TAIL, None,
                                        f"the Footer's summary start {footer.summary_start} "
                                        "lies outside the file"))
            return out
        if footer.summary_crc:
            # The summary CRC covers the summary section and the Footer up to the CRC field.
            crc = crc_of(f, footer.summary_start, size - len(MAGIC) - 4)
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
        _read_indexed_chunks(f, size, summary, out, stop)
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


def _read_indexed_chunks(f, size: int, summary, out: IndexRead,
                         stop: threading.Event | None = None) -> None:
    kinds: dict[int, tuple[str, np.dtype | None]] = {}
    n_joints: int | None = None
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
        if stop is not None and stop.is_set():
            raise Cancelled
        res = ChunkRead(ci.chunk_start_offset, ci.chunk_length)
        out.chunks.append(res)
        try:
            chunk = _indexed_chunk(f, size, ci)
            tiled = _tiled_by_its_index(f, size, ci, chunk)
        except Exception as e:  # noqa: BLE001 - decompressors and mcap raise their own types
            res.what = str(e) if isinstance(e, _IndexMismatch) else f"{type(e).__name__}: {e}"
            continue
        if tiled is not None:
            _take_tiled(tiled, kinds, summary, res, out, loose, n_joints)
            continue
        try:
            messages = [r for r in breakup_chunk(chunk, validate_crc=True)
                        if isinstance(r, Message)]
        except Exception as e:  # noqa: BLE001 - decompressors and mcap raise their own types
            res.what = f"{type(e).__name__}: {e}"
            continue
        per_channel: dict[int, list[Message]] = {}
        for msg in messages:
            per_channel.setdefault(msg.channel_id, []).append(msg)
        mismatch = _message_index_mismatch(f, size, ci, per_channel)
        if mismatch:
            out.problems.append(Problem(ci.chunk_start_offset + ci.chunk_length,
                                        ci.message_index_length, mismatch))
        payloads = {}
        try:
            for cid, msgs in per_channel.items():
                kind, msg_dt = kinds.get(cid, ("other", None))
                if msg_dt is not None:
                    if any(len(m.data) != msg_dt.itemsize for m in msgs):
                        raise _IndexMismatch(f"a message on {summary.channels[cid].topic} does "
                                             "not match its schema")
                    payloads[kind] = np.frombuffer(b"".join(m.data for m in msgs), msg_dt)
        except _IndexMismatch as e:
            res.what = str(e)
            continue
        _settle(res, payloads, n_joints, loose, out, summary,
                {cid: len(msgs) for cid, msgs in per_channel.items()})
    if all(loose.values()) and n_joints is not None:
        try:
            out.loose_digest = rows_digest(join_periods(
                n_joints, *(np.concatenate(loose[k]) for k in ("master", "slave", "timing"))))
        except ValueError as e:
            out.problems.append(Problem(0, None, f"periods split across chunks do not join: {e}"))


class _IndexMismatch(Exception):
    pass


def _indexed_chunk(f, size: int, ci) -> Chunk:
    """The Chunk record the chunk index points at, checked against it."""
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
    return chunk


_ENTRY = np.dtype([("t", "<u8"), ("o", "<u8")])


def _gather(buf: np.ndarray, at: np.ndarray, width: int, dtype) -> np.ndarray:
    """The ``width``-byte little-endian values (or records of ``dtype``) at byte offsets
    ``at`` of ``buf``: a strided view where the offsets step evenly (one channel's messages of
    one size), else an index gather."""
    n = len(at)
    if n > 1:
        step = int(at[1] - at[0])
        if step >= width and int(at[-1]) + width <= len(buf) and (np.diff(at) == step).all():
            view = np.lib.stride_tricks.as_strided(buf[int(at[0]):], shape=(n, width),
                                                   strides=(step, 1), writeable=False)
            return np.ascontiguousarray(view).view(dtype).ravel()
    return np.ascontiguousarray(buf[at[:, None] + np.arange(width)]).view(dtype).ravel()


def _tiled_by_its_index(f, size: int, ci, chunk: Chunk):
    """The chunk read through its message indexes, or None to walk it record by record.

    The index is taken only when it proves itself: the decompressed data has the size and CRC
    the Chunk states, and the records the entries point at are message records of the entry's
    channel and log time that tile the data exactly, first byte to last (so no record, indexed
    or not, is left out).  Then ``(data, {channel: (times, offsets, lengths)})``; anything else
    (a compression this read does not know, a damaged index, a record between messages) is
    left to mcap's ``breakup_chunk``, which says what is wrong."""
    if chunk.compression == "zstd":
        import zstandard

        data = zstandard.ZstdDecompressor().decompress(
            chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame

        # bounded by the stated size: mcap's breakup_chunk would decompress without a bound
        lz = lz4.frame.LZ4FrameDecompressor()
        data = lz.decompress(chunk.data, max_length=chunk.uncompressed_size)
        if not lz.eof:
            raise ValueError("the lz4 frame does not end within the chunk's stated size")
    elif chunk.compression == "":
        data = bytes(chunk.data)
    else:
        return None
    if len(data) != chunk.uncompressed_size or (
            chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc):
        return None
    per: dict[int, np.ndarray] = {}
    for cid, at in ci.message_index_offsets.items():
        if not 0 <= at <= size - 15:
            return None
        f.seek(at)
        op, length, got_cid, n = struct.unpack("<BQHI", f.read(15))
        if (op != Opcode.MESSAGE_INDEX or got_cid != cid or n + 6 != length or n % 16
                or at + 9 + length > size):
            return None
        per[cid] = np.frombuffer(f.read(n), _ENTRY)
    if not per or not sum(len(e) for e in per.values()):
        return None
    buf = np.frombuffer(data, np.uint8)
    offs_all, ends_all = [], []
    out = {}
    for cid, e in per.items():
        offs = e["o"].astype(np.int64)
        if len(offs) and (offs.min() < 0 or offs.max() > len(data) - 31):
            return None
        lens = _gather(buf, offs + 1, 8, "<u8").astype(np.int64)
        if not ((_gather(buf, offs, 1, "u1") == Opcode.MESSAGE).all() and (lens >= 22).all()
                and (_gather(buf, offs + 9, 2, "<u2") == cid).all()
                and (_gather(buf, offs + 15, 8, "<u8") == e["t"]).all()):
            return None
        offs_all.append(offs)
        ends_all.append(offs + 9 + lens)
        out[cid] = (e["t"], offs, lens)
    offs = np.concatenate(offs_all)
    order = np.argsort(offs, kind="stable")
    offs, ends = offs[order], np.concatenate(ends_all)[order]
    if offs[0] != 0 or not (ends[:-1] == offs[1:]).all() or ends[-1] != len(data):
        return None
    return data, out


def _take_tiled(tiled, kinds, summary, res, out, loose, n_joints) -> None:
    """What a chunk read through its index holds: its rows' digest, or its loose periods."""
    data, per = tiled
    buf = np.frombuffer(data, np.uint8)
    payloads = {}
    for cid, (_times, offs, lens) in per.items():
        kind, msg_dt = kinds.get(cid, ("other", None))
        if msg_dt is None:
            continue
        if (lens - 22 != msg_dt.itemsize).any():
            res.what = (f"a message on {summary.channels[cid].topic} does not match its "
                        "schema")
            return
        payloads[kind] = _gather(buf, offs + 31, msg_dt.itemsize, msg_dt)
    _settle(res, payloads, n_joints, loose, out, summary,
            {cid: len(times) for cid, (times, _o, _l) in per.items()})


def _settle(res, payloads, n_joints, loose, out, summary, counts: dict[int, int]) -> None:
    """A readable chunk's account: the digest of its rows, or its periods left loose for the
    join across chunks; and its messages a topic."""
    m, s, t = (payloads.get(k) for k in ("master", "slave", "timing"))
    split = False
    if (n_joints is not None and m is not None and s is not None and t is not None
            and np.array_equal(m["k"], t["k"]) and np.array_equal(s["k"], t["k"])):
        try:
            res.digest = rows_digest(assemble_rows(n_joints, m, s, t))
        except ValueError as e:
            res.what = f"its messages do not assemble into rows: {e}"
            return
    elif payloads:
        split = True
    res.ok = True
    if split:
        for kind, p in payloads.items():
            loose[kind].append(p)
    for cid, n in counts.items():
        ch = summary.channels.get(cid)
        topic = ch.topic if ch else f"<channel {cid}>"
        out.messages[topic] = out.messages.get(topic, 0) + n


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


def _read_indexed_metadata(f, size: int, summary, out: IndexRead) -> None:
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
