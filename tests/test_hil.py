"""The drive emulator (bilateral.hil.can_emulator) seen from the bus, as the C controller sees it.

The emulator runs in a thread on python-can's in-process ``virtual`` bus; the "controller" here
is a few lines of python-can (and canopen for the third-party view).  Every check reads what
crossed the bus, except where a plant value has no frame (q), read from the emulator's history.
"""

from __future__ import annotations

import array
import itertools
import json
import math
import os
import socket
import statistics
import struct
import subprocess
import sys
import textwrap
import threading
import time
import uuid

import can
import canopen
import pytest
from hil_process import bilateral_bus_unavailable

from bilateral import _rt, config, model, record, sim
from bilateral.bus.can import protocol as P
from bilateral.hil.can_emulator import EDS_PATH, ControlServer, DriveEmulator, main, next_state
from bilateral.rt import control_client as ctl_client

M, S = 1, 2
CFG = config.load("paper-experiment", ["controller.actuation=next_sample"])
T = CFG.period


class Ctl:
    """A hand-driven SYNC producer: sends SYNC/RPDO/NMT, sorts what comes back."""

    def __init__(self, channel: str):
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.k = 0
        self.other: list[can.Message] = []   # every non-TPDO frame, in arrival order
        self.echoes: list[tuple[int, int]] = []   # (counter of the SYNC sent, TPDO's echo)

    def send(self, can_id: int, data) -> float:
        t = time.monotonic()
        self.bus.send(can.Message(arbitration_id=can_id, data=bytes(data), is_extended_id=False))
        return t

    def nmt(self, cmd: int, node: int = 0) -> None:
        self.send(P.NMT, (cmd, node))

    def rpdo(self, node: int, cw: int, u: float = 0.0, counter: int | None = None) -> None:
        if counter is None:
            counter = P.sync_counter(self.k - 1) if self.k else 0
        self.send(P.RPDO1_BASE + node, P.RPDO1.pack(cw, P.quantize_command(u), counter))

    def sync(self, expect=(M, S), timeout: float = 1.0) -> dict:
        """Send SYNC k and wait for the TPDOs of ``expect``: {node: (sw, enc, force, t_rx)}.

        The emulator answers master then slave, so once the last expected one is in, any
        earlier one that was sent is in too."""
        self.send(P.SYNC, (P.sync_counter(self.k),))
        self.k += 1
        t_sync = time.monotonic()
        got: dict = {}
        end = t_sync + timeout
        while not all(n in got for n in expect):
            left = end - time.monotonic()
            m = self.bus.recv(max(left, 0)) if left > 0 else None
            if m is None:
                break
            node = m.arbitration_id - P.TPDO1_BASE
            if 1 <= node <= 127 and m.dlc == 8:
                sw, enc, echo, force = P.unpack_tpdo(m.data)
                got[node] = (sw, enc, force, time.monotonic() - t_sync)
                self.echoes.append((P.sync_counter(self.k - 1), echo))
            else:
                self.other.append(m)
        return got

    def collect(self, seconds: float) -> list[can.Message]:
        out, end = [], time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            m = self.bus.recv(left)
            if m is not None:
                out.append(m)
        self.other.extend(out)
        return out

    def emcys(self, node: int) -> list[int]:
        return [P.EMCY.unpack(m.data)[0] for m in self.other
                if m.arbitration_id == P.EMCY_BASE + node]


class Rig:
    def __init__(self, cfg=CFG, **kw):
        self.channel = f"hil-{uuid.uuid4().hex}"
        self.ebus = can.Bus(interface="virtual", channel=self.channel)
        self.ctl = Ctl(self.channel)
        self.emu = DriveEmulator(cfg, self.ebus, M, S, **kw).start()

    def enable(self, nodes=(M, S)) -> None:
        """NMT start and the enable sequence over RPDO + SYNC, as the controller does it."""
        self.ctl.nmt(P.NMT_START)
        for cw, _ in P.ENABLE_SEQUENCE:
            for n in nodes:
                self.ctl.rpdo(n, cw)
            self.ctl.sync()

    def close(self) -> None:
        self.emu.stop()
        self.ctl.bus.shutdown()
        self.ebus.shutdown()


@pytest.fixture
def rig():
    made = []

    def make(**kw):
        r = Rig(**kw)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def state(tpdo) -> str:
    return P.state_402(tpdo[0])


# ---- the third-party master ------------------------------------------------------------------


@pytest.mark.bus
@pytest.mark.slow
def test_canopen_master_reads_identity_and_decodes_tpdo_with_the_eds(rig):
    r = rig(heartbeat_ms=20)
    net = canopen.Network()
    net.connect(interface="virtual", channel=r.channel)
    try:
        nodes = [net.add_node(n, str(EDS_PATH)) for n in (M, S)]
        for node in nodes:
            assert node.sdo[0x1000].raw == 0x00020192   # CiA 402
            ident = node.sdo[0x1018]
            assert ident[1].raw == node.object_dictionary[0x1018][1].default != 0
            assert ident[2].raw == 0x402
            assert ident[3].raw == 0x00010000
            assert ident[4].raw == node.id                # serial = node id
            assert node.sdo[0x2011].raw == CFG.sensors.encoder.register_bits == 18
            assert node.sdo[0x1008].raw == "bilateral drive emulator"   # segmented upload
            assert node.sdo[0x6041].raw == P.SW_VALUE["switch on disabled"]
            node.nmt.wait_for_heartbeat(1.0)
            assert node.nmt.state == "PRE-OPERATIONAL"
        # reset node: boot-up message, as canopen expects it
        nodes[0].nmt.state = "RESET"
        nodes[0].nmt.wait_for_bootup(1.0)
        # canopen configures its TPDO decoding from the same EDS and reads the emulator's
        for node in nodes:
            node.tpdo.read(from_od=True)
        net.nmt.state = "OPERATIONAL"
        time.sleep(0.05)
        net.sync.transmit(1)
        for node in nodes:
            node.tpdo[1].wait_for_reception(1.0)
            assert node.tpdo[1]["Statusword"].raw == P.SW_VALUE["switch on disabled"]
            assert node.tpdo[1]["Encoder counter register"].raw == node.sdo[0x2012].raw
        assert nodes[0].sdo[0x2020][1].raw == 1          # SYNCs seen
        with pytest.raises(canopen.SdoAbortedError):
            nodes[0].sdo[0x6041].raw = 0x27              # statusword is read-only
    finally:
        net.disconnect()


# ---- CiA 402 ---------------------------------------------------------------------------------


@pytest.mark.bus
def test_enable_sequence_in_order_reaches_operation_enabled(rig):
    r = rig()
    c = r.ctl
    c.nmt(P.NMT_START)
    assert state(c.sync()[M]) == "switch on disabled"
    for cw, want in P.ENABLE_SEQUENCE:
        c.rpdo(M, cw, 1.0)
        got = c.sync()
        assert state(got[M]) == want
        assert state(got[S]) == "switch on disabled"   # only the node that was told
    # the output follows only once enabled
    assert r.emu.applied()[0] == 1.0 and r.emu.node_state(M)["output"] == 1.0
    # quick stop: output zero; out of it only by disable voltage
    c.rpdo(M, P.CW_QUICK_STOP, 1.0)
    assert state(c.sync()[M]) == "quick stop active"
    assert r.emu.applied()[0] == 0.0
    c.rpdo(M, P.CW_ENABLE_OPERATION, 1.0)
    assert state(c.sync()[M]) == "quick stop active"
    c.rpdo(M, P.CW_DISABLE_VOLTAGE)
    assert state(c.sync()[M]) == "switch on disabled"


@pytest.mark.parametrize("sequence", [
    (P.CW_ENABLE_OPERATION,),                       # straight to enable
    (P.CW_SWITCH_ON, P.CW_ENABLE_OPERATION),        # no shutdown first
    (P.CW_SHUTDOWN, P.CW_ENABLE_OPERATION, P.CW_ENABLE_OPERATION),   # switch on skipped
])
@pytest.mark.bus
def test_a_skipped_state_does_not_enable(rig, sequence):
    r = rig()
    r.ctl.nmt(P.NMT_START)
    for cw in sequence:
        r.ctl.rpdo(M, cw, 1.0)
        got = r.ctl.sync()
        assert state(got[M]) != "operation enabled"
    assert r.emu.applied()[0] == 0.0


@pytest.mark.bus
def test_fault_reset_is_a_rising_edge(rig):
    r = rig()
    r.enable()
    c = r.ctl
    r.emu.overcurrent(M)
    assert c.emcys(M) == [] and state(c.sync()[M]) == "fault"
    assert c.emcys(M) == [P.EMCY_OVER_CURRENT]
    c.rpdo(M, P.CW_ENABLE_OPERATION, 1.0)
    assert state(c.sync()[M]) == "fault"               # nothing but a reset leaves fault
    c.rpdo(M, P.CW_FAULT_RESET)
    assert state(c.sync()[M]) == "switch on disabled"
    assert c.emcys(M)[-1] == P.EMCY_NO_ERROR           # CiA 301 error reset
    r.emu.overcurrent(M)
    c.rpdo(M, P.CW_FAULT_RESET)                         # bit 7 held high: no edge
    assert state(c.sync()[M]) == "fault"
    c.rpdo(M, 0)
    c.sync()
    c.rpdo(M, P.CW_FAULT_RESET)
    assert state(c.sync()[M]) == "switch on disabled"
    # and by SDO, which acts at once
    r.emu.overcurrent(S)
    net = canopen.Network()
    net.connect(interface="virtual", channel=r.channel)
    try:
        node = net.add_node(S, str(EDS_PATH))
        assert P.state_402(node.sdo[0x6041].raw) == "fault"
        assert node.sdo[0x603F].raw == P.EMCY_OVER_CURRENT
        node.sdo[0x6040].raw = P.CW_FAULT_RESET
        assert P.state_402(node.sdo[0x6041].raw) == "switch on disabled"
        for cw, want in P.ENABLE_SEQUENCE:
            node.sdo[0x6040].raw = cw
            assert P.state_402(node.sdo[0x6041].raw) == want
    finally:
        net.disconnect()


def test_state_machine_table():
    sod, rtso, so, oe = ("switch on disabled", "ready to switch on", "switched on",
                         "operation enabled")
    assert next_state(sod, 0x06) == rtso and next_state(rtso, 0x07) == so
    assert next_state(so, 0x0F) == oe and next_state(oe, 0x07) == so
    assert next_state(oe, 0x06) == rtso and next_state(oe, 0x00) == sod
    assert next_state(sod, 0x0F) == sod and next_state(sod, 0x07) == sod
    assert next_state(rtso, 0x0F) == rtso
    assert next_state(oe, 0x02) == "quick stop active" and next_state(so, 0x02) == sod
    assert next_state(oe, 0x8F) == oe and next_state("fault", 0x06) == "fault"


# ---- lock-step -------------------------------------------------------------------------------


@pytest.mark.bus
def test_lockstep_reproduces_the_in_process_run(rig):
    """300 periods by hand: SYNC, both TPDOs, both RPDOs with the commands the in-process run
    applied.  The plant must be the simulator's, bit for bit (the wire's 1 uV is the sim
    drive's resolution too)."""
    cfg = config.load("paper-experiment", [
        "controller.actuation=next_sample", "plant.master.q0=0.5",
        "operator.force.points=[[0,0],[0.3,0],[0.31,2.0],[0.9,2.0]]"])
    n = 300
    rows = sim.run(cfg, n_periods=n)
    col = {(f, s): record.index(f, s) for f in ("q", "enc_reg", "applied", "f_meas")
           for s in record.SIDES}
    assert abs(rows[:, col["applied", "master"]]).max() > 0.1    # the commands do something
    r = rig(cfg=cfg, history=n)
    c = r.ctl
    c.nmt(P.NMT_START)
    net = canopen.Network()
    net.connect(interface="virtual", channel=r.channel)
    try:
        for node_id in (M, S):   # enable by SDO: no SYNC, so the plant is still at t = 0
            node = net.add_node(node_id, str(EDS_PATH))
            for cw, _ in P.ENABLE_SEQUENCE:
                node.sdo[0x6040].raw = cw
    finally:
        net.disconnect()
    for k in range(n):
        for node_id, side in ((M, "master"), (S, "slave")):
            c.rpdo(node_id, P.CW_ENABLE_OPERATION, rows[k, col["applied", side]])
        got = c.sync()
        kk, t, out = r.emu.history[-1]
        assert kk == k and t == k * cfg.period
        for i, (node_id, side) in enumerate(((M, "master"), (S, "slave"))):
            assert state(got[node_id]) == "operation enabled"
            assert got[node_id][1] == rows[k, col["enc_reg", side]], (k, side)
            assert abs(out[6 * i + 2] - rows[k, col["q", side]]) <= 1e-9, (k, side)
            force = got[node_id][2] / P.FORCE_MV_PER_UNIT * cfg.sensors.force.sensitivity
            assert abs(force - rows[k, col["f_meas", side]]) <= 1e-12, (k, side)
    cnt = r.emu.totals()
    assert cnt["syncs"] == n and cnt["tpdos_sent"] == 2 * n and cnt["rpdos_received"] == 2 * n
    assert cnt["sync_counter_errors"] == 0 and cnt["rpdo_counter_errors"] == 0


@pytest.mark.bus
def test_rpdo_acts_at_the_next_sync_not_the_current_one(rig):
    r = rig(history=10)
    r.enable()                               # SYNCs 0..2 at rest, zero command
    c, u = r.ctl, 2.0
    q0 = r.emu.history[-1][2][2]
    c.rpdo(M, P.CW_ENABLE_OPERATION, u)      # received between SYNC 2 and 3
    assert r.emu.applied()[0] == 0.0
    c.sync()                                 # SYNC 3: plant advanced over [t2, t3] with 0
    q3 = r.emu.history[-1][2][2]
    assert q3 == q0
    assert r.emu.applied()[0] == u           # ... and from t3 on with u
    c.sync()                                 # SYNC 4
    q4 = r.emu.history[-1][2][2]
    # the plant alone, driven as it must be: zero over [t0, t3], u over [t3, t4]
    ref = _rt.Plant(model.loop_spec(CFG))
    zero, cmd = array.array("d", [0.0, 0.0]), array.array("d", [u, 0.0])
    out = array.array("d", bytes(8 * 12))
    for k in range(5):
        if k:
            ref.advance((k - 1) * T, cmd if k == 4 else zero, -1)
        ref.sense(k * T, out)
    assert q4 > q0 and q4 == out[2]


# ---- watchdog --------------------------------------------------------------------------------


@pytest.mark.parametrize("watchdog_ms", [50, 48])   # 16.7 periods and exactly 16
@pytest.mark.bus
def test_watchdog_trips_once_within_the_timeout(rig, watchdog_ms):
    r = rig(watchdog_ms=watchdog_ms)
    r.enable()
    c = r.ctl
    for _ in range(5):
        c.rpdo(M, P.CW_ENABLE_OPERATION, 1.0)
        c.rpdo(S, P.CW_ENABLE_OPERATION, -1.0)
        c.sync()
    assert r.emu.applied() == [1.0, -1.0]
    k_last = c.k          # the last RPDOs were taken over at SYNC k_last - 1
    trip = {}
    for _ in range(40):
        k = c.k
        got = c.sync()
        for node in (M, S):
            if node not in trip and state(got[node]) == "fault":
                trip[node] = k
    for node in (M, S):
        missing_s = (trip[node] - (k_last - 1)) * T
        assert watchdog_ms / 1000 < missing_s <= watchdog_ms / 1000 + T + 1e-12
        assert c.emcys(node) == [P.EMCY_RPDO_TIMEOUT]
        assert r.emu.node_state(node)["output"] == 0.0
    assert r.emu.applied() == [0.0, 0.0]
    assert r.emu.totals()["watchdog_trips"] == 2
    assert [c["watchdog_trips"] for c in r.emu.counters().values()] == [1, 1]


@pytest.mark.bus
def test_watchdog_on_the_wall_clock_needs_no_sync(rig):
    r = rig(lockstep=False, watchdog_ms=40)
    r.enable()
    c = r.ctl
    c.rpdo(M, P.CW_ENABLE_OPERATION, 1.0)
    c.rpdo(S, P.CW_ENABLE_OPERATION, 1.0)
    t0 = time.monotonic()
    c.sync()                                   # then the controller dies: no SYNC, no RPDO
    m, end = None, t0 + 1.0
    while time.monotonic() < end:
        m = c.bus.recv(end - time.monotonic())
        if m is not None and m.arbitration_id == P.EMCY_BASE + M:
            break
    assert m is not None and P.EMCY.unpack(m.data)[0] == P.EMCY_RPDO_TIMEOUT
    assert 0.040 <= time.monotonic() - t0 < 0.040 + 0.1
    assert r.emu.node_state(M)["state"] == "fault" and r.emu.applied() == [0.0, 0.0]


@pytest.mark.bus
def test_watchdog_leaves_a_disabled_drive_alone(rig):
    r = rig(watchdog_ms=30)
    r.enable()
    c = r.ctl
    c.rpdo(M, P.CW_SHUTDOWN)                   # how bilateral run ends: disable, then silence
    c.rpdo(S, P.CW_ENABLE_OPERATION)
    c.sync()
    for _ in range(20):
        got = c.sync()
    assert state(got[M]) == "ready to switch on" and c.emcys(M) == []
    assert state(got[S]) == "fault" and c.emcys(S) == [P.EMCY_RPDO_TIMEOUT]


@pytest.mark.bus
def test_wall_clock_advances_by_real_time(rig):
    r = rig(lockstep=False, history=10)
    c = r.ctl
    c.nmt(P.NMT_START)
    sent = []
    for _ in range(6):
        sent.append(time.monotonic())
        c.sync()
        time.sleep(0.010)
    ts = [t for _, t, _ in r.emu.history]
    h = T / CFG.environment.substeps
    assert ts[0] == 0.0
    assert all(abs(t / h - round(t / h)) < 1e-6 for t in ts)        # whole sub-steps
    # the plant's clock follows the wall's between SYNCs (about 10 ms each, not T): each of its
    # steps is the time between the SYNCs' sends, to the path's latency.  Against the sends,
    # not a fixed 10 ms: a host pause (this VM's are 1-30 ms) stretches a gap on both clocks
    plant = [b - a for a, b in itertools.pairwise(ts)]
    wall = [b - a for a, b in itertools.pairwise(sent)]
    assert all(p > 0.008 and abs(p - w) < 0.005 for p, w in zip(plant, wall, strict=True)), (
        plant, wall)
    assert abs(ts[-1] - (sent[-1] - sent[0])) < 0.005


# ---- NMT and heartbeat -----------------------------------------------------------------------


@pytest.mark.bus
@pytest.mark.slow
def test_heartbeat_at_the_configured_period_and_nmt_stop_silences_pdos(rig):
    r = rig(heartbeat_ms=20)
    c = r.ctl

    def beats(seconds):
        frames = c.collect(seconds)
        return {n: [(m.timestamp, m.data[0]) for m in frames
                    if m.arbitration_id == P.HEARTBEAT_BASE + n] for n in (M, S)}

    hb = beats(0.3)
    for n in (M, S):
        gaps = [b[0] - a[0] for a, b in itertools.pairwise(hb[n][1:])]
        assert len(gaps) >= 8 and abs(statistics.median(gaps) - 0.020) < 0.004
        assert hb[n][0][1] == P.HB_BOOTUP                       # power-on
        assert {s for _, s in hb[n][1:]} == {P.HB_PRE_OPERATIONAL}
    assert c.sync(timeout=0.05) == {}                 # pre-operational: no PDO
    c.nmt(P.NMT_START)
    assert set(c.sync()) == {M, S}
    assert beats(0.05)[M][-1][1] == P.HB_OPERATIONAL
    c.nmt(P.NMT_STOP, M)
    got = c.sync(expect=(S,))
    assert set(got) == {S}                            # node 1's TPDO silenced
    assert beats(0.05)[M][-1][1] == P.HB_STOPPED
    c.nmt(P.NMT_START, M)
    assert set(c.sync()) == {M, S}
    # 0x1017 by SDO changes the period
    net = canopen.Network()
    net.connect(interface="virtual", channel=r.channel)
    try:
        net.add_node(S, str(EDS_PATH)).sdo[0x1017].raw = 50
    finally:
        net.disconnect()
    hb = beats(0.4)
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(hb[S])]
    assert abs(statistics.median(gaps) - 0.050) < 0.006
    # reset node: boot-up, then pre-operational heartbeats
    c.nmt(P.NMT_RESET_NODE, M)
    hb = beats(0.1)
    assert hb[M][0][1] == P.HB_BOOTUP and hb[M][-1][1] == P.HB_PRE_OPERATIONAL


# ---- fault injection -------------------------------------------------------------------------


@pytest.mark.bus
@pytest.mark.slow
def test_each_fault_injection_is_observable_on_the_bus(rig):
    r = rig(heartbeat_ms=20, watchdog_ms=0)
    c, emu = r.ctl, r.emu
    r.enable()
    # drop the next 3 TPDOs of the master
    emu.drop_tpdos(M, 3)
    assert [set(c.sync(expect=(S,))) for _ in range(4)] == [{S}] * 3 + [{M, S}]
    # delay: the master's TPDO 5 ms late on every SYNC, the slave's not.  A host pause only
    # adds latency, so the master's is late in every try; the slave's and the undelayed
    # master's are on time in at least one of three (a pause of the VM can make one late)
    emu.delay_tpdos(M, 5000)
    tries = [c.sync() for _ in range(3)]
    assert all(got[M][3] >= 0.005 for got in tries), tries
    assert any(got[S][3] < 0.005 for got in tries), tries
    emu.delay_tpdos(M, 0)
    assert any(c.sync()[M][3] < 0.005 for _ in range(3))
    # wrong DLC
    emu.malformed(M, "dlc", dlc=5)
    c.sync(expect=(S,))
    c.collect(0.02)
    bad = [m for m in c.other if m.arbitration_id == P.TPDO1_BASE + M]
    assert len(bad) == 1 and bad[0].dlc == 5
    # garbage id instead of the TPDO
    emu.malformed(M, "id", id=0x6EF)
    assert set(c.sync(expect=(S,))) == {S}
    c.collect(0.02)
    assert [m.dlc for m in c.other if m.arbitration_id == 0x6EF] == [8]
    # over-current
    emu.overcurrent(S)
    c.collect(0.02)
    assert c.emcys(S) == [P.EMCY_OVER_CURRENT]
    assert state(c.sync()[S]) == "fault" and emu.applied()[1] == 0.0
    # silent: no TPDO, no heartbeat, no SDO
    emu.silence(M)
    assert set(c.sync(expect=(S,))) == {S}
    frames = c.collect(0.1)
    assert not [m for m in frames if m.arbitration_id & 0x7F == M]
    net = canopen.Network()
    net.connect(interface="virtual", channel=r.channel)
    try:
        node = net.add_node(M, str(EDS_PATH))
        node.sdo.RESPONSE_TIMEOUT = 0.1
        with pytest.raises(canopen.sdo.SdoCommunicationError):
            node.sdo[0x1018][4].raw  # noqa: B018  reading .raw is the SDO upload that must fail
        emu.recover(M)
        assert node.sdo[0x1018][4].raw == M
    finally:
        net.disconnect()
    assert set(c.sync()) == {M, S}
    assert any(m.arbitration_id == P.HEARTBEAT_BASE + M for m in c.collect(0.05))
    cnt = emu.counters()[M]
    assert cnt["tpdos_dropped"] == 3 and cnt["tpdos_malformed"] == 2 and cnt["tpdos_delayed"] == 3


@pytest.mark.bus
def test_silent_node_times_out_its_watchdog_without_a_word(rig):
    r = rig(watchdog_ms=30)
    r.enable()
    c = r.ctl
    r.emu.silence(S)
    for _ in range(15):
        c.rpdo(M, P.CW_ENABLE_OPERATION)
        c.rpdo(S, P.CW_ENABLE_OPERATION, 1.0)     # never heard
        c.sync(expect=(M,))
    st = r.emu.node_state(S)
    assert st["state"] == "fault" and st["output"] == 0.0
    assert c.emcys(S) == []                        # off the bus: no EMCY either
    assert r.emu.counters()[S]["rpdos_ignored"] == 15


@pytest.mark.bus
def test_control_socket_takes_json_lines(rig, tmp_path):
    r = rig()
    r.enable()
    path = str(tmp_path / "hil.sock")
    server = ControlServer(r.emu, path)
    try:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.connect(path)
        f = s.makefile("rwb")

        def ask(req):
            f.write((json.dumps(req) + "\n").encode())
            f.flush()
            return json.loads(f.readline())

        assert ask({"cmd": "drop", "node": S, "n": 2}) == {"ok": True}
        assert set(r.ctl.sync(expect=(M,))) == {M}
        assert not ask({"cmd": "drop", "node": 9})["ok"]
        assert not ask({"cmd": "frobnicate"})["ok"]
        assert ask({"cmd": "clear"}) == {"ok": True}
        assert set(r.ctl.sync()) == {M, S}
        reply = ask({"cmd": "counters"})
        assert reply["ok"] and reply["counters"][str(S)]["tpdos_dropped"] == 1
        assert reply["totals"]["tpdos_dropped"] == 1 and reply["totals"]["syncs"] == 5
        assert ask({"cmd": "state"})["nodes"][str(M)]["state"] == "operation enabled"
        f.close()
        s.close()
    finally:
        server.close()
    assert not os.path.exists(path)


# ---- the command line and the cross-process bus --------------------------------------------


@pytest.mark.bus
def test_main_rejects_bad_input(capsys):
    assert main(["--help"]) == 0
    assert main(["no-such-preset", "--interface", "virtual"]) == 2
    assert main(["--nodes", "1"]) == 2
    assert main(["--nodes", "3,3", "--interface", "virtual", "--channel", "x"]) == 2
    err = capsys.readouterr().err
    assert "unknown preset" in err and "--nodes" in err and "distinct" in err





@pytest.mark.skipif(bool(bilateral_bus_unavailable()), reason=bilateral_bus_unavailable() or "-")
@pytest.mark.bus
@pytest.mark.slow
def test_emulator_in_a_subprocess_over_the_bilateral_bus(tmp_path):
    channel = f"hil-{uuid.uuid4().hex[:8]}"
    ctl_path = str(tmp_path / "ctl.sock")
    code = textwrap.dedent(f"""
        import sys
        from bilateral.hil.can_emulator import main
        sys.exit(main(["paper-experiment", "--interface", "bilateral", "--channel", {channel!r},
                       "--heartbeat-ms", "20", "--control", {ctl_path!r}]))
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE)
    bus = can.Bus(interface="bilateral", channel=channel)
    try:
        end = time.monotonic() + 10
        while not os.path.exists(ctl_path) and time.monotonic() < end:
            time.sleep(0.05)
        frames = []
        while time.monotonic() < end and not any(
                m.arbitration_id == P.HEARTBEAT_BASE + S for m in frames):
            m = bus.recv(0.5)
            frames += [m] if m else []
        bus.send(can.Message(arbitration_id=P.NMT, data=[P.NMT_START, 0], is_extended_id=False))
        time.sleep(0.05)

        def sync(k):
            bus.send(can.Message(arbitration_id=P.SYNC, data=[P.sync_counter(k)],
                                 is_extended_id=False))
            got, end = {}, time.monotonic() + 2
            while len(got) < 2 and time.monotonic() < end:
                m = bus.recv(0.5)
                if m is not None and m.arbitration_id in (0x180 + M, 0x180 + S):
                    got[m.arbitration_id - 0x180] = P.unpack_tpdo(m.data)
            return got

        assert set(sync(0)) == {M, S}
        assert ctl_client.request(ctl_path, {"cmd": "drop", "node": 1, "n": 1}) == {"ok": True}
        assert set(sync(1)) == {S}
        assert set(sync(2)) == {M, S}
    finally:
        bus.shutdown()
        proc.terminate()
        _, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err.decode()
    assert b"3 SYNCs" in err


def _c_can_driver_missing() -> str:
    why = bilateral_bus_unavailable()
    if why:
        return why
    if not hasattr(_rt.Loop, "attach_can"):
        return "the C loop has no can driver (Loop.attach_can) in this build"
    return ""


@pytest.mark.skipif(bool(_c_can_driver_missing()), reason=_c_can_driver_missing() or "-")
@pytest.mark.bus
@pytest.mark.slow
def test_c_loop_over_the_bus_is_the_in_process_run(tmp_path):
    """The whole contract at once: the C loop's can driver, lock-step, against `bilateral hil`
    in another process, closes the same loop bit for bit as the in-process simulation."""
    channel = f"hil-{uuid.uuid4().hex[:8]}"
    sets = ["controller.actuation=next_sample", "plant.master.q0=0.5",
            "operator.force.points=[[0,0],[0.5,0],[0.6,3.0],[2,3.0]]"]
    code = ("import sys\nfrom bilateral.hil.can_emulator import main\n"
            f"sys.exit(main(['paper-experiment', '--interface', 'bilateral', '--channel', "
            f"{channel!r}] + [a for s in {sets!r} for a in ('--set', s)]))")
    proc = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE)
    try:
        probe = can.Bus(interface="bilateral", channel=channel)
        seen, end = set(), time.monotonic() + 10
        while seen != {M, S} and time.monotonic() < end:
            m = probe.recv(0.2)
            if m is not None and m.arbitration_id - P.HEARTBEAT_BASE in (M, S):
                seen.add(m.arbitration_id - P.HEARTBEAT_BASE)
        probe.shutdown()
        n = 600
        cfg = config.load("paper-experiment",
                          sets + ["driver=can", "can.interface=bilateral",
                                  f"can.channel={channel}"])
        over_can = sim.run(cfg, n_periods=n)
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=10)
    in_process = sim.run(config.load("paper-experiment", sets), n_periods=n)
    assert over_can[:, record.index("fault")].max() == 0
    for f in ("enc_reg", "q_meas", "v_est", "tau", "command", "f_meas"):
        for side in record.SIDES:
            i = record.index(f, side)
            assert (over_can[:, i] == in_process[:, i]).all(), (f, side)
    assert abs(in_process[:, record.index("q_meas", "slave")]).max() > 0.1
    assert f"{n} SYNCs".encode() in err


# ---- the C path (rt_ext/can_emu.c) against this module's Python path ------------------------

def _scripted_run(c_path: bool, heartbeat_ms: int = 0) -> tuple[list, dict, dict, list]:
    """One lock-step session over the bilateral bus, driven frame by frame: enable, commands
    (some past the saturation), a short RPDO, a wrong RPDO counter, the watchdog running out,
    a fault reset, SDO reads in the middle, NMT stop and a SYNC after it.  Every frame the
    drives send is collected in order; an SDO upload answered by the Python path, which follows
    every earlier frame, closes each step, so the collection is complete and deterministic."""
    channel = f"cp{uuid.uuid4().hex[:8]}"
    ebus = can.Bus(interface="bilateral", channel=channel)
    cbus = can.Bus(interface="bilateral", channel=channel)
    emu = DriveEmulator(CFG, ebus, M, S, lockstep=True, watchdog_ms=9,
                        heartbeat_ms=heartbeat_ms, c_path=c_path)
    got: list[tuple[int, bytes]] = []
    k = 0

    def send(can_id, data):
        cbus.send(can.Message(arbitration_id=can_id, data=bytes(data), is_extended_id=False))

    def barrier(node=M):
        send(P.SDO_RX_BASE + node, (0x40, 0x41, 0x60, 0, 0, 0, 0, 0))   # upload 0x6041
        while True:
            m = cbus.recv(5.0)
            assert m is not None, "the emulator stopped answering"
            got.append((m.arbitration_id, bytes(m.data)))
            if m.arbitration_id == P.SDO_TX_BASE + node:
                return

    def sync():
        nonlocal k
        send(P.SYNC, (P.sync_counter(k),))
        k += 1

    def rpdo(node, cw, u, counter=None):
        c = P.sync_counter(k - 1) if counter is None else counter
        send(P.RPDO1_BASE + node, P.RPDO1.pack(cw, P.quantize_command(u), c))

    try:
        emu.start()
        barrier()
        send(P.NMT, (P.NMT_START, 0))
        for cw, _ in P.ENABLE_SEQUENCE:
            for n in (M, S):
                rpdo(n, cw, 0.0)
            sync()
        barrier()
        for i in range(60):
            rpdo(M, P.CW_ENABLE_OPERATION, 7.0 * ((i % 13) / 6.0 - 1.0))
            rpdo(S, P.CW_ENABLE_OPERATION, -0.37 * i + 3.0,
                 counter=0 if i == 20 else None)          # one wrong counter
            if i == 30:
                send(P.RPDO1_BASE + S, b"\x0f\x00\x01")    # short: EMCY 0x8210
            sync()
            if i % 20 == 0:
                barrier(S)
        barrier()
        for _ in range(8):                                 # the slave's RPDOs stop
            rpdo(M, P.CW_ENABLE_OPERATION, 1.5)
            sync()
        barrier()
        for cw in (P.CW_FAULT_RESET, *[c for c, _ in P.ENABLE_SEQUENCE]):
            rpdo(M, P.CW_ENABLE_OPERATION, 0.5)
            rpdo(S, cw, 0.0)
            sync()
        barrier()
        for _ in range(5):
            rpdo(M, P.CW_ENABLE_OPERATION, -2.0)
            rpdo(S, P.CW_ENABLE_OPERATION, 2.0)
            sync()
        send(P.NMT, (P.NMT_STOP, M))                        # a stopped node answers no SDO
        sync()
        barrier(S)
        # the emulator takes the C path back up right after answering the SDO
        end = time.monotonic() + 10.0
        while not (engaged := emu._fast is not None and emu._fast.engaged()) and c_path \
                and time.monotonic() < end:
            time.sleep(0.01)
        counters, totals = emu.counters(), emu.totals()
        states = [emu.node_state(n) for n in (M, S)]
    finally:
        emu.stop()
        cbus.shutdown()
        ebus.shutdown()
    assert engaged == c_path
    for key in ("sync_work_us_mean", "sync_work_us_max"):
        totals.pop(key)
    return got, counters, totals, states


@pytest.mark.skipif(bool(bilateral_bus_unavailable()), reason=bilateral_bus_unavailable())
def test_c_path_sends_what_the_python_path_sends_frame_for_frame():
    """The C path (SYNC, RPDO, the drive model, the plant) against DriveEmulator's own Python
    path, the reference: the same frames in the same order (TPDOs with the plant's encoder and
    force bits, EMCYs, SDO answers), the same counters and drive states."""
    ref = _scripted_run(c_path=False)
    fast = _scripted_run(c_path=True)
    frames = ref[0]
    tpdos = [f for f in frames if P.TPDO1_BASE < f[0] < P.TPDO1_BASE + 0x80]
    emcys = [P.EMCY.unpack(f[1])[0] for f in frames if f[0] == P.EMCY_BASE + S]
    # the scenario did what it says, on the reference path
    assert len(tpdos) == 2 * (3 + 60 + 8 + 4 + 5) + 1
    assert emcys == [0x8210, P.EMCY_RPDO_TIMEOUT, P.EMCY_NO_ERROR]
    assert len({f[1][2:5] for f in tpdos}) > 50             # the plant moved
    assert ref[1][S]["rpdo_counter_errors"] == 1 and ref[1][S]["watchdog_trips"] == 1
    assert fast[0] == frames
    assert fast[1:] == ref[1:]


_HB_ORDER = {P.HB_BOOTUP: 0, P.HB_PRE_OPERATIONAL: 1, P.HB_OPERATIONAL: 2, P.HB_STOPPED: 3}


def _split_heartbeats(frames: list) -> tuple[list, dict]:
    hb = {n: [f[1][0] for f in frames if f[0] == P.HEARTBEAT_BASE + n] for n in (M, S)}
    return [f for f in frames if not P.HEARTBEAT_BASE < f[0] < P.HEARTBEAT_BASE + 0x80], hb


@pytest.mark.skipif(bool(bilateral_bus_unavailable()), reason=bilateral_bus_unavailable())
def test_c_path_sends_what_the_python_path_sends_with_heartbeats_on():
    """The same session with 1 ms heartbeats (wall-clock timers, on whichever path has the
    state at the time): every other frame the same, in the same order, as without them, the
    counters and states the same but for the number of heartbeats, and each node's heartbeats
    on both paths saying the NMT states it went through, in order (none after the last).
    When a heartbeat falls relative to the other frames is the wall clock's: not compared."""
    ref = _scripted_run(c_path=False, heartbeat_ms=1)
    fast = _scripted_run(c_path=True, heartbeat_ms=1)
    ref_frames, ref_hb = _split_heartbeats(ref[0])
    fast_frames, fast_hb = _split_heartbeats(fast[0])
    assert fast_frames == ref_frames
    assert ref_frames == _split_heartbeats(_scripted_run(c_path=False)[0])[0]
    for run in (ref, fast):
        for node in (M, S):
            assert run[1][node].pop("heartbeats_sent") > 0
        run[2].pop("heartbeats_sent")
    assert fast[1:] == ref[1:]
    for hb in (ref_hb, fast_hb):
        for node, last in ((M, P.HB_STOPPED), (S, P.HB_OPERATIONAL)):
            ranks = [_HB_ORDER[b] for b in hb[node]]
            assert ranks == sorted(ranks), (node, hb[node])
            # the last one may precede the NMT stop's effect by up to a period
            assert P.HB_OPERATIONAL in hb[node] and ranks[-1] <= _HB_ORDER[last], (node, hb[node])


# ---- _rt.CanEmu on its own, over a socket pair ------------------------------------------------

class _Bare:
    """A DriveEmulator's state (both drives operational, a session started) handed to a bare
    _rt.CanEmu on one end of a SOCK_SEQPACKET pair (struct can_frame datagrams, as the vbus's
    data socket); the test is the bus on the other end."""

    def __init__(self, plant: _rt.Plant | None = None):
        from bilateral.hil.can_emulator import _drive_state
        self.bus = can.Bus(interface="virtual", channel=f"bare{uuid.uuid4().hex[:8]}")
        self.emu = DriveEmulator(CFG, self.bus, M, S, lockstep=True, watchdog_ms=0,
                                 heartbeat_ms=0, c_path=False)
        if plant is not None:
            self.emu.plant._plant = plant
        self.emu.plant.started = True
        for d in self.emu.drives:
            d.nmt = P.HB_OPERATIONAL
        self.ours, self.peer = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self.peer.settimeout(5.0)
        self.fast = _rt.CanEmu(self.emu.plant.c_plant, self.ours.fileno(),
                               [(d.node_id, d.index) for d in self.emu.drives], CFG.joints,
                               True, T, self.emu.plant.substep, self.emu.saturation, 0)
        self.fast.start()
        self.fast.engage(self.emu._emu_state(), [_drive_state(d) for d in self.emu.drives])

    def send(self, can_id: int, data: bytes = b"") -> None:
        self.peer.send(P.CAN_FRAME.pack(can_id, len(data), data))

    def recv(self) -> tuple[int, bytes]:
        can_id, dlc, data = P.CAN_FRAME.unpack(self.peer.recv(72))
        return can_id, data[:dlc]

    def close(self) -> None:
        self.fast.stop()
        self.ours.close()
        self.peer.close()
        self.bus.shutdown()


@pytest.fixture
def bare():
    made: list[_Bare] = []

    def make(**kw) -> _Bare:
        made.append(_Bare(**kw))
        return made[-1]
    yield make
    for b in made:
        b.close()


def _tpdo_ids() -> set[int]:
    return {P.TPDO1_BASE + M, P.TPDO1_BASE + S}


def test_c_path_keeps_its_own_fd(bare):
    """The C thread reads and sends on its own dup of the bus fd: the caller's fd closed (and
    its number taken by another socket) does not reach the thread."""
    b = bare()
    b.ours.close()                                     # the bus's owner shuts it down
    other, other_peer = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        b.send(P.SYNC, bytes([P.sync_counter(0)]))
        assert {b.recv()[0] for _ in range(2)} == _tpdo_ids()
        other_peer.setblocking(False)
        with pytest.raises(BlockingIOError):            # nothing went to the new socket
            other_peer.recv(72)
        assert b.fast.engaged()
    finally:
        other.close()
        other_peer.close()


def test_c_path_drops_frames_python_ignores_and_hands_off_the_rest(bare):
    """A standard id nobody here handles is dropped in C, uncounted, as _dispatch drops it; NMT,
    this emulator's SDO requests and CAN FD frames are handed off to Python."""
    b = bare()
    b.send(0x123, b"\x01\x02")                          # nobody's
    b.send(P.SDO_RX_BASE + 77, bytes(8))                # another node's SDO
    b.send(P.SYNC, bytes([P.sync_counter(0)]))
    assert {b.recv()[0] for _ in range(2)} == _tpdo_ids()  # read past both, not stopped
    assert b.fast.engaged()
    emu, _, frame, why = b.fast.disengage()
    assert (frame, why) == (None, 0)
    assert emu["frames_ignored"] == 0 and emu["syncs"] == 1
    for frame in (P.CAN_FRAME.pack(P.NMT, 2, bytes([P.NMT_STOP, 0]) + bytes(6)),
                  P.CAN_FRAME.pack(P.SDO_RX_BASE + S, 8, bytes(8)),
                  struct.pack("<IBBxx64s", P.RPDO1_BASE + M, 12, 0, bytes(range(12)))):
        b.fast.engage(emu, b.fast.snapshot()[1])
        b.peer.send(frame)
        assert b.fast.wait(5.0)
        emu, _, got, why = b.fast.disengage()
        assert (got, why) == (frame, 1)


def test_c_path_engage_refuses_an_engaged_emulator_and_a_stopped_thread(bare):
    b = bare()
    emu, drives = b.fast.snapshot()
    with pytest.raises(RuntimeError, match="engaged already"):
        b.fast.engage(emu, drives)
    b.send(P.NMT, bytes([P.NMT_START, 0]))               # handed off: it waits
    assert b.fast.wait(5.0)
    with pytest.raises(RuntimeError, match="engaged already"):
        b.fast.engage(emu, drives)
    _, _, frame, why = b.fast.disengage()               # the frame was not lost
    assert why == 1 and P.CAN_FRAME.unpack(frame)[0] == P.NMT
    assert b.fast.disengage() is None                   # not engaged: nothing to take back
    b.fast.engage(emu, drives)
    b.fast.stop()                                        # the thread exits with the state
    assert not b.fast.alive()
    emu2, _, frame, why = b.fast.disengage()
    assert (frame, why) == (None, 2) and emu2["k"] == emu["k"]
    with pytest.raises(RuntimeError, match="not running"):
        b.fast.engage(emu, drives)
    with pytest.raises(RuntimeError, match="stopped"):
        b.fast.start()


def test_c_path_holds_its_plant():
    """Plant.__init__ (which frees the plant) is refused while a CanEmu integrates it."""
    spec = model.loop_spec(CFG)
    plant = _rt.Plant(spec)
    a, c = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        with pytest.raises(ValueError, match="n_joints"):
            _rt.CanEmu(plant, a.fileno(), [(1, 0), (2, 1), (3, 2), (4, 3)], 2, True, T, T / 10,
                       None)
        with pytest.raises(TypeError):
            _rt.CanEmu(plant, a.fileno(), [(1, 0), (2, 1)], 1, True, T, T / 10, "5")
        fast = _rt.CanEmu(plant, a.fileno(), [(1, 0), (2, 1)], 1, True, T, T / 10, None)
        fast.start()
        with pytest.raises(RuntimeError, match="CanEmu integrates it"):
            plant.__init__(spec)
        fast.stop()
        plant.__init__(spec)                            # released
    finally:
        a.close()
        c.close()


def _nan_plant() -> _rt.Plant:
    spec = model.loop_spec(CFG)
    spec["profile_f"] = [math.nan] * len(spec["profile_f"])   # the master's force sensor: NaN
    return _rt.Plant(spec)


def test_c_path_stops_a_sync_with_a_non_finite_force_where_python_raises(bare):
    b = bare(plant=_nan_plant())
    b.send(P.SYNC, bytes([P.sync_counter(0)]))
    assert b.fast.wait(5.0)
    emu, drives, frame, why = b.fast.disengage()
    assert why == 3 and frame is None and math.isnan(emu["bad_force"])
    assert emu["syncs"] == 1 and [d["tpdos_sent"] for d in drives] == [0, 0]
    with pytest.raises(ValueError) as c_err:
        P.quantize_force(emu["bad_force"])
    # the Python path on the same plant
    b.emu.plant._plant = _nan_plant()
    with pytest.raises(ValueError) as py_err:
        b.emu._on_sync(bytes([P.sync_counter(0)]), time.monotonic())
    assert str(c_err.value) == str(py_err.value)
    assert b.emu.counts["syncs"] == 1 and [d.counts["tpdos_sent"] for d in b.emu.drives] == [0, 0]


def _nan_session(c_path: bool) -> tuple[BaseException | None, list, bool]:
    """NMT start, then one SYNC on a plant whose master force reading is NaN: what run()
    raises, the frames the drives sent, whether the C path had the SYNC."""
    channel = f"nan{uuid.uuid4().hex[:8]}"
    ebus = can.Bus(interface="bilateral", channel=channel)
    cbus = can.Bus(interface="bilateral", channel=channel)
    emu = DriveEmulator(CFG, ebus, M, S, lockstep=True, watchdog_ms=0, heartbeat_ms=0,
                        c_path=c_path)
    emu.plant._plant = _nan_plant()
    raised: list[BaseException] = []
    got: list[tuple[int, bytes]] = []

    def run():
        try:
            emu.run()
        except Exception as e:  # noqa: BLE001 (the outcome under test)
            raised.append(e)

    def send(can_id, data):
        cbus.send(can.Message(arbitration_id=can_id, data=bytes(data), is_extended_id=False))

    t = threading.Thread(target=run, daemon=True)
    t.start()
    try:
        send(P.NMT, (P.NMT_START, 0))
        send(P.SDO_RX_BASE + M, (0x40, 0x41, 0x60, 0, 0, 0, 0, 0))    # after the NMT
        while (m := cbus.recv(5.0)) is not None:
            got.append((m.arbitration_id, bytes(m.data)))
            if m.arbitration_id == P.SDO_TX_BASE + M:
                break
        end = time.monotonic() + 10.0
        while c_path and not (emu._fast is not None and emu._fast.engaged()) \
                and time.monotonic() < end:
            time.sleep(0.01)
        in_c = emu._fast is not None and emu._fast.engaged()
        send(P.SYNC, (P.sync_counter(0),))
        t.join(10.0)
        assert not t.is_alive()
        while (m := cbus.recv(0.2)) is not None:
            got.append((m.arbitration_id, bytes(m.data)))
    finally:
        emu.stop()
        cbus.shutdown()
        ebus.shutdown()
    return (raised[0] if raised else None), got, in_c


@pytest.mark.skipif(bool(bilateral_bus_unavailable()), reason=bilateral_bus_unavailable())
def test_a_non_finite_force_ends_the_run_alike_on_both_paths():
    ref_err, ref_frames, ref_c = _nan_session(c_path=False)
    err, frames, in_c = _nan_session(c_path=True)
    assert not ref_c and in_c
    assert isinstance(ref_err, ValueError) and type(err) is type(ref_err)
    assert str(err) == str(ref_err)
    assert frames == ref_frames
    assert not [f for f in frames if P.TPDO1_BASE < f[0] < P.TPDO1_BASE + 0x80]


def test_c_path_counts_what_a_full_bus_could_not_take(bare):
    """The thread never waits for room on the bus: a TPDO the socket cannot take is dropped and
    counted in send_errors, which reaches the emulator's counters; every TPDO is either on the
    bus or counted there."""
    b = bare()
    b.ours.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
    n = 400
    for k in range(n):
        b.send(P.SYNC, bytes([P.sync_counter(k)]))
    end = time.monotonic() + 20.0
    while b.fast.snapshot()[0]["syncs"] < n and time.monotonic() < end:
        time.sleep(0.01)
    emu, drives, _, _ = b.fast.disengage()
    assert emu["syncs"] == n
    b.peer.setblocking(False)
    on_bus = 0
    while True:
        try:
            b.peer.recv(72)
        except BlockingIOError:
            break
        on_bus += 1
    assert emu["send_errors"] > 0
    assert on_bus + emu["send_errors"] == 2 * n == sum(d["tpdos_sent"] for d in drives)
    b.emu._set_state(emu, drives)
    assert b.emu.totals()["send_errors"] == emu["send_errors"]
