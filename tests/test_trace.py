"""Trace files: round trip, what other MCAP readers see, chunk bounds, determinism, crashes."""

from __future__ import annotations

import hashlib
import io
import json
import re
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import NonSeekingReader, SeekingReader, make_reader
from mcap.stream_reader import StreamReader
from trace_rows import CONFIG, bits, make_rows

from bilateral import record
from bilateral.trace import TraceWriter, iter_rows, read_trace


def write_trace(path, rows, n_joints, *, batch=1000, events=(), summary=None, **kw):
    with TraceWriter(path, n_joints=n_joints, **CONFIG, **kw) as w:
        for i in range(0, len(rows), batch):
            w.write(rows[i:i + batch])
        for t, level, msg in events:
            w.log(t, level, msg)
        w.close(summary)
    return path


# ------------------------------------------------------------------------------ round trip


@settings(max_examples=25, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1), n_joints=st.integers(1, 4), n_rows=st.integers(1, 1500),
       batch=st.integers(1, 700), jitter=st.booleans(),
       chunk_seconds=st.sampled_from([0.0005, 0.01, 0.25, 5.0]),
       compression=st.sampled_from(["zstd", "lz4", "none"]))
@pytest.mark.slow
def test_round_trip_rows_exact(tmp_path, seed, n_joints, n_rows, batch, jitter, chunk_seconds,
                               compression):
    rows = make_rows(n_joints, n_rows, seed, jitter=jitter)
    path = write_trace(tmp_path / f"rt{seed}.mcap", rows, n_joints, batch=batch,
                       chunk_seconds=chunk_seconds, compression=compression)
    tr = read_trace(path)
    assert tr.n_joints == n_joints
    assert tr.rows.shape == rows.shape
    assert np.array_equal(bits(tr.rows), bits(rows))
    assert tr.complete
    streamed = list(iter_rows(path))
    assert np.array_equal(bits(np.concatenate(streamed)), bits(rows))


def test_events_metadata_summary_round_trip(tmp_path):
    rows = make_rows(2, 3000)
    events = [(0.0, "info", "armed"), (1.2345678915, "warning", "force limit near: ü"),
              (2.5, "ERROR", "fault 0x4"), (2.999, "debug", "x"), (3.0, "fatal", "e-stop")]
    meta = {"run": {"driver": "sim", "scheduler": "lock-step"}, "host": {"name": "ci"}}
    summary = {"periods": np.int64(3000), "max_latency_ns": 0, "rms": [np.float64(0.5), 1.25],
               "ok": True, "note": None}
    path = write_trace(tmp_path / "ev.mcap", rows, 2, events=events, summary=summary,
                       metadata=meta)
    tr = read_trace(path)
    assert [(e["level"], e["message"], e["name"]) for e in tr.events] == [
        (lvl.lower(), msg, "bilateral") for _, lvl, msg in events]
    assert [e["t"] for e in tr.events] == pytest.approx([t for t, _, _ in events], abs=1e-9)
    assert (tr.config_name, tr.config_hash, tr.config_yaml) == (
        CONFIG["config_name"], CONFIG["config_hash"], CONFIG["config_yaml"])
    assert tr.metadata == meta
    assert tr.summary == {"periods": 3000, "max_latency_ns": 0, "rms": [0.5, 1.25],
                          "ok": True, "note": None}
    assert np.array_equal(bits(tr.rows), bits(rows))


def test_no_summary_given_reads_as_none(tmp_path):
    path = write_trace(tmp_path / "ns.mcap", make_rows(1, 10), 1)
    assert read_trace(path).summary is None


def test_column_uses_record_layout(tmp_path):
    rows = make_rows(3, 50)
    tr = read_trace(write_trace(tmp_path / "c.mcap", rows, 3))
    for side in record.SIDES:
        for j in range(3):
            for f in record.JOINT:
                col = rows[:, record.index(f, side, j, 3)]
                assert np.array_equal(bits(tr.column(f, side, j)), bits(col))
    assert np.array_equal(tr.column("k"), np.arange(50))


# -------------------------------------------------------------- what the mcap package sees


ROS1 = {"uint8": "B", "uint32": "I", "uint64": "Q", "int64": "q", "float64": "d"}


def struct_from_schema(text: str) -> tuple[str, list[tuple[str, int | None]]]:
    """struct format and (name, array length) list, written straight from ros1msg text."""
    fmt, names = "<", []
    for line in text.splitlines():
        line = line.split("#")[0].strip()
        if not line:
            continue
        m = re.fullmatch(r"(\w+)(?:\[(\d+)\])? (\w+)", line)
        typ, count, name = m.groups()
        fmt += (count or "") + ROS1[typ]
        names.append((name, int(count) if count else None))
    return fmt, names


def unpack(text: str, payload: bytes) -> dict:
    fmt, names = struct_from_schema(text)
    assert struct.calcsize(fmt) == len(payload)
    values = list(struct.unpack(fmt, payload))
    out = {}
    for name, count in names:
        if count is None:
            out[name] = values.pop(0)
        else:
            out[name], values = values[:count], values[count:]
    return out


FOX_NAMES = {"q": "position", "v": "velocity", "q_meas": "position_measured",
             "v_est": "velocity_estimate", "enc_reg": "encoder_count",
             "tau": "controller_output", "command": "command", "applied": "applied",
             "f_ext": "external_force", "f_meas": "measured_force",
             "f_star": "exogenous_force", "energy": "passivity_energy",
             "damping": "passivity_damping"}


@pytest.fixture
def sample_file(tmp_path):
    n = 2
    # k beyond 2**32 checks that the message sequence is k truncated to uint32.
    rows = make_rows(n, 1200, seed=7, k0=2**32 - 600)
    path = write_trace(tmp_path / "s.mcap", rows, n, batch=333,
                       events=[(0.1, "info", "hello")], summary={"a": 1},
                       metadata={"run": {"driver": "sim"}})
    return path, rows, n


def test_mcap_reader_sees_every_message_as_specified(sample_file):
    path, rows, n = sample_file
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert isinstance(reader, SeekingReader)
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {"/master", "/slave", "/loop/timing", "/events"}
        expect = {"/master": ("bilateral/JointSample", "ros1msg", "ros1"),
                  "/slave": ("bilateral/JointSample", "ros1msg", "ros1"),
                  "/loop/timing": ("bilateral/LoopTiming", "ros1msg", "ros1"),
                  "/events": ("foxglove.Log", "jsonschema", "json")}
        for topic, (sname, senc, menc) in expect.items():
            schema = summary.schemas[topics[topic].schema_id]
            assert (schema.name, schema.encoding, topics[topic].message_encoding) == (
                sname, senc, menc)
        assert summary.statistics.message_count == 3 * len(rows) + 1
        assert summary.statistics.chunk_count == len(summary.chunk_indexes) > 1

        msgs = list(reader.iter_messages(log_time_order=False))
        assert len(msgs) == 3 * len(rows) + 1
        by_topic: dict[str, list] = {}
        for schema, channel, message in msgs:
            by_topic.setdefault(channel.topic, []).append((schema, message))
        k = rows[:, record.index("k")].astype(np.uint64)
        t_ns = np.rint(rows[:, record.index("t")] * 1e9).astype(np.uint64)
        for topic in ("/master", "/slave", "/loop/timing"):
            got = by_topic[topic]
            assert len(got) == len(rows)
            assert [m.log_time for _, m in got] == t_ns.tolist()
            assert [m.publish_time for _, m in got] == t_ns.tolist()
            assert [m.sequence for _, m in got] == (k & 0xFFFFFFFF).tolist()

        # One payload per topic decoded with struct, from the schema text in the file.
        i = 777
        for side in record.SIDES:
            schema, message = by_topic[f"/{side}"][i]
            text = schema.data.decode()
            assert text.count("\n#") >= len(record.JOINT)  # a comment line per field
            d = unpack(text, message.data)
            assert d["k"] == int(k[i])
            for f in record.JOINT:
                want = [rows[i, record.index(f, side, j, n)] for j in range(n)]
                assert np.array_equal(bits(np.array(d[FOX_NAMES[f]], float)), bits(np.array(want)))
        schema, message = by_topic["/loop/timing"][i]
        d = unpack(schema.data.decode(), message.data)
        assert [d[f] for f in record.HEADER] == [
            int(v) if f != "t" else v
            for f, v in zip(record.HEADER, rows[i, :len(record.HEADER)], strict=True)]


def test_mcap_ros1_decoder_agrees(sample_file):
    mcap_ros1 = pytest.importorskip("mcap_ros1.decoder")
    path, rows, n = sample_file
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[mcap_ros1.DecoderFactory()])
        decoded = {"/master": [], "/slave": [], "/loop/timing": []}
        for _, channel, _, msg in reader.iter_decoded_messages(topics=list(decoded)):
            decoded[channel.topic].append(msg)
    for i in (0, 599, 600, len(rows) - 1):
        for side in record.SIDES:
            msg = decoded[f"/{side}"][i]
            assert msg.k == rows[i, record.index("k")]
            for f in record.JOINT:
                got = np.array(getattr(msg, FOX_NAMES[f]), float)
                want = np.array([rows[i, record.index(f, side, j, n)] for j in range(n)])
                assert np.array_equal(bits(got), bits(want))
        msg = decoded["/loop/timing"][i]
        assert [getattr(msg, f) for f in record.HEADER] == rows[i, :len(record.HEADER)].tolist()


def test_reads_without_summary_or_index(sample_file):
    path, rows, _ = sample_file
    with open(path, "rb") as f:
        # The streaming reader ignores the summary and checks the data-section and chunk CRCs.
        msgs = list(NonSeekingReader(f, validate_crcs=True).iter_messages())
    assert len(msgs) == 3 * len(rows) + 1
    with open(path, "rb") as f:
        kinds = {type(r).__name__ for r in StreamReader(f, validate_crcs=True).records}
    assert {"Header", "Schema", "Channel", "Message", "MessageIndex", "Metadata", "DataEnd",
            "Statistics", "ChunkIndex", "MetadataIndex", "SummaryOffset", "Footer"} <= kinds


def test_event_payload_is_foxglove_log(sample_file):
    path, _, _ = sample_file
    with open(path, "rb") as f:
        reader = make_reader(f)
        (schema, _channel, message), = list(reader.iter_messages(topics=["/events"]))
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    js = json.loads(schema.data)
    body = json.loads(message.data)
    assert js["title"] == "foxglove.Log"
    assert set(js["required"]) == {"timestamp", "level", "message", "name", "file", "line"}
    assert set(body) == set(js["required"])
    assert body["timestamp"] == {"sec": 0, "nsec": 100_000_000}
    assert body["level"] == 2 and [o["const"] for o in js["properties"]["level"]["oneOf"]] == [
        0, 1, 2, 3, 4, 5]
    assert (body["message"], body["name"], body["file"], body["line"]) == (
        "hello", "bilateral", "", 0)
    assert message.log_time == 100_000_000
    assert meta["config"] == {"name": CONFIG["config_name"], "hash": CONFIG["config_hash"],
                              "yaml": CONFIG["config_yaml"]}
    assert meta["run"] == {"driver": "sim"}
    assert meta["summary"] == {"a": "1"}


# ---------------------------------------------------------------------------- chunk bounds


@pytest.mark.parametrize("chunk_seconds,jitter", [(0.25, False), (0.1, True), (0.0015, True)])
@pytest.mark.slow
def test_chunks_bounded_in_time(tmp_path, chunk_seconds, jitter):
    rows = make_rows(1, 5000, seed=3, jitter=jitter)
    events = [(float(t), "info", "e") for t in rows[::397, record.index("t")] + 1e-4]
    path = write_trace(tmp_path / "b.mcap", rows, 1, batch=1234, events=events,
                       chunk_seconds=chunk_seconds)
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    spans = [c.message_end_time - c.message_start_time for c in chunks]
    assert max(spans) <= chunk_seconds * 1e9
    # Bounded, not needlessly small: chunks cover the run with few more than the minimum.
    duration = rows[-1, record.index("t")] - rows[0, record.index("t")]
    assert len(chunks) <= 2 * duration / chunk_seconds + 2 * len(events) + 5
    assert np.array_equal(bits(read_trace(path).rows), bits(rows))


def test_chunks_bounded_in_bytes(tmp_path):
    rows = make_rows(3, 2000, seed=4)
    path = write_trace(tmp_path / "by.mcap", rows, 3, chunk_seconds=100.0, chunk_bytes=50_000)
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) > 10
    assert max(c.uncompressed_size for c in chunks) <= 50_000
    assert np.array_equal(bits(read_trace(path).rows), bits(rows))


# ---------------------------------------------------------------------------- determinism


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_same_bytes_every_run(tmp_path, compression):
    rows = make_rows(2, 4000, seed=5)
    digests = set()
    for run in range(2):
        path = write_trace(tmp_path / f"d{run}.mcap", rows, 2, batch=700,
                           events=[(0.5, "info", "go")], summary={"x": 1.5},
                           metadata={"run": {"driver": "sim"}}, compression=compression)
        digests.add(hashlib.sha256(path.read_bytes()).hexdigest())
    assert len(digests) == 1
    buf = io.BytesIO()
    write_trace(buf, rows, 2, batch=700, events=[(0.5, "info", "go")], summary={"x": 1.5},
                metadata={"run": {"driver": "sim"}}, compression=compression)
    assert hashlib.sha256(buf.getvalue()).hexdigest() in digests


# ---------------------------------------------------------------------------- failures


def test_exception_inside_with_leaves_readable_file(tmp_path):
    rows = make_rows(1, 2500)
    path = tmp_path / "x.mcap"
    with (pytest.raises(RuntimeError, match="plant exploded"),
          TraceWriter(path, n_joints=1, **CONFIG) as w):
        w.write(rows[:1000])
        w.write(rows[1000:])
        raise RuntimeError("plant exploded")
    tr = read_trace(path)
    assert tr.complete
    assert np.array_equal(bits(tr.rows), bits(rows))
    assert tr.events[-1]["level"] == "error" and "plant exploded" in tr.events[-1]["message"]
    with open(path, "rb") as f:
        assert len(list(make_reader(f, validate_crcs=True).iter_messages())) == 3 * 2500 + 1


@settings(max_examples=20, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1), n_joints=st.integers(1, 16), n_rows=st.integers(1, 900),
       batch=st.integers(1, 500), jitter=st.booleans(),
       chunk_seconds=st.sampled_from([0.0005, 0.01, 0.25]),
       compression=st.sampled_from(["zstd", "lz4", "none"]))
def test_the_c_encoder_writes_the_python_references_bytes(tmp_path, seed, n_joints, n_rows,
                                                          batch, jitter, chunk_seconds,
                                                          compression):
    """rt_ext/trace_encode.c against the numpy reference, and chunks compressed on worker
    threads against in line: the same file, byte for byte, for rows over every field's whole
    range (k past 2^32, NaN, negative latencies, 1-16 joints)."""
    rows = make_rows(n_joints, n_rows, seed, jitter=jitter, k0=seed % 2**33)
    kw = dict(chunk_seconds=chunk_seconds, compression=compression, batch=batch,
              events=[(0.0, "info", "start")])
    a = write_trace(tmp_path / f"c{seed}.mcap", rows, n_joints, encoder="c", **kw)
    b = write_trace(tmp_path / f"p{seed}.mcap", rows, n_joints, encoder="python", **kw)
    c = write_trace(tmp_path / f"t{seed}.mcap", rows, n_joints, encoder="c",
                    compress_threads=2, **kw)
    assert a.read_bytes() == b.read_bytes() == c.read_bytes()


@pytest.mark.parametrize("field,side,value,says", [
    ("enc_reg", "slave", 0.5, "slave.enc_reg must hold integers representable as uint32"),
    ("enc_reg", "master", 2.0**32, "master.enc_reg must hold integers representable as uint32"),
    ("state", None, 256, "state must hold integers representable as uint8"),
    ("fault", None, np.nan, "fault must hold integers representable as uint32"),
    ("wake_latency_ns", None, 2.0**63, "wake_latency_ns must hold integers representable as int64"),
    ("overruns", None, -1, "overruns must hold integers representable as uint64"),
    ("t", None, np.inf, "row times t must be finite and >= 0"),
    ("t", None, -1e-9, "row times t must be finite and >= 0"),
    ("t", None, 1e10, "row times t are too large for a nanosecond log_time"),
])
@pytest.mark.parametrize("encoder", ["c", "python"])
def test_both_encoders_refuse_what_the_wire_cannot_carry_alike(tmp_path, encoder, field, side,
                                                                value, says):
    rows = make_rows(1, 20)
    rows[7, record.index(field, side)] = value
    with TraceWriter(tmp_path / "x.mcap", n_joints=1, encoder=encoder, **CONFIG) as w:
        with pytest.raises(ValueError) as e:
            w.write(rows)
        assert str(e.value) == says
        w.write(rows[:7])
    assert len(read_trace(tmp_path / "x.mcap").rows) == 7


def test_rejected_batch_leaves_writer_usable(tmp_path):
    rows = make_rows(1, 100)
    bad = rows.copy()
    bad[55, record.index("enc_reg", "slave", 0, 1)] = 0.5
    path = tmp_path / "bad.mcap"
    with TraceWriter(path, n_joints=1, **CONFIG) as w:
        w.write(rows[:50])
        with pytest.raises(ValueError, match="enc_reg"):
            w.write(bad[50:])
        with pytest.raises(ValueError, match="shape"):
            w.write(rows[:, :-1])
        with pytest.raises(ValueError, match="level"):
            w.log(0.0, "loud", "x")
        w.write(rows[50:])
    assert np.array_equal(bits(read_trace(path).rows), bits(rows))


def test_crash_loses_at_most_the_open_chunk(tmp_path):
    """A process killed mid-run leaves a file without summary; what reached disk reads back."""
    rows = make_rows(1, 3000)
    path = tmp_path / "crash.mcap"
    w = TraceWriter(path, n_joints=1, **CONFIG, chunk_seconds=0.25)
    w.write(rows[:2000])
    w.write(rows[2000:2100])
    snapshot = path.read_bytes()  # what the OS holds now; the writer is never closed
    w.close()
    crashed = tmp_path / "crashed.mcap"
    for cut in (len(snapshot), len(snapshot) - 7):  # also a record cut in half
        crashed.write_bytes(snapshot[:cut])
        tr = read_trace(crashed)
        assert not tr.complete
        n = len(tr.rows)
        assert np.array_equal(bits(tr.rows), bits(rows[:n]))
        lost = rows[2099, record.index("t")] - (tr.rows[-1, record.index("t")] if n else 0)
        assert lost <= 0.25 + 1e-3 + (0.25 if cut < len(snapshot) else 0)
        assert tr.config_yaml == CONFIG["config_yaml"]


def test_reads_same_messages_written_by_mcap_writer(tmp_path, sample_file):
    """The reader relies on the MCAP container, not on TraceWriter's record layout.

    mcap's own Writer puts schemas and channels inside chunks and, with a small chunk size,
    splits periods across chunks; the rows must come back the same.
    """
    from mcap.writer import CompressionType, Writer

    path, rows, _ = sample_file
    out = tmp_path / "remux.mcap"
    with open(path, "rb") as f, open(out, "wb") as g:
        reader = make_reader(f)
        w = Writer(g, chunk_size=1000, compression=CompressionType.LZ4)
        w.start()
        ids: dict[int, int] = {}
        schemas: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.id not in ids:
                if schema.id not in schemas:
                    schemas[schema.id] = w.register_schema(schema.name, schema.encoding,
                                                           schema.data)
                ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                     schemas[schema.id])
            w.add_message(ids[channel.id], message.log_time, message.data,
                          message.publish_time, message.sequence)
        for m in reader.iter_metadata():
            w.add_metadata(m.name, m.metadata)
        w.finish()
    tr = read_trace(out)
    assert np.array_equal(bits(tr.rows), bits(rows))
    assert [e["message"] for e in tr.events] == ["hello"]
    assert tr.summary == {"a": 1} and tr.metadata == {"run": {"driver": "sim"}}
