"""Issue 10, the CAN side: each test reproduces a defect found by trying the rig as a user and
as an attacker would, and failed before its fix.

- a drive that faulted (EMCY over-current, RPDO watchdog trip) could never be reset;
- TPDOs answering an older SYNC were taken as fresh;
- the drive watchdog could trip at the end of an orderly run;
- losing the virtual bus's hub lost the trace;
- the emulator's plant and clock carried over from one controller run to the next;
- no drive on the bus gave a stray canopen line and no hint;
- the EDS lacked 0x6061.

The drives are the emulator (`bilateral hil`), in this process on a thread where the test
injects faults directly, or in its own process with its control socket.  Nothing here puts
timing into pass/fail: bounds are counts of periods or generous.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import time
import uuid
from collections import deque

import can
import canopen
import host_pauses
import numpy as np
import pytest
from cli_runner import PY
from hil_process import HilProcess

from bilateral import _rt, bus, config, record, sim
from bilateral.bus.can import protocol as P
from bilateral.bus.can.drives import Drives, NoDriveError
from bilateral.hil.can_emulator import EDS_PATH, DriveEmulator
from bilateral.rt import faults
from bilateral.trace import read_trace

pytestmark = pytest.mark.bus

RIG = os.path.join(os.path.dirname(__file__), "..", "hil", "rig.yaml")
M, S = 1, 2
# the operator pushes from 0.1 s on, so the loop has something to do right after a reset
PUSH = "operator.force.points=[[0,0],[0.05,0],[0.1,2.0],[60,2.0]]"
FAULT = record.index("fault")


def rig(channel: str, *sets: str):
    return config.load(RIG, ["can.interface=bilateral", f"can.channel={channel}", *sets])


@pytest.fixture
def channel():
    return f"a{uuid.uuid4().hex[:8]}"


class Drives402:
    """The emulated drives in this process, on a thread, on the bilateral virtual bus."""

    def __init__(self, cfg, lockstep: bool = True, **kw):
        self.bus = can.Bus(interface="bilateral", channel=cfg.can.channel)
        self.emu = DriveEmulator(cfg, self.bus, cfg.can.master_node, cfg.can.slave_node,
                                 lockstep=lockstep, watchdog_ms=cfg.can.drive_watchdog_ms, **kw)
        self.bus.set_filters(self.emu.can_filters())
        self.emu.start()

    def close(self) -> None:
        self.emu.stop()
        self.bus.shutdown()


@pytest.fixture
def drives():
    made = []

    def make(cfg, **kw):
        d = Drives402(cfg, **kw)
        made.append(d)
        return d

    yield make
    for d in made:
        d.close()


class Controller:
    """The C loop with its can driver, lock-step, driven a batch at a time."""

    def __init__(self, cfg):
        self.loop = sim.make_loop(cfg)
        self.drives = bus.driver(cfg).attach(cfg, self.loop, lockstep=True)
        self.rows: list[np.ndarray] = []

    def run(self, n: int) -> np.ndarray:
        out = np.empty((n, record.stride(1)))
        self.loop.run(out, n)
        self.rows.append(out)
        return out

    def close(self) -> None:
        self.drives.release()
        self.drives.close()


@pytest.fixture
def controller():
    made = []

    def make(cfg):
        c = Controller(cfg)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()


class RpdoLog:
    """An independent listener on the bus: every RPDO to one node, in order."""

    def __init__(self, channel: str, node: int):
        self.bus = can.Bus(interface="bilateral", channel=channel, can_filters=[
            {"can_id": P.RPDO1_BASE + node, "can_mask": 0x7FF, "extended": False}])
        self.reader = can.BufferedReader()
        self.notifier = can.Notifier(self.bus, [self.reader], 0.1)

    def controlwords(self) -> list[int]:
        """The controlwords sent, consecutive repeats collapsed."""
        out: list[int] = []
        while (m := self.reader.get_message(0.2)) is not None:
            cw = P.RPDO1.unpack(bytes(m.data))[0]
            if not out or out[-1] != cw:
                out.append(cw)
        return out

    def close(self) -> None:
        self.notifier.stop(1.0)
        self.bus.shutdown()


# ---- drive faults can be cleared ---------------------------------------------------------------


def _cleared_at(rows: np.ndarray) -> int:
    """Index of the first row without a fault, after which none comes back."""
    f = rows[:, FAULT]
    assert f[0] != 0, "the fault should still be latched when the reset comes"
    clear = np.flatnonzero(f == 0)
    assert clear.size, "the reset never cleared the fault"
    i = int(clear[0])
    assert (f[i:] == 0).all(), "the fault came back after the reset"
    return i


@pytest.mark.slow
def test_overcurrent_fault_is_reset_by_the_cia402_walk(channel, drives, controller):
    cfg = rig(channel, "can.lockstep_timeout=0.5", PUSH)
    d = drives(cfg)
    log = RpdoLog(channel, S)
    try:
        c = controller(cfg)
        assert (c.run(300)[:, FAULT] == 0).all()
        d.emu.overcurrent(S)
        c.run(50)
        stats = c.loop.can_stats()
        assert c.loop.status()["fault"] & _rt.FAULT_DRIVER
        assert (stats["fault_kind"], stats["fault_node"], stats["fault_code"]) == (
            2, S, P.EMCY_OVER_CURRENT)
        held = c.run(100)                       # no reset: it stays in fault, at zero
        assert (held[:, FAULT] != 0).all()
        assert (held[:, record.index("command", "slave")] == 0).all()
        c.loop.command(reset=True)
        after = c.run(300)
    finally:
        cws = log.controlwords()
        log.close()
    i = _cleared_at(after)
    # fault reset edge, shutdown, switch on, enable: one SYNC each, and a period to see it
    assert i <= 8, i
    assert c.loop.can_stats()["fault_kind"] == 0          # the latched cause is forgotten
    # the walk, as the drive saw it on the wire, never skipping a state
    assert cws == [P.CW_ENABLE_OPERATION, P.CW_FAULT_RESET, P.CW_SHUTDOWN, P.CW_SWITCH_ON,
                   P.CW_ENABLE_OPERATION], [hex(x) for x in cws]
    # and the loop drives again: the slave follows the pushed master
    slave_cmd = after[i:, record.index("command", "slave")]
    assert abs(slave_cmd).max() > 0.05
    st = d.emu.node_state(S)
    assert st["state"] == "operation enabled" and st["output"] != 0.0
    assert d.emu.counters()[S]["fault_resets"] == 1


@pytest.mark.slow
def test_drive_watchdog_trip_is_reset_once_rpdos_arrive_again(channel, drives, controller):
    cfg = rig(channel, "can.lockstep_timeout=0.5", PUSH)
    d = drives(cfg)
    c = controller(cfg)
    c.run(200)
    d.emu.inject({"cmd": "deaf", "node": M})     # it hears no RPDO: its watchdog runs out
    rows = c.run(100)
    assert d.emu.counters()[M]["watchdog_trips"] == 1
    k = int(np.flatnonzero(rows[:, FAULT])[0])
    stats = c.loop.can_stats()      # the drive's EMCY comes before its TPDO
    assert (stats["fault_kind"], stats["fault_node"], stats["fault_code"]) == (
        2, M, P.EMCY_RPDO_TIMEOUT)
    # 50 ms watchdog = 50 SYNC periods in lock-step, then the EMCY in the next period
    assert 48 <= k <= 53, k
    c.loop.command(reset=True)                   # refused in effect: the drive cannot hear it
    refused = c.run(1100)                        # longer than the reset window (1 s)
    assert (refused[:, FAULT] != 0).all() and c.loop.status()["reset_pending"] == 0
    d.emu.recover(M)
    c.loop.command(reset=True)
    after = c.run(300)
    i = _cleared_at(after)
    assert i <= 8
    assert abs(after[i:, record.index("command", "slave")]).max() > 0.05
    assert d.emu.node_state(M)["state"] == "operation enabled"


@pytest.mark.slow
def test_reset_waits_for_the_cause_to_clear(channel, drives, controller):
    """An over-current that persists: the drive refuses the fault reset, so ctl reset does
    not re-enable; once the cause is gone, the next reset does."""
    cfg = rig(channel, "can.lockstep_timeout=0.5", PUSH)
    d = drives(cfg)
    c = controller(cfg)
    c.run(100)
    d.emu.inject({"cmd": "overcurrent", "node": S, "persist": True})
    c.run(20)
    c.loop.command(reset=True)
    refused = c.run(1100)
    assert (refused[:, FAULT] != 0).all()
    assert d.emu.node_state(S)["state"] == "fault"
    assert d.emu.counters()[S]["fault_resets_refused"] >= 2   # the walk retried the edge
    assert d.emu.counters()[S]["fault_resets"] == 0
    # the window ran out: the abandoned walk holds every drive in shutdown, so none is
    # enabled without the walk (enable operation used to resume on its own)
    assert d.emu.node_state(M)["state"] == "ready to switch on"
    d.emu.recover(S)
    c.loop.command(reset=True)
    i = _cleared_at(c.run(200))
    assert i <= 8 and d.emu.counters()[S]["fault_resets"] == 1


@pytest.mark.slow
def test_a_new_fault_after_a_reset_is_reported_as_itself(channel, drives, controller):
    cfg = rig(channel, "can.lockstep_timeout=0.5", "can.tpdo_missing_limit=3", PUSH)
    d = drives(cfg)
    c = controller(cfg)
    c.run(100)
    d.emu.overcurrent(S)
    c.run(10)
    c.loop.command(reset=True)
    _cleared_at(c.run(50))
    d.emu.drop_tpdos(M, 5)
    rows = c.run(20)
    assert rows[:, FAULT].any()
    stats = c.loop.can_stats()
    assert (stats["fault_kind"], stats["fault_node"]) == (1, M)      # TPDO missing, not EMCY


@pytest.mark.parametrize("fault,node,clear", [
    ({"cmd": "overcurrent"}, S, None),
    ({"cmd": "deaf"}, M, {"cmd": "recover"}),        # its RPDO watchdog trips
])
@pytest.mark.realtime
@pytest.mark.slow
def test_ctl_reset_in_a_real_time_run_re_enables_the_drives(tmp_path, channel, fault, node,
                                                            clear):
    """What `bilateral ctl reset` does, in a real-time run against wall-clock drives."""
    emu = HilProcess(tmp_path, channel, False)
    # about the drives, not the gap check; and past this VM's host pauses (host_pauses.py),
    # which would fault the run after the reset (the 200 ms watchdog is still well inside
    # the deaf case's 5 s wait)
    cfg = rig(channel, "rt.lock_memory=false", PUSH, "limits.engage_gap=100",
              *host_pauses.CAN)
    seen = {}

    def hook(sup):
        time.sleep(0.6)
        emu.ask(node=node, **fault)
        end = time.monotonic() + 5
        while not sup.rt.status()["fault"] and time.monotonic() < end:
            time.sleep(0.01)
        seen["faulted"] = sup.rt.status()["fault"]
        time.sleep(0.2)
        if clear:
            emu.ask(node=node, **clear)
        seen["reset"] = sup.reset()

    try:
        code, _sup, t, _ = _supervised(cfg, tmp_path, hook, 3.0)
        counters = emu.ask(cmd="counters")["counters"][str(node)]
        state = emu.ask(cmd="state")["nodes"][str(node)]
    finally:
        emu.close()
    assert seen["faulted"] & _rt.FAULT_DRIVER
    assert seen["reset"]["cleared"], seen["reset"]
    assert code == 0
    f = t.rows[:, FAULT]
    k0 = int(np.flatnonzero(f)[0])
    k1 = k0 + int(np.flatnonzero(f[k0:] == 0)[0])
    assert (f[k1:] == 0).all()
    assert abs(t.rows[k1:, record.index("command", "slave")]).max() > 0.05   # drives again
    assert counters["fault_resets"] == 1
    assert state["tpdo_state"] == "ready to switch on"        # and the run ended in-band


@pytest.mark.realtime
@pytest.mark.slow
def test_reset_after_every_drive_dropped_out_re_enables_them(tmp_path, channel):
    """After a TPDO dropout on every drive, `ctl reset` was refused for good though the drives
    were healthy (a reviewer's run on a loaded machine): a drive given up on was no longer
    waited for, so its answers could be drained as stale at the next period, it could never
    be seen fresh again, and no reset could clear its fault.  Whether the answer came in time
    was timing: on an idle machine this test passed before the fix too, so it guards the
    behaviour rather than reproducing the race."""
    emu = HilProcess(tmp_path, channel, False)
    # the operator keeps pushing while the loop is in fault: the gap check would refuse a
    # reset once the master is far ahead; this test is about the drives, so it is wide
    cfg = rig(channel, "rt.lock_memory=false", "can.tpdo_missing_limit=3", PUSH,
              "limits.engage_gap=100")
    seen = []

    def hook(sup):
        for _ in range(3):
            time.sleep(0.4)
            for node in (M, S):
                emu.ask(cmd="drop", node=node, n=8)
            end = time.monotonic() + 5
            while not sup.rt.status()["fault"] and time.monotonic() < end:
                time.sleep(0.01)
            kind = sup.loop.can_stats()["fault_kind"]
            time.sleep(0.2)   # the dropout is over long before
            seen.append((kind, sup.reset()))

    try:
        _code, _sup, t, _ = _supervised(cfg, tmp_path, hook, 4.0)
    finally:
        emu.close()
    assert len(seen) == 3
    for kind, reset in seen:
        # TPDO missing (or stale, when the load here delays the answers), then cleared
        assert kind in (1, 9) and reset["cleared"], seen
    # each reset cleared a fault the loop held (that the drives are then driven again is
    # test_ctl_reset_in_a_real_time_run_re_enables_the_drives: with a 3-period limit this
    # loaded VM can fault again within the engagement, so it is not asserted here)
    f = t.rows[:, FAULT]
    assert (f != 0).any() and (f[int(np.flatnonzero(f)[0]):] == 0).any()


# ---- stale TPDOs ---------------------------------------------------------------------------


def test_tpdo_carries_the_sync_counter_it_answers(channel, drives):
    """The frame itself says which SYNC it answers, and canopen decodes it from the EDS."""
    cfg = rig(channel)
    d = drives(cfg)
    net = canopen.Network()
    net.connect(interface="bilateral", channel=channel)
    try:
        node = net.add_node(M, str(EDS_PATH))
        node.tpdo.read(from_od=True)
        names = [v.name for v in node.tpdo[1].map]
        assert names == ["Statusword", "Encoder counter register", "SYNC counter echoed",
                         "Force sensor"]
        assert sum(v.length for v in node.tpdo[1].map) == 64
        net.nmt.state = "OPERATIONAL"
        time.sleep(0.05)
        for counter in (7, 240, 1):
            net.sync.transmit(counter)
            node.tpdo[1].wait_for_reception(1.0)
            assert node.tpdo[1]["SYNC counter echoed"].raw == counter
            assert node.sdo[P.OD_SYNC_ECHO].raw == counter
            reg = node.tpdo[1]["Encoder counter register"].raw
            assert reg == node.sdo[P.OD_ENCODER_REGISTER].raw < 1 << 24
    finally:
        net.disconnect()
    assert d.emu.totals()["tpdos_sent"] >= 3


def test_register_wider_than_the_wire_is_refused():
    cfg = config.load("paper-experiment", ["sensors.encoder.register_bits=28"])
    with pytest.raises(ValueError, match="24-bit"):
        DriveEmulator(cfg, can.Bus(interface="virtual", channel=uuid.uuid4().hex), M, S)


def _supervised(cfg, tmp_path, hook, duration):
    from bilateral.rt.supervisor import RunOptions, Supervisor

    opts = RunOptions(out=tmp_path / f"r{uuid.uuid4().hex[:6]}.mcap", duration=duration,
                      status=False, socket_path=str(tmp_path / f"{uuid.uuid4().hex[:6]}.sock"),
                      on_running=hook)
    lines: list[str] = []
    sup = Supervisor(cfg, opts, log=lines.append)
    code = sup.run()
    return code, sup, read_trace(opts.out), lines


@pytest.mark.realtime
@pytest.mark.slow
def test_tpdos_answering_an_older_sync_are_stale(tmp_path, channel):
    """TPDOs held back 3 ms (3 periods) arrive after a later SYNC, as fresh ones would; their
    echo gives them away, and the loop faults on the drive within the missing limit."""
    emu = HilProcess(tmp_path, channel, False)
    limit = 50   # high: this VM's pauses must not fault the loop before the injection does
    cfg = rig(channel, "rt.lock_memory=false", f"can.tpdo_missing_limit={limit}",
              host_pauses.OVERRUNS)
    injected = {}

    def hook(sup):
        time.sleep(0.8)
        injected["k"] = sup.status()["periods"]
        emu.ask(cmd="delay", node=M, us=3000)

    try:
        code, _sup, t, _ = _supervised(cfg, tmp_path, hook, 2.5)
    finally:
        emu.close()
    assert code == 1
    can_ = t.summary["can"]
    assert (can_["fault_kind"], can_["fault_node"]) == (9, M), can_   # stale, node 1
    assert can_["stale"] >= limit
    k = int(np.flatnonzero(t.rows[:, FAULT])[0])
    assert k >= injected["k"] and t.rows[k, FAULT].astype(int) & _rt.FAULT_DRIVER
    msgs = [e["message"] for e in t.events if e["message"].startswith("fault")]
    assert msgs and f"drive {M}" in msgs[0]
    assert f"drive {M}" in t.summary["loop"]["fault_names"]
    assert faults.describe_driver(can_).startswith(f"drive {M}: ")


# ---- orderly stop ------------------------------------------------------------------------------


@pytest.mark.realtime
@pytest.mark.slow
def test_orderly_stop_disables_the_drives_in_band(tmp_path, channel):
    """Many runs end; in each, the drives left operation enabled while SYNC still ran (their
    answer to the last SYNC says ready to switch on, and the SDO confirm after the loop finds
    them there), and no drive watchdog ever trips, however long the gap before that SDO."""
    emu = HilProcess(tmp_path, channel, False)
    # six runs that must each end clean, past this VM's host pauses; the watchdogs stay at
    # their default, since none may trip
    cfg = rig(channel, "rt.lock_memory=false", *host_pauses.CAN_LIMITS)
    at_last_sync, confirmed = [], []
    try:
        for _ in range(6):
            code, sup, t, _ = _supervised(cfg, tmp_path, None, 0.3)
            assert code == 0, t.summary["loop"]
            nodes = emu.ask(cmd="state")["nodes"].values()
            at_last_sync.append(sorted(n["tpdo_state"] for n in nodes))
            confirmed.append(dict(sup.drives.released))
        counters = emu.ask(cmd="counters")
    finally:
        emu.close()
    assert at_last_sync == [["ready to switch on"] * 2] * 6
    assert confirmed == [{M: "ready to switch on", S: "ready to switch on"}] * 6
    assert counters["totals"]["watchdog_trips"] == 0
    assert counters["totals"]["emcys_sent"] == 0


# ---- losing the hub ----------------------------------------------------------------------------


@pytest.mark.realtime
@pytest.mark.slow
def test_losing_the_hub_keeps_the_trace(tmp_path, channel):
    emu = HilProcess(tmp_path, channel, False)
    out = tmp_path / "lost.mcap"
    try:
        run = subprocess.Popen(
            PY + ["run", RIG, "--set", "can.interface=bilateral", "--set",
                  f"can.channel={channel}", "--set", "can.tpdo_missing_limit=50",
                  # until stopped: a run whose bus has gone must end by itself
                  "--duration", "0", "-q", "--out", str(out), "--socket",
                  str(tmp_path / "l.sock")], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True)
        deadline = time.monotonic() + 30
        while not all(n["state"] == "operation enabled"
                      for n in emu.ask(cmd="state")["nodes"].values()):
            assert time.monotonic() < deadline and run.poll() is None, run.stderr.read()
            time.sleep(0.05)
        time.sleep(0.5)
        probe = can.Bus(interface="bilateral", channel=channel)
        hub_pid = probe.hub_pid
        probe.shutdown()
        os.kill(hub_pid, signal.SIGKILL)
        _, err = run.communicate(timeout=60)
    finally:
        if run.poll() is None:
            run.kill()
        emu.close()
    assert run.returncode == 1, err
    assert "Traceback" not in err, err
    lost = [ln for ln in err.splitlines() if f"bus bilateral:{channel} lost" in ln]
    assert len(lost) == 1, err
    assert "the bus has gone: stopping the run" in err
    t = read_trace(out)
    assert t.summary is not None and t.summary["loop"]["fault"] & _rt.FAULT_DRIVER
    assert "bus" in t.summary["can"]["fault"]
    r = subprocess.run(PY + ["inspect", str(out)], capture_output=True, text=True, timeout=60)
    assert "Traceback" not in r.stderr and r.stdout.strip(), r.stderr


# ---- a fresh emulator state for each controller run -------------------------------------------


@pytest.mark.slow
def test_each_controller_run_starts_the_emulator_afresh(channel, drives):
    cfg = rig(channel, "duration=0.5", "can.lockstep_timeout=0.5", PUSH)
    d = drives(cfg)
    first = sim.run(cfg, "c")
    second = sim.run(cfg, "c")
    assert first.shape == second.shape == (500, record.stride(1))
    assert abs(first[:, record.index("q_meas", "master")]).max() > 0.05   # something happened
    for f in ("enc_reg", "q_meas", "f_meas", "command", "applied", "fault"):
        for side in ((None,) if f == "fault" else record.SIDES):
            i = record.index(f, side)
            np.testing.assert_array_equal(first[:, i], second[:, i], err_msg=f"{f} {side}")
    assert d.emu.totals()["sessions"] == 2 and d.emu.totals()["sync_counter_errors"] == 0


@pytest.mark.slow
def test_wall_clock_emulator_restarts_its_clock_for_a_new_run(channel, drives):
    cfg = rig(channel)
    d = drives(cfg, lockstep=False)
    sync = can.Bus(interface="bilateral", channel=channel)
    try:
        for _ in range(2):
            dr = Drives(cfg).open()
            try:
                dr.setup()
                for k in range(5):
                    sync.send(can.Message(arbitration_id=P.SYNC, data=[P.sync_counter(k)],
                                          is_extended_id=False))
                    time.sleep(0.1)
                t = d.emu.inject({"cmd": "state"})["t"]
                # 5 SYNCs 0.1 s apart: the plant clock is at ~0.4 s of this run, not the sum
                assert 0.3 < t < 0.9, t
            finally:
                dr.release()
                dr.close()
    finally:
        sync.shutdown()
    assert d.emu.totals()["sessions"] == 2


# ---- no drive on the bus ------------------------------------------------------------------------


@pytest.mark.realtime
@pytest.mark.slow
def test_no_drive_gives_one_line_with_the_hint(tmp_path, channel):
    r = subprocess.run(PY + ["run", RIG, "--set", "can.interface=bilateral", "--set",
                             f"can.channel={channel}", "--set", "can.sdo_timeout=0.3", "-q",
                             "--out", str(tmp_path / "none.mcap"), "--socket",
                             str(tmp_path / "n.sock")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    line = lines[0]
    assert f"bilateral:{channel}" in line and "node 1" in line and "bilateral hil " in line
    assert "Transfer aborted" not in r.stderr and "Traceback" not in r.stderr


@pytest.mark.slow
def test_no_drive_is_a_bilateral_error(channel):
    cfg = rig(channel, "can.sdo_timeout=0.2")
    d = Drives(cfg).open()
    try:
        with pytest.raises(NoDriveError, match=r"node 1 \(master joint 0\)") as e:
            d.setup()
        assert e.value.exit_code == 1
        assert "bilateral hil " in str(e.value)
        assert f"rig.yaml --interface bilateral --channel {channel}" in str(e.value)
    finally:
        d.close()


# ---- the EDS -----------------------------------------------------------------------------------


def test_eds_has_modes_of_operation_display_and_the_emulator_answers_it(channel, drives):
    od = canopen.import_od(str(EDS_PATH), 1)
    assert P.OD_MODES_OF_OPERATION_DISPLAY in od
    assert od[0x6061].name == "Modes of operation display" and od[0x6061].default == -1
    cfg = rig(channel)
    drives(cfg)
    net = canopen.Network()
    net.connect(interface="bilateral", channel=channel)
    try:
        node = canopen.BaseNode402(M, str(EDS_PATH))
        net.add_node(node)
        assert node.sdo[0x6061].raw == -1 == node.sdo[0x6060].raw
    finally:
        net.disconnect()


def _wait_engaged(emu, want: bool) -> bool:
    """The emulator's C path engaged (or not) once it has caught up with the bus."""
    end = time.monotonic() + 10.0
    while emu._fast is not None and emu._fast.engaged() != want and time.monotonic() < end:
        time.sleep(0.01)
    return emu._fast is not None and emu._fast.engaged()


def test_an_injection_hands_the_drives_to_the_python_path_and_back_once_it_is_over(
        channel, drives, controller):
    """C path -> Python path (an injection is in force) -> C path (it has run out): every SYNC
    is counted once and answered on the path that had the state, and the drops land on the
    very TPDOs after the injection."""
    cfg = rig(channel, "can.tpdo_missing_limit=50")
    d = drives(cfg)
    c = controller(cfg)
    c.run(200)
    assert _wait_engaged(d.emu, True)
    syncs0, sent0 = d.emu.totals()["syncs"], d.emu.counters()[S]["tpdos_sent"]
    rx0 = c.loop.can_stats()["frames_rx"]
    d.emu.drop_tpdos(S, 3)
    assert not d.emu._fast.engaged()          # at once: the injection is in force
    c.run(100)
    assert _wait_engaged(d.emu, True)         # the three drops are over: back in C
    t1, n1 = d.emu.totals(), d.emu.counters()[S]
    rx1 = c.loop.can_stats()["frames_rx"]
    assert t1["syncs"] - syncs0 == 100
    assert n1["tpdos_dropped"] == 3 and n1["tpdos_sent"] - sent0 == 97
    assert rx1 - rx0 == 2 * 100 - 3            # what the controller received says the same
    c.run(100)
    t2, n2 = d.emu.totals(), d.emu.counters()[S]
    assert t2["syncs"] - t1["syncs"] == 100
    assert n2["tpdos_sent"] - n1["tpdos_sent"] == 100 and n2["tpdos_dropped"] == 3
    assert c.loop.can_stats()["frames_rx"] - rx1 == 2 * 100
    assert t2["sync_counter_errors"] == 0 and n2["rpdo_counter_errors"] == 0


def test_attaching_a_live_feed_takes_the_drives_back_from_the_c_path(channel, drives, controller):
    """The C path has no live feed: attaching one (as ``hil --live`` does) takes the state
    back at once, so the feed gets every cycle from the next SYNC on."""
    cfg = rig(channel, "can.tpdo_missing_limit=50")
    d = drives(cfg)
    c = controller(cfg)
    c.run(50)
    assert _wait_engaged(d.emu, True)
    q: deque = deque()
    d.emu.plant.live = q
    assert not d.emu._fast.engaged()          # at once
    c.run(20)
    assert [k for k, *_ in q] == list(range(50, 70))
    assert not d.emu._fast.engaged()


def test_the_c_path_thread_exiting_hands_the_drives_to_the_python_path(
        channel, drives, controller, caplog):
    """The C thread gone under an engaged emulator (here stopped; a failed poll exits the
    same way): Python is told, takes the state back, says so once, and answers every SYNC."""
    cfg = rig(channel, "can.tpdo_missing_limit=50")
    d = drives(cfg)
    c = controller(cfg)
    c.run(50)
    assert _wait_engaged(d.emu, True)
    syncs0 = d.emu.totals()["syncs"]
    rx0 = c.loop.can_stats()["frames_rx"]
    with caplog.at_level(logging.WARNING, logger="bilateral.hil.can_emulator"):
        d.emu._fast.stop()
        end = time.monotonic() + 10.0
        while d.emu._fast.engaged() and time.monotonic() < end:
            time.sleep(0.01)
        assert not d.emu._fast.engaged() and not d.emu._fast.alive()
        c.run(50)
        c.run(50)
    assert d.emu.totals()["syncs"] - syncs0 == 100
    assert c.loop.can_stats()["frames_rx"] - rx0 == 2 * 100
    assert d.emu._c_failed
    assert sum("the C path stopped" in r.getMessage() for r in caplog.records) == 1
