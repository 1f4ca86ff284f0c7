"""Min/max decimation of sample rows, so a live view at ``live.rate`` still shows a one-period
spike.

Rows are binned by their period index: bin b holds k in [b N, (b + 1) N).  Each full bin becomes
two rows, its column-wise minimum (stamped with the bin's first k and t) and its column-wise
maximum (its last k and t): a plot of them draws the bin's envelope, which holds every sample
of the bin.  Within a run ``k``, ``t`` and ``overruns`` never decrease, so their minimum and
maximum are the first and last sample's.  A k that goes back (the drive emulator's next
session starts again at 0) ends the stream before it: its last bin goes out as it is, and
binning starts afresh, so two sessions never share a bin.  The bit words (``fault``,
``lost``) are OR-ed over the bin into both rows, so a fault of one period shows whichever row
a client looks at.  NaN (the true plant state on hardware) is skipped unless the whole bin is
NaN.

Bins are fixed by k, not by how the drain happens to batch the ring, so the same run gives the
same live rows; a partial bin is held until its last period arrives (or :meth:`flush`).

Not real-time code: it runs on the drain thread (and on the emulator's publisher thread).
"""

from __future__ import annotations

import math

import numpy as np

from .. import record

__all__ = ["Decimator", "bin_periods"]

_BIT_WORDS = ("fault", "lost")


def bin_periods(period: float, rate: float) -> int:
    """Periods per bin for at most ``rate`` messages a topic a second: 1 (every sample, as it
    is) when the loop runs no faster than that, else enough for two rows a bin to stay within
    it."""
    f_loop = 1.0 / period
    if f_loop <= rate:
        return 1
    return max(2, math.ceil(2.0 * f_loop / rate - 1e-9))


class Decimator:
    """Row batches in, decimated rows out (``push``); one instance per stream of rows."""

    def __init__(self, n_bin: int):
        if n_bin < 1:
            raise ValueError(f"a bin holds at least one period, got {n_bin}")
        self.n_bin = int(n_bin)
        self._k = record.index("k")
        self._bits = [record.index(f) for f in _BIT_WORDS]
        self._held: np.ndarray | None = None   # the rows of the bin not yet complete

    def push(self, rows: np.ndarray) -> np.ndarray:
        """The decimated rows that ``rows`` (period order) complete, oldest first."""
        if self.n_bin == 1 or not len(rows):
            return rows if self.n_bin == 1 else rows[:0]
        if self._held is not None:
            rows = np.concatenate([self._held, rows])
            self._held = None
        k = rows[:, self._k]
        back = np.flatnonzero(k[1:] < k[:-1]) + 1     # where a new session begins
        out = []
        for part in np.split(rows, back)[:-1]:
            out.append(self._envelope(part))           # the old session, ended: all of it
        last = rows[back[-1]:] if len(back) else rows
        b = last[:, self._k].astype(np.int64) // self.n_bin
        # the last bin may be incomplete: hold it unless its last period is here
        last_full = (int(last[-1, self._k]) + 1) % self.n_bin == 0
        cut = len(last) if last_full else int(np.searchsorted(b, b[-1]))
        if cut < len(last):
            self._held = last[cut:].copy()
        out.append(self._envelope(last[:cut]))
        return np.concatenate(out) if len(out) > 1 else out[0]

    def flush(self) -> np.ndarray:
        """The envelope of the bin held back (at the end of a run)."""
        held, self._held = self._held, None
        if held is None:
            return np.empty((0, 0))
        return self._envelope(held)

    def _envelope(self, rows: np.ndarray) -> np.ndarray:
        """Two rows a bin of ``rows`` (non-decreasing k)."""
        if not len(rows):
            return rows
        b = rows[:, self._k].astype(np.int64) // self.n_bin
        starts = np.flatnonzero(np.r_[True, b[1:] != b[:-1]])
        lo = np.fmin.reduceat(rows, starts, axis=0)
        hi = np.fmax.reduceat(rows, starts, axis=0)
        for c in self._bits:
            words = np.bitwise_or.reduceat(rows[:, c].astype(np.uint64), starts)
            lo[:, c] = hi[:, c] = words.astype(np.float64)
        out = np.empty((2 * len(starts), rows.shape[1]))
        out[0::2], out[1::2] = lo, hi
        return out
