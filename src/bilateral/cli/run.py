"""`bilateral run`: the loop in real time (the daemon, rt.supervisor), then its summary."""

from __future__ import annotations

import time
from pathlib import Path

from ..errors import ConfigError
from ..live import options as live_options
from .common import check_model, config_args, not_an_identification, say, writable


def add_parser(sub) -> None:
    r = sub.add_parser("run", help="run the loop in real time (the daemon)")
    config_args(r)
    r.add_argument("--out", help="trace file (default: NAME.mcap in the current directory); "
                                 "{time} in it becomes the UTC start time")
    r.add_argument("--duration", type=float, default=None,
                   help="seconds to run (default: the config's duration; 0: until stopped)")
    r.add_argument("--socket", help="control socket path (default: $XDG_RUNTIME_DIR/bilateral.sock"
                                    " or /tmp/bilateral-UID.sock)")
    r.add_argument("--allow-unstable", action="store_true",
                   help="run even if the period is at or above the exact stability limit")
    r.add_argument("--allow-soft-rt", action="store_true",
                   help="drive a real bus even without real-time scheduling")
    r.add_argument("-q", "--quiet", action="store_true", help="no status line")
    live_options.add_arguments(r)
    r.set_defaults(func=cmd_run)


def cmd_run(args) -> int:
    from .. import config as config_mod

    # the config first: a bad one is refused before the daemon's imports (numpy, scipy)
    cfg = config_mod.load(args.config, args.overrides)
    from ..rt.supervisor import RunOptions, Supervisor, check_run_duration

    if args.duration is not None:
        check_run_duration(args.duration, cfg.period)
    if args.socket == "":
        raise ConfigError("--socket", 1, "socket", "an empty path")
    not_an_identification(cfg, "run")
    out = writable(f"{cfg.name}.mcap" if args.out is None else args.out, "--out")
    live = live_options.from_args(args)
    check_model(cfg)
    if "{time}" in str(out):  # a daemon restarted by systemd keeps every run's trace
        out = Path(str(out).replace("{time}", time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())))
    opts = RunOptions(out=out, duration=args.duration, allow_unstable=args.allow_unstable,
                      allow_soft_rt=args.allow_soft_rt, socket_path=args.socket,
                      status=not args.quiet, live=live)
    sup = Supervisor(cfg, opts)
    code = sup.run()
    r = sup.result
    loop = r["loop"]
    print(f"{cfg.name}: {loop['periods']} periods of {cfg.period * 1e3:g} ms in real time, "
          f"config {cfg.hash()}")
    print(f"  scheduler {r['startup'].get('scheduler', '?')}")
    print(f"  timing    wake latency p50 {loop['latency_us_p50']:.0f} us, p99 "
          f"{loop['latency_us_p99']:.0f} us, max {loop['max_latency_ns'] / 1e3:.0f} us; "
          f"{loop['late_over_500us']} periods over 500 us late; overruns {loop['overruns']}, "
          f"missed {loop['missed']}, ring drops {loop['ring_drops']}")
    print(f"  verdict   {r['verdict'].upper()}: {r['reason']}")
    print(f"  loop      final state {loop['final_state']}"
          + (f", FAULT: {loop['fault_names']}" if loop["fault"] else ""))
    lk = r.get("link")
    if lk and cfg.link is not None:
        bad = {k: v for k, v in lk.items() if k not in ("tx", "rx", "hello") and v}
        print(f"  link      {cfg.link.role} {cfg.link.local} -> {cfg.link.remote}: sent "
              f"{lk['tx']}, received {lk['rx']}"
              + (", dropped " + ", ".join(f"{k} {v}" for k, v in bad.items()) if bad else ""))
    for f in r.get("faults", []):
        # every fault of the run, the cleared ones too: a reset does not hide what happened
        end = (f"cleared at t = {f['cleared_t']:.3f} s" if f["cleared_k"] is not None
               else "not cleared")
        print(f"  fault     t = {f['t']:.3f} s (k {f['k']}): {f['names']}; {end}")
    if sup.trace_path is not None:
        note = "" if sup.trace_path == out else f" (not {out}: the run failed, and an " \
            "existing file is never replaced by a failed run)"
        print(f"  trace     {sup.trace_path}{note}")
    if sup.write_error:
        where = f"; the partial trace is {sup.trace_path}" if sup.trace_path else ""
        say("run", f"{sup.write_error}; the loop was stopped safely (zero command){where}")
    return code

