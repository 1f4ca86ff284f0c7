"""`bilateral inspect`: explain a trace (the summary of inspect.report), and on request plot
it, export it as CSV, compare it with another, check its integrity or recover what a damaged
one still holds.  Its outputs are staged beside their targets and renamed into place only
once everything succeeded."""

from __future__ import annotations

import os
import stat
from pathlib import Path

from ..errors import EXIT_FAILED, EXIT_OK, BilateralError, ConfigError
from .common import file_kind, jsonable, writable


def add_parser(sub) -> None:
    i = sub.add_parser("inspect", help="explain a trace: summary, plots, CSV, comparison, check")
    i.add_argument("trace", help="an MCAP trace written by simulate or run")
    i.add_argument("--json", action="store_true", help="print the summary as one JSON object "
                   "(schema: bilateral/schemas/inspect.schema.json)")
    i.add_argument("--plot", metavar="PNG", help="write the paper-style figures, the latency "
                   "histogram and the fault markers")
    i.add_argument("--joint", type=int, default=None,
                   help="with --plot: which joint (default 0)")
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
        raise ConfigError(path, 0, option, f"is {file_kind(p.stat().st_mode)}, not a trace file")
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
    outputs: dict[str, Path] = {}
    for opt in ("plot", "csv", "recover"):
        value = getattr(args, opt)
        if not value:
            continue
        out = writable(value, f"--{opt}")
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
    if args.joint is not None and not args.plot:
        raise ConfigError("--joint", 1, "joint", "only with --plot")
    if args.joint is None:
        args.joint = 0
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
        print(json.dumps(jsonable(doc), indent=1, allow_nan=False))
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
    checker = None
    if args.check and not args.recover:
        from ..trace import check as trace_check

        # the indexed read runs beside the summary's pass, which is the sequential read too
        checker = trace_check.Check(path)
    try:
        report, acc, sinks = insp.inspect_trace(
            path, makers, observe=checker.feed if checker else None)
        fed = True
    except ValueError as e:
        fed = False
        why = str(e).removeprefix(f"{path}: ")
        if not checking:
            raise ConfigError(path, 0, "trace", why) from None
        # the integrity report is what a user of --check needs most when nothing is left to
        # summarise (a run killed within its first chunk, a destroyed start)
        report = None
        lines = [f"{path}: no summary: {why}"]
    except BaseException:
        if checker is not None:
            checker.close()   # an interrupt or an error: no report wants the indexed read
        raise
    code = EXIT_OK
    doc = {"error": lines[0]} if report is None else dict(report)
    if report is not None:
        lines = insp.format_report(report)
    if checking:
        from ..trace import check as trace_check
        from ..trace import recover as trace_recover

        failed = None
        try:
            if args.recover:
                try:
                    rep = trace_recover.recover(path, staged["recover"])
                except (ValueError, RuntimeError) as e:
                    # nothing survived, or the new file did not check clean: no output,
                    # and the damage report of the source still says what is there
                    failed = str(e).removeprefix(f"{path}: ").splitlines()[0]
                    if staged["recover"].exists():
                        staged["recover"].unlink()
                    rep = trace_check.check(path)
            else:
                # the summary's pass was the sequential read, unless it stopped part-way
                rep = checker.report(fed)[0] if checker else trace_check.check(path)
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
                title=(f"{run['config_name']} {run['config_hash']} ({Path(path).name}, "
                       f"{run['mode']})"
                       + (f", joint {j} of {run['joints']}" if run["joints"] > 1 else "")
                       + "\n" + plots.caption(acc.ctx.cfg, report["verdict"]["verdict"])),
                wall=wall, measured=not acc.truth, faults=report["faults"],
                # a lock-step run on a virtual clock has no wake latency: no latency panel
                latency_us=report["timing"]["latency_histogram_us"] if rt else None)
        except (ValueError, OverflowError, ArithmeticError) as e:
            raise BilateralError(f"--plot: the figure could not be drawn: {e}") from e
        lines.append(f"  plot      {args.plot} ({w}x{h} px)")
    return code, lines, doc

