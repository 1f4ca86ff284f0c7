"""The daemon behind `bilateral run`: the non-real-time supervisor around the C loop.

Lifecycle: configured -> armed -> running -> stopping -> stopped, and fault (latched in the
loop).  The supervisor never sits in the real-time path.  It talks to the loop only through
the C runner's mailbox (gains, e-stop, reset, stop), ring (sample records) and status
counters, the way a LinuxCNC user-space component talks to HAL:

* the **drain thread** (``drain``) empties the ring into the MCAP trace in batches, turns
  state and fault changes into events, and beats the heartbeat the loop watches;
* the **main thread** (here) handles signals, prints the status line and enforces the stop
  bound;
* the **control socket** thread serves `bilateral ctl` (``commands``).

``Supervisor.run`` is the whole run: check (gate, scheduling) -> claim (locks) -> socket ->
arm (trace, loop, drives, runner) -> start -> watch -> finish (stop, drain, summary, trace).
"""

from __future__ import annotations

import math
import os
import platform
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .. import _rt, bus, model
from ..analysis import two_port
from ..analysis.gate import gate_or_refuse
from ..config import Config
from ..config.schema import MAX_PERIODS
from ..errors import EXIT_FAILED, EXIT_OK, ConfigError, Refused
from ..inspect import summary
from ..trace import TraceWriter
from . import drain, faults
from .commands import LIVE_KEYS, Commands
from .control_server import JsonLineServer, SocketInUse
from .host import DmaLatencyHold, default_socket_path, kernel_preemption, startup_report

if TYPE_CHECKING:
    from ..live import LiveOptions
    from ..live.server import LiveStream
    from ..trace.staging import StagedOutput
    from .locks import Claims

# the names importers know from here, whatever module now holds them
__all__ = ["LIVE_KEYS", "RUN_CHUNK_SECONDS", "STOP_PERIODS", "DmaLatencyHold", "RunOptions",
           "Supervisor", "default_socket_path", "kernel_preemption", "max_stall"]

# A SIGKILL loses the chunk in progress plus what the drain had not yet taken: 0.2 s of
# samples + one drain interval (drain.DRAIN_INTERVAL_S) keeps the 0.25 s bound of
# docs/traces.md (bench/bench_sigkill.py)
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


def check_run_duration(duration: float, period: float) -> None:
    """``--duration``: 0 (until stopped) or a whole number of periods the loop can count, refused
    before anything is opened."""
    if not (duration >= 0 and math.isfinite(duration)):
        raise ConfigError("--duration", 1, "duration",
                          f"must be >= 0 s and finite (0: until stopped), got {duration:g}")
    if duration / period > MAX_PERIODS:
        raise ConfigError("--duration", 1, "duration",
                          f"{duration:g} s is {duration / period:.3g} periods of {period:g} s; at "
                          f"most {MAX_PERIODS:.0e} (0: until stopped)")


@dataclass
class RunOptions:
    out: Path
    duration: float | None = None    # None: the config's duration; 0: until stopped
    allow_unstable: bool = False
    allow_soft_rt: bool = False
    socket_path: str | None = None
    status: bool = True
    live: LiveOptions | None = None    # the Foxglove live view (--live), fed by the drain
    stop_timeout: float = 2.0
    # test hook: called with the Supervisor once running
    on_running: Callable[[Supervisor], object] | None = None


def _percentiles(hist: np.ndarray, ps: tuple[float, ...] = (50, 99)) -> list[float]:
    """Percentiles in us from a 1 us-bin histogram (NaN when empty)."""
    total = hist.sum()
    if total == 0:
        return [math.nan for _ in ps]
    c = np.cumsum(hist)
    return [float(np.searchsorted(c, total * p / 100.0)) for p in ps]


# ---- the supervisor --------------------------------------------------------------------------

class Supervisor:
    def __init__(self, cfg: Config, opts: RunOptions,
                 log: Callable[[str], None] | None = None):
        self.cfg = cfg
        self.opts = opts
        self.log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
        self.state = "configured"
        self.events = drain.Events()
        self.commands = Commands(self)
        self._stop_requests = 0
        self._stop_at: float | None = None
        self._forced = False
        self.startup: dict = {}
        self.acc = summary.for_config(cfg)
        self.last_row: np.ndarray | None = None   # the last period the drain has seen
        self._sock: JsonLineServer | None = None
        self.heartbeat_enabled = True   # tests switch it off to play a wedged supervisor
        self.claims: Claims | None = None
        self.arming = threading.Lock()   # orders an early e-stop with the runner's creation
        self.early_estop = False          # written under arming by the socket thread
        self.staged: StagedOutput | None = None
        self.writer: TraceWriter | None = None
        self.rt: _rt.RealTime | None = None
        self.drives: bus.DriveHandle | None = None   # None on sim (bus.Driver.attach)
        self.absolute = ""   # absolute stability at the period, said by check()
        self._drain_thread: threading.Thread | None = None
        self.write_error: str | None = None   # the trace could not be written: why
        self.trace_path: Path | None = None    # where the trace ended up
        # the live view: opened before the bus is touched; fed by the drain thread only
        self.live: LiveStream | None = None
        self.live_published = 0    # sample messages the view published a topic (at its close)

    # -- lifecycle ---------------------------------------------------------------------------

    def check(self) -> None:
        """Everything that can refuse the run without touching anything: the stability gate
        and the real-time scheduling a real bus needs."""
        cfg = self.cfg
        # a duration the loop cannot count is refused here, before the staging file and the bus
        check_run_duration(cfg.duration if self.opts.duration is None else self.opts.duration,
                           cfg.period)
        self.gate = gate_or_refuse(cfg, self.opts.allow_unstable)
        self.absolute = two_port.verdict_line(cfg)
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
        self.staged = staged = StagedOutput(self.opts.out).open()
        if staged.kept_aside:
            self.log(f"bilateral run: kept {staged.kept_aside}, the staging file of a run "
                     "that did not finish (`bilateral inspect` reads it, --recover repairs it)")
        self.writer = TraceWriter(
            staged.file, n_joints=cfg.joints, config_name=cfg.name, config_hash=cfg.hash(),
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
        if cfg.link is not None:
            # the socket now, the peer just before the start (so the two start together)
            from .. import sim

            sim.attach_link(cfg, self.loop, lockstep=False, handshake=False)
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
        with self.arming:
            # an e-stop that came while the drives were being set up holds from period 0
            if self.early_estop:
                rt.command(estop=1)
            self.rt = rt
        self.dma = DmaLatencyHold(cfg.rt.dma_latency)
        self.state = "armed"

    def start(self) -> None:
        assert self.rt is not None and self.writer is not None   # armed
        if self.cfg.link is not None:
            from .. import sim

            sim.link_handshake(self.cfg, self.loop)
        info = self.rt.start()
        self.t0 = time.monotonic()
        after_start = getattr(self.drives, "after_start", None)
        if after_start is not None:
            after_start()   # EtherCAT: OP, now that the loop's frames flow
        self.startup = startup_report(self.cfg, info, self.dma.status, self.gate.message,
                                      self.absolute)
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
        rt = self.rt
        assert rt is not None   # signals and the drain come once armed
        self._stop_requests += 1
        if force or self._stop_requests > 1:
            self._forced = True
            rt.command(force_stop=1)
        else:
            rt.command(stop=1)
        if self._stop_at is None:
            self._stop_at = time.monotonic()
        if self.state == "running":
            self.state = "stopping"

    def estop(self, engage: bool = True) -> None:
        """The ctl `estop` (``Commands.estop``), for callers in this process."""
        self.commands.estop(engage)

    def reset(self, wait: float = 2.0) -> dict:
        """The ctl `reset` (``Commands.reset``), for callers in this process."""
        return self.commands.reset(wait)

    def status(self) -> dict:
        assert self.rt is not None, "the run is not armed yet"
        st = self.rt.status()
        st["state_name"] = faults.STATES.get(st["state"], str(st["state"]))
        st["fault_names"] = faults.describe(st["fault"])
        st["supervisor_state"] = self.state
        return st

    # -- the control socket --------------------------------------------------------------------

    def _open_socket(self) -> None:
        """Claim the control socket: before anything touches the bus or the trace, so that a
        refusal costs nothing.  A live socket of another run: SocketInUse (exit 4, busy); a path
        that is not a socket, or cannot be one: SocketPathError (exit 2).  Neither deletes
        anything."""
        from .control_server import SocketPathError

        path = self.opts.socket_path or default_socket_path()
        try:
            # the e-stop and stop are heard even when every connection is busy
            self._sock = JsonLineServer(path, self.commands.handle, name="bilateral-ctl",
                                        mode=0o600, log=self.log,
                                        urgent=lambda req: req.get("cmd") in ("estop", "stop"))
        except SocketInUse as e:
            raise SocketInUse(f"refused: {e} (another bilateral run? --socket PATH for a "
                              "second one)") from None
        except SocketPathError as e:
            raise SocketPathError(f"--socket: {e}") from None
        self.socket_path = path

    def _open_live(self) -> None:
        """The live view's port, claimed like the control socket: before anything touches the
        bus or the trace, so a port in use costs nothing."""
        o = self.opts.live
        if o is None:
            return
        from ..live.control import LiveControl
        from ..live.server import LiveStream

        control = LiveControl(self, o.token) if o.control else None
        self.live = live = LiveStream(self.cfg, o.host, o.port, name=f"bilateral run "
                                      f"{self.cfg.name}", control=control)
        what = ("view and control (gains through the stability gate, e-stop service"
                + (", token required" if o.token else "") + ")") if control else "view only"
        self.log(f"bilateral run: live {live.url} ({what}); in Foxglove: Open connection -> "
                 "Foxglove WebSocket")

    def _close_live(self) -> None:
        live, self.live = self.live, None
        if live is not None:
            from ..live.server import STOP_TIMEOUT_S

            try:
                if not live.close():
                    self.log("bilateral run: the live view's server had not stopped after "
                             f"{STOP_TIMEOUT_S:g} s (a client holds a connection open); the "
                             "run ends without waiting for it")
            except Exception as e:  # noqa: BLE001 - the view's end never costs the run
                self.log(f"bilateral run: closing the live view: {type(e).__name__}: {e}")
            self.live_published = live.published

    def _close_socket(self) -> None:
        s, self._sock = self._sock, None
        if s is not None:
            s.close()

    # -- the run -------------------------------------------------------------------------------

    def run(self) -> int:
        self.check()
        self.claim()
        handlers: dict[signal.Signals, Any] = {}   # the handlers to put back
        try:
            self._open_socket()
            self._open_live()
            self.arm()
            if threading.current_thread() is threading.main_thread():
                for sig in (signal.SIGINT, signal.SIGTERM):
                    handlers[sig] = signal.signal(sig, lambda s, f: self.request_stop())
            self.start()
            drainer = threading.Thread(target=drain.run, args=(self,), name="bilateral-drain",
                                       daemon=True)
            self._drain_thread = drainer
            drainer.start()
            if self.opts.on_running:
                threading.Thread(target=self.opts.on_running, args=(self,), daemon=True).start()
            self._watch(drainer)
        finally:
            for sig, h in handlers.items():
                signal.signal(sig, h)
            self._close_socket()
            try:
                self._finish()
            finally:
                self._close_live()
                if self.claims is not None:
                    self.claims.release()
        st = self.status()
        return EXIT_OK if st["fault"] == 0 and not self.write_error else EXIT_FAILED

    def _bus_gone(self) -> bool:
        """The CAN driver has faulted with the bus gone (the socket closed: the virtual bus's
        hub died, or the interface went away).  The first cause is latched by the loop's
        thread and only read here."""
        assert self.rt is not None   # running
        if self.drives is None or not self.rt.status()["fault"] & _rt.FAULT_DRIVER:
            return False
        stats = self.loop.driver_stats()
        # an EtherCAT link that went down can come back: that is a fault to reset, not an end
        return stats.get("bus") != "ethercat" and stats["fault_kind"] == BUS_GONE

    def _watch(self, drain: threading.Thread) -> None:
        assert self.rt is not None   # running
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
        # arm() opened these before it created the runner
        assert self.writer is not None and self.staged is not None
        st = self.rt.status()
        if st["running"] or (st["periods"] == 0 and self.state in ("running", "stopping")):
            self.rt.command(stop=1)
            if not self.rt.join(self.opts.stop_timeout):
                self.rt.command(force_stop=1)
                self.rt.join(-1)
        self.rt.join(-1)
        d = self._drain_thread
        if d is not None:
            d.join()  # one consumer at a time: the ring is single-consumer
        started = self.state != "armed"
        if started:
            drain.rest(self)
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
            result["loop"]["fault_names"] += (
                f" ({faults.describe_driver(self.loop.driver_stats())})")
        if st["fault"]:
            result["verdict_loop"] = f"ended in fault: {st['fault_names']}"
        if self.cfg.link is not None:
            result["link"] = self.loop._link_stats()
        self.result = result
        try:
            if self.drives is not None:
                # the driver's counters under its name ("can", "ethercat")
                bus_stats = result[self.cfg.driver] = self.loop.driver_stats()
                bus_stats["fault"] = faults.describe_driver(bus_stats)
                try:
                    self.drives.release()
                finally:
                    self.drives.close()
        finally:
            drain.write(self, self.writer.close, result)
            self.dma.close()
            ok = st["fault"] == 0 and self.write_error is None
            if started:
                self.trace_path = self.staged.commit(success=ok)
            else:
                self.staged.discard()
