"""Two traces compared sample by sample: HIL against sim, or before against after a change.

Periods are matched by their index k, not by position in the file or by time: a hardware
run's clock is not a simulation's, and a dropped period must not shift every later one.
Both files stream in step, so the comparison runs in the memory of a few chunks.

For every field the report gives the largest difference, where it is (k and t in the first
trace), both values there, and the first period that differs.  NaN equals NaN (hardware
traces carry NaN for the plant's truth); NaN against a number is an infinite difference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import record, trace

# Fields that differ between any two real-time runs: reported, not counted as a difference.
TIMING_FIELDS = ("wake_latency_ns", "compute_ns")


@dataclass
class FieldDiff:
    name: str
    max_abs: float = 0.0
    k: int | None = None
    t: float | None = None
    a: float | None = None
    b: float | None = None
    first_k: int | None = None
    n_differ: int = 0

    def to_dict(self) -> dict:
        return {"field": self.name, "max_abs_diff": _finite_or_str(self.max_abs), "k": self.k,
                "t": self.t, "a": _finite_or_str(self.a), "b": _finite_or_str(self.b),
                "first_k": self.first_k, "periods_differ": self.n_differ}


def _finite_or_str(x):
    # JSON has no NaN/Infinity: spell them
    if x is None or (isinstance(x, float) and math.isfinite(x)):
        return x
    return str(x)


@dataclass
class Comparison:
    a: str
    b: str
    tolerance: float
    matched: int = 0
    only_a: int = 0
    only_b: int = 0
    fields: list[FieldDiff] = field(default_factory=list)
    joints: tuple[int, int] = (0, 0)

    @property
    def differing(self) -> list[FieldDiff]:
        return [f for f in self.fields if f.n_differ]

    @property
    def same(self) -> bool:
        """Equal within the tolerance on every field but the timing ones, period for period."""
        return (self.only_a == 0 and self.only_b == 0 and self.matched > 0
                and self.joints[0] == self.joints[1]
                and not any(f.n_differ for f in self.fields
                            if f.name.split("[")[0] not in TIMING_FIELDS))

    def to_dict(self) -> dict:
        return {"a": self.a, "b": self.b, "tolerance": self.tolerance,
                "periods_matched": self.matched, "periods_only_in_a": self.only_a,
                "periods_only_in_b": self.only_b, "same": self.same,
                "joints": list(self.joints),
                "fields": [f.to_dict() for f in self.fields]}

    def lines(self) -> list[str]:
        out = [f"compare   {self.a}  vs  {self.b}: {self.matched} periods matched by k, "
               f"{self.only_a} only in the first, {self.only_b} only in the second"]
        if self.joints[0] != self.joints[1]:
            out.append(f"          DIFFERENT JOINT COUNTS: {self.joints[0]} vs {self.joints[1]}; "
                       f"only joint(s) 0..{min(self.joints) - 1} compared")
        diff = self.differing
        if not self.matched:
            out.append("          no period is in both traces: nothing to compare")
            return out
        if not diff:
            out.append(f"          every field equal over the matched periods (tolerance "
                       f"{self.tolerance:g})"
                       + ("" if self.same else "; the traces still differ (see above)"))
            return out
        same = len(self.fields) - len(diff)
        out.append(f"          {len(diff)} fields differ, {same} equal (tolerance "
                   f"{self.tolerance:g}); largest difference per field:")
        w = max(len(f.name) for f in diff)
        for f in diff:
            tag = "  (timing: expected to differ)" if f.name in TIMING_FIELDS else ""
            out.append(f"          {f.name:<{w}}  {f.max_abs:<11.4g} at k {f.k} (t {f.t:.6g} s): "
                       f"{f.a:.10g} vs {f.b:.10g}; first at k {f.first_k}, "
                       f"{f.n_differ} periods{tag}")
        return out


class _Stream:
    """A trace's rows with a cursor, pulling chunks as the other side needs them.

    Blocks are kept as a list and joined only when taken, so a side that runs ahead of the
    other costs its blocks once, not a re-copy per chunk.
    """

    def __init__(self, path):
        self.it = iter(trace.iter_rows(path))
        self.blocks: list[np.ndarray] = []
        self.done = False
        self.ik = record.index("k")
        self.n_rows = 0

    def fill(self) -> bool:
        for block in self.it:
            if len(block):
                self.blocks.append(block)
                self.n_rows += len(block)
                return True
        self.done = True
        return False

    def empty(self) -> bool:
        return not self.blocks

    def last_k(self) -> float:
        return self.blocks[-1][-1, self.ik] if self.blocks else -math.inf

    def first_k(self) -> float:
        return self.blocks[0][0, self.ik] if self.blocks else math.inf

    def take(self, upto: float) -> np.ndarray:
        """Every buffered row with k <= upto, removed from the buffer."""
        out = []
        while self.blocks and self.blocks[0][-1, self.ik] <= upto:
            out.append(self.blocks.pop(0))
        if self.blocks and self.blocks[0][0, self.ik] <= upto:
            b = self.blocks[0]
            i = int(np.searchsorted(b[:, self.ik], upto, side="right"))
            out.append(b[:i])
            self.blocks[0] = b[i:]
        if not out:
            return np.empty((0, self.blocks[0].shape[1] if self.blocks else 0))
        return out[0] if len(out) == 1 else np.concatenate(out)

    def drop_rest(self) -> int:
        """Count (and discard) everything left: rows with no partner in the other trace."""
        n = sum(len(b) for b in self.blocks)
        self.blocks = []
        for block in self.it:
            n += len(block)
        self.done = True
        return n


def compare(path_a, path_b, tolerance: float = 0.0) -> Comparison:
    if not (tolerance >= 0 and math.isfinite(tolerance)):
        raise ValueError(f"tolerance must be finite and >= 0, got {tolerance!r}")
    a, b = _Stream(path_a), _Stream(path_b)
    a.fill()
    b.fill()
    for s_, p in ((a, path_a), (b, path_b)):
        if s_.empty():
            raise ValueError(f"{p}: the trace holds no complete period")
    na = (a.blocks[0].shape[1] - len(record.HEADER)) // (2 * len(record.JOINT))
    nb = (b.blocks[0].shape[1] - len(record.HEADER)) // (2 * len(record.JOINT))
    cmp = Comparison(str(path_a), str(path_b), tolerance, joints=(na, nb))
    n = min(na, nb)  # the joints both have are compared; the rest is reported as missing
    names = record.column_names(n)
    cols_a = [_col(name, na) for name in names]
    cols_b = [_col(name, nb) for name in names]
    cmp.fields = [FieldDiff(name) for name in names]
    ik, it = record.index("k"), record.index("t")
    def prune() -> None:
        # rows before the other side's first k have no partner (k only grows in a trace):
        # count them now, so a late-starting trace does not hold the other in memory
        if not a.empty() and not b.empty():
            if a.first_k() < b.first_k():
                cmp.only_a += len(a.take(b.first_k() - 0.5))
            elif b.first_k() < a.first_k():
                cmp.only_b += len(b.take(a.first_k() - 0.5))

    while True:
        # bring both sides to the same k: a side that ends before the other's next row has
        # no partner there, whatever comes later
        prune()
        while not a.done and a.last_k() < b.last_k():
            a.fill()
            prune()
        while not b.done and b.last_k() < a.last_k():
            b.fill()
            prune()
        upto = min(a.last_k(), b.last_k())
        if a.done and b.done:
            upto = math.inf
        sa, sb = a.take(upto), b.take(upto)
        _update(cmp, sa, sb, cols_a, cols_b, ik, it)
        if a.empty() and a.done:
            cmp.only_b += b.drop_rest()
            break
        if b.empty() and b.done:
            cmp.only_a += a.drop_rest()
            break
        if a.empty() and not a.fill():
            continue
        if b.empty():
            b.fill()
    return cmp


def _col(name: str, n_joints: int) -> int:
    if "." not in name:
        return record.index(name)
    side, rest = name.split(".", 1)
    f, j = rest[:-1].split("[")
    return record.index(f, side, int(j), n_joints)


def _update(cmp: Comparison, sa, sb, cols_a, cols_b, ik, it) -> None:
    if not len(sa) and not len(sb):
        return
    k, ia, ib = np.intersect1d(sa[:, ik], sb[:, ik], assume_unique=True, return_indices=True)
    cmp.only_a += len(sa) - len(k)
    cmp.only_b += len(sb) - len(k)
    cmp.matched += len(k)
    if not len(k):
        return
    A = sa[ia][:, cols_a]
    B = sb[ib][:, cols_b]
    with np.errstate(invalid="ignore", over="ignore"):
        d = np.abs(A - B)
    nan_a, nan_b = np.isnan(A), np.isnan(B)
    d[nan_a & nan_b] = 0.0
    d[nan_a ^ nan_b] = math.inf
    # the same infinity on both sides is no difference; opposite ones are
    d[np.isnan(d)] = math.inf
    d[(A == B)] = 0.0
    over = d > cmp.tolerance
    any_over = over.any(axis=0)
    t = sa[ia][:, it]
    for c in np.flatnonzero(any_over):
        f = cmp.fields[c]
        col_over = over[:, c]
        f.n_differ += int(col_over.sum())
        if f.first_k is None:
            f.first_k = int(k[np.argmax(col_over)])
        i = int(np.argmax(d[:, c]))
        if d[i, c] > f.max_abs or f.k is None:
            f.max_abs, f.k, f.t = float(d[i, c]), int(k[i]), float(t[i])
            f.a, f.b = float(A[i, c]), float(B[i, c])
