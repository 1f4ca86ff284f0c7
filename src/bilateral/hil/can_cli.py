"""`bilateral hil`: the command line of the CAN drive emulator (``can_emulator``); with
``--bus ethercat`` it hands over to the EtherCAT one's (``ecat_emulator``).

Bus, node ids, watchdog and heartbeat default to the config's can section, so `bilateral hil
RIG` matches `bilateral run RIG`.  Runs in the foreground until SIGINT/SIGTERM, with the
fault-injection socket (``control``) if asked for.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Sequence

import can

from ..bus.can import protocol as P
from ..errors import BilateralError, ConfigError
from ..live import options as live_options
from .control import ControlServer

__all__ = ["build_parser", "main"]

BUSES = ("can", "ethercat")
DEFAULT_PRIORITY = 80   # the C path thread's SCHED_FIFO priority (ecat_emulator's default too)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="bilateral hil",
        description="Emulate the rig's CiA 402 drives (one node per joint per side) on a CAN "
                    "bus: the plant runs on SYNC, lock-step or on the wall clock.  Bus, node "
                    "ids, watchdog and heartbeat default to the config's can section, so "
                    "`bilateral hil RIG` matches `bilateral run RIG`.")
    p.add_argument("rig", nargs="?", default="paper-experiment",
                   help="preset name or config file (default: paper-experiment)")
    p.add_argument("--bus", choices=BUSES, default="can",
                   help="the drives' bus (default: can); `bilateral hil --bus ethercat --help` "
                        "for the EtherCAT emulator's options")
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
    p.add_argument("--priority", type=int, default=DEFAULT_PRIORITY, metavar="N",
                   help="SCHED_FIFO priority of the thread that answers SYNC and RPDOs, 0 for "
                        f"normal scheduling (default {DEFAULT_PRIORITY}, as the EtherCAT "
                        "emulator's frame thread: below the loop's 90; normal scheduling where "
                        "SCHED_FIFO is not permitted)")
    p.add_argument("--control", metavar="PATH",
                   help="Unix socket taking fault-injection JSON lines")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value (repeatable)")
    live_options.add_arguments(p, control=False)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """`bilateral hil`: run the emulator until SIGINT/SIGTERM; 0 on a clean stop, 1 when it
    cannot run, 2 on bad input."""
    from .. import config as config_mod
    from .can_emulator import DriveEmulator  # imports this module: only once it is loaded

    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--bus")     # only to hand over; the parser below checks it
    known, _ = pre.parse_known_args(argv)
    if known.bus == "ethercat":
        from .ecat_emulator import main as ecat_main

        return ecat_main(argv)
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0)
    try:
        cfg = config_mod.load(args.rig, args.sets)
        live = live_options.from_args(args)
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
    # bad input, said before the bus is opened (the emulator would refuse it only after)
    node_ids = [b + j for b in (m, s) for j in range(cfg.joints)]
    problems = [
        (len(set(node_ids)) == len(node_ids) and all(1 <= i <= 127 for i in node_ids),
         f"--nodes: node ids must be distinct and in 1..127, got {node_ids} (joint j of a side is "
         "its base + j)"),
        (0 <= watchdog_ms <= 0xFFFF, f"--watchdog-ms: {watchdog_ms} is not in 0..65535"),
        (0 <= heartbeat_ms <= 0xFFFF, f"--heartbeat-ms: {heartbeat_ms} is not in 0..65535"),
        (0 <= args.priority <= 99, f"--priority: {args.priority} is not in 0..99"),
    ]
    for ok, problem in problems:
        if not ok:
            print(f"bilateral hil: {problem}", file=sys.stderr)
            return 2
    enc = cfg.sensors.encoder
    if enc is not None and enc.register_bits > P.ENCODER_WIRE_BITS:
        # bad input, said before the bus is opened
        print(f"bilateral hil: sensors.encoder.register_bits: the TPDO carries a "
              f"{P.ENCODER_WIRE_BITS}-bit encoder register (its top byte echoes the SYNC "
              f"counter); use at most {P.ENCODER_WIRE_BITS}, got {enc.register_bits}",
              file=sys.stderr)
        return 2
    feed = None
    if live is not None:
        # the port first: one in use refuses the emulator before it joins the bus
        from .live_feed import LiveFeed, can_source

        try:
            feed = LiveFeed(cfg, live, name=f"bilateral hil {cfg.name}")
        except BilateralError as e:
            print(f"bilateral hil: {e}", file=sys.stderr)
            return e.exit_code
    try:
        bus = can.Bus(interface=interface, channel=channel)
    except (can.CanError, OSError, ImportError, ValueError) as e:
        print(f"bilateral hil: cannot open {interface}:{channel}: {e}", file=sys.stderr)
        if feed is not None:
            feed.close()
        return 1
    server = None
    try:
        emu = DriveEmulator(cfg, bus, m, s, lockstep=args.lockstep,
                            watchdog_ms=watchdog_ms, heartbeat_ms=heartbeat_ms,
                            priority=args.priority)
        if feed is not None:
            feed.start(can_source(cfg, emu.plant))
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
              + (f"; control {args.control}" if args.control else "")
              + (f"; live {feed.url}" if feed is not None else "") + note,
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
        if feed is not None:
            feed.close()
        bus.shutdown()


if __name__ == "__main__":
    sys.exit(main())
