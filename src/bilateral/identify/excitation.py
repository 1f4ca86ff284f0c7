"""The excitation voltage of `bilateral identify`: a PRBS or a logarithmic chirp, as the
piecewise-linear table the loop reads (rt_ext/loop.c reads it at each sample instant k T).

A PRBS is a maximum-length sequence (scipy's ``max_len_seq``) of +-amplitude, each level held
a whole number of periods.  Its clock is the slowest such clock of at least 2.5 f_hi, which
keeps the band flat to within 2.4 dB (sinc^2 at f_hi = clock / 2.5; the config refuses an f_hi
over 0.4/period, where even one period a level could not), and its length the shortest whose
line spacing, clock / length, is at or below f_lo; it repeats over the run.  Level changes
fall half a period before a sample, so no sample instant sits on a jump.  A chirp sweeps f_lo
to f_hi over the run, one table point at each sample instant.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.signal import chirp, max_len_seq

from ..config.schema import Excitation

CLOCK_PER_F_HI = 2.5    # PRBS clock / f_hi
MAX_PRBS_BITS = 30


def prbs_layout(ex: Excitation, period: float) -> tuple[int, int]:
    """(hold, bits): periods each PRBS level is held, and the sequence's register length."""
    hold = max(1, math.floor(1.0 / (CLOCK_PER_F_HI * ex.f_hi * period)))
    length = 1.0 / (ex.f_lo * hold * period)          # levels for a line spacing of f_lo
    bits = min(MAX_PRBS_BITS, max(2, math.ceil(math.log2(length + 1.0))))
    return hold, bits


def samples(ex: Excitation, period: float, n: int, seed: int) -> np.ndarray:
    """The excitation at k T, k = 0..n-1 (V)."""
    if ex.type == "prbs":
        hold, bits = prbs_layout(ex, period)
        levels = -(-n // hold)
        rng = np.random.default_rng(seed if ex.seed is None else ex.seed)
        state = rng.integers(0, 2, bits, dtype=np.int8)
        if not state.any():
            state[0] = 1                 # the all-zero state is the one an LFSR never leaves
        seq, _ = max_len_seq(bits, state=state, length=levels)
        return np.repeat(ex.amplitude * (2.0 * seq - 1.0), hold)[:n]
    if ex.type == "chirp":
        t = np.arange(n) * period
        t1 = max(t[-1], period) if n else period
        return ex.amplitude * chirp(t, f0=ex.f_lo, t1=t1, f1=ex.f_hi, method="logarithmic",
                                    phi=-90.0)
    raise ValueError(f"unknown excitation {ex.type!r}")


def table(ex: Excitation, period: float, n: int, seed: int) -> tuple[list[float], list[float]]:
    """The loop's table (times, volts) whose value at each k T is samples()[k]."""
    u = samples(ex, period, n, seed)
    k = np.arange(n, dtype=np.float64)
    if ex.type == "chirp":
        return (k * period).tolist(), u.tolist()
    change = np.flatnonzero(u[1:] != u[:-1]) + 1        # first sample of each new level
    t = [0.0]
    f = [float(u[0])] if n else [0.0]
    for i in change:
        at = (float(i) - 0.5) * period
        t += [at, at]
        f += [float(u[i - 1]), float(u[i])]
    return t, f
