"""The plant behind the emulated drives: one ``_rt.Plant``, its clock, and the outputs it
integrates with.  Bus-independent: every emulator's drives share one.

``_rt.Plant`` is the very plant ``bilateral simulate`` integrates, stepped by the same C code
(rt_ext/sim.h), so a lock-step run over a bus reproduces the in-process run to the bit when
the controller sends the same commands.

A cycle is what the bus calls it (CAN: a SYNC; EtherCAT: a SYNC0 event).  At cycle k > 0 the
plant is advanced from t_{k-1} with the outputs that were active: by exactly one period T in
lock-step, by the real time since the last cycle (whole sub-steps of T/substeps, the remainder
carried) on the wall clock; then the drives take over their new process data and the plant is
sensed at t_k.  A session (one controller run) starts the plant at q0 and the clock and the
operator's force profile at zero, so every run sees the same world, whatever ran before it.

Not thread-safe: the emulator that owns it serialises every call (its lock).
"""

from __future__ import annotations

import array
from collections import deque
from collections.abc import Callable

from .. import _rt, model
from ..config import Config

__all__ = ["READINGS_PER_DRIVE", "DrivenPlant"]

READINGS_PER_DRIVE = 6   # encoder register, force sensor (V), q, v, f_ext, f* (_rt.Plant.sense)
WALL_CHUNK = 10_000_000  # sub-steps per C call when the wall clock has run far ahead


class DrivenPlant:
    """The plant of ``cfg`` behind 2 x ``cfg.joints`` drives (drive i's output is
    ``applied[i]``: master joints first, then slave joints).

    ``lockstep``: advance by exactly T per cycle (deterministic), or by the real time between
    cycles.  ``history``: keep this many per-cycle readings (``(k, t, readings)``) in
    :attr:`history` for tests; 0 keeps none."""

    def __init__(self, cfg: Config, lockstep: bool = True, history: int = 0):
        n = cfg.joints
        self.lockstep = bool(lockstep)
        self.period = cfg.period
        self._h = cfg.period / cfg.environment.substeps
        self._plant = _rt.Plant(model.loop_spec(cfg))
        self.applied = array.array("d", bytes(8 * 2 * n))    # the outputs it integrates with now
        self.readings = array.array("d", bytes(8 * READINGS_PER_DRIVE * 2 * n))  # the last sense
        self.history: deque[tuple[int, float, tuple[float, ...]]] = \
            deque(maxlen=max(0, int(history)))
        self._keep_history = bool(history)
        # `hil --live` (live_feed.can_source): each cycle's (k, t, readings, outputs); a
        # bounded deque its feed thread empties (see the `live` property)
        self._live: deque | None = None
        # called when `live` is set: the emulator takes the state back from its C path, which
        # has no live feed, so the feed gets every cycle from then on
        self.on_feed_change: Callable[[], None] | None = None
        self.reset_clock()

    @property
    def live(self) -> deque | None:
        return self._live

    @live.setter
    def live(self, q: deque | None) -> None:
        self._live = q
        if self.on_feed_change is not None:
            self.on_feed_change()

    @property
    def c_plant(self) -> _rt.Plant:
        """The ``_rt.Plant`` itself, for the C path (``_rt.CanEmu``), which integrates it
        while it owns the state."""
        return self._plant

    @property
    def substep(self) -> float:
        """h = T / substeps, the wall clock's step."""
        return self._h

    @property
    def keeps_history(self) -> bool:
        return self._keep_history

    def clock_state(self) -> tuple[int, float]:
        """(sub-steps integrated, wall time integrated up to): the wall clock's state."""
        return self._sub, self._wall_ref

    def set_clock_state(self, sub: int, wall_ref: float) -> None:
        self._sub, self._wall_ref = int(sub), float(wall_ref)

    def reset_clock(self) -> None:
        self.started = False             # a session is on: cycles move the plant
        self.k = 0                       # index of the next cycle
        self._sub = 0                    # wall clock: sub-steps integrated so far
        self._wall_ref = 0.0             # wall time the plant has been integrated up to

    def new_session(self) -> None:
        """The plant at q0, the clock and the force profile at zero (the session is started
        by the caller setting :attr:`started`)."""
        self._plant.reset()
        self.reset_clock()

    def cycle(self, now: float) -> tuple[int, float]:
        """Cycle k begins at wall time ``now``: the plant is brought to t_k with the outputs
        that were active.  Returns (k, t_k); the next cycle is k + 1."""
        k = self.k
        if k:
            if self.lockstep:
                self._plant.advance((k - 1) * self.period, self.applied, -1)
            else:
                self.advance_wall(now)
        else:
            self._wall_ref = now
        self.k = k + 1
        return k, (k * self.period if self.lockstep else self._sub * self._h)

    def sense(self, k: int, t: float) -> array.array:
        """The readings at cycle k, time t, into :attr:`readings` (returned): per drive
        :data:`READINGS_PER_DRIVE` values, in the order of :attr:`applied`."""
        out = self.readings
        self._plant.sense(t, out)
        if self._keep_history:
            self.history.append((k, t, tuple(out)))
        if self.live is not None:
            self.live.append((k, t, tuple(out), tuple(self.applied)))
        return out

    def output_changed(self, index: int, u: float, now: float) -> None:
        """Drive ``index`` changed its output to ``u`` between cycles, at wall time ``now``.
        On the wall clock the plant is first brought up to now with the old output, so the
        change acts from the moment it happens; in lock-step the plant moves in whole periods
        and the change acts from the next cycle (the drive hands its output over then)."""
        if not self.lockstep and self.started:
            if self.k:
                self.advance_wall(now)
            self.applied[index] = u

    def advance_wall(self, now: float) -> None:
        # The remainder is carried, not dropped: rounding each interval on its own would let
        # the plant's clock drift from the wall clock by up to h/2 per cycle.
        n = round((now - self._wall_ref) / self._h)
        while n > 0:
            step = min(n, WALL_CHUNK)
            self._plant.advance(self._sub * self._h, self.applied, step)
            self._sub += step
            self._wall_ref += step * self._h
            n -= step

    def t_now(self) -> float:
        """The plant's time: the last cycle's in lock-step, the integrated time on the wall
        clock."""
        if self.lockstep:
            return max(0, self.k - 1) * self.period
        return self._sub * self._h
