"""The non-real-time part of the `ethercat` driver: scan the bus, check and configure each drive,
bring it to OP and operation enabled, and hand the cycle to the C loop.

pysoem (SOEM) does the set-up on its own socket, in this order:

1. ``config_init``: every slave found, INIT -> PRE-OP; each slave's vendor id, product code and
   revision (from its SII) against the ESI file the config names, a mismatch refused in one line
   that names the position and both values (:class:`IdentityError`, exit 2, nothing driven);
2. in PRE-OP: the SM watchdog (register 0x0420, so a drive whose watchdog is off at power-up
   gets it), CoE SDO writes of the modes of operation 0x6060, the drive's command watchdog
   0x2010, the PDO mapping 0x1600/0x1A00 and assignment 0x1C12/0x1C13 - complete access first,
   one entry at a time when the drive aborts complete access;
3. ``config_map`` (SOEM's layout: every slave's outputs, then every slave's inputs), then each
   FMMU checked against that layout and moved to ``LOGICAL_BASE``, where the loop's LRW goes;
   ``config_dc`` and SYNC0 at the period when ``ethercat.dc``;
4. SAFE-OP, confirmed; the CiA 402 walk to operation enabled by SDO, each state confirmed by
   the statusword (the CAN set-up's, ``bus/can/drives.py``), which a drive in SAFE-OP takes
   since no process data overrides it yet;
5. the loop's own socket opened (``Loop.attach_ecat``), OP requested and confirmed.  In real
   time the loop's frame is exchanged while waiting (a drive must see valid outputs); in
   lock-step none is, so that the loop's first frame is the emulated plant's first period.

pysoem stays open beside the loop for acyclic diagnostics (AL status codes in words).  After
the loop, :meth:`Master.release` makes sure each drive left operation enabled (the loop sends
shutdown in-band while it stops) and takes the slaves back to PRE-OP, then INIT.

One module over 400 lines: the set-up is one sequence whose steps share the pysoem handle,
the slaves' positions and the way each failure names its slave.
"""

from __future__ import annotations

import math
import struct
import sys
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from importlib import resources
from typing import Any, NoReturn

from ...config import Config
from ...config.yaml_source import read_bounded
from ...errors import BadInput, BilateralError
from . import protocol as p

# tries of one register access while the loop runs (Master._acyclic)
ACYCLIC_TRIES = 4


class DriveError(BilateralError):
    """A slave did not answer or refused a step of the set-up; the message names it."""


class NoDriveError(DriveError):
    """No slave answers on the interface at all (exit 1, as for the CAN rig)."""


class IdentityError(BadInput):
    """A slave is not the drive the ESI describes (exit 2): nothing was driven."""



def _link_errors() -> tuple[type[BaseException], ...]:
    """What pysoem raises when a slave does not answer, posts an emergency instead of the
    answer, or the link is gone."""
    import pysoem

    return (pysoem.WkcError, pysoem.SdoError, pysoem.MailboxError, pysoem.PacketError,
            pysoem.Emergency, pysoem.NetworkInterfaceNotOpenError, OSError, RuntimeError)


def esi_path() -> str:
    return str(resources.files("bilateral.bus.ethercat") / "bilateral-drive.xml")


def _esi_int(text: str | None) -> int:
    t = (text or "").strip()
    return int(t[2:], 16) if t.lower().startswith("#x") else int(t)


# a real drive's ESI runs to a few MB (every module, every PDO variant); this bounds memory
ESI_MAX_BYTES = 16 << 20


def esi_identity(path: str) -> tuple[int, int, int, str]:
    """(vendor id, product code, revision, device type name) of an ETG.2000 ESI file's first
    device."""
    def fail(problem: str) -> NoReturn:
        raise BadInput(f"ethercat: ESI file {path}: {problem}")

    try:
        root = ET.fromstring(read_bounded(path, ESI_MAX_BYTES, "an ESI (XML) file", fail))
        vendor = _esi_int(root.findtext("Vendor/Id"))
        dev = root.find("Descriptions/Devices/Device/Type")
        if dev is None:
            raise ValueError("no Descriptions/Devices/Device/Type")
        return (vendor, _esi_int(dev.get("ProductCode")), _esi_int(dev.get("RevisionNo")),
                (dev.text or "").strip())
    except (OSError, ET.ParseError, ValueError) as e:
        raise BadInput(f"ethercat: ESI file {path}: {e}") from None


@dataclass
class DriveInfo:
    side: str
    joint: int
    node: int          # bus position + 1 (the name faults use)
    vendor: int
    product: int
    revision: int
    serial: int
    encoder_bits: int
    station: int = 0   # configured station address
    name: str = ""


def _sides(n: int):
    for side in ("master", "slave"):
        for j in range(n):
            yield side, j


# tries of an SDO request that met a stray mailbox message, before the last one
SDO_PACKET_RETRIES = 3


class Master:
    """The rig's drives on one NIC.  :meth:`open`, :meth:`setup`, :meth:`hand_over`, then
    (after the loop) :meth:`release` and :meth:`close`."""

    def __init__(self, cfg: Config, log: Callable[[str], None] | None = None):
        self.cfg = cfg
        self.n = 2 * cfg.joints
        self.master: Any = None
        self.slaves: list[Any] = []
        self.info: list[DriveInfo] = []
        self.stations: list[int] = []
        self.log = log or (lambda m: print(m, file=sys.stderr, flush=True))
        self.released: dict[int, str] = {}
        self.phase = "set-up"    # what pysoem is doing, for the EMCYs it reads meanwhile

    @property
    def where(self) -> str:
        return self.cfg.ethercat.interface

    def _who(self, pos: int) -> str:
        side, j = ("master", pos) if pos < self.cfg.joints else ("slave", pos - self.cfg.joints)
        return f"slave {pos} ({side} joint {j})"

    # -- opening and the scan ------------------------------------------------------------------

    def open(self) -> Master:
        import pysoem

        m = pysoem.Master()
        # waits on the wire without the GIL: the supervisor's threads (and an emulator in the
        # same process, as the tests run it) go on while an SDO or a state check waits
        m.always_release_gil = True
        try:
            m.open(self.where)
        except (ConnectionError, OSError) as e:
            raise DriveError(f"ethercat: cannot open interface {self.where!r}: {e} (raw "
                             "sockets need root or CAP_NET_RAW)") from None
        m.sdo_read_timeout = m.sdo_write_timeout = round(self.cfg.ethercat.sdo_timeout * 1e6)
        self.master = m
        return self

    def scan(self) -> None:
        """config_init, the count, and each slave's identity against the ESI."""
        src = str(getattr(self.cfg, "source", "") or "CONFIG").removeprefix("preset:")
        found = self.master.config_init()
        if found <= 0:
            raise NoDriveError(
                f"ethercat: no slave answers on {self.where}: is the rig powered and wired to "
                f"this NIC?  Without the rig, start the emulated drives first: bilateral hil "
                f"{src} --bus ethercat --interface <the other end of {self.where}>")
        if found != self.n:
            raise IdentityError(f"ethercat: {found} slave(s) on {self.where}, the config's "
                                f"{self.cfg.joints} joint(s) need {self.n} (one per joint per "
                                "side)")
        self.slaves = list(self.master.slaves)
        for pos, s in enumerate(self.slaves):
            # a drive's EMCY (a fault, or its reset) during an SDO is news, not the SDO's
            # answer: taken by a callback, pysoem does not turn it into the SDO's exception
            s.add_emergency_callback(lambda e, pos=pos: self._on_emergency(pos, e))
        esi = self.cfg.ethercat.esi or esi_path()
        vendor, product, revision, _ = esi_identity(esi)
        for pos, s in enumerate(self.slaves):
            got, want = (s.man, s.id, s.rev), (vendor, product, revision)
            if got != want:
                raise IdentityError(
                    f"ethercat: {self._who(pos)} on {self.where} is vendor 0x{got[0]:08x} "
                    f"product 0x{got[1]:08x} revision 0x{got[2]:08x}; the ESI {esi} says "
                    f"vendor 0x{want[0]:08x} product 0x{want[1]:08x} revision 0x{want[2]:08x}")
        self.stations = [self._reg_u16(pos, p.REG_STATION_ADDRESS) for pos in range(self.n)]

    # -- register and SDO access, each failure naming the slave --------------------------------

    def _reg_u16(self, pos: int, reg: int) -> int:
        try:
            return int.from_bytes(self.slaves[pos]._fprd(reg, 2), "little")
        except _link_errors() as e:
            raise DriveError(f"ethercat: {self._who(pos)}: register 0x{reg:04x}: no answer "
                             f"({type(e).__name__})") from None

    def _on_emergency(self, pos: int, e: Any) -> None:
        code = getattr(e, "error_code", None)
        if code:    # 0x0000 is the drive saying its error was reset
            self.log(f"bilateral: ethercat: {self._who(pos)}: EMCY 0x{code:04x} "
                     f"({p.emcy_name(code)}) during {self.phase}")

    def _sdo(self, pos: int, what: str, fn: Callable[[], Any]) -> Any:
        import pysoem

        try:
            for _ in range(SDO_PACKET_RETRIES):
                try:
                    return fn()
                except pysoem.PacketError:
                    # SOEM's "unexpected frame returned": the mailbox held something else than
                    # the answer (an EMCY the drive posted on a state change, or a stale
                    # reply), and each try takes one such message out; a drive can post more
                    # than one (seen twice in a row on a loaded machine)
                    pass
            return fn()   # the last try: its failure is the drive's
        except pysoem.SdoError as e:
            raise DriveError(f"ethercat: {self._who(pos)}: {what}: SDO abort "
                             f"0x{e.abort_code:08x} ({e.desc})") from None
        except AssertionError:
            # pysoem's own precondition on the request (e.g. after the link failed under it)
            raise DriveError(f"ethercat: {self._who(pos)}: {what}: pysoem refused the "
                             "request (the master's state no longer allows it)") from None
        except pysoem.Emergency as e:
            # the drive answered with an EMCY (it faulted, e.g. its command watchdog): the
            # request is not answered, and the EMCY names why
            raise DriveError(f"ethercat: {self._who(pos)}: {what}: the drive sent an emergency "
                             f"instead ({' '.join(str(e).split())})") from None
        except (pysoem.MailboxError, pysoem.PacketError, pysoem.WkcError) as e:
            raise DriveError(f"ethercat: {self._who(pos)}: {what}: {type(e).__name__} "
                             f"{e}") from None

    def _write(self, pos: int, index: int, sub: int, fmt: str, value: int) -> None:
        s = self.slaves[pos]
        self._sdo(pos, f"write 0x{index:04X}:{sub:02X}",
                  lambda: s.sdo_write(index, sub, struct.pack("<" + fmt, value)))

    def _read(self, pos: int, index: int, sub: int, fmt: str) -> int:
        s = self.slaves[pos]
        data = self._sdo(pos, f"read 0x{index:04X}:{sub:02X}", lambda: s.sdo_read(index, sub))
        return struct.unpack("<" + fmt, bytes(data)[:struct.calcsize(fmt)])[0]

    # -- PRE-OP: the parameters and the PDO mapping --------------------------------------------

    def configure(self) -> None:
        e = self.cfg.ethercat
        enc_bits = self.cfg.sensors.encoder.register_bits if self.cfg.sensors.encoder else 32
        self._confirm_state(p.AL_PREOP)
        for pos, s in enumerate(self.slaves):
            self._sm_watchdog(pos, e.sm_watchdog_ms)
            self._write(pos, p.OD_MODES_OF_OPERATION, 0, "b", p.MODE_VOLTAGE)
            self._write(pos, p.OD_DRIVE_WATCHDOG_MS, 0, "H", e.drive_watchdog_ms)
            bits = self._read(pos, p.OD_ENCODER_BITS, 0, "B")
            if bits != enc_bits:
                raise DriveError(f"ethercat: {self._who(pos)}: its encoder register has {bits} "
                                 f"bits, the config says sensors.encoder.register_bits = "
                                 f"{enc_bits}")
            self._map_pdos(pos)
            serial = self._read(pos, p.OD_IDENTITY, 4, "I")
            side, j = ("master", pos) if pos < self.cfg.joints else ("slave",
                                                                      pos - self.cfg.joints)
            self.info.append(DriveInfo(side, j, pos + 1, s.man, s.id, s.rev, serial, bits,
                                       self.stations[pos], str(s.name)))

    def _sm_watchdog(self, pos: int, ms: int) -> None:
        """0x0420 in units of the divider (0x0400): written whatever the drive powered up with
        (0: off), and read back."""
        div = self._reg_u16(pos, p.REG_WD_DIVIDER)
        unit_ns = 40 * (div + 2)
        ticks = max(1, min(0xFFFF, round(ms * 1e6 / unit_ns)))
        try:
            self.slaves[pos]._fpwr(p.REG_WD_TIME_PD, ticks.to_bytes(2, "little"))
        except _link_errors() as e:
            raise DriveError(f"ethercat: {self._who(pos)}: SM watchdog 0x0420: no answer "
                             f"({type(e).__name__})") from None
        if self._reg_u16(pos, p.REG_WD_TIME_PD) != ticks:
            raise DriveError(f"ethercat: {self._who(pos)}: SM watchdog 0x0420 did not take "
                             f"{ticks} ({ms} ms)")

    def _map_pdos(self, pos: int) -> None:
        """0x1600/0x1A00 and 0x1C12/0x1C13 as ecat_pdo.h says: by complete access, or one
        entry at a time when the drive aborts it."""
        import pysoem

        s = self.slaves[pos]
        objects = ((p.OD_RXPDO_MAP, "I", p.RX_MAPPING), (p.OD_TXPDO_MAP, "I", p.TX_MAPPING),
                   (p.OD_RXPDO_ASSIGN, "H", (p.OD_RXPDO_MAP,)),
                   (p.OD_TXPDO_ASSIGN, "H", (p.OD_TXPDO_MAP,)))
        try:
            for index, fmt, values in objects:
                # complete access from subindex 0: the count as 16 bits, then the entries
                data = struct.pack(f"<BB{len(values)}{fmt}", len(values), 0, *values)
                s.sdo_write(index, 0, data, True)
            return
        except pysoem.SdoError:
            s._disable_complete_access()   # config_map must not read it that way either
        for assign in (p.OD_RXPDO_ASSIGN, p.OD_TXPDO_ASSIGN):
            self._write(pos, assign, 0, "B", 0)
        for index, fmt, values in objects:
            self._write(pos, index, 0, "B", 0)
            for i, v in enumerate(values, 1):
                self._write(pos, index, i, fmt, v)
            self._write(pos, index, 0, "B", len(values))

    # -- the process image ---------------------------------------------------------------------

    def map_image(self) -> None:
        """config_map, each slave's FMMUs checked against the loop's layout and moved to
        LOGICAL_BASE; distributed clocks."""
        m = self.master
        m.manual_state_change = 1   # SAFE-OP only once the FMMUs are where the loop looks
        size = m.config_map()
        want = self.n * (p.RX_BYTES + p.TX_BYTES)
        if size != want:
            raise DriveError(f"ethercat: the process image is {size} bytes, the loop's layout "
                             f"{want} ({self.n} x ({p.RX_BYTES} + {p.TX_BYTES}))")
        rx_off, tx_off = p.image_offsets(self.n)
        for pos in range(self.n):
            seen = {}
            for f in range(2):
                reg = p.REG_FMMU0 + f * p.FMMU_SIZE
                raw = bytearray(self._read_reg(pos, reg, p.FMMU_SIZE))
                log_start, length = struct.unpack_from("<IH", raw)
                seen[raw[11]] = (log_start, length)
                struct.pack_into("<I", raw, 0, log_start + p.LOGICAL_BASE)
                self._write_reg(pos, reg, bytes(raw[:4]))
            if seen.get(p.FMMU_WRITE) != (rx_off[pos], p.RX_BYTES) or \
                    seen.get(p.FMMU_READ) != (tx_off[pos], p.TX_BYTES):
                raise DriveError(f"ethercat: {self._who(pos)}: FMMUs {seen} (type: logical "
                                 f"start, length); the loop's layout needs outputs at "
                                 f"{rx_off[pos]} ({p.RX_BYTES} bytes) and inputs at "
                                 f"{tx_off[pos]} ({p.TX_BYTES})")
        if self.cfg.ethercat.dc:
            if not m.config_dc():
                raise DriveError(f"ethercat: ethercat.dc is on, but no slave on {self.where} "
                                 "has distributed clocks")
            period_ns = round(self.cfg.period * 1e9)
            for s in self.slaves:
                s.dc_sync(True, period_ns)

    def _read_reg(self, pos: int, reg: int, n: int) -> bytes:
        try:
            return bytes(self.slaves[pos]._fprd(reg, n))
        except _link_errors() as e:
            raise DriveError(f"ethercat: {self._who(pos)}: register 0x{reg:04x}: no answer "
                             f"({type(e).__name__})") from None

    def _write_reg(self, pos: int, reg: int, data: bytes) -> None:
        try:
            self.slaves[pos]._fpwr(reg, data)
        except _link_errors() as e:
            raise DriveError(f"ethercat: {self._who(pos)}: register 0x{reg:04x}: no answer "
                             f"({type(e).__name__})") from None

    # -- the AL state machine ------------------------------------------------------------------

    def _request(self, state: int) -> None:
        for s in self.slaves:
            s.state = state
            s.write_state()

    def _confirm_state(self, state: int, cycle: Callable[[], None] | None = None) -> None:
        """Every slave in ``state`` within ethercat.state_timeout, else one line naming the
        first that is not, the state it reached and its AL status code in words."""
        m = self.master
        deadline = time.monotonic() + self.cfg.ethercat.state_timeout
        while True:
            if cycle is not None:
                cycle()
            if m.state_check(state, 2000) == state:
                return
            if time.monotonic() > deadline:
                break
        m.read_state()
        for pos, s in enumerate(self.slaves):
            if s.state != state:
                code = s.al_status
                raise DriveError(
                    f"ethercat: {self._who(pos)} did not reach {p.AL_STATES.get(state, state)}: "
                    f"it is in {p.al_state_name(s.state)}, AL status code 0x{code:04x} "
                    f"({p.al_code_name(code)})")
        raise DriveError(f"ethercat: the slaves on {self.where} did not all reach "
                         f"{p.AL_STATES.get(state, state)}")

    def safe_op(self) -> None:
        self._request(p.AL_SAFEOP)
        self._confirm_state(p.AL_SAFEOP)

    # -- CiA 402 ---------------------------------------------------------------------------------

    def _statusword(self, pos: int) -> int:
        return self._read(pos, p.OD_STATUSWORD, 0, "H")

    def enable(self) -> None:
        """Each drive: switch on disabled -> ready -> switched on -> operation enabled, one state
        at a time, each confirmed by the statusword before the next controlword."""
        for pos in range(self.n):
            if p.state_402(self._statusword(pos)) == "fault":
                self._write(pos, p.OD_CONTROLWORD, 0, "H", p.CW_FAULT_RESET)
                self._write(pos, p.OD_CONTROLWORD, 0, "H", 0)
            for cw, want in p.ENABLE_SEQUENCE:
                self._write(pos, p.OD_CONTROLWORD, 0, "H", cw)
                deadline = time.monotonic() + self.cfg.ethercat.sdo_timeout
                while (state := p.state_402(self._statusword(pos))) != want:
                    if time.monotonic() > deadline:
                        err = self._read(pos, p.OD_ERROR_CODE, 0, "H")
                        raise DriveError(f"ethercat: {self._who(pos)}: controlword 0x{cw:04x} "
                                         f"should reach '{want}', the drive is in '{state}' "
                                         f"(error code 0x{err:04x})")
                    time.sleep(0.002)

    # -- the hand-over -------------------------------------------------------------------------

    def hand_over(self, loop: Any, lockstep: bool) -> None:
        """The loop's socket, then OP.  Lock-step: OP now, with no frame going (the emulated
        plant starts with the loop's first frame).  Real time: the slaves stay in SAFE-OP and
        ``after_start`` takes them to OP once the loop's frames flow, so the watchdogs never see
        the gap between this set-up and the loop's first period (thread start, memory lock)."""
        e = self.cfg.ethercat
        wait = e.lockstep_timeout if lockstep else e.frame_wait_us * 1e-6
        # the loop tolerates SAFE-OP as long as the set-up waits for any state (state_timeout)
        grace = 0 if lockstep else max(1, math.ceil(e.state_timeout / self.cfg.period))
        mailboxes = [self._mailbox_in(pos) for pos in range(self.n)]
        try:
            loop.attach_ecat(self.where, self.n, self.stations, wait, e.wkc_missing_limit,
                             dc=e.dc, ref_station=self.stations[0], op_grace=grace,
                             mailboxes=mailboxes)
        except OSError as err:
            raise DriveError(f"ethercat: the loop cannot open {self.where}: {err}") from None
        self._op_pending = not lockstep
        self.phase = "the run"
        if lockstep:
            self._request(p.AL_OP)
            self._confirm_state(p.AL_OP, None)

    def _mailbox_in(self, pos: int) -> tuple[int, int] | None:
        """SM1 (the slave's mailbox to the master) as the slave has it configured, for the
        loop's EMCY watch; None for a slave without a mailbox."""
        start, length = struct.unpack("<HH", self._read_reg(pos, p.REG_SM1, 4))
        return (start, length) if length > p.MBX_PEEK else None

    def after_start(self) -> None:
        """Real time, with the loop running: request OP and confirm it by SOEM's own acyclic
        reads (its datagram indices are not the loop's).  A slave that does not get there
        within ethercat.state_timeout faults the loop (not in OP), which puts zero on every
        axis; the failure is also said here, in one line."""
        if not getattr(self, "_op_pending", False):
            return
        self._op_pending = False
        errors: tuple[type[BaseException], ...] = (DriveError, *_link_errors())
        try:
            self._request(p.AL_OP)
            self._confirm_state(p.AL_OP, None)
        except errors as err:
            self.log(f"bilateral: ethercat: {self.where}: OP not reached with the loop "
                     f"running ({' '.join(str(err).split())})")

    def before_reset(self) -> str:
        """ctl reset, with the loop running: a slave out of OP (its SM watchdog expired, an AL
        error) is asked back to OP with its error acknowledged, by SOEM's acyclic frames
        beside the loop's, and confirmed within ethercat.state_timeout.  The loop's reset
        then walks its drive back to operation enabled; it refuses while any slave is still
        out of OP.  Returns what was done, "" when every slave was in OP; never raises."""
        if self.master is None or not self.slaves:
            return ""
        before, self.phase = self.phase, "reset"
        try:
            return self._back_to_op()
        finally:
            self.phase = before

    def _back_to_op(self) -> str:
        done: list[str] = []
        errors: tuple[type[BaseException], ...] = (DriveError, *_link_errors())
        try:
            out = []
            for pos in range(self.n):
                status, _, code = struct.unpack("<HHH", self._acyclic(
                    partial(self._read_reg, pos, p.REG_AL_STATUS, 6)))
                if status & 0x0F != p.AL_OP or status & p.AL_ERROR_BIT:
                    out.append((pos, status, code))
            ack = struct.pack("<H", p.AL_OP | p.AL_ERROR_BIT)
            for pos, _status, _code in out:
                self._acyclic(partial(self._write_reg, pos, p.REG_AL_CONTROL, ack))
            deadline = time.monotonic() + self.cfg.ethercat.state_timeout
            for pos, status, code in out:
                was = (f"{p.al_state_name(status)}, AL status code 0x{code:04x} "
                       f"({p.al_code_name(code)})")
                while True:
                    now = self._acyclic(partial(self._reg_u16, pos, p.REG_AL_STATUS))
                    if now & 0x0F == p.AL_OP and not now & p.AL_ERROR_BIT:
                        done.append(f"{self._who(pos)} back to OP (was {was})")
                        break
                    if time.monotonic() > deadline:
                        done.append(f"{self._who(pos)} did not come back to OP: it is in "
                                    f"{p.al_state_name(now)} (was {was})")
                        break
                    time.sleep(0.002)
        except errors as err:
            done.append(f"asking the slaves back to OP failed ({' '.join(str(err).split())})")
        return "; ".join(done)

    @staticmethod
    def _acyclic(fn: Callable[[], Any], tries: int = ACYCLIC_TRIES) -> Any:
        """fn, a single register access, tried again when it got no answer.  While the loop
        runs, SOEM's socket receives every one of the loop's frames and reads none of them
        until it waits for its own: its receive buffer is full by then, and the answer to the
        first request after an idle spell is dropped by the kernel.  That wait drains the
        buffer, so the next try is answered."""
        for attempt in range(tries):
            try:
                return fn()
            except DriveError:
                if attempt == tries - 1:
                    raise
        raise AssertionError("unreachable")

    # -- after the loop --------------------------------------------------------------------------

    def release(self) -> None:
        """Every drive out of operation enabled (shutdown by SDO where the loop's in-band one did
        not arrive), then PRE-OP and INIT.  Never raises on a dead link."""
        if self.master is None or not self.slaves:
            return
        errors: tuple[type[BaseException], ...] = (DriveError, *_link_errors())
        self.phase = "release"
        try:
            for pos in range(self.n):
                self.released[pos + 1] = self._confirm_disabled(pos)
            self._request(p.AL_PREOP)
            self.master.state_check(p.AL_PREOP, 50000)
            self._request(p.AL_INIT)
            self.master.state_check(p.AL_INIT, 50000)
        except errors as err:  # a dead link: the drives' watchdogs zero them
            self.log(f"bilateral: ethercat: {self.where}: release incomplete ({err}); a drive "
                     f"that stops receiving frames zeroes its output within its watchdogs "
                     f"({self.cfg.ethercat.sm_watchdog_ms} ms SM, "
                     f"{self.cfg.ethercat.drive_watchdog_ms} ms drive)")

    def _confirm_disabled(self, pos: int) -> str:
        try:
            found = p.state_402(self._statusword(pos))
            if found not in ("operation enabled", "switched on", "quick stop active"):
                return found
            self._write(pos, p.OD_CONTROLWORD, 0, "H", p.CW_SHUTDOWN)
            return f"{found} -> {p.state_402(self._statusword(pos))} (shutdown by SDO)"
        except DriveError as err:
            return f"no answer ({err}): it zeroes itself on its own watchdog"

    def close(self) -> None:
        m, self.master = self.master, None
        if m is not None:
            try:
                m.close()
            except _link_errors() as err:
                self.log(f"bilateral: ethercat: {self.where}: close: {err}")

    def __enter__(self) -> Master:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        try:
            self.release()
        finally:
            self.close()
