"""What a trace says happened: `bilateral inspect`'s summary, computed in one streamed pass.

Everything here is recomputed from the samples in the file, never copied from the summary the
writer stored, so a trace cut off by a crash (no stored summary) is explained as fully as a
clean one, and a stored summary can be checked against the samples.  Memory is bounded by the
batch size: an hour at 1 kHz streams through the same few megabytes as a 30 s run.

Which signals are judged: a simulated trace carries the plant's truth (``q``, ``v``,
``f_ext``); a trace from hardware has NaN there, and the measured ones (``q_meas``, ``v_est``,
``f_meas``) are used instead.  The summary says which.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np
import yaml

from .. import record, trace
from ..errors import ConfigError
from ..rt import faults
from . import summary

BATCH_ROWS = 16384            # rows per analysis batch: amortises numpy call overhead
LATE_NS = 500_000             # the "late period" threshold the issue asks to count
HIST_LIMIT_US = 1_000_000     # latency histogram range, 1 us bins; later wake-ups overflow
CONTACT_FORCE_FLOOR = 6.0     # no wall configured: contact = |f_e| above six noise sigmas

TRUTH = {"q": "q", "v": "v", "f": "f_ext"}
MEASURED = {"q": "q_meas", "v": "v_est", "f": "f_meas"}


# --------------------------------------------------------------------------------- batching


def batched(blocks: Iterable[np.ndarray], rows: int = BATCH_ROWS) -> Iterator[np.ndarray]:
    """Chunk-sized blocks regrouped into batches of about ``rows`` rows."""
    parts, n = [], 0
    for b in blocks:
        if not len(b):
            continue
        parts.append(b)
        n += len(b)
        if n >= rows:
            yield parts[0] if len(parts) == 1 else np.concatenate(parts)
            parts, n = [], 0
    if parts:
        yield parts[0] if len(parts) == 1 else np.concatenate(parts)


# ---------------------------------------------------------------------------- accumulators


class _Histogram:
    """Non-negative integer nanosecond values in 1 us bins, with the exact max kept apart."""

    def __init__(self):
        self.counts = np.zeros(HIST_LIMIT_US + 1, np.int64)
        self.max_ns = None
        self.n = 0
        self.negative = 0

    def update(self, ns: np.ndarray) -> None:
        ns = ns[np.isfinite(ns)]
        if not len(ns):
            return
        self.negative += int((ns < 0).sum())
        us = np.clip(ns // 1000, 0, HIST_LIMIT_US).astype(np.int64)
        # only as long as this batch's largest value: a full-range count would cost 8 MB a call
        b = np.bincount(us)
        self.counts[: len(b)] += b
        m = float(ns.max())
        self.max_ns = m if self.max_ns is None else max(self.max_ns, m)
        self.n += len(ns)

    def percentile_us(self, p: float) -> float | None:
        if not self.n:
            return None
        c = np.cumsum(self.counts)
        return float(np.searchsorted(c, math.ceil(self.n * p / 100.0)))

    def nonzero(self) -> dict[str, int]:
        nz = np.flatnonzero(self.counts)
        return {str(int(i)): int(self.counts[i]) for i in nz}


class _Energy:
    """Work done on the plants, per source, streamed.

    The command is held over each period (zero-order hold), so the controller's work in
    period k is exactly u[k] (q[k+1] - q[k]): no quadrature error.  External forces vary
    within the period, so theirs is the trapezoid rule.
    """

    def __init__(self):
        self.last: tuple | None = None   # (u, q, f_ext, t) of the previous period
        self.controller = 0.0
        self.operator = 0.0
        self.environment = 0.0
        self.peak, self.peak_t = 0.0, 0.0
        # (t, cumulative) every CHECKPOINT periods: enough to read the final tenth's growth
        # of any run without keeping a value per period
        self.checkpoints: list[np.ndarray] = []   # (2, n) blocks of t and cumulative
        self.rows = 0

    def update(self, t, u, q, f, is_master) -> None:
        # u, q, f: (n, columns); is_master marks which columns are the master's
        if self.last is not None:
            u = np.vstack([self.last[0], u])
            q = np.vstack([self.last[1], q])
            f = np.vstack([self.last[2], f])
            t = np.concatenate([[self.last[3]], t])
        dq = np.diff(q, axis=0)
        w_ctrl = (u[:-1] * dq).sum(axis=1)
        w_ext = 0.5 * (f[:-1] + f[1:]) * dq
        good = np.isfinite(w_ctrl)
        cum = self.controller + np.cumsum(np.where(good, w_ctrl, 0.0))
        if len(cum):
            i = int(np.argmax(cum))
            if cum[i] > self.peak:
                self.peak, self.peak_t = float(cum[i]), float(t[i + 1])
            self.controller = float(cum[-1])
        w_ext = np.where(np.isfinite(w_ext), w_ext, 0.0)
        self.operator += float(w_ext[:, is_master].sum())
        self.environment += float(w_ext[:, ~is_master].sum())
        if len(cum):
            first = (-self.rows) % self.CHECKPOINT
            tc = t[1:]
            self.checkpoints.append(np.stack([tc[first::self.CHECKPOINT],
                                              cum[first::self.CHECKPOINT]]))
            self.rows += len(cum)
        self.last = (u[-1:], q[-1:], f[-1:], float(t[-1]))

    CHECKPOINT = 64

    def result(self, t_start: float, t_end: float) -> dict:
        # net work over the final tenth of the run: a passive loop has stopped injecting
        t_tail = t_end - 0.1 * (t_end - t_start)
        cp = np.concatenate(self.checkpoints, axis=1) if self.checkpoints else np.zeros((2, 0))
        before = cp[1][cp[0] <= t_tail]
        base = float(before[-1]) if len(before) else 0.0
        return {"controller_net": self.controller, "controller_peak": self.peak,
                "controller_peak_t": self.peak_t, "operator": self.operator,
                "environment": self.environment,
                "controller_final_tenth": self.controller - base}


# ------------------------------------------------------------------------------ the summary


@dataclass
class Context:
    """What the trace's metadata says about the run, with the defaults for what it lacks."""

    path: str
    n_joints: int
    cfg: object | None               # bilateral.config.Config, or None if unreadable
    config_error: str | None
    config_name: str
    config_hash: str
    run: dict[str, str]
    startup: dict[str, str]
    stored_summary: dict | None
    complete: bool
    raw_config: dict = field(default_factory=dict)


class TraceSummary:
    """Feed row batches with :meth:`update`, then :meth:`result` gives the report dict."""

    def __init__(self, ctx: Context, first_rows: np.ndarray):
        self.ctx = ctx
        n = self.n = ctx.n_joints
        cfg = ctx.cfg
        # a sim trace has the plant's truth; hardware has NaN there
        q0 = first_rows[:, record.index("q", "master", 0, n)]
        self.truth = bool(np.isfinite(q0).any())
        self.sig = TRUTH if self.truth else MEASURED
        if cfg is not None:
            self.period = cfg.period
            c = cfg.controller
            self.alpha, self.d1, self.d2 = c.alpha, c.delay.forward, c.delay.backward
            wall = cfg.environment.wall.position if cfg.environment.wall else None
            fs = cfg.sensors.force
            # the sensor's noise is in N; f_meas is N times the sensitivity (plant.c)
            noise = fs.noise_std * fs.sensitivity if fs is not None else 0.0
            # a one-count dither of its ADC is no contact either
            adc = summary.FORCE_STEP_N * fs.sensitivity if fs is not None else 0.0
        else:
            # the config does not validate (e.g. a trace from another version): take what
            # the raw YAML still says, and fall back to the samples for the period
            raw = ctx.raw_config
            t = first_rows[:, record.index("t")]
            self.period = _positive(raw.get("period")) or (
                float(np.median(np.diff(t))) if len(t) > 1 else 1.0)
            self.alpha = _positive(_dig(raw, "controller", "alpha")) or 1.0
            self.d1 = _count(_dig(raw, "controller", "delay", "forward"))
            self.d2 = _count(_dig(raw, "controller", "delay", "backward"))
            wall = _number(_dig(raw, "environment", "wall", "position"))
            noise = adc = 0.0
        # judged on what the trace has, whatever the driver said
        self.verdict = (summary.for_config(cfg, measured=not self.truth) if cfg is not None
                        else summary.RunSummary(n_joints=n, period=self.period,
                                                measured=not self.truth))
        self.pos_slave = [summary.DelayedError(self.d1, self.alpha) for _ in range(n)]
        self.pos_master = [summary.DelayedError(self.d2, 1.0 / self.alpha) for _ in range(n)]
        # at rest f_e = -alpha f_h; the master feels the slave's force d2 periods late
        self.force = [summary.DelayedError(self.d2, 1.0 / self.alpha) for _ in range(n)]
        self.force_contact = [summary.DelayedError(self.d2, 1.0 / self.alpha) for _ in range(n)]
        self.contacts = [summary.Contacts(wall, self.period,
                                          max(CONTACT_FORCE_FLOOR * noise, adc, 1e-9))
                         for _ in range(n)]
        self.energy = _Energy()
        self.latency = _Histogram()
        self.compute = _Histogram()
        self.faults = self.verdict.fault_log = summary.Faults(n)   # one log for both
        self.rows = 0
        self.first: np.ndarray | None = None
        self.last: np.ndarray | None = None
        self.absent = 0          # periods whose k is missing from the trace
        self.gaps: list[tuple[int, int]] = []   # (first missing k, count), the first few
        self.n_gaps = 0
        self.missed = 0          # deadlines the loop skipped (t jumps beyond the k step)
        self.late = 0
        self.backwards = 0       # k not increasing: a trace joined from two runs
        self.realtime_data = False   # any wake latency or compute time recorded
        self.states: dict[int, int] = {}

    def _c(self, f, side=None, j=0):
        return record.index(f, side, j, self.n)

    def update(self, rows: np.ndarray) -> None:
        if not len(rows):
            return
        c = self._c
        k = rows[:, c("k")]
        t = rows[:, c("t")]
        self._timing(rows, k, t)
        q, v, f = self.sig["q"], self.sig["v"], self.sig["f"]
        for j in range(self.n):
            qm, qs = rows[:, c(q, "master", j)], rows[:, c(q, "slave", j)]
            fm, fs = rows[:, c(f, "master", j)], rows[:, c(f, "slave", j)]
            self.pos_slave[j].update(qm, qs, t, k)
            self.pos_master[j].update(qs, qm, t, k)
            # e_f = f_h[k] + f_e[k - d2] / alpha, written as gain * x[k - d] - y[k]
            self.force[j].update(fs, -fm, t, k)
            wall_mask = (qs > self.contacts[j].wall if self.contacts[j].wall is not None
                         else np.abs(fs) > self.contacts[j].floor)
            self.force_contact[j].update(fs, -fm, t, k, wall_mask)
            self.contacts[j].update(t, k, qs, rows[:, c(v, "slave", j)], fs)
        cols_u = [c("applied", s, j) for s in record.SIDES for j in range(self.n)]
        cols_q = [c(q, s, j) for s in record.SIDES for j in range(self.n)]
        cols_f = [c(f, s, j) for s in record.SIDES for j in range(self.n)]
        is_master = np.array([s == "master" for s in record.SIDES for _ in range(self.n)])
        self.energy.update(t, rows[:, cols_u], rows[:, cols_q], rows[:, cols_f], is_master)
        self.verdict.update(rows)
        if self.first is None:
            self.first = rows[0].copy()
        self.last = rows[-1].copy()
        self.rows += len(rows)

    def _timing(self, rows, k, t) -> None:
        c = self._c
        if self.last is not None:
            k = np.concatenate([[self.last[c("k")]], k])
            t = np.concatenate([[self.last[c("t")]], t])
        elif k[0] > 0:
            # the loop starts every run at k = 0: a later first k means the start is lost
            self.absent += int(k[0])
            self.n_gaps += 1
            self.gaps.append((0, int(k[0])))
        dk = np.diff(k)
        self.backwards += int((dk <= 0).sum())
        gap = np.flatnonzero(dk > 1)
        if len(gap):
            self.absent += int((dk[gap] - 1).sum())
            self.n_gaps += len(gap)
            for i in gap[: max(0, 20 - len(self.gaps))]:
                self.gaps.append((int(k[i] + 1), int(dk[i] - 1)))
        steps = np.rint(np.diff(t) / self.period)
        self.missed += int(np.clip(steps - dk, 0, None)[dk > 0].sum())
        lat = rows[:, c("wake_latency_ns")]
        if not self.realtime_data:
            self.realtime_data = bool(np.any(lat != 0) or np.any(rows[:, c("compute_ns")] != 0))
        self.latency.update(lat)
        self.late += int((lat > LATE_NS).sum())
        self.compute.update(rows[:, c("compute_ns")])
        for s, cnt in zip(*np.unique(rows[:, c("state")], return_counts=True), strict=True):
            self.states[int(s)] = self.states.get(int(s), 0) + int(cnt)

    # -- the report

    def result(self, events: list[dict], problems=()) -> dict:
        ctx, c = self.ctx, self._c
        first, last = self.first, self.last
        T = self.period
        duration = (float(last[c("t")] - first[c("t")]) + T) if last is not None else 0.0
        mode = ctx.run.get("mode") or ("real-time" if self.realtime_data else "unknown")
        realtime = mode == "real-time" or (mode == "unknown" and self.realtime_data)
        lat = self.latency
        timing = {
            "clock": "monotonic (real time)" if realtime else "virtual (lock-step)",
            "periods_absent": self.absent,
            "gaps": [{"first_k": a, "periods": b} for a, b in self.gaps],
            "gap_count": self.n_gaps,
            "periods_missed": self.missed,
            "k_out_of_order": self.backwards,
            "overruns": int(last[c("overruns")]) if last is not None else 0,
            "ring_drops": _dig(ctx.stored_summary, "loop", "ring_drops"),
            "wake_latency_us": None,
            "late_over_500us": self.late,
            "compute_us": None,
            "latency_histogram_us": lat.nonzero() if realtime else {},
        }
        if realtime and lat.n:
            timing["wake_latency_us"] = {
                "p50": lat.percentile_us(50), "p99": lat.percentile_us(99),
                "p99_9": lat.percentile_us(99.9), "max": lat.max_ns / 1e3}
            cp = self.compute
            timing["compute_us"] = {"p50": cp.percentile_us(50), "p99": cp.percentile_us(99),
                                    "max": cp.max_ns / 1e3}
        run = {
            "path": ctx.path,
            "complete": ctx.complete,
            "mode": mode,
            "driver": ctx.run.get("driver") or (ctx.cfg.driver if ctx.cfg else "unknown"),
            "scheduler": (ctx.startup.get("scheduler") or ctx.run.get("scheduler")
                          or _startup_from_events(events) or "unknown"),
            "config_name": ctx.config_name,
            "config_hash": ctx.config_hash,
            "config_error": ctx.config_error,
            "joints": self.n,
            "period": T,
            "period_measured": (float(last[c("t")] - first[c("t")])
                                / float(last[c("k")] - first[c("k")])
                                if last is not None and last[c("k")] > first[c("k")] else None),
            "periods": self.rows,
            "first_k": int(first[c("k")]) if first is not None else None,
            "last_k": int(last[c("k")]) if last is not None else None,
            "duration": duration,
            "signals": "plant truth (simulation)" if self.truth else "measured (sensors)",
            "states": {faults.STATES.get(s, str(s)): n for s, n in sorted(self.states.items())},
        }
        v = self.verdict.result()
        out = {
            "run": run,
            "timing": timing,
            "events": [{"t": e["t"], "level": e["level"], "message": e["message"]}
                       for e in events],
            "faults": self.faults.result(),
            "transparency": {
                "alpha": self.alpha, "forward_delay": self.d1, "backward_delay": self.d2,
                "position_slave": [p.result() for p in self.pos_slave],
                "position_master": [p.result() for p in self.pos_master],
                "force": [p.result() for p in self.force],
                "force_in_contact": [p.result() for p in self.force_contact],
            },
            "contacts": [cc.result() for cc in self.contacts],
            "energy": self.energy.result(float(first[c("t")]), float(last[c("t")])),
            "verdict": {"verdict": v["verdict"], "reason": v["reason"],
                        "detail": v["verdict_detail"]},
            "integrity": {"problems": [_problem_dict(p) for p in problems]},
        }
        if ctx.cfg is None and not v["reason"].startswith(("the state became", "a position")):
            # without the config the settling and growth tests have no thresholds to trust
            out["verdict"] = {"verdict": "inconclusive", "reason": (
                f"the trace's config is not usable, so only a non-finite or unbounded state "
                f"could be judged; neither happened (the samples alone say: {v['verdict']}, "
                f"{v['reason']})"), "detail": v["verdict_detail"]}
        word = int(last[c("fault")])
        if word:
            since = next((f.t for f in self.faults.faults if f.cleared_t is None), None)
            out["verdict"]["loop"] = (f"the loop ended in fault (safe state, zero command): "
                                      f"{faults.describe(word)}"
                                      + (f", since t = {since:.3f} s" if since is not None else ""))
        elif self.faults.faults:
            out["verdict"]["loop"] = (f"{len(self.faults.faults)} fault(s), all cleared by reset; "
                                      "the loop ended without a fault")
        stored = (ctx.stored_summary or {}).get("verdict")
        out["verdict"]["stored"] = stored
        return out


def _dig(d, *keys):
    for key in keys:
        if not isinstance(d, dict) or key not in d:
            return None
        d = d[key]
    return d


def _number(x) -> float | None:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(
        x) else None


def _positive(x) -> float | None:
    x = _number(x)
    return x if x is not None and x > 0 else None


def _count(x) -> int:
    x = _number(x)
    return int(x) if x is not None and x >= 0 and x == int(x) else 0


def _startup_from_events(events) -> str | None:
    # a trace cut off before its summary still has the start-up event
    for e in events:
        m = e.get("message", "")
        if m.startswith("start-up:") and "scheduler:" in m:
            return m.split("scheduler:", 1)[1].split(";", 1)[0].strip()
    return None


def _problem_dict(p) -> dict:
    if isinstance(p, dict):
        return p
    return {"offset": getattr(p, "offset", None), "length": getattr(p, "length", None),
            "what": getattr(p, "what", str(p))}


# ------------------------------------------------------------------------------ entry point


def _context(scan, path: str) -> Context:
    cfg, err, raw = None, None, {}
    text = scan.config.get("yaml", "")
    if text:
        from .. import config as config_mod

        try:
            # the same bounds as a config file: a trace is input like any other
            cfg = config_mod.load_text(text, f"{path}:config")
        except ConfigError as e:
            err = str(e).splitlines()[0]
        if cfg is None:
            # for the lenient reading of alpha, delays and the wall; a hostile document is
            # refused by size above, and aliases are shared (not expanded) by safe_load
            try:
                raw = yaml.safe_load(text) if len(text) <= config_mod.MAX_BYTES else {}
            except (yaml.YAMLError, RecursionError, ValueError):
                raw = {}
            raw = raw if isinstance(raw, dict) else {}
    else:
        err = "the trace has no config metadata"
    startup = dict(scan.metadata.get("startup", {}))
    stored = scan.summary
    if not startup and isinstance(_dig(stored, "startup"), dict):
        startup = {k: str(v) for k, v in stored["startup"].items()}
    return Context(path=path, n_joints=scan.n_joints, cfg=cfg, config_error=err,
                   config_name=scan.config.get("name", ""),
                   config_hash=scan.config.get("hash", ""),
                   run=dict(scan.metadata.get("run", {})), startup=startup,
                   stored_summary=stored, complete=scan.complete, raw_config=raw)




def inspect_trace(path, makers: Iterable[Callable] = ()) -> tuple[dict, TraceSummary, list]:
    """Summarise the trace at ``path`` in one pass.

    Returns the report dict, the accumulator (the plots want its histogram) and the sinks:
    each of ``makers`` is called as ``maker(n_joints, measured)`` at the first batch, and what
    it returns (``update(rows)``, optionally ``close()``: the plot envelope, the CSV export)
    sees the same batches, so every output costs one read of the file.
    """
    path = str(path)
    scan = trace.TraceScan(path)
    acc = ctx = None
    sinks: list = []
    try:
        for rows in batched(scan.blocks()):
            if acc is None:
                # metadata and channels precede the first chunk in every TraceWriter file
                ctx = _context(scan, path)
                acc = TraceSummary(ctx, rows)
                sinks = [m(ctx.n_joints, not acc.truth) for m in makers]
            acc.update(rows)
            for s in sinks:
                s.update(rows)
    finally:
        for s in sinks:
            if hasattr(s, "close"):
                s.close()
    if scan.n_joints is None:
        raise ValueError(f"{path}: no bilateral/JointSample channel in this file")
    if acc is None:
        raise ValueError(f"{path}: the trace holds no complete period")
    # the summary metadata comes after the last chunk: refresh what only it can say
    ctx.stored_summary, ctx.complete = scan.summary, scan.complete
    if not ctx.startup and isinstance(_dig(scan.summary, "startup"), dict):
        ctx.startup = {k: str(v) for k, v in scan.summary["startup"].items()}
    return acc.result(scan.events, getattr(scan, "problems", ())), acc, sinks
# ----------------------------------------------------------------------------------- export


class CsvExport:
    """One CSV row per period with every record field, streamed as the batches pass.

    Floats are written as Python's shortest round-trip repr, so reading the CSV back gives
    the trace's values bit for bit; integer fields are written as integers, NaN as ``nan``.
    """

    INTEGER = frozenset({"k", "wake_latency_ns", "compute_ns", "overruns", "fault", "state",
                         "enc_reg"})

    def __init__(self, out, n_joints: int):
        self.file = open(out, "w", newline="")  # noqa: SIM115 - close() closes it
        names = record.column_names(n_joints)
        self.int_cols = [i for i, n in enumerate(names)
                         if n.split("[")[0].split(".")[-1] in self.INTEGER]
        self.file.write(",".join(names) + "\n")

    def update(self, rows: np.ndarray) -> None:
        vals = rows.tolist()
        ints = self.int_cols
        lines = []
        for r in vals:
            for i in ints:
                x = r[i]
                if x == x and abs(x) != math.inf:
                    r[i] = int(x)
            lines.append(",".join(map(repr, r)))
        lines.append("")
        self.file.write("\n".join(lines))

    def close(self) -> None:
        self.file.close()


# ------------------------------------------------------------------------------- the text


def _num(x, fmt=".4g", none="n/a") -> str:
    return none if x is None else format(x, fmt)


def _t(x) -> str:
    return "?" if x is None else f"{x:.3f} s"


def format_report(r: dict, max_events: int = 30) -> list[str]:
    """The report as the lines `bilateral inspect` prints."""
    run, tm, tr = r["run"], r["timing"], r["transparency"]
    out = []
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
    for j, (ps, pm_, fo, fc) in enumerate(zip(tr["position_slave"], tr["position_master"],
                                              tr["force"], tr["force_in_contact"],
                                              strict=True)):
        jn = f" joint {j}" if len(tr["position_slave"]) > 1 else ""
        p(f"  tracking{jn}  slave  {a:g} q_m[k-{d1}] - q_s[k]: RMS {_num(ps['rms'])} rad, "
          f"max {_num(ps['max'])} rad at {_t(ps['max_t'])}")
        p(f"            master q_m[k] - q_s[k-{d2}]/{a:g}: RMS {_num(pm_['rms'])} rad, "
          f"max {_num(pm_['max'])} rad at {_t(pm_['max_t'])}")
        p(f"  force{jn}     f_h[k] + f_e[k-{d2}]/{a:g}: RMS {_num(fo['rms'])}, max "
          f"{_num(fo['max'])} at {_t(fo['max_t'])}; in contact RMS {_num(fc['rms'])}, max "
          f"{_num(fc['max'])}")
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
