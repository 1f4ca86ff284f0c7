"""The trace reader: record rows, events and metadata back from an MCAP file.

``read_trace`` reads a whole trace and ``iter_rows`` streams it chunk by chunk, both through
``TraceScan`` (``scan``), which steps over damage: a file that lost its summary in a crash, a
chunk failing its CRC, a corrupted record length, a file cut off mid-chunk.  What was stepped
over is listed in ``Trace.problems``; ``bilateral.trace.check`` reports it in full.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from .. import record
from .decode import Problem
from .scan import TraceScan


@dataclass
class Trace:
    """A trace read back: rows as record.py lays them out, plus events and metadata."""

    n_joints: int
    rows: np.ndarray
    events: list[dict] = field(default_factory=list)
    config_name: str = ""
    config_hash: str = ""
    config_yaml: str = ""
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    summary: dict | None = None
    complete: bool = True  # False when the file has no footer (the writer never closed it)
    problems: list[Problem] = field(default_factory=list)  # damage the reader stepped over

    def column(self, field: str, side: str | None = None, joint: int = 0) -> np.ndarray:
        return self.rows[:, record.index(field, side, joint, self.n_joints)]


def iter_rows(path) -> Iterator[np.ndarray]:
    """Row blocks of a trace, one per chunk, for summaries in bounded memory.

    Damaged parts are skipped; use ``TraceScan`` directly to learn what was skipped.
    """
    yield from TraceScan(path).blocks()


def read_trace(path) -> Trace:
    """Read a whole trace, stepping over damage (listed in ``Trace.problems``).

    Also reads a file whose writer never closed it (``complete`` False).
    """
    sc = TraceScan(path)
    blocks = list(sc.blocks())
    if sc.n_joints is None:
        raise ValueError(f"{sc.path}: no bilateral/JointSample channel in this file")
    stride = record.stride(sc.n_joints)
    rows = np.concatenate(blocks) if blocks else np.empty((0, stride))
    # Periods a foreign writer split across chunks are rebuilt at the end (join_periods),
    # after the chunks that held theirs whole: put every period back in k order.
    k = rows[:, record.index("k")]
    if len(k) > 1 and np.any(k[1:] < k[:-1]):
        rows = rows[np.argsort(k, kind="stable")]
    return Trace(
        n_joints=sc.n_joints,
        rows=rows,
        events=sc.events,
        config_name=sc.config.get("name", ""),
        config_hash=sc.config.get("hash", ""),
        config_yaml=sc.config.get("yaml", ""),
        metadata=sc.metadata,
        summary=sc.summary,
        complete=sc.complete,
        problems=sc.problems,
    )
