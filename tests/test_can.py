"""The loop over CAN: controller (C loop, can driver) and the drive emulator in separate
processes on the virtual bus, and the same suite on SocketCAN where a vcan exists."""

import os
import socket
import subprocess
import time
import uuid

import host_pauses
import numpy as np
import pytest
from cli_runner import PY
from hil_process import HilProcess

from bilateral import _rt, bus, config, record, sim
from bilateral.trace import read_trace

pytestmark = pytest.mark.bus

RIG = os.path.join(os.path.dirname(__file__), "..", "hil", "rig.yaml")


def _socketcan_available():
    if not hasattr(socket, "AF_CAN"):
        return "this kernel/Python has no AF_CAN"
    if not os.path.exists("/sys/class/net/vcan0"):
        return "no vcan0 (run hil/setup-vcan.sh where the kernel has vcan)"
    return None


BUSES = [("bilateral", None),
         pytest.param("socketcan", "vcan0", marks=pytest.mark.skipif(
             _socketcan_available() is not None,
             reason=f"SocketCAN suite skipped: {_socketcan_available()}"))]


@pytest.fixture
def channel():
    return f"t{uuid.uuid4().hex[:8]}"


def rig(interface, channel, *sets):
    return config.load(RIG, [f"can.interface={interface}", f"can.channel={channel}", *sets])


@pytest.mark.parametrize("interface,chan", BUSES)
@pytest.mark.slow
def test_lockstep_over_the_bus_matches_the_in_process_sim(tmp_path, channel, interface, chan):
    channel = chan or channel
    emu = HilProcess(tmp_path, channel, True, interface=interface)
    try:
        cfg = rig(interface, channel, "duration=3")
        over_bus = sim.run(cfg, "c")
    finally:
        emu.close()
    in_process = sim.run(config.with_overrides(cfg, ["driver=sim"]), "c")
    assert over_bus.shape == in_process.shape
    for f in ("q_meas", "v_est", "tau", "command", "applied", "enc_reg", "f_meas", "fault"):
        for side in ((None,) if f == "fault" else record.SIDES):
            a = over_bus[:, record.index(f, side)]
            b = in_process[:, record.index(f, side)]
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12, err_msg=f"{f} {side}")
    assert (over_bus[:, record.index("fault")] == 0).all()


def _batches_with(cfg, injections):
    """Lock-step run over the bus, calling injections[k]() before the batch that starts at k."""
    rows = []
    for b in sim.batches(cfg, "c", batch=100, lookahead=0):   # the injection lands at its k
        rows.append(b)
        k = int(b[-1, record.index("k")]) + 1
        if k in injections:
            injections[k]()
    return np.concatenate(rows)


@pytest.mark.parametrize("inject,node,cause", [
    ({"cmd": "drop", "n": 10}, 2, 1),            # TPDO missing
    ({"cmd": "silent"}, 1, 1),                   # a drive gone silent: TPDO missing
    ({"cmd": "overcurrent"}, 2, 2),              # EMCY (and the statusword fault)
])
@pytest.mark.slow
def test_injected_drive_faults_end_in_the_safe_state(tmp_path, channel, inject, node, cause):
    emu = HilProcess(tmp_path, channel, True)
    limit = 3
    cfg = rig("bilateral", channel, "duration=1", "can.lockstep_timeout=0.2",
              f"can.tpdo_missing_limit={limit}")
    try:
        rows = _batches_with(cfg, {300: lambda: emu.ask(node=node, **inject)})
    finally:
        emu.close()
    fault = rows[:, record.index("fault")].astype(int)
    k = int(np.flatnonzero(fault)[0])
    assert fault[k] & _rt.FAULT_DRIVER
    # the injection lands before period 300; the fault follows within the limit (+1 period for
    # an EMCY that arrives after the TPDO wait)
    assert 300 <= k <= 300 + limit + 1
    for side in record.SIDES:
        assert (rows[k:, record.index("command", side)] == 0).all()
    np.testing.assert_array_equal(rows[:, record.index("k")], np.arange(len(rows)))


@pytest.mark.slow
def test_malformed_frames_are_counted_and_ignored(tmp_path, channel):
    emu = HilProcess(tmp_path, channel, True)
    cfg = rig("bilateral", channel, "duration=0.6", "can.lockstep_timeout=0.2",
              "can.tpdo_missing_limit=5")
    captured = {}

    def inject():
        emu.ask(cmd="malformed", node=2, kind="dlc", n=2, dlc=5)
        emu.ask(cmd="malformed", node=1, kind="id", n=2)

    try:
        loop = sim.make_loop(cfg)
        d = bus.driver(cfg).attach(cfg, loop, lockstep=True)
        out = np.empty((600, record.stride(1)))
        loop.run(out[:300], 300)
        inject()
        loop.run(out[300:], 300)
        captured = loop.can_stats()
        d.release()
        d.close()
    finally:
        emu.close()
    assert captured["malformed"] >= 2
    assert (out[:, record.index("fault")] == 0).all()  # two missed TPDOs < the limit of 5


@pytest.mark.realtime
@pytest.mark.slow
def test_realtime_run_through_the_emulator(tmp_path, channel):
    # the whole paper-experiment scenario (three pushes onto the wall, 30 s) at 1 kHz, past
    # this VM's host pauses (host_pauses.py): a test of the protocol, not of the host
    emu = HilProcess(tmp_path, channel, False)
    out = tmp_path / "rt.mcap"
    try:
        r = subprocess.run(PY + ["run", RIG, "--set", "can.interface=bilateral", "--set",
                                 f"can.channel={channel}", *host_pauses.cli(host_pauses.CAN),
                                 "-q", "--out", str(out), "--socket", str(tmp_path / "c.sock")],
                           capture_output=True, text=True, timeout=120)
        syncs = emu.ask(cmd="counters")["totals"]["syncs"]
    finally:
        emu.close()
    assert r.returncode == 0, r.stdout + r.stderr
    t = read_trace(out)
    n = len(t.rows)
    assert t.summary["loop"]["ring_drops"] == 0
    assert t.summary["loop"]["fault"] == 0
    assert t.summary["verdict"] == "stable", t.summary["reason"]
    can_ = t.summary["can"]
    assert can_["malformed"] == 0 and can_["tx_errors"] == 0
    # no period missed by the protocol: one SYNC and one RPDO per drive every period (and a
    # zero RPDO per drive from the safe stop at the end), and the drives saw every SYNC
    assert can_["frames_tx"] == 3 * n + 2 and syncs == n
    # every period's TPDOs came (late ones, after the wait, stand in for the next period on
    # this VM with a Python hub; they stay a small fraction)
    assert can_["stale"] <= 0.02 * 2 * n
    np.testing.assert_array_equal(t.column("k"), np.arange(n))


@pytest.mark.realtime
@pytest.mark.slow
def test_controller_killed_drives_zero_within_their_watchdog(tmp_path, channel):
    emu = HilProcess(tmp_path, channel, False)
    try:
        p = subprocess.Popen(PY + ["run", RIG, "--set", "can.interface=bilateral", "--set",
                                   f"can.channel={channel}", "--duration", "0", "-q", "--out",
                                   str(tmp_path / "k.mcap"), "--socket", str(tmp_path / "k.sock")],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 20
        while not any(n.get("state") == "operation enabled"
                      for n in emu.ask(cmd="state")["nodes"].values()):
            assert time.monotonic() < deadline and p.poll() is None, p.stderr.read()
            time.sleep(0.05)
        time.sleep(0.5)
        p.kill()
        t_kill = time.monotonic()
        p.wait(10)
        watchdog = config.load(RIG).can.drive_watchdog_ms / 1000
        while True:
            nodes = emu.ask(cmd="state")["nodes"].values()
            if all(n["output"] == 0 and n["state"] == "fault" for n in nodes):
                break
            assert time.monotonic() - t_kill < watchdog + 0.5, list(nodes)
            time.sleep(0.005)
        counters = emu.ask(cmd="counters")["counters"]
        assert sum(c["watchdog_trips"] for c in counters.values()) >= 2
    finally:
        emu.close()


def test_bus_off_faults_the_loop(tmp_path, channel):
    import can

    emu = HilProcess(tmp_path, channel, True)
    cfg = rig("bilateral", channel, "duration=0.6", "can.lockstep_timeout=0.2")
    other = can.Bus(interface="bilateral", channel=channel)
    try:
        rows = _batches_with(cfg, {200: lambda: other.inject_error("bus-off")})
    finally:
        other.shutdown()
        emu.close()
    fault = rows[:, record.index("fault")].astype(int)
    k = int(np.flatnonzero(fault)[0])
    assert 200 <= k <= 201 and fault[k] & _rt.FAULT_DRIVER
    assert (rows[k:, record.index("command", "slave")] == 0).all()


@pytest.mark.realtime
@pytest.mark.slow
def test_realtime_trace_names_the_drive_and_the_cause(tmp_path, channel):
    from bilateral.rt.supervisor import RunOptions, Supervisor

    emu = HilProcess(tmp_path, channel, False)
    # the injected fault must come first: this VM's host pauses must not fault the loop
    # before it (host_pauses.py)
    cfg = rig("bilateral", channel, "rt.lock_memory=false", *host_pauses.CAN_LIMITS)

    def hook(sup):
        time.sleep(0.8)
        emu.ask(cmd="overcurrent", node=2)

    opts = RunOptions(out=tmp_path / "f.mcap", duration=2.0, status=False,
                      socket_path=str(tmp_path / "f.sock"), on_running=hook)
    try:
        code = Supervisor(cfg, opts, log=lambda m: None).run()
    finally:
        emu.close()
    assert code == 1
    t = read_trace(opts.out)
    msgs = [e["message"] for e in t.events if e["message"].startswith("fault")]
    # the first fault named, so that a failure under load says which cause came first
    assert msgs and "drive 2" in msgs[0] and "0x2310" in msgs[0] and "over-current" in msgs[0], (
        msgs, t.summary["loop"].get("fault_names"))
    assert "drive 2" in t.summary["loop"]["fault_names"]
    rows = t.rows
    k = int(np.flatnonzero(rows[:, record.index("fault")])[0])
    assert (rows[k:, record.index("command", "master")] == 0).all()
    np.testing.assert_array_equal(t.column("k"), np.arange(len(rows)))  # complete up to the end
