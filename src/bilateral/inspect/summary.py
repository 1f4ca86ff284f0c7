"""What a run did, computed while the rows stream past: positions, tracking, contact, faults,
verdict.

Streaming (constant memory in the run length) because the same accumulator summarises
an hour-long trace as well as a 30 s simulation.  The verdict is deliberately simple and
explained in words, so a user can check it against the plots:

* **unstable** when any state is non-finite, when a position leaves the bound, when the
  relative motion grows (velocity RMS doubles, and ends above the quantisation floor) while
  the operator's force stays constant, or when the motion is sustained: not settled by the
  end although the force was constant for long enough to judge, and not dying out;
* **stable** when the state stayed finite and bounded and the motion settled: velocity RMS
  over the final stretch (``FINAL_FRACTION`` of the run, at least one window) at most
  ``SETTLE_FRACTION`` of its largest window value, or at most the quantisation floor;
* **inconclusive** when the operator's force still changes in the final stretch, when it has
  been constant for less than ``MIN_QUIET_WINDOWS`` windows, or when the motion is visibly
  dying out but has not settled yet: a run cut short.  The reason then says how many periods
  a run needs (extrapolating the decay seen) to show whether it settles.

The quantisation floor is the motion that the rig's resolution alone sustains, from the
config: the command crosses the wire in 1 uV steps (int32, plant.c ``bl_wire_command``), and
half a step held on a plant of damping b moves it at up to 0.5 uV / b; an encoder's one-count
dither at the sampling rate reads as half a count per period.  The force sensor's 1 mN ADC
step and its noise do not enter it: eq. 18 feeds no force back, so they move nothing (inspect
uses them for the contact threshold of a trace without a wall).

RunSummary and its verdict are one module of about 400 lines on purpose: the verdict reads
the velocity windows the summary streams, and its rules (above) are one argument, best read
in one place.  The streamed pieces it shares with the trace summary are in accumulators.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .. import _rt, record
from .accumulators import Contacts, DelayedError, Faults

WINDOW_S = 0.5           # velocity-RMS window
FINAL_FRACTION = 0.1     # the final stretch judged for settling (at least one window)
SETTLE_FRACTION = 0.05
POSITION_BOUND = 1.0e3   # rad; nothing on a teleoperator legitimately goes that far
GROWTH_FACTOR = 2.0      # quiet-tail velocity RMS growth that counts as instability
MIN_QUIET_WINDOWS = 4    # constant-force windows needed before a motion can be judged
DECAY_FACTOR = 0.5       # the later half of the quiet tail at most this of the earlier: dying out
SETTLE_TAUS = 3.0        # quiet time constants of the slowest linear mode needed to judge settling
COMMAND_STEP = 1e-6      # the command's resolution on the wire: int32 microvolts (plant.c)
FORCE_STEP_N = 1e-3      # the force reading's step on the wire: int16 thousandths (plant.c)
ABSOLUTE_FLOOR = 1e-9    # rad/s, when the config (and so the plant) is unknown


@dataclass
class _Window:
    sumsq: float = 0.0
    sumsq_rel: float = 0.0   # of the relative velocity alpha v_m - v_s
    n: int = 0
    f_lo: float = math.inf
    f_hi: float = -math.inf
    engaging: bool = False   # the coupling was ramping in (start, reset): not a quiet stretch


@dataclass
class RunSummary:
    """Feed rows with :meth:`update`; read the result with :meth:`result`."""

    n_joints: int
    period: float
    alpha: float = 1.0
    d1: int = 0
    wall: float | None = None
    encoder_step: float | None = None
    measured: bool = False   # no plant truth (a real bus): judge on what the sensors saw
    damping: tuple[float, float] | None = None   # b of the master's and the slave's plant
    # the linearised loop's slowest time constant per mode (linear_loop.MODES; inf: unstable)
    decay_time: dict[str, float] | None = None
    release_t: float | None = None   # when the operator lets go (the held -> released mode)
    # an identification run (the identify section): one drive excited alone, nothing coupled
    # whose motion could settle or grow, so no verdict on it
    identification: str | None = None
    rows_seen: int = 0
    last: np.ndarray | None = None
    peak_q: list[float] = field(default_factory=lambda: [-math.inf, -math.inf])
    min_q: list[float] = field(default_factory=lambda: [math.inf, math.inf])
    max_abs_q: float = 0.0
    nonfinite_t: float | None = None
    _contacts: list | None = None    # one Contacts per joint when there is a wall
    windows: list[_Window] = field(default_factory=list)
    _tracking_err: list | None = None
    fault_log: Faults | None = None   # every fault onset and when it cleared

    def __post_init__(self):
        # period may be a NumPy scalar, and round() of one stays a float before NumPy 2
        self.win_len = max(1, int(round(WINDOW_S / self.period)))  # noqa: RUF046
        self.qf, self.vf, self.ff = (("q_meas", "v_est", "f_meas") if self.measured
                                     else ("q", "v", "f_ext"))

    def _col(self, f, side=None, j=0):
        return record.index(f, side, j, self.n_joints)

    def update(self, rows: np.ndarray) -> None:
        if len(rows) == 0:
            return
        c = self._col
        t = rows[:, c("t")]
        cols = [c(f, side, j) for f in (self.qf, self.vf) for side in record.SIDES
                for j in range(self.n_joints)]
        bad = ~np.isfinite(rows[:, cols]).all(axis=1)
        if self.nonfinite_t is None and bad.any():
            self.nonfinite_t = float(t[np.argmax(bad)])
        ok = rows[~bad] if bad.any() else rows   # a copy only where there is something to drop
        for s, side in enumerate(record.SIDES):
            for j in range(self.n_joints):
                q = ok[:, c(self.qf, side, j)]
                if len(q):
                    self.peak_q[s] = max(self.peak_q[s], float(q.max()))
                    self.min_q[s] = min(self.min_q[s], float(q.min()))
                    self.max_abs_q = max(self.max_abs_q, float(np.abs(q).max()))
        if self.fault_log is None:
            self.fault_log = Faults(self.n_joints)
        self.fault_log.update(rows)
        self._tracking(rows)
        self._contact(rows)
        self._velocity_windows(rows)
        self.last = rows[-1].copy()
        self.rows_seen += len(rows)

    def _tracking(self, rows):
        # e[k] = alpha q_m[k - d1] - q_s[k]: the slave is judged against what it was sent.
        c = self._col
        if self._tracking_err is None:
            self._tracking_err = [DelayedError(self.d1, self.alpha) for _ in range(self.n_joints)]
        t, k = rows[:, c("t")], rows[:, c("k")]
        for j, acc in enumerate(self._tracking_err):
            acc.update(rows[:, c(self.qf, "master", j)], rows[:, c(self.qf, "slave", j)], t, k)

    def _contact(self, rows):
        if self.wall is None:
            return
        c = self._col
        if self._contacts is None:
            self._contacts = [Contacts(self.wall, self.period, 0.0) for _ in range(self.n_joints)]
        t, k = rows[:, c("t")], rows[:, c("k")]
        for j, acc in enumerate(self._contacts):
            acc.update(t, k, rows[:, c(self.qf, "slave", j)], rows[:, c(self.vf, "slave", j)],
                       rows[:, c(self.ff, "slave", j)])

    def _velocity_windows(self, rows):
        c = self._col
        v2 = np.zeros(len(rows))
        r2 = np.zeros(len(rows))
        for side in record.SIDES:
            for j in range(self.n_joints):
                v = rows[:, c(self.vf, side, j)]
                v2 += np.where(np.isfinite(v), v * v, 0.0)
        for j in range(self.n_joints):
            vr = self.alpha * rows[:, c(self.vf, "master", j)] - rows[:, c(self.vf, "slave", j)]
            r2 += np.where(np.isfinite(vr), vr * vr, 0.0)
        fstar = rows[:, c("f_star", "master", 0)]
        fstar = np.where(np.isfinite(fstar), fstar, 0.0)  # unknown on a real rig
        engaging = rows[:, c("state")] == _rt.STATE_ENGAGING
        k0 = self.rows_seen
        w = self.win_len
        i = 0
        while i < len(rows):
            widx = (k0 + i) // w
            end = min(len(rows), (widx + 1) * w - k0)
            while len(self.windows) <= widx:
                self.windows.append(_Window())
            win = self.windows[widx]
            win.sumsq += float(v2[i:end].sum())
            win.sumsq_rel += float(r2[i:end].sum())
            win.n += end - i
            f = fstar[i:end]
            win.f_lo = min(win.f_lo, float(f.min()))
            win.f_hi = max(win.f_hi, float(f.max()))
            win.engaging = win.engaging or bool(engaging[i:end].any())
            i = end

    def result(self) -> dict:
        n = self.rows_seen
        out: dict = {
            "periods": n,
            "duration": n * self.period,
            "final_position": {},
            "peak_position": {},
            **self._tracking_result(),
        }
        if self.last is not None:
            for side in record.SIDES:
                out["final_position"][side] = float(self.last[self._col(self.qf, side, 0)])
        for s, side in enumerate(record.SIDES):
            out["peak_position"][side] = self.peak_q[s]
        if self.wall is not None:
            accs = self._contacts or []
            impacts = sorted((i for a in accs for i in a.impacts), key=lambda i: i.t)
            out["contact"] = {
                "wall": self.wall,
                "contacts": sum(i.contacts for i in impacts),
                "time_in_contact": sum(a.periods_in_contact for a in accs) * self.period,
                "peak_force": max((a.peak_force for a in accs), default=0.0),
                "impact_speeds": [v for a in accs for v in a.entry_speeds],
                "impacts": len(impacts),
                "impact_times": [i.t for i in impacts],
                "impact_speeds_first": [i.speed for i in impacts],
            }
        out["faults"] = self.fault_log.result() if self.fault_log is not None else []
        out["verdict"], out["reason"], out["verdict_detail"] = self._verdict()
        return out

    def _tracking_result(self) -> dict:
        accs = self._tracking_err or []
        n = sum(a.n for a in accs)
        worst = max(accs, key=lambda a: a.max if a.n else -1.0, default=None)
        return {"tracking_error_rms": math.sqrt(sum(a.sumsq for a in accs) / n) if n else None,
                "tracking_error_max": worst.max if worst is not None and worst.n else 0.0,
                # no error at all (a run at rest) has no place of its maximum: 0, as ever
                "tracking_error_max_t": (worst.max_t if worst is not None
                                         and worst.max_t is not None else 0.0)}

    def _verdict(self) -> tuple[str, str, dict]:
        floor, sources = self.floor()
        detail = {"velocity_floor": floor, "floor_sources": sources, "settle_threshold": None,
                  "periods_needed": None, "mode": None, "time_constant": None}
        if self.nonfinite_t is not None:
            return ("unstable", f"the state became non-finite at t = {self.nonfinite_t:.3f} s",
                    detail)
        if self.max_abs_q > POSITION_BOUND:
            return "unstable", (f"a position reached {self.max_abs_q:.3g} rad, beyond the "
                                f"{POSITION_BOUND:g} rad bound"), detail
        if self.identification is not None:
            return "inconclusive", (f"an identification run ({self.identification}): nothing "
                                    "is coupled, so there is no stability to judge; "
                                    "`bilateral identify TRACE` fits it"), detail
        full = [w for w in self.windows if w.n > 0]
        if len(full) > 1 and full[-1].n < self.win_len // 2:
            # a few trailing samples are too few to judge: fold them into the window before
            last = full.pop()
            w = full[-1] = _Window(full[-1].sumsq + last.sumsq, full[-1].sumsq_rel + last.sumsq_rel,
                                   full[-1].n + last.n, min(full[-1].f_lo, last.f_lo),
                                   max(full[-1].f_hi, last.f_hi),
                                   full[-1].engaging or last.engaging)
        if not full:
            return "inconclusive", "no samples", detail
        rms = [math.sqrt(w.sumsq / w.n) for w in full]
        n_final = _n_final(len(full))
        final = full[-n_final:]
        final_rms = max(rms[-n_final:])
        peak = max(rms)
        threshold = max(SETTLE_FRACTION * peak, floor)
        detail["settle_threshold"] = threshold
        span = f"the last {n_final * self.win_len * self.period:.2g} s"
        if any(w.f_hi - w.f_lo > 0 for w in final):
            return "inconclusive", (f"the operator force still changes in {span}, so the run "
                                    "cannot show whether the motion settles"), detail
        # The quiet tail: the operator's force constant and the coupling fully engaged.  Growth
        # over it: a linear instability near its boundary grows slowly, and may not reach the
        # settle threshold in time.  Judged on the relative velocity: both sides drifting
        # together is no instability.
        tail: list[_Window] = []
        for w in reversed(full):
            if w.f_hi - w.f_lo > 0 or w.engaging or (tail and w.f_hi != tail[-1].f_hi):
                break
            tail.append(w)
        tail.reverse()
        i_quiet = len(full) - len(tail)          # index of the tail's first window
        tail_rms = [math.sqrt(w.sumsq_rel / w.n) for w in tail]
        if len(tail_rms) >= MIN_QUIET_WINDOWS:
            i_low = int(np.argmin(tail_rms[:-1]))
            low = tail_rms[i_low]
            # below the floor, a rise is the rig's resolution at work (a 1 uV command step
            # after the motion died out), not growth; and growth ends near its largest value,
            # where a motion that rose and is dying out again does not
            grew = max(tail_rms[i_low:])
            if (tail_rms[-1] > GROWTH_FACTOR * max(low, floor)
                    and tail_rms[-1] * GROWTH_FACTOR >= grew):
                span_g = (len(tail_rms) - 1 - i_low) * self.win_len * self.period
                return "unstable", (f"the master-slave motion grows while the operator's force "
                                    f"is constant: relative velocity RMS rose from {low:.3g} to "
                                    f"{tail_rms[-1]:.3g} rad/s in {span_g:.2g} s"), detail
        if peak == 0.0:
            return "stable", "finite and bounded, and nothing moved", detail
        floor_note = (f", at or below {floor:.3g} rad/s, what the rig's resolution alone "
                      f"sustains ({max(sources, key=lambda name: sources[name])})"
                      if threshold == floor and floor > SETTLE_FRACTION * peak else "")
        if self.measured:
            # a real rig: the operator's force is not known, so motion at the end may be the
            # operator's; only a settled end is a verdict
            if final_rms <= threshold:
                return "stable", (f"finite and bounded (|q_meas| <= {self.max_abs_q:.3g} rad), "
                                  f"and the measured motion settled: velocity RMS in {span} is "
                                  f"{final_rms:.3g} rad/s of a peak {peak:.3g} rad/s"
                                  f"{floor_note}"), detail
            return "inconclusive", (f"finite and bounded, still moving at the end ({final_rms:.3g} "
                                    "rad/s); the operator's force is not measured by the loop, "
                                    "so the run cannot tell settling from handling"), detail
        if final_rms <= threshold:
            pct = 100.0 * final_rms / peak if peak > 0 else 0.0
            return "stable", (f"finite and bounded (|q| <= {self.max_abs_q:.3g} rad), and the "
                              f"motion settled: velocity RMS in {span} is {final_rms:.3g} rad/s, "
                              f"{pct:.2g}% of its peak {peak:.3g} rad/s{floor_note}"), detail
        # Not settled.  Unstable only if the run could have shown settling: the force constant
        # long enough, and the motion not dying out.
        T_win = self.win_len * self.period
        t_quiet = i_quiet * T_win
        quiet_s = sum(w.n for w in tail) * self.period
        unsettled = (f"velocity RMS in {span} is {final_rms:.3g} rad/s, "
                     f"{100.0 * final_rms / peak:.3g}% of its peak {peak:.3g} rad/s (threshold "
                     f"{100 * SETTLE_FRACTION:g}%{floor_note})")
        if len(tail) < MIN_QUIET_WINDOWS:
            need = _windows_needed(i_quiet, i_quiet + MIN_QUIET_WINDOWS)
            detail["periods_needed"] = need * self.win_len
            return "inconclusive", (
                f"the run is too short to judge: the operator's force has been constant (and the "
                f"coupling engaged) only since t = {t_quiet:.3g} s ({quiet_s:.2g} s), and "
                f"{unsettled}; telling a motion that dies out from one that does not takes "
                f"{MIN_QUIET_WINDOWS * T_win:.2g} s of that, so a run of at least "
                f"{need * self.win_len} periods ({need * T_win:.4g} s) with the force constant "
                f"from t = {t_quiet:.3g} s is needed"), detail
        seg = rms[i_quiet:][int(np.argmax(rms[i_quiet:])):]
        decay = _decay_per_window(seg)
        mode, tau = self._end_mode()
        if mode is not None:
            detail["mode"], detail["time_constant"] = mode, tau
        if decay is not None:
            # extrapolate the decay seen to the first window below the threshold
            more = (1 if seg[-1] <= threshold
                    else max(1, math.ceil(math.log(seg[-1] / threshold) / decay)))
            need = _windows_needed(len(full) - 1 + more)
            detail["periods_needed"] = need * self.win_len
            return "inconclusive", (
                f"the run is too short to judge: the motion is still dying out but has not "
                f"settled ({unsettled}); since the operator's force became constant at "
                f"t = {t_quiet:.3g} s it fell by a factor e every {T_win / decay:.2g} s, so it "
                f"would settle about {more * T_win:.2g} s after the end: a run of about "
                f"{need * self.win_len} periods ({need * T_win:.4g} s) with the force constant "
                f"from t = {t_quiet:.3g} s is needed"), detail
        if tau is not None and math.isfinite(tau) and quiet_s < SETTLE_TAUS * tau:
            # the data show no clear decay yet, but the linearised loop decays this slowly:
            # a stretch shorter than a few time constants cannot tell
            # and, at the model's rate from where the motion is now, when it is below the
            # threshold
            more = (1 if rms[-1] <= threshold
                    else max(1, math.ceil(math.log(rms[-1] / threshold) * tau / T_win)))
            need = _windows_needed(len(full) - 1 + more,
                                   i_quiet + math.ceil(SETTLE_TAUS * tau / T_win))
            detail["periods_needed"] = need * self.win_len
            return "inconclusive", (
                f"the run is too short to judge: {unsettled}; the linearised loop is stable in "
                f"mode {mode}, but its slowest motion decays only by a factor e every "
                f"{tau:.3g} s, and the operator's force has been constant for {quiet_s:.3g} s, "
                f"less than {SETTLE_TAUS:g} of those: a run of about {need * self.win_len} "
                f"periods ({need * T_win:.4g} s) with the force constant from t = "
                f"{t_quiet:.3g} s is needed"), detail
        why = (f"; the linearised loop is unstable in mode {mode}" if tau == math.inf
               else "")
        return "unstable", (f"the motion did not settle: {unsettled}, and it does not die out "
                            f"over the {quiet_s:.2g} s of constant operator force{why}"), detail

    def _end_mode(self) -> tuple[str | None, float | None]:
        """The mode the run ended in (operator holding or released, slave free or in contact)
        and the linearised loop's slowest time constant there."""
        if not self.decay_time or self.last is None:
            return None, None
        t_end = float(self.last[self._col("t")])
        held = "released" if self.release_t is not None and t_end >= self.release_t else "held"
        qs = [float(self.last[self._col(self.qf, "slave", j)]) for j in range(self.n_joints)]
        contact = self.wall is not None and any(q > self.wall for q in qs)
        mode = f"{held}-{'contact' if contact else 'free'}"
        return (mode, self.decay_time[mode]) if mode in self.decay_time else (None, None)

    def floor(self) -> tuple[float, dict]:
        """The velocity RMS that the rig's resolution alone can sustain, and its sources."""
        sources: dict[str, float] = {}
        if self.damping is not None:
            # half a command step held on each side, at most alpha/b_m + 1/b_s apart
            b_m, b_s = self.damping
            sources["command"] = (0.5 * COMMAND_STEP * (self.alpha / b_m + 1.0 / b_s)
                                  * math.sqrt(self.n_joints))
        if self.encoder_step:
            # a one-count dither of the encoder at the sampling rate
            sources["encoder"] = self.encoder_step / self.period * 0.5
        if not sources:
            sources["unknown plant"] = ABSOLUTE_FLOOR
        return max(sources.values()), sources


def _n_final(n_windows: int) -> int:
    return max(1, round(n_windows * FINAL_FRACTION))


def _windows_needed(first_settled: int, at_least: int = 0) -> int:
    """Fewest windows N (at least ``at_least``) whose final stretch, ``FINAL_FRACTION`` of
    them, starts at or after window ``first_settled``."""
    n = max(first_settled + 1, at_least)
    while n - _n_final(n) < first_settled:
        n += 1
    return n


def _decay_per_window(seg: list[float]) -> float | None:
    """The decay rate (per window) of a velocity-RMS sequence that starts at its peak, or
    None when it is not dying out: the later half's RMS must be at most ``DECAY_FACTOR`` of
    the earlier half's, judged on energy so that an oscillation's slow phases do not count."""
    if len(seg) < 3 or seg[0] <= 0.0:
        return None
    h = len(seg) // 2
    early = math.sqrt(sum(x * x for x in seg[:h]) / h)
    late = math.sqrt(sum(x * x for x in seg[-h:]) / h)
    if not late <= DECAY_FACTOR * early:
        return None
    if late == 0.0:
        return math.inf
    # the two halves' centres are len(seg) - h windows apart
    return math.log(early / late) / (len(seg) - h)


def for_config(cfg, measured: bool | None = None) -> RunSummary:
    """The summary of a run of ``cfg``; ``measured`` (default: the driver is not the sim)
    says whether to judge on the sensors rather than the plant's truth."""
    wall = cfg.environment.wall
    enc = cfg.sensors.encoder
    return RunSummary(
        n_joints=cfg.joints, period=cfg.period, alpha=cfg.controller.alpha,
        d1=cfg.controller.delay.forward, wall=wall.position if wall else None,
        encoder_step=(2 * math.pi / enc.counts_per_rev) if enc else None,
        measured=cfg.driver != "sim" if measured is None else measured,
        damping=(cfg.plant.master.damping, cfg.plant.slave.damping),
        decay_time=_decay_times(cfg), release_t=cfg.operator.release,
        identification=(None if cfg.identify is None else
                        f"{cfg.identify.side} joint {cfg.identify.joint} excited alone"))


def _decay_times(cfg) -> dict[str, float] | None:
    """Slowest time constant of the linearised loop in each mode: -T / ln(spectral radius),
    the rigid-body drift factored out as in the gate; inf where the mode is not stable."""
    from .. import model
    from ..analysis import linear_loop

    try:
        loop = linear_loop.LinearLoop.from_config(cfg)
        out = {}
        for mode in loop.modes():
            rho = linear_loop.spectral_radius(loop, cfg.period, mode)
            out[mode] = (0.0 if rho == 0.0 else -cfg.period / math.log(rho)
                         if rho < 1.0 - linear_loop.MARGINAL else math.inf)
        return out
    except (model.ModelError, ValueError, ArithmeticError, np.linalg.LinAlgError):
        return None   # no linear model at this period: judge on the samples alone
