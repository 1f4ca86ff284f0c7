"""The transmitted impedance Z_t(jw) = F_h/V_m a trace shows: what the operator's hand feels
through the master, estimated from the samples (issue 13, item 6).

Signals, per master joint: the hand's force on the master f_h (``f_ext``, F* - K_h q - B_h v:
the port's force; ``f_meas`` on a bus) and the master's velocity v_m (``v``, the sampled
v(kT); ``v_est`` on a bus), with the operator's intended force F* (``f_star``) as the
reference when the trace has it.

Estimator.  F* is the one exogenous input; f_h and v_m are both responses of the closed loop
to it (f_h = F* - Z_h v_m through the hand), so the ratio of their cross-spectra with the
reference, Z_t = S_rf / S_rv, is the unbiased one: noise on either signal that the reference
does not excite averages out of both, and the hand's own impedance in the loop does not enter.
The textbook H1 = S_vf / S_vv (velocity as the input) is biased by noise on v_m, which is
where the noise is (an encoder difference), and in closed loop by whatever drives v_m besides
the hand.  Without a reference (a human on the rig) the estimate is the admittance's H1
inverted, Z_t = S_ff / S_fv: the force is the input the hand applies, the velocity the noisy
output.  In a noise-free simulation all three agree at the excited lines.

Segments.  A multisine (operator.force.type: multisine) repeats every N samples exactly
(1/spacing = N T), so non-overlapping segments of N samples with no window (boxcar) put each
component on one DFT bin: no leakage, and the estimate at bin m is the steady-state ratio of
the phasors.  That is ``scipy.signal.csd(x, y, window="boxcar", nperseg=N, noverlap=0,
detrend=False)`` over the whole segments, computed here as the rows stream past so memory is
one segment whatever the trace's length (tests/test_transparency_trace.py checks the two
agree).  The segments start once the multisine has run ``settle`` periods (at least one, and
at least SETTLE_TAUS of the loop's slowest held time constant), end before its end, the
operator's release and any fault or engagement, and must be contiguous in k.

Other profiles (a step, a table, none) are judged by their spectrum: Hann-windowed segments of
BROAD_SEGMENT_S, and the lines where the reference force's power is within BROAD_DYNAMIC_DB of
its peak and the coherence is at least MIN_COHERENCE.  A step or a ramp rarely passes; the
report says why not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .. import _rt, record
from ..analysis.transparency import BAND_DB, BAND_DEG

MIN_COHERENCE = 0.9        # a line below it is not reported as estimated
MIN_SEGMENTS = 2           # coherence from one segment is 1 by construction
SETTLE_TAUS = 5.0          # slowest held time constants skipped after the multisine starts
MAX_SETTLE_PERIODS = 8     # ... but never more multisine periods than this
BROAD_SEGMENT_S = 2.0      # s, segment of a profile that is not a multisine
BROAD_DYNAMIC_DB = 30.0    # dB below the reference's peak line still counted as excited
# the transparent band is the analysis's (analysis/transparency.py): |Z_t/Z_e| within BAND_DB
# of 0 dB and its phase within BAND_DEG of 0


@dataclass
class _Segments:
    """Cross-spectra of (r, f, v, q) at ``bins``, summed over whole segments of ``n`` samples
    with ``window``: the streamed form of scipy.signal.csd with noverlap=0."""

    n: int
    bins: np.ndarray
    window: np.ndarray
    n_joints: int
    count: int = 0
    buf: list[np.ndarray] = field(default_factory=list)   # pending rows, (rows, 4, joints)
    pending: int = 0
    sums: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self):
        shape = (self.n_joints, len(self.bins))
        for k in ("rr", "ff", "vv", "rf", "rv", "fv", "rq", "zs", "zz"):
            self.sums[k] = np.zeros(shape, dtype=complex)

    def reset(self) -> None:
        """A break in the samples: drop the partial segment."""
        self.buf, self.pending = [], 0

    def feed(self, x: np.ndarray) -> None:
        """x: (rows, 4 signals r f v q, joints), contiguous with what came before."""
        while len(x):
            take = min(len(x), self.n - self.pending)
            self.buf.append(x[:take])
            self.pending += take
            x = x[take:]
            if self.pending == self.n:
                self._segment(np.concatenate(self.buf))
                self.reset()

    def _segment(self, seg: np.ndarray) -> None:
        spec = np.fft.rfft(seg * self.window[:, None, None], axis=0)[self.bins]  # (bins, 4, J)
        r, f, v, q = (spec[:, i, :].T for i in range(4))
        s = self.sums
        s["rr"] += np.abs(r) ** 2
        s["ff"] += np.abs(f) ** 2
        s["vv"] += np.abs(v) ** 2
        s["rf"] += np.conj(r) * f
        s["rv"] += np.conj(r) * v
        s["fv"] += np.conj(f) * v
        s["rq"] += np.conj(r) * q
        with np.errstate(divide="ignore", invalid="ignore"):
            z = f / v
        s["zs"] += z
        s["zz"] += np.abs(z) ** 2
        self.count += 1


def wall_impedance(wall, f_hz: np.ndarray) -> np.ndarray | None:
    """Z_e(jw) = B_e + K_e/(jw) of the config's wall (force over velocity), or None."""
    if wall is None:
        return None
    w = 2.0 * math.pi * np.asarray(f_hz, dtype=float)
    return wall.damping + wall.stiffness / (1j * w)


def estimate(sums: dict[str, np.ndarray], reference: bool) -> tuple[np.ndarray, np.ndarray]:
    """(Z_t, coherence) from summed cross-spectra: S_rf/S_rv and |S_rv|^2/(S_rr S_vv) with a
    reference, else S_ff/S_fv and |S_fv|^2/(S_ff S_vv)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        if reference:
            z = sums["rf"] / sums["rv"]
            coh = np.abs(sums["rv"]) ** 2 / (sums["rr"].real * sums["vv"].real)
        else:
            z = sums["ff"] / sums["fv"]
            coh = np.abs(sums["fv"]) ** 2 / (sums["ff"].real * sums["vv"].real)
    return z, coh.real


class ImpedanceEstimate:
    """Feed row batches with :meth:`update`; :meth:`result` gives the report's
    ``transparency.impedance``."""

    def __init__(self, cfg, n_joints: int, truth: bool,
                 decay_time: dict[str, float] | None = None):
        self.cfg, self.n, self.truth = cfg, n_joints, truth
        self.why_not: str | None = None
        self.seg: _Segments | None = None
        self.last_k: float | None = None
        self.in_contact = np.zeros(n_joints)
        self.window_rows = 0
        self.multisine = False
        self.lo = self.hi = 0.0
        self.settle = 0.0
        if cfg is None:
            self.why_not = "the trace's config is not usable"
            return
        T = cfg.period
        fp = cfg.operator.force
        self.release = cfg.operator.release
        if fp.type == "multisine":
            self.multisine = True
            n_p = fp.multisine_samples(T)
            m, f0, _, _ = fp.multisine_lines(T)
            P = n_p * T
            taus = [x for mode, x in (decay_time or {}).items()
                    if mode.startswith("held") and math.isfinite(x)]
            periods = max(1, math.ceil(SETTLE_TAUS * max(taus, default=0.0) / P - 1e-9))
            self.settle = min(periods, MAX_SETTLE_PERIODS) * P
            self.lo, self.hi = fp.start + self.settle, fp.end
            self.seg = _Segments(n_p, np.array(m), np.ones(n_p), n_joints)
            self.f0 = f0
        elif fp.type == "none":
            self.why_not = "the operator force is none: nothing excites the master"
        else:
            n_b = max(8, 2 ** round(math.log2(BROAD_SEGMENT_S / T)))
            bins = np.arange(1, n_b // 2)
            self.lo, self.hi = 0.0, math.inf
            self.seg = _Segments(n_b, bins, np.hanning(n_b), n_joints)
            self.f0 = 1.0 / (n_b * T)

    def _c(self, f, side=None, j=0):
        return record.index(f, side, j, self.n)

    def update(self, rows: np.ndarray) -> None:
        seg = self.seg
        if seg is None or not len(rows):
            return
        c = self._c
        k, t, state = rows[:, c("k")], rows[:, c("t")], rows[:, c("state")]
        ok = (t >= self.lo) & (t < self.hi) & (state == _rt.STATE_RUNNING)
        if self.release is not None:
            ok &= t < self.release
        fname, vname = ("f_ext", "v") if self.truth else ("f_meas", "v_est")
        qname = "q" if self.truth else "q_meas"
        x = np.empty((len(rows), 4, self.n))
        for j in range(self.n):
            x[:, 0, j] = rows[:, c("f_star", "master", j)]
            x[:, 1, j] = rows[:, c(fname, "master", j)]
            x[:, 2, j] = rows[:, c(vname, "master", j)]
            x[:, 3, j] = rows[:, c(qname, "master", j)]
        ok &= np.isfinite(x[:, 1:, :]).all(axis=(1, 2))
        wall = self.cfg.environment.wall
        # contiguous runs of usable rows, each continuing the segment only if k follows on
        idx = np.flatnonzero(ok)
        if not len(idx):
            seg.reset()
            return
        breaks = np.flatnonzero((np.diff(idx) != 1) | (np.diff(k[idx]) != 1)) + 1
        for run in np.split(idx, breaks):
            if self.last_k is None or k[run[0]] != self.last_k + 1:
                seg.reset()
            seg.feed(x[run])
            self.last_k = float(k[run[-1]])
            self.window_rows += len(run)
            if wall is not None:
                for j in range(self.n):
                    self.in_contact[j] += float(
                        (rows[run, c("q", "slave", j) if self.truth else
                              c("q_meas", "slave", j)] > wall.position).sum())
        if idx[-1] != len(rows) - 1:
            seg.reset()
            self.last_k = None

    def result(self) -> dict[str, Any]:
        out: dict[str, Any] = {"estimated": False, "reason": None, "method": None,
                               "signals": None, "segments": 0, "segment_s": None,
                               "window": None, "joints": []}
        if self.seg is None:
            out["reason"] = self.why_not
            return out
        seg, cfg = self.seg, self.cfg
        T = cfg.period
        out["segments"] = seg.count
        out["segment_s"] = seg.n * T
        out["signals"] = ("f_ext, v (plant truth)" if self.truth else "f_meas, v_est (measured)")
        fp = cfg.operator.force
        if self.multisine:
            out["window"] = [self.lo, self.hi]
            out["settle_s"] = self.settle
        if seg.count < MIN_SEGMENTS:
            what = (f"the multisine's {seg.n * T:.6g} s period" if self.multisine
                    else f"{seg.n * T:.6g} s segments")
            out["reason"] = (f"{seg.count} whole segment(s) of {what} in the usable window "
                             f"(running, operator holding"
                             + (f", from {self.lo:.6g} s after {self.settle:.6g} s settling to "
                                f"{self.hi:.6g} s" if self.multisine else "")
                             + f"); at least {MIN_SEGMENTS} are needed")
            return out
        s = seg.sums
        f_hz = seg.bins * self.f0
        have_ref = bool(np.all(s["rr"].real > 0))
        reference = have_ref
        z, coh = estimate(s, reference)
        out["method"] = ("S_rf/S_rv (reference: the operator's intended force F*)" if reference
                         else "S_ff/S_fv (no reference: the admittance's H1, inverted)")
        ze = wall_impedance(cfg.environment.wall, f_hz)
        with np.errstate(divide="ignore", invalid="ignore"):
            zmean = s["zs"] / seg.count
            spread = np.sqrt(np.maximum(s["zz"].real / seg.count - np.abs(zmean) ** 2, 0.0)) / \
                np.abs(zmean)
            # the interval-average velocity (q[k+1] - q[k])/T of the same periodic motion
            w = 2.0 * math.pi * f_hz
            z_int = s["rf"] / (s["rq"] * (np.exp(1j * w * T) - 1.0) / T)
        if self.multisine:
            excited = np.ones(len(f_hz), dtype=bool)
        else:
            # judged from the reference's spectrum and the coherence
            power = s["rr"].real if have_ref else s["ff"].real
            top = power.max(axis=1, keepdims=True)
            excited = (power >= top * 10 ** (-BROAD_DYNAMIC_DB / 10)).all(axis=0)
        for j in range(self.n):
            good = excited & (coh[j] >= MIN_COHERENCE) & np.isfinite(z[j])
            lines = []
            for i in np.flatnonzero(excited):
                zi = z[j, i]
                line = {"f_hz": float(f_hz[i]), "z_mag": _f(abs(zi)),
                        "z_phase_deg": _f(math.degrees(np.angle(zi))),
                        "coherence": _f(coh[j, i]), "spread": _f(spread[j, i]),
                        "z_interval_mag": _f(abs(z_int[j, i])),
                        "z_interval_phase_deg": _f(math.degrees(np.angle(z_int[j, i]))),
                        "ratio_db": None, "ratio_phase_deg": None, "ok": bool(good[i])}
                if ze is not None:
                    ratio = zi / ze[i]
                    line["ratio_db"] = _f(20 * math.log10(abs(ratio))) if ratio != 0 else None
                    line["ratio_phase_deg"] = _f(math.degrees(np.angle(ratio)))
                lines.append(line)
            jo: dict[str, Any] = {"lines": lines, "lines_ok": int(good.sum()),
                                  "coherence_min": _f(float(coh[j][excited].min()))
                                  if excited.any() else None,
                                  "band_hz": ([float(f_hz[good].min()), float(f_hz[good].max())]
                                              if good.any() else None),
                                  "contact_fraction": None, "transparent_band_hz": None}
            if ze is not None:
                jo["contact_fraction"] = (float(self.in_contact[j] / self.window_rows)
                                          if self.window_rows else None)
                jo["transparent_band_hz"] = _within_band(lines)
            out["joints"].append(jo)
        ok_any = any(jo["lines_ok"] for jo in out["joints"])
        out["estimated"] = ok_any
        if not ok_any:
            out["reason"] = ("no line has coherence >= " f"{MIN_COHERENCE:g}" +
                             ("" if self.multisine else
                              f" and reference power within {BROAD_DYNAMIC_DB:g} dB of its peak:"
                              f" the {fp.type} operator force has too little bandwidth "
                              "(a multisine gives it)"))
        return out


def _within_band(lines: list[dict]) -> list[float] | None:
    """From the lowest estimated line up, the lines whose Z_t/Z_e is within BAND_DB of 0 dB
    and BAND_DEG of 0 degrees without a gap: [lowest, highest] in Hz, or None when the lowest
    already is not."""
    band: list[float] = []
    for ln in lines:
        if not ln["ok"]:
            continue
        if (ln["ratio_db"] is None or abs(ln["ratio_db"]) > BAND_DB
                or ln["ratio_phase_deg"] is None or abs(ln["ratio_phase_deg"]) > BAND_DEG):
            break
        band.append(ln["f_hz"])
    return [band[0], band[-1]] if band else None


def _f(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def format_lines(imp: dict, max_lines: int = 8) -> list[str]:
    """The report's lines for ``transparency.impedance``."""
    if not imp["estimated"]:
        return [f"  impedance not estimated: {imp['reason']}"]
    out = [f"  impedance Z_t = F_h/V_m ({imp['signals']}): {imp['method']}, {imp['segments']} "
           f"segments of {imp['segment_s']:.6g} s"
           + (f" from {imp['window'][0]:.6g} s ({imp['settle_s']:.6g} s settling)"
              if imp.get("window") else "")]
    for j, jo in enumerate(imp["joints"]):
        jn = f"joint {j}: " if len(imp["joints"]) > 1 else ""
        lines = [ln for ln in jo["lines"] if ln["ok"]]
        band = jo["band_hz"]
        out.append(f"            {jn}{jo['lines_ok']} lines with coherence >= {MIN_COHERENCE:g}"
                   + (f", {band[0]:.4g}..{band[1]:.4g} Hz" if band else "")
                   + f"; coherence min {jo['coherence_min']:.4g}")
        if not lines:
            continue
        pick = sorted({round(i * (len(lines) - 1) / max(1, max_lines - 1))
                       for i in range(min(max_lines, len(lines)))})
        wall = jo["contact_fraction"] is not None
        out.append("              f Hz      |Z_t|   phase deg"
                   + ("   |Z_t/Z_e| dB  phase deg" if wall else ""))
        for i in pick:
            ln = lines[i]
            out.append(f"            {ln['f_hz']:8.4g} {_g(ln['z_mag']):>10} "
                       f"{_g(ln['z_phase_deg'], '.1f'):>10}"
                       + (f" {_g(ln['ratio_db'], '.2f'):>14} {_g(ln['ratio_phase_deg'], '.1f'):>10}"
                          if wall else ""))
        if wall:
            tb = jo["transparent_band_hz"]
            pct = 100 * (jo["contact_fraction"] or 0)
            out.append(f"            slave in contact {pct:.0f}% of the window; |Z_t/Z_e| "
                       f"within {BAND_DB:g} dB "
                       + (f"over {tb[0]:.4g}..{tb[1]:.4g} Hz" if tb else
                          "at no line from the lowest up"))
    return out


def _g(x, fmt=".4g") -> str:
    return "n/a" if x is None else format(x, fmt)
