"""Issue 15: the live view (`bilateral run --live`), with a client the project did not write.

The client is the ``websockets`` library speaking the Foxglove WebSocket protocol
(tests/foxglove_client.py); its ros1 payloads are decoded by ``mcap-ros1-support``'s decoder
from the schema the server advertised, and compared with the trace of the same run, sample by
sample.  This VM is loaded and pauses 1-30 ms each second: counts and values decide, never
timing.
"""

from __future__ import annotations

import json
import os
import socket
import threading
import time

import numpy as np
import pytest
from cli_runner import one_line, run_cli
from foxglove_client import FoxgloveClient
from mcap.reader import make_reader
from mcap.records import Schema
from mcap_ros1.decoder import DecoderFactory

from bilateral import _rt, config, record
from bilateral.live import LiveOptions
from bilateral.live.control import ESTOP_SERVICE, STATUS_BURST, STATUS_RATE, TOKEN_PARAMETER
from bilateral.live.decimate import Decimator, bin_periods
from bilateral.rt import control_client
from bilateral.rt.supervisor import RunOptions, Supervisor
from bilateral.trace import read_trace
from bilateral.trace.format import HEADER_FIELDS, JOINT_FIELDS

LOOPBACK = "127.0.0.1"


def col(rows, f, side=None, j=0):
    return rows[:, record.index(f, side, j)]


# ---- decimation, against a construction of its own ------------------------------------------

def envelope_by_hand(rows: np.ndarray, n: int) -> list[np.ndarray]:
    """Per bin of n periods, by a loop: the column minimum and maximum (NaN skipped), the bit
    words OR-ed."""
    out = []
    k = rows[:, record.index("k")].astype(int)
    for b in sorted(set(k // n)):
        sel = rows[k // n == b]
        lo, hi = [], []
        for c in range(rows.shape[1]):
            v = sel[:, c]
            name = record.HEADER[c] if c < len(record.HEADER) else ""
            if name in ("fault", "lost"):
                w = 0
                for x in v:
                    w |= int(x)
                lo.append(w)
                hi.append(w)
            else:
                f = v[~np.isnan(v)]
                lo.append(f.min() if len(f) else np.nan)
                hi.append(f.max() if len(f) else np.nan)
        out += [np.array(lo), np.array(hi)]
    return out


@pytest.mark.parametrize("n", [1, 2, 5])
def test_decimation_is_the_envelope_of_each_bin_whatever_the_batches(n):
    rng = np.random.default_rng(n)
    m = 203
    rows = rng.normal(size=(m, record.stride(1)))
    rows[:, record.index("k")] = np.arange(m)
    rows[:, record.index("t")] = np.arange(m) * 1e-3
    rows[:, record.index("fault")] = 0
    rows[57, record.index("fault")] = _rt.FAULT_ESTOP       # a one-period fault
    rows[:, record.index("lost")] = rng.integers(0, 4, m)
    rows[:, record.index("q", "master")] = np.nan            # hardware: no true state
    rows[100, record.index("compute_ns")] = 1e9              # a one-period spike
    d = Decimator(n)
    cuts = np.sort(rng.choice(np.arange(1, m), 20, replace=False))
    got = [d.push(part) for part in np.split(rows, cuts)]
    got.append(d.flush() if n > 1 else rows[:0])
    out = np.concatenate([g for g in got if g.size])
    if n == 1:
        np.testing.assert_array_equal(out, rows)
        return
    want = np.array(envelope_by_hand(rows, n))
    np.testing.assert_array_equal(out, want)
    spike = int(np.argmax(out[:, record.index("compute_ns")]))
    assert out[spike, record.index("compute_ns")] == 1e9
    faulted = out[:, record.index("fault")] != 0
    assert faulted.sum() == 2     # both rows of the one bin that held it


def test_a_session_restart_or_a_gap_never_merges_bins():
    """The drive emulator's next session starts again at k = 0: the old session's partial bin
    goes out alone, then binning starts afresh; a gap in k (ring drops) only delays a bin."""
    n = 5
    old = np.zeros((4, record.stride(1)))
    old[:, record.index("k")] = np.arange(4)
    old[:, record.index("q", "master")] = 100.0
    new = np.zeros((10, record.stride(1)))
    new[:, record.index("k")] = np.arange(10)
    d = Decimator(n)
    out = np.concatenate([d.push(old), d.push(new)])
    k, q = out[:, record.index("k")], out[:, record.index("q", "master")]
    assert k.tolist() == [0, 3, 0, 4, 5, 9]
    assert q.tolist() == [100, 100, 0, 0, 0, 0]
    gap = np.zeros((6, record.stride(1)))
    gap[:, record.index("k")] = [10, 11, 12, 16, 17, 19]      # 13-15 and 18 never came
    d = Decimator(n)
    out = d.push(gap)
    assert out[:, record.index("k")].tolist() == [10, 12, 16, 19]


def test_only_loopback_counts_as_this_machine():
    from bilateral.live.address import is_loopback, parse

    assert all(map(is_loopback, ("127.0.0.1", "127.3.4.5", "::1", "localhost")))
    assert not any(map(is_loopback, ("0.0.0.0", "::", "192.168.1.2", "rig.local",
                                     "::ffff:10.0.0.1")))
    assert parse("8765") == ("127.0.0.1", 8765)
    assert parse("[::1]:9000") == ("::1", 9000)
    assert parse("0.0.0.0:0") == ("0.0.0.0", 0)


def test_bin_size_keeps_to_the_rate():
    assert bin_periods(1e-3, 200) == 10        # 2 rows / 10 ms = 200 /s
    assert bin_periods(3e-3, 200) == 4         # 2 / 12 ms = 167 /s (3 would be 222 /s)
    assert bin_periods(3e-3, 1000) == 1        # the loop is slower than the rate: every sample
    for T, rate in ((1e-4, 137.0), (2.5e-3, 399.0), (1e-3, 999.0)):
        n = bin_periods(T, rate)
        assert 2 / (n * T) <= rate * (1 + 1e-9) and (n == 2 or 2 / ((n - 1) * T) > rate)


# ---- the server alone ---------------------------------------------------------------------------

def test_the_sdk_takes_the_protocol_by_its_current_name_and_refuses_the_old_one_alone():
    """foxglove-sdk speaks foxglove.sdk.v1, the new name of foxglove.websocket.v1: a client
    offering both gets it; one offering only the old name is refused in the handshake (if a
    later SDK accepts it again, this says so)."""
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    from bilateral.live.server import LiveStream

    cfg = config.load("paper-experiment", [])
    live = LiveStream(cfg, LOOPBACK, 0, name="t")
    try:
        with FoxgloveClient(live.url) as c:
            assert c.subprotocol == "foxglove.sdk.v1"
            assert c.pump(lambda: len(c.channels) == 4, 10)
        with pytest.raises(InvalidStatus) as e, \
                connect(live.url, subprotocols=["foxglove.websocket.v1"], open_timeout=10):
            pass
        assert e.value.response.status_code == 400
    finally:
        live.close()


def test_close_does_not_wait_on_a_connection_that_never_shakes_hands():
    """A TCP connection to the live port that never sends its WebSocket handshake (a port
    scan, `nc`) keeps the SDK's stop waiting: close gives up after its timeout and says so,
    so `bilateral run` ends; with the connection gone the server stops at once."""
    from urllib.parse import urlparse

    from bilateral.live.server import LiveStream

    cfg = config.load("paper-experiment", [])
    live = LiveStream(cfg, LOOPBACK, 0, name="t")
    u = urlparse(live.url)
    idle = socket.create_connection((u.hostname, u.port))
    try:
        t0 = time.monotonic()
        assert live.close(timeout=0.5) is False
        assert time.monotonic() - t0 < 30   # it returns: before, it waited for the client
    finally:
        idle.close()
    live = LiveStream(cfg, LOOPBACK, 0, name="t")
    assert live.close() is True


def test_events_and_rows_reach_a_client_as_the_trace_encodes_them():
    """The server alone, fed by hand: an event's JSON is the trace's foxglove.Log, and rows go
    out only to subscribers (nothing is encoded for no one)."""
    from bilateral.live.server import LiveStream
    from bilateral.trace.encoding import log_payload

    cfg = config.load("paper-experiment", ["live.rate=1000"])
    live = LiveStream(cfg, LOOPBACK, 0, name="t")
    try:
        rows = np.zeros((5, record.stride(1)))
        rows[:, record.index("k")] = np.arange(5)
        rows[:, record.index("t")] = np.arange(5) * cfg.period
        live.rows(rows)                       # no client yet: nothing is published
        assert live.published == 0
        with FoxgloveClient(live.url) as c:
            subs = c.subscribe()
            deadline = time.monotonic() + 10     # until the subscriptions reach the server
            while not all(ch.has_sinks() for ch in live.channels.values()):
                assert time.monotonic() < deadline
                time.sleep(0.01)
            live.event(1.5, "warning", "e-stop engaged")
            live.rows(rows)
            assert c.pump(lambda: len(c.messages) >= 1 + 3 * 5, 10)
        assert live.published == 5
        ev = [m for m in c.messages if m.subscription == subs["/events"]]
        assert len(ev) == 1 and ev[0].log_time == 1_500_000_000
        assert ev[0].payload == log_payload(1_500_000_000, "warning", "e-stop engaged")
        assert json.loads(ev[0].payload)["level"] == 3      # foxglove.LogLevel WARNING
    finally:
        live.close()


# ---- a run with the live view -----------------------------------------------------------------

def live_run(tmp_path, hook, sets=(), duration=3.0, live: LiveOptions | None = None):
    cfg = config.load("paper-experiment", ["rt.lock_memory=false", *sets])
    opts = RunOptions(out=tmp_path / "rt.mcap", duration=duration, status=False,
                      socket_path=str(tmp_path / "ctl.sock"), on_running=hook,
                      live=live or LiveOptions(LOOPBACK, 0))
    logs: list[str] = []
    sup = Supervisor(cfg, opts, log=logs.append)
    code = sup.run()
    return sup, code, read_trace(opts.out), cfg, logs


def decoders(client: FoxgloveClient) -> dict[int, object]:
    """Subscription id -> mcap-ros1-support's decoder, built from what the server advertised."""
    f = DecoderFactory()
    out = {}
    for sid, cid in client.subscriptions.items():
        c = client.channels[cid]
        if c["encoding"] == "ros1":
            out[sid] = f.decoder_for("ros1", Schema(id=cid, name=c["schemaName"],
                                                    encoding=c["schemaEncoding"],
                                                    data=c["schema"].encode()))
    return out


@pytest.mark.realtime
@pytest.mark.slow
@pytest.mark.parametrize("rate", [200.0, 1000.0])
def test_the_live_stream_is_the_trace_at_the_same_k_within_the_decimation(tmp_path, rate):
    seen: dict = {}

    def hook(sup):
        with FoxgloveClient(sup.live.url) as c:
            subs = c.subscribe()
            c.pump(lambda: len(c.messages) >= 600, 20)
            seen.update(client=c, subs=subs)

    _sup, code, t, cfg, _ = live_run(tmp_path, hook, sets=[f"live.rate={rate:g}"])
    assert code == 0
    c, subs = seen["client"], seen["subs"]
    assert c.subprotocol == "foxglove.sdk.v1"
    assert c.server_info["name"] == "bilateral run paper-experiment"
    assert c.server_info["capabilities"] == [] and not c.services   # no control unless asked

    # the advertised channels are the trace's, schema text and all
    with open(tmp_path / "rt.mcap", "rb") as f:
        summ = make_reader(f).get_summary()
    trace_ch = {ch.topic: (ch.message_encoding, summ.schemas[ch.schema_id])
                for ch in summ.channels.values()}
    assert set(subs) == set(trace_ch) == {"/master", "/slave", "/loop/timing", "/events"}
    for topic in subs:
        adv = c.topic_channel(topic)
        enc, sch = trace_ch[topic]
        assert (adv["encoding"], adv["schemaName"], adv["schemaEncoding"]) == \
            (enc, sch.name, sch.encoding)
        if enc == "ros1":
            assert adv["schema"].encode() == sch.data

    n = bin_periods(cfg.period, rate)
    assert n == (4 if rate == 200 else 1)
    rows = t.rows
    k_all = col(rows, "k").astype(int)
    dec = decoders(c)
    by_topic = {topic: [(m.log_time, dec[sid](m.payload)) for m in c.messages
                        if m.subscription == sid]
                for topic, sid in subs.items() if sid in dec}
    checked = 0
    for topic, side, fields in (("/loop/timing", None, HEADER_FIELDS),
                                ("/master", "master", JOINT_FIELDS),
                                ("/slave", "slave", JOINT_FIELDS)):
        msgs = by_topic[topic]
        assert len(msgs) >= 150, (topic, len(msgs))
        ks = [int(m.k) for _, m in msgs]
        # a reading client loses nothing: lo, hi, lo, hi ... back to back
        if n == 1:
            assert ks == list(range(ks[0], ks[0] + len(ks)))
        else:
            first = 0 if ks[0] % n == 0 else 1
            pairs = ks[first:first + 2 * ((len(ks) - first) // 2)]
            assert pairs[0::2] == list(range(pairs[0], pairs[0] + n * len(pairs[0::2]), n))
            assert all(hi == lo + n - 1 for lo, hi in zip(pairs[0::2], pairs[1::2], strict=True))
        for log_time, m in msgs:
            k = int(m.k)
            if n == 1:
                lo_k, hi_k, is_lo = k, k, True
            else:
                is_lo = k % n == 0
                lo_k, hi_k = (k, k + n - 1) if is_lo else (k - n + 1, k)
            sel = rows[(k_all >= lo_k) & (k_all <= hi_k)]
            assert len(sel) == hi_k - lo_k + 1
            assert log_time == round(col(sel, "t")[0 if is_lo else -1] * 1e9)
            for f, (name, _typ, _) in fields.items():
                vals = col(sel, f, side) if side else col(sel, f)
                got = getattr(m, name)
                got = got[0] if side else got
                if f in ("fault", "lost"):
                    want = int(np.bitwise_or.reduce(vals.astype(np.int64)))
                else:
                    want = np.nanmin(vals) if is_lo else np.nanmax(vals)
                assert got == want or (np.isnan(want) and np.isnan(got)), (topic, k, f)
            checked += 1
    assert checked >= 450

    # the shipped layout's every message path resolves to a number in a live message
    from test_foxglove_layout import is_number, parse_path, resolve

    from bilateral.foxglove import load_layout, message_paths

    paths = message_paths(load_layout())
    assert len([p for p in paths if p != "/events"]) >= 10
    for path in paths:
        topic, steps = parse_path(path)
        if topic == "/events":
            continue      # the Log panel takes the topic whole; no event may have come yet
        value = resolve(by_topic[topic][0][1], steps)
        assert is_number(value), (path, value)


@pytest.mark.realtime
@pytest.mark.slow
def test_gains_go_through_the_gate_and_the_estop_service_stops_the_rig(tmp_path):
    seen: dict = {}
    flood_stop = threading.Event()

    def flood(url):
        # a hostile local client: sets by the hundred, junk, a huge request
        with FoxgloveClient(url) as h:
            h.ws.send("not json")
            h.ws.send(json.dumps({"op": "setParameters", "parameters": [
                {"name": "controller.kp", "value": "x" * 100_000}]}))
            while not flood_stop.is_set():
                h.set_parameters({"controller.kp": 1e6, "controller.kv": -1})
                h.pump(timeout=0.01)

    def hook(sup):
        try:
            with FoxgloveClient(sup.live.url) as c:
                c.subscribe("/events")
                assert c.server_info["capabilities"] >= ["parameters", "services"] or \
                    {"parameters", "services"} <= set(c.server_info["capabilities"])
                c.get_parameters([], "g0")
                c.pump(lambda: c.ops("parameterValues"), 10)
                seen["initial"] = c.ops("parameterValues")[0]
                # an unstable kp: refused by the gate, exactly as `ctl set` refuses it
                c.set_parameters({"controller.kp": 1000.0}, "r1")
                c.pump(lambda: any(s["level"] == 2 for s in c.ops("status")), 60)
                seen["refusal"] = next(s for s in c.ops("status") if s["level"] == 2)
                seen["ctl"] = control_client.request(
                    sup.opts.socket_path, {"cmd": "set", "key": "controller.kp",
                                           "value": "1000.0"}, 60)
                # a stable one is applied
                new_kp = round(sup.cfg.controller.kp * 1.1, 6)
                seen["new_kp"] = new_kp
                c.set_parameters({"controller.kp": new_kp}, "r2")
                c.pump(lambda: any(s["level"] == 0 and s["message"].startswith("set controller.kp=")
                                   for s in c.ops("status")), 60)
                seen["applied_kp"] = sup.cfg.controller.kp
                c.pump(lambda: any(p["parameters"][0]["value"] == new_kp
                                   for p in c.ops("parameterValues")), 10)
                # the e-stop, while another client floods
                fl = threading.Thread(target=flood, args=(sup.live.url,), daemon=True)
                fl.start()
                time.sleep(0.5)
                c.call_service(ESTOP_SERVICE, b'{"engage": true}', 7)
                deadline = time.monotonic() + 2.0    # the bound `ctl estop`'s tests use
                while time.monotonic() < deadline and \
                        not sup.status()["fault_active"] & _rt.FAULT_ESTOP:
                    time.sleep(0.003)
                seen["estop_active"] = bool(sup.status()["fault_active"] & _rt.FAULT_ESTOP)
                c.pump(lambda: 7 in c.responses, 10)
                seen["response"] = json.loads(c.responses[7])
                # the loop's fault event and the e-stop's own come in either order
                c.pump(lambda: any("e-stop engaged" in json.loads(m.payload)["message"]
                                   for m in c.messages), 10)
                seen["events"] = [json.loads(m.payload)["message"] for m in c.messages]
                flood_stop.set()
                fl.join(10)
        finally:
            flood_stop.set()
            sup.request_stop()

    sup, code, t, cfg, _logs = live_run(
        tmp_path, hook, duration=0,
        live=LiveOptions(LOOPBACK, 0, control=True))
    assert seen["initial"]["parameters"] == [
        {"name": k, "type": "float64", "value": getattr(cfg.controller, k.split(".")[1])}
        for k in ("controller.kp", "controller.kv", "controller.kd", "controller.pe")]
    ctl = seen["ctl"]
    assert ctl["ok"] is False and ctl["reason"] == "refused"
    assert seen["refusal"]["message"] == ctl["error"]
    assert seen["applied_kp"] == seen["new_kp"]
    assert any(e["message"].startswith(f"set controller.kp={seen['new_kp']:g}")
               for e in t.events)
    assert seen["estop_active"]
    assert seen["response"] == {"ok": True, "engaged": True, "latched": False}
    assert any("e-stop engaged" in m for m in seen["events"])
    rows = t.rows
    fault = col(rows, "fault").astype(int)
    k = int(np.argmax(fault & _rt.FAULT_ESTOP != 0))
    assert fault[k] & _rt.FAULT_ESTOP
    for side in record.SIDES:
        assert (col(rows[k:], "command", side) == 0).all()
    # the flood's unstable gains never got in
    assert sup.cfg.controller.kp == seen["new_kp"]
    assert code == 1   # ended in the latched e-stop fault


@pytest.mark.realtime
@pytest.mark.slow
def test_with_a_token_only_the_connection_that_gave_it_changes_gains(tmp_path):
    token = "0123456789abcdef-token"
    seen: dict = {}

    def hook(sup):
        try:
            with FoxgloveClient(sup.live.url) as a, FoxgloveClient(sup.live.url) as b:
                kp0 = sup.cfg.controller.kp
                a.set_parameters({"controller.kp": kp0 * 1.05})
                a.pump(lambda: a.ops("status"), 10)
                seen["no_token"] = a.ops("status")[-1]["message"]
                a.set_parameters({TOKEN_PARAMETER: "wrong-token-wrong-token"})
                a.pump(lambda: len(a.ops("status")) >= 2, 10)
                seen["wrong"] = a.ops("status")[-1]["message"]
                b.set_parameters({TOKEN_PARAMETER: token})
                b.set_parameters({"controller.kp": round(kp0 * 1.05, 6)})
                # statuses go to every client: b waits for its own acceptance
                b.pump(lambda: any(s["level"] == 0 and s["message"].startswith("set controller.kp=")
                                   for s in b.ops("status")), 60)
                seen["kp"], seen["want"] = sup.cfg.controller.kp, round(kp0 * 1.05, 6)
                # a's connection still has no right to change gains
                a.set_parameters({"controller.kp": kp0})
                a.pump(lambda: len(a.ops("status")) >= 4, 10)
                seen["a_again"] = [s["message"] for s in a.ops("status")]
                seen["kp_after"] = sup.cfg.controller.kp
                # a flood from a: one request over the size limit, then 300 with a wrong token
                # and unknown names; b stays connected and hears a bounded number of statuses
                n_before = len(b.ops("status"))
                t0 = time.monotonic()
                a.set_parameters({f"p{i}": 1.0 for i in range(1000)})
                for i in range(300):
                    a.set_parameters({TOKEN_PARAMETER: f"guess-{i:020d}",
                                      **{f"x{j}": 1.0 for j in range(7)}})
                a.pump(timeout=1.0)
                b.pump(timeout=1.0)
                seen["flood_statuses"] = len(b.ops("status")) - n_before
                seen["flood_s"] = time.monotonic() - t0
                seen["b_open"] = not b.closed
                # engaging the e-stop takes no token; releasing does
                a.call_service(ESTOP_SERVICE, b'{"engage": true}', 1)
                a.call_service(ESTOP_SERVICE, b'{"engage": false}', 2)
                a.pump(lambda: 1 in a.responses and a.ops("serviceCallFailure"), 10)
                seen["a_engage"] = json.loads(a.responses[1])
                seen["a_release"] = a.ops("serviceCallFailure")[0]
                # the loop takes its mailbox once a period: wait for it (the ctl tests' bound)
                deadline = time.monotonic() + 2.0
                while time.monotonic() < deadline and \
                        not sup.status()["fault_active"] & _rt.FAULT_ESTOP:
                    time.sleep(0.003)
                seen["active_after_a"] = bool(sup.status()["fault_active"] & _rt.FAULT_ESTOP)
                b.call_service(ESTOP_SERVICE, b'{"engage": false}', 3)
                b.pump(lambda: 3 in b.responses, 10)
                seen["b_release"] = json.loads(b.responses[3])
        finally:
            sup.request_stop()

    _sup, code, t, _cfg, _ = live_run(
        tmp_path, hook, duration=0, live=LiveOptions(LOOPBACK, 0, control=True, token=token))
    assert "has not given the live control token" in seen["no_token"]
    assert seen["wrong"] == "refused: auth.token: wrong token"
    assert seen["kp"] == seen["want"]
    assert any("has not given the live control token" in m for m in seen["a_again"][2:])
    assert seen["kp_after"] == seen["want"]
    assert seen["b_open"]
    # the rate limit: its burst plus its rate over the flood's own (measured) length
    assert seen["flood_statuses"] <= STATUS_BURST + STATUS_RATE * seen["flood_s"] + 2, seen
    wrong = [e for e in t.events if "wrong control token" in e["message"]]
    assert len(wrong) == 1         # once for the connection, not once a guess
    assert seen["a_engage"] == {"ok": True, "engaged": True, "latched": False}
    assert seen["a_release"]["callId"] == 2
    assert "takes the live control token" in seen["a_release"]["message"]
    assert seen["active_after_a"]
    assert seen["b_release"]["engaged"] is False
    assert code == 1    # the e-stop's fault stays latched after the release


@pytest.mark.realtime
@pytest.mark.slow
def test_a_stuck_client_loses_its_own_messages_and_nothing_else(tmp_path):
    """Two 10 s runs at 1 kHz with 3 joints, every sample live: one with no client, one with a
    client that subscribes and never reads.  Both keep every period, drop nothing from the ring
    and never lose the heartbeat (a drain held by the client would); the stuck client got
    fewer messages than were published.  The overruns of both are printed (bench/bench_live.py
    measures them against their noise): timing never decides a test here."""
    # six joints: about 14 MB of messages in the 10 s at full rate, so even the fraction a
    # loaded machine's budget lets out (the view skips what it has no time for) is more than
    # the server's socket buffer (4 MB here) can hold for a client that reads nothing
    sets = ["period=0.001", "joints=6", "live.rate=1000", "live.backlog=64"]
    (tmp_path / "a").mkdir()
    base = live_run(tmp_path / "a", lambda s: None, sets=sets, duration=10.0)
    seen: dict = {}

    def hook(sup):
        c = FoxgloveClient(sup.live.url, max_queue=4, rcvbuf=4096)
        c.subscribe()
        seen["client"] = c       # never read again until the run is over

    (tmp_path / "b").mkdir()
    stuck = live_run(tmp_path / "b", hook, sets=sets, duration=10.0)
    c = seen["client"]
    c.pump(timeout=2.0)
    got = len(c.messages)
    c.close()
    for _sup, code, t, _cfg, _ in (base, stuck):
        assert code == 0
        assert t.summary["loop"]["ring_drops"] == 0
        assert not t.summary["loop"]["fault"]
        np.testing.assert_array_equal(col(t.rows, "k"), np.arange(len(t.rows)))
    assert len(base[2].rows) == len(stuck[2].rows)
    published = stuck[0].live_published     # per topic
    assert got < published, (got, published)
    print(f"overruns without a client {base[2].summary['loop']['overruns']}, with a stuck one "
          f"{stuck[2].summary['loop']['overruns']}; the stuck client got {got} of {published}")


# ---- refusals before anything is opened ---------------------------------------------------------

def test_control_off_loopback_needs_a_token_and_nothing_is_opened(tmp_path):
    out = tmp_path / "r.mcap"
    p = run_cli("run", "--live", "0.0.0.0:0", "--live-control", "--out", out,
                "--socket", tmp_path / "s", check_rc=2, check_one_line=True)
    assert "no authentication" in p.stderr and "--live-control-token" in p.stderr
    assert not out.exists() and not (tmp_path / "s").exists()


@pytest.mark.parametrize("args,says", [
    (["--live-control"], "--live-control:1: live-control: needs --live"),
    (["--live", "nine"], "expected [HOST:]PORT"),
    (["--live", "70000"], "expected [HOST:]PORT"),
    (["--live", "::1:8765"], "expected [HOST:]PORT"),
    (["--live", "0", "--live-control", "--live-control-token", "short"],
     "16 printable characters to 1024 bytes"),
    (["--live", "0", "--live-control-token", "0123456789abcdef0"], "is for --live-control"),
])
def test_bad_live_options_are_one_line_and_exit_2(tmp_path, args, says):
    out = tmp_path / "r.mcap"
    p = run_cli("run", *args, "--out", out, "--socket", tmp_path / "s", check_rc=2,
                check_one_line=True)
    assert says in p.stderr
    assert not out.exists()


def test_a_token_file_others_can_read_is_refused(tmp_path):
    f = tmp_path / "token"
    f.write_text("0123456789abcdef0123\n")
    os.chmod(f, 0o644)
    p = run_cli("run", "--live", "0", "--live-control", "--live-control-token", f"@{f}",
                "--out", tmp_path / "r.mcap", check_rc=2, check_one_line=True)
    assert "readable by others" in one_line(p.stderr)


def test_a_live_port_in_use_refuses_the_run_before_the_bus(tmp_path):
    with socket.socket() as s:
        s.bind((LOOPBACK, 0))
        s.listen()
        port = s.getsockname()[1]
        out = tmp_path / "r.mcap"
        p = run_cli("run", "--live", f"{port}", "--out", out, "--socket", tmp_path / "s",
                    check_rc=4, check_one_line=True)
    assert "in use" in p.stderr
    assert not out.exists()


def test_events_from_other_threads_are_bounded_and_the_drops_counted():
    from bilateral.rt import drain

    ev = drain.Events()
    for i in range(drain.MAX_QUEUED_EVENTS + 7):
        ev.put("warning", f"e{i}")
    assert ev.q.qsize() == drain.MAX_QUEUED_EVENTS
    assert ev.dropped == 7
    assert ev.q.get_nowait() == ("warning", "e0")      # the oldest are kept, in order
