"""The EtherCAT drive emulator: 2 x joints emulated EtherCAT drives on a network interface
(``bilateral hil RIG --bus ethercat --interface IF``), one slave per joint per side (positions
0..joints-1 the master-side joints, then the slave side), behind the very plant ``bilateral
simulate`` integrates.

The per-frame path is C: ``_rt.EcatSlaves`` owns the interface, answers every datagram from
its emulated ESCs (registers, SII EEPROM, SyncManagers, FMMUs, AL state machine, SM watchdog,
DC), runs the CiA 402 drive model and the plant, all in its own thread.  What stays in Python
is what is not per frame:

- the SII images, generated from the shipped ESI file (``ecat_sii``);
- the mailbox thread: each slave's CoE server (``ecat_coe``) takes what the master wrote into
  SM0 and answers into SM1, and the EMCYs the drive model raises (a fault, or the reset of one)
  go out the same way; it sleeps on the segment's eventfd;
- the control socket (``control``), for fault injection in the CAN emulator's JSON-lines
  protocol (:meth:`EcatEmulator.inject`).

Threading: the C thread and the mailbox thread run side by side; :meth:`EcatEmulator.inject`
may be called from any thread (the control server's): the calls into ``_rt.EcatSlaves`` it
makes are its own thread-safe entry points, and the mailbox state it touches is under the
emulator's lock.
"""

from __future__ import annotations

import argparse
import collections
import os
import select
import signal
import sys
import threading
from collections.abc import Sequence
from typing import Any

from .. import __version__
from ..config import Config
from ..errors import BilateralError, ConfigError
from ..live import options as live_options
from .control import ControlServer, int_arg, num_arg
from .ecat_coe import CoeServer, emergency
from .ecat_sii import ESI_PATH, Esi, load_esi, sii_image

__all__ = ["ESI_PATH", "FAULT_COMMANDS", "QUERY_COMMANDS", "EcatEmulator", "build_parser",
           "main"]

FAULT_COMMANDS = ("drop", "delay", "corrupt_wkc", "link_flap", "al_error", "watchdog",
                  "overcurrent", "emcy", "silent", "recover", "reset")
QUERY_COMMANDS = ("counters", "state", "stop")
MAILBOX_POLL_S = 0.0005          # retry of an answer waiting for SM1 to be read
IDLE_S = 0.05                    # how soon the mailbox thread notices stop() when idle
AL_UNSPECIFIED_ERROR, AL_SM_WATCHDOG = 0x0001, 0x001B
AL_INIT = 0x01
DEFAULT_PRIORITY = 80
SAMPLE_RING = 8192     # `--live`: plant cycles the frame thread holds for the feed (8 s at 1 kHz)
AL_STATES = {1: "INIT", 2: "PRE-OP", 3: "BOOT", 4: "SAFE-OP", 8: "OP"}


def set_interface_up(ifname: str, up: bool) -> None:
    """IFF_UP of ``ifname`` set or cleared (SIOCSIFFLAGS); OSError where not permitted."""
    import fcntl
    import socket
    import struct

    siocgifflags, siocsifflags, iff_up = 0x8913, 0x8914, 0x1
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        name = ifname.encode()[:15]
        flags = struct.unpack_from("16sH", fcntl.ioctl(s, siocgifflags,
                                                       struct.pack("16sH22x", name, 0)))[1]
        flags = flags | iff_up if up else flags & ~iff_up
        fcntl.ioctl(s, siocsifflags, struct.pack("16sH22x", name, flags))


class EcatEmulator:
    """The drives of rig ``cfg`` on interface ``interface`` (opened by :meth:`start`).

    ``lockstep``: advance the plant exactly one period per cyclic frame (else by the real time
    between them); ``complete_access``: serve SDO complete access (else abort it, as a drive
    without it does, and leave it out of the SII's CoE details); ``watchdog_off``: the SM
    watchdog is off at power-up (0x0420 = 0) until the master writes it; ``priority``: the
    frame thread's SCHED_FIFO priority (0: normal scheduling, also where SCHED_FIFO is not
    permitted).  ``seg``: the ESC
    emulation to use instead of the one built from ``cfg`` (a test's stand-in)."""

    def __init__(self, cfg: Config, interface: str, *, lockstep: bool = False,
                 complete_access: bool = True, watchdog_off: bool = False,
                 priority: int = 0, esi: Esi | None = None, seg: Any = None,
                 sample_ring: int = 0):
        from .. import _rt, model

        self.cfg, self.interface, self.lockstep = cfg, interface, lockstep
        self.esi = esi or load_esi()
        self.n = 2 * cfg.joints
        images = [sii_image(self.esi, serial=i + 1, complete_access=complete_access)
                  for i in range(self.n)]
        self.seg = seg if seg is not None else _rt.EcatSlaves(
            model.loop_spec(cfg), images, {"complete_access": complete_access,
                                           "watchdog_off": watchdog_off, "lockstep": lockstep,
                                           "priority": priority, "sample_ring": sample_ring})
        enc = cfg.sensors.encoder
        self.coe = [CoeServer(self.esi, i, self.seg, mailbox_size=_rt.ECAT_MBX_SIZE,
                              complete_access=complete_access,
                              encoder_bits=enc.register_bits if enc is not None else 32,
                              cycle_ns=round(cfg.period * 1e9), serial=i + 1,
                              versions=("emulated", __version__))
                    for i in range(self.n)]
        self.outbox: list[collections.deque[bytes]] = [collections.deque()
                                                       for _ in range(self.n)]
        self.counts = {"mailboxes_in": 0, "mailboxes_out": 0, "emcy_sent": 0,
                       "mailboxes_dropped": 0}
        self._lock = threading.Lock()
        self._link_timer: threading.Timer | None = None
        self._inits = [0] * self.n       # the C's INIT count per slave, as last seen
        self.carrier_flaps = 0           # link_flaps that took the interface down
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._started = False

    # ---- life cycle --------------------------------------------------------------------

    def start(self) -> EcatEmulator:
        """Open the interface, start the C frame thread and the mailbox thread."""
        self.seg.open(self.interface)
        self.seg.start()
        self._started = True
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="ecat-mailbox", daemon=True)
        self._thread.start()
        return self

    def wait(self) -> None:
        """Until :meth:`stop` (from a signal handler or the control socket)."""
        while not self._stop.wait(0.2):
            pass

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread() and timeout:
            t.join(timeout)

    def close(self) -> None:
        self.stop()
        if self._started:
            self._started = False
            self.seg.stop()

    def __enter__(self) -> EcatEmulator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- the mailbox thread ------------------------------------------------------------

    def _serve(self) -> None:
        fd = self.seg.mailbox_fd()
        while not self._stop.is_set():
            # the eventfd says a message or an EMCY came; an answer waiting for SM1 to be read
            # (which the C does not signal) is retried after a short wait
            backlog = any(self.outbox)
            ready, _, _ = select.select([fd], [], [], MAILBOX_POLL_S if backlog else IDLE_S)
            if ready:
                try:
                    os.read(fd, 8)
                except BlockingIOError:
                    pass        # another wake-up consumed it: the work is done below anyway
            with self._lock:
                for i in range(self.n):
                    self._serve_one(i)

    def _serve_one(self, i: int) -> None:
        state = self.seg.al_status(i)[0] & 0x0F
        box = self.outbox[i]
        inits = self.seg.inits(i)
        new_session = state == AL_INIT or inits != self._inits[i]
        if new_session:
            # no mailbox in INIT: what was queued is gone, a transfer under way ends.  The C
            # counts each INIT, so one this thread did not see (it came and went between two
            # looks) still ends the last session's messages
            self._inits[i] = inits
            self.counts["mailboxes_dropped"] += len(box)
            box.clear()
            self.coe[i].transfer = None
        raw = self.seg.mailbox_take(i)
        if raw is not None:
            self.counts["mailboxes_in"] += 1
            reply = self.coe[i].handle(bytes(raw))
            if reply is not None:
                box.append(reply)
        while (emcy := self.seg.emcy_take(i)) is not None:
            if new_session:
                self.counts["mailboxes_dropped"] += 1
                continue
            box.append(emergency(self.coe[i].next_counter(), *emcy))
            self.counts["emcy_sent"] += 1
        if box and self.seg.mailbox_put(i, box[0]):
            box.popleft()
            self.counts["mailboxes_out"] += 1

    # ---- fault injection ---------------------------------------------------------------

    def _slave(self, req: dict) -> int:
        return int_arg(req, "slave", 0, 0, self.n - 1)

    def inject(self, req: dict) -> dict:
        """Apply one injection or query, the control socket's JSON object; ``{"ok": ...}``.

        ``drop`` (``n`` frames not returned), ``delay`` (``us`` late, the next ``n`` frames),
        ``corrupt_wkc`` (``n`` frames), ``link_flap`` (the link down for ``ms``: the
        interface itself, so the master's end loses its carrier, where permitted),
        ``al_error`` (``slave`` to its error state with AL status ``code``), ``watchdog``
        (``slave``'s SM watchdog expires: SAFE-OP + 0x001B, output zeroed), ``overcurrent``
        (``slave``'s drive faults, 0x2310, EMCY; with ``persist`` a fault reset is refused
        until ``recover``), ``emcy`` (``slave`` posts an EMCY with error ``code`` and
        ``register``, and nothing else happens to it: a warning, as a drive's temperature
        pre-alarm), ``silent`` (no frame returns until ``recover``), ``recover``
        (every injection ends), ``reset`` (a fresh plant).  Queries:
        ``counters``, ``state``, ``stop``."""
        cmd = req.get("cmd") if isinstance(req, dict) else None
        try:
            if cmd == "counters":
                return {"ok": True, "counters": self.totals()}
            if cmd == "state":
                return {"ok": True, "slaves": [self.slave_state(i) for i in range(self.n)]}
            if cmd == "stop":
                self.stop(timeout=0)
                return {"ok": True}
            if cmd not in FAULT_COMMANDS:
                return {"ok": False, "error": f"unknown cmd {cmd!r} (one of "
                                              f"{', '.join(FAULT_COMMANDS + QUERY_COMMANDS)})"}
            self._fault(str(cmd), req)
            return {"ok": True}
        except (KeyError, ValueError, TypeError) as e:
            return {"ok": False, "error": str(e).strip("'\"")}

    def _fault(self, cmd: str, req: dict) -> None:
        seg = self.seg
        if cmd == "drop":
            seg.inject("drop", int_arg(req, "n", 1, 0))
        elif cmd == "delay":
            seg.inject("delay_us", int_arg(req, "n", 1, 0),
                       us=round(num_arg(req, "us", 0.0, 0.0)))
        elif cmd == "corrupt_wkc":
            seg.inject("corrupt_wkc", int_arg(req, "n", 1, 0))
        elif cmd == "link_flap":
            ms = num_arg(req, "ms", 100.0, 0.0)
            self._link(False)
            self._link_timer = threading.Timer(ms / 1000, self._link, (True,))
            self._link_timer.daemon = True
            self._link_timer.start()
        elif cmd == "silent":
            seg.inject("silent", 1)
        elif cmd == "al_error":
            seg.set_al_error(self._slave(req), int_arg(req, "code", AL_UNSPECIFIED_ERROR, 1,
                                                       0xFFFF))
        elif cmd == "watchdog":
            seg.set_al_error(self._slave(req), AL_SM_WATCHDOG)
        elif cmd == "overcurrent":
            persist = req.get("persist", False)
            if not isinstance(persist, bool):
                raise ValueError(f"persist must be true or false, got {persist!r}")
            seg.drive_set(self._slave(req), "overcurrent", 2 if persist else 1)
        elif cmd == "emcy":
            i = self._slave(req)
            code = int_arg(req, "code", 0xFF00, 0, 0xFFFF)
            register = int_arg(req, "register", 0x80, 0, 0xFF)
            with self._lock:
                self.outbox[i].append(emergency(self.coe[i].next_counter(), code, register))
                self.counts["emcy_sent"] += 1
            # the mailbox thread hands it to SM1 when it next wakes (IDLE_S at the latest)
        elif cmd == "recover":
            if self._link_timer is not None:
                self._link_timer.cancel()
                self._link(True)
            seg.inject("clear")
            for i in range(self.n):
                seg.drive_set(i, "overcurrent", 0)      # a persisting cause is gone
        else:  # reset
            seg.reset_plant()

    def _link(self, up: bool) -> None:
        """The link down or up.  Down is the interface itself taken down, so the master's end
        of a veth pair loses its carrier as it does when a cable is pulled; where that is not
        permitted (no CAP_NET_ADMIN) the drives only stop answering, which a master sees as
        lost frames.  Either way no frame is answered until it is up again."""
        self.seg.inject("link_down", 0 if up else 1)
        if up and self._link_timer is not None:
            self._link_timer = None
        try:
            set_interface_up(self.interface, up)
            self.carrier_flaps += not up
        except OSError:
            pass

    # ---- what it did -------------------------------------------------------------------

    def slave_state(self, i: int) -> dict:
        status, code = self.seg.al_status(i)
        d: dict[str, Any] = dict(self.seg.drive(i))
        d.update(slave=i, name=f"{('master', 'slave')[i // self.cfg.joints]}"
                                  f"[{i % self.cfg.joints}]",
                 al_state=AL_STATES.get(status & 0x0F, hex(status)),
                 al_error=bool(status & 0x10), al_code=code, sdo=dict(self.coe[i].sdo_count))
        return d

    def totals(self) -> dict:
        with self._lock:
            out = dict(self.counts)
        out["carrier_flaps"] = self.carrier_flaps
        out.update(self.seg.stats())
        return out


# ---- the command line ------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="bilateral hil --bus ethercat",
        description="Emulate the rig's drives as EtherCAT slaves (one per joint per side) on a "
                    "network interface, the far end of a veth pair (hil/setup-veth.sh) or a "
                    "NIC: the master (bilateral run, or any EtherCAT master) runs on the "
                    "other end.  The frames are answered in C; the plant advances per cyclic "
                    "frame.")
    p.add_argument("rig", nargs="?", default="paper-experiment",
                   help="preset name or config file (default: paper-experiment)")
    p.add_argument("--bus", choices=("can", "ethercat"), default="ethercat",
                   help=argparse.SUPPRESS)
    p.add_argument("--interface", default="ecat0s",
                   help="network interface the drives sit on (default: ecat0s, the emulator's "
                        "end of hil/setup-veth.sh's pair)")
    clock = p.add_mutually_exclusive_group()
    clock.add_argument("--lockstep", dest="lockstep", action="store_true", default=False,
                       help="advance the plant exactly one period per cyclic frame (then a "
                            "run reproduces `bilateral simulate` bit for bit)")
    clock.add_argument("--wallclock", dest="lockstep", action="store_false",
                       help="advance the plant by the real time between cyclic frames "
                            "(default)")
    p.add_argument("--no-complete-access", dest="complete_access", action="store_false",
                   help="refuse SDO complete access (abort 0x06010000), as some drives do")
    p.add_argument("--watchdog-off", action="store_true",
                   help="the SM watchdog is off at power-up (0x0420 = 0) until the master "
                        "writes it, as on some drives")
    p.add_argument("--priority", type=int, default=DEFAULT_PRIORITY, metavar="N",
                   help="SCHED_FIFO priority of the frame thread, 0 for normal scheduling "
                        f"(default {DEFAULT_PRIORITY}: a drive's ESC answers in hardware, so the "
                        "emulator must not queue behind the machine's other work; below the "
                        "loop's default 90; normal scheduling where SCHED_FIFO is not "
                        "permitted)")
    p.add_argument("--control", metavar="PATH",
                   help="Unix socket taking fault-injection JSON lines")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value (repeatable)")
    live_options.add_arguments(p, control=False)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """`bilateral hil --bus ethercat`: run until SIGINT/SIGTERM (or the control socket's stop);
    0 on a clean stop, 1 when it cannot run, 2 on bad input."""
    from .. import config as config_mod

    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0)
    if not 0 <= args.priority <= 99:
        print(f"bilateral hil: --priority: {args.priority} is not in 0..99", file=sys.stderr)
        return 2
    try:
        cfg = config_mod.load(args.rig, args.sets)
        live = live_options.from_args(args)
    except ConfigError as e:
        print(str(e), file=sys.stderr)
        return 2
    except BilateralError as e:
        print(f"bilateral hil: {e}", file=sys.stderr)
        return 2
    server = feed = None
    try:
        emu = EcatEmulator(cfg, args.interface, lockstep=args.lockstep,
                           complete_access=args.complete_access, watchdog_off=args.watchdog_off,
                           priority=args.priority,
                           sample_ring=SAMPLE_RING if live is not None else 0)
        if live is not None:
            from .live_feed import LiveFeed, ecat_source

            feed = LiveFeed(cfg, live, name=f"bilateral hil {cfg.name}")
            source = ecat_source(cfg, emu.seg)
    except (BilateralError, ValueError) as e:
        print(f"bilateral hil: {e}", file=sys.stderr)
        return getattr(e, "exit_code", 2)
    try:
        emu.start()
    except OSError as e:
        print(f"bilateral hil: cannot open {args.interface}: {e}", file=sys.stderr)
        if feed is not None:
            feed.close()
        return 1
    if feed is not None:
        feed.start(source)
    try:
        if args.control:
            server = ControlServer(emu, args.control)
        names = ", ".join(f"{i} {emu.slave_state(i)['name']}" for i in range(emu.n))
        print(f"bilateral hil: EtherCAT drives {names} on {args.interface}; "
              f"{'lock-step' if args.lockstep else 'wall clock'}, T = {cfg.period * 1e3:g} ms"
              + ("" if args.complete_access else "; no complete access")
              + ("; SM watchdog off at power-up" if args.watchdog_off else "")
              + ("; SCHED_FIFO " + str(args.priority) if emu.totals()["priority_ok"]
                 else "; normal scheduling")
              + (f"; control {args.control}" if args.control else "")
              + (f"; live {feed.url}" if feed is not None else ""),
              file=sys.stderr, flush=True)
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: emu.stop(timeout=0))
        emu.wait()
        n = emu.totals()
        print("bilateral hil: stopped; " + ", ".join(f"{k} {v}" for k, v in n.items()),
              file=sys.stderr)
        return 0
    finally:
        if server is not None:
            server.close()
        if feed is not None:
            feed.close()
        emu.close()


if __name__ == "__main__":
    sys.exit(main())
