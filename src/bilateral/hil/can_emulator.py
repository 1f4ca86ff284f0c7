"""The drive emulator: 2 x joints CiA 402 drive nodes on a CAN bus that run the plant on SYNC.

It stands in for the rig's drives so the controller can be run over a real (or virtual) bus
without motors.  All nodes share one ``_rt.Plant``, the very plant the
in-process simulator integrates, so a lock-step run over the bus reproduces ``bilateral
simulate`` to the bit when the controller sends the same commands.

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

A fault (over-current, RPDO watchdog) latches "fault" with zero output; a rising edge on
controlword bit 7 takes the drive to "switch on disabled" only once the cause is gone, as a
drive refuses a fault reset while its over-current or under-voltage condition persists.  A
watchdog trip's cause is gone with the RPDO that carries the reset; an injected over-current
is gone at once unless injected with ``"persist": true`` (then until ``recover``).

Everything else (NMT, SDO through canopen, heartbeats, EMCY, fault injection) happens
between SYNCs in the same thread, so per-SYNC work is a couple of C calls and a few frames.

Threading: :meth:`DriveEmulator.run` owns the bus receive side.  Every other public method
may be called from any thread: they take the emulator's lock, so an injection made before a
frame is sent is in force when the emulator handles that frame.
"""

from __future__ import annotations

import argparse
import array
import heapq
import math
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import can
import canopen
from canopen.sdo import SdoAbortedError

from .. import __version__, model
from ..bus.can import protocol as P
from ..config import Config
from ..errors import BilateralError, ConfigError
from ..rt.control_server import JsonLineServer

__all__ = ["DriveEmulator", "EDS_PATH", "FAULT_COMMANDS", "main"]

EDS_PATH = Path(__file__).parent.parent / "bus" / "can" / "bilateral-drive.eds"

# CiA 301 values protocol.py does not need (the controller never acts on them)
EMCY_PDO_LENGTH = 0x8210          # PDO not processed due to length error
ERR_REG_GENERIC, ERR_REG_CURRENT, ERR_REG_COMMUNICATION = 0x01, 0x02, 0x10
SDO_ABORT_VALUE_RANGE = 0x06090030
MODE_VOLTAGE = -1                 # 0x6060: the manufacturer-specific voltage mode

DEFAULT_GARBAGE_ID = 0x7FF        # unused by the CiA 301 predefined connection set
IDLE_POLL_S = 0.05                # how soon run() notices stop() with a silent bus

SOD, RTSO, SO, OE, QSA, FAULT = ("switch on disabled", "ready to switch on", "switched on",
                                 "operation enabled", "quick stop active", "fault")

FAULT_COMMANDS = ("drop", "delay", "malformed", "overcurrent", "silent", "deaf", "recover",
                  "clear")
QUERY_COMMANDS = ("counters", "state", "stop")


def next_state(state: str, cw: int) -> str:
    """CiA 402 state after controlword ``cw`` (fault reset, an edge, is handled by the caller).

    Strict on purpose: each transition needs its own command, so 0x0F in "ready to switch on"
    does not do the 3+4 shortcut CiA 402 allows.  A controller that relies on the shortcut
    fails here rather than on a drive that does not implement it."""
    if state == FAULT or cw & P.CW_FAULT_RESET:
        return state
    if not cw & 0x02:                           # disable voltage
        return SOD
    if not cw & 0x04:                           # quick stop
        return QSA if state in (OE, QSA) else SOD
    if state == QSA:                            # leaves only by disable voltage
        return state
    if not cw & 0x01:                           # shutdown
        return RTSO if state in (SOD, RTSO, SO, OE) else state
    if not cw & 0x08:                           # switch on / disable operation
        return SO if state in (RTSO, SO, OE) else state
    return OE if state in (SO, OE) else state   # enable operation


class _SdoOnlyNode(canopen.LocalNode):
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


NODE_COUNTERS = ("syncs", "tpdos_sent", "tpdos_dropped", "tpdos_malformed", "tpdos_delayed",
                 "rpdos_received", "rpdos_ignored", "rpdo_length_errors", "rpdo_counter_errors",
                 "watchdog_trips", "emcys_sent", "heartbeats_sent", "sdo_requests",
                 "fault_resets", "fault_resets_refused")


class _Drive:
    """One drive node: CiA 402 state, its share of the plant, its injected faults."""

    def __init__(self, emu: DriveEmulator, node_id: int, side: int, joint: int, index: int):
        self.node_id, self.side, self.joint, self.index = node_id, side, joint, index
        self.tpdo_id = P.TPDO1_BASE + node_id
        self.rpdo_id = P.RPDO1_BASE + node_id
        self.emcy_id = P.EMCY_BASE + node_id
        self.hb_id = P.HEARTBEAT_BASE + node_id
        self.sdo_rx_id = P.SDO_RX_BASE + node_id
        self.counts = dict.fromkeys(NODE_COUNTERS, 0)
        self.nmt = P.HB_BOOTUP
        self.hb_due = math.inf
        self.wd_due = math.inf           # wall clock only
        self.last_enc = 0
        self.last_force_mv = 0
        self.last_echo = 0
        self.last_sw = None              # statusword of the last TPDO: the state at the last SYNC
        self.pending = None              # (controlword, command uV, counter) for the next SYNC
        # injected faults
        self.drop = 0
        self.delay_s = 0.0
        self.malformed: deque = deque()
        self.silent = False
        self.deaf = False                # hears no RPDO (its watchdog runs out), still talks
        self.cause_active = False        # the fault's cause persists: a fault reset is refused
        self.reset_application(emu)
        self.reset_communication(emu)

    def reset_application(self, emu: DriveEmulator) -> None:
        self.state = SOD
        self.cw = 0
        self.command_uv = 0
        self.counter_answered = 0
        self.output = 0.0
        self.error_code = 0
        self.error_register = 0
        self.pending = None
        self.armed = False               # the watchdog runs from the first RPDO on
        self.rpdo_k = 0
        self.rpdo_wall = 0.0
        self.wd_due = math.inf
        self.set_watchdog(emu, emu.watchdog_ms)

    def reset_communication(self, emu: DriveEmulator) -> None:
        self.hb_ms = emu.heartbeat_ms

    def set_watchdog(self, emu: DriveEmulator, ms: int) -> None:
        self.wd_ms = int(ms)
        self.wd_s = self.wd_ms / 1000.0
        # lock-step measures the timeout in SYNC periods so runs are deterministic
        self.wd_periods = self.wd_s / emu.period

    @property
    def statusword(self) -> int:
        return P.SW_VALUE[self.state]

    def can_emcy(self) -> bool:
        return not self.silent and self.nmt in (P.HB_OPERATIONAL, P.HB_PRE_OPERATIONAL)


class DriveEmulator:
    """2 x ``cfg.joints`` emulated CiA 402 drives sharing one plant, on an open python-can bus.

    ``master_nodes`` / ``slave_nodes``: a sequence of ``cfg.joints`` node ids each, or one base
    id per side (then joint j is base + j).  ``lockstep``: advance the plant by exactly T per
    SYNC (deterministic; the watchdog counts SYNC periods) or by the real time between SYNCs.
    ``faults``: injections (dicts as for :meth:`inject`) in force from power-on.
    ``history``: keep this many per-SYNC plant readings (``(k, t, readings)``, readings as
    ``_rt.Plant.sense`` gives them) in :attr:`history` for tests; 0 keeps none."""

    def __init__(self, cfg: Config, bus: can.BusABC, master_nodes: int | Sequence[int],
                 slave_nodes: int | Sequence[int], lockstep: bool = True, watchdog_ms: int = 50,
                 heartbeat_ms: int = 100, faults: Iterable[dict] | None = None,
                 history: int = 0, eds: str | os.PathLike = EDS_PATH):
        from .. import _rt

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
        self._loop = _rt.Plant(model.loop_spec(cfg))
        self._n = n
        self._h = cfg.period / cfg.environment.substeps
        self._applied = array.array("d", bytes(8 * 2 * n))
        self._out = array.array("d", bytes(8 * 12 * n))
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._delayed: list = []   # heap of (due, seq, drive, can_id, data, is a good TPDO)
        self._seq = 0
        self.history: deque = deque(maxlen=max(0, int(history)))
        self._keep_history = bool(history)
        self.drives = [_Drive(self, node_id, side, j, side * n + j)
                       for side, side_ids in enumerate((masters, slaves))
                       for j, node_id in enumerate(side_ids)]
        self._by_id = {d.node_id: d for d in self.drives}
        self._by_rpdo = {d.rpdo_id: d for d in self.drives}
        self._by_sdo = {d.sdo_rx_id: d for d in self.drives}
        self.network = canopen.Network(bus)   # never connect(): its Notifier would steal frames
        for d in self.drives:
            node = _SdoOnlyNode(d.node_id, canopen.import_od(str(eds), d.node_id))
            node.add_read_callback(self._od_reader(d))
            node.add_write_callback(self._od_writer(d))
            self.network[d.node_id] = node
        self._reset_clock()
        self.counts = {"syncs": 0, "syncs_ignored": 0, "sync_counter_errors": 0,
                       "frames_ignored": 0, "send_errors": 0, "sessions": 0}
        self._work_ns_total = 0
        self._work_ns_max = 0
        for f in faults or ():
            self.inject(f)

    # ---- lifecycle ---------------------------------------------------------------------

    def run(self) -> None:
        """Power on (boot-up of every node) and serve the bus until :meth:`stop` (at once if
        stop() came first).  A bus error (the bus gone) propagates."""
        with self._lock:
            now = time.monotonic()
            for d in self.drives:
                self._boot(d, now)
        recv, monotonic = self.bus.recv, time.monotonic
        while not self._stop.is_set():
            now = monotonic()
            due = self._next_due()
            if due <= now:
                with self._lock:
                    self._service(monotonic())
                continue
            msg = recv(min(due - now, IDLE_POLL_S))
            if msg is not None:
                with self._lock:
                    self._dispatch(msg)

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
            return {d.node_id: dict(d.counts) for d in self.drives}

    def totals(self) -> dict:
        """The emulator's own counters (SYNCs counted and ignored, bad SYNC counters, frames
        ignored, send errors, per-SYNC work in us) and the node counters summed."""
        with self._lock:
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
            d = self._drive(node)
            return {"node": d.node_id, "side": ("master", "slave")[d.side],
                    "joint": d.joint, "nmt": d.nmt, "state": d.state,
                    "statusword": d.statusword, "command": d.command_uv / P.COMMAND_UV_PER_UNIT,
                    "output": d.output, "error_code": d.error_code,
                    "watchdog_ms": d.wd_ms, "heartbeat_ms": d.hb_ms, "silent": d.silent,
                    "deaf": d.deaf, "cause_active": d.cause_active,
                    "tpdo_state": None if d.last_sw is None else P.state_402(d.last_sw)}

    def can_filters(self) -> list[dict]:
        """python-can receive filters for exactly the frames the emulator acts on, for a bus
        the emulator owns (on the bilateral bus the hub then drops the rest)."""
        ids = [P.NMT, P.SYNC] + [d.rpdo_id for d in self.drives]
        ids += [d.sdo_rx_id for d in self.drives]
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]

    def applied(self) -> list[float]:
        """The outputs the plant integrates with now (master joints first)."""
        with self._lock:
            return list(self._applied)

    @property
    def sync_index(self) -> int:
        """Index k the next SYNC will get."""
        return self._k

    # ---- fault injection ---------------------------------------------------------------

    def inject(self, req: dict) -> dict:
        """Apply one injection or query, given as the control socket's JSON object:

        ``{"cmd": "drop", "node": N, "n": 3}``: do not send the next n TPDOs of node N;
        ``{"cmd": "delay", "node": N, "us": 500}``: send its TPDOs that long after the SYNC
        (0: on time); ``{"cmd": "malformed", "node": N, "kind": "dlc", "n": 1, "dlc": 5}``: the
        next n TPDOs with a wrong length, or ``"kind": "id"`` (``"id": 0x7FF``): their payload on
        a garbage id instead; ``{"cmd": "overcurrent", "node": N}``: fault + EMCY 0x2310 (a
        fault reset clears it; with ``"persist": true`` only after ``recover``);
        ``{"cmd": "silent", "node": N}``: the node drops off the bus (no TPDO, heartbeat, EMCY
        or SDO; it hears nothing either, so its watchdog runs out); ``{"cmd": "deaf", "node":
        N}``: it ignores RPDOs but goes on answering SYNC (its watchdog trips in plain sight);
        ``{"cmd": "recover", "node": N}`` / ``{"cmd": "clear"}``: end every injection on N / on
        all nodes; ``counters`` (``{"counters": per node, "totals": ...}``), ``state``
        (``{"nodes": {node: node_state}}``), ``stop``.  Returns ``{"ok": ...}``."""
        cmd = req.get("cmd") if isinstance(req, dict) else None
        try:
            if cmd == "counters":
                return {"ok": True, "counters": self.counters(), "totals": self.totals()}
            if cmd == "state":
                return {"ok": True, "nodes": {d.node_id: self.node_state(d.node_id)
                                              for d in self.drives},
                        "k": self._k, "t": self._t_now()}
            if cmd == "stop":
                self.stop(timeout=0)
                return {"ok": True}
            if cmd not in FAULT_COMMANDS:
                return {"ok": False, "error": f"unknown cmd {cmd!r} (one of "
                                              f"{', '.join(FAULT_COMMANDS + QUERY_COMMANDS)})"}
            with self._lock:
                now = time.monotonic()
                if cmd in ("clear", "recover") and req.get("node") is None:
                    for d in self.drives:
                        self._recover(d, now)
                    return {"ok": True}
                d = self._drive(req.get("node"))
                if cmd == "drop":
                    d.drop += _int(req, "n", 1, 0)
                elif cmd == "delay":
                    d.delay_s = _num(req, "us", 0.0, 0.0) * 1e-6
                elif cmd == "malformed":
                    kind = req.get("kind", "dlc")
                    if kind == "dlc":
                        spec = ("dlc", _int(req, "dlc", 5, 0, 7))
                    elif kind == "id":
                        spec = ("id", _int(req, "id", DEFAULT_GARBAGE_ID, 0, 0x7FF))
                    else:
                        raise ValueError(f"kind must be 'dlc' or 'id', not {kind!r}")
                    d.malformed.extend([spec] * _int(req, "n", 1, 0))
                elif cmd == "overcurrent":
                    persist = req.get("persist", False)
                    if not isinstance(persist, bool):
                        raise ValueError(f"persist must be true or false, got {persist!r}")
                    d.cause_active = persist
                    self._fault(d, P.EMCY_OVER_CURRENT, ERR_REG_CURRENT, now)
                elif cmd == "deaf":
                    d.deaf = True
                elif cmd == "silent":
                    d.silent = True
                    d.hb_due = math.inf
                else:  # recover, clear one node
                    self._recover(d, now)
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

    def _recover(self, d: _Drive, now: float) -> None:
        d.drop, d.delay_s = 0, 0.0
        d.malformed.clear()
        d.deaf = d.cause_active = False
        if d.silent:
            d.silent = False
            # back on the bus, not rebooted: heartbeats resume, no boot-up message
            d.hb_due = now + d.hb_ms / 1000.0 if d.hb_ms else math.inf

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
            self._on_rpdo(d, msg.data, msg.dlc, time.monotonic())
        elif cid == P.NMT:
            self._on_nmt(msg.data, time.monotonic())
        else:
            d = self._by_sdo.get(cid)
            if d is not None and not d.silent and d.nmt != P.HB_STOPPED:
                d.counts["sdo_requests"] += 1
                self.network.notify(cid, msg.data, msg.timestamp)

    def _on_sync(self, data, now: float) -> None:
        if not self._started:
            self.counts["syncs_ignored"] += 1
            return
        t0 = time.perf_counter_ns()
        k = self._k
        # the TPDOs echo what the SYNC carried: the controller's own count is the one that says
        # which SYNC an answer belongs to
        echo = data[0] if data else P.sync_counter(k)
        if echo != P.sync_counter(k):
            self.counts["sync_counter_errors"] += 1
        if k:
            if self.lockstep:
                self._loop.advance((k - 1) * self.period, self._applied, -1)
            else:
                self._advance_wall(now)
        else:
            self._wall_ref = now
        self._k = k + 1
        self.counts["syncs"] += 1
        t = k * self.period if self.lockstep else self._sub * self._h
        applied = self._applied
        for d in self.drives:
            d.counts["syncs"] += not d.silent
            if d.armed and d.pending is None and (
                    k - d.rpdo_k > d.wd_periods + 1e-9 if self.lockstep
                    else now - d.rpdo_wall > d.wd_s):
                self._watchdog_trip(d, now)
            if d.pending is not None:
                cw, d.command_uv, d.counter_answered = d.pending
                d.pending = None
                self._controlword(d, cw, now, at_sync=True)
            self._update_output(d)
            applied[d.index] = d.output
        out = self._out
        self._loop.sense(t, out)
        if self._keep_history:
            self.history.append((k, t, tuple(out)))
        for d in self.drives:
            base = 6 * d.index
            d.last_enc = enc = int(out[base]) & P.ENCODER_WIRE_MASK
            d.last_force_mv = force = P.quantize_force(out[base + 1])
            if d.nmt == P.HB_OPERATIONAL and not d.silent:
                d.last_echo, d.last_sw = echo, d.statusword
                self._tpdo(d, P.pack_tpdo(d.statusword, enc, echo, force), now)
        dt = time.perf_counter_ns() - t0
        self._work_ns_total += dt
        if dt > self._work_ns_max:
            self._work_ns_max = dt

    def _tpdo(self, d: _Drive, data: bytes, now: float) -> None:
        if d.drop:
            d.drop -= 1
            d.counts["tpdos_dropped"] += 1
            return
        can_id, good = d.tpdo_id, True
        if d.malformed:
            kind, arg = d.malformed.popleft()
            d.counts["tpdos_malformed"] += 1
            good = False
            if kind == "dlc":
                data = data[:arg]
            else:
                can_id = arg
        if d.delay_s > 0.0:
            d.counts["tpdos_delayed"] += good
            self._seq += 1
            heapq.heappush(self._delayed, (now + d.delay_s, self._seq, d, can_id, data, good))
            return
        d.counts["tpdos_sent"] += good
        self._send(can_id, data)

    def _on_rpdo(self, d: _Drive, data, dlc: int, now: float) -> None:
        if d.silent or d.deaf or d.nmt != P.HB_OPERATIONAL:
            d.counts["rpdos_ignored"] += 1
            return
        if dlc != P.RPDO1.size:
            d.counts["rpdo_length_errors"] += 1
            self._emcy(d, EMCY_PDO_LENGTH)
            return
        cw, cmd, counter = P.RPDO1.unpack(bytes(data))
        d.counts["rpdos_received"] += 1
        if self._k and counter != P.sync_counter(self._k - 1):
            d.counts["rpdo_counter_errors"] += 1
        d.pending = (cw, cmd, counter)
        d.armed = d.wd_ms > 0
        d.rpdo_k = self._k
        d.rpdo_wall = now
        d.wd_due = now + d.wd_s if d.armed and not self.lockstep else math.inf

    def _on_nmt(self, data, now: float) -> None:
        if len(data) < 2:
            self.counts["frames_ignored"] += 1
            return
        cmd, target = data[0], data[1]
        if cmd == P.NMT_START and not any(d.nmt == P.HB_OPERATIONAL for d in self.drives):
            self._new_session(now)
        for d in self.drives:
            if target not in (0, d.node_id) or d.silent:
                continue
            if d.nmt == P.HB_OPERATIONAL and cmd != P.NMT_START:
                self._leave_operational(d, now)
            if cmd == P.NMT_START:
                d.nmt = P.HB_OPERATIONAL
                self._started = True
            elif cmd == P.NMT_STOP:
                d.nmt = P.HB_STOPPED
            elif cmd == P.NMT_PRE_OPERATIONAL:
                d.nmt = P.HB_PRE_OPERATIONAL
            elif cmd == P.NMT_RESET_NODE:
                d.reset_application(self)
                d.reset_communication(self)
                self.network[d.node_id].data_store.clear()
                self._update_output(d, now)
                self._boot(d, now)
            elif cmd == P.NMT_RESET_COMMUNICATION:
                d.reset_communication(self)
                self._boot(d, now)
        if not any(d.nmt == P.HB_OPERATIONAL for d in self.drives):
            self._started = False      # the session is over: the plant waits for the next one

    def _new_session(self, now: float) -> None:
        """A controller run begins: the plant at q0, the clock and the force profile at zero.
        Drive states stay (the controller has just walked them by SDO)."""
        self._loop.reset()
        self._reset_clock()
        self._delayed.clear()          # answers to the last session's SYNCs are not this one's
        self.counts["sessions"] += 1
        for d in self.drives:
            d.pending = None
            d.armed = False            # the watchdog runs from this session's first RPDO
            d.wd_due = math.inf
            d.rpdo_k = 0
            self._update_output(d)
            self._applied[d.index] = d.output

    def _leave_operational(self, d: _Drive, now: float) -> None:
        """PDOs end for this drive: it drops its command rather than hold the last one."""
        d.command_uv = 0
        d.pending = None
        d.armed = False
        d.wd_due = math.inf
        self._update_output(d, now)
        if self.lockstep or not self._started:
            self._applied[d.index] = d.output

    def _boot(self, d: _Drive, now: float) -> None:
        d.nmt = P.HB_PRE_OPERATIONAL
        if not d.silent:
            self._send(d.hb_id, bytes((P.HB_BOOTUP,)))
            d.counts["heartbeats_sent"] += 1
        d.hb_due = now + d.hb_ms / 1000.0 if d.hb_ms and not d.silent else math.inf

    # ---- timers ------------------------------------------------------------------------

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
            self._send(can_id, data)
        for d in self.drives:
            if d.hb_due <= now:
                self._send(d.hb_id, bytes((d.nmt,)))
                d.counts["heartbeats_sent"] += 1
                period = d.hb_ms / 1000.0
                d.hb_due += period
                if d.hb_due <= now:     # stalled for longer than a period: re-phase
                    d.hb_due = now + period
            if d.wd_due <= now:
                d.wd_due = math.inf
                if d.armed and now - d.rpdo_wall >= d.wd_s:
                    self._watchdog_trip(d, now)
                elif d.armed:
                    d.wd_due = d.rpdo_wall + d.wd_s

    # ---- drive behaviour ---------------------------------------------------------------

    def _controlword(self, d: _Drive, cw: int, now: float, at_sync: bool = False) -> None:
        rising_reset = cw & P.CW_FAULT_RESET and not d.cw & P.CW_FAULT_RESET
        d.cw = cw
        if d.state == FAULT:
            if rising_reset and d.cause_active:
                d.counts["fault_resets_refused"] += 1
            elif rising_reset:
                d.counts["fault_resets"] += 1
                d.state = SOD
                d.error_code, d.error_register = 0, 0
                self._emcy(d, P.EMCY_NO_ERROR)
        else:
            d.state = next_state(d.state, cw)
        if not at_sync:
            self._update_output(d, now)

    def _update_output(self, d: _Drive, now: float | None = None) -> None:
        """Recompute the drive's output.  Called between SYNCs (``now`` given): on the wall
        clock the plant is first brought up to now with the old output, so the change acts
        from the moment it happens; in lock-step the plant moves in whole periods and the
        change acts from the next SYNC."""
        u = 0.0
        if d.state == OE:
            u = d.command_uv / P.COMMAND_UV_PER_UNIT
            s = self.saturation
            if s is not None:
                u = s if u > s else (-s if u < -s else u)
        d.output = u
        if now is not None and not self.lockstep and self._started:
            if self._k:
                self._advance_wall(now)
            self._applied[d.index] = u

    def _fault(self, d: _Drive, code: int, err_bits: int, now: float | None) -> None:
        d.state = FAULT
        d.error_code = code
        d.error_register |= ERR_REG_GENERIC | err_bits
        d.command_uv = 0
        self._update_output(d, now)
        self._emcy(d, code)

    def _watchdog_trip(self, d: _Drive, now: float) -> None:
        d.armed = False
        d.wd_due = math.inf
        if d.state != OE:
            # output is zero already: a controller that disabled the drive and then stopped
            # sending (bilateral run's shutdown) must not leave it in fault; the next RPDO
            # re-arms the watchdog
            return
        d.counts["watchdog_trips"] += 1
        # at a SYNC the output is recomputed right after this; between SYNCs, now
        self._fault(d, P.EMCY_RPDO_TIMEOUT, ERR_REG_COMMUNICATION, None if self.lockstep else now)

    def _emcy(self, d: _Drive, code: int) -> None:
        if d.can_emcy():
            self._send(d.emcy_id, P.EMCY.pack(code, d.error_register, bytes(5)))
            d.counts["emcys_sent"] += 1

    # ---- plant clock -------------------------------------------------------------------

    def _reset_clock(self) -> None:
        self._started = False
        self._k = 0                      # index of the next SYNC
        self._sub = 0                    # wall clock: sub-steps integrated so far
        self._wall_ref = 0.0             # wall time the plant has been integrated up to

    def _advance_wall(self, now: float) -> None:
        # The remainder is carried, not dropped: rounding each interval on its own would let
        # the plant's clock drift from the wall clock by up to h/2 per SYNC.
        n = round((now - self._wall_ref) / self._h)
        while n > 0:
            step = min(n, 10_000_000)
            self._loop.advance(self._sub * self._h, self._applied, step)
            self._sub += step
            self._wall_ref += step * self._h
            n -= step

    def _t_now(self) -> float:
        if self.lockstep:
            return max(0, self._k - 1) * self.period
        return self._sub * self._h

    # ---- object dictionary -------------------------------------------------------------

    def _od_reader(self, d: _Drive):
        def read(index: int, subindex: int, od) -> Any:
            if index == P.OD_STATUSWORD:
                return d.statusword
            if index == P.OD_CONTROLWORD:
                return d.cw
            if index == 0x603F:
                return d.error_code
            if index == P.OD_ERROR_REGISTER:
                return d.error_register
            if index == P.OD_HEARTBEAT_PRODUCER:
                return d.hb_ms
            if index == P.OD_RPDO_WATCHDOG_MS:
                return d.wd_ms
            if index == P.OD_ENCODER_BITS:
                return self.encoder_bits
            if index == P.OD_ENCODER_REGISTER:
                return d.last_enc & P.ENCODER_WIRE_MASK
            if index == P.OD_SYNC_ECHO:
                return d.last_echo
            if index == P.OD_MODES_OF_OPERATION_DISPLAY:
                return MODE_VOLTAGE
            if index == 0x2013:
                return d.last_force_mv
            if index == 0x2014:
                return d.command_uv
            if index == 0x2015:
                return d.counter_answered
            if index == 0x2016:
                return 0 if self.saturation is None else P.quantize_command(self.saturation)
            if index == 0x2020 and subindex:
                c, g = d.counts, self.counts
                return (c["syncs"], c["tpdos_sent"], c["rpdos_received"], c["watchdog_trips"],
                        c["rpdo_counter_errors"], g["sync_counter_errors"])[subindex - 1]
            if index == P.OD_IDENTITY and subindex == 4:
                return d.node_id
            if index == 0x100A:
                return __version__
            return None
        return read

    def _od_writer(self, d: _Drive):
        def write(index: int, subindex: int, od, data: bytes) -> None:
            value = od.decode_raw(data)
            now = time.monotonic()
            if index == P.OD_CONTROLWORD:
                self._controlword(d, value, now)
            elif index == P.OD_HEARTBEAT_PRODUCER:
                d.hb_ms = value
                d.hb_due = now + value / 1000.0 if value and not d.silent else math.inf
            elif index == P.OD_RPDO_WATCHDOG_MS:
                d.set_watchdog(self, value)
                if not value:
                    d.armed = False
                    d.wd_due = math.inf
                elif d.armed and not self.lockstep:
                    d.wd_due = d.rpdo_wall + d.wd_s
            elif index == 0x2014:
                d.pending = (d.cw, value, d.counter_answered)
            elif index == 0x6060 and value != MODE_VOLTAGE:
                raise SdoAbortedError(SDO_ABORT_VALUE_RANGE)
        return write

    def _drive(self, node) -> _Drive:
        try:
            return self._by_id[int(node)]
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"no drive node {node!r} (nodes: "
                             f"{', '.join(str(i) for i in self._by_id)})") from None

    def _send(self, can_id: int, data: bytes) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
        except can.CanError:
            # a full or closed bus must not take the other drives down with it
            self.counts["send_errors"] += 1



def _node_ids(spec, n: int) -> list[int]:
    if isinstance(spec, int):
        return [spec + j for j in range(n)]
    ids = [int(i) for i in spec]
    if len(ids) != n:
        raise ValueError(f"expected {n} node ids (one per joint), got {ids}")
    return ids


def _int(req: dict, key: str, default: int, lo: int, hi: int | None = None) -> int:
    v = req.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or v != int(v):
        raise ValueError(f"{key} must be an integer, got {v!r}")
    v = int(v)
    if v < lo or (hi is not None and v > hi):
        raise ValueError(f"{key} must be in {lo}..{hi if hi is not None else ''}, got {v}")
    return v


def _num(req: dict, key: str, default: float, lo: float) -> float:
    v = req.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < lo:
        raise ValueError(f"{key} must be a number >= {lo:g}, got {v!r}")
    return float(v)


# ---- control socket ----------------------------------------------------------------------


class ControlServer(JsonLineServer):
    """JSON lines on a Unix stream socket for fault injection from another process:
    ``{"cmd": "drop", "node": 2, "n": 3}`` (see :meth:`DriveEmulator.inject`)."""

    def __init__(self, emu: DriveEmulator, path: str):
        self.emu = emu
        super().__init__(path, emu.inject, mode=0o600, name="hil-control")


# ---- command line ------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="bilateral hil",
        description="Emulate the rig's CiA 402 drives (one node per joint per side) on a CAN "
                    "bus: the plant runs on SYNC, lock-step or on the wall clock.  Bus, node "
                    "ids, watchdog and heartbeat default to the config's can section, so "
                    "`bilateral hil RIG` matches `bilateral run RIG`.")
    p.add_argument("rig", nargs="?", default="paper-experiment",
                   help="preset name or config file (default: paper-experiment)")
    p.add_argument("--interface", help="python-can interface (default: can.interface, "
                                       "bilateral: the project's virtual bus; socketcan for vcan)")
    p.add_argument("--channel", help="bus channel (default: can.channel, vcan0)")
    p.add_argument("--nodes", metavar="M,S",
                   help="node ids of the master and slave drive; with several joints, joint j "
                        "is base + j (default: can.master_node,can.slave_node, 1,2)")
    clock = p.add_mutually_exclusive_group()
    clock.add_argument("--lockstep", dest="lockstep", action="store_true", default=True,
                       help="advance the plant exactly one period per SYNC (default)")
    clock.add_argument("--wallclock", dest="lockstep", action="store_false",
                       help="advance the plant by the real time between SYNCs")
    p.add_argument("--watchdog-ms", type=int, metavar="MS",
                   help="RPDO watchdog at power-on (object 0x2010; 0 = off; default: "
                        "can.drive_watchdog_ms, 50)")
    p.add_argument("--heartbeat-ms", type=int, metavar="MS",
                   help="heartbeat producer time at power-on (object 0x1017; 0 = off; default: "
                        "can.heartbeat_ms, 100)")
    p.add_argument("--control", metavar="PATH",
                   help="Unix socket taking fault-injection JSON lines")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value (repeatable)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """`bilateral hil`: run the emulator until SIGINT/SIGTERM; 0 on a clean stop, 1 when it
    cannot run, 2 on bad input."""
    from .. import config as config_mod

    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0)
    try:
        cfg = config_mod.load(args.rig, args.sets)
    except ConfigError as e:
        print(str(e), file=sys.stderr)
        return 2
    except BilateralError as e:
        print(f"bilateral hil: {e}", file=sys.stderr)
        return 2
    # The emulator stands in for drive firmware, which is hard real time: take SCHED_FIFO
    # when allowed, and freeze the garbage collector's view of start-up objects.
    from ..bus.can.hub import realtime_priority

    realtime_priority(70)
    c = getattr(cfg, "can", None)
    interface = args.interface or getattr(c, "interface", "bilateral")
    channel = args.channel or getattr(c, "channel", "vcan0")
    watchdog_ms = args.watchdog_ms if args.watchdog_ms is not None else \
        getattr(c, "drive_watchdog_ms", 50)
    heartbeat_ms = args.heartbeat_ms if args.heartbeat_ms is not None else \
        getattr(c, "heartbeat_ms", 100)
    try:
        if args.nodes is None:
            m, s = getattr(c, "master_node", 1), getattr(c, "slave_node", 2)
        else:
            m, s = (int(x, 0) for x in args.nodes.split(","))
    except ValueError:
        print(f"bilateral hil: --nodes wants two node ids M,S, got {args.nodes!r}",
              file=sys.stderr)
        return 2
    enc = cfg.sensors.encoder
    if enc is not None and enc.register_bits > P.ENCODER_WIRE_BITS:
        # bad input, said before the bus is opened
        print(f"bilateral hil: sensors.encoder.register_bits: the TPDO carries a "
              f"{P.ENCODER_WIRE_BITS}-bit encoder register (its top byte echoes the SYNC "
              f"counter); use at most {P.ENCODER_WIRE_BITS}, got {enc.register_bits}",
              file=sys.stderr)
        return 2
    try:
        bus = can.Bus(interface=interface, channel=channel)
    except (can.CanError, OSError, ImportError, ValueError) as e:
        print(f"bilateral hil: cannot open {interface}:{channel}: {e}", file=sys.stderr)
        return 1
    server = None
    try:
        emu = DriveEmulator(cfg, bus, m, s, lockstep=args.lockstep,
                            watchdog_ms=watchdog_ms, heartbeat_ms=heartbeat_ms)
        try:
            bus.set_filters(emu.can_filters())
        except (can.CanError, NotImplementedError):
            pass   # then python-can filters in software, or not at all: both are correct
        if args.control:
            server = ControlServer(emu, args.control)
        ids = ", ".join(f"{d.node_id} ({('master', 'slave')[d.side]}[{d.joint}])"
                        for d in emu.drives)
        note = ("" if cfg.controller.actuation == "next_sample" else
                "; note: over CAN actuation is next_sample, the config says "
                f"{cfg.controller.actuation}")
        print(f"bilateral hil: drives {ids} on {interface}:{channel}; "
              f"{'lock-step' if args.lockstep else 'wall clock'}, T = {cfg.period * 1e3:g} ms; "
              f"watchdog {watchdog_ms} ms, heartbeat {heartbeat_ms} ms"
              + (f"; control {args.control}" if args.control else "") + note,
              file=sys.stderr, flush=True)
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: emu.stop(timeout=0))
        emu.run()
        n = emu.totals()
        print(f"bilateral hil: stopped; {n['syncs']} SYNCs, {n['tpdos_sent']} TPDOs sent, "
              f"{n['rpdos_received']} RPDOs received, {n['watchdog_trips']} watchdog trips, "
              f"SYNC work mean {n['sync_work_us_mean']:.0f} us max {n['sync_work_us_max']:.0f} us",
              file=sys.stderr)
        return 0
    except (BilateralError, ValueError) as e:
        print(f"bilateral hil: {e}", file=sys.stderr)
        return getattr(e, "exit_code", 1)
    except can.CanError as e:
        print(f"bilateral hil: bus {interface}:{channel}: {e}", file=sys.stderr)
        return 1
    finally:
        if server is not None:
            server.close()
        bus.shutdown()


if __name__ == "__main__":
    sys.exit(main())
