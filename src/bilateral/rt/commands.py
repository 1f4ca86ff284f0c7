"""What `bilateral ctl` can ask a run: status, estop, reset, set and stop.

``Commands.handle`` is the control socket's handler (``control_server.JsonLineServer``), run
on the socket's selector thread, and the live view's (``live.control``), run on the Foxglove
SDK's threads.  E-stop, status and stop are answered there at once; reset
(which waits for the loop) and set (which runs the stability gate in the gate worker) each go
to a thread of their own, one of each kind at a time, and the server sends their reply when
it is ready.  An e-stop that comes while the drives are still being set up is latched and
holds from the loop's first period.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from typing import TYPE_CHECKING

from .. import record
from . import faults
from .rate_limit import TokenBucket

if TYPE_CHECKING:
    from .supervisor import Supervisor

LIVE_KEYS = ("controller.kp", "controller.kv", "controller.kd", "controller.pe")
# Events a client's requests write to the trace beyond changes of state (a repeated e-stop, a
# reset refused or with nothing to clear): a token bucket, so that a client repeating them
# cannot grow the trace faster than the rig's own samples do.
CLIENT_EVENT_BURST = 20
CLIENT_EVENT_RATE = 2.0   # a second


class Commands:
    def __init__(self, sup: Supervisor):
        self.sup = sup
        # the kinds in the background: asked for by the control socket's selector thread and
        # the live view's (live.control), so under _busy_lock
        self._busy: set[str] = set()
        self._busy_lock = threading.Lock()
        # the e-stop state the last request asked for (None: none yet), and the client-event
        # bucket with what it held back: under _busy_lock, for the same two threads
        self._estop_asked: bool | None = None
        self._events = TokenBucket(CLIENT_EVENT_BURST, CLIENT_EVENT_RATE)

    def handle(self, req: dict) -> dict | Future:
        """One control-socket request, on the socket's selector thread: e-stop, status and stop
        are answered here at once; reset and set (which wait, or run the gate) go to a
        thread of their own, one of each at a time, and their reply follows when done."""
        sup = self.sup
        cmd = req.get("cmd")
        engage = req.get("engage", True)
        unreadable = cmd == "estop" and not isinstance(engage, bool)
        if unreadable:
            engage = True   # an e-stop request that cannot be read never releases
        if cmd == "estop" and sup.rt is None:
            with sup.arming:
                if sup.rt is None:
                    # the drives may already be enabled during set-up: an e-stop must not
                    # wait for the loop; it is latched and holds from the loop's first period
                    sup.early_estop = engage
                    self._estop_event(engage, "e-stop " + (
                        "engaged during start-up: the loop starts in fault" if engage
                        else "released during start-up"))
                    return _unreadable_engage() if unreadable else {"ok": True, "latched": True}
        if sup.rt is None:
            # `ctl` retries this until its deadline: the drive set-up can take seconds
            return {"ok": False, "reason": "starting",
                    "error": "the run is still starting: the loop is not armed yet"}
        if cmd == "status":
            return {"ok": True, "status": sup.status()}
        if cmd == "estop":
            self.estop(engage)
            return _unreadable_engage() if unreadable else {"ok": True}
        if cmd == "stop":
            sup.request_stop()
            return {"ok": True}
        if cmd == "reset":
            def reset() -> dict:
                r = self.reset()
                return {"ok": r["cleared"], **r,
                        **({} if r["cleared"] else {
                            "reason": "failed",
                            "error": r.get("error")
                            or f"reset refused: still in fault: {r['active']}"})}
            return self._in_background("reset", reset)
        if cmd == "set":
            key, value = str(req.get("key", "")), str(req.get("value", ""))
            if key not in LIVE_KEYS:   # cheap: no need for a thread to say no
                return self.set_value(key, value)
            return self._in_background("set", lambda: self.set_value(key, value))
        return {"ok": False, "reason": "bad_input",
                "error": f"unknown command {str(cmd)[:40]!r} (status, estop, reset, set, stop)"}

    def _in_background(self, kind: str, fn: Callable[[], dict]) -> dict | Future:
        """Run ``fn`` on a thread of its own and return the Future of its reply; a second
        request of the same kind while one runs is refused as busy."""
        busy = self._busy
        with self._busy_lock:
            if kind in busy:
                return {"ok": False, "reason": "busy",
                        "error": f"busy: another {kind} is in progress; try again when it is "
                                 "done"}
            busy.add(kind)
        fut: Future = Future()

        def work() -> None:
            try:
                reply = fn()
            except Exception as e:  # noqa: BLE001 - a bug: one line to the client, the run goes on
                reply = {"ok": False, "reason": "failed",
                         "error": f"{kind}: internal error: {type(e).__name__}: {e}"}
            with self._busy_lock:
                busy.discard(kind)
            fut.set_result(reply)

        threading.Thread(target=work, name=f"bilateral-ctl-{kind}", daemon=True).start()
        return fut

    # -- the commands (any thread, once the run is armed) --------------------------------------

    def estop(self, engage: bool = True) -> None:
        rt = self.sup.rt
        assert rt is not None
        rt.command(estop=int(engage))
        self._estop_event(engage, "e-stop " + ("engaged" if engage else "released"))

    def _estop_event(self, engage: bool, message: str) -> None:
        """A change of the asked-for e-stop state is always written; the same request again
        only as the client-event bucket allows."""
        with self._busy_lock:
            changed, self._estop_asked = self._estop_asked != engage, engage
        self._client_event("warning", message, always=changed)

    def _client_event(self, level: str, message: str, always: bool = False) -> None:
        """An event a client's request caused, through the bucket (see CLIENT_EVENT_BURST);
        the next one written says how many were held back."""
        with self._busy_lock:
            held = self._events.take(always)
        if held is None:
            return
        if held:
            message += f" ({held} repeated client request(s) before this one not logged)"
        self.sup.events.put(level, message)

    def reset(self, wait: float = 2.0) -> dict:
        """Ask the loop to clear its latched fault and report what happened: the loop holds a
        request pending while a driver recovers, so wait (at most ``wait`` s) until the fault
        clears or the loop drops the request."""
        sup, rt = self.sup, self.sup.rt
        assert rt is not None
        before = rt.status()["fault"]
        too_far = self.gap_too_large() if before else ""
        if too_far:
            # dVRK aligns before it teleoperates: the coupling re-engages only near the far side
            msg = f"reset refused: {too_far}"
            self._client_event("warning", msg)
            return {"fault": before, "cleared": False, "active": faults.describe(before),
                    "pending": False, "error": msg}
        bus_side = getattr(sup.drives, "before_reset", None)
        if before and bus_side is not None:
            # EtherCAT: a slave out of OP comes back by the bus's acyclic path, not in-band
            said = bus_side()
            if said:
                sup.events.put("info", f"reset: {said}")
        rt.command(reset=1)
        deadline = time.monotonic() + wait
        while True:
            st = rt.status()
            # decided once the loop has taken this request (its mailbox is read once a
            # period, later when the host pauses) and no longer holds it pending
            taken = st["reset_seen"] == st["reset_requested"]
            if (taken and (st["fault"] == 0 or not st["reset_pending"])) \
                    or time.monotonic() >= deadline:
                break
            time.sleep(min(0.005, max(0.0, deadline - time.monotonic())))
        cleared = st["fault"] == 0
        active = faults.describe(st["fault_active"] or st["fault"]) if not cleared else "none"
        if cleared and before:
            engage = getattr(sup.cfg.rt, "engage_time", 0.0)
            sup.events.put("info", f"fault cleared by reset ({faults.describe(before)}); "
                           + (f"the coupling re-engages over rt.engage_time = {engage:g} s"
                              if engage else "the coupling re-engages at once "
                                             "(rt.engage_time = 0)"))
        elif cleared:
            self._client_event("info", "reset: no fault to clear")
        else:
            self._client_event("warning", f"reset refused: still in fault: {active}")
        return {"fault": st["fault"], "cleared": cleared, "active": active,
                "pending": bool(st["reset_pending"])}

    def gap_too_large(self) -> str:
        """Why the sides are too far apart to re-engage ("" when they are not), from the last
        period the drain has seen: while it engages the slave follows the master's motion
        shifted by the gap, so a gap over limits.engage_gap would put the slave that far from
        where the master commands it."""
        cfg = self.sup.cfg
        row, n = self.sup.last_row, cfg.joints
        if row is None:
            return ""
        alpha, limit = cfg.controller.alpha, cfg.limits.engage_gap
        for j in range(n):
            gap = (row[record.index("q_meas", "slave", j, n)]
                   - alpha * row[record.index("q_meas", "master", j, n)])
            if not abs(gap) <= limit:
                return (f"joint {j}: the slave is {gap:+.3g} rad from where the master puts it "
                        f"(limits.engage_gap {limit:g} rad); bring the handle back toward the "
                        "slave and reset again")
        return ""

    def set_value(self, key: str, value: str) -> dict:
        """Check ``key=value`` in the gate worker (out of this process: its parse and gate
        cost what the value makes them cost) and apply the gains it accepts.  The reply's
        ``reason`` is bad_input, refused or failed when it is not applied."""
        from ..analysis import gate_worker

        sup = self.sup
        if key not in LIVE_KEYS:
            return {"ok": False, "reason": "bad_input",
                    "error": f"ctl set: {gate_worker._key(key)}: only {', '.join(LIVE_KEYS)} "
                             "can change while running"}
        r = gate_worker.check(sup.cfg, key, value)
        if not r["ok"]:
            return r
        new = dataclasses.replace(sup.cfg, controller=dataclasses.replace(
            sup.cfg.controller, **r["controller"]))
        c, tmax_s = new.controller, r["T_max"]
        tmax = round(tmax_s * 1e9) if math.isfinite(tmax_s) else 0
        rt = sup.rt
        assert rt is not None
        rt.command(kp=c.kp, kv=c.kv, kd=c.kd, pe=c.pe, tmax_ns=tmax)
        sup.cfg = new
        sup.events.put("info", f"set {key}={getattr(c, key.split('.')[-1]):g}: {r['gate']}")
        return {"ok": True, "gate": r["gate"]}


def _unreadable_engage() -> dict:
    return {"ok": False, "reason": "bad_input",
            "error": 'estop: "engage" must be true or false; the e-stop was engaged'}
