"""The summary of a trace: what its metadata says about the run (``Context``, read by
``context``) and what its samples say (``TraceSummary``, fed batch by batch).

Everything is recomputed from the samples in the file, never copied from the summary the
writer stored, so a trace cut off by a crash (no stored summary) is explained as fully as a
clean one, and a stored summary can be checked against the samples.

Which signals are judged: a simulated trace carries the plant's truth (``q``, ``v``,
``f_ext``); a trace from hardware has NaN there, and the measured ones (``q_meas``, ``v_est``,
``f_meas``) are used instead.  The summary says which.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml

from .. import record
from ..errors import ConfigError
from ..rt import faults
from . import summary
from .accumulators import Contacts, DelayedError, Energy, Faults, Histogram, Network
from .transparency import ImpedanceEstimate

if TYPE_CHECKING:
    from ..config import Config

LATE_NS = 500_000             # the "late period" threshold the issue asks to count
CONTACT_FORCE_FLOOR = 6.0     # no wall configured: contact = |f_e| above six noise sigmas

TRUTH = {"q": "q", "v": "v", "f": "f_ext"}
MEASURED = {"q": "q_meas", "v": "v_est", "f": "f_meas"}


@dataclass
class Context:
    """What the trace's metadata says about the run, with the defaults for what it lacks."""

    path: str
    n_joints: int
    cfg: Config | None               # None if unreadable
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
            self.alpha = _positive(dig(raw, "controller", "alpha")) or 1.0
            self.d1 = _count(dig(raw, "controller", "delay", "forward"))
            self.d2 = _count(dig(raw, "controller", "delay", "backward"))
            wall = _number(dig(raw, "environment", "wall", "position"))
            noise = adc = 0.0
        # judged on what the trace has, whatever the driver said
        self.verdict = (summary.for_config(cfg, measured=not self.truth) if cfg is not None
                        else summary.RunSummary(n_joints=n, period=self.period,
                                                measured=not self.truth))
        self.pos_slave = [DelayedError(self.d1, self.alpha) for _ in range(n)]
        self.pos_master = [DelayedError(self.d2, 1.0 / self.alpha) for _ in range(n)]
        # at rest f_e = -alpha f_h; the master feels the slave's force d2 periods late
        self.force = [DelayedError(self.d2, 1.0 / self.alpha) for _ in range(n)]
        self.force_contact = [DelayedError(self.d2, 1.0 / self.alpha) for _ in range(n)]
        self.contacts = [Contacts(wall, self.period,
                                          max(CONTACT_FORCE_FLOOR * noise, adc, 1e-9))
                         for _ in range(n)]
        self.energy = Energy()
        self.network = (Network(0), Network(1))     # forward, backward
        self.impedance = ImpedanceEstimate(cfg, n, self.truth, self.verdict.decay_time)
        self.latency = Histogram()
        self.compute = Histogram()
        self.faults = self.verdict.fault_log = Faults(n)   # one log for both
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
        self.impedance.update(rows)
        for net, f in zip(self.network, ("delay_forward", "delay_backward"), strict=True):
            net.update(rows[:, c(f)], rows[:, c("lost")])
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
        if first is None or last is None:
            raise ValueError("no rows: a trace summary needs at least one update()")
        T = self.period
        duration = (float(last[c("t")] - first[c("t")]) + T) if last is not None else 0.0
        mode = ctx.run.get("mode") or ("real-time" if self.realtime_data else "unknown")
        realtime = mode == "real-time" or (mode == "unknown" and self.realtime_data)
        lat = self.latency
        timing: dict[str, Any] = {
            "clock": "monotonic (real time)" if realtime else "virtual (lock-step)",
            "periods_absent": self.absent,
            "gaps": [{"first_k": a, "periods": b} for a, b in self.gaps],
            "gap_count": self.n_gaps,
            "periods_missed": self.missed,
            "k_out_of_order": self.backwards,
            "overruns": int(last[c("overruns")]) if last is not None else 0,
            "ring_drops": dig(ctx.stored_summary, "loop", "ring_drops"),
            "wake_latency_us": None,
            "late_over_500us": self.late,
            "compute_us": None,
            "latency_histogram_us": lat.nonzero() if realtime else {},
        }
        if realtime and lat.n:
            timing["wake_latency_us"] = {
                "p50": lat.percentile_us(50), "p99": lat.percentile_us(99),
                "p99_9": lat.percentile_us(99.9), "max": lat.max_us()}
            cp = self.compute
            timing["compute_us"] = {"p50": cp.percentile_us(50), "p99": cp.percentile_us(99),
                                    "max": cp.max_us()}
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
        out: dict[str, Any] = {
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
                "impedance": self.impedance.result(),
            },
            "contacts": [cc.result() for cc in self.contacts],
            "energy": self.energy.result(float(first[c("t")]), float(last[c("t")])),
            "network": {"forward": self.network[0].result(self.period),
                        "backward": self.network[1].result(self.period)},
            "verdict": {"verdict": v["verdict"], "reason": v["reason"],
                        "detail": v["verdict_detail"]},
            "integrity": {"problems": [_problem_dict(p) for p in problems]},
            "identification": _identification(ctx.cfg),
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


def dig(d, *keys):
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



def context(scan, path: str) -> Context:
    cfg: Config | None = None
    err: str | None = None
    raw: dict = {}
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
    if not startup and isinstance(dig(stored, "startup"), dict):
        startup = {k: str(v) for k, v in stored["startup"].items()}
    return Context(path=path, n_joints=scan.n_joints, cfg=cfg, config_error=err,
                   config_name=scan.config.get("name", ""),
                   config_hash=scan.config.get("hash", ""),
                   run=dict(scan.metadata.get("run", {})), startup=startup,
                   stored_summary=stored, complete=scan.complete, raw_config=raw)


def _identification(cfg) -> dict | None:
    """What an identification run excited (its config's identify section), None otherwise."""
    ident = getattr(cfg, "identify", None) if cfg is not None else None
    if ident is None:
        return None
    e = ident.excitation
    return {"side": ident.side, "joint": ident.joint, "excitation": e.type,
            "amplitude": e.amplitude, "f_lo": e.f_lo, "f_hi": e.f_hi}
