"""Issue 15: `bilateral hil --live`, the drive side's live view, with the Foxglove client the
project did not write (tests/foxglove_client.py).  What the drives saw at cycle k is checked
against what the controller's trace says it read at period k: the encoder register and the
force sensor go over the bus, so the two sides must agree on them sample for sample."""

from __future__ import annotations

import socket
import subprocess
import time
import uuid

import numpy as np
import pytest
from cli_runner import PY
from foxglove_client import FoxgloveClient
from hil_process import RIG, bilateral_bus_unavailable
from mcap.records import Schema
from mcap_ros1.decoder import DecoderFactory
from test_ethercat import needs_veth

from bilateral import _rt, config, record, sim
from bilateral.live.decimate import bin_periods

LOOPBACK = "127.0.0.1"
BUS_WHY = bilateral_bus_unavailable()


def free_port() -> int:
    with socket.socket() as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


def decoded(c: FoxgloveClient, topic: str) -> list:
    sid = next(s for s, cid in c.subscriptions.items() if c.channels[cid]["topic"] == topic)
    ch = c.channels[c.subscriptions[sid]]
    dec = DecoderFactory().decoder_for("ros1", Schema(
        id=ch["id"], name=ch["schemaName"], encoding=ch["schemaEncoding"],
        data=ch["schema"].encode()))
    return [dec(m.payload) for m in c.messages if m.subscription == sid]


def check_against_trace(msgs: list, rows: np.ndarray, side: str, n: int) -> int:
    """Each live message of the drive side against the controller's rows at its k: the
    encoder register and force reading the controller used are the envelope of the drive's
    over the bin (exactly the value when n = 1).  Returns how many were checked."""
    k_all = rows[:, record.index("k")].astype(int)
    checked = 0
    for m in msgs:
        k = int(m.k)
        lo_k, hi_k, is_lo = (k, k, True) if n == 1 else (
            (k, k + n - 1, True) if k % n == 0 else (k - n + 1, k, False))
        sel = rows[(k_all >= lo_k) & (k_all <= hi_k)]
        if len(sel) != hi_k - lo_k + 1:
            continue    # the run's last periods: the controller stopped before the drives
        for f, name in (("enc_reg", "encoder_count"), ("f_meas", "measured_force")):
            vals = sel[:, record.index(f, side)]
            want = vals.min() if is_lo else vals.max()
            assert getattr(m, name)[0] == want, (side, k, f, getattr(m, name)[0], want)
        # the controller's own fields are not the drive's to know
        assert np.isnan(m.position_measured[0]) and np.isnan(m.controller_output[0])
        checked += 1
    return checked


@pytest.mark.bus
@pytest.mark.slow
@pytest.mark.skipif(bool(BUS_WHY), reason=BUS_WHY or "")
def test_hil_live_over_can_shows_what_the_drives_saw():
    channel = f"l{uuid.uuid4().hex[:8]}"
    port = free_port()
    # lock-step: a real-time run over the bus may use a late TPDO's reading a period later,
    # and then the sides differ by design; in lock-step every period waits for its TPDO
    emu = subprocess.Popen(PY + ["hil", RIG, "--interface", "bilateral", "--channel", channel,
                                 "--lockstep", "--live", str(port),
                                 "--set", "live.backlog=65536"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        with connect_when_up(emu, port) as client:
            subs = client.subscribe()
            assert set(subs) == {"/master", "/slave"}     # no loop timing on the drive side
            cfg = config.load(RIG, ["can.interface=bilateral", f"can.channel={channel}",
                                    "duration=2"])
            rows = sim.run(cfg, "c")
            client.pump(lambda: len(client.messages) >= 2 * 2 * len(rows) // 10 - 4, 20)
    finally:
        emu.terminate()
        err = emu.communicate(timeout=10)[1]
    assert "Traceback" not in err, err
    assert f"live ws://{LOOPBACK}:{port}" in err
    n = bin_periods(cfg.period, cfg.live.rate)
    assert n == 10
    total = 0
    for topic, side in (("/master", "master"), ("/slave", "slave")):
        msgs = decoded(client, topic)
        total += check_against_trace(msgs, rows, side, n)
    assert total >= 2 * 2 * (len(rows) // 10 - 2), total


def connect_when_up(proc: subprocess.Popen, port: int) -> FoxgloveClient:
    """A client of the emulator's live view, once its port answers."""
    deadline = time.monotonic() + 30
    while True:
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        assert time.monotonic() < deadline, "the emulator's live view did not come up"
        try:
            return FoxgloveClient(f"ws://{LOOPBACK}:{port}")
        except OSError:
            time.sleep(0.1)


@needs_veth
@pytest.mark.bus
@pytest.mark.slow
def test_hil_live_over_ethercat_is_the_frame_threads_plant_sample_by_sample(veth):
    """`bilateral hil --bus ethercat --live` in its own process on a veth pair, lock-step, every
    cycle live (live.rate above the loop's rate): the C frame thread's samples, through the
    live view, against the controller's run in this process."""
    if not hasattr(_rt, "EcatSlaves"):
        pytest.skip("the EtherCAT emulator (_rt.EcatSlaves) is not built in this tree")
    ours, theirs = veth
    rig = RIG.replace("rig.yaml", "rig-ecat.yaml")
    port = free_port()
    emu = subprocess.Popen(PY + ["hil", "--bus", "ethercat", rig, "--interface", theirs,
                                 "--lockstep", "--live", str(port), "--set", "live.rate=2000",
                                 "--set", "live.backlog=65536"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        with connect_when_up(emu, port) as c:
            assert set(c.subscribe()) == {"/master", "/slave"}
            cfg = config.load(rig, ["duration=3", f"ethercat.interface={ours}",
                                    "live.rate=2000"])
            rows = sim.run(cfg, "c")
            c.pump(lambda: len(c.messages) >= 2 * len(rows), 20)
    finally:
        emu.terminate()
        err = emu.communicate(timeout=10)[1]
    assert "Traceback" not in err, err
    assert f"live ws://{LOOPBACK}:{port}" in err
    assert bin_periods(cfg.period, cfg.live.rate) == 1
    total = 0
    for topic, side in (("/master", "master"), ("/slave", "slave")):
        msgs = decoded(c, topic)
        assert [int(m.k) for m in msgs][:len(rows)] == list(range(len(rows)))
        total += check_against_trace(msgs, rows, side, 1)
    assert total >= 2 * (len(rows) - 5)


def test_hil_live_on_a_port_in_use_is_refused_before_the_bus():
    """A port in use: exit 4 (busy) and one line, no traceback.  (That the port is bound before
    the bus is opened is the order in can_cli.main; this does not observe the bus.)"""
    channel = f"l{uuid.uuid4().hex[:8]}"
    with socket.socket() as s:
        s.bind((LOOPBACK, 0))
        s.listen()
        port = s.getsockname()[1]
        p = subprocess.run(PY + ["hil", RIG, "--interface", "bilateral", "--channel", channel,
                                 "--live", str(port)], capture_output=True, text=True,
                           timeout=60)
    assert p.returncode == 4, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "in use" in lines[0] and "Traceback" not in p.stderr
