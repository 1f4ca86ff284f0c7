"""`bilateral simulate`: the loop lock-step on a virtual clock, its trace staged until it is
complete, and the run's summary."""

from __future__ import annotations

import itertools

from .. import __version__
from ..errors import EXIT_FAILED, EXIT_OK, ConfigError
from .common import Progress, check_model, config_args, not_an_identification, say, writable

# Nothing runs against the clock here, so a chunk is bounded by its bytes (1 MB, about 3 s at
# 1 kHz) and these seconds rather than by a crash's loss (run: RUN_CHUNK_SECONDS); chunks are
# compressed on worker threads while the loop computes the next batch.
SIMULATE_CHUNK_SECONDS = 5.0
COMPRESS_THREADS = 2
# Bytes of rows the loop hands over at a time.  The summary and the writer cost a fixed amount
# of Python per batch (about 80 NumPy reductions, the encoder's call, the chunk's
# bookkeeping): the summary costs about 120 ns a row in sim.BATCH's 4096 rows and 90-100 in
# 32768 (bench/bench_throughput.py).  By bytes, not rows, so that PIPELINE_DEPTH + 2 batches
# alive stay about 40 MB however many joints (32768 rows at one joint a side, 2769 at
# sixteen).
SIMULATE_BATCH_BYTES = 32768 * 36 * 8
# lz4 by default: on these records it compresses 1.5-2x as fast as zstd level 1 for a
# file about 1.35x larger, and `simulate` is where a trace's writing speed is felt (parameter
# studies, CI); `run`, which writes at the rig's rate, keeps zstd (docs/traces.md)
COMPRESSIONS = ("lz4", "zstd", "none")


def add_parser(sub) -> None:
    s = sub.add_parser("simulate", help="run the loop lock-step on a virtual clock")
    config_args(s)
    s.add_argument("--out", help="trace file (default: NAME.mcap in the current directory)")
    s.add_argument("--no-trace", action="store_true", help="do not write a trace")
    s.add_argument("--compression", choices=COMPRESSIONS, default=COMPRESSIONS[0],
                   help="the trace's chunk compression (default lz4: fastest; zstd: about "
                        "three quarters the size)")
    s.add_argument("--plot", metavar="PNG", help="write the paper-style figures")
    s.add_argument("--impl", choices=("c", "python"), default="c",
                   help="the C core (default) or its pure-Python twin")
    s.add_argument("--periods", dest="n_periods", type=int, default=None,
                   help="run this many periods instead of the configured duration")
    s.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    s.add_argument("--allow-unstable", action="store_true",
                   help="run even if the period is at or above the exact stability limit")
    s.set_defaults(func=cmd_simulate)


def cmd_simulate(args) -> int:
    from .. import config as config_mod

    # the config first: a bad one is refused before numpy and scipy are even imported
    cfg = config_mod.load(args.config, args.overrides)
    from ..inspect import plots

    not_an_identification(cfg, "simulate")
    out = writable(f"{cfg.name}.mcap" if args.out is None else args.out, "--out")
    if args.plot:
        writable(args.plot, "--plot")
    from ..config.schema import MAX_PERIODS

    if args.n_periods is not None and not 1 <= args.n_periods <= MAX_PERIODS:
        raise ConfigError("--periods", 1, "periods",
                          f"must be between 1 and {MAX_PERIODS:.0e}, got {args.n_periods}")
    check_model(cfg)
    from ..analysis.gate import gate_or_refuse

    gate = gate_or_refuse(cfg, args.allow_unstable)
    cfg, drive_note = _drive_critical_mode(cfg, gate)
    if drive_note:
        say("simulate", drive_note)
    n_total = cfg.n_periods if args.n_periods is None else args.n_periods

    envelope = plots.Envelope(cfg.joints) if args.plot else None
    result, final, last_fault, link_stats = run_lockstep(
        cfg, None if args.no_trace else out, n_total, impl=args.impl,
        compression=args.compression, quiet=args.quiet, gate=gate, drive_note=drive_note,
        envelope=envelope)
    if envelope:
        wall = cfg.environment.wall
        # a lock-step run on a virtual clock has no wake latency: no latency panel
        plots.paper_figure(envelope.series(), args.plot,
                           title=(f"{cfg.name} {cfg.hash()} (simulate, lock-step)\n"
                                  + plots.caption(cfg, result["verdict"])),
                           wall=wall.position if wall else None,
                           faults=result.get("faults", []))
    _print_summary(cfg, result, final, args.plot, gate, drive_note)
    if link_stats and cfg.link is not None:
        print(f"  link      {cfg.link.role} {cfg.link.local} -> {cfg.link.remote}: "
              + ", ".join(f"{k} {v}" for k, v in link_stats.items()))
    if last_fault:
        from ..rt import faults

        say("simulate", f"the loop ended in fault ({faults.describe(last_fault)}): zero "
            "command from the fault on" + (f"; the trace is {final}" if final else ""))
        return EXIT_FAILED
    return EXIT_OK


def run_lockstep(cfg, out, n_total: int, *, impl: str = "c", compression: str = "lz4",
                 quiet: bool = False, gate=None, drive_note: str = "", envelope=None,
                 command: str = "simulate"):
    """The loop lock-step for n_total periods, its trace staged to ``out`` (None: none) and
    its summary: (summary, trace path or None, the last fault word, link counters).  The
    bus and the output are claimed first; a run that ends in fault never replaces an
    existing file."""
    from .. import record, sim
    from ..inspect import summary
    from ..rt.locks import Claims, run_locks
    from ..trace import TraceWriter
    from ..trace.staging import StagedOutput
    from ..trace.writer import TraceWriteError

    # a lock-step run against `bilateral hil` drives that bus: it is claimed before anything
    # opens it, and the output before anything is written
    claims = Claims(*run_locks(cfg)).acquire()
    staged = None if out is None else StagedOutput(out).open()
    if staged is not None and staged.kept_aside:
        say(command, f"kept {staged.kept_aside}, the staging file of a run that did not "
            "finish (`bilateral inspect` reads it, --recover repairs it)")
    acc = summary.for_config(cfg)
    progress = Progress(n_total, command, enabled=not quiet)
    meta = {"run": {"mode": "lock-step", "driver": cfg.driver, "impl": impl,
                    "scheduler": "none (virtual clock)", "bilateral": __version__}}
    if cfg.link is not None:
        # one side of a two-process run: the far side's columns are what came over the link
        meta["run"]["link"] = (f"{cfg.link.role} {cfg.link.local} -> {cfg.link.remote}, "
                               "lock-step")
    writer = None
    ok = False
    try:
        if staged is not None:
            writer = TraceWriter(staged.file, n_joints=cfg.joints, config_name=cfg.name,
                                 config_hash=cfg.hash(), config_yaml=cfg.to_yaml(),
                                 metadata=meta, chunk_seconds=SIMULATE_CHUNK_SECONDS,
                                 compress_threads=COMPRESS_THREADS,
                                 compression=compression)
            writer.log(0.0, "info", f"simulation of {cfg.name} ({cfg.hash()}) started: "
                       f"{n_total} periods of {cfg.period * 1e3:g} ms")
            writer.log(0.0, "info" if gate.ok else "warning",
                       f"stability gate: {gate.message}"
                       + ("" if gate.ok else "; overridden by --allow-unstable"))
            if drive_note:
                writer.log(0.0, "warning", drive_note)
        done = 0
        last_fault = 0
        link_stats: dict = {}
        batch = max(1, SIMULATE_BATCH_BYTES // (8 * record.stride(cfg.joints)))
        for rows in sim.batches(cfg, impl, n_total, batch=batch, link_stats=link_stats):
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
            # an identification has no coupling to judge: its "inconclusive" is no warning
            level = ("info" if result["verdict"] == "stable"
                     or (cfg.identify and result["verdict"] == "inconclusive") else "warning")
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
                say(command, f"stopped{where}")
        raise
    finally:
        final = None
        if staged is not None and ok:
            # a run that ended in fault failed: its trace never replaces an existing file
            final = staged.commit(success=last_fault == 0)
        claims.release()

    return result, final, last_fault, link_stats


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

