"""One emulated CANopen drive node: the CiA 402 model (``cia402.Drive402``) behind its CAN ids,
with its NMT state, heartbeat, counters, the faults injected into it, and its object
dictionary, served over SDO by canopen.

The emulator (``can_emulator.DriveEmulator``) owns the bus and calls into its nodes with its
lock held (canopen's SDO server calls :meth:`CanDrive.od_read` and :meth:`CanDrive.od_write`
from the emulator's frame dispatch, so under that lock too); a node sends through the
emulator.
"""

from __future__ import annotations

import math
import time
from collections import deque
from pathlib import Path
from typing import TYPE_CHECKING, Any

import canopen
from canopen.sdo import SdoAbortedError

from .. import __version__
from ..bus.can import protocol as P
from ..bus.can.drives import eds_path
from .cia402 import DRIVE_COUNTERS, MODE_VOLTAGE, Drive402

if TYPE_CHECKING:
    from .can_emulator import DriveEmulator

__all__ = ["EDS_PATH", "NODE_COUNTERS", "CanDrive", "SdoOnlyNode"]

EDS_PATH = Path(eds_path())  # the packaged EDS the controller reads too

# CiA 301 values protocol.py does not need (the controller never acts on them)
EMCY_PDO_LENGTH = 0x8210          # PDO not processed due to length error
SDO_ABORT_VALUE_RANGE = 0x06090030

NODE_COUNTERS = ("syncs", "tpdos_sent", "tpdos_dropped", "tpdos_malformed", "tpdos_delayed",
                 "rpdos_received", "rpdos_ignored", "rpdo_length_errors", "rpdo_counter_errors",
                 "watchdog_trips", "emcys_sent", "heartbeats_sent", "sdo_requests",
                 "fault_resets", "fault_resets_refused")
assert set(DRIVE_COUNTERS) <= set(NODE_COUNTERS)


class SdoOnlyNode(canopen.LocalNode):
    """A canopen LocalNode used for its object dictionary and SDO server only.

    NMT, heartbeat and EMCY are the emulator's: canopen's NmtSlave would run the heartbeat on
    a python-can periodic thread the fault injection could not silence, and would answer NMT
    commands the emulator has to see first."""

    def __init__(self, node_id: int, od):
        super().__init__(node_id, od)
        callbacks = getattr(self, "_write_callbacks", [])
        if self.nmt.on_write in callbacks:
            callbacks.remove(self.nmt.on_write)

    def associate_network(self, network: canopen.Network) -> None:
        self.network = network
        self.sdo.network = network
        network.subscribe(self.sdo.rx_cobid, self.sdo.on_request)


class CanDrive(Drive402):
    """Drive node ``node_id``: joint ``joint`` of side ``side`` (0 master, 1 slave), output
    ``index`` of the emulator's plant."""

    COUNTERS = NODE_COUNTERS
    WATCHDOG_ERROR = P.EMCY_RPDO_TIMEOUT

    def __init__(self, emu: DriveEmulator, node_id: int, side: int, joint: int, index: int):
        self.emu = emu
        self.node_id, self.side, self.joint = node_id, side, joint
        self.tpdo_id = P.TPDO1_BASE + node_id
        self.rpdo_id = P.RPDO1_BASE + node_id
        self.emcy_id = P.EMCY_BASE + node_id
        self.hb_id = P.HEARTBEAT_BASE + node_id
        self.sdo_rx_id = P.SDO_RX_BASE + node_id
        self.nmt = P.HB_BOOTUP
        self.hb_due = math.inf
        self.last_enc = 0
        self.last_force_mv = 0
        self.last_echo = 0
        self.last_sw: int | None = None  # statusword of the last TPDO: the state at the last SYNC
        # injected faults
        self.drop = 0
        self.delay_s = 0.0
        self.malformed: deque[tuple[str, int]] = deque()
        self.silent = False
        self.deaf = False                # hears no RPDO (its watchdog runs out), still talks
        super().__init__(emu.plant, index, emu.saturation, emu.watchdog_ms)
        self.reset_communication()

    def reset_communication(self) -> None:
        self.hb_ms = self.emu.heartbeat_ms

    def can_emcy(self) -> bool:
        return not self.silent and self.nmt in (P.HB_OPERATIONAL, P.HB_PRE_OPERATIONAL)

    def emergency(self, code: int) -> None:
        if self.can_emcy():
            self.emu.send(self.emcy_id, P.EMCY.pack(code, self.error_register, bytes(5)))
            self.counts["emcys_sent"] += 1

    def boot(self, now: float) -> None:
        """Boot-up: pre-operational, the boot-up message, heartbeats from now on."""
        self.nmt = P.HB_PRE_OPERATIONAL
        if not self.silent:
            self.emu.send(self.hb_id, bytes((P.HB_BOOTUP,)))
            self.counts["heartbeats_sent"] += 1
        self.hb_due = now + self.hb_ms / 1000.0 if self.hb_ms and not self.silent else math.inf

    def heartbeat_timer(self, now: float) -> None:
        if self.hb_due <= now:
            self.emu.send(self.hb_id, bytes((self.nmt,)))
            self.counts["heartbeats_sent"] += 1
            period = self.hb_ms / 1000.0
            self.hb_due += period
            if self.hb_due <= now:     # stalled for longer than a period: re-phase
                self.hb_due = now + period

    def recover(self, now: float) -> None:
        """End every injection on this node."""
        self.drop, self.delay_s = 0, 0.0
        self.malformed.clear()
        self.deaf = self.cause_active = False
        if self.silent:
            self.silent = False
            # back on the bus, not rebooted: heartbeats resume, no boot-up message
            self.hb_due = now + self.hb_ms / 1000.0 if self.hb_ms else math.inf

    # ---- PDOs --------------------------------------------------------------------------

    def on_rpdo(self, data: bytes | bytearray, dlc: int, now: float) -> None:
        if self.silent or self.deaf or self.nmt != P.HB_OPERATIONAL:
            self.counts["rpdos_ignored"] += 1
            return
        if dlc != P.RPDO1.size:
            self.counts["rpdo_length_errors"] += 1
            self.emergency(EMCY_PDO_LENGTH)
            return
        cw, cmd, counter = P.RPDO1.unpack(bytes(data))
        self.counts["rpdos_received"] += 1
        k = self.plant.k
        if k and counter != P.sync_counter(k - 1):
            self.counts["rpdo_counter_errors"] += 1
        self.receive(cw, cmd, counter, now)

    def tpdo(self, data: bytes, now: float) -> None:
        """Send a TPDO, through whatever faults are injected (dropped, malformed, delayed)."""
        if self.drop:
            self.drop -= 1
            self.counts["tpdos_dropped"] += 1
            return
        can_id, good = self.tpdo_id, True
        if self.malformed:
            kind, arg = self.malformed.popleft()
            self.counts["tpdos_malformed"] += 1
            good = False
            if kind == "dlc":
                data = data[:arg]
            else:
                can_id = arg
        if self.delay_s > 0.0:
            self.counts["tpdos_delayed"] += good
            self.emu.send_later(now + self.delay_s, self, can_id, data, good)
            return
        self.counts["tpdos_sent"] += good
        self.emu.send(can_id, data)

    # ---- object dictionary -------------------------------------------------------------

    def od_read(self, index: int, subindex: int, od) -> Any:
        if index == P.OD_STATUSWORD:
            return self.statusword
        if index == P.OD_CONTROLWORD:
            return self.cw
        if index == 0x603F:
            return self.error_code
        if index == P.OD_ERROR_REGISTER:
            return self.error_register
        if index == P.OD_HEARTBEAT_PRODUCER:
            return self.hb_ms
        if index == P.OD_RPDO_WATCHDOG_MS:
            return self.wd_ms
        if index == P.OD_ENCODER_BITS:
            return self.emu.encoder_bits
        if index == P.OD_ENCODER_REGISTER:
            return self.last_enc & P.ENCODER_WIRE_MASK
        if index == P.OD_SYNC_ECHO:
            return self.last_echo
        if index == P.OD_MODES_OF_OPERATION_DISPLAY:
            return MODE_VOLTAGE
        if index == 0x2013:
            return self.last_force_mv
        if index == 0x2014:
            return self.command_uv
        if index == 0x2015:
            return self.answered
        if index == 0x2016:
            return 0 if self.saturation is None else P.quantize_command(self.saturation)
        if index == 0x2020 and subindex:
            c, g = self.counts, self.emu.counts
            return (c["syncs"], c["tpdos_sent"], c["rpdos_received"], c["watchdog_trips"],
                    c["rpdo_counter_errors"], g["sync_counter_errors"])[subindex - 1]
        if index == P.OD_IDENTITY and subindex == 4:
            return self.node_id
        if index == 0x100A:
            return __version__
        return None

    def od_write(self, index: int, subindex: int, od, data: bytes) -> None:
        value = od.decode_raw(data)
        now = time.monotonic()
        if index == P.OD_CONTROLWORD:
            self.controlword(value, now)
        elif index == P.OD_HEARTBEAT_PRODUCER:
            self.hb_ms = value
            self.hb_due = now + value / 1000.0 if value and not self.silent else math.inf
        elif index == P.OD_RPDO_WATCHDOG_MS:
            self.configure_watchdog(value)
        elif index == 0x2014:
            self.pending = (self.cw, value, self.answered)
        elif index == 0x6060 and value != MODE_VOLTAGE:
            raise SdoAbortedError(SDO_ABORT_VALUE_RANGE)

