"""The bus drivers: how the loop reaches its drives.

A driver is one entry in ``DRIVERS``.  ``sim`` is the in-process plant and needs no bus;
``can`` is CANopen on SocketCAN or the virtual bus (``bus/can/``); ``ethercat`` is CoE CiA 402
drives on a NIC (``bus/ethercat/``).  Each entry says what the run must lock before it opens
anything, how long the drives hold a command through a stall, and how to attach the drives to
a ``_rt.Loop``.  The set-up runs in Python with a well-kept library (``canopen`` for CAN,
``pysoem`` for EtherCAT); the loop's cycles then run in C on a file descriptor (the bus's, or
the loop's own raw socket), with no Python per frame.

Adding a driver (see docs/architecture.md): a package beside ``can/`` with an ``attach``
that returns a handle with ``info``, ``release()`` and ``close()``, an entry here, and its
name in the config's ``driver`` choices (``tests/test_contract.py`` checks they agree).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol


class DriveHandle(Protocol):
    """What ``attach`` returns for a real bus: the run's drives, until ``close()``."""

    @property
    def info(self) -> Sequence[Any]:
        """One entry per drive, as set up: node, side, joint, vendor, product, revision,
        serial, encoder_bits."""

    def release(self) -> None:
        """After the loop: take the drives out of operation; never raises on a dead bus."""

    def close(self) -> None:
        """Let the bus go; never raises on a dead bus."""


class Attach(Protocol):
    def __call__(self, cfg: Any, loop: Any, lockstep: bool) -> DriveHandle | None: ...


@dataclass(frozen=True)
class Driver:
    name: str
    # the drives are real (or emulated) devices on a bus, not the in-process plant
    real_bus: bool
    # (interface, channel) that two runs must not share; None: nothing to lock
    channel: Callable[[Any], tuple[str, str] | None]
    # how long (s) the drives hold the last command when frames stop; 0: they stall with
    # the loop (the in-process plant)
    watchdog: Callable[[Any], float]
    # open the bus, set the drives up and hand the loop the bus; returns the drives' handle
    # (None for sim).  lockstep: the drives set the pace (simulate), not the clock.
    attach: Attach


def _attach_can(cfg: Any, loop: Any, lockstep: bool) -> DriveHandle:
    from .can import attach

    return attach(cfg, loop, lockstep)


def _attach_ethercat(cfg: Any, loop: Any, lockstep: bool) -> DriveHandle:
    from .ethercat import attach

    return attach(cfg, loop, lockstep)


DRIVERS: dict[str, Driver] = {
    "sim": Driver("sim", real_bus=False, channel=lambda cfg: None,
                  watchdog=lambda cfg: 0.0, attach=lambda cfg, loop, lockstep: None),
    "can": Driver("can", real_bus=True,
                  channel=lambda cfg: (cfg.can.interface, cfg.can.channel),
                  watchdog=lambda cfg: cfg.can.drive_watchdog_ms * 1e-3,
                  attach=_attach_can),
    # the drives hold the last command until the first of their two watchdogs trips: the
    # ESC's SM watchdog (outputs to zero, SAFE-OP) or the drive's own command watchdog
    "ethercat": Driver("ethercat", real_bus=True,
                       channel=lambda cfg: ("ethercat", cfg.ethercat.interface),
                       watchdog=lambda cfg: min(cfg.ethercat.sm_watchdog_ms,
                                                cfg.ethercat.drive_watchdog_ms) * 1e-3,
                       attach=_attach_ethercat),
}


def driver(cfg) -> Driver:
    """The driver ``cfg.driver`` names (the config has already checked the name)."""
    return DRIVERS[cfg.driver]
