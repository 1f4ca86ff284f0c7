"""The daemon behind `bilateral run`: the non-real-time supervisor around the C loop.

Lifecycle: configured -> armed -> running -> stopping -> stopped, and fault (latched in the
loop).  The supervisor never sits in the real-time path.  It talks to the loop only through
the C runner's mailbox (gains, e-stop, reset, stop), ring (sample records) and status
counters, the way a LinuxCNC user-space component talks to HAL:

* the **drain thread** empties the ring into the MCAP trace in batches, turns state and
  fault changes into events, and beats the heartbeat the loop watches (a wedged Python side
  therefore faults the loop rather than leaving it driving unsupervised);
* the **main thread** handles signals, prints the status line and enforces the stop bound;
* the **control socket** thread serves `bilateral ctl`.
"""

from __future__ import annotations

import math
import os
import platform
import queue
import signal
import struct
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import _rt, bus, model, record
from ..analysis.gate import gate_or_refuse
from ..config import Config
from ..errors import Refused
from ..inspect import summary
from ..trace import TraceWriter
from ..trace.writer import TraceWriteError
from . import faults
from .control_server import JsonLineServer, SocketInUse

LIVE_KEYS = ("controller.kp", "controller.kv", "controller.kd", "controller.pe")
DRAIN_INTERVAL_S = 0.01
# A SIGKILL loses the chunk in progress plus what the drain had not yet taken: 0.2 s of
# samples + one drain interval keeps the 0.25 s bound of docs/traces.md (bench/bench_sigkill.py)
RUN_CHUNK_SECONDS = 0.2
BUS_GONE = next(k for k, v in faults.CAN_CAUSES.items() if v.startswith("bus gone"))
STOP_PERIODS = 5          # zero-command periods before the loop ends on a stop


def max_stall(cfg: Config) -> float:
    """The wake delay (s) that faults the loop; 0: none.  Drives hold the last command
    through a stall, so by default one past their watchdog faults; the in-process plant
    stalls with the loop, so on `sim` only a configured rt.max_stall applies."""
    if cfg.rt.max_stall is not None:
        return cfg.rt.max_stall
    return bus.driver(cfg).watchdog(cfg)


def default_socket_path() -> str:
    run = os.environ.get("XDG_RUNTIME_DIR")
    if run and os.path.isdir(run):
        return os.path.join(run, "bilateral.sock")
    return f"/tmp/bilateral-{os.getuid()}.sock"


@dataclass
class RunOptions:
    out: Path
    duration: float | None = None    # None: the config's duration; 0: until stopped
    allow_unstable: bool = False
    allow_soft_rt: bool = False
    socket_path: str | None = None
    status: bool = True
    stop_timeout: float = 2.0
    on_running: object = None        # test hook: called with the Supervisor once running


@dataclass
class _Events:
    """Events raised outside the drain thread, written by it in order."""

    q: queue.Queue = field(default_factory=queue.Queue)

    def put(self, level: str, message: str) -> None:
        self.q.put((level, message))


# ---- start-up report ------------------------------------------------------------------------

def kernel_preemption() -> str:
    v = platform.uname().version
    rt_flag = Path("/sys/kernel/realtime")
    if rt_flag.exists() and rt_flag.read_text().strip() == "1":
        return "PREEMPT_RT (/sys/kernel/realtime = 1)"
    for tag in ("PREEMPT_RT", "PREEMPT_DYNAMIC", "PREEMPT"):
        if tag in v:
            return tag + (" (not a real-time kernel)" if tag != "PREEMPT_RT" else "")
    return "none (voluntary or server preemption)"


class DmaLatencyHold:
    """Hold /dev/cpu_dma_latency at 0 us while open: the CPU stays out of deep idle states,
    which halved the median wake-up latency on this machine."""

    def __init__(self, enabled: bool):
        self.fd = None
        self.status = "not requested"
        if not enabled:
            return
        try:
            self.fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
            os.write(self.fd, struct.pack("i", 0))
            self.status = "held at 0 us"
        except OSError as e:
            self.fd = None
            self.status = f"not held ({e.strerror})"

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def _percentiles(hist: np.ndarray, ps=(50, 99)) -> list[float]:
    """Percentiles in us from a 1 us-bin histogram (NaN when empty)."""
    total = hist.sum()
    if total == 0:
        return [math.nan for _ in ps]
    c = np.cumsum(hist)
    return [float(np.searchsorted(c, total * p / 100.0)) for p in ps]


# ---- the supervisor --------------------------------------------------------------------------

class Supervisor:
    def __init__(self, cfg: Config, opts: RunOptions, log=None):
        self.cfg = cfg
        self.opts = opts
        self.log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
        self.state = "configured"
        self.events = _Events()
        self._stop_requests = 0
        self._stop_at = None
        self._forced = False
        self.startup: dict = {}
        self.acc = summary.for_config(cfg)
        self.last_row = None
        self._sock = None
        self.heartbeat_enabled = True   # tests switch it off to play a wedged supervisor
        self.claims = None
        self._arming = threading.Lock()   # orders an early e-stop with the runner's creation
        self._early_estop = False          # written under _arming by the socket thread
        self.staged = None
        self.writer = None
        self.rt = None
        self.drives = None
        self.write_error: str | None = None   # the trace could not be written: why
        self.trace_path: Path | None = None    # where the trace ended up

    # -- lifecycle ---------------------------------------------------------------------------

    def check(self) -> None:
        """Everything that can refuse the run without touching anything: the stability gate
        and the real-time scheduling a real bus needs."""
        cfg = self.cfg
        self.gate = gate_or_refuse(cfg, self.opts.allow_unstable)
        rt_errno = _rt.probe_rt(cfg.rt.priority)
        if bus.driver(cfg).real_bus and rt_errno and not self.opts.allow_soft_rt:
            raise Refused(f"refused: driver {cfg.driver!r} drives a real bus but SCHED_FIFO was "
                          f"refused ({os.strerror(rt_errno)}); fix the limits (see "
                          "docs/real-time.md, RT PC setup) or pass --allow-soft-rt")

    def claim(self) -> None:
        """The single-instance locks, one per bus channel and one for the control socket,
        taken before anything is opened: a refused second run sends no frame."""
        from .locks import Claims, run_locks

        path = self.opts.socket_path or default_socket_path()
        self.claims = Claims(*run_locks(self.cfg, path)).acquire()

    def arm(self) -> None:
        """Open the trace's staging file, build the loop, set the drives up (the first frame
        on the bus), and create the real-time runner."""
        from ..trace.staging import StagedOutput

        cfg = self.cfg
        self.staged = StagedOutput(self.opts.out).open()
        if self.staged.kept_aside:
            self.log(f"bilateral run: kept {self.staged.kept_aside}, the staging file of a run "
                     "that did not finish (`bilateral inspect` reads it, --recover repairs it)")
        self.writer = TraceWriter(
            self.staged.file, n_joints=cfg.joints, config_name=cfg.name, config_hash=cfg.hash(),
            config_yaml=cfg.to_yaml(), chunk_seconds=RUN_CHUNK_SECONDS,
            metadata={"run": {"mode": "real-time", "driver": cfg.driver,
                              "period_ns": str(round(cfg.period * 1e9)),
                              "kernel": platform.uname().release,
                              "preemption": kernel_preemption()}})
        T = cfg.period
        duration = cfg.duration if self.opts.duration is None else self.opts.duration
        self.max_periods = 0 if duration == 0 else max(1, round(duration / T))
        tmax = self.gate.T_max if math.isfinite(self.gate.T_max) else 0.0
        self.loop = _rt.Loop(model.loop_spec(cfg))
        self.drives = None
        self.drives = bus.driver(cfg).attach(cfg, self.loop, False)
        if self.drives is not None:
            for d in self.drives.info:
                self.events.put("info", f"drive {d.node} ({d.side} joint {d.joint}): vendor "
                                f"0x{d.vendor:x} product 0x{d.product:x} revision {d.revision} "
                                f"serial {d.serial}, encoder {d.encoder_bits} bits: operation "
                                "enabled")
        rt = _rt.RealTime(self.loop, {
            "period_ns": round(T * 1e9), "priority": cfg.rt.priority,
            "cpu": -1 if cfg.rt.cpu is None else cfg.rt.cpu,
            "spin_ns": round(cfg.rt.spin_us * 1e3),
            "catch_up": int(cfg.rt.overrun_policy == "catch_up"),
            "overrun_limit": cfg.rt.overrun_limit,
            "period_limit_periods": cfg.rt.period_limit_periods,
            "tmax_ns": round(tmax * 1e9),
            "heartbeat_timeout_ns": round(cfg.rt.heartbeat_timeout * 1e9),
            "max_stall_ns": round(max_stall(cfg) * 1e9),
            "max_periods": self.max_periods, "stop_periods": STOP_PERIODS,
            "lock_memory": int(cfg.rt.lock_memory), "ring_capacity": cfg.rt.ring_capacity,
        })
        with self._arming:
            # an e-stop that came while the drives were being set up holds from period 0
            if self._early_estop:
                rt.command(estop=1)
            self.rt = rt
        self.dma = DmaLatencyHold(cfg.rt.dma_latency)
        self.state = "armed"

    def start(self) -> None:
        info = self.rt.start()
        self.t0 = time.monotonic()
        policy = {0: "SCHED_OTHER", 1: "SCHED_FIFO", 2: "SCHED_RR"}.get(info["policy"],
                                                                          str(info["policy"]))
        sched = f"{policy} priority {info['priority']}"
        if info["rt_fallback"]:
            sched = (f"SCHED_OTHER: SCHED_FIFO {self.cfg.rt.priority} was REFUSED "
                     f"({os.strerror(info['sched_errno'])}); running WITHOUT real-time scheduling")
        self.startup = {
            "scheduler": sched,
            "real_time": not info["rt_fallback"] and info["policy"] == 1,
            "memory_lock": ("locked (mlockall)" if info["mlocked"] else
                            f"not locked ({os.strerror(info['mlock_errno'])})"
                            if self.cfg.rt.lock_memory else "not requested"),
            "cpu": (f"pinned to CPU {info['cpu']}" if info["affinity"] else
                    f"not pinned ({os.strerror(info['affinity_errno'])})" if info["cpu"] >= 0
                    else f"any of {os.cpu_count()} CPUs"),
            "dma_latency": self.dma.status,
            "timer_slack": "1 ns (loop thread)",
            "kernel_preemption": kernel_preemption(),
            "spin": (f"spin the last {self.cfg.rt.spin_us:g} us" if self.cfg.rt.spin_us > 0
                     else "sleep (clock_nanosleep, absolute)"),
            "gate": self.gate.message,
        }
        # as metadata too, written now: a trace cut off by a crash still says what it ran on
        self.writer.add_metadata("startup", {k: str(v) for k, v in self.startup.items()})
        self.state = "running"
        level = "warning" if info["rt_fallback"] else "info"
        for k, v in self.startup.items():
            self.log(f"bilateral run: {k.replace('_', ' ')}: {v}")
        if info["rt_fallback"]:
            self.log("bilateral run: WARNING: NO REAL-TIME SCHEDULING: periods may stretch")
        self.events.put(level, "start-up: "
                        + "; ".join(f"{k}: {v}" for k, v in self.startup.items()))

    # -- requests (any thread) -----------------------------------------------------------------

    def request_stop(self, force: bool = False) -> None:
        self._stop_requests += 1
        if force or self._stop_requests > 1:
            self._forced = True
            self.rt.command(force_stop=1)
        else:
            self.rt.command(stop=1)
        if self._stop_at is None:
            self._stop_at = time.monotonic()
        if self.state == "running":
            self.state = "stopping"

    def estop(self, engage: bool = True) -> None:
        self.rt.command(estop=int(engage))
        self.events.put("warning", "e-stop " + ("engaged" if engage else "released"))

    def reset(self, wait: float = 2.0) -> dict:
        """Ask the loop to clear its latched fault and report what happened: the loop holds a
        request pending while a driver recovers, so wait (at most ``wait`` s) until the fault
        clears or the loop drops the request."""
        before = self.rt.status()["fault"]
        too_far = self._gap_too_large() if before else ""
        if too_far:
            # dVRK aligns before it teleoperates: the coupling re-engages only near the far side
            msg = f"reset refused: {too_far}"
            self.events.put("warning", msg)
            return {"fault": before, "cleared": False, "active": faults.describe(before),
                    "pending": False, "error": msg}
        self.rt.command(reset=1)
        deadline = time.monotonic() + wait
        while True:
            st = self.rt.status()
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
            engage = getattr(self.cfg.rt, "engage_time", 0.0)
            self.events.put("info", f"fault cleared by reset ({faults.describe(before)}); "
                            + (f"the coupling re-engages over rt.engage_time = {engage:g} s"
                               if engage else "the coupling re-engages at once "
                                              "(rt.engage_time = 0)"))
        elif cleared:
            self.events.put("info", "reset: no fault to clear")
        else:
            self.events.put("warning", f"reset refused: still in fault: {active}")
        return {"fault": st["fault"], "cleared": cleared, "active": active,
                "pending": bool(st["reset_pending"])}

    def _gap_too_large(self) -> str:
        """Why the sides are too far apart to re-engage ("" when they are not), from the last
        period the drain has seen: while it engages the slave follows the master's motion
        shifted by the gap, so a gap over limits.engage_gap would put the slave that far from
        where the master commands it."""
        row, n = self.last_row, self.cfg.joints
        if row is None:
            return ""
        alpha, limit = self.cfg.controller.alpha, self.cfg.limits.engage_gap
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
        import dataclasses

        from ..analysis import gate_worker

        if key not in LIVE_KEYS:
            return {"ok": False, "reason": "bad_input",
                    "error": f"ctl set: {gate_worker._key(key)}: only {', '.join(LIVE_KEYS)} "
                             "can change while running"}
        r = gate_worker.check(self.cfg, key, value)
        if not r["ok"]:
            return r
        new = dataclasses.replace(self.cfg, controller=dataclasses.replace(
            self.cfg.controller, **r["controller"]))
        c, tmax_s = new.controller, r["T_max"]
        tmax = round(tmax_s * 1e9) if math.isfinite(tmax_s) else 0
        self.rt.command(kp=c.kp, kv=c.kv, kd=c.kd, pe=c.pe, tmax_ns=tmax)
        self.cfg = new
        self.events.put("info", f"set {key}={getattr(c, key.split('.')[-1]):g}: {r['gate']}")
        return {"ok": True, "gate": r["gate"]}

    def status(self) -> dict:
        st = self.rt.status()
        st["state_name"] = faults.STATES.get(st["state"], str(st["state"]))
        st["fault_names"] = faults.describe(st["fault"])
        st["supervisor_state"] = self.state
        return st

    # -- threads -------------------------------------------------------------------------------

    def _drain(self) -> None:
        stride = record.stride(self.cfg.joints)
        buf = np.empty(4096 * stride)
        prev_state, prev_fault = None, 0
        i_fault = record.index("fault")
        i_state = record.index("state")
        i_t = record.index("t")
        finishing = False
        while True:
            if self.heartbeat_enabled:
                self.rt.heartbeat()
            n = self.rt.drain(buf)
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
                        detail = (faults.describe_driver(self.loop.can_stats())
                                  if f & _rt.FAULT_DRIVER and self.drives else "")
                        self._write(self.writer.log, rows[k, i_t], "error",
                                        f"fault 0x{f:x}: {faults.describe(f)}"
                                        + (f" ({detail})" if detail else "")
                                        + "; safe state (zero command on every axis)")
                    elif f != prev_fault:
                        # the reset's own event says why and how it re-engages; this one
                        # marks the sample
                        self._write(self.writer.log, rows[k, i_t], "info",
                                    f"fault cleared at k = {int(rows[k, record.index('k')])}")
                    if s_ != prev_state:
                        self._write(self.writer.log, rows[k, i_t], "info",
                                        f"state: {faults.STATES.get(s_, s_)}")
                    prev_fault, prev_state = f, s_
                self._write(self.writer.write, rows)
                self.acc.update(rows)
                self.last_row = rows[-1]
            t_now = float(self.last_row[i_t]) if self.last_row is not None else 0.0
            while not self.events.q.empty():
                level, msg = self.events.q.get()
                self._write(self.writer.log, t_now, level, msg)
            if not n:
                if finishing:
                    return  # the loop has ended and the ring is empty
                st = self.rt.status()
                # one more pass after the loop ends: its last records may still be in the ring
                finishing = not st["running"] and st["periods"] > 0
                time.sleep(DRAIN_INTERVAL_S)

    def _write(self, fn, *args) -> None:
        """A trace write from the drain thread.  A full disk or an I/O error stops the loop
        safely (zero command) and the run goes on draining, beating the heartbeat and
        keeping the summary, without the trace."""
        if self.write_error is not None:
            return
        try:
            fn(*args)
        except TraceWriteError as e:
            self.write_error = str(e)
            self.log(f"bilateral run: {e}: stopping the loop (zero command)")
            self.request_stop()

    def _handle(self, req: dict):
        """One control-socket request, on the socket's selector thread: e-stop, status and stop
        are answered here at once; reset and set (which wait, or run the gate) go to a
        thread of their own, one of each at a time, and their reply follows when done."""
        cmd = req.get("cmd")
        if cmd == "estop" and self.rt is None:
            with self._arming:
                if self.rt is None:
                    # the drives may already be enabled during set-up: an e-stop must not
                    # wait for the loop; it is latched and holds from the loop's first period
                    self._early_estop = bool(req.get("engage", True))
                    self.events.put("warning", "e-stop " + (
                        "engaged during start-up: the loop starts in fault" if self._early_estop
                        else "released during start-up"))
                    return {"ok": True, "latched": True}
        if self.rt is None:
            # `ctl` retries this until its deadline: the drive set-up can take seconds
            return {"ok": False, "reason": "starting",
                    "error": "the run is still starting: the loop is not armed yet"}
        if cmd == "status":
            return {"ok": True, "status": self.status()}
        if cmd == "estop":
            self.estop(bool(req.get("engage", True)))
            return {"ok": True}
        if cmd == "stop":
            self.request_stop()
            return {"ok": True}
        if cmd == "reset":
            def reset():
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

    def _in_background(self, kind: str, fn):
        """Run ``fn`` on a thread of its own and return the Future of its reply; a second
        request of the same kind while one runs is refused as busy."""
        from concurrent.futures import Future

        busy = self.__dict__.setdefault("_busy", set())   # written on the selector thread only
        if kind in busy:
            return {"ok": False, "reason": "busy",
                    "error": f"busy: another {kind} is in progress; try again when it is done"}
        busy.add(kind)
        fut: Future = Future()

        def work():
            try:
                reply = fn()
            except Exception as e:  # noqa: BLE001 - a bug: one line to the client, the run goes on
                reply = {"ok": False, "reason": "failed",
                         "error": f"{kind}: internal error: {type(e).__name__}: {e}"}
            busy.discard(kind)
            fut.set_result(reply)

        threading.Thread(target=work, name=f"bilateral-ctl-{kind}", daemon=True).start()
        return fut

    def _open_socket(self) -> None:
        """Claim the control socket: before anything touches the bus or the trace, so that a
        refusal costs nothing.  A live socket of another run: SocketInUse (exit 4, busy); a path
        that is not a socket, or cannot be one: SocketPathError (exit 2).  Neither deletes
        anything."""
        from .control_server import SocketPathError

        path = self.opts.socket_path or default_socket_path()
        try:
            self._sock = JsonLineServer(path, self._handle, name="bilateral-ctl", mode=0o600,
                                        log=self.log)
        except SocketInUse as e:
            raise SocketInUse(f"refused: {e} (another bilateral run? --socket PATH for a "
                              "second one)") from None
        except SocketPathError as e:
            raise SocketPathError(f"--socket: {e}") from None
        self.socket_path = path

    def _close_socket(self) -> None:
        s, self._sock = self._sock, None
        if s is not None:
            s.close()

    # -- the run -------------------------------------------------------------------------------

    def run(self) -> int:
        self.check()
        self.claim()
        handlers = {}
        try:
            self._open_socket()
            self.arm()
            if threading.current_thread() is threading.main_thread():
                for sig in (signal.SIGINT, signal.SIGTERM):
                    handlers[sig] = signal.signal(sig, lambda s, f: self.request_stop())
            self.start()
            drain = threading.Thread(target=self._drain, name="bilateral-drain", daemon=True)
            self._drain_thread = drain
            drain.start()
            if self.opts.on_running:
                threading.Thread(target=self.opts.on_running, args=(self,), daemon=True).start()
            self._watch(drain)
        finally:
            for sig, h in handlers.items():
                signal.signal(sig, h)
            self._close_socket()
            try:
                self._finish()
            finally:
                if self.claims is not None:
                    self.claims.release()
        st = self.rt.status()
        return 0 if st["fault"] == 0 and not self.write_error else 1

    def _bus_gone(self) -> bool:
        """The CAN driver has faulted with the bus gone (the socket closed: the virtual bus's
        hub died, or the interface went away).  The first cause is latched by the loop's
        thread and only read here."""
        if self.drives is None or not self.rt.status()["fault"] & _rt.FAULT_DRIVER:
            return False
        return self.loop.can_stats()["fault_kind"] == BUS_GONE

    def _watch(self, drain: threading.Thread) -> None:
        last_status = time.monotonic()
        hist_prev = np.zeros(_rt.HIST_BINS, dtype=np.uint64)
        hist = np.zeros(_rt.HIST_BINS, dtype=np.uint64)
        tty = sys.stderr.isatty()
        while drain.is_alive():
            drain.join(0.1)
            now = time.monotonic()
            if self._stop_at is not None and now - self._stop_at > self.opts.stop_timeout \
                    and not self._forced:
                self.log("bilateral run: stop did not finish in time: forcing it")
                self.request_stop(force=True)
            if self._stop_at is None and self._bus_gone():
                # nothing can be driven or reset over a bus that has gone: end the run (a
                # daemon with --duration 0 would otherwise sit in fault forever)
                self.log("bilateral run: the bus has gone: stopping the run")
                self.request_stop()
            if self.opts.status and now - last_status >= 1.0:
                last_status = now
                self.rt.histogram(hist)
                p50, p99 = _percentiles(hist - hist_prev)
                hist_prev[:] = hist
                st = self.status()
                line = (f"t {now - self.t0:6.1f} s  periods {st['periods']}  overruns "
                        f"{st['overruns']}  missed {st['missed']}  latency p50 {p50:.0f} "
                        f"p99 {p99:.0f} max {st['max_latency_ns'] / 1e3:.0f} us  drops "
                        f"{st['drops']}  state {st['state_name']}"
                        + (f" ({st['fault_names']})" if st["fault"] else ""))
                if tty:
                    sys.stderr.write("\r" + line + "\033[K")
                    sys.stderr.flush()
                else:
                    self.log(line)
        if self.opts.status and tty:
            sys.stderr.write("\n")

    def _finish(self) -> None:
        """Stop the loop (it zeroes the command first), drain, close the trace."""
        if self.rt is None:
            # refused or failed before the loop existed: nothing was recorded
            if self.drives is not None:
                self.drives.close()
            if self.staged is not None:
                self.staged.discard()
            return
        st = self.rt.status()
        if st["running"] or (st["periods"] == 0 and self.state in ("running", "stopping")):
            self.rt.command(stop=1)
            if not self.rt.join(self.opts.stop_timeout):
                self.rt.command(force_stop=1)
                self.rt.join(-1)
        self.rt.join(-1)
        d = getattr(self, "_drain_thread", None)
        if d is not None:
            d.join()  # one consumer at a time: the ring is single-consumer
        started = self.state != "armed"
        if started:
            # drain what the loop left in the ring
            stride = record.stride(self.cfg.joints)
            buf = np.empty(4096 * stride)
            while True:
                n = self.rt.drain(buf)
                if not n:
                    break
                rows = buf[: n * stride].reshape(n, stride).copy()
                self._write(self.writer.write, rows)
                self.acc.update(rows)
        self.state = "stopped"
        st = self.status()
        hist = np.zeros(_rt.HIST_BINS, dtype=np.uint64)
        self.rt.histogram(hist)
        p50, p99, p999 = _percentiles(hist, (50, 99, 99.9))
        nz = np.flatnonzero(hist)
        result = self.acc.result()
        result.update({
            "mode": "real-time",
            "startup": self.startup,
            "loop": {"periods": st["periods"], "overruns": st["overruns"],
                     "missed": st["missed"], "ring_drops": st["drops"],
                     "max_latency_ns": st["max_latency_ns"],
                     "max_compute_ns": st["max_compute_ns"],
                     "latency_us_p50": p50, "latency_us_p99": p99, "latency_us_p999": p999,
                     "late_over_500us": int(hist[500:].sum()),
                     "fault": st["fault"], "fault_names": st["fault_names"],
                     "final_state": st["state_name"], "forced_stop": self._forced},
            "latency_histogram_us": {str(int(i)): int(hist[i]) for i in nz},
        })
        if st["fault"] & _rt.FAULT_DRIVER and self.drives is not None:
            result["loop"]["fault_names"] += f" ({faults.describe_driver(self.loop.can_stats())})"
        if st["fault"]:
            result["verdict_loop"] = f"ended in fault: {st['fault_names']}"
        self.result = result
        try:
            if self.drives is not None:
                result["can"] = self.loop.can_stats()
                result["can"]["fault"] = faults.describe_driver(result["can"])
                try:
                    self.drives.release()
                finally:
                    self.drives.close()
        finally:
            self._write(self.writer.close, result)
            self.dma.close()
            ok = st["fault"] == 0 and self.write_error is None
            if started:
                self.trace_path = self.staged.commit(success=ok)
            else:
                self.staged.discard()
