"""The trace report as the lines `bilateral inspect` prints (format_report)."""

from __future__ import annotations

from .transparency import format_lines as format_impedance


def _num(x, fmt=".4g", none="n/a") -> str:
    return none if x is None else format(x, fmt)


def _t(x) -> str:
    return "?" if x is None else f"{x:.3f} s"


def format_report(r: dict, max_events: int = 30) -> list[str]:
    """The report as the lines `bilateral inspect` prints."""
    run, tm, tr = r["run"], r["timing"], r["transparency"]
    out: list[str] = []
    p = out.append
    p(f"{run['path']}: {run['config_name'] or '(no config name)'} {run['config_hash']}, "
      f"{run['mode']}, driver {run['driver']}"
      + ("" if run["complete"] else "  [INCOMPLETE: the writer never closed this file]"))
    pm = run["period_measured"]
    p(f"  run       {run['periods']} periods of {run['period'] * 1e3:g} ms "
      f"({run['duration']:.6g} s, k {run['first_k']}..{run['last_k']})"
      + (f", measured period {pm * 1e3:.6g} ms" if pm is not None
         and abs(pm - run["period"]) > 1e-9 * run["period"] else ""))
    p(f"            scheduler {run['scheduler']}; judged on {run['signals']}")
    if run["config_error"]:
        tr_ = r["transparency"]
        wall = r["contacts"][0]["wall"] if r["contacts"] else None
        p(f"            config not usable ({run['config_error']}); read leniently: alpha "
          f"{tr_['alpha']:g}, delays {tr_['forward_delay']}/{tr_['backward_delay']}, "
          + (f"wall at {wall:g} rad" if wall is not None else "no wall"))
    p(f"  timing    clock {tm['clock']}: {tm['periods_missed']} periods missed, "
      f"{tm['overruns']} overruns, {tm['periods_absent']} periods absent from the trace"
      + (f" in {tm['gap_count']} gaps" if tm["gap_count"] else "")
      + (f", {tm['ring_drops']} ring drops" if tm["ring_drops"] is not None else ""))
    lat = tm["wake_latency_us"]
    if lat:
        p(f"            wake latency p50 {lat['p50']:.0f} us, p99 {lat['p99']:.0f} us, "
          f"p99.9 {lat['p99_9']:.0f} us, max {lat['max']:.0f} us; "
          f"{tm['late_over_500us']} periods over 500 us late")
        cp = tm["compute_us"]
        p(f"            compute p50 {cp['p50']:.0f} us, p99 {cp['p99']:.0f} us, "
          f"max {cp['max']:.0f} us")
    else:
        p("            no wake latency: the loop ran lock-step on a virtual clock")
    if tm["k_out_of_order"]:
        p(f"            WARNING: {tm['k_out_of_order']} periods with k not after the one before "
          "(a trace joined from two runs?)")
    for g in tm["gaps"][:5]:
        p(f"            gap: {g['periods']} periods absent from k = {g['first_k']}")
    if r["faults"]:
        for f in r["faults"]:
            z = f["periods_to_zero_command"]
            p(f"  fault     t = {f['t']:.3f} s (k {f['k']}): 0x{f['word']:x} {f['names']}; "
              + (f"zero command {z} periods later" if z is not None else
                 "COMMAND NEVER REACHED ZERO in the trace")
              + (f"; cleared at {f['cleared_t']:.3f} s" if f["cleared_t"] is not None else ""))
    else:
        p("  faults    none")
    ev = r["events"]
    if ev:
        p(f"  events    {len(ev)}:")
        for e in ev[:max_events]:
            p(f"            {e['t']:9.3f} s  {e['level']:<7} {e['message']}")
        if len(ev) > max_events:
            p(f"            ... {len(ev) - max_events} more (--json lists all)")
    a, d1, d2 = tr["alpha"], tr["forward_delay"], tr["backward_delay"]
    ident = r.get("identification")
    if ident:
        # one drive excited, nothing coupled: tracking, force and impedance have no meaning
        p(f"  identify  {ident['side']} joint {ident['joint']} excited alone: "
          f"{ident['excitation']} of {ident['amplitude']:g} V over {ident['f_lo']:g}-"
          f"{ident['f_hi']:g} Hz; nothing is coupled, so no tracking, force or impedance; "
          f"`bilateral identify TRACE` fits the plant")
    for j, (ps, pm_, fo, fc) in enumerate(zip(tr["position_slave"], tr["position_master"],
                                              tr["force"], tr["force_in_contact"],
                                              strict=True)):
        if ident:
            break
        jn = f" joint {j}" if len(tr["position_slave"]) > 1 else ""
        p(f"  tracking{jn}  slave  {a:g} q_m[k-{d1}] - q_s[k]: RMS {_num(ps['rms'])} rad, "
          f"max {_num(ps['max'])} rad at {_t(ps['max_t'])}")
        p(f"            master q_m[k] - q_s[k-{d2}]/{a:g}: RMS {_num(pm_['rms'])} rad, "
          f"max {_num(pm_['max'])} rad at {_t(pm_['max_t'])}")
        p(f"  force{jn}     f_h[k] + f_e[k-{d2}]/{a:g}: RMS {_num(fo['rms'])}, max "
          f"{_num(fo['max'])} at {_t(fo['max_t'])}; in contact RMS {_num(fc['rms'])}, max "
          f"{_num(fc['max'])}")
    if tr.get("impedance") is not None and not ident:
        out.extend(format_impedance(tr["impedance"]))
    for j, c in enumerate(r["contacts"]):
        jn = f" joint {j}" if len(r["contacts"]) > 1 else ""
        where = (f"wall at {c['wall']:g} rad" if c["wall"] is not None
                 else f"|f_e| > {c['force_threshold']:.3g}")
        p(f"  contact{jn}   {where}: {len(c['impacts'])} impacts ({c['contacts']} contacts with "
          f"rebounds), {c['time_in_contact']:.3g} s in contact, peak force {c['peak_force']:.4g}")
        for i in c["impacts"][:10]:
            p(f"            t = {i['t']:.3f} s: speed {i['speed']:.3g} rad/s, peak force "
              f"{i['peak_force']:.4g}, {i['time_in_contact']:.3g} s in contact")
        if len(c["impacts"]) > 10:
            p(f"            ... {len(c['impacts']) - 10} more")
    en = r["energy"]
    p(f"  energy    controller injected {en['controller_net']:+.4g} net (peak "
      f"{en['controller_peak']:+.4g} at {en['controller_peak_t']:.3f} s, "
      f"{en['controller_final_tenth']:+.3g} over the final tenth); operator "
      f"{en['operator']:+.4g}, environment {en['environment']:+.4g} (input units x rad)")
    for name, nw in r.get("network", {}).items():
        if nw.get("periods") and (nw["max"] > 0 or nw["lost"] > 0):
            p(f"  network   {name}: delay p50 {nw['p50']}, p95 {nw['p95']}, p99 {nw['p99']}, "
              f"max {nw['max']} samples (mean {nw['mean_s'] * 1e3:.3g} ms); lost {nw['lost']} "
              f"({100 * nw['lost_fraction']:.2f} %), longest run {nw['longest_loss_run']}")
    v = r["verdict"]
    p(f"  verdict   {v['verdict'].upper()}: {v['reason']}")
    if v.get("loop"):
        p(f"            {v['loop']}")
    if v.get("stored") and v["stored"] != v["verdict"]:
        p(f"            (the summary stored by the writer says {v['stored']})")
    probs = r["integrity"]["problems"]
    if probs:
        p(f"  DAMAGED   {len(probs)} problem(s) reading the file (--check for the details):")
        for pr in probs[:5]:
            p(f"            {pr['what']}")
    return out
