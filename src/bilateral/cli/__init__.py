"""`bilateral` command line: simulate (and, as they land, analyze, run, hil, inspect).

Exit codes: 0 done; 1 the run itself failed (a fault, an I/O error, no drive answering);
2 bad input (config, arguments, a path that is not what it must be); 3 refused by the
stability gate; 4 busy: another bilateral run holds the bus, the control socket or the output
file.  Every error is one line on stderr that names what is wrong and where.
"""

from __future__ import annotations

import argparse
import itertools
import os
import stat
import sys
import time
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import (
    EXIT_BAD_INPUT,
    EXIT_BUSY,
    EXIT_FAILED,
    EXIT_OK,
    EXIT_REFUSED,
    BilateralError,
    ConfigError,
)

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


def _writable(path, option: str) -> Path:
    """Check an output path before anything runs, so a typo costs nothing."""
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if p.is_dir():
        raise ConfigError(option, 1, option.lstrip("-"), f"{p} is a directory, not a file")
    if os.path.lexists(p) and not stat.S_ISREG(os.lstat(p).st_mode):
        # an output replaces a regular file only: never a device (as root, --out /dev/null
        # once replaced the device node), a FIFO, a socket, or a symlink
        kind = _file_kind(os.lstat(p).st_mode)
        raise ConfigError(option, 1, option.lstrip("-"),
                          f"{p} is {kind}, not a regular file; outputs never replace one")
    if not parent.is_dir():
        raise ConfigError(option, 1, option.lstrip("-"), f"no such directory {parent}")
    if not os.access(parent, os.W_OK):
        raise ConfigError(option, 1, option.lstrip("-"), f"cannot write in {parent}")
    return p


def _file_kind(mode: int) -> str:
    for test, name in ((stat.S_ISLNK, "a symlink"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISFIFO, "a FIFO"),
                       (stat.S_ISSOCK, "a socket"), (stat.S_ISDIR, "a directory")):
        if test(mode):
            return name
    return "not a regular file"


def _check_model(cfg) -> None:
    """Build the discrete model once: extreme values fail here with a clear message."""
    from .. import model

    model.loop_spec(cfg)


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
    from .. import config as config_mod
    from .. import record, sim
    from ..inspect import plots, summary
    from ..rt.locks import Claims, run_locks
    from ..trace import TraceWriter
    from ..trace.staging import StagedOutput
    from ..trace.writer import TraceWriteError

    cfg = config_mod.load(args.config, args.overrides)
    out = _writable(args.out or f"{cfg.name}.mcap", "--out")
    if args.plot:
        _writable(args.plot, "--plot")
    if args.n_periods is not None and args.n_periods < 1:
        raise ConfigError("--periods", 1, "periods", "must be at least 1")
    _check_model(cfg)
    from ..analysis.gate import gate_or_refuse

    gate = gate_or_refuse(cfg, args.allow_unstable)
    cfg, drive_note = _drive_critical_mode(cfg, gate)
    if drive_note:
        print(f"bilateral simulate: {drive_note}", file=sys.stderr)
    n_total = cfg.n_periods if args.n_periods is None else args.n_periods

    # a lock-step run against `bilateral hil` drives that bus: it is claimed before anything
    # opens it, and the output before anything is written
    claims = Claims(*run_locks(cfg)).acquire()
    staged = None if args.no_trace else StagedOutput(out).open()
    if staged is not None and staged.kept_aside:
        print(f"bilateral simulate: kept {staged.kept_aside}, the staging file of a run that "
              "did not finish (`bilateral inspect` reads it, --recover repairs it)",
              file=sys.stderr)
    acc = summary.for_config(cfg)
    envelope = plots.Envelope(cfg.joints) if args.plot else None
    progress = Progress(n_total, "simulate", enabled=not args.quiet)
    meta = {"run": {"mode": "lock-step", "driver": cfg.driver, "impl": args.impl,
                    "scheduler": "none (virtual clock)", "bilateral": __version__}}
    writer = None
    ok = False
    try:
        if staged is not None:
            writer = TraceWriter(staged.file, n_joints=cfg.joints, config_name=cfg.name,
                                 config_hash=cfg.hash(), config_yaml=cfg.to_yaml(),
                                 metadata=meta)
            writer.log(0.0, "info", f"simulation of {cfg.name} ({cfg.hash()}) started: "
                       f"{n_total} periods of {cfg.period * 1e3:g} ms")
            writer.log(0.0, "info" if gate.ok else "warning",
                       f"stability gate: {gate.message}"
                       + ("" if gate.ok else "; overridden by --allow-unstable"))
            if drive_note:
                writer.log(0.0, "warning", drive_note)
        done = 0
        last_fault = 0
        for rows in sim.batches(cfg, args.impl, n_total):
            last_fault = int(rows[-1, record.index("fault")]) if len(rows) else last_fault
            acc.update(rows)
            if writer:
                writer.write(rows)
            if envelope:
                envelope.update(rows)
            done += len(rows)
            progress.update(done)
        progress.close()
        result = acc.result()
        if writer:
            level = "info" if result["verdict"] == "stable" else "warning"
            writer.log(done * cfg.period, level,
                       f"verdict: {result['verdict']}: {result['reason']}")
            writer.close(summary=result)
        ok = True
    except TraceWriteError as e:
        progress.close()
        raise TraceWriteError(f"{e}; the simulation was stopped"
                              + _kept(staged, writer)) from None
    except BaseException:
        progress.close()
        if writer:
            try:
                writer.close(summary=None)
            except TraceWriteError:
                pass
        if staged is not None:
            where = _kept(staged, writer)
            if where:
                print(f"bilateral simulate: stopped{where}", file=sys.stderr)
        raise
    finally:
        final = None
        if staged is not None and ok:
            # a run that ended in fault failed: its trace never replaces an existing file
            final = staged.commit(success=last_fault == 0)
        claims.release()

    if envelope:
        wall = cfg.environment.wall
        plots.paper_figure(envelope.series(), args.plot, title=cfg.name,
                           wall=wall.position if wall else None)
    _print_summary(cfg, result, final, args.plot, gate, drive_note)
    if last_fault:
        from ..rt import faults

        print(f"bilateral simulate: the loop ended in fault ({faults.describe(last_fault)}): "
              "zero command from the fault on" + (f"; the trace is {final}" if final else ""),
              file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def _kept(staged, writer) -> str:
    """Put a failed command's partial trace where the staging rules say, and say where
    ("" when nothing was recorded and the staging file was removed)."""
    if staged is None:
        return ""
    if writer is None or writer.samples_written == 0:
        staged.discard()
        return ""
    final = staged.commit(success=False)
    return f"; the partial trace is {final}" if final else ""


def _drive_critical_mode(cfg, gate):
    """An overridden gate must show its divergence: when the unstable mode is one with the
    operator's hand off and the scenario never lets go, let go once the force profile is
    over (or at half time), so the run enters that mode."""
    import dataclasses

    if gate.ok or not gate.mode.startswith("released") or cfg.operator.release is not None:
        return cfg, ""
    bp = cfg.operator.force.breakpoints()
    last = max([t1 for (t0, f0), (t1, f1) in itertools.pairwise(bp) if f1 != f0], default=0.0)
    # a profile constant from t = 0 (a step at 0) has its last change at 0: letting go then
    # would mean the operator never pushed at all
    t = last if 0 < last < 0.9 * cfg.duration else 0.5 * cfg.duration
    op = dataclasses.replace(cfg.operator, release=t)
    return (dataclasses.replace(cfg, operator=op),
            f"the unstable mode is {gate.mode}: the operator lets go at t = {t:g} s so the run "
            "shows it (set operator.release to choose the time)")


def _print_summary(cfg, r: dict, trace_path, plot_path, gate, drive_note: str = "") -> None:
    p = print
    p(f"{cfg.name}: {r['periods']} periods of {cfg.period * 1e3:g} ms ({r['duration']:g} s), "
      f"config {cfg.hash()}")
    p(f"  gate      {'passed' if gate.ok else 'OVERRIDDEN (--allow-unstable)'}: {gate.message}")
    if drive_note:
        p(f"  operator  {drive_note}")
    fp, pk = r["final_position"], r["peak_position"]
    p(f"  position  final  master {fp['master']:+.4f}  slave {fp['slave']:+.4f} rad")
    p(f"            peak   master {pk['master']:+.4f}  slave {pk['slave']:+.4f} rad")
    d1 = cfg.controller.delay.forward
    p(f"  tracking  alpha*q_m[k-{d1}] - q_s[k]: RMS {r['tracking_error_rms']:.4g} rad, "
      f"max {r['tracking_error_max']:.4g} rad at t = {r['tracking_error_max_t']:.3f} s")
    if "contact" in r:
        c = r["contact"]
        speeds = ", ".join(f"{s:.2f}" for s in c["impact_speeds_first"][:6])
        more = " ..." if len(c["impact_speeds_first"]) > 6 else ""
        speeds = f"impact speeds {speeds}{more} rad/s" if speeds else "no impact"
        p(f"  contact   wall at {c['wall']:g} rad: {c['impacts']} impacts ({c['contacts']} "
          f"contacts with rebounds), {c['time_in_contact']:.2f} s in contact, peak force "
          f"{c['peak_force']:.4g}; {speeds}")
    p(f"  verdict   {r['verdict'].upper()}: {r['reason']}")
    for f in r.get("faults", []):
        end = (f"cleared at t = {f['cleared_t']:.3f} s" if f["cleared_k"] is not None
               else "not cleared")
        p(f"  fault     t = {f['t']:.3f} s (k {f['k']}): {f['names']}; {end}")
    if trace_path:
        p(f"  trace     {trace_path}")
    if plot_path:
        p(f"  plot      {plot_path}")


# ---- analyze --------------------------------------------------------------------------------

def cmd_analyze(args) -> int:
    import json

    from .. import config as config_mod
    from ..analysis import maps as stability_map
    from ..analysis import stability

    cfg = config_mod.load(args.config, args.overrides)
    if args.plot:
        _writable(args.plot, "--plot")
    _check_model(cfg)
    if not 0 < args.margin <= 1:
        raise ConfigError("--margin", 1, "margin", f"must be in (0, 1], got {args.margin:g}")
    axes = [stability_map.Axis.parse(m, i + 1) for i, m in enumerate(args.maps)]
    if len(axes) > 2:
        raise ConfigError("--map", 3, axes[2].key, "at most two --map axes")
    for i, ax in enumerate(axes):
        stability_map.check_axis(cfg, ax, i + 1)

    report = stability.analyze(cfg, validate=not args.no_validate)
    if args.suggest:
        report["suggest"] = stability_map.suggest(cfg, args.margin)
    if axes:
        report["map"] = _run_maps(cfg, axes, args.plot or "map.png", quiet=args.json)
    if args.json:
        print(json.dumps(_jsonable(report), indent=2))
    else:
        _print_analysis(cfg, report)
    return EXIT_OK if report["stable"] else EXIT_REFUSED


def _run_maps(cfg, axes, plot_path, quiet=False) -> dict:
    from ..analysis import maps as sm

    total = axes[0].n * (axes[1].n if len(axes) == 2 else 1)
    bar = Progress(total, "map", enabled=not quiet, after_s=0.0)
    if len(axes) == 2:
        rho, m21 = sm.map_2d(cfg, axes[0], axes[1], bar.update)
        bar.close()
        sm.plot_2d(plot_path, cfg, axes[0], axes[1], rho, m21)
        stable = np.isfinite(rho) & (rho < 1)
        return {"axes": [a.key for a in axes], "points": total, "plot": str(plot_path),
                "stable_fraction": float(stable.mean())}
    values, eq21 = sm.map_1d(cfg, axes[0], bar.update)
    bar.close()
    sm.plot_1d(plot_path, cfg, axes[0], values, eq21)
    return {"axes": [axes[0].key], "points": total, "plot": str(plot_path),
            "x": axes[0].values.tolist(),
            ("spectral_radius" if axes[0].key == "period" else "T_max"):
                {m: [None if not np.isfinite(x) else float(x) for x in v]
                 for m, v in values.items()},
            "eq21_T_max": [None if not np.isfinite(x) else float(x) for x in eq21]}


def _jsonable(x):
    import math

    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if hasattr(x, "item"):
        return _jsonable(x.item())
    return x


def _ms(t) -> str:
    return "none found" if t is None else f"{t * 1e3:.5g} ms"


def _print_analysis(cfg, r: dict) -> None:
    p = print
    p(f"{cfg.name} (config {cfg.hash()}): period {cfg.period * 1e3:g} ms")
    e = r["eq21_T_max"]
    p("  eq. 21, the paper's bound b > Kp T + 2Kd - 2Pe - 2Kv:")
    p(f"      T < {_ms(e['master'])} (master), {_ms(e['slave'])} (slave): "
      f"{'holds' if e['holds_at_period'] else 'violated'} at {cfg.period * 1e3:g} ms")
    for a in r["eq21_assumptions"]:
        p(f"      - {a}")
    k = r["kd_rule"]
    p(f"  Kd rule Kd >= (nu/2) Kp with nu = (d1 + d2) T = {k['nu'] * 1e3:g} ms: "
      f"Kd = {k['kd']:g} {'>=' if k['ok'] else '<'} {k['kd_min']:.4g}: "
      f"{'ok' if k['ok'] else 'VIOLATED'}")
    p("  exact limit of the configured loop:")
    p(f"      {'mode':<18}{'rho at T':>12}  {'T_max':>16}  re-stabilising windows above T_max")
    for m, d in r["modes"].items():
        t = _ms(d["T_max"]) if d["T_max"] is not None else f"> {d['scan'][1] * 1e3:.4g} ms"
        if d["T_max_note"] == "unstable at every scanned period":
            t = "unstable at all T"
        w = ", ".join(f"{lo * 1e3:.4g}-{hi * 1e3:.4g} ms"
                      for lo, hi in d["stable_windows_above_T_max"]) or "-"
        p(f"      {m:<18}{d['spectral_radius']:>12.6f}  {t:>16}  {w}")
    for a in r["exact_assumptions"]:
        p(f"      - {a}")
    p(f"  verdict: {'STABLE' if r['stable'] else 'UNSTABLE'}: {r['verdict']}")
    if r.get("validation"):
        p(f"  validation, full nonlinear simulation in mode {r['critical_mode']} "
          "from a 0.1 rad master-slave offset:")
        for v in r["validation"]:
            if v["agrees_with_linear"] is None:
                p(f"      {v['factor']:g} T_max: not run: {v['measure']}")
                continue
            agree = "agrees with" if v["agrees_with_linear"] else "DISAGREES with"
            p(f"      {v['factor']:g} T_max = {v['period'] * 1e3:.4g} ms "
              f"(rho {v['spectral_radius']:.6f}):"
              f" {v['outcome']} over {v['periods']} periods; {v['measure']}; {agree} the "
              "linear analysis")
    if "suggest" in r:
        s = r["suggest"]
        p(f"  suggestions (keep T <= {s['margin']:g} T_max):")
        p(f"      largest period: {_ms(s['period'])}")
        kp = f"{s['kp']:.5g}" if s["kp"] is not None else s["kp_note"]
        p(f"      largest Kp at {cfg.period * 1e3:g} ms: {kp}")
    if "map" in r:
        p(f"  map: {' x '.join(r['map']['axes'])}, {r['map']['points']} points -> "
          f"{r['map']['plot']}")


# ---- run and ctl ------------------------------------------------------------------------------

def cmd_run(args) -> int:
    from .. import config as config_mod
    from ..rt.supervisor import RunOptions, Supervisor

    cfg = config_mod.load(args.config, args.overrides)
    if args.duration is not None and (args.duration < 0 or args.duration != args.duration):
        raise ConfigError("--duration", 1, "duration", f"must be >= 0 s, got {args.duration:g}")
    out = _writable(args.out or f"{cfg.name}.mcap", "--out")
    _check_model(cfg)
    if "{time}" in str(out):  # a daemon restarted by systemd keeps every run's trace
        out = Path(str(out).replace("{time}", time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())))
    opts = RunOptions(out=out, duration=args.duration, allow_unstable=args.allow_unstable,
                      allow_soft_rt=args.allow_soft_rt, socket_path=args.socket,
                      status=not args.quiet)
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
        print(f"bilateral run: {sup.write_error}; the loop was stopped safely (zero command)"
              f"{where}", file=sys.stderr)
    return code


def cmd_ctl(args) -> int:
    """Exit codes: 0 done; 1 no daemon, no reply within --timeout, or the request failed
    (e.g. a refused reset); 2 bad input (the message starts `ctl set:`); 3 refused by the
    stability gate; 4 busy (another `set` or `reset` is in progress: try again)."""
    import json

    from ..analysis import gate_worker
    from ..rt import control_client as ctl_client
    from ..rt.supervisor import default_socket_path

    path = args.socket or default_socket_path()
    if len(os.fsencode(path)) > 107:   # sun_path holds 108 bytes with its terminating NUL
        print(f"bilateral ctl: --socket: the path is {len(os.fsencode(path))} bytes; a Unix "
              "socket path has at most 107", file=sys.stderr)
        return EXIT_BAD_INPUT
    timeout = args.timeout
    if timeout is None:   # a set waits for the gate worker, which has a budget of its own
        timeout = ctl_client.DEFAULT_TIMEOUT_S + (gate_worker.TIME_LIMIT_S + 5.0
                                                  if args.action == "set" else 0.0)
    if not (timeout > 0 and timeout < 1e6):
        print(f"bilateral ctl: --timeout must be > 0 s, got {timeout:g}", file=sys.stderr)
        return EXIT_BAD_INPUT
    req: dict = {"cmd": args.action}
    if args.action == "estop":
        req["engage"] = not args.release
    if args.action == "set":
        if not args.assignment or "=" not in args.assignment:
            print("ctl set: expected KEY=VALUE, e.g. controller.kp=7", file=sys.stderr)
            return EXIT_BAD_INPUT
        req["key"], req["value"] = args.assignment.split("=", 1)
        from ..config import MAX_SET_BYTES

        if len(args.assignment.encode()) > MAX_SET_BYTES:
            # said here, as bad input: the daemon would only see an over-long request line
            print(f"ctl set: the assignment is longer than {MAX_SET_BYTES // 1024} KiB",
                  file=sys.stderr)
            return EXIT_BAD_INPUT
    elif args.assignment is not None:
        print(f"bilateral ctl: {args.action} takes no KEY=VALUE", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        reply = ctl_client.request(path, req, timeout=timeout)
    except ctl_client.CtlError as e:
        print(f"bilateral ctl: {e}", file=sys.stderr)
        return EXIT_FAILED
    if args.json:
        print(json.dumps(reply, indent=2))
    elif args.action == "status" and reply.get("ok") and isinstance(reply.get("status"), dict):
        st = reply["status"]
        print(f"state {st.get('state_name')}  periods {st.get('periods')}  overruns "
              f"{st.get('overruns')}  missed {st.get('missed')}  drops {st.get('drops')}  "
              f"latency last {st.get('last_latency_ns', 0) / 1e3:.0f} us max "
              f"{st.get('max_latency_ns', 0) / 1e3:.0f} us  fault {st.get('fault_names')}")
    elif reply.get("ok"):
        print("ok" + (f": {reply['gate']}" if "gate" in reply else ""))
    if reply.get("ok"):
        return EXIT_OK
    error = " ".join(str(reply.get("error", "failed")).split())
    reason = reply.get("reason")
    if reason == "bad_input":
        print(error if error.startswith("ctl ") else f"ctl {args.action}: {error}",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    print(f"bilateral ctl: {error}", file=sys.stderr)
    return {"refused": EXIT_REFUSED, "busy": EXIT_BUSY}.get(reason, EXIT_FAILED)


# ---- inspect --------------------------------------------------------------------------------

def _trace_arg(path: str, option: str, damaged_ok: bool = False) -> str:
    """The path of an existing trace; with ``damaged_ok`` (``--check``, ``--recover``) a file
    whose opening magic is damaged is left to the damage-tolerant reader."""
    p = Path(path)
    if not p.exists():
        raise ConfigError(path, 0, option, "no such file")
    if p.is_dir():
        raise ConfigError(path, 0, option, "is a directory, not a trace file")
    if not stat.S_ISREG(p.stat().st_mode):
        # a FIFO would block the reader forever, a device never ends
        raise ConfigError(path, 0, option, f"is {_file_kind(p.stat().st_mode)}, not a trace file")
    if not damaged_ok:
        with open(p, "rb") as f:
            if f.read(8) != b"\x89MCAP0\r\n":
                raise ConfigError(path, 0, option, "not an MCAP file (bad magic; --check "
                                                   "reads what a damaged file still holds)")
    return str(p)


def cmd_inspect(args) -> int:
    import json
    import math

    from ..inspect import plots
    from ..inspect import report as insp

    path = _trace_arg(args.trace, "trace", damaged_ok=bool(args.check or args.recover))
    other = _trace_arg(args.against, "--against") if args.against else None
    inputs = [Path(p).resolve() for p in (path, other) if p]
    outputs = {}
    for opt in ("plot", "csv", "recover"):
        value = getattr(args, opt)
        if not value:
            continue
        out = _writable(value, f"--{opt}")
        if out.resolve() in inputs:
            raise ConfigError(f"--{opt}", 1, opt, f"{value} is a trace this command reads; "
                              "it would be overwritten")
        if out.resolve() in outputs.values():
            raise ConfigError(f"--{opt}", 1, opt, f"{value} is already another output")
        outputs[opt] = out.resolve()
    if args.plot and Path(args.plot).suffix.lower() != ".png":
        raise ConfigError("--plot", 1, "plot", f"{args.plot}: the figure is a PNG; name it *.png")
    if not (args.tolerance >= 0 and math.isfinite(args.tolerance)):
        raise ConfigError("--tolerance", 1, "tolerance",
                          f"must be finite and >= 0, got {args.tolerance:g}")
    if args.joint < 0:
        raise ConfigError("--joint", 1, "joint", f"must be >= 0, got {args.joint}")
    if args.fields is not None and not args.against:
        raise ConfigError("--fields", 1, "fields", "only with --against")

    # Outputs are written beside their target and renamed into place only once everything
    # succeeded: a failure never leaves half a CSV or a stale figure behind.
    staged = {opt: out.with_name(f".{out.name}.{os.getpid()}.partial")
              for opt, out in outputs.items()}
    try:
        try:
            code, lines, doc = _inspect(args, path, other, staged, insp, plots)
        except OSError as e:
            if e.filename is None and outputs:   # a write failed: say which outputs it was
                e.filename = ", ".join(str(getattr(args, o)) for o in outputs)
            raise
        for opt, tmp in staged.items():
            if tmp.exists():
                os.replace(tmp, outputs[opt])
    finally:
        for tmp in staged.values():
            if tmp.exists():
                tmp.unlink()
    if args.json:
        # a diverged run has NaN and Inf, which JSON cannot spell: they become null
        print(json.dumps(_jsonable(doc), indent=1, allow_nan=False))
    else:
        for line in lines:
            print(line)
    return code


def _inspect(args, path, other, staged, insp, plots):
    """The work of `inspect`, writing its files to the ``staged`` paths: (exit code, text
    lines, JSON document)."""

    def maker_envelope(n, measured):
        if args.joint >= n:
            raise ConfigError("--joint", 1, "joint", f"the trace has {n} joint(s): 0..{n - 1}")
        return plots.Envelope(n, joint=args.joint, measured=measured)

    makers = []
    if args.plot:
        makers.append(maker_envelope)
    if args.csv:
        makers.append(lambda n, measured: insp.CsvExport(staged["csv"], n))
    checking = bool(args.check or args.recover)
    try:
        report, acc, sinks = insp.inspect_trace(path, makers)
    except ValueError as e:
        why = str(e).removeprefix(f"{path}: ")
        if not checking:
            raise ConfigError(path, 0, "trace", why) from None
        # the integrity report is what a user of --check needs most when nothing is left to
        # summarise (a run killed within its first chunk, a destroyed start)
        report = None
        lines = [f"{path}: no summary: {why}"]
    code = EXIT_OK
    doc = {"error": lines[0]} if report is None else dict(report)
    if report is not None:
        lines = insp.format_report(report)
    if checking:
        from ..trace import check as trace_check

        failed = None
        try:
            if args.recover:
                try:
                    rep = trace_check.recover(path, staged["recover"])
                except (ValueError, RuntimeError) as e:
                    # nothing survived, or the new file did not check clean: no output,
                    # and the damage report of the source still says what is there
                    failed = str(e).removeprefix(f"{path}: ").splitlines()[0]
                    if staged["recover"].exists():
                        staged["recover"].unlink()
                    rep = trace_check.check(path)
            else:
                rep = trace_check.check(path)
        except ValueError as e:
            raise ConfigError(path, 0, "trace", str(e).removeprefix(f"{path}: ")) from None
        if args.recover and failed is None and report is None:
            # a trace of no period is no recovery
            failed = "no complete period survived: nothing to recover"
            staged["recover"].unlink(missing_ok=True)
        doc["check"] = rep.to_dict()
        lines += ["  " + line for line in rep.lines()]
        if args.recover:
            # the exit code answers what was asked: --recover succeeds when the recovered
            # trace is written and checks clean (recover verifies it), however damaged the
            # source was; --check alone fails on damage
            doc["recovery"] = {"out": args.recover, "written": failed is None,
                               "error": failed}
            if failed is None:
                lines.append(f"  recovered {args.recover}: a complete trace that checks clean"
                             + ("; the damage above is the source's" if rep.damaged else ""))
            else:
                lines.append(f"  recovery FAILED: {failed}; {args.recover} not written")
                code = EXIT_FAILED
        elif rep.damaged:
            code = EXIT_FAILED
    if report is None:
        # only the check could run; it says why the file is unusable
        return EXIT_FAILED, lines, doc
    if other:
        from ..trace import diff as trace_diff

        try:
            cmp = trace_diff.compare(path, other, args.tolerance, fields=args.fields or "present")
        except trace_diff.FieldsError as e:
            raise ConfigError("--fields", 1, "fields", str(e)) from None
        except ValueError as e:
            raise ConfigError(other, 0, "--against",
                              str(e).removeprefix(f"{other}: ")) from None
        doc["comparison"] = cmp.to_dict()
        lines += cmp.lines()
        if not cmp.same:
            code = EXIT_FAILED
    if args.csv:
        lines.append(f"  csv       {args.csv}")
    if args.plot:
        run = report["run"]
        j = args.joint
        wall = report["contacts"][j]["wall"]
        rt = report["timing"]["clock"].startswith("monotonic")
        try:
            w, h = plots.paper_figure(
                sinks[0].series(), staged["plot"],
                title=(f"{run['config_name']} {run['config_hash']} ({Path(path).name})"
                       + (f", joint {j} of {run['joints']}" if run["joints"] > 1 else "")),
                wall=wall, measured=not acc.truth,
                faults=[(f["t"], f"fault: {f['names']}") for f in report["faults"]],
                latency_us=report["timing"]["latency_histogram_us"] if rt else {},
                latency_note="lock-step run on a virtual clock: no wake latency")
        except (ValueError, OverflowError, ArithmeticError) as e:
            raise BilateralError(f"--plot: the figure could not be drawn: {e}") from e
        lines.append(f"  plot      {args.plot} ({w}x{h} px)")
    return code, lines, doc


def cmd_layout(args) -> int:
    from ..foxglove import LAYOUT_PATH

    out = _writable(args.out, "--out")
    try:
        out.write_bytes(LAYOUT_PATH.read_bytes())
    except OSError as e:
        e.filename = e.filename or str(out)
        raise
    print(f"{out}: Foxglove layout (paper plots, loop timing, state, events); in Foxglove: "
          "Layouts -> Import from file...")
    return EXIT_OK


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
    s.add_argument("--allow-unstable", action="store_true",
                   help="run even if the period is at or above the exact stability limit")
    s.set_defaults(func=cmd_simulate)

    a = sub.add_parser("analyze", help="stability: eq. 21, the exact limit, maps, suggestions")
    _config_args(a)
    a.add_argument("--json", action="store_true", help="print one JSON object")
    a.add_argument("--map", dest="maps", action="append", default=[], metavar="AXIS=LO:HI:N",
                   help="map over a config key (or `period`); give one or two")
    a.add_argument("--plot", metavar="PNG", help="where to draw the map (default map.png)")
    a.add_argument("--suggest", action="store_true",
                   help="largest period and largest Kp that keep the margin")
    a.add_argument("--margin", type=float, default=0.8,
                   help="design margin: keep T <= MARGIN * T_max (default 0.8)")
    a.add_argument("--no-validate", action="store_true",
                   help="skip the nonlinear simulations at 0.9 and 1.1 T_max")
    a.set_defaults(func=cmd_analyze)

    r = sub.add_parser("run", help="run the loop in real time (the daemon)")
    _config_args(r)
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
    r.set_defaults(func=cmd_run)

    i = sub.add_parser("inspect", help="explain a trace: summary, plots, CSV, comparison, check")
    i.add_argument("trace", help="an MCAP trace written by simulate or run")
    i.add_argument("--json", action="store_true", help="print the summary as one JSON object "
                   "(schema: bilateral/schemas/inspect.schema.json)")
    i.add_argument("--plot", metavar="PNG", help="write the paper-style figures, the latency "
                   "histogram and the fault markers")
    i.add_argument("--joint", type=int, default=0, help="with --plot: which joint (default 0)")
    i.add_argument("--csv", metavar="CSV", help="write one row per period with every field")
    i.add_argument("--against", metavar="OTHER", help="compare with another trace, period by "
                   "period (exit 1 when they differ)")
    i.add_argument("--tolerance", type=float, default=0.0,
                   help="with --against: absolute difference still counted equal (default 0)")
    i.add_argument("--fields", metavar="measured|all|LIST", default=None,
                   help="with --against: which fields to compare: the fields present in both "
                        "traces (default: a bus trace has no plant truth q, v, f_ext, f_star), "
                        "measured (all but the truth), all, or names such as q_meas,command "
                        "or slave.command[0]")
    i.add_argument("--check", action="store_true", help="check the file's integrity, also "
                   "reading it without its index (exit 1 when damaged)")
    i.add_argument("--recover", metavar="OUT", help="write what can be recovered of a damaged "
                   "trace as a new, complete trace (implies --check; exit 0 when it is written "
                   "and checks clean)")
    i.set_defaults(func=cmd_inspect)

    lay = sub.add_parser("layout", help="write the Foxglove layout with the paper's plots")
    lay.add_argument("out", nargs="?", default="bilateral-layout.json",
                     help="where to write it (default: bilateral-layout.json)")
    lay.set_defaults(func=cmd_layout)

    # `bilateral hil ...` is handed whole to the emulator's own parser (see main)
    sub.add_parser("hil", help="the drive emulator: CiA 402 drives on a CAN bus (hil --help)")

    c = sub.add_parser("ctl", help="talk to a running `bilateral run`")
    c.add_argument("action", choices=("status", "estop", "reset", "set", "stop"))
    c.add_argument("assignment", nargs="?", metavar="KEY=VALUE",
                   help="for set, e.g. controller.kp=7")
    c.add_argument("--release", action="store_true", help="with estop: release it")
    c.add_argument("--socket", help="control socket path")
    c.add_argument("--timeout", type=float, default=None, metavar="S",
                   help="give up after this many seconds, retrying while the daemon is busy "
                        "(default 5; 20 for set, which waits for the stability gate)")
    c.add_argument("--json", action="store_true", help="print the raw reply")
    c.set_defaults(func=cmd_ctl)
    return parser


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["hil"]:
        from ..hil import can_emulator as emulator

        try:
            return emulator.main(argv[1:])
        except ConfigError as e:
            print(str(e), file=sys.stderr)
            return EXIT_BAD_INPUT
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
    except OSError as e:
        # a full disk, a vanished directory, a read-only file system: one line, and the
        # staging rules (staging.py) have already kept or removed the partial output
        where = f": {e.filename}" if e.filename else ""
        print(f"bilateral {args.command}: {e.strerror or e}{where}", file=sys.stderr)
        return EXIT_FAILED

