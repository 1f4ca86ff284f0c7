"""The CiA 402 drive model shared by every emulator: what one drive does with the process data
it is sent, whatever bus carries it.

A drive is in one of the six CiA 402 states (:func:`next_state` walks them); its output is the
saturated command in "operation enabled", zero in every other state.  Bus-independent on
purpose: the CAN emulator (``can_drive``, ``can_emulator``) puts the model behind SYNC, PDOs
and SDO, and an EtherCAT emulator puts the same model behind its process data and CoE, which
carry the same objects (controlword 0x6040, statusword 0x6041, the CiA 301 error codes and
register; their values are in ``bus.can.protocol``).  A bus's drive subclasses
:class:`Drive402`, sends :meth:`Drive402.emergency` as its bus does, and names the error code of
a watchdog trip (:attr:`Drive402.WATCHDOG_ERROR`).

Per cycle (:meth:`Drive402.cycle`), in this order: the watchdog check, then the process data
received since the last cycle is taken over (controlword through the state machine, then the
command), then the output is recomputed and handed to the plant.

A fault (over-current, watchdog) latches "fault" with zero output; a rising edge on
controlword bit 7 takes the drive to "switch on disabled" only once the cause is gone, as a
drive refuses a fault reset while its over-current or under-voltage condition persists.  A
watchdog trip's cause is gone with the process data that carries the reset; an injected
over-current is gone at once unless injected with ``persist`` (then until the emulator clears
:attr:`Drive402.cause_active`).

The watchdog runs from the first process data on: missing for longer than its timeout in
"operation enabled", the drive faults.  In lock-step it counts cycle periods, so runs are
deterministic; on the wall clock it measures real time, also between cycles
(:meth:`Drive402.watchdog_timer`).  A drive not in "operation enabled" whose process data stops
only disarms it: its output is zero already.

Not thread-safe: the emulator that owns the drives serialises every call (its lock).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

from .. import _rt
from ..bus.can import protocol as P
from .plant_drive import DrivenPlant

__all__ = ["DRIVE_COUNTERS", "FAULT", "OE", "QSA", "RTSO", "SO", "SOD", "STATE_NAMES", "Drive402",
           "next_state"]

SOD, RTSO, SO, OE, QSA, FAULT = ("switch on disabled", "ready to switch on", "switched on",
                                 "operation enabled", "quick stop active", "fault")

# CiA 301 error register bits (object 0x1001, the same on CoE)
ERR_REG_GENERIC, ERR_REG_CURRENT, ERR_REG_COMMUNICATION = 0x01, 0x02, 0x10
MODE_VOLTAGE = -1                 # 0x6060: the manufacturer-specific voltage mode

DRIVE_COUNTERS = ("watchdog_trips", "fault_resets", "fault_resets_refused")


_STATE_NAMES = _rt.CIA402_STATES
STATE_NAMES: tuple[str, ...] = tuple(_STATE_NAMES)   # index: the C state (rt_ext/cia402.h)


def next_state(state: str, cw: int) -> str:
    """CiA 402 state after controlword ``cw`` (fault reset, an edge, is handled by the caller):
    the C table (``rt_ext/cia402.c``) the EtherCAT emulator and the drivers' fault-reset walk
    use, so that both emulators' drives are one state machine.

    Strict on purpose: each transition needs its own command, so 0x0F in "ready to switch on"
    does not do the 3+4 shortcut CiA 402 allows.  A controller that relies on the shortcut
    fails here rather than on a drive that does not implement it."""
    return _STATE_NAMES[_rt.cia402_next(_STATE_NAMES.index(state), cw)]


class Drive402(ABC):
    """One CiA 402 drive in front of ``plant``, whose output is ``plant.applied[index]``.

    ``saturation``: the output limit (None: none); ``watchdog_ms``: the watchdog timeout at
    power-on (0: off).  ``counts`` holds the subclass's :attr:`COUNTERS`, which include
    :data:`DRIVE_COUNTERS`, the ones the model counts."""

    COUNTERS: tuple[str, ...] = DRIVE_COUNTERS
    WATCHDOG_ERROR: int                      # error code of a watchdog trip, the bus's own

    def __init__(self, plant: DrivenPlant, index: int, saturation: float | None,
                 watchdog_ms: int):
        self.plant, self.index = plant, index
        self.saturation = saturation
        self.power_on_watchdog_ms = watchdog_ms
        self.counts = dict.fromkeys(self.COUNTERS, 0)
        self.cause_active = False        # the fault's cause persists: a fault reset is refused
        self.reset_application()

    @abstractmethod
    def emergency(self, code: int) -> None:
        """Tell the controller about error ``code`` (EMCY on CAN), if the bus lets the drive
        talk now; code 0 is "no error" after a fault reset."""

    def reset_application(self) -> None:
        """The state at power-on (and after a reset of the drive's application)."""
        self.state = SOD
        self.cw = 0
        self.command_uv = 0
        self.answered = 0                # the bus's tag of the process data last taken over
        self.output = 0.0
        self.error_code = 0
        self.error_register = 0
        # process data for the next cycle: (controlword, command uV, the bus's tag)
        self.pending: tuple[int, int, int] | None = None
        self.armed = False               # the watchdog runs from the first process data on
        self.pd_k = 0                    # the cycle due when the last process data came
        self.pd_wall = 0.0               # ... and its wall time
        self.wd_due = math.inf           # wall clock only: when watchdog_timer must look
        self.set_watchdog(self.power_on_watchdog_ms)

    def set_watchdog(self, ms: int) -> None:
        self.wd_ms = int(ms)
        self.wd_s = self.wd_ms / 1000.0
        # lock-step measures the timeout in cycle periods so runs are deterministic
        self.wd_periods = self.wd_s / self.plant.period

    @property
    def statusword(self) -> int:
        return _rt.cia402_statusword(_STATE_NAMES.index(self.state))

    # ---- process data ------------------------------------------------------------------

    def receive(self, cw: int, command_uv: int, tag: int, now: float) -> None:
        """Process data arrived (at wall time ``now``); it is taken over at the next cycle."""
        self.pending = (cw, command_uv, tag)
        self.arm(now)

    def arm(self, now: float) -> None:
        self.armed = self.wd_ms > 0
        self.pd_k = self.plant.k
        self.pd_wall = now
        self.wd_due = now + self.wd_s if self.armed and not self.plant.lockstep else math.inf

    def disarm(self) -> None:
        self.armed = False
        self.wd_due = math.inf

    def cycle(self, k: int, now: float) -> None:
        """Cycle k (at wall time ``now``): the watchdog check, the pending process data taken
        over, and the output handed to the plant for the coming period."""
        if self.armed and self.pending is None and (
                k - self.pd_k > self.wd_periods + 1e-9 if self.plant.lockstep
                else now - self.pd_wall > self.wd_s):
            self.watchdog_trip(now)
        if self.pending is not None:
            cw, self.command_uv, self.answered = self.pending
            self.pending = None
            self.controlword(cw, now, at_sync=True)
        self.update_output()
        self.plant.applied[self.index] = self.output

    def new_session(self) -> None:
        """A controller run begins: no process data yet, the watchdog waits for the first.
        The CiA 402 state stays (the controller has just walked it by SDO)."""
        self.pending = None
        self.disarm()
        self.pd_k = 0
        self.update_output()
        self.plant.applied[self.index] = self.output

    def leave(self, now: float) -> None:
        """Process data ends for this drive (the bus stopped carrying it): it drops its
        command rather than hold the last one."""
        self.command_uv = 0
        self.pending = None
        self.disarm()
        self.update_output(now)
        if self.plant.lockstep or not self.plant.started:
            self.plant.applied[self.index] = self.output

    # ---- the state machine -------------------------------------------------------------

    def controlword(self, cw: int, now: float, at_sync: bool = False) -> None:
        """Controlword ``cw``: at a cycle, or between cycles (then the output follows now)."""
        rising_reset = cw & P.CW_FAULT_RESET and not self.cw & P.CW_FAULT_RESET
        self.cw = cw
        if self.state == FAULT:
            if rising_reset and self.cause_active:
                self.counts["fault_resets_refused"] += 1
            elif rising_reset:
                self.counts["fault_resets"] += 1
                self.state = SOD
                self.error_code, self.error_register = 0, 0
                self.emergency(P.EMCY_NO_ERROR)
        else:
            self.state = next_state(self.state, cw)
        if not at_sync:
            self.update_output(now)

    def update_output(self, now: float | None = None) -> None:
        """Recompute the output.  ``now`` given: the change happens between cycles, and the
        plant is told (:meth:`DrivenPlant.output_changed`)."""
        u = 0.0
        if self.state == OE:
            u = self.command_uv / P.COMMAND_UV_PER_UNIT
            s = self.saturation
            if s is not None:
                u = s if u > s else (-s if u < -s else u)
        self.output = u
        if now is not None:
            self.plant.output_changed(self.index, u, now)

    def fault(self, code: int, err_bits: int, now: float | None) -> None:
        self.state = FAULT
        self.error_code = code
        self.error_register |= ERR_REG_GENERIC | err_bits
        self.command_uv = 0
        self.update_output(now)
        self.emergency(code)

    def overcurrent(self, persist: bool, now: float) -> None:
        """An over-current fault; with ``persist`` its cause stays (a fault reset is refused)
        until the emulator clears :attr:`cause_active`."""
        self.cause_active = persist
        self.fault(P.EMCY_OVER_CURRENT, ERR_REG_CURRENT, now)

    # ---- the watchdog ------------------------------------------------------------------

    def configure_watchdog(self, ms: int) -> None:
        """A new timeout (0: off), running on from the last process data."""
        self.set_watchdog(ms)
        if not ms:
            self.disarm()
        elif self.armed and not self.plant.lockstep:
            self.wd_due = self.pd_wall + self.wd_s

    def watchdog_timer(self, now: float) -> None:
        """Wall clock, between cycles: trip if the timeout has run out by ``now``."""
        if self.wd_due <= now:
            self.wd_due = math.inf
            if self.armed and now - self.pd_wall >= self.wd_s:
                self.watchdog_trip(now)
            elif self.armed:
                self.wd_due = self.pd_wall + self.wd_s

    def watchdog_trip(self, now: float) -> None:
        self.disarm()
        if self.state != OE:
            # output is zero already: a controller that disabled the drive and then stopped
            # sending (bilateral run's shutdown) must not leave it in fault; the next process
            # data re-arms the watchdog
            return
        self.counts["watchdog_trips"] += 1
        # at a cycle the output is recomputed right after this; between cycles, now
        self.fault(self.WATCHDOG_ERROR, ERR_REG_COMMUNICATION,
                   None if self.plant.lockstep else now)
