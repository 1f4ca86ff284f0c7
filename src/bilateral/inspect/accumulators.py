"""The streamed pieces both summaries are built of: each takes row batches as they pass and
keeps constant memory in the run length.

* ``DelayedError``  e[k] = gain * x[k - d] - y[k]: tracking and force errors
* ``Contacts``      wall impacts of the slave (``Impact``), rebounds folded in
* ``Faults``        every fault onset in the fault word (``Fault``) and when it cleared
* ``Histogram``     wake latency and compute time in 1 us bins
* ``Energy``        the work each source did on the plants

The run's own summary (summary.RunSummary) uses the first three; the summary of a trace
(trace_summary.TraceSummary) all five.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import record
from ..config.schema import MAX_CHANNEL_AGE
from ..rt import faults

REBOUND_S = 0.5               # contact re-entries within this of leaving count as one impact
HIST_LIMIT_US = 1_000_000     # latency histogram range, 1 us bins; later wake-ups overflow


class DelayedError:
    """e[k] = gain * x[k - d] - y[k], streamed: RMS, max and where the max is.

    The history is primed with the first sample, as the loop primes its delay lines, so the
    error at start-up is what the controller actually saw.
    """

    def __init__(self, d: int, gain: float):
        self.d, self.gain = int(d), float(gain)
        self.hist: np.ndarray | None = None
        self.sumsq, self.n = 0.0, 0
        self.max = 0.0
        self.max_t: float | None = None
        self.max_k: int | None = None

    def update(self, x: np.ndarray, y: np.ndarray, t: np.ndarray, k: np.ndarray,
               mask: np.ndarray | None = None) -> None:
        if self.hist is None:
            self.hist = np.full(self.d, x[0])
        xs = np.concatenate([self.hist, x])
        e = self.gain * xs[: len(x)] - y
        self.hist = xs[len(xs) - self.d:] if self.d else xs[:0]
        good = np.isfinite(e) if mask is None else np.isfinite(e) & mask
        if not good.any():
            return
        eg = np.where(good, e, 0.0)
        self.sumsq += float(np.dot(eg, eg))
        self.n += int(good.sum())
        i = int(np.argmax(np.abs(eg)))
        if abs(eg[i]) > self.max:
            self.max, self.max_t, self.max_k = float(abs(eg[i])), float(t[i]), int(k[i])

    def result(self) -> dict:
        return {"rms": math.sqrt(self.sumsq / self.n) if self.n else None,
                "max": self.max if self.n else None, "max_t": self.max_t, "max_k": self.max_k,
                "samples": self.n}


@dataclass
class Impact:
    t: float
    k: int
    speed: float
    peak_force: float = 0.0
    contacts: int = 1        # entries into the wall, rebounds included
    time_in_contact: float = 0.0
    last_exit_t: float = math.inf

    def to_dict(self) -> dict:
        return {"t": self.t, "k": self.k, "speed": self.speed, "peak_force": self.peak_force,
                "contacts": self.contacts, "time_in_contact": self.time_in_contact}


class Contacts:
    """Wall impacts on the slave: entry speed and peak force, rebounds folded in.

    With a wall in the config contact means q_s beyond it (the plant's own definition).  A
    trace from hardware knows no wall position, so contact there is the environment force
    above the force sensor's noise floor, which the config states up front (a threshold
    learned from the run would need a second pass over the file).
    """

    def __init__(self, wall: float | None, period: float, force_floor: float):
        self.wall, self.period, self.floor = wall, period, force_floor
        self.impacts: list[Impact] = []
        self.inside = False
        self.prev_v = 0.0
        self.peak_force = 0.0
        self.periods_in_contact = 0
        self.entry_speeds: list[float] = []   # every entry, rebounds included

    def update(self, t, k, q, v, f) -> None:
        if self.wall is not None:
            inside = q > self.wall
        else:
            inside = (np.abs(f) > self.floor) & np.isfinite(f)
        if not inside.any() and not self.inside:
            self.prev_v = float(v[-1])
            return
        self.periods_in_contact += int(inside.sum())
        prev = np.concatenate([[self.inside], inside[:-1]])
        edges = np.flatnonzero(inside != prev)
        af = np.abs(np.where(np.isfinite(f), f, 0.0))
        # split the batch at each edge so peaks go to the impact they belong to
        bounds = [*edges.tolist(), len(t)]
        start = 0
        cur = self.impacts[-1] if self.impacts and self.inside else None
        for b in bounds:
            if cur is not None and b > start and inside[start]:
                cur.peak_force = max(cur.peak_force, float(af[start:b].max()))
                cur.time_in_contact += (b - start) * self.period
                self.peak_force = max(self.peak_force, cur.peak_force)
            if b == len(t):
                break
            if inside[b]:
                speed = abs(float(v[b - 1] if b > 0 else self.prev_v))
                self.entry_speeds.append(speed)
                last = self.impacts[-1] if self.impacts else None
                if last is not None and t[b] - last.last_exit_t <= REBOUND_S:
                    last.contacts += 1
                    cur = last
                else:
                    cur = Impact(float(t[b]), int(k[b]), speed)
                    self.impacts.append(cur)
            elif self.impacts:
                self.impacts[-1].last_exit_t = float(t[b])
                cur = None
            start = b
        self.inside = bool(inside[-1])
        self.prev_v = float(v[-1])

    def result(self) -> dict:
        return {"method": "slave position beyond the wall" if self.wall is not None
                else "environment force above the noise floor",
                "wall": self.wall, "force_threshold": None if self.wall is not None else self.floor,
                "impacts": [i.to_dict() for i in self.impacts],
                "contacts": sum(i.contacts for i in self.impacts),
                "time_in_contact": self.periods_in_contact * self.period,
                "peak_force": self.peak_force}


@dataclass
class Fault:
    t: float
    k: int
    word: int
    names: str
    periods_to_zero: int | None = None
    cleared_t: float | None = None
    cleared_k: int | None = None

    def to_dict(self) -> dict:
        return {"t": self.t, "k": self.k, "word": self.word, "names": self.names,
                "periods_to_zero_command": self.periods_to_zero, "cleared_t": self.cleared_t,
                "cleared_k": self.cleared_k}


class Faults:
    """Every fault onset in the rows' fault word, and when it cleared.

    An onset is a period whose word gains a bit (a fault begins, or another cause joins one
    already latched); it is cleared at the first later period whose word is 0 (the loop's
    reset clears the whole word).  For each, how many periods later every command was zero.
    """

    def __init__(self, n_joints: int):
        self.n = n_joints
        self.faults: list[Fault] = []
        self.prev = 0

    def update(self, rows: np.ndarray) -> None:
        if not len(rows):
            return
        n = self.n
        k, t = rows[:, record.index("k")], rows[:, record.index("t")]
        word = rows[:, record.index("fault")]
        cmd = np.abs(rows[:, [record.index("command", s, j, n) for s in record.SIDES
                              for j in range(n)]]).max(axis=1)
        prev = np.concatenate([[self.prev], word[:-1]])
        for i in np.flatnonzero(word != prev):
            w, p = int(word[i]), int(prev[i])
            if w & ~p:
                self.faults.append(Fault(float(t[i]), int(k[i]), w, faults.describe(w)))
            if w == 0:
                for fl in self.faults:
                    if fl.cleared_t is None:
                        fl.cleared_t, fl.cleared_k = float(t[i]), int(k[i])
        for fl in self.faults:
            if fl.periods_to_zero is not None:
                continue
            start = max(0, int(np.searchsorted(k, fl.k)))
            zero = np.flatnonzero(cmd[start:] == 0.0)
            if len(zero):
                fl.periods_to_zero = int(k[start + zero[0]] - fl.k)
        self.prev = int(word[-1])

    def result(self) -> list[dict]:
        return [f.to_dict() for f in self.faults]


class Histogram:
    """Non-negative integer nanosecond values in 1 us bins, with the exact max kept apart."""

    def __init__(self):
        self.counts = np.zeros(HIST_LIMIT_US + 1, np.int64)
        self.max_ns: float | None = None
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

    def max_us(self) -> float | None:
        return None if self.max_ns is None else self.max_ns / 1e3

    def percentile_us(self, p: float) -> float | None:
        if not self.n:
            return None
        c = np.cumsum(self.counts)
        return float(np.searchsorted(c, math.ceil(self.n * p / 100.0)))

    def nonzero(self) -> dict[str, int]:
        nz = np.flatnonzero(self.counts)
        return {str(int(i)): int(self.counts[i]) for i in nz}


class Network:
    """What the channel did, per direction: the delays applied (the record's delay_forward and
    delay_backward, in samples) as a histogram, and the packets lost with the longest run of
    consecutive losses, streamed across batches."""

    MAX_BIN = MAX_CHANNEL_AGE      # the longest delay a loop can apply

    def __init__(self, bit: int):
        self.bit = bit
        self.counts = np.zeros(0, np.int64)
        self.n = 0
        self.lost = 0
        self.run = 0           # consecutive losses at the end of the last batch
        self.longest = 0

    def update(self, delay: np.ndarray, lost_bits: np.ndarray) -> None:
        ok = np.isfinite(delay) & (delay >= 0)
        d = np.minimum(delay[ok], self.MAX_BIN).astype(np.int64)
        if len(d):
            b = np.bincount(d)
            if len(b) > len(self.counts):
                self.counts = np.concatenate([self.counts, np.zeros(len(b) - len(self.counts),
                                                                    np.int64)])
            self.counts[: len(b)] += b
            self.n += len(d)
        lb = np.where(np.isfinite(lost_bits), lost_bits, 0).astype(np.int64)
        lost = ((lb >> self.bit) & 1).astype(bool)
        self.lost += int(lost.sum())
        if len(lost):
            # runs of losses, the first one continuing the last batch's
            edges = np.diff(np.concatenate([[0], lost.astype(np.int8), [0]]))
            starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
            lengths = ends - starts
            if len(lengths) and starts[0] == 0:
                lengths[0] += self.run
            self.longest = max(self.longest, int(lengths.max()) if len(lengths) else 0,
                               self.run)
            self.run = int(lengths[-1]) if len(lengths) and ends[-1] == len(lost) else 0

    def result(self, period: float) -> dict:
        if not self.n:
            return {"periods": 0}
        c = np.cumsum(self.counts)

        def pct(p):
            return int(np.searchsorted(c, math.ceil(self.n * p / 100.0)))

        nz = np.flatnonzero(self.counts)
        mean = float((np.arange(len(self.counts)) * self.counts).sum() / self.n)
        return {"periods": self.n, "min": int(nz[0]), "p50": pct(50), "p95": pct(95),
                "p99": pct(99), "max": int(nz[-1]), "mean": mean, "mean_s": mean * period,
                "lost": self.lost, "lost_fraction": self.lost / self.n,
                "longest_loss_run": self.longest}


class Energy:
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
