"""The non-real-time part of the `can` driver: open the bus, set the drives up, hand over.

python-can opens the bus; `canopen` does NMT and SDO (identity, heartbeat and watchdog
settings, the CiA 402 enable sequence in order) while its notifier thread owns the bus.
Then the notifier stops, the receive filters narrow to what the loop needs, and the C loop
reads and writes frames on the bus's file descriptor with no Python per frame.  The loop
itself takes the drives out of operation enabled in-band when it stops (controlword shutdown
while SYNC still runs); after it, the notifier starts again to confirm that by SDO (and
shut down a drive that is still enabled), then NMT stop.

A bus that dies (the virtual bus's hub gone, an interface down) never raises out of
:meth:`Drives.release` or :meth:`Drives.close`: one line says so, and the caller goes on to
close its trace.  No drive answering at set-up is one :class:`NoDriveError` line that names the
bus, the node and how to start the emulator.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources

import can
import canopen

from ...config import Config
from ...errors import BilateralError
from . import protocol as p


class DriveError(BilateralError):
    """A drive did not answer or refused a step of the set-up; the message names it."""


class NoDriveError(DriveError):
    """No drive answers on the bus at all: the rig is absent (off, unplugged, another bus), or
    the emulator is not running.  Exit 1, like every run that cannot start for want of the rig."""


# canopen and python-can report through `logging`.  With no handler configured anywhere,
# Python's last-resort handler prints their warnings raw to stderr ("Transfer aborted by client
# with code 0x05040000" before our own message about the same timeout).  A NullHandler is the
# library convention: an application that configures logging still gets every record.
for _name in ("canopen", "can"):
    logging.getLogger(_name).addHandler(logging.NullHandler())


class _BusErrors(can.Listener):
    """Keeps the first receive error of canopen's notifier thread.  Handled errors do not
    kill the thread with a traceback; the pause keeps a dead bus from spinning it."""

    def __init__(self):
        self.error: Exception | None = None

    def on_message_received(self, msg: can.Message) -> None:
        pass

    def on_error(self, exc: Exception) -> None:
        if self.error is None:
            self.error = exc
        time.sleep(0.05)


def eds_path() -> str:
    return str(resources.files("bilateral.bus.can") / "bilateral-drive.eds")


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

    def __init__(self, cfg: Config, log: Callable[[str], None] | None = None):
        self.cfg = cfg
        n = cfg.joints
        self.master_nodes = [cfg.can.master_node + j for j in range(n)]
        self.slave_nodes = [cfg.can.slave_node + j for j in range(n)]
        self.bus: can.BusABC | None = None
        self.network: canopen.Network | None = None
        self.nodes: dict[int, canopen.RemoteNode] = {}
        self.info: list[DriveInfo] = []
        self.log = log or (lambda m: print(m, file=sys.stderr, flush=True))
        self.lost: str | None = None          # why the bus went away, once it has
        self.released: dict[int, str] = {}    # node -> CiA 402 state release() found / left

    @property
    def where(self) -> str:
        return f"{self.cfg.can.interface}:{self.cfg.can.channel}"

    def _bus_lost(self, e: BaseException) -> None:
        """The bus died under us: say it once, never raise (the trace must still close)."""
        if self.lost is None:
            self.lost = " ".join(str(e).split()) or type(e).__name__
            self.log(f"bilateral: can: bus {self.where} lost ({self.lost}); the drives were "
                     "not disabled by SDO: a drive that stops receiving RPDOs zeroes its "
                     f"output within its watchdog ({self.cfg.can.drive_watchdog_ms} ms)")

    # -- opening and set-up --------------------------------------------------------------------

    def open(self) -> Drives:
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
        except (can.CanError, OSError) as e:
            raise DriveError(f"can: bus {self.where}: {what} for drive {node}: {e}") from None

    def _hello(self, side: str, j: int, node: int) -> int:
        """The first SDO to a node; no answer means no drive there: say what to do."""
        sdo = self.nodes[node].sdo
        try:
            return sdo[p.OD_IDENTITY][1].raw
        except canopen.SdoCommunicationError:
            c = self.cfg.can
            src = str(getattr(self.cfg, "source", "") or "CONFIG")
            src = src.removeprefix("preset:")
            raise NoDriveError(
                f"can: no drive answers as node {node} ({side} joint {j}) on {self.where} (no "
                f"SDO response in {c.sdo_timeout:g} s): is the rig powered and on this bus? "
                f"Without the rig, start the emulated drives first: bilateral hil {src} "
                f"--interface {c.interface} --channel {c.channel}") from None

    def setup(self) -> list[DriveInfo]:
        """NMT pre-operational, identity by SDO, heartbeat and watchdog, CiA 402 enable."""
        c, net, encoder = self.cfg.can, self.network, self.cfg.sensors.encoder
        assert net is not None, "open() first"
        assert encoder is not None   # the config requires one for driver: can
        self._sdo(0, "NMT pre-operational",
                  lambda: net.nmt.send_command(p.NMT_PRE_OPERATIONAL))
        time.sleep(0.02)
        enc_bits = encoder.register_bits
        self.info = []
        for side, j, node in self._sides():
            sdo = self.nodes[node].sdo
            vendor = self._hello(side, j, node)
            product, revision, serial = (
                self._sdo(node, f"read identity 0x1018:{s}",
                          lambda s=s, sdo=sdo: sdo[p.OD_IDENTITY][s].raw) for s in (2, 3, 4))
            bits = self._sdo(node, "read encoder bits 0x2011",
                             lambda sdo=sdo: sdo[p.OD_ENCODER_BITS].raw)
            if bits > p.ENCODER_WIRE_BITS:
                raise DriveError(f"can: drive {node} ({side} joint {j}): its encoder register has "
                                 f"{bits} bits; the TPDO carries at most {p.ENCODER_WIRE_BITS}")
            if bits != enc_bits:
                raise DriveError(f"can: drive {node} ({side} joint {j}): its encoder register has "
                                 f"{bits} bits, the config says sensors.encoder.register_bits = "
                                 f"{enc_bits}")
            self._sdo(node, "write heartbeat 0x1017",
                      lambda sdo=sdo: setattr(sdo[p.OD_HEARTBEAT_PRODUCER], "raw", c.heartbeat_ms))
            self._sdo(node, "write watchdog 0x2010",
                      lambda sdo=sdo: setattr(sdo[p.OD_RPDO_WATCHDOG_MS], "raw",
                                              c.drive_watchdog_ms))
            self.info.append(DriveInfo(side, j, node, vendor, product, revision, serial, bits))
        for _, _, node in self._sides():
            self._enable(node)
        self._sdo(0, "NMT start", lambda: net.nmt.send_command(p.NMT_START))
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
            self._sdo(node, "fault reset",
                      lambda: setattr(sdo[p.OD_CONTROLWORD], "raw", p.CW_FAULT_RESET))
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
        net, bus = self.network, self.bus
        assert net is not None and net.notifier is not None and bus is not None, "open() first"
        net.notifier.stop(1.0)
        net.notifier = None
        ids = [p.TPDO1_BASE + n for n in self.master_nodes + self.slave_nodes]
        ids += [p.EMCY_BASE + n for n in self.master_nodes + self.slave_nodes]
        bus.set_filters([{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids])
        while bus.recv(0.0) is not None:  # what came before the loop is not the loop's
            pass
        fd = bus.fileno()
        if fd is None or fd < 0:
            raise DriveError(f"can: interface {self.cfg.can.interface!r} has no file descriptor "
                             "for the real-time loop (use socketcan or bilateral)")
        return fd

    def release(self) -> None:
        """After the loop: canopen back on the bus; confirm by SDO that every drive has left
        operation enabled (the loop's stop sends shutdown in-band; a run that ended without
        it, lock-step or a forced stop, gets shutdown here), then NMT stop.  Never raises on
        a dead bus: see :meth:`_bus_lost`.  :attr:`released` says what each drive was left in."""
        if self.network is None or self.bus is None or self.lost is not None:
            return
        try:
            for _ in range(100_000):   # stale frames; a dead bus raises here, before a thread
                if self.bus.recv(0.0) is None:
                    break
            self.bus.set_filters(None)
            if self.network.notifier is None:
                self._errors = _BusErrors()
                self.network.notifier = can.Notifier(
                    self.bus, [*self.network.listeners, self._errors], 1)
            for _, _, node in self._sides():
                self.released[node] = self._confirm_disabled(node)
            self.network.nmt.send_command(p.NMT_STOP)
        except (can.CanError, OSError) as e:
            self._bus_lost(e)
            return
        err = getattr(self, "_errors", None)
        if err is not None and err.error is not None:
            self._bus_lost(err.error)

    def _confirm_disabled(self, node: int) -> str:
        """The drive's state as found; "X -> Y (shutdown by SDO)" when it had to be told."""
        sdo = self.nodes[node].sdo
        try:
            found = p.state_402(sdo[p.OD_STATUSWORD].raw)
            if found not in ("operation enabled", "switched on", "quick stop active"):
                return found
            sdo[p.OD_CONTROLWORD].raw = p.CW_SHUTDOWN
            return f"{found} -> {p.state_402(sdo[p.OD_STATUSWORD].raw)} (shutdown by SDO)"
        except (canopen.SdoCommunicationError, canopen.SdoAbortedError) as e:
            return f"no answer ({e}): it zeroes itself on its own watchdog"

    def close(self) -> None:
        """Stop canopen's thread and shut the bus; never raises on a dead bus."""
        net, bus = self.network, self.bus
        self.network = self.bus = None
        if net is None:
            return
        try:
            for node in net.nodes.values():
                if hasattr(node, "pdo"):
                    node.pdo.stop()
            if net.notifier is not None:
                net.notifier.stop(1.0)
                net.notifier = None
        except (can.CanError, OSError) as e:
            self._bus_lost(e)
        finally:
            net.bus = None
            try:
                if bus is not None:
                    bus.shutdown()
            except (can.CanError, OSError) as e:
                self._bus_lost(e)

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        try:
            self.release()
        finally:
            self.close()
