"""Two traces compared sample by sample: HIL against sim, or before against after a change.

Periods are matched by their index k, not by position in the file or by time: a hardware
run's clock is not a simulation's, and a dropped period must not shift every later one.
Both files stream in step, so the comparison runs in the memory of a few chunks.

For every field the report gives the largest difference, where it is (k and t in the first
trace), both values there, and the first period that differs.  NaN equals NaN; NaN against a
number is an infinite difference.

Which fields are compared (``fields``):

* ``"present"`` (the default): every field, except the plant's truth (``q``, ``v``, ``f_ext``,
  ``f_star``) where one trace has none of it: a trace from a bus carries NaN there in every
  period, so a HIL trace against its simulation compares what both actually recorded.  The
  fields left out are listed with the reason.  A measured or computed field that is NaN
  throughout one trace is still a difference: a sensor that delivered nothing is news;
* ``"measured"``: every field but the truth ones, whatever the traces hold;
* ``"all"``: every field; a NaN truth against a simulated one differs everywhere;
* a list of names: record fields (``q_meas``: both sides, every joint) or columns
  (``slave.command[0]``, ``k``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .. import record, trace

# Fields that differ between any two real-time runs: reported, not counted as a difference.
TIMING_FIELDS = ("wake_latency_ns", "compute_ns")
# The plant's truth and the exogenous force: only a simulation knows them (NaN on a bus).
TRUTH_FIELDS = ("q", "v", "f_ext", "f_star")
SELECTIONS = ("present", "measured", "all")


class FieldsError(ValueError):
    """A field selection that names no field of the traces."""


def select_columns(spec, n_joints: int) -> list[str]:
    """The column names that ``spec`` (``"present"``, ``"measured"``, ``"all"``, or a list or a
    comma-separated string of field and column names) names; ``present`` starts from all of
    them and leaves out the absent truth later.  ValueError names an unknown name."""
    names = record.column_names(n_joints)
    if spec is None or spec in ("present", "all"):
        return names
    if spec == "measured":
        return [n for n in names if _base(n) not in TRUTH_FIELDS]
    items = [x.strip() for x in (spec.split(",") if isinstance(spec, str) else spec)]
    items = [x for x in items if x]
    if not items:
        raise FieldsError("no field named; give present, measured, all or field names")
    out: list[str] = []
    for item in items:
        if item in names:
            match = [item]
        elif item in record.JOINT:
            match = [n for n in names if _base(n) == item]
        else:
            raise FieldsError(f"unknown field {item!r}: a record field ("
                             + ", ".join(record.HEADER + record.JOINT)
                             + f") or a column such as slave.command[0] (joints 0..{n_joints - 1})")
        out += [m for m in match if m not in out]
    return [n for n in names if n in out]   # record order


def _base(name: str) -> str:
    """``slave.q_meas[0]`` -> ``q_meas``; header fields are their own base."""
    return name.split(".", 1)[-1].split("[")[0]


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
    selection: str = "present"
    # (column, why) of each field not compared: absent truth, or not selected
    left_out: list[tuple[str, str]] = field(default_factory=list)
    # while comparing: per trace, which compared columns held any number in a matched period
    seen: list[np.ndarray] | None = field(default=None, repr=False)

    @property
    def differing(self) -> list[FieldDiff]:
        return [f for f in self.fields if f.n_differ]

    @property
    def same(self) -> bool:
        """Equal within the tolerance on every compared field but the timing ones, period
        for period."""
        return (self.only_a == 0 and self.only_b == 0 and self.matched > 0
                and self.joints[0] == self.joints[1]
                and not any(f.n_differ for f in self.fields
                            if f.name.split("[")[0] not in TIMING_FIELDS))

    def to_dict(self) -> dict:
        return {"a": self.a, "b": self.b, "tolerance": self.tolerance,
                "periods_matched": self.matched, "periods_only_in_a": self.only_a,
                "periods_only_in_b": self.only_b, "same": self.same,
                "joints": list(self.joints), "selection": self.selection,
                "fields_compared": len(self.fields),
                "left_out": [{"field": n, "why": why} for n, why in self.left_out],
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
        out += _left_out_lines(self.left_out)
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


def _left_out_lines(left_out) -> list[str]:
    if not left_out:
        return []
    # grouped by reason, fields named once per base name: "q, v (master, slave)"
    groups: dict[str, list[str]] = {}
    for name, why in left_out:
        groups.setdefault(why, []).append(name)
    out = []
    for why, names in groups.items():
        bases: dict[str, list[str]] = {}
        for n in names:
            bases.setdefault(_base(n), []).append(n)
        text = ", ".join(b if len(ns) > 1 else ns[0] for b, ns in bases.items())
        out.append(f"          left out ({len(names)} columns): {text}: {why}")
    return out


def compare(path_a, path_b, tolerance: float = 0.0, fields="present") -> Comparison:
    """Compare two traces period by period; ``fields`` as in the module docstring."""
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
    n = min(na, nb)  # the joints both have are compared; the rest is reported as missing
    label = fields if isinstance(fields, str) and fields in SELECTIONS else (
        ",".join(fields) if not isinstance(fields, str) else fields)
    cmp = Comparison(str(path_a), str(path_b), tolerance, joints=(na, nb), selection=label)
    names = select_columns(fields, n)
    chosen = set(names)
    cmp.left_out = [(c, f"not selected (--fields {label})")
                    for c in record.column_names(n) if c not in chosen]
    cols_a = [_col(name, na) for name in names]
    cols_b = [_col(name, nb) for name in names]
    cmp.fields = [FieldDiff(name) for name in names]
    # which columns hold any number, per trace, over the matched periods
    cmp.seen = [np.zeros(len(names), bool), np.zeros(len(names), bool)]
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
    if fields == "present" or fields is None:
        _leave_out_absent_truth(cmp)
    cmp.seen = None
    return cmp


def _leave_out_absent_truth(cmp: Comparison) -> None:
    assert cmp.seen is not None  # compare() fills it in before it calls this
    keep, gone = [], []
    for f, seen_a, seen_b in zip(cmp.fields, *cmp.seen, strict=True):
        if _base(f.name) in TRUTH_FIELDS and not (seen_a and seen_b):
            where = " and ".join(p for p, s in ((cmp.a, seen_a), (cmp.b, seen_b)) if not s)
            gone.append((f.name, f"NaN in every matched period of {where} (no plant truth: "
                                 "a trace from a bus); --fields all compares them"))
        else:
            keep.append(f)
    cmp.fields = keep
    cmp.left_out = gone + cmp.left_out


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
    assert cmp.seen is not None  # compare() fills it in before it calls this
    cmp.seen[0] |= ~np.isnan(A).all(axis=0)
    cmp.seen[1] |= ~np.isnan(B).all(axis=0)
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
