"""`bilateral` command line: simulate (and, as they land, analyze, run, hil, inspect).

Exit codes: 0 done; 1 the run itself failed; 2 bad input (config, arguments); 3 refused by
the stability gate.  Every error is one line on stderr that names what is wrong and where.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from . import __version__
from .errors import BilateralError, ConfigError

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_REFUSED = 0, 1, 2, 3
DEFAULT_PRESET = "paper-experiment"


class _Parser(argparse.ArgumentParser):
    """argparse, but bad arguments exit 2 with one line, like every other bad input."""

    def error(self, message):
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def _config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", nargs="?", default=DEFAULT_PRESET,
                   help=f"preset name or YAML file (default: {DEFAULT_PRESET})")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set controller.kp=2.5 (repeatable)")


class Progress:
    """A progress bar on stderr that appears only once a run has taken about a second."""

    def __init__(self, total: int, label: str, enabled: bool = True, after_s: float = 1.0):
        self.total, self.label = total, label
        self.enabled = enabled and sys.stderr.isatty()
        self.t0 = time.monotonic()
        self.after_s = after_s
        self.shown = False
        self.last = 0.0

    def update(self, done: int) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self.t0 < self.after_s or (now - self.last < 0.1 and done < self.total):
            return
        self.last = now
        self.shown = True
        frac = done / self.total if self.total else 1.0
        bar = "#" * int(30 * frac)
        rate = done / max(now - self.t0, 1e-9)
        eta = (self.total - done) / rate if rate > 0 else 0.0
        sys.stderr.write(f"\r{self.label} [{bar:<30}] {100 * frac:5.1f}%  eta {eta:4.0f} s")
        sys.stderr.flush()

    def close(self) -> None:
        if self.shown:
            sys.stderr.write("\n")
            sys.stderr.flush()


# ---- simulate -------------------------------------------------------------------------------

def cmd_simulate(args) -> int:
    from . import config as config_mod
    from . import plots, sim, summary
    from .trace import TraceWriter

    cfg = config_mod.load(args.config, args.overrides)
    out = Path(args.out) if args.out else Path(f"{cfg.name}.mcap")
    if args.n_periods is not None and args.n_periods < 1:
        raise ConfigError("--periods", 1, "periods", "must be at least 1")
    n_total = cfg.n_periods if args.n_periods is None else args.n_periods

    acc = summary.for_config(cfg)
    keep_rows = []
    progress = Progress(n_total, "simulate", enabled=not args.quiet)
    meta = {"run": {"mode": "lock-step", "driver": "sim", "impl": args.impl,
                    "scheduler": "none (virtual clock)", "bilateral": __version__}}
    writer = None
    if not args.no_trace:
        writer = TraceWriter(out, n_joints=cfg.joints, config_name=cfg.name,
                             config_hash=cfg.hash(), config_yaml=cfg.to_yaml(), metadata=meta)
    try:
        if writer:
            writer.log(0.0, "info", f"simulation of {cfg.name} ({cfg.hash()}) started: "
                       f"{n_total} periods of {cfg.period * 1e3:g} ms")
        done = 0
        for rows in sim.batches(cfg, args.impl, n_total):
            acc.update(rows)
            if writer:
                writer.write(rows)
            if args.plot:
                keep_rows.append(rows)
            done += len(rows)
            progress.update(done)
        progress.close()
        result = acc.result()
        if writer:
            level = "info" if result["verdict"] == "stable" else "warning"
            writer.log(done * cfg.period, level, f"verdict: {result['verdict']}: {result['reason']}")
            writer.close(summary=result)
    except BaseException:
        progress.close()
        if writer:
            writer.close(summary=None)
        raise

    if args.plot:
        import numpy as np

        wall = cfg.environment.wall
        plots.paper_figures(np.concatenate(keep_rows), cfg.joints, args.plot, title=cfg.name,
                            wall=wall.position if wall else None)
    _print_summary(cfg, result, out if writer else None, args.plot)
    return EXIT_OK


def _print_summary(cfg, r: dict, trace_path, plot_path) -> None:
    p = print
    p(f"{cfg.name}: {r['periods']} periods of {cfg.period * 1e3:g} ms ({r['duration']:g} s), "
      f"config {cfg.hash()}")
    fp, pk = r["final_position"], r["peak_position"]
    p(f"  position  final  master {fp['master']:+.4f}  slave {fp['slave']:+.4f} rad")
    p(f"            peak   master {pk['master']:+.4f}  slave {pk['slave']:+.4f} rad")
    d1 = cfg.controller.delay.forward
    p(f"  tracking  alpha*q_m[k-{d1}] - q_s[k]: RMS {r['tracking_error_rms']:.4g} rad, "
      f"max {r['tracking_error_max']:.4g} rad at t = {r['tracking_error_max_t']:.3f} s")
    if "contact" in r:
        c = r["contact"]
        speeds = ", ".join(f"{s:.2f}" for s in c["impact_speeds"][:6])
        more = " ..." if len(c["impact_speeds"]) > 6 else ""
        p(f"  contact   wall at {c['wall']:g} rad: {c['contacts']} contacts, "
          f"{c['time_in_contact']:.2f} s in contact, peak force {c['peak_force']:.4g}; "
          f"impact speeds {speeds}{more} rad/s")
    p(f"  verdict   {r['verdict'].upper()}: {r['reason']}")
    if trace_path:
        p(f"  trace     {trace_path}")
    if plot_path:
        p(f"  plot      {plot_path}")


# ---- entry point ----------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="bilateral",
                     description="Sampled-data bilateral teleoperation controller (eq. 18).")
    parser.add_argument("--version", action="version", version=f"bilateral {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    s = sub.add_parser("simulate", help="run the loop lock-step on a virtual clock")
    _config_args(s)
    s.add_argument("--out", help="trace file (default: NAME.mcap in the current directory)")
    s.add_argument("--no-trace", action="store_true", help="do not write a trace")
    s.add_argument("--plot", metavar="PNG", help="write the paper-style figures")
    s.add_argument("--impl", choices=("c", "python"), default="c",
                   help="the C core (default) or its pure-Python twin")
    s.add_argument("--periods", dest="n_periods", type=int, default=None,
                   help="run this many periods instead of the configured duration")
    s.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_simulate)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_BAD_INPUT
    try:
        return args.func(args)
    except ConfigError as e:
        print(str(e), file=sys.stderr)
        return EXIT_BAD_INPUT
    except BilateralError as e:
        print(f"bilateral: {e}", file=sys.stderr)
        return getattr(e, "exit_code", EXIT_FAILED)
    except KeyboardInterrupt:
        print("bilateral: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
