"""`bilateral identify`: excite one drive and fit its motor model, or fit one from a trace.

    bilateral identify RIG --side master [--excitation prbs|chirp --amplitude V --duration S
                                          --band LO HI --centring K]
    bilateral identify TRACE.mcap [--side master --joint 0]

The run is an ordinary run of RIG with an ``identify`` section (docs/identify.md): the same
loop, driver, limits, gate and trace.  A simulated rig runs lock-step on a virtual clock, and so
does a bus with --lockstep (against `bilateral hil --lockstep`); any other run is in real time,
as `bilateral run`'s.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

from ..errors import EXIT_FAILED, EXIT_OK, ConfigError
from .common import check_model, config_args, jsonable, say, writable

DEFAULT_DURATION = 10.0   # s of excitation


def add_parser(sub) -> None:
    p = sub.add_parser("identify", help="measure the motor model m q'' + b q' = u of one drive")
    config_args(p)
    p.add_argument("--side", choices=("master", "slave"), default=None,
                   help="the drive to identify (default: master, or the trace's)")
    p.add_argument("--joint", type=int, default=None, help="its joint (default 0)")
    g = p.add_argument_group("the run (RIG is a config)")
    g.add_argument("--excitation", choices=("prbs", "chirp"), default=None,
                   help="the voltage put on the drive (default prbs)")
    g.add_argument("--amplitude", type=float, default=None, help="V (default 1)")
    g.add_argument("--duration", type=float, default=None,
                   help=f"s of excitation (default {DEFAULT_DURATION:g})")
    g.add_argument("--band", type=float, nargs=2, metavar=("LO", "HI"), default=None,
                   help="Hz the excitation covers (default 0.2 20)")
    g.add_argument("--centring", type=float, default=None,
                   help="V/rad of the slow position loop (default: chosen from the model)")
    g.add_argument("--seed", type=int, default=None, help="the PRBS's start state")
    g.add_argument("--out", help="trace file (default: NAME-identify-SIDE.mcap)")
    g.add_argument("--lockstep", action="store_true",
                   help="run on the virtual clock over the config's bus too, against "
                        "`bilateral hil --lockstep` (a simulated rig always does)")
    g.add_argument("--allow-soft-rt", action="store_true",
                   help="drive a real bus even without real-time scheduling")
    f = p.add_argument_group("the fit")
    f.add_argument("--friction", action="store_true", help="fit Coulomb friction too")
    f.add_argument("--delay", type=int, nargs="?", const=10, default=None, metavar="MAX",
                   help="fit a pure input delay of 0..MAX samples (default MAX 10)")
    f.add_argument("--confidence", type=float, default=0.95,
                   help="level of the confidence intervals (default 0.95)")
    f.add_argument("--json", action="store_true", help="the result as JSON on stdout")
    f.add_argument("--plot", metavar="PNG", help="measured against predicted, and the "
                                                  "residual spectrum")
    f.add_argument("--write-config", metavar="YAML",
                   help="put the identified plant into this config (only its plant block "
                        "changes; a new file gets the whole config)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_identify)


def _run_overrides(args, base) -> list[tuple[str, str]]:
    """The flags as (flag, --set override) pairs on top of the user's overrides.  Without a
    flag, the config's own identify section holds (a file may carry one); without that, the
    defaults, and DEFAULT_DURATION unless the config's duration was set on the command line."""
    ident = base.identify
    joint = args.joint if args.joint is not None else (ident.joint if ident else 0)
    out = [("--side", f"identify.side={args.side or (ident.side if ident else 'master')}"),
           ("--joint", f"identify.joint={joint}")]
    given = any(o.partition("=")[0].strip() == "duration" for o in args.overrides)
    if args.duration is not None:
        out.append(("--duration", f"duration={args.duration!r}"))
    elif ident is None and not given:
        out.append(("--duration", f"duration={DEFAULT_DURATION!r}"))
    for flag, key, value in (("--excitation", "excitation.type", args.excitation),
                             ("--amplitude", "excitation.amplitude", args.amplitude),
                             ("--seed", "excitation.seed", args.seed),
                             ("--centring", "centring", args.centring)):
        if value is not None:
            out.append((flag, f"identify.{key}={value!r}" if not isinstance(value, str)
                        else f"identify.{key}={value}"))
    if args.band is not None:
        out += [("--band", f"identify.excitation.f_lo={args.band[0]!r}"),
                ("--band", f"identify.excitation.f_hi={args.band[1]!r}")]
    return out


def _check_args(args) -> None:
    if not 0.5 <= args.confidence < 1.0 or args.confidence != args.confidence:
        raise ConfigError("--confidence", 1, "confidence", f"must be in [0.5, 1), got "
                          f"{args.confidence:g}")
    if args.delay is not None and not 0 <= args.delay <= 50:
        raise ConfigError("--delay", 1, "delay", f"must be 0..50 samples, got {args.delay}")
    if args.joint is not None and args.joint < 0:
        raise ConfigError("--joint", 1, "joint", f"must be >= 0, got {args.joint}")
    for opt in ("plot", "write_config"):
        if getattr(args, opt):
            writable(getattr(args, opt), "--" + opt.replace("_", "-"))
    if args.plot and not str(args.plot).lower().endswith(".png"):
        raise ConfigError("--plot", 1, "plot", f"the figure is a PNG: name it NAME.png, got "
                          f"{args.plot}")


def cmd_identify(args) -> int:
    _check_args(args)
    from_trace = str(args.config).endswith((".mcap", ".partial"))
    if from_trace:
        for opt in ("excitation", "amplitude", "duration", "band", "centring", "seed", "out",
                    "lockstep"):
            if getattr(args, opt) not in (None, False):
                raise ConfigError("--" + opt, 1, opt, "sets up a run; a trace is fitted as "
                                  "it is")
        if args.overrides:
            raise ConfigError("--set", 1, "set", "a trace is fitted with its embedded config")
        return _fit_and_report(args, None, str(args.config))
    from .. import config as config_mod

    base = config_mod.load(args.config, args.overrides)
    flags = _run_overrides(args, base)
    try:
        cfg = config_mod.load(args.config, list(args.overrides) + [o for _, o in flags])
    except ConfigError as e:
        # a flag's value refused as the override it became: say the flag, not a --set
        i = e.line - len(args.overrides) - 1
        if e.file != "--set" or not 0 <= i < len(flags):
            raise
        raise ConfigError(flags[i][0], 1, e.key, e.problem) from None
    assert cfg.identify is not None
    out = writable(f"{cfg.name}-identify-{cfg.identify.side}.mcap" if args.out is None
                   else args.out, "--out")
    check_model(cfg)
    from ..analysis.gate import gate_or_refuse

    gate = gate_or_refuse(cfg, allow_unstable=False)
    if not args.json:
        print(f"identify  {gate.message}")
    if cfg.driver == "sim" or args.lockstep:
        from .simulate import run_lockstep

        _, final, last_fault, _ = run_lockstep(cfg, out, cfg.n_periods, quiet=args.quiet,
                                               gate=gate, command="identify")
    else:
        from ..rt.supervisor import RunOptions, Supervisor

        sup = Supervisor(cfg, RunOptions(out=out, duration=None, allow_unstable=False,
                                         allow_soft_rt=args.allow_soft_rt, socket_path=None,
                                         status=not args.quiet))
        sup.run()
        final = sup.trace_path
        last_fault = sup.result["loop"]["fault"]
        if sup.write_error:
            say("identify", f"{sup.write_error}; the loop was stopped safely (zero command)")
            return EXIT_FAILED
    if final is None:
        say("identify", "no trace was written")
        return EXIT_FAILED
    if last_fault:
        from ..rt import faults

        say("identify", f"the run stopped safely in fault ({faults.describe(last_fault)})"
            f"{_where_it_stopped(final, cfg)}; every drive is at zero command from then on; "
            f"the trace is {final} (`bilateral identify {final}` fits the data before the "
            f"fault){_advice(last_fault)}")
        return EXIT_FAILED
    return _fit_and_report(args, cfg, str(final))


def _where_it_stopped(trace, cfg) -> str:
    """", at t = ... (k ...)": where the trace's samples stop, or "" when it cannot say."""
    from ..errors import BilateralError
    from ..identify import data

    try:
        s = data.from_trace(trace, cfg.identify.side, cfg.identify.joint)[0]
    except (BilateralError, OSError, ValueError):
        return ""
    return f"; the usable samples end where {s.stopped}" if s.stopped else ""


def _advice(word: int) -> str:
    """What to change for a limit's trip.  The command is e - centring (q - q0): more
    centring holds the position in but adds to the command."""
    from .. import _rt

    tips = []
    if word & _rt.FAULT_POSITION:
        tips.append("position: raise --centring or lower --amplitude")
    if word & _rt.FAULT_VELOCITY:
        tips.append("velocity: lower --amplitude or --band's HI")
    if word & _rt.FAULT_COMMAND:
        tips.append("command: lower --amplitude or --centring")
    return ("; " + "; ".join(tips)) if tips else ""


def _fit_and_report(args, run_cfg, trace_path: str) -> int:
    from ..identify import config_edit, data, fit, report

    samples, cfg = data.from_trace(trace_path, args.side, args.joint)
    result = fit.fit(samples.u, samples.y, samples.period, quantum=samples.quantum,
                     friction=args.friction,
                     delay=False if args.delay is None else args.delay,
                     confidence=args.confidence, command=samples.applied,
                     breaks=samples.breaks)
    gate_text, gate_numbers = report.gate_line(cfg, samples.side, result)
    if args.plot:
        # first, staged: a plot that fails leaves no config written and no file changed
        from ..trace.staging import StagedOutput

        staged = StagedOutput(Path(args.plot)).open()
        try:
            assert staged.file is not None
            report.plot(result, samples, staged.file,
                        f"{cfg.name}: {samples.side} joint {samples.joint}, M(s) = "
                        f"{result.gain:.4g}/({result.time_constant:.4g} s + 1)")
            staged.file.flush()
            os.fsync(staged.file.fileno())     # a full disk fails here, not in commit
            staged.file.close()
        except BaseException:
            staged.discard()
            raise
        plot_path = str(staged.commit(success=True))
        if staged.kept_aside:
            say("identify", f"kept {staged.kept_aside}, the staging file of an earlier plot")
    else:
        plot_path = None
    wrote = None
    if args.write_config:
        wrote = config_edit.write_plant(args.write_config,
                                        report.identified_config(cfg, samples.side, result),
                                        samples.side)
    if args.json:
        doc = {"side": samples.side, "joint": samples.joint, "trace": trace_path,
               **result.to_dict(), "plant": report.plant_block(result), "gate": gate_numbers,
               "stopped": samples.stopped, "with_force": samples.with_force,
               "truncated": samples.truncated, "damage": samples.damage,
               "off_period": samples.off_period,
               "wrote_config": wrote, "plot": plot_path}
        print(json.dumps(jsonable(doc), indent=2, allow_nan=False))
        return EXIT_OK
    for line in report.text(result, samples, cfg, trace_path, gate_text):
        print(line)
    print(f"  plant     {samples.side}: {json.dumps(report.plant_block(result))}".replace(
        '"', ""))
    if wrote:
        print(f"  config    wrote {wrote}")
    if plot_path:
        print(f"  plot      {plot_path}")
    if not math.isfinite(result.fit_percent):
        return EXIT_FAILED
    return EXIT_OK
