"""`bilateral analyze`: the stability report (eq. 21, the Kd rule, the exact limit per mode,
the nonlinear check), stability maps and design suggestions.  Exit 3 when unstable."""

from __future__ import annotations

from ..errors import EXIT_OK, EXIT_REFUSED, ConfigError
from .common import Progress, check_model, config_args, jsonable, say, writable


def add_parser(sub) -> None:
    a = sub.add_parser("analyze", help="stability: eq. 21, the exact limit, maps, suggestions")
    config_args(a)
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
    a.add_argument("--transparency", action="store_true",
                   help="the impedance the operator feels, free and against the wall, and "
                        "the band where it is the wall's within 3 dB and 30 degrees (a Bode "
                        "plot with --plot; with --map too it goes to PLOT-transparency.png)")
    a.add_argument("--no-absolute", action="store_true",
                   help="skip the absolute-stability criterion (Llewellyn's, on the two-port)")
    a.set_defaults(func=cmd_analyze)


def cmd_analyze(args) -> int:
    import json

    from .. import config as config_mod

    cfg = config_mod.load(args.config, args.overrides)
    if cfg.identify is not None:
        # the coupled loop is what an analysis is of; an identification's own gate is
        # `bilateral identify`'s
        import dataclasses

        cfg = dataclasses.replace(cfg, identify=None)
        say("analyze", "the config's identify section is left out: this is the analysis of "
            "the coupled loop (`bilateral identify` checks the identification itself)")
    from ..analysis import maps as stability_map
    from ..analysis import stability

    if args.plot:
        writable(args.plot, "--plot")
        if args.transparency and args.maps:
            # the Bode plot goes beside the map's: checked as the map's is, before anything runs
            writable(_beside(args.plot, "-transparency"), "--plot")
    check_model(cfg)
    if not 0 < args.margin <= 1:
        raise ConfigError("--margin", 1, "margin", f"must be in (0, 1], got {args.margin:g}")
    axes = [stability_map.Axis.parse(m, i + 1) for i, m in enumerate(args.maps)]
    stability_map.check_axes(cfg, axes)

    report = stability.analyze(cfg, validate=not args.no_validate,
                               absolute=not args.no_absolute)
    if args.suggest:
        report["suggest"] = stability_map.suggest(cfg, args.margin)
    if axes:
        report["map"] = _run_maps(cfg, axes, args.plot or "map.png", quiet=args.json,
                                  verdict=_verdict(report))
    if args.transparency:
        from ..analysis import transparency

        report["transparency"] = transparency.report(cfg)
        if args.plot and report["transparency"].get("covered") is not False:
            path = args.plot if not axes else _beside(args.plot, "-transparency")
            transparency.plot(path, cfg, report["transparency"], verdict=_verdict(report))
            report["transparency"]["plot"] = str(path)
    if args.json:
        print(json.dumps(jsonable(report), indent=2))
    else:
        _print_analysis(cfg, report)
    return EXIT_OK if report["stable"] else EXIT_REFUSED


def _verdict(report: dict) -> str:
    """The analysis' verdict as the plots' titles give it."""
    return "stable" if report["stable"] else "unstable"


def _run_maps(cfg, axes, plot_path, quiet=False, verdict=None) -> dict:
    import numpy as np

    from ..analysis import maps as sm

    total = axes[0].n * (axes[1].n if len(axes) == 2 else 1)
    bar = Progress(total, "map", enabled=not quiet, after_s=0.0)
    if len(axes) == 2:
        rho, m21, mabs, m10 = sm.map_2d(cfg, axes[0], axes[1], bar.update)
        bar.close()
        sm.plot_2d(plot_path, cfg, axes[0], axes[1], rho, m21, mabs, m10, verdict=verdict)
        stable = np.isfinite(rho) & (rho < 1)
        absolute = np.isfinite(mabs) & (mabs >= 0)
        return {"axes": [a.key for a in axes], "points": total, "plot": str(plot_path),
                "stable_fraction": float(stable.mean()),
                "absolutely_stable_fraction": float(absolute.mean())}
    values, eq21, absolute_1d = sm.map_1d(cfg, axes[0], bar.update)
    bar.close()
    sm.plot_1d(plot_path, cfg, axes[0], values, eq21, absolute_1d, verdict=verdict)
    return {"axes": [axes[0].key], "points": total, "plot": str(plot_path),
            "x": axes[0].values.tolist(),
            ("spectral_radius" if axes[0].key == "period" else "T_max"):
                {m: [None if not np.isfinite(x) else float(x) for x in v]
                 for m, v in values.items()},
            "eq21_T_max": [None if not np.isfinite(x) else float(x) for x in eq21],
            ("absolute_margin" if axes[0].key == "period" else "T_max_absolute"):
                [None if not np.isfinite(x) else float(x) for x in absolute_1d]}



def _beside(path: str, suffix: str) -> str:
    import os

    stem, ext = os.path.splitext(path)
    return stem + suffix + (ext or ".png")


def _ms(t) -> str:
    return "none found" if t is None else f"{t * 1e3:.5g} ms"


def _print_absolute(cfg, a: dict) -> None:
    p = print
    sensors = a.get("ports") == "sensors"
    which = ("every held-force operator and environment passive in the period's variables "
             "(not a causal rendered one, not a continuous contact), ports at the force "
             "sensors" if sensors else "any passive operator and environment")
    p(f"  absolute stability, no growing mode with {which} (Llewellyn's criterion on the "
      "two-port):")
    if not a["covered"]:
        p(f"      not evaluated: {a['reason']}")
        return
    at = f"{cfg.period * 1e3:g} ms"
    hz = "w -> 0" if a["frequency"] == 0.0 else f"{a['frequency_hz']:.4g} Hz"
    where = f"{hz}, {a['condition']}"
    t_abs = a["T_max_absolute"]
    name = "T_max_absolute (held forces)" if sensors else "T_max_absolute"
    limit = (f"{name} = " + _ms(t_abs) if t_abs is not None else
             f"{name} > {a['T_max_absolute_beyond'] * 1e3:.4g} ms"
             if "T_max_absolute_beyond" in a else "fails at every period scanned")
    if a["holds"] and a.get("equality_everywhere"):
        p(f"      YES, marginal, at {at}: the coupling condition is met with equality at every "
          f"frequency (Y has rank one, as for the ideal four-channel); {limit}")
    elif a["holds"]:
        marginal = (" (marginal: Kp = 0 leaves the positions free)"
                    if cfg.controller.kp == 0 else "")
        p(f"      YES at {at}: worst margin {a['margin']:+.3g} at {where}; {limit}{marginal}")
    else:
        p(f"      NO at {at}: margin {a['margin']:+.3g} at {where}; {limit}")
    ce = a.get("counterexample")
    if ce:
        p(f"      {'a continuous contact: ' if sensors else ''}{ce['text']} makes it unstable "
          f"at {at} (spectral radius {ce['spectral_radius']:.6f}, exact loop)")
    elif sensors:
        p("      a continuous contact (which the criterion does not cover): no destabilising "
          "mass-spring-damper found by the search, which is not a proof")
    elif not a["holds"]:
        p("      no destabilising mass-spring-damper found by the search (the criterion "
          "is sufficient, not necessary, for mass-spring-damper terminations)")
    for x in a["assumptions"]:
        p(f"      - {x}")


def _print_transparency(t: dict) -> None:
    p = print
    p("  transparency, the impedance the operator feels (F_h / V_m):")
    if t.get("covered") is False:
        p(f"      not evaluated: {t['reason']}")
        return
    at = ", ".join(f"{v:.4g} V s/rad at {float(f):g} Hz"
                   for f, v in t["free"]["at_hz"].items())
    p(f"      free space: |Z_t| = {at} (ideal: 0)")
    if t["wall"]:
        wl = t["wall"]
        band = (f"from {wl['band_hz'][0]:.3g} to {wl['band_hz'][1]:.3g} Hz" if wl["band_hz"]
                else "nowhere")
        p(f"      against the wall: Z_t / Z_e within +-3 dB and +-30 deg {band}; "
          f"{wl['low_frequency_ratio_db']:+.1f} dB at {t['frequency_hz'][0]:.3g} Hz")
    if "plot" in t:
        p(f"      Bode plot -> {t['plot']}")


def _print_analysis(cfg, r: dict) -> None:
    p = print
    p(f"{cfg.name} (config {cfg.hash()}): period {cfg.period * 1e3:g} ms")
    e = r["eq21_T_max"]
    p("  eq. 21, the paper's bound b > Kp T + 2Kd - 2Pe - 2Kv:")
    p(f"      T < {_ms(e['master'])} (master), {_ms(e['slave'])} (slave): "
      f"{'holds' if e['holds_at_period'] else 'violated'} at {cfg.period * 1e3:g} ms")
    for a in r["eq21_assumptions"]:
        p(f"      - {a}")
    from ..analysis import small_gain

    for line in small_gain.describe(r["eq10"]):
        p("  " + line)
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
    if r.get("absolute"):
        _print_absolute(cfg, r["absolute"])
    if r.get("network"):
        from ..analysis import variable_delay
        for line in variable_delay.format_lines(r["network"]):
            p(f"  {line}")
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
    if "transparency" in r:
        _print_transparency(r["transparency"])
    if "map" in r:
        p(f"  map: {' x '.join(r['map']['axes'])}, {r['map']['points']} points -> "
          f"{r['map']['plot']}")

