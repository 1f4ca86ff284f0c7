"""The `ethercat` driver: the config it needs, the process data against the CAN wire, the
set-up's identity check, and the C cyclic path on a veth pair.

The cyclic path is tested against ``FakeSegment``, a few lines of raw-socket slave written here
from the datagram format (ETG.1000.4), not the project's emulator: it answers the LRW through
a fixed process image, the AL status FPRD and the DC FRMW, and can be told to short the
working counter, drop frames, leave OP, fault a drive or send foreign frames.  The lock-step
equivalence with ``sim`` runs against the project's emulator (``_rt.EcatSlaves``) and skips,
saying why, where that is not built.
Over 400 lines: the stand-in segment and the fault tests that drive it belong together.
"""

from __future__ import annotations

import os
import socket
import struct
import subprocess
import sys
import threading
import time
import uuid

import host_pauses
import numpy as np
import pytest

from bilateral import _rt, bus, config, model, record
from bilateral.bus.ethercat import master as ecat_master
from bilateral.bus.ethercat import protocol as ep
from bilateral.errors import EXIT_BAD_INPUT, ConfigError
from bilateral.rt import faults

RIG = os.path.join(os.path.dirname(__file__), "..", "hil", "rig-ecat.yaml")


def rig(*sets):
    return config.load(RIG, list(sets))


# ---- config ------------------------------------------------------------------------------------


def test_driver_ethercat_requires_next_sample_actuation():
    with pytest.raises(ConfigError, match="next_sample"):
        rig("controller.actuation=immediate")


def test_frame_wait_must_leave_time_in_the_period():
    with pytest.raises(ConfigError, match="frame_wait_us"):
        rig("ethercat.frame_wait_us=1000")


def test_ethercat_section_at_its_defaults_is_not_written():
    cfg = config.load("paper-experiment")
    assert "ethercat" not in cfg.to_dict()
    changed = config.with_overrides(cfg, ["ethercat.frame_wait_us=400"])
    assert changed.to_dict()["ethercat"]["frame_wait_us"] == 400
    assert config.load_dict(changed.to_dict()) == changed


def test_bus_entry_locks_the_interface_and_holds_for_the_shorter_watchdog():
    cfg = rig("ethercat.sm_watchdog_ms=30")
    drv = bus.DRIVERS["ethercat"]
    assert drv.real_bus and drv.channel(cfg) == ("ethercat", "ecat0")
    assert drv.watchdog(cfg) == pytest.approx(0.030)


# ---- the process data ---------------------------------------------------------------------------


def test_process_data_is_ecat_pdo_h_and_scales_as_the_can_wire():
    from bilateral.bus.can import protocol as cp

    assert ep.RXPDO.size == _rt.ECAT_RX_BYTES and ep.TXPDO.size == _rt.ECAT_TX_BYTES
    for u in (0.0, 1.234567891, -4.9999996, 3000.0, -1e9):
        uv = ep.quantize_command(u)
        # the RxPDO's command field and the CAN RPDO's: the same integer, the same bytes
        rx = ep.pack_rxpdo(0x0F, uv)
        can = cp.RPDO1.pack(0x0F, cp.quantize_command(u), 1)
        assert rx[_rt.ECAT_RX_COMMAND:_rt.ECAT_RX_COMMAND + 4] == can[2:6]
    assert ep.expected_wkc(4) == 12
    assert "0x6064:00" in ep.markdown_table()


def test_the_docs_process_data_table_is_what_the_protocol_module_prints():
    r = subprocess.run([sys.executable, "-m", "bilateral.bus.ethercat.protocol"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    table = r.stdout.strip("\n")
    with open(os.path.join(os.path.dirname(__file__), "..", "docs", "ethercat.md")) as f:
        doc = f.read()
    assert doc.count(table) == 1, "docs/ethercat.md's table differs from `python -m " \
                                  "bilateral.bus.ethercat.protocol`; paste its output"


def test_esi_identity_of_the_shipped_file():
    vendor, product, revision, _ = ecat_master.esi_identity(ecat_master.esi_path())
    assert (vendor, product, revision) == (0x42494C41, 0x402, 0x00010000)


# ---- the set-up: a wrong identity is refused before anything is driven -------------------------


class _FakeSlave:
    def __init__(self, man, id_, rev):
        self.man, self.id, self.rev, self.name = man, id_, rev, "drive"
        self.writes = []

    def _fprd(self, reg, n):
        return (0x1001).to_bytes(n, "little")

    def add_emergency_callback(self, callback):   # pysoem's CdefSlave has it
        self.emergency_callback = callback

    def _fpwr(self, reg, data):
        self.writes.append(("reg", reg, data))

    def sdo_write(self, *a, **kw):
        self.writes.append(("sdo", a))


class _FakeSoem:
    def __init__(self, slaves):
        self.slaves = slaves

    def config_init(self):
        return len(self.slaves)


def test_wrong_identity_is_refused_with_exit_2_naming_position_and_both_values():
    cfg = rig()
    good = ecat_master.esi_identity(ecat_master.esi_path())[:3]
    slaves = [_FakeSlave(*good), _FakeSlave(good[0], good[1] + 1, good[2])]
    m = ecat_master.Master(cfg)
    m.master = _FakeSoem(slaves)
    with pytest.raises(ecat_master.IdentityError) as e:
        m.scan()
    assert e.value.exit_code == EXIT_BAD_INPUT
    msg = str(e.value)
    assert "slave 1 (slave joint 0)" in msg and f"product 0x{good[1] + 1:08x}" in msg
    assert f"product 0x{good[1]:08x}" in msg and "\n" not in msg
    assert all(not s.writes for s in slaves)   # nothing configured, nothing driven


def test_describe_names_the_slave_and_the_al_code_in_words():
    stats = {"bus": "ethercat", "fault_kind": _rt.ECAT_NOT_OP, "fault_slave": 2,
             "fault_code": 0x14 | 0x1B << 16, "al": [0, 0]}
    text = faults.describe_driver(stats)
    assert text.startswith("slave 1 (slave joint 0): slave left OP: SAFE-OP + error")
    assert "0x001b" in text and "atchdog" in text


def test_attach_on_a_missing_interface_is_an_oserror():
    loop = _rt.Loop(model.loop_spec(rig()))
    with pytest.raises(OSError):
        loop.attach_ecat("nonexistent-if0", 2, [0x1001, 0x1002], 0.01, 3)


# ---- the cyclic path on a veth pair ------------------------------------------------------------


def _veth_unavailable() -> str | None:
    if os.geteuid() != 0:
        return "not root: creating a veth pair needs CAP_NET_ADMIN"
    name = f"ecq{uuid.uuid4().hex[:6]}"
    r = subprocess.run(["ip", "link", "add", name, "type", "veth", "peer", "name", name + "s"],
                       capture_output=True, text=True)
    if r.returncode:
        return f"cannot create a veth pair: {r.stderr.strip()}"
    subprocess.run(["ip", "link", "del", name], capture_output=True)
    return None


VETH_WHY = _veth_unavailable()
needs_veth = pytest.mark.skipif(VETH_WHY is not None, reason=f"veth tests skipped: {VETH_WHY}")
if VETH_WHY is not None:
    print(f"test_ethercat: veth tests skipped: {VETH_WHY}")


class FakeSegment(threading.Thread):
    """n slaves behind ifname: the process image at LOGICAL_BASE, AL status, DC time."""

    def __init__(self, ifname, n):
        super().__init__(daemon=True)
        self.n = n
        self.sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ep.ETHERTYPE))
        self.sock.bind((ifname, 0))
        self.sock.settimeout(0.05)
        self.stop = False
        self.frames = 0
        self.wkc_minus = 0          # subtract from the LRW's working counter
        self.drop = 0               # frames to swallow
        self.al = [ep.AL_OP] * n    # AL status per slave
        self.al_code = [0] * n
        self.statusword = [0x0027] * n
        self.error_code = [0] * n
        self.outputs = [(0, 0)] * n
        self.foreign_each = False   # send a foreign frame before each answer
        # each slave's mailbox to the master (SM1, MBX_START..+MBX_LEN): its message or None.
        # As an ESC: a read of an empty one is not counted, a read of its last byte empties it
        self.mailbox: list[bytes | None] = [None] * n
        self.mailbox_reads = [0] * n     # reads that reached the last byte

    def tx(self, pos, frame_no):
        return ep.TXPDO.pack(self.statusword[pos], (1000 + 7 * frame_no + pos) & 0x3FFFF,
                             100 * pos - 50, self.error_code[pos])

    def run(self):
        while not self.stop:
            try:
                raw, addr = self.sock.recvfrom(2048)
            except TimeoutError:
                continue
            except OSError:
                return
            f = bytearray(raw)
            if addr[2] == socket.PACKET_OUTGOING or f[6:10] != bytes([0x02, 0x42, 0x4C, 0x43]):
                continue   # our own answer leaving, or not the loop's
            self.frames += 1
            if self.drop:
                self.drop -= 1
                continue
            self.answer(f)
            if self.foreign_each:
                self.sock.send(bytes(6 * [0xFF]) + bytes(6) + b"\x88\xa4" + bytes(46))
            self.sock.send(bytes(f))

    def answer(self, f):
        off, end = 16, 16 + (struct.unpack_from("<H", f, 14)[0] & 0x7FF)
        while off < end:
            cmd, _idx, addr, ln = struct.unpack_from("<BBIH", f, off)
            n = ln & 0x7FF
            data = off + 10
            wkc = struct.unpack_from("<H", f, data + n)[0]
            if cmd == 0x0C and addr == ep.LOGICAL_BASE:
                rx, tx = ep.image_offsets(self.n)
                for p in range(self.n):
                    self.outputs[p] = ep.RXPDO.unpack_from(f, data + rx[p])
                    f[data + tx[p]:data + tx[p] + ep.TX_BYTES] = self.tx(p, self.frames)
                wkc += 3 * self.n - self.wkc_minus
            elif cmd == 0x04 and MBX_START <= addr >> 16 < MBX_START + MBX_LEN:
                p = (addr & 0xFFFF) - ep.STATION_BASE
                a = (addr >> 16) - MBX_START
                box = self.mailbox[p]
                if box is not None:
                    image = box.ljust(MBX_LEN, b"\0")
                    f[data:data + n] = image[a:a + n]
                    wkc += 1
                    if a + n == MBX_LEN:
                        self.mailbox[p] = None
                        self.mailbox_reads[p] += 1
            elif cmd == 0x04 and addr >> 16 == ep.REG_AL_STATUS:
                p = (addr & 0xFFFF) - ep.STATION_BASE
                struct.pack_into("<HHH", f, data, self.al[p], 0, self.al_code[p])
                wkc += 1
            elif cmd == 0x0E:
                struct.pack_into("<Q", f, data, time.monotonic_ns())
                wkc += self.n
            struct.pack_into("<H", f, data + n, wkc)
            off = data + n + 2
        f[6] |= 0x02   # as an ESC does (already set in the loop's address)


MBX_START, MBX_LEN = 0x1880, 0x80   # not the emulator's: the loop must take it from the set-up


def _emcy(counter, code, register):
    """A CoE emergency as ETG.1000.6 lays it out: mailbox header (length, address, channel,
    type 3 | counter << 4), CoE header (service 1 << 12), code, register, 5 bytes."""
    return struct.pack("<HHBBHHB5s", 10, 0, 0, 3 | counter << 4, 1 << 12, code, register,
                       b"\1\2\3\4\5")


def _loop_on(ifname, cfg, wait=0.5, limit=3):
    loop = _rt.Loop(model.loop_spec(cfg))
    n = 2 * cfg.joints
    loop.attach_ecat(ifname, n, [ep.STATION_BASE + p for p in range(n)], wait, limit, dc=True,
                     ref_station=ep.STATION_BASE, mailboxes=[(MBX_START, MBX_LEN)] * n)
    return loop


def _run(loop, n):
    out = np.zeros((n, loop.stride))
    loop.run(out, n)
    return out


@needs_veth
def test_cycle_carries_commands_and_measurements_with_a_full_wkc(veth):
    ours, theirs = veth
    seg = FakeSegment(theirs, 2)
    seg.start()
    try:
        cfg = rig()
        loop = _loop_on(ours, cfg)
        first = loop.ecat_exchange([ep.CW_ENABLE_OPERATION] * 2, 0.5)
        assert first is not None and first["wkc"] == first["expected_wkc"] == 6
        rows = _run(loop, 50)
        stats = loop.ecat_stats()
    finally:
        seg.stop = True
        seg.join()
    assert stats["fault_kind"] == 0 and stats["wkc_short"] == 0 and stats["lost"] == 0
    assert stats["periods"] == 50 and stats["last_wkc"] == 6 and stats["dc_time"] > 0
    assert stats["al"] == [ep.AL_OP, ep.AL_OP]
    assert (rows[:, record.index("fault")] == 0).all()
    k = rows[-1, record.index("k")]
    # the measurement of period k is the answer to frame k (the set-up's was frame 1)
    for pos, side in enumerate(record.SIDES):
        assert rows[-1, record.index("enc_reg", side)] == 1000 + 7 * (k + 2) + pos
        # the force in mV as the can driver takes it: volts, recorded as the controller does
        assert rows[-1, record.index("f_meas", side)] == (
            (100 * pos - 50) / _rt.WIRE_FORCE_STEPS_PER_N * cfg.sensors.force.sensitivity)
    # the command computed in the period before the last frame, in uV, enable operation
    for pos, side in enumerate(record.SIDES):
        cw, uv = seg.outputs[pos]
        assert cw == ep.CW_ENABLE_OPERATION
        assert uv == ep.quantize_command(rows[-2, record.index("command", side)])


def _fault_after(seg_setup, limit=3, periods=30):
    """Run clean for 10 periods, apply seg_setup(seg), run on; (periods to the fault, rows,
    stats)."""
    name = f"ec{uuid.uuid4().hex[:6]}"
    subprocess.run(["ip", "link", "add", name, "type", "veth", "peer", "name", name + "s"],
                   check=True)
    try:
        for n in (name, name + "s"):
            subprocess.run(["ip", "link", "set", n, "up"], check=True)
        seg = FakeSegment(name + "s", 2)
        seg.start()
        try:
            loop = _loop_on(name, rig(), wait=0.05, limit=limit)
            loop.ecat_exchange([ep.CW_ENABLE_OPERATION] * 2, 0.5)
            clean = _run(loop, 10)
            assert (clean[:, record.index("fault")] == 0).all()
            seg_setup(seg, name)
            rows = _run(loop, periods)
            stats = loop.ecat_stats()
        finally:
            seg.stop = True
            seg.join()
    finally:
        subprocess.run(["ip", "link", "del", name], capture_output=True)
    faulted = np.nonzero(rows[:, record.index("fault")])[0]
    first = int(faulted[0]) + 1 if faulted.size else None
    if first is not None:
        # zero command from the fault's period on, on every axis
        for side in record.SIDES:
            assert (rows[first - 1:, record.index("command", side)] == 0).all()
    return first, rows, stats


def wait_for_carrier(ifname, present: bool, timeout=10.0):
    """Until the kernel says ifname has (or has not) a carrier: a loop's link-down bound is
    from a link that is down, and what it sends once the link is back needs the link back,
    not only asked back - the kernel's link watch is deferred work, later under load."""
    want = "1" if present else "0"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with open(f"/sys/class/net/{ifname}/carrier") as f:
            if f.read().strip() == want:
                return
        time.sleep(0.01)
    raise AssertionError(f"{ifname}: carrier not {want} after {timeout:g} s")


def wait_for_no_carrier(ifname, timeout=10.0):
    wait_for_carrier(ifname, False, timeout)


def _pull_the_cable(ifname):
    subprocess.run(["ip", "link", "set", ifname + "s", "down"], check=True)
    wait_for_no_carrier(ifname)


def _set(attr, value):
    def go(seg, _ifname):
        setattr(seg, attr, value)
    return go


@needs_veth
@pytest.mark.parametrize("setup,kind,bound", [
    (_set("wkc_minus", 2), _rt.ECAT_WKC_SHORT, 3),       # wkc_missing_limit periods
    (_set("drop", 1000), _rt.ECAT_FRAME_LOST, 3),
    (lambda seg, _i: (seg.al.__setitem__(1, 0x14), seg.al_code.__setitem__(1, 0x1B)),
     _rt.ECAT_NOT_OP, 2),                                 # read in turn: n_slaves periods
    (lambda seg, _i: (seg.statusword.__setitem__(0, 0x0008),
                      seg.error_code.__setitem__(0, 0x2310)), _rt.ECAT_DRIVE_FAULT, 1),
    (lambda seg, _i: seg.statusword.__setitem__(1, 0x0040), _rt.ECAT_NOT_ENABLED, 1),
    (lambda seg, ifname: _pull_the_cable(ifname), _rt.ECAT_LINK_DOWN, 1),
])
def test_each_fault_zeroes_every_axis_within_its_bound(setup, kind, bound):
    first, _rows, stats = _fault_after(setup)
    assert first is not None and first <= bound, (first, stats)
    assert stats["fault_kind"] == kind, stats
    assert faults.describe_driver(stats)


@needs_veth
def test_an_emcy_in_a_mailbox_faults_within_one_round_and_is_taken():
    """The loop reads the start of one slave's mailbox per frame, in turn: an EMCY there is
    a fault within n_slaves periods, naming the slave and the code, and the next frame reads
    the mailbox's last byte, which empties it."""
    first, _rows, stats = _fault_after(
        lambda seg, _i: seg.mailbox.__setitem__(1, _emcy(2, 0x4310, 0x09)))
    assert first is not None and first <= 2, (first, stats)
    assert stats["fault_kind"] == _rt.ECAT_EMCY and stats["fault_slave"] == 2, stats
    assert stats["fault_code"] == 0x4310 | 0x09 << 16
    assert (stats["emcy"], stats["emcy_slave"], stats["emcy_code"]) == (1, 2, 0x4310)
    text = faults.describe_driver(stats)
    assert "slave 1 (slave joint 0)" in text and "0x4310" in text and "EMCY" in text, text


@needs_veth
def test_the_mailbox_watch_leaves_what_is_not_an_emcy_and_a_reset_emcy_is_no_fault():
    # an SDO upload response (CoE service 3) is pysoem's to read: left full, no fault
    sdo = struct.pack("<HHBBHBHBI", 10, 0, 0, 3 | 1 << 4, 3 << 12, 0x43, 0x1018, 1, 0x0B1A)
    seg_ref = {}

    def put(seg, _i):
        seg_ref["seg"] = seg
        seg.mailbox[0], seg.mailbox[1] = sdo, _emcy(3, 0x0000, 0x00)

    first, _rows, stats = _fault_after(put, periods=10)
    seg = seg_ref["seg"]
    assert first is None and stats["fault_kind"] == 0, stats
    assert seg.mailbox[0] == sdo and seg.mailbox_reads[0] == 0
    assert seg.mailbox[1] is None and seg.mailbox_reads[1] == 1      # the reset EMCY, taken
    assert (stats["emcy"], stats["emcy_slave"], stats["emcy_code"]) == (1, 2, 0)


def test_mailboxes_outside_the_esc_or_too_short_to_peek_are_refused():
    loop = _rt.Loop(model.loop_spec(rig()))
    for bad in ([(0x1000, 0x80)], [(0xFFC0, 0x80), None], [(0x1000, ep.MBX_PEEK), None],
                [(0x1000,), None], ["x", None]):
        with pytest.raises(ValueError, match="mailboxes"):
            loop.attach_ecat("lo", 2, [0x1001, 0x1002], 0.01, 3, mailboxes=bad)


@needs_veth
def test_foreign_frames_are_counted_and_ignored():
    first, _rows, stats = _fault_after(_set("foreign_each", True), periods=20)
    assert first is None and stats["foreign"] >= 20 and stats["fault_kind"] == 0


# ---- against the project's emulator ------------------------------------------------------------


def _emulator(cfg, ifname, **kw):
    """The project's emulated drives on ifname (hil/ecat_emulator.py), or a skip saying why."""
    if not hasattr(_rt, "EcatSlaves"):
        pytest.skip("the EtherCAT emulator (_rt.EcatSlaves) is not built in this tree yet")
    try:
        from bilateral.hil.ecat_emulator import EcatEmulator
    except ImportError as e:
        pytest.skip(f"the EtherCAT emulator does not import: {e}")

    return EcatEmulator(cfg, ifname, lockstep=True, **kw).start()


def _coe_unanswered(ifname) -> str | None:
    """Why pysoem itself cannot upload 0x1018 from the emulator on the other end of ifname, or
    None when it can: the tests of the set-up past the identity check need the CoE mailbox."""
    import pysoem

    m = pysoem.Master()
    m.always_release_gil = True   # the emulator's mailbox thread runs in this process
    m.open(ifname)
    try:
        if m.config_init() <= 0:
            return "pysoem finds no slave on the emulator"
        try:
            m.slaves[0].sdo_read(0x1018, 1)
        except (pysoem.WkcError, pysoem.SdoError, pysoem.MailboxError) as e:
            return f"the emulator does not answer pysoem's SDO upload of 0x1018 ({e!r})"
        return None
    finally:
        m.close()


def _setup_or_skip(cfg, ours, theirs, **kw):
    emu = _emulator(cfg, theirs, **kw)
    why = _coe_unanswered(ours)
    if why is not None:
        emu.stop()
        emu.close()
        print(f"test_ethercat: skipped: {why}")
        pytest.skip(why)
    return emu


def _lockstep_equal_to_sim(veth, duration):
    from bilateral import sim

    ours, theirs = veth
    cfg = rig(f"duration={duration}", f"ethercat.interface={ours}")
    emu = _setup_or_skip(cfg, ours, theirs)
    try:
        # twice against the same running emulator: the master's release takes the drives to
        # INIT, and INIT gives the next run a fresh plant
        runs = [sim.run(cfg, "c") for _ in range(2)]
    finally:
        emu.stop()
        emu.close()
    in_process = sim.run(config.with_overrides(cfg, ["driver=sim"]), "c")
    for over_bus in runs:
        assert over_bus.shape == in_process.shape
        for f in ("q_meas", "v_est", "tau", "command", "applied", "enc_reg", "f_meas", "fault"):
            for side in ((None,) if f == "fault" else record.SIDES):
                a, b = over_bus[:, record.index(f, side)], in_process[:, record.index(f, side)]
                np.testing.assert_array_equal(a, b, err_msg=f"{f} {side}")
    assert (runs[0][:, record.index("fault")] == 0).all()


@needs_veth
@pytest.mark.slow
def test_lockstep_over_the_emulator_matches_the_in_process_sim_at_rest(veth):
    """The rig's operator pushes from t = 2 s: until then the commands are zero, so this checks
    the set-up, the frame, the sampling and the wire rounding, not the actuation timing."""
    _lockstep_equal_to_sim(veth, 2)


@needs_veth
@pytest.mark.slow
def test_lockstep_over_the_emulator_matches_the_in_process_sim_while_it_moves(veth):
    _lockstep_equal_to_sim(veth, 3)


@needs_veth
@pytest.mark.slow
@pytest.mark.parametrize("switch", [{"complete_access": False}, {"watchdog_off": True}])
def test_set_up_works_without_complete_access_and_with_the_watchdog_off(veth, switch):
    from bilateral import sim

    ours, theirs = veth
    cfg = rig("duration=0.2", f"ethercat.interface={ours}")
    emu = _setup_or_skip(cfg, ours, theirs, **switch)
    try:
        rows = sim.run(cfg, "c")
    finally:
        emu.stop()
        emu.close()
    assert (rows[:, record.index("fault")] == 0).all()


@needs_veth
def test_a_slave_with_the_wrong_identity_is_refused_with_exit_2_and_nothing_driven(veth, tmp_path):
    from cli_runner import PY

    ours, theirs = veth
    esi = tmp_path / "other-drive.xml"
    with open(ecat_master.esi_path()) as f:
        text = f.read()
    esi.write_text(text.replace('ProductCode="#x00000402"', 'ProductCode="#x00000403"'))
    cfg_path = tmp_path / "rig.yaml"
    with open(RIG) as f:
        cfg_path.write_text(f.read().replace("interface: ecat0",
                                             f"interface: {ours}\n  esi: {esi}"))
    cfg = config.load(str(cfg_path))
    emu = _emulator(cfg, theirs)
    try:
        r = subprocess.run([*PY, "simulate", str(cfg_path), "--out", str(tmp_path / "t.mcap"),
                            "-q"], capture_output=True, text=True, timeout=120)
        totals = emu.totals()
    finally:
        emu.stop()
        emu.close()
    assert r.returncode == EXIT_BAD_INPUT, r.stderr
    line = r.stderr.strip()
    assert "\n" not in line and "slave 0 (master joint 0)" in line
    assert "product 0x00000402" in line and "product 0x00000403" in line
    assert totals["cyclic"] == 0 and totals["plant_cycles"] == 0   # nothing driven


@needs_veth
@pytest.mark.slow
@pytest.mark.realtime
def test_bilateral_run_in_real_time_over_the_wall_clock_emulator(veth, tmp_path):
    """The issue's own steps: the drives (`bilateral hil --bus ethercat`, wall clock) on one
    end of the pair, `bilateral run` on the other, at the default watchdogs.  The set-up left
    the slaves in OP before the loop's first period, and the gap (thread start, memory lock)
    tripped the SM watchdog at k 0; now OP comes with the loop's frames flowing."""
    from cli_runner import PY

    from bilateral.trace import read_trace

    ours, theirs = veth
    emu = subprocess.Popen([*PY, "hil", RIG, "--bus", "ethercat", "--interface", theirs],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # the emulator says so once its socket is open: a scan before that finds nobody
        ready = threading.Thread(target=lambda: emu.stderr.readline(), daemon=True)
        ready.start()
        ready.join(60)
        assert emu.poll() is None, emu.communicate()
        # the watchdogs stay at their defaults (what the test is of); the frame and overrun
        # limits go past this VM's host pauses (host_pauses.py)
        r = subprocess.run([*PY, "run", RIG, "--duration", "3", "--out", "run.mcap", "-q",
                            "--set", f"ethercat.interface={ours}",
                            *host_pauses.cli(host_pauses.ECAT_LIMITS)],
                           cwd=tmp_path, capture_output=True, text=True, timeout=120)
    finally:
        emu.terminate()
        emu.communicate(timeout=30)
    assert r.returncode == 0, r.stdout + r.stderr
    t = read_trace(tmp_path / "run.mcap")
    assert (t.rows[:, record.index("fault")] == 0).all()
    assert len(t.rows) >= 2900
    # the operator pushes the master from 2 s: the drives moved, so the commands got through
    q = t.rows[:, record.index("q_meas", "master", 0, 1)]
    assert abs(q[-1] - q[0]) > 0.1


def test_the_esi_file_is_read_bounded_and_without_blocking(tmp_path):
    """ethercat.esi is a path the user gives: ET.parse on a FIFO waited forever for a writer,
    and on /dev/zero read until memory ran out.  Each is one line, at once."""
    fifo = tmp_path / "esi.fifo"
    os.mkfifo(fifo)
    big = tmp_path / "big.xml"
    with open(big, "wb") as f:
        f.truncate(ecat_master.ESI_MAX_BYTES + 1)
    for path, words in ((fifo, "a FIFO"), ("/dev/zero", "a character device"),
                        (big, "larger than")):
        with pytest.raises(Exception) as info:
            ecat_master.esi_identity(str(path))
        assert info.type.__name__ == "BadInput" and words in str(info.value)
        assert "\n" not in str(info.value)


def _emulator_process(theirs, control, *extra):
    """`bilateral hil --bus ethercat` (wall clock) on the drives' end, once its socket is open."""
    from cli_runner import PY

    emu = subprocess.Popen([*PY, "hil", RIG, "--bus", "ethercat", "--interface", theirs,
                            "--control", str(control), *extra],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ready = threading.Thread(target=lambda: emu.stderr.readline(), daemon=True)
    ready.start()
    ready.join(60)
    assert emu.poll() is None, emu.communicate()
    return emu


@needs_veth
@pytest.mark.slow
@pytest.mark.parametrize("inject,cause", [
    ({"cmd": "watchdog", "slave": 1}, _rt.ECAT_NOT_OP),
    ({"cmd": "emcy", "slave": 0, "code": 0x4310, "register": 0x09}, _rt.ECAT_EMCY),
    # the statusword's fault bit or the EMCY, whichever the loop reads first: both say 0x2310
    ({"cmd": "overcurrent", "slave": 1}, (_rt.ECAT_DRIVE_FAULT, _rt.ECAT_EMCY)),
])
def test_ctl_reset_brings_the_rig_back_after_a_fault_over_the_wire(veth, tmp_path, inject,
                                                                   cause):
    """Real time, the emulator in its own process, the fault injected through its control
    socket: zero command on every axis from the fault on, the cause named, then `reset`
    clears it - a slave out of OP is asked back to OP by the set-up's acyclic path, a drive in
    fault is walked back in-band - and the run ends clean."""
    from bilateral.rt.control_client import request
    from bilateral.rt.supervisor import RunOptions, Supervisor
    from bilateral.trace import read_trace

    ours, theirs = veth
    control = tmp_path / "emu.sock"
    emu = _emulator_process(theirs, control)
    # past this VM's host pauses (host_pauses.py): they faulted it once on its own after the
    # reset, at the run's last period
    cfg = rig(f"ethercat.interface={ours}", "rt.lock_memory=false", *host_pauses.ECAT)
    got: dict = {}

    def hook(sup):
        time.sleep(0.4)
        got["inject"] = request(str(control), inject, timeout=5)
        deadline = time.monotonic() + 3
        while not sup.rt.status()["fault"] and time.monotonic() < deadline:
            time.sleep(0.005)
        got["stats"] = sup.loop.driver_stats()
        time.sleep(0.2)
        got["reset"] = sup.reset(wait=5.0)

    opts = RunOptions(out=tmp_path / "r.mcap", duration=2.5, status=False,
                      socket_path=str(tmp_path / "r.sock"), on_running=hook)
    try:
        code = Supervisor(cfg, opts, log=lambda m: None).run()
    finally:
        emu.terminate()
        emu.communicate(timeout=30)
    assert got["inject"] == {"ok": True}
    assert got["stats"]["fault_kind"] in (cause if isinstance(cause, tuple) else (cause,)), \
        got["stats"]
    t = read_trace(opts.out)
    assert got["reset"]["cleared"], (got["reset"], [e["message"] for e in t.events])
    fault = t.rows[:, record.index("fault")]
    first = int(np.flatnonzero(fault)[0])
    last = int(np.flatnonzero(fault)[-1])
    assert last < len(fault) - 1 and code == 0, (code, t.summary["loop"])
    for side in record.SIDES:
        assert (t.rows[first:last + 1, record.index("command", side)] == 0).all()
    msgs = " | ".join(e["message"] for e in t.events)
    assert "fault cleared by reset" in msgs, msgs
    if cause == _rt.ECAT_NOT_OP:
        assert "slave 1 (slave joint 0) back to OP (was SAFE-OP + error, AL status code " \
               "0x001b" in msgs, msgs
