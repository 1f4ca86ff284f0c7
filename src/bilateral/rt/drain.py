"""The drain of a run: the ring of sample records into the MCAP trace and the run's summary.

The drain thread empties the C runner's ring in batches, turns state and fault changes into
trace events at the sample where they happened, writes the events raised on other threads,
beats the heartbeat the loop watches (a wedged Python side therefore faults the loop
rather than leaving it driving unsupervised), and feeds the live view (``live``), whose
clients can only lose their own messages, never hold this thread.  The ring has a single
consumer: once the loop has ended and this thread is joined, the supervisor takes what is left
with ``rest``.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from .. import _rt, record
from ..trace.writer import TraceWriteError
from . import faults

if TYPE_CHECKING:
    from .supervisor import Supervisor

DRAIN_INTERVAL_S = 0.01
# Events from other threads are bounded: a client that makes the run say something (a wrong
# token, a refused set) must not grow memory without end, nor keep the drain writing events
# for longer than the loop's heartbeat timeout.  The drain writes at most EVENTS_PER_PASS a
# pass and beats the heartbeat between passes.
MAX_QUEUED_EVENTS = 10_000
EVENTS_PER_PASS = 500


@dataclass
class Events:
    """Events raised outside the drain thread, written by it in order; beyond
    :data:`MAX_QUEUED_EVENTS` waiting they are dropped and counted (``dropped``)."""

    q: queue.Queue[tuple[str, str]] = field(
        default_factory=lambda: queue.Queue(MAX_QUEUED_EVENTS))
    dropped: int = 0          # bumped by the thread that drops (a count, racy by one at worst)
    reported: int = 0         # the drops the drain has said; the drain's

    def put(self, level: str, message: str) -> None:
        try:
            self.q.put_nowait((level, message))
        except queue.Full:
            self.dropped += 1


def run(sup: Supervisor) -> None:
    """The drain thread's body: until the loop has ended and the ring is empty."""
    rt, writer = sup.rt, sup.writer
    assert rt is not None and writer is not None   # started once the run is armed
    stride = record.stride(sup.cfg.joints)
    buf = np.empty(4096 * stride)
    prev_state, prev_fault = None, 0
    i_fault = record.index("fault")
    i_state = record.index("state")
    i_t = record.index("t")
    finishing = False
    while True:
        if sup.heartbeat_enabled:
            rt.heartbeat()
        n = rt.drain(buf)
        if n:
            rows = buf[: n * stride].reshape(n, stride).copy()
            # state and fault changes become events at the sample where they happened
            f_prev = np.concatenate([[prev_fault], rows[:-1, i_fault]])
            s_prev = np.concatenate([[-1 if prev_state is None else prev_state],
                                     rows[:-1, i_state]])
            changed = (rows[:, i_fault] != f_prev) | (rows[:, i_state] != s_prev)
            for k in np.flatnonzero(changed):
                f, s_ = int(rows[k, i_fault]), int(rows[k, i_state])
                if f != prev_fault and f:
                    detail = (faults.describe_driver(sup.loop.driver_stats())
                              if f & _rt.FAULT_DRIVER and sup.drives else "")
                    event(sup, rows[k, i_t], "error",
                          f"fault 0x{f:x}: {faults.describe(f)}"
                          + (f" ({detail})" if detail else "")
                          + "; safe state (zero command on every axis)")
                elif f != prev_fault:
                    # the reset's own event says why and how it re-engages; this one
                    # marks the sample
                    event(sup, rows[k, i_t], "info",
                          f"fault cleared at k = {int(rows[k, record.index('k')])}")
                if s_ != prev_state:
                    event(sup, rows[k, i_t], "info",
                          f"state: {faults.STATES.get(s_, s_)}")
                prev_fault, prev_state = f, s_
            write(sup, writer.write, rows)
            sup.acc.update(rows)
            sup.last_row = rows[-1]
            to_live(sup, "rows", rows)
        t_now = float(sup.last_row[i_t]) if sup.last_row is not None else 0.0
        for _ in range(EVENTS_PER_PASS):
            try:
                level, msg = sup.events.q.get_nowait()
            except queue.Empty:
                break
            event(sup, t_now, level, msg)
        ev = sup.events
        if ev.dropped != ev.reported:
            n_new, ev.reported = ev.dropped - ev.reported, ev.dropped
            event(sup, t_now, "warning", f"{n_new} events dropped: more than "
                  f"{MAX_QUEUED_EVENTS} were waiting to be written")
        if not n:
            if finishing:
                return  # the loop has ended and the ring is empty
            st = rt.status()
            # one more pass after the loop ends: its last records may still be in the ring
            finishing = not st["running"] and st["periods"] > 0
            time.sleep(DRAIN_INTERVAL_S)


def rest(sup: Supervisor) -> None:
    """What the loop left in the ring, once it has ended and the drain thread is joined."""
    rt, writer = sup.rt, sup.writer
    assert rt is not None and writer is not None
    stride = record.stride(sup.cfg.joints)
    buf = np.empty(4096 * stride)
    while True:
        n = rt.drain(buf)
        if not n:
            break
        rows = buf[: n * stride].reshape(n, stride).copy()
        write(sup, writer.write, rows)
        sup.acc.update(rows)
        to_live(sup, "rows", rows)


def event(sup: Supervisor, t: float, level: str, message: str) -> None:
    """An event at sample time ``t``: into the trace and to the live view."""
    assert sup.writer is not None
    write(sup, sup.writer.log, t, level, message)
    to_live(sup, "event", t, level, message)


def to_live(sup: Supervisor, what: str, *args: object) -> None:
    """Hand rows or an event to the live view.  A failure of the view ends the view, said
    once, and nothing else: the trace and the loop do not depend on it."""
    live = sup.live
    if live is None:
        return
    try:
        if what == "rows":
            live.rows(*args)  # type: ignore[arg-type]
        else:
            live.event(*args)  # type: ignore[arg-type]
    except Exception as e:  # noqa: BLE001 - see the docstring
        sup.live = None
        sup.log(f"bilateral run: the live view failed ({type(e).__name__}: {e}); it is "
                "closed, the run goes on")
        try:
            live.close()
        except Exception:  # noqa: BLE001 - already said
            pass


def write(sup: Supervisor, fn: Callable[..., object], *args: object) -> None:
    """A trace write of the run.  A full disk or an I/O error stops the loop safely (zero
    command) and the run goes on draining, beating the heartbeat and keeping the summary,
    without the trace."""
    if sup.write_error is not None:
        return
    try:
        fn(*args)
    except TraceWriteError as e:
        sup.write_error = str(e)
        sup.log(f"bilateral run: {e}: stopping the loop (zero command)")
        sup.request_stop()
