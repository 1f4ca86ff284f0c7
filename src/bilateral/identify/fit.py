"""The fit: m q'' + b q' = u (+ Coulomb friction, + a pure input delay), from the applied
voltage and the measured position, by least squares on the simulated position (scipy's
``least_squares``).

The model is the exact zero-order hold of the continuous one.  With K = 1/b (the gain), tau =
m/b (the time constant) and p = exp(-T/tau), one period takes (q, v) to

    v+ = p v + K (1 - p) u,        q+ = q + c v + K (T - c) u,    c = tau (1 - p),

which from rest is the transfer function (b1 z^-1 + b0 z^-2) / (1 - (1 + p) z^-1 + p z^-2)
with b1 = K (T - c), b0 = c K (1 - p) - p b1; an initial (q0, v0) adds q0 + c v0 (1 - p^k) /
(1 - p).  The fit is output error: it simulates the position from the inputs alone and
compares it with the measured one, so the quantisation of the encoder is noise on the output,
not on a regressor (an equation-error fit on differenced positions is biased by it).  The
velocity never comes from the drive: where the friction's sign needs one, it is estimated
from the measured positions.

The confidence intervals are from the Jacobian at the optimum with a Newey-West (Bartlett)
estimate of the residuals' covariance: quantisation error is not white when the motor moves
slowly, and the plain s^2 (J^T J)^-1 is then too narrow.  They are computed on log K and
log tau, so they stay positive.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import lfilter
from scipy.stats import norm

from ..errors import BadInput

MIN_SAMPLES = 50
MIN_SEGMENT = 20              # samples of a stretch between breaks worth its own start state
MAX_SEGMENTS = 200            # stretches a fit takes (two parameters each)
# counts the position must span: below it the quantisation biases the fit, and no window of
# the covariance makes up for it (m = 1, tau = 0.01 s over 10 counts: the gain 0.2-0.9%
# high and its 95% interval covering in 7 seeds of 20; m = 10, tau = 1 s over 40-45 counts:
# 9 and 10 of 10; over 49 counts and more, 19 of 20)
MIN_COUNTS = 40
MAX_DELAY = 50                # samples, for --delay
MAX_RELATIVE_CI = 0.25        # a half-width over this of K or tau: too little excitation
LOG_BOUND = 40.0              # |log K|, |log tau| the search may reach
FRICTION_WINDOW = 2           # samples each side of the central difference for the sign


class NotIdentifiable(BadInput):
    """The data cannot give the model: too little excitation, or too few samples."""


@dataclass
class Fit:
    gain: float               # K = 1/b, (rad/s)/V
    time_constant: float      # tau = m/b, s
    mass: float               # m, V s^2/rad
    damping: float            # b, V s/rad
    ci: dict[str, tuple[float, float]]   # each of the above (and friction) at `confidence`
    confidence: float
    friction: float | None    # Coulomb friction, V (None: not fitted)
    delay: int                # samples of pure input delay
    fit_percent: float        # 100 (1 - |q - q_hat| / |q - mean q|)
    velocity_fit_percent: float   # the same of the per-period position changes
    residual_rms: float       # rad
    quantum: float | None     # rad a count (None: no encoder)
    n: int
    period: float
    segments: int = 1         # stretches between late periods, each with its start state
    used: int = 0             # samples in them
    delay_ssr: dict[int, float] = field(default_factory=dict)   # per tried delay
    predicted: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    measured: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)

    def to_dict(self) -> dict:
        return {
            "gain": self.gain, "time_constant": self.time_constant, "mass": self.mass,
            "damping": self.damping, "friction": self.friction, "delay_samples": self.delay,
            "confidence": self.confidence,
            "ci": {k: list(v) for k, v in self.ci.items()},
            "fit_percent": self.fit_percent, "velocity_fit_percent": self.velocity_fit_percent,
            "residual_rms_rad": self.residual_rms,
            "residual_rms_counts": (self.residual_rms / self.quantum if self.quantum else None),
            "samples": self.n, "samples_fitted": self.used, "stretches": self.segments,
            "period": self.period,
        }


def coefficients(gain: float, tau: float, T: float) -> tuple[float, float, float, float]:
    """(p, c, b1, b0) of the module docstring, without cancellation: with x = T/tau,
    1 - p = -expm1(-x) and T - c = tau (x + expm1(-x)), the latter by its series where x is
    small (a motor that hardly damps itself, tau >> T, whose b1 is otherwise lost)."""
    x = T / tau
    one_minus_p = -math.expm1(-x)
    p = 1.0 - one_minus_p if x < 0.5 else math.exp(-x)
    c = tau * one_minus_p
    if x < 1e-2:
        rest = x * x * (0.5 + x * (-1.0 / 6 + x * (1.0 / 24 + x * (-1.0 / 120 + x / 720))))
    else:
        rest = x + math.expm1(-x)
    b1 = gain * tau * rest
    b0 = c * gain * one_minus_p - p * b1
    return p, c, b1, b0


def simulate(gain: float, tau: float, T: float, u: np.ndarray, q0: float = 0.0,
             v0: float = 0.0) -> np.ndarray:
    """Positions q[0..n-1] of the model from (q0, v0) under u (u[k] acts over period k)."""
    p, c, b1, b0 = coefficients(gain, tau, T)
    forced = lfilter([0.0, b1, b0], [1.0, -(1.0 + p), p], u)
    k = np.arange(u.size, dtype=np.float64)
    if p <= 0.0:
        steps = np.minimum(k, 1.0)                 # the velocity is gone after one period
    elif p < 1.0:
        steps = -np.expm1(k * math.log(p)) / (1.0 - p)
    else:
        steps = k
    free = q0 + c * v0 * steps
    return forced + free


def velocity_sign(y: np.ndarray, w: int = FRICTION_WINDOW) -> np.ndarray:
    """sign(v) from the measured positions: the difference across 2w samples, zero where no
    count changed.  A wider window, or a dead band of a count, lags the reversals and biased
    the fit (K 12% and tau 15% off on tests/test_identify.py's ODE, against 0.2% here)."""
    n = y.size
    s = np.zeros(n)
    if n <= 2 * w:
        return s
    dq = np.empty(n)
    dq[w:n - w] = y[2 * w:] - y[:n - 2 * w]
    dq[:w] = dq[w]
    dq[n - w:] = dq[n - w - 1]
    s[dq > 0.0] = 1.0
    s[dq < 0.0] = -1.0
    return s


def _shift(u: np.ndarray, d: int) -> np.ndarray:
    if d == 0:
        return u
    out = np.zeros_like(u)
    out[d:] = u[:-d]
    return out


def _initial(u: np.ndarray, y: np.ndarray, T: float) -> tuple[float, float]:
    """(K, tau) from an equation-error fit of the differenced positions: biased by the
    quantisation, but a start the output-error fit converges from."""
    dq = np.diff(y)
    if dq.size < 3:
        return 1.0, 1.0
    a = np.column_stack([dq[:-1], u[1:-1], u[:-2]])
    try:
        (p, b1, b0), *_ = np.linalg.lstsq(a, dq[1:], rcond=None)
    except np.linalg.LinAlgError:
        return 1.0, 1.0
    p = min(max(p, 1e-6), 1.0 - 1e-9)
    gain = (b1 + b0) / ((1.0 - p) * T)
    tau = -T / math.log(p)
    if not (math.isfinite(gain) and gain > 0 and math.isfinite(tau) and tau > 0):
        return 1.0, 1.0
    return gain, tau


def hac_lags(r: np.ndarray) -> int:
    """The Newey-West window: the usual 4 (n/100)^(2/9), or longer where the residuals stay
    correlated longer: twice the lag at which their autocorrelation first falls below 0.1
    (quantisation error follows the position when the motor moves a few counts a period or
    less, and then stays correlated for hundreds of samples).  At most n/10."""
    n = r.size
    rule = max(1, math.ceil(4.0 * (n / 100.0) ** (2.0 / 9.0)))
    x = r - r.mean()
    spec = np.fft.rfft(x, 2 * n)
    acf = np.fft.irfft(spec * np.conj(spec))[:n]
    if acf[0] <= 0:
        return rule
    below = np.flatnonzero(acf / acf[0] < 0.1)
    corr = int(below[0]) if below.size else n
    return int(min(max(rule, 2 * corr), max(1, n // 10)))


def _hac_cov(jac: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Newey-West covariance of least-squares parameters (Bartlett weights over L lags),
    computed as the sum of outer products of the scores' sums over every window of L + 1
    samples, divided by L + 1: the Bartlett-weighted sum of their autocovariances but for
    the ends, in one matrix product however long the window (a loop over lags took minutes
    at 10^6 samples and a long window)."""
    lags = hac_lags(r)
    g = jac * r[:, None]
    c = np.vstack([np.zeros((1, g.shape[1])), np.cumsum(g, axis=0)])
    w = lags + 1
    blocks = c[w:] - c[:-w]
    s = blocks.T @ blocks / w
    bread = np.linalg.pinv(jac.T @ jac)
    return bread @ s @ bread


def _fit_one(u: np.ndarray, y: np.ndarray, T: float, sgn: np.ndarray | None,
             start: tuple[float, float], segments: list[tuple[int, int]]):
    """least_squares over x = (log K, log tau[, friction], then q0, v0 of each segment):
    each stretch of contiguous samples starts from a state of its own."""
    nf = 3 if sgn is not None else 2
    x0 = [math.log(start[0]), math.log(start[1])] + ([0.0] if sgn is not None else [])
    for a, b in segments:
        m = min(5, b - a - 1)
        x0 += [float(y[a]), float((y[a + m] - y[a]) / (m * T))]

    def resid(x):
        gain, tau = math.exp(x[0]), math.exp(x[1])
        ue = u if sgn is None else u - x[2] * sgn
        out = [simulate(gain, tau, T, ue[a:b], x[nf + 2 * i], x[nf + 2 * i + 1]) - y[a:b]
               for i, (a, b) in enumerate(segments)]
        return out[0] if len(out) == 1 else np.concatenate(out)

    # log K and log tau bounded where exp() stays finite and the ZOH stays computable
    lo = [-LOG_BOUND, -LOG_BOUND] + [-np.inf] * (len(x0) - 2)
    hi = [LOG_BOUND, LOG_BOUND] + [np.inf] * (len(x0) - 2)
    start_x = np.clip(x0, np.array(lo) + 1e-9, np.array(hi) - 1e-9)
    return least_squares(resid, start_x, method="trf", x_scale="jac", bounds=(lo, hi),
                         max_nfev=2000)


def segments_of(n: int, breaks) -> list[tuple[int, int]]:
    """[a, b) stretches of samples between the breaks (each break starts a new one), those
    shorter than MIN_SEGMENT left out."""
    edges = [0, *sorted(int(b) for b in breaks if 0 < b < n), n]
    return [(a, b) for a, b in itertools.pairwise(edges) if b - a >= MIN_SEGMENT]


def fit(u: np.ndarray, y: np.ndarray, period: float, *, quantum: float | None = None,
        friction: bool = False, delay: int | bool = False, confidence: float = 0.95,
        command: np.ndarray | None = None, breaks=()) -> Fit:
    """The model from u (V over each period) and y (measured position, rad).  ``delay``:
    False none, True search 0..MAX_DELAY samples, an int search 0..delay.  ``command``: the
    drive's own part of u, when u also holds a measured force (it alone can excite on
    purpose; the force of a still hand is noise).  ``breaks``: samples that start a new
    stretch, because the time since the one before was not a period (a real-time wake-up
    late by half a period or more): the motion across a break is not modelled, each stretch
    gets its own start state, and samples in stretches under MIN_SEGMENT are left out."""
    u = np.asarray(u, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    n = y.size
    if n < MIN_SAMPLES:
        raise NotIdentifiable(f"{n} samples; a fit needs at least {MIN_SAMPLES}")
    if not (np.isfinite(u).all() and np.isfinite(y).all()):
        raise NotIdentifiable("the command or the position has non-finite samples")
    drive = u if command is None else np.asarray(command, dtype=np.float64)
    if np.ptp(drive) <= 1e-12:
        raise NotIdentifiable(f"the applied command is constant ({drive[0]:.4g} V) over all "
                              f"{n} samples: nothing excites the motor")
    moved = np.ptp(y) / quantum if quantum else np.inf
    if quantum and moved < MIN_COUNTS:
        raise NotIdentifiable(f"the position moved {np.ptp(y) / quantum:.0f} counts over the "
                              f"run; a fit needs at least {MIN_COUNTS} (fewer bias it): "
                              "excite harder or longer")
    segments = segments_of(n, breaks)
    if len(segments) > MAX_SEGMENTS:
        raise NotIdentifiable(f"the samples break into {len(segments)} stretches at late "
                              f"periods; a fit takes at most {MAX_SEGMENTS}: a quieter run")
    if sum(b - a for a, b in segments) < MIN_SAMPLES:
        raise NotIdentifiable(f"{n} samples, but fewer than {MIN_SAMPLES} in stretches of "
                              f"{MIN_SEGMENT} or more between late periods")
    sgn = velocity_sign(y) if friction else None
    max_d = 0 if delay is False else (MAX_DELAY if delay is True else int(delay))
    max_d = min(max_d, n // 4)
    best = None
    ssr: dict[int, float] = {}
    a0, b0 = max(segments, key=lambda s: s[1] - s[0])
    for d in range(max_d + 1):
        ud = _shift(u, d)
        sol = _fit_one(ud, y, period, sgn, _initial(ud[a0:b0], y[a0:b0], period), segments)
        ssr[d] = float(2.0 * sol.cost)
        if best is None or ssr[d] < ssr[best[0]]:
            best = (d, sol, ud)
    assert best is not None
    d, sol, ud = best
    x = sol.x
    if not sol.success or max(abs(x[0]), abs(x[1])) > LOG_BOUND - 1.0:
        raise NotIdentifiable(f"the fit did not converge ({sol.message.rstrip('.')}; gain "
                              f"{math.exp(x[0]):.3g}, time constant {math.exp(x[1]):.3g} s): "
                              "the data do not look like m q'' + b q' = u")
    r = sol.fun
    cov = _hac_cov(sol.jac, r)
    z = float(norm.ppf(0.5 + confidence / 2.0))
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    lk, lt = x[0], x[1]
    gain, tau = math.exp(lk), math.exp(lt)
    # log m = log tau - log K, log b = -log K
    sd_lm = math.sqrt(max(cov[0, 0] + cov[1, 1] - 2.0 * cov[0, 1], 0.0))
    ci = {
        "gain": (math.exp(lk - z * sd[0]), math.exp(lk + z * sd[0])),
        "time_constant": (math.exp(lt - z * sd[1]), math.exp(lt + z * sd[1])),
        "mass": (math.exp(lt - lk - z * sd_lm), math.exp(lt - lk + z * sd_lm)),
        "damping": (math.exp(-lk - z * sd[0]), math.exp(-lk + z * sd[0])),
    }
    fc = None
    if friction:
        fc = float(x[2])
        ci["friction"] = (fc - z * sd[2], fc + z * sd[2])
    for name, value in (("gain", gain), ("time_constant", tau)):
        lo, hi = ci[name]
        if not (math.isfinite(lo) and math.isfinite(hi)) or (hi - lo) / 2 > MAX_RELATIVE_CI * value:
            raise NotIdentifiable(
                f"too little excitation: the {name.replace('_', ' ')} is {value:.4g} but known "
                f"only to {lo:.3g}..{hi:.3g} ({100 * confidence:g}% interval, over "
                f"+-{100 * MAX_RELATIVE_CI:g}%); excite longer, harder, or over a wider band")
    used = np.concatenate([y[a:b] for a, b in segments])
    pred = np.full(n, np.nan)
    pred[np.concatenate([np.arange(a, b) for a, b in segments])] = used + r
    fitp = 100.0 * (1.0 - np.linalg.norm(r) / max(np.linalg.norm(used - used.mean()), 1e-300))
    dy = np.concatenate([np.diff(y[a:b]) for a, b in segments])
    dp = np.concatenate([np.diff(pred[a:b]) for a, b in segments])
    vfit = 100.0 * (1.0 - np.linalg.norm(dp - dy) / max(np.linalg.norm(dy - dy.mean()), 1e-300))
    return Fit(gain=gain, time_constant=tau, mass=tau / gain, damping=1.0 / gain, ci=ci,
               confidence=confidence, friction=fc, delay=d, fit_percent=float(fitp),
               velocity_fit_percent=float(vfit), residual_rms=float(np.sqrt(np.mean(r * r))),
               quantum=quantum, n=n, period=period, delay_ssr=ssr, predicted=pred,
               measured=y, segments=len(segments), used=int(used.size))
