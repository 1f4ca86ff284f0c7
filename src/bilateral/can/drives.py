"""The non-real-time part of the `can` driver: open the bus, set the drives up, hand over.

python-can opens the bus; `canopen` does NMT and SDO (identity, heartbeat and watchdog
settings, the CiA 402 enable sequence in order) while its notifier thread owns the bus.
Then the notifier stops, the receive filters narrow to what the loop needs, and the C loop
reads and writes frames on the bus's file descriptor with no Python per frame.  After the
loop, the notifier starts again to disable the drives and stop them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from importlib import resources

import can
import canopen

from ..config import Config
from ..errors import BilateralError
from . import protocol as p


class DriveError(BilateralError):
    """A drive did not answer or refused a step of the set-up; the message names it."""

    exit_code = 1


def eds_path() -> str:
    return str(resources.files("bilateral.can") / "bilateral-drive.eds")


@dataclass
class DriveInfo:
    side: str
    joint: int
    node: int
    vendor: int
    product: int
    revision: int
    serial: int
    encoder_bits: int


class Drives:
    """The rig's drives on one bus.  Use as a context manager around the loop's run."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        n = cfg.joints
        self.master_nodes = [cfg.can.master_node + j for j in range(n)]
        self.slave_nodes = [cfg.can.slave_node + j for j in range(n)]
        self.bus: can.BusABC | None = None
        self.network: canopen.Network | None = None
        self.nodes: dict[int, canopen.RemoteNode] = {}
        self.info: list[DriveInfo] = []

    # -- opening and set-up --------------------------------------------------------------------

    def open(self) -> "Drives":
        c = self.cfg.can
        try:
            self.bus = can.Bus(interface=c.interface, channel=c.channel, receive_own_messages=False)
        except (can.CanError, OSError, ValueError, ImportError) as e:
            raise DriveError(f"can: cannot open {c.interface} channel {c.channel!r}: {e}") from None
        self.network = canopen.Network(self.bus)
        self.network.connect()
        for node in self.master_nodes + self.slave_nodes:
            rn = canopen.RemoteNode(node, eds_path())
            rn.sdo.RESPONSE_TIMEOUT = c.sdo_timeout
            self.network.add_node(rn)
            self.nodes[node] = rn
        return self

    def _sides(self):
        for side, nodes in (("master", self.master_nodes), ("slave", self.slave_nodes)):
            for j, node in enumerate(nodes):
                yield side, j, node

    def _sdo(self, node: int, what: str, fn):
        try:
            return fn()
        except (canopen.SdoCommunicationError, canopen.SdoAbortedError) as e:
            raise DriveError(f"can: drive {node}: {what}: {e}") from None

    def setup(self) -> list[DriveInfo]:
        """NMT pre-operational, identity by SDO, heartbeat and watchdog, CiA 402 enable."""
        c = self.cfg.can
        self.network.nmt.send_command(p.NMT_PRE_OPERATIONAL)
        time.sleep(0.02)
        enc_bits = self.cfg.sensors.encoder.register_bits
        self.info = []
        for side, j, node in self._sides():
            sdo = self.nodes[node].sdo
            ident = [self._sdo(node, f"read identity 0x1018:{s}",
                               lambda s=s: sdo[p.OD_IDENTITY][s].raw) for s in (1, 2, 3, 4)]
            bits = self._sdo(node, "read encoder bits 0x2011", lambda: sdo[p.OD_ENCODER_BITS].raw)
            if bits != enc_bits:
                raise DriveError(f"can: drive {node} ({side} joint {j}): its encoder register has "
                                 f"{bits} bits, the config says sensors.encoder.register_bits = "
                                 f"{enc_bits}")
            self._sdo(node, "write heartbeat 0x1017",
                      lambda: setattr(sdo[p.OD_HEARTBEAT_PRODUCER], "raw", c.heartbeat_ms))
            self._sdo(node, "write watchdog 0x2010",
                      lambda: setattr(sdo[p.OD_RPDO_WATCHDOG_MS], "raw", c.drive_watchdog_ms))
            self.info.append(DriveInfo(side, j, node, *ident, bits))
        for _, _, node in self._sides():
            self._enable(node)
        self.network.nmt.send_command(p.NMT_START)
        time.sleep(0.02)
        return self.info

    def _statusword(self, node: int) -> int:
        return self._sdo(node, "read statusword 0x6041",
                         lambda: self.nodes[node].sdo[p.OD_STATUSWORD].raw)

    def _enable(self, node: int) -> None:
        """switch on disabled -> ready -> switched on -> operation enabled, one state at a
        time, each confirmed by the statusword before the next controlword."""
        sdo = self.nodes[node].sdo
        state = p.state_402(self._statusword(node))
        if state == "fault":
            self._sdo(node, "fault reset", lambda: setattr(sdo[p.OD_CONTROLWORD], "raw", p.CW_FAULT_RESET))
            self._sdo(node, "fault reset", lambda: setattr(sdo[p.OD_CONTROLWORD], "raw", 0))
        for cw, want in p.ENABLE_SEQUENCE:
            self._sdo(node, f"controlword 0x{cw:04x}",
                      lambda cw=cw: setattr(sdo[p.OD_CONTROLWORD], "raw", cw))
            deadline = time.monotonic() + self.cfg.can.sdo_timeout
            while (state := p.state_402(self._statusword(node))) != want:
                if time.monotonic() > deadline:
                    raise DriveError(f"can: drive {node}: controlword 0x{cw:04x} should reach "
                                     f"'{want}', the drive is in '{state}'")
                time.sleep(0.005)

    # -- the hand-over to the C loop -------------------------------------------------------------

    def take_over(self) -> int:
        """Stop canopen's reader, keep only the loop's frames, return the bus's fd."""
        self.network.notifier.stop(1.0)
        self.network.notifier = None
        ids = [p.TPDO1_BASE + n for n in self.master_nodes + self.slave_nodes]
        ids += [p.EMCY_BASE + n for n in self.master_nodes + self.slave_nodes]
        self.bus.set_filters([{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids])
        while self.bus.recv(0.0) is not None:  # what came before the loop is not the loop's
            pass
        fd = self.bus.fileno()
        if fd is None or fd < 0:
            raise DriveError(f"can: interface {self.cfg.can.interface!r} has no file descriptor "
                             "for the real-time loop (use socketcan or bilateral)")
        return fd

    def release(self) -> None:
        """After the loop: canopen back on the bus, drives disabled and stopped."""
        if self.network is None or self.bus is None:
            return
        self.bus.set_filters(None)
        self.network.notifier = can.Notifier(self.bus, self.network.listeners, 1)
        for _, _, node in self._sides():
            try:
                self.nodes[node].sdo[p.OD_CONTROLWORD].raw = p.CW_SHUTDOWN
            except (canopen.SdoCommunicationError, canopen.SdoAbortedError):
                pass  # a silent drive zeroes itself on its own watchdog
        self.network.nmt.send_command(p.NMT_STOP)

    def close(self) -> None:
        if self.network is not None:
            try:
                if self.network.notifier is None:
                    self.network.notifier = can.Notifier(self.bus, [], 1)
                self.network.disconnect()
            finally:
                self.network = None
                self.bus = None

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        try:
            self.release()
        finally:
            self.close()
