"""Recovery of what a damaged trace still holds: ``inspect --recover``.

``recover`` checks the damaged file (``check``), then writes every period and event the
sequential read recovered, with the metadata that survived and an account of what was lost,
to a new, complete, indexed trace with ``TraceWriter``, and checks that one too.
"""

from __future__ import annotations

import os

import numpy as np

from .. import record
from .check import CheckReport, check, check_with_scan, k_ranges
from .scan import TraceScan
from .writer import TraceWriter

__all__ = ["recover"]

_T = record.index("t")
_K = record.index("k")


def _loss_text(rep: CheckReport) -> str:
    lost = []
    if rep.k_gaps:
        ranges, n_more = k_ranges(rep.k_gaps)
        more = f" and {n_more} more ranges" if n_more else ""
        lost.append(f"{rep.periods_missing} periods (k {ranges}{more})")
    if rep.periods_expected is not None:
        outside = rep.periods_expected - rep.periods - rep.periods_missing
        if outside > 0:
            lost.append(f"{outside} periods before k {rep.k_first} or after k {rep.k_last} "
                        f"(its Statistics count {rep.periods_expected})")
    elif rep.k_first:
        lost.append(f"{rep.k_first} periods before k {rep.k_first} (every run starts at k 0)")
    if rep.metadata_lost:
        lost.append("metadata record(s) " + ", ".join(rep.metadata_lost))
    if rep.bad_chunks:
        lost.append(f"{len(rep.bad_chunks)} unreadable chunk(s) at byte(s) "
                    + ", ".join(str(b.offset) for b in rep.bad_chunks[:8])
                    + (" ..." if len(rep.bad_chunks) > 8 else ""))
    if rep.truncated_at is not None:
        after = (f" after k {rep.k_last} (t {rep.t_last:.6g} s)" if rep.k_last is not None
                 else "")
        lost.append(f"whatever followed{after}: the file is cut off at byte {rep.truncated_at}")
    elif not rep.data_end:
        lost.append("whatever the writer had not yet written (it never closed the file)")
    return "; ".join(lost) if lost else "nothing"


def recover(path, out_path, *, verify: bool = True) -> CheckReport:
    """Write every period and event ``path`` still holds to a new, complete trace.

    The new file keeps the config and other metadata records and the run summary when they
    survived, adds a ``recovery`` metadata record and one event saying what was lost, and is
    closed properly, so it is indexed and checks clean (``verify`` re-checks it and raises
    ``RuntimeError`` if not).  Returns the report on the damaged file.
    """
    path, out_path = os.fspath(path), os.fspath(out_path)
    if os.path.abspath(path) == os.path.abspath(out_path):
        raise ValueError("recover needs an output path other than the damaged file")
    rep, sc = check_with_scan(path)
    if sc.n_joints is None:
        raise ValueError(f"{path}: no bilateral/JointSample channel survived; nothing to recover")
    lost = _loss_text(rep)
    source = os.path.basename(path)
    meta = dict(sc.metadata)
    meta["recovery"] = {
        "source": source,
        "source_bytes": str(rep.size),
        "source_damaged": str(rep.damaged).lower(),
        "lost": lost,
        "problems": "\n".join(str(p) for p in rep.problems),
    }
    events = sorted(sc.events, key=lambda e: e["t"])
    cfg = sc.config
    with TraceWriter(out_path, n_joints=sc.n_joints, config_name=cfg.get("name", ""),
                     config_hash=cfg.get("hash", ""), config_yaml=cfg.get("yaml", ""),
                     metadata=meta) as w:
        first = True
        i = 0

        def log(e: dict) -> None:
            level = e["level"] if e["level"] in ("debug", "info", "warning", "error",
                                                  "fatal") else "info"
            w.log(e["t"], level, e["message"], e["name"] or "bilateral")

        # A second pass for the rows: the first one (inside check_with_scan) kept only their
        # digests, so memory stays at one chunk however long the run.
        written = np.zeros(0, bool)   # by k: a period seen twice (a duplicated chunk) once
        for rows in TraceScan(path):
            k = rows[:, _K].astype(np.int64)
            if len(k) and k.max() >= len(written):
                grown = max(int(k.max()) + 1, 2 * len(written))
                written = np.concatenate([written, np.zeros(grown - len(written), bool)])
            fresh = ~written[k] if len(k) else np.zeros(0, bool)
            _, first_of = np.unique(k, return_index=True)
            once = np.zeros(len(k), bool)
            once[first_of] = True
            keep = fresh & once
            written[k[keep]] = True
            rows = rows[keep]
            if not len(rows):
                continue
            if first:
                first = False
                t0 = float(rows[0, _T]) if len(rows) else 0.0
                w.log(min(t0, events[0]["t"]) if events else t0,
                      "warning" if rep.damaged else "info",
                      (f"recovered from damaged trace {source}: lost {lost}" if rep.damaged
                       else f"copied from trace {source}, which checked clean"),
                      "bilateral.trace.check")
            t = rows[:, _T]
            start = 0
            ordered = len(t) < 2 or bool(np.all(np.diff(t) >= 0))
            # Each event goes in before the first period at or after its time, as it was
            # logged in the run.
            while i < len(events) and ordered and events[i]["t"] <= t[-1]:
                cut = int(np.searchsorted(t, events[i]["t"], "left"))
                if cut > start:
                    w.write(rows[start:cut])
                    start = cut
                log(events[i])
                i += 1
            w.write(rows[start:])
        if first:
            w.log(events[0]["t"] if events else 0.0, "warning",
                  f"recovered from damaged trace {source}: no complete period survived; "
                  f"lost {lost}", "bilateral.trace.check")
        for e in events[i:]:
            log(e)
        w.close(sc.summary)
    if verify:
        out = check(out_path)
        if out.damaged:
            raise RuntimeError(f"recovered trace {out_path} does not check clean:\n"
                               + "\n".join(out.lines()))
    return rep
