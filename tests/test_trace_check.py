"""Damaged traces: what the sequential reader recovers, what check reports, what recover writes.

Expectations come from the undamaged file as mcap's own library sees it (which periods and
events each chunk holds) and from the rows that were written, never from the code under test.
"""

from __future__ import annotations

import itertools
import json
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest
from cli_runner import PY
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Chunk, Footer, Message
from mcap.stream_reader import StreamReader, breakup_chunk
from trace_rows import CONFIG, bits, make_rows

from bilateral import config, record, sim
from bilateral.inspect import summary as run_summary
from bilateral.trace import Problem, TraceScan, TraceWriter, iter_rows, read_trace
from bilateral.trace.check import check
from bilateral.trace.recover import recover

K = record.index("k")
T = record.index("t")


# ------------------------------------------------------------------------------- sources


def write_random(path, n_rows=4000, seed=11):
    """Two joints, jittered periods, events spread over the run (some land in middle chunks)."""
    rows = make_rows(2, n_rows, seed, jitter=True)
    t = rows[:, T]
    marks = {int(i): f"event {j}" for j, i in enumerate(np.linspace(0, n_rows - 1, 9))}
    with TraceWriter(path, n_joints=2, **CONFIG, metadata={"run": {"driver": "sim"}},
                     chunk_seconds=0.1) as w:
        bounds = sorted(set(marks) | set(range(0, n_rows, 500)) | {n_rows})
        for a, b in itertools.pairwise(bounds):
            if a in marks:
                w.log(float(t[a]), "info", marks[a])
            w.write(rows[a:b])
        w.close({"periods": n_rows, "verdict": "stable"})
    return rows


def write_sim(path):
    """A real run: the paper preset's lock-step simulation, written as ``simulate`` writes it."""
    cfg = config.load("paper-simulation")
    acc = run_summary.for_config(cfg)
    parts = []
    with TraceWriter(path, n_joints=cfg.joints, config_name=cfg.name, config_hash=cfg.hash(),
                     config_yaml=cfg.to_yaml(),
                     metadata={"run": {"mode": "lock-step", "driver": "sim"}}) as w:
        w.log(0.0, "info", f"simulation of {cfg.name} started")
        for rows in sim.batches(cfg):
            acc.update(rows)
            w.write(rows)
            parts.append(rows)
        result = acc.result()
        w.log(cfg.n_periods * cfg.period, "info", f"verdict: {result['verdict']}")
        w.close(summary=result)
    return np.concatenate(parts)


@pytest.fixture(scope="module")
def originals(tmp_path_factory):
    d = tmp_path_factory.mktemp("originals")
    return {"random": (d / "random.mcap", write_random(d / "random.mcap")),
            "sim": (d / "sim.mcap", write_sim(d / "sim.mcap"))}


@pytest.fixture(params=["random", "sim"])
def source(request, originals, tmp_path):
    """(a private copy of an undamaged trace, the rows written to it)."""
    path, rows = originals[request.param]
    copy = tmp_path / f"{request.param}.mcap"
    shutil.copyfile(path, copy)
    return copy, rows


def chunks_of(path):
    """Per chunk of an undamaged file, as mcap's library reads it through the summary: its
    ChunkIndex, the k of every /loop/timing message in it, the text of every event in it."""
    out = []
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        topic = {cid: c.topic for cid, c in summary.channels.items()}
        for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            f.seek(ci.chunk_start_offset + 9)
            chunk = Chunk.read(ReadDataStream(f))
            ks, events = [], []
            for r in breakup_chunk(chunk, validate_crc=True):
                if isinstance(r, Message) and topic[r.channel_id] == "/loop/timing":
                    ks.append(struct.unpack_from("<Q", r.data)[0])
                elif isinstance(r, Message) and topic[r.channel_id] == "/events":
                    events.append(json.loads(r.data)["message"])
            out.append((ci, np.array(ks, np.uint64), events))
    return out


def summary_start_of(path) -> int:
    """Where the summary section starts, from the Footer as mcap's reader parses it."""
    with open(path, "rb") as f:
        f.seek(-(8 + 29), 2)
        footer = next(StreamReader(f, skip_magic=True).records)
    assert isinstance(footer, Footer)
    return footer.summary_start


def middle_chunk(path):
    chunks = chunks_of(path)
    with_rows = [c for c in chunks if len(c[1])]
    return with_rows[len(with_rows) // 2], chunks


def without(rows, ks):
    return rows[~np.isin(rows[:, K].astype(np.uint64), ks)]


def event_texts(path):
    return [e["message"] for e in read_trace(path).events]


def all_events(chunks):
    return [e for _, _, evs in chunks for e in evs]


# ------------------------------------------------------------------------------- clean


def test_clean_file_checks_clean(source):
    path, rows = source
    rep = check(path)
    assert not rep.damaged, "\n".join(rep.lines())
    assert rep.header_ok and rep.footer_ok and rep.summary_ok and rep.data_end
    assert rep.summary_crc_ok is True and rep.data_crc_ok is True
    assert rep.agree is True and rep.disagreements == []
    assert rep.problems == [] and rep.bad_chunks == [] and rep.truncated_at is None
    assert rep.periods == rep.periods_expected == len(rows)
    assert (rep.k_first, rep.k_last, rep.k_gaps) == (0, len(rows) - 1, [])
    with open(path, "rb") as f:
        n_chunks = len(make_reader(f).get_summary().chunk_indexes)
    assert rep.chunks_total == rep.chunks_readable == n_chunks > 10
    n_events = len(all_events(chunks_of(path)))
    assert rep.messages == rep.messages_indexed == rep.messages_expected == {
        "/master": len(rows), "/slave": len(rows), "/loop/timing": len(rows),
        "/events": n_events}
    assert rep.lines()[0].endswith("clean")
    assert json.loads(json.dumps(rep.to_dict()))["damaged"] is False


def test_clean_scan_reports_nothing(source):
    path, rows = source
    sc = TraceScan(path)
    got = np.concatenate(list(sc))
    assert np.array_equal(bits(got), bits(rows))
    assert sc.problems == [] and sc.complete and sc.footer_ok and sc.truncated_at is None
    assert sc.chunks_bad == 0 and sc.chunks_read == len(chunks_of(path)) == len(sc.chunks)
    assert sc.messages["/master"] == sc.messages["/loop/timing"] == len(rows)
    assert read_trace(path).problems == []


# ------------------------------------------------------------------------- a damaged chunk


def assert_lost_exactly(path, rows, ci, ks, chunks):
    """The report and the rows of a file whose chunk ``ci`` (holding periods ``ks``) is lost."""
    rep = check(path)
    assert rep.damaged
    assert [b.offset for b in rep.bad_chunks] == [ci.chunk_start_offset]
    assert any(p.offset == ci.chunk_start_offset for p in rep.problems)
    assert rep.chunks_readable == len(chunks) - 1
    # Periods of one chunk are consecutive, so the loss is one range of k.
    assert rep.k_gaps == [(int(ks.min()), int(ks.max()))]
    assert int(ks.max() - ks.min()) + 1 == len(ks)
    assert rep.periods == len(rows) - len(ks) and rep.periods_expected == len(rows)
    assert rep.messages["/slave"] == len(rows) - len(ks)
    # Both reads lose the same chunk; the data CRC catches the damage too.
    assert rep.agree is True
    assert rep.data_crc_ok is False
    tr = read_trace(path)
    assert np.array_equal(bits(tr.rows), bits(without(rows, ks)))
    lost_events = [e for c, _, evs in chunks if c is ci for e in evs]
    assert event_texts(path) == [e for e in all_events(chunks) if e not in lost_events]
    assert tr.complete and tr.problems
    return rep


def test_corrupted_chunk_data_is_skipped(source):
    path, rows = source
    (ci, ks, _), chunks = middle_chunk(path)
    data = bytearray(path.read_bytes())
    # Compressed data starts after opcode, length, three u64, u32 CRC, "zstd" and its u64 size.
    start = ci.chunk_start_offset + 9 + 8 * 3 + 4 + 4 + len("zstd") + 8
    mid = start + ci.compressed_size // 2
    data[mid:mid + 4] = bytes(b ^ 0x5A for b in data[mid:mid + 4])
    path.write_bytes(bytes(data))
    rep = assert_lost_exactly(path, rows, ci, ks, chunks)
    (bad,) = rep.bad_chunks
    assert bad.length == ci.chunk_length
    assert any("sequential read" in r for r in bad.reasons)
    assert any("indexed read" in r for r in bad.reasons)
    sc = TraceScan(path)
    list(sc)
    assert sc.chunks_bad == 1 and sc.chunks_read == len(chunks) - 1
    (p,) = sc.problems
    assert (p.offset, p.length) == (ci.chunk_start_offset, ci.chunk_length)
    assert "decompress" in p.what or "CRC" in p.what


def test_chunk_failing_only_its_crc_is_skipped(tmp_path):
    # Uncompressed, so a flipped byte decompresses fine and only the CRC can catch it.
    rows = make_rows(1, 3000, seed=3)
    path = tmp_path / "raw.mcap"
    with TraceWriter(path, n_joints=1, **CONFIG, compression="none") as w:
        w.write(rows)
    (ci, ks, _), _chunks = middle_chunk(path)
    data = bytearray(path.read_bytes())
    data[ci.chunk_start_offset + ci.chunk_length - 3] ^= 0x01  # in the last message's payload
    path.write_bytes(bytes(data))
    sc = TraceScan(path)
    got = np.concatenate(list(sc))
    assert np.array_equal(bits(got), bits(without(rows, ks)))
    (p,) = sc.problems
    assert p.offset == ci.chunk_start_offset and "CRC" in p.what
    assert str(p).startswith(f"bytes {ci.chunk_start_offset}-")


@pytest.mark.parametrize("damage", ["past_end", "longer", "shorter", "opcode"])
def test_corrupted_record_header_resyncs(source, damage):
    path, rows = source
    (ci, ks, _), chunks = middle_chunk(path)
    data = bytearray(path.read_bytes())
    off = ci.chunk_start_offset
    length = ci.chunk_length - 9
    if damage == "opcode":
        data[off] = 0x42
    else:
        bogus = {"past_end": length + 2**40, "longer": length + 1000,
                 "shorter": length - 1000}[damage]
        struct.pack_into("<Q", data, off + 1, bogus)
    path.write_bytes(bytes(data))
    rep = assert_lost_exactly(path, rows, ci, ks, chunks)
    # The sequential read skips from the damaged record to the chunk's own message indexes.
    (p,) = [p for p in rep.problems if p.offset == off]
    assert p.length == ci.chunk_length
    assert f"to the MessageIndex record at byte {off + ci.chunk_length}" in p.what


def test_damaged_message_index_loses_nothing(source):
    """A message index under a wrong channel id would still cover its chunk; the reader must
    notice it points at another channel's messages and walk the chunk instead."""
    path, rows = source
    (ci, _ks, _), _chunks = middle_chunk(path)
    with open(path, "rb") as f:
        channels = make_reader(f).get_summary().channels
    master = next(cid for cid, c in channels.items() if c.topic == "/master")
    at = ci.message_index_offsets[master]
    data = bytearray(path.read_bytes())
    assert struct.unpack_from("<BQH", data, at)[::2] == (0x07, master)
    data[at + 10] ^= 0x01  # channel id master + 256: no such channel
    path.write_bytes(bytes(data))
    sc = TraceScan(path)
    assert np.array_equal(bits(np.concatenate(list(sc))), bits(rows))
    assert sc.problems == [] and sc.chunks_bad == 0  # the chunk itself is intact
    rep = check(path)
    assert rep.damaged and rep.bad_chunks == [] and rep.periods == len(rows)
    assert rep.data_crc_ok is False
    (p,) = [p for p in rep.problems if "message index" in p.what]
    assert p.offset == ci.chunk_start_offset + ci.chunk_length


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(where=st.floats(0.0, 1.0, exclude_max=True), xor=st.integers(1, 255))
@pytest.mark.slow
def test_any_damaged_byte_loses_at_most_its_chunk(tmp_path_factory, where, xor):
    """One corrupted byte anywhere after the definitions: the reader never raises, returns
    only rows that were written, loses at most the chunk holding that byte, and check calls
    the file damaged."""
    d = tmp_path_factory.mktemp("flip")
    clean = d / "clean.mcap"
    rows = make_rows(1, 1500, seed=5)
    with TraceWriter(clean, n_joints=1, **CONFIG, chunk_seconds=0.1) as w:
        w.write(rows)
        w.log(1.0, "info", "x")
        w.close({"a": 1})
    chunks = chunks_of(clean)
    data = bytearray(clean.read_bytes())
    first = chunks[0][0].chunk_start_offset
    at = first + int(where * (len(data) - first))
    data[at] ^= xor
    path = d / "flipped.mcap"
    path.write_bytes(bytes(data))

    tr = read_trace(path)
    k = tr.rows[:, K].astype(np.int64)
    assert np.array_equal(bits(tr.rows), bits(rows[k]))
    hit = [ks for ci, ks, _ in chunks
           if ci.chunk_start_offset <= at < ci.chunk_start_offset + ci.chunk_length]
    must = without(rows, hit[0]) if hit else rows
    assert np.all(np.isin(must[:, K], tr.rows[:, K]))
    rep = check(path)
    assert rep.damaged
    out = d / "recovered.mcap"
    recover(path, out)
    assert not check(out).damaged
    assert np.array_equal(bits(read_trace(out).rows), bits(tr.rows))


# ------------------------------------------------------------------------------ truncation


def test_truncated_in_a_late_chunk(source):
    path, rows = source
    chunks = chunks_of(path)
    ci, ks, _ = [c for c in chunks if len(c[1])][-3]
    cut = ci.chunk_start_offset + ci.chunk_length // 2
    path.write_bytes(path.read_bytes()[:cut])
    rep = check(path)
    assert rep.damaged and rep.truncated_at == cut
    assert not rep.footer_ok and not rep.summary_ok and not rep.data_end and rep.agree is None
    assert [b.offset for b in rep.bad_chunks] == [ci.chunk_start_offset]
    assert rep.k_gaps == [] and rep.k_last == int(ks.min()) - 1
    assert any(f"truncated at byte {cut}" in p.what for p in rep.problems)
    tr = read_trace(path)
    assert not tr.complete
    keep = rows[rows[:, K] < ks.min()]
    assert np.array_equal(bits(tr.rows), bits(keep))
    assert np.array_equal(bits(np.concatenate(list(iter_rows(path)))), bits(keep))
    before = [e for c, _, evs in chunks if c.chunk_start_offset < ci.chunk_start_offset
              for e in evs]
    assert event_texts(path) == before


def test_truncated_in_the_summary(source):
    path, rows = source
    summary_start = summary_start_of(path)
    size = path.stat().st_size
    cut = summary_start + (size - summary_start) // 2
    path.write_bytes(path.read_bytes()[:cut])
    rep = check(path)
    assert rep.damaged and rep.truncated_at == cut
    assert rep.data_end and rep.data_crc_ok is True  # the data section itself is whole
    assert not rep.summary_ok and not rep.footer_ok and rep.bad_chunks == []
    assert rep.periods == len(rows) and rep.k_gaps == []
    tr = read_trace(path)
    assert np.array_equal(bits(tr.rows), bits(rows))
    assert tr.summary is not None  # written before the summary section
    (p,) = tr.problems
    assert f"truncated at byte {cut}" in p.what


def test_unclosed_file_is_incomplete_not_truncated(tmp_path):
    rows = make_rows(1, 3000)
    path = tmp_path / "open.mcap"
    w = TraceWriter(path, n_joints=1, **CONFIG)
    w.write(rows[:2000])
    w.flush()
    snapshot = path.read_bytes()  # ends on a record boundary: the last chunk's indexes
    w.close()
    crashed = tmp_path / "crashed.mcap"
    crashed.write_bytes(snapshot)
    sc = TraceScan(crashed)
    assert np.array_equal(bits(np.concatenate(list(sc))), bits(rows[:2000]))
    assert sc.problems == [] and sc.truncated_at is None and not sc.complete
    rep = check(crashed)
    assert rep.damaged and rep.truncated_at is None and not rep.data_end
    assert any("incomplete" in line for line in rep.lines())
    # Seven bytes fewer cut the last message index: now it is truncation.
    crashed.write_bytes(snapshot[:-7])
    sc = TraceScan(crashed)
    assert np.array_equal(bits(np.concatenate(list(sc))), bits(rows[:2000]))
    assert sc.truncated_at == len(snapshot) - 7
    (p,) = sc.problems
    assert isinstance(p, Problem)
    assert p.what.startswith(f"file truncated at byte {len(snapshot) - 7}")


# -------------------------------------------------------------------------------- recover


@pytest.mark.parametrize("damage", ["chunk", "length", "truncated"])
@pytest.mark.slow
def test_recover_writes_a_clean_trace(source, damage, tmp_path):
    path, rows = source
    orig = read_trace(path)
    (ci, ks, _), _chunks = middle_chunk(path)
    data = bytearray(path.read_bytes())
    if damage == "chunk":
        data[ci.chunk_start_offset + 70] ^= 0xFF
        keep = without(rows, ks)
    elif damage == "length":
        struct.pack_into("<Q", data, ci.chunk_start_offset + 1, 3)
        keep = without(rows, ks)
    else:
        data = data[:ci.chunk_start_offset + 100]
        keep = rows[rows[:, K] < ks.min()]
    path.write_bytes(bytes(data))
    out = tmp_path / "recovered.mcap"
    src_report = recover(path, out)
    assert src_report.damaged

    rep = check(out)
    assert not rep.damaged, "\n".join(rep.lines())
    assert rep.periods == rep.periods_expected == len(keep)
    tr = read_trace(out)
    assert np.array_equal(bits(tr.rows), bits(keep))
    assert (tr.config_name, tr.config_hash, tr.config_yaml) == (
        orig.config_name, orig.config_hash, orig.config_yaml)
    assert tr.metadata["run"] == orig.metadata["run"]
    assert tr.summary == (None if damage == "truncated" else orig.summary)
    warning = tr.events[0]
    assert warning["level"] == "warning" and "recovered from damaged trace" in warning["message"]
    if damage == "truncated":
        assert "cut off" in warning["message"]
    else:
        assert f"k {int(ks.min())}-{int(ks.max())}" in warning["message"]
    assert [e["message"] for e in tr.events[1:]] == event_texts(path)
    assert tr.metadata["recovery"]["source"] == path.name
    # mcap's own readers accept it, with every CRC checked.
    with open(out, "rb") as f:
        n = sum(1 for _ in make_reader(f, validate_crcs=True).iter_messages())
    with open(out, "rb") as f:
        assert sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages()) == n
    assert n == 3 * len(keep) + len(tr.events)


def test_recover_refuses_to_overwrite_its_source(source):
    path, _ = source
    with pytest.raises(ValueError, match="other than"):
        recover(path, path)


# --------------------------------------------------------------------------- add_metadata


def test_add_metadata_mid_run(tmp_path):
    rows = make_rows(2, 3000, seed=9)
    path = tmp_path / "meta.mcap"
    with TraceWriter(path, n_joints=2, **CONFIG, metadata={"run": {"driver": "sim"}}) as w:
        w.write(rows[:1234])
        w.add_metadata("calibration", {"offset": "0.25", "note": "ü"})
        w.write(rows[1234:2000])
        w.log(1.5, "info", "half way")
        w.add_metadata("operator", {"name": "A"})
        w.write(rows[2000:])
        with pytest.raises(ValueError, match="reserved"):
            w.add_metadata("config", {"a": "b"})
        with pytest.raises(ValueError, match="reserved"):
            w.add_metadata("summary", {"a": "b"})
        with pytest.raises(TypeError):
            w.add_metadata("bad", {"a": 1})
        w.close({"x": 2})
    with pytest.raises(ValueError, match="closed"):
        w.add_metadata("late", {})

    tr = read_trace(path)
    assert np.array_equal(bits(tr.rows), bits(rows))
    assert tr.metadata == {"run": {"driver": "sim"},
                           "calibration": {"offset": "0.25", "note": "ü"},
                           "operator": {"name": "A"}}
    assert tr.summary == {"x": 2} and [e["message"] for e in tr.events] == ["half way"]

    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert [m.name for m in reader.iter_metadata()] == [
            "config", "run", "calibration", "operator", "summary"]
        assert summary.statistics.metadata_count == 5
        assert sum(1 for _ in reader.iter_messages()) == 3 * len(rows) + 1
        # Each record sits between chunks, and the chunk before it ends the rows written
        # before the call: the writer closed the open chunk first.
        spans = [(c.chunk_start_offset, c.chunk_start_offset + c.chunk_length
                  + c.message_index_length) for c in summary.chunk_indexes]
        by_name = {mi.name: mi.offset for mi in summary.metadata_indexes}
    with open(path, "rb") as f:
        assert sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages()) == (
            3 * len(rows) + 1)
    chunks = chunks_of(path)
    for name, split in (("calibration", 1234), ("operator", 2000)):
        at = by_name[name]
        assert not any(a <= at < b for a, b in spans)
        before = np.concatenate([ks for ci, ks, _ in chunks if ci.chunk_start_offset < at])
        after = np.concatenate([ks for ci, ks, _ in chunks if ci.chunk_start_offset > at])
        assert before.max() == split - 1 and after.min() == split
    assert not check(path).damaged


# ------------------------------------------------------------------------------ the report


def test_report_lines_and_dict_describe_the_damage(source):
    path, rows = source
    (ci, ks, _), _ = middle_chunk(path)
    data = bytearray(path.read_bytes())
    data[ci.chunk_start_offset + 80] ^= 0x10
    path.write_bytes(bytes(data))
    rep = check(path)
    text = "\n".join(rep.lines())
    assert text.splitlines()[0].endswith("DAMAGED")
    assert f"bad chunk at byte {ci.chunk_start_offset} ({ci.chunk_length} bytes)" in text
    assert f"missing k: {int(ks.min())}-{int(ks.max())} ({len(ks)} periods)" in text
    assert f"/master {len(rows) - len(ks)} of {len(rows)}" in text
    d = json.loads(json.dumps(rep.to_dict()))
    assert d["damaged"] is True and d["k_gaps"] == [[int(ks.min()), int(ks.max())]]
    assert d["bad_chunks"][0]["offset"] == ci.chunk_start_offset
    assert d["periods_missing"] == len(ks)


def test_damaged_magic_still_reads(source, tmp_path):
    path, rows = source
    data = bytearray(path.read_bytes())
    data[3] ^= 0x04
    path.write_bytes(bytes(data))
    tr = read_trace(path)
    assert np.array_equal(bits(tr.rows), bits(rows))
    assert [(p.offset, p.length) for p in tr.problems] == [(0, 8)]
    rep = check(path)
    assert rep.damaged and not rep.header_ok
    assert rep.summary_ok and rep.footer_ok and rep.agree is True  # the index is still usable
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a trace at all" * 10)
    with pytest.raises(ValueError, match="not an MCAP file"):
        read_trace(junk)


def test_damaged_summary_is_reported(source):
    path, rows = source
    summary_start = summary_start_of(path)
    data = bytearray(path.read_bytes())
    data[summary_start + 40] ^= 0x01  # inside the first summary Schema record
    path.write_bytes(bytes(data))
    rep = check(path)
    assert rep.damaged and rep.summary_crc_ok is False and not rep.summary_ok
    assert rep.data_crc_ok is True and rep.bad_chunks == []
    assert np.array_equal(bits(read_trace(path).rows), bits(rows))


# ------------------------------------------------- damage at the start, in indexes, duplicated


def first_definition_offsets(path):
    """Byte offsets of the data section's Schema and Channel records, walked with mcap's own
    record framing (independent of the reader under test)."""
    data = Path(path).read_bytes()
    pos, out = 8, []
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        if op in (Opcode.SCHEMA, Opcode.CHANNEL):
            out.append((op, pos, length))
        if op == Opcode.CHUNK:
            break
        pos += 9 + length
    return out


@pytest.mark.parametrize("where", ["schema name", "schema text", "channel length",
                                   "magic", "first 4 KiB"])
@pytest.mark.slow
def test_damaged_start_still_recovers_every_period(source, tmp_path, where):
    """The summary repeats the Schema and Channel records: a damaged copy at the start must
    not make intact chunks undecodable."""
    path, rows = source
    data = bytearray(path.read_bytes())
    defs = first_definition_offsets(path)
    joint_schema = next(p for op, p, n in defs if op == Opcode.SCHEMA)
    first_channel = next((p, n) for op, p, n in defs if op == Opcode.CHANNEL)
    if where == "schema name":
        data[joint_schema + 9 + 2 + 4 + 3] ^= 0xFF
    elif where == "schema text":
        data[joint_schema + 9 + 200] = 0x8B     # not UTF-8
    elif where == "channel length":
        struct.pack_into("<Q", data, first_channel[0] + 1, 1 << 40)
    elif where == "magic":
        data[0] ^= 0xFF
    else:
        data[:4096] = bytes(4096)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    rep = check(bad)
    assert rep.damaged
    got = read_trace(bad)
    # zeroing 4 KiB also destroys any chunk that starts inside it, and only those
    lost = [ks for ci, ks, _ in chunks_of(path)
            if where == "first 4 KiB" and ci.chunk_start_offset < 4096]
    want = without(rows, np.concatenate(lost)) if lost else rows
    np.testing.assert_array_equal(bits(got.rows), bits(want))
    p = subprocess.run([*PY, "inspect", str(bad), "--check"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 1, p.stderr
    assert "DAMAGED" in p.stdout


def test_repeated_message_index_offset_loses_no_period(source, tmp_path):
    """A damaged index entry repeating another's offset still sums to the chunk's size; the
    reader must see that the records do not tile the chunk and walk it instead."""
    path, rows = source
    (ci, _ks, _), _ = middle_chunk(path)
    data = bytearray(path.read_bytes())
    at = ci.message_index_offsets[min(ci.message_index_offsets)]
    # entry 1 of that channel's index gets entry 0's offset
    off0 = struct.unpack_from("<Q", data, at + 15 + 8)[0]
    struct.pack_into("<Q", data, at + 15 + 16 + 8, off0)
    bad = tmp_path / "dup.mcap"
    bad.write_bytes(bytes(data))
    np.testing.assert_array_equal(bits(read_trace(bad).rows), bits(rows))


def test_recover_writes_a_duplicated_file_once(source, tmp_path):
    path, rows = source
    twice = tmp_path / "twice.mcap"
    twice.write_bytes(path.read_bytes() * 2)
    rep = check(twice)
    assert rep.damaged
    out = tmp_path / "once.mcap"
    recover(twice, out)
    assert not check(out).damaged
    np.testing.assert_array_equal(bits(read_trace(out).rows), bits(rows))


def test_chunk_like_bytes_at_the_very_end_do_not_crash(source, tmp_path):
    path, _ = source
    data = path.read_bytes()
    fake = (bytes([Opcode.CHUNK]) + struct.pack("<Q", 40) + struct.pack("<QQQII", 0, 1, 0, 0, 4)
            + b"zstd" + bytes(4))
    bad = tmp_path / "tail.mcap"
    bad.write_bytes(data[: len(data) // 2] + fake)
    assert check(bad).damaged      # and no struct.error on the short read


def test_a_lost_config_record_is_named_as_lost(source, tmp_path):
    path, rows = source
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        (mi,) = [m for m in make_reader(f).get_summary().metadata_indexes if m.name == "config"]
    data[mi.offset + mi.length // 2] = 0x88      # inside the YAML text: no longer UTF-8
    bad = tmp_path / "nocfg.mcap"
    bad.write_bytes(bytes(data))
    out = tmp_path / "rec.mcap"
    rep = recover(bad, out)
    assert rep.damaged and rep.metadata_lost == ["config"]
    assert any("lost metadata record(s) config" in e for e in event_texts(out))
    np.testing.assert_array_equal(bits(read_trace(out).rows), bits(rows))


def test_damage_only_in_the_index_loses_no_chunk(source, tmp_path):
    """A flipped byte in the summary's ChunkIndex damages the index, not the chunk: the file
    is damaged, but no chunk is bad and nothing is reported lost."""
    path, rows = source
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    ci = max(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    raw = struct.pack("<QQQQ", ci.message_start_time, ci.message_end_time,
                      ci.chunk_start_offset, ci.chunk_length)
    at = data.index(raw, summary_start_of(path))
    data[at + 24] ^= 0x01                       # its chunk_length field
    bad = tmp_path / "cidx.mcap"
    bad.write_bytes(bytes(data))
    out = tmp_path / "rec.mcap"
    rep = recover(bad, out)
    assert rep.damaged and rep.bad_chunks == []
    assert any("index of this chunk is wrong" in p.what for p in rep.problems)
    assert any("lost nothing" in e for e in event_texts(out))
    np.testing.assert_array_equal(bits(read_trace(out).rows), bits(rows))


def test_bytes_appended_after_the_end_are_not_called_a_truncation(source, tmp_path):
    path, rows = source
    bad = tmp_path / "junk.mcap"
    bad.write_bytes(path.read_bytes() + bytes(100))
    rep = check(bad)
    assert rep.damaged and rep.truncated_at is None and rep.bad_chunks == []
    size = path.stat().st_size
    assert any(p.what == f"100 bytes follow the closing magic at byte {size}"
               for p in rep.problems)
    np.testing.assert_array_equal(bits(read_trace(bad).rows), bits(rows))


def _damage(path, how):
    data = bytearray(path.read_bytes())
    (ci, _, _), chunks = middle_chunk(path)
    if how == "chunk data":
        mid = ci.chunk_start_offset + 9 + 8 * 3 + 4 + 4 + len("zstd") + 8 + ci.compressed_size // 2
        data[mid:mid + 4] = bytes(b ^ 0x5A for b in data[mid:mid + 4])
    elif how == "record opcode":
        data[ci.chunk_start_offset] = 0x42
    elif how == "truncated":
        late = [c for c in chunks if len(c[1])][-3][0]
        del data[late.chunk_start_offset + late.chunk_length // 2:]
    elif how == "summary":
        s = summary_start_of(path)
        data[s + 20] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("how", ["none", "chunk data", "record opcode", "truncated", "summary"])
def test_inspect_check_in_one_pass_reports_what_check_does(source, how):
    """`inspect --check` takes its sequential read from the summary's pass over the file (and
    runs the indexed read beside it); its report must be the one a check of its own makes."""
    path, _rows = source
    _damage(path, how)
    alone = check(path).to_dict()
    p = subprocess.run([*PY, "inspect", str(path), "--check", "--json"], capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == (1 if alone["damaged"] else 0), p.stderr
    assert json.loads(p.stdout)["check"] == alone
    assert alone["damaged"] == (how != "none")


def test_a_stopped_indexed_read_ends_at_the_next_chunk(source):
    """`Check.close` (an interrupted `inspect --check`) stops the indexed read on its thread
    rather than leaving the process to wait for it; a set stop ends it before any chunk."""
    import threading

    from bilateral.trace.indexed import Cancelled, indexed_read

    path, _rows = source
    stop = threading.Event()
    stop.set()
    with pytest.raises(Cancelled):
        indexed_read(str(path), path.stat().st_size, stop)
    assert indexed_read(str(path), path.stat().st_size, threading.Event()).chunks
