"""The CAN drive emulator: 2 x joints CiA 402 drive nodes on a CAN bus that run the plant on SYNC.

It stands in for the rig's drives so the controller can be run over a real (or virtual) bus
without motors.  All nodes share one plant (``plant_drive.DrivenPlant`` over ``_rt.Plant``),
the very plant the in-process simulator integrates, so a lock-step run over the bus reproduces
``bilateral simulate`` to the bit when the controller sends the same commands.  What each
drive does is the shared CiA 402 model (``cia402``); a node's CAN behaviour is ``can_drive``,
the faults it can be told to show ``can_faults``; this module is the bus side: SYNC, NMT,
sessions, timers and the frame dispatch.

Per SYNC k (the k-th SYNC received since the session began), in this order, as
``protocol.py`` states it:

1. k > 0: advance the plant from t_{k-1} with the outputs that were active: by exactly one
   period T in lock-step, by the real time since the last SYNC (whole sub-steps) on the wall
   clock;
2. per drive: RPDO watchdog check, then the RPDO received since SYNC k-1 is taken over
   (controlword through the CiA 402 state machine, then the command); the output is the
   saturated command in "operation enabled", zero in every other state;
3. sense the plant at t_k and answer each operational drive's TPDO1, right away, master
   joints first then slave joints; the TPDO echoes the counter the SYNC carried.

A session is one controller's run: it begins with the NMT start that finds no drive
operational (each controller run ends with NMT stop, or begins with NMT pre-operational to all,
so a crashed run's successor starts a session too).  A session starts the plant at q0 and the
clock and the operator's force profile at zero, so every run sees the same world, whatever ran
before it.  A drive leaving operational (NMT stop, pre-operational, reset) drops its command.

Faults and their resets are the CiA 402 model's (``cia402``); the watchdog trip's EMCY is
"RPDO timeout".  Everything else (NMT, SDO through canopen, heartbeats, EMCY, fault injection)
happens between SYNCs in the same thread, so per-SYNC work is a couple of C calls and a few
frames.

Threading: :meth:`DriveEmulator.run` owns the bus receive side.  Every other public method
may be called from any thread: they take the emulator's lock, so an injection made before a
frame is sent is in force when the emulator handles that frame.

The command line (``bilateral hil``, :func:`main`) is ``can_cli``; the control socket
(:class:`ControlServer`) is ``control``; both are importable from here.
"""

from __future__ import annotations

import array
import heapq
import logging
import math
import os
import threading
import time
from collections.abc import Iterable, Sequence
from typing import Any

import can
import canopen

from .. import _rt
from ..bus.can import protocol as P
from ..bus.can.vbus import frame_to_message
from ..config import Config
from .can_cli import build_parser, main
from .can_drive import EDS_PATH, NODE_COUNTERS, CanDrive, SdoOnlyNode
from .can_faults import FAULT_COMMANDS, QUERY_COMMANDS, inject_fault
from .cia402 import STATE_NAMES, next_state
from .control import ControlServer
from .plant_drive import READINGS_PER_DRIVE, DrivenPlant

__all__ = ["EDS_PATH", "FAULT_COMMANDS", "ControlServer", "DriveEmulator", "build_parser", "main",
           "next_state"]

IDLE_POLL_S = 0.05                # how soon run() notices stop() with a silent bus
# why _rt.CanEmu.disengage() says the C thread stopped reading (can_emu.h's BL_CANEMU_H_*)
_H_FRAME, _H_FAILED, _H_NONFINITE = 1, 2, 3
CANFD_MTU = 72                    # a struct canfd_frame, as the C path hands it off

log = logging.getLogger(__name__)


class DriveEmulator:
    """2 x ``cfg.joints`` emulated CiA 402 drives sharing one plant, on an open python-can bus.

    ``master_nodes`` / ``slave_nodes``: a sequence of ``cfg.joints`` node ids each, or one base
    id per side (then joint j is base + j).  ``lockstep``: advance the plant by exactly T per
    SYNC (deterministic; the watchdog counts SYNC periods) or by the real time between SYNCs.
    ``faults``: injections (dicts as for :meth:`inject`) in force from power-on.
    ``history``: keep this many per-SYNC plant readings (``(k, t, readings)``, readings as
    ``_rt.Plant.sense`` gives them) in :attr:`history` for tests; 0 keeps none.
    ``c_path``: on a bus with a frame fd (the bilateral virtual bus, SocketCAN), SYNC and the
    RPDOs are handled by the C path (``_rt.CanEmu``, rt_ext/can_emu.h) whenever no injection,
    history or live feed needs this module's; False keeps every frame here (the reference).
    ``priority``: the C path thread's SCHED_FIFO priority (0: normal scheduling, also where
    SCHED_FIFO is not permitted)."""

    def __init__(self, cfg: Config, bus: can.BusABC, master_nodes: int | Sequence[int],
                 slave_nodes: int | Sequence[int], lockstep: bool = True, watchdog_ms: int = 50,
                 heartbeat_ms: int = 100, faults: Iterable[dict] | None = None,
                 history: int = 0, eds: str | os.PathLike = EDS_PATH, c_path: bool = True,
                 priority: int = 0):
        n = cfg.joints
        masters, slaves = _node_ids(master_nodes, n), _node_ids(slave_nodes, n)
        ids = masters + slaves
        if len(set(ids)) != len(ids) or not all(1 <= i <= 127 for i in ids):
            raise ValueError(f"node ids must be distinct and in 1..127, got {ids}")
        if not 0 <= watchdog_ms <= 0xFFFF or not 0 <= heartbeat_ms <= 0xFFFF:
            raise ValueError("watchdog_ms and heartbeat_ms are u16 milliseconds")
        self.cfg, self.bus, self.lockstep = cfg, bus, bool(lockstep)
        self.period = cfg.period
        self.watchdog_ms, self.heartbeat_ms = int(watchdog_ms), int(heartbeat_ms)
        self.saturation = cfg.controller.saturation
        enc = cfg.sensors.encoder
        self.encoder_bits = enc.register_bits if enc else P.ENCODER_WIRE_BITS
        if self.encoder_bits > P.ENCODER_WIRE_BITS:
            raise ValueError(f"sensors.encoder.register_bits = {self.encoder_bits}: the TPDO "
                             f"carries a {P.ENCODER_WIRE_BITS}-bit encoder register (its top "
                             "byte echoes the SYNC counter)")
        self.plant = DrivenPlant(cfg, self.lockstep, history)
        self.history = self.plant.history
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # heap of (due, seq, drive, can_id, data, is a good TPDO)
        self._delayed: list[tuple[float, int, CanDrive, int, bytes, bool]] = []
        self._seq = 0
        self.counts = {"syncs": 0, "syncs_ignored": 0, "sync_counter_errors": 0,
                       "frames_ignored": 0, "send_errors": 0, "sessions": 0}
        self.drives = [CanDrive(self, node_id, side, j, side * n + j)
                       for side, side_ids in enumerate((masters, slaves))
                       for j, node_id in enumerate(side_ids)]
        self._by_id = {d.node_id: d for d in self.drives}
        self._by_rpdo = {d.rpdo_id: d for d in self.drives}
        self._by_sdo = {d.sdo_rx_id: d for d in self.drives}
        self.network = canopen.Network(bus)   # never connect(): its Notifier would steal frames
        self._nodes: dict[int, SdoOnlyNode] = {}
        for d in self.drives:
            node = SdoOnlyNode(d.node_id, canopen.import_od(str(eds), d.node_id))
            node.add_read_callback(d.od_read)
            node.add_write_callback(d.od_write)
            self.network[d.node_id] = self._nodes[d.node_id] = node
        self._work_ns_total = 0
        self._work_ns_max = 0
        self._want_c = bool(c_path)
        self.priority = int(priority)
        self.priority_ok = False          # the C path thread got its SCHED_FIFO priority
        self._fast: Any = None            # the _rt.CanEmu while run() runs on a frame fd
        self._c_failed = False            # the bus failed under the C path: Python's from now
        self.plant.on_feed_change = self._feed_changed
        for f in faults or ():
            self.inject(f)

    # ---- lifecycle ---------------------------------------------------------------------

    def run(self) -> None:
        """Power on (boot-up of every node) and serve the bus until :meth:`stop` (at once if
        stop() came first).  A bus error (the bus gone) propagates."""
        with self._lock:
            now = time.monotonic()
            for d in self.drives:
                d.boot(now)
            fast = self._fast = self._make_fast()
        recv, monotonic = self.bus.recv, time.monotonic
        try:
            if fast is not None:
                self.priority_ok = fast.start()
                with self._lock:
                    self._try_engage()
            while not self._stop.is_set():
                if fast is not None and fast.engaged():
                    # the C thread reads the bus; it wakes us for a frame that is ours
                    if fast.wait(IDLE_POLL_S):
                        with self._lock:
                            self._disengage()
                            self._try_engage()
                    continue
                now = monotonic()
                due = self._next_due()
                if due <= now:
                    with self._lock:
                        self._service(monotonic())
                        self._try_engage()
                    continue
                msg = recv(min(due - now, IDLE_POLL_S))
                if msg is not None:
                    with self._lock:
                        self._dispatch(msg)
                        self._try_engage()
        finally:
            if fast is not None:
                with self._lock:
                    self._disengage()
                    self._fast = None
                fast.stop()

    def start(self) -> DriveEmulator:
        """Run in a daemon thread (for tests and embedding)."""
        self._stop.clear()
        self._thread = threading.Thread(target=self.run, name="drive-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout)

    def __enter__(self) -> DriveEmulator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ---- observation -------------------------------------------------------------------

    def counters(self) -> dict:
        """Per node: SYNCs it saw, TPDOs sent, RPDOs received, watchdog trips, ...
        ``{node_id: {name: count}}``."""
        with self._lock:
            self._pull()
            return {d.node_id: dict(d.counts) for d in self.drives}

    def totals(self) -> dict:
        """The emulator's own counters (SYNCs counted and ignored, bad SYNC counters, frames
        ignored, send errors, per-SYNC work in us) and the node counters summed."""
        with self._lock:
            self._pull()
            out: dict[str, Any] = dict(self.counts)
            for name in NODE_COUNTERS:
                if name != "syncs":
                    out[name] = sum(d.counts[name] for d in self.drives)
            syncs = max(1, self.counts["syncs"])
            out["sync_work_us_mean"] = self._work_ns_total / syncs / 1e3
            out["sync_work_us_max"] = self._work_ns_max / 1e3
            return out

    def node_state(self, node: int) -> dict:
        with self._lock:
            self._pull()
            d = self.drive(node)
            return {"node": d.node_id, "side": ("master", "slave")[d.side],
                    "joint": d.joint, "nmt": d.nmt, "state": d.state,
                    "statusword": d.statusword, "command": d.command_uv / P.COMMAND_UV_PER_UNIT,
                    "output": d.output, "error_code": d.error_code,
                    "watchdog_ms": d.wd_ms, "heartbeat_ms": d.hb_ms, "silent": d.silent,
                    "deaf": d.deaf, "cause_active": d.cause_active,
                    "tpdo_state": None if d.last_sw is None else P.state_402(d.last_sw)}

    def can_filters(self) -> list[can.typechecking.CanFilter]:
        """python-can receive filters for exactly the frames the emulator acts on, for a bus
        the emulator owns (on the bilateral bus the hub then drops the rest)."""
        ids = [P.NMT, P.SYNC] + [d.rpdo_id for d in self.drives]
        ids += [d.sdo_rx_id for d in self.drives]
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]

    def applied(self) -> list[float]:
        """The outputs the plant integrates with now (master joints first)."""
        with self._lock:
            self._pull()
            return list(self.plant.applied)

    @property
    def sync_index(self) -> int:
        """Index k the next SYNC will get."""
        with self._lock:
            self._pull()
            return self.plant.k

    def drive(self, node: Any) -> CanDrive:
        """The drive node ``node``; ValueError names the nodes there are."""
        try:
            return self._by_id[int(node)]
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"no drive node {node!r} (nodes: "
                             f"{', '.join(str(i) for i in self._by_id)})") from None

    # ---- fault injection ---------------------------------------------------------------

    def inject(self, req: dict) -> dict:
        """Apply one injection or query, given as the control socket's JSON object (the
        commands are in ``can_faults``).  Returns ``{"ok": ...}``."""
        cmd = req.get("cmd") if isinstance(req, dict) else None
        try:
            if cmd == "counters":
                return {"ok": True, "counters": self.counters(), "totals": self.totals()}
            if cmd == "state":
                with self._lock:    # k and t of the same cycle
                    self._pull()
                    k, t = self.plant.k, self.plant.t_now()
                return {"ok": True, "nodes": {d.node_id: self.node_state(d.node_id)
                                              for d in self.drives}, "k": k, "t": t}
            if cmd == "stop":
                self.stop(timeout=0)
                return {"ok": True}
            if cmd not in FAULT_COMMANDS:
                return {"ok": False, "error": f"unknown cmd {cmd!r} (one of "
                                              f"{', '.join(FAULT_COMMANDS + QUERY_COMMANDS)})"}
            with self._lock:
                # the C path hands the state back, the injection then keeps the Python path
                self._disengage()
                inject_fault(self.drives, self.drive, cmd, req, time.monotonic())
                self._wake()
            return {"ok": True}
        except (KeyError, ValueError, TypeError) as e:
            return {"ok": False, "error": str(e).strip("'\"")}

    def drop_tpdos(self, node: int, n: int = 1) -> None:
        self._check(self.inject({"cmd": "drop", "node": node, "n": n}))

    def delay_tpdos(self, node: int, us: float) -> None:
        self._check(self.inject({"cmd": "delay", "node": node, "us": us}))

    def malformed(self, node: int, kind: str = "dlc", n: int = 1, **kw) -> None:
        self._check(self.inject({"cmd": "malformed", "node": node, "kind": kind, "n": n, **kw}))

    def overcurrent(self, node: int) -> None:
        self._check(self.inject({"cmd": "overcurrent", "node": node}))

    def silence(self, node: int) -> None:
        self._check(self.inject({"cmd": "silent", "node": node}))

    def recover(self, node: int | None = None) -> None:
        self._check(self.inject({"cmd": "clear", "node": node}))

    @staticmethod
    def _check(reply: dict) -> None:
        if not reply["ok"]:
            raise ValueError(reply["error"])

    # ---- the C path ----------------------------------------------------------------------

    def _make_fast(self) -> Any:
        """The C path over this bus's frame fd, or None (a bus without one, or c_path off)."""
        if not self._want_c:
            return None
        from can.interfaces.socketcan import SocketcanBus

        from ..bus.can.vbus import BilateralVirtualBus
        if not isinstance(self.bus, (BilateralVirtualBus, SocketcanBus)):
            return None
        try:
            fd = self.bus.fileno()
        except (NotImplementedError, OSError, ValueError):
            return None
        if fd < 0:
            return None
        nodes = [(d.node_id, d.index) for d in self.drives]
        return _rt.CanEmu(self.plant.c_plant, fd, nodes, self.cfg.joints, self.lockstep,
                          self.period, self.plant.substep, self.saturation, self.priority)

    def _c_path_ok(self) -> bool:
        """No injection, history or live feed needs the Python path."""
        p = self.plant
        if self._c_failed or p.keeps_history or p.live is not None or self._delayed:
            return False
        return not any(d.drop or d.delay_s > 0.0 or d.malformed or d.silent or d.deaf
                       for d in self.drives)

    def _try_engage(self) -> None:
        """Hand the state to the C path if it may run (run()'s thread, the lock held)."""
        fast = self._fast
        if fast is None or fast.engaged() or not self._c_path_ok():
            return
        if not fast.alive():
            self._c_path_lost("its thread has exited")
            return
        try:
            fast.engage(self._emu_state(), [_drive_state(d) for d in self.drives])
        except RuntimeError:
            if fast.alive():
                raise
            self._c_path_lost("its thread has exited")   # just now: the state stayed here

    def _c_path_lost(self, why: str) -> None:
        """The C path is gone for good: the Python path serves the bus from now on."""
        if not self._c_failed:
            self._c_failed = True
            log.warning("CAN drive emulator: the C path stopped (%s); the Python path "
                        "serves the bus from now on", why)

    def _feed_changed(self) -> None:
        """A live feed was attached (or removed): the C path has none, so the state comes
        back to this module's path now (it stays there while the feed is attached)."""
        with self._lock:
            self._disengage()
            self._wake()

    def _disengage(self) -> None:
        """Take the state back from the C path (the lock held); a frame it handed off is
        handled now, in its place in the bus's order."""
        fast = self._fast
        if fast is None or not fast.engaged():
            return
        got = fast.disengage()
        if got is None:
            return
        emu, drives, frame, why = got
        self._set_state(emu, drives)
        if why == _H_FAILED:
            # the bus failed under the C path (or its thread exited): run()'s own receive
            # reports a failed bus from now on
            self._c_path_lost("the bus failed under it, or its thread exited")
        elif why == _H_NONFINITE:
            # the SYNC stopped where the Python path's quantize_force raises: raise the same
            P.quantize_force(emu["bad_force"])
            raise ValueError(f"force reading {emu['bad_force']!r} is not finite")
        if frame is not None:
            self._dispatch(_handoff_message(frame, self.bus))

    def _pull(self) -> None:
        """The C path's state into the Python objects, for a query (the lock held)."""
        fast = self._fast
        if fast is not None and fast.engaged():
            self._set_state(*fast.snapshot())

    def _wake(self) -> None:
        fast = self._fast
        if fast is not None:
            fast.notify()

    def _emu_state(self) -> dict:
        p = self.plant
        st: dict[str, Any] = {name: self.counts[name] for name in _C_EMU_COUNTS}
        st.update(started=int(p.started), k=p.k, sub=p.clock_state()[0],
                  wall_ref=p.clock_state()[1], applied=list(p.applied),
                  work_ns_total=self._work_ns_total, work_ns_max=self._work_ns_max)
        return st

    def _set_state(self, emu: dict, drives: list[dict]) -> None:
        p = self.plant
        for name in _C_EMU_COUNTS:
            self.counts[name] = emu[name]
        p.started = bool(emu["started"])
        p.k = emu["k"]
        p.set_clock_state(emu["sub"], emu["wall_ref"])
        p.applied[:] = array.array("d", emu["applied"])
        self._work_ns_total, self._work_ns_max = emu["work_ns_total"], emu["work_ns_max"]
        for d, st in zip(self.drives, drives, strict=True):
            _set_drive_state(d, st)

    # ---- the receive side --------------------------------------------------------------

    def _dispatch(self, msg: can.Message) -> None:
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            self.counts["frames_ignored"] += 1
            return
        cid = msg.arbitration_id
        if cid == P.SYNC:
            self._on_sync(msg.data, time.monotonic())
            return
        d = self._by_rpdo.get(cid)
        if d is not None:
            d.on_rpdo(msg.data, msg.dlc, time.monotonic())
        elif cid == P.NMT:
            self._on_nmt(msg.data, time.monotonic())
        else:
            d = self._by_sdo.get(cid)
            if d is not None and not d.silent and d.nmt != P.HB_STOPPED:
                d.counts["sdo_requests"] += 1
                self.network.notify(cid, msg.data, msg.timestamp)

    def _on_sync(self, data, now: float) -> None:
        plant = self.plant
        if not plant.started:
            self.counts["syncs_ignored"] += 1
            return
        t0 = time.perf_counter_ns()
        k_next = plant.k
        # the TPDOs echo what the SYNC carried: the controller's own count is the one that says
        # which SYNC an answer belongs to
        echo = data[0] if data else P.sync_counter(k_next)
        if echo != P.sync_counter(k_next):
            self.counts["sync_counter_errors"] += 1
        k, t = plant.cycle(now)
        self.counts["syncs"] += 1
        for d in self.drives:
            d.counts["syncs"] += not d.silent
            d.cycle(k, now)
        out = plant.sense(k, t)
        for d in self.drives:
            base = READINGS_PER_DRIVE * d.index
            d.last_enc = enc = int(out[base]) & P.ENCODER_WIRE_MASK
            d.last_force_mv = force = P.quantize_force(out[base + 1])
            if d.nmt == P.HB_OPERATIONAL and not d.silent:
                d.last_echo, d.last_sw = echo, d.statusword
                d.tpdo(P.pack_tpdo(d.statusword, enc, echo, force), now)
        dt = time.perf_counter_ns() - t0
        self._work_ns_total += dt
        if dt > self._work_ns_max:
            self._work_ns_max = dt

    def _on_nmt(self, data, now: float) -> None:
        if len(data) < 2:
            self.counts["frames_ignored"] += 1
            return
        cmd, target = data[0], data[1]
        if cmd == P.NMT_START and not any(d.nmt == P.HB_OPERATIONAL for d in self.drives):
            self._new_session()
        for d in self.drives:
            if target not in (0, d.node_id) or d.silent:
                continue
            if d.nmt == P.HB_OPERATIONAL and cmd != P.NMT_START:
                d.leave(now)
            if cmd == P.NMT_START:
                d.nmt = P.HB_OPERATIONAL
                self.plant.started = True
            elif cmd == P.NMT_STOP:
                d.nmt = P.HB_STOPPED
            elif cmd == P.NMT_PRE_OPERATIONAL:
                d.nmt = P.HB_PRE_OPERATIONAL
            elif cmd == P.NMT_RESET_NODE:
                d.reset_application()
                d.reset_communication()
                self._nodes[d.node_id].data_store.clear()
                d.update_output(now)
                d.boot(now)
            elif cmd == P.NMT_RESET_COMMUNICATION:
                d.reset_communication()
                d.boot(now)
        if not any(d.nmt == P.HB_OPERATIONAL for d in self.drives):
            self.plant.started = False  # the session is over: the plant waits for the next one

    def _new_session(self) -> None:
        """A controller run begins: the plant at q0, the clock and the force profile at zero.
        Drive states stay (the controller has just walked them by SDO)."""
        self.plant.new_session()
        self._delayed.clear()          # answers to the last session's SYNCs are not this one's
        self.counts["sessions"] += 1
        for d in self.drives:
            d.new_session()

    # ---- timers and sending ------------------------------------------------------------

    def _next_due(self) -> float:
        due = self._delayed[0][0] if self._delayed else math.inf
        for d in self.drives:
            if d.hb_due < due:
                due = d.hb_due
            if d.wd_due < due:
                due = d.wd_due
        return due

    def _service(self, now: float) -> None:
        delayed = self._delayed
        while delayed and delayed[0][0] <= now:
            _, _, d, can_id, data, good = heapq.heappop(delayed)
            d.counts["tpdos_sent"] += good
            self.send(can_id, data)
        for d in self.drives:
            d.heartbeat_timer(now)
            d.watchdog_timer(now)

    def send(self, can_id: int, data: bytes) -> None:
        """One frame on the bus (a node's, with the lock held)."""
        try:
            self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
        except can.CanError:
            # a full or closed bus must not take the other drives down with it
            self.counts["send_errors"] += 1

    def send_later(self, due: float, d: CanDrive, can_id: int, data: bytes, good: bool) -> None:
        """A delayed TPDO of ``d``, sent at wall time ``due`` (counted as sent then, if
        ``good``)."""
        self._seq += 1
        heapq.heappush(self._delayed, (due, self._seq, d, can_id, data, good))


_C_EMU_COUNTS = ("syncs", "syncs_ignored", "sync_counter_errors", "frames_ignored",
                 "send_errors")
_C_DRIVE_COUNTS = ("syncs", "tpdos_sent", "rpdos_received", "rpdos_ignored",
                   "rpdo_length_errors", "rpdo_counter_errors", "watchdog_trips", "emcys_sent",
                   "heartbeats_sent", "fault_resets", "fault_resets_refused")
_C_DRIVE_PLAIN = ("nmt", "cw", "answered", "error_code", "error_register", "command_uv",
                  "output", "pd_k", "pd_wall", "wd_s", "wd_periods", "wd_due", "wd_ms",
                  "hb_ms", "hb_due", "last_enc", "last_force_mv", "last_echo")


def _drive_state(d: CanDrive) -> dict:
    """A drive's state as _rt.CanEmu takes it (can_emu_py.c's field names)."""
    st: dict[str, Any] = {name: getattr(d, name) for name in _C_DRIVE_PLAIN}
    st.update({name: d.counts[name] for name in _C_DRIVE_COUNTS})
    pend = d.pending
    st.update(state=STATE_NAMES.index(d.state), cause_active=int(d.cause_active),
              armed=int(d.armed), pending=int(pend is not None),
              pend_cw=pend[0] if pend else 0, pend_cmd=pend[1] if pend else 0,
              pend_tag=pend[2] if pend else 0,
              last_sw=-1 if d.last_sw is None else d.last_sw)
    return st


def _set_drive_state(d: CanDrive, st: dict) -> None:
    for name in _C_DRIVE_PLAIN:
        setattr(d, name, st[name])
    for name in _C_DRIVE_COUNTS:
        d.counts[name] = st[name]
    d.state = STATE_NAMES[st["state"]]
    d.cause_active, d.armed = bool(st["cause_active"]), bool(st["armed"])
    d.pending = (st["pend_cw"], st["pend_cmd"], st["pend_tag"]) if st["pending"] else None
    d.last_sw = None if st["last_sw"] < 0 else st["last_sw"]


def _handoff_message(frame: bytes, bus: can.BusABC) -> can.Message:
    """The frame the C path handed off as python-can's receive would have given it."""
    if len(frame) == CANFD_MTU:
        can_id, length, flags = int.from_bytes(frame[:4], "little"), frame[4], frame[5]
        ext = bool(can_id & 0x80000000)
        return can.Message(timestamp=time.time(), channel=bus.channel_info,
                           arbitration_id=can_id & (0x1FFFFFFF if ext else 0x7FF),
                           is_extended_id=ext, is_remote_frame=bool(can_id & 0x40000000),
                           is_error_frame=bool(can_id & 0x20000000), is_rx=True, is_fd=True,
                           bitrate_switch=bool(flags & 0x01),
                           error_state_indicator=bool(flags & 0x02),
                           dlc=length, data=frame[8:8 + length])
    return frame_to_message(frame, time.time(), bus.channel_info)


def _node_ids(spec: int | Sequence[int], n: int) -> list[int]:
    if isinstance(spec, int):
        return [spec + j for j in range(n)]
    ids = [int(i) for i in spec]
    if len(ids) != n:
        raise ValueError(f"expected {n} node ids (one per joint), got {ids}")
    return ids


if __name__ == "__main__":
    import sys

    sys.exit(main())
