"""Sample rows to the payloads of ``/master``, ``/slave`` and ``/loop/timing``, and events to
``/events``'s JSON: the one encoding both the trace writer and the live stream use, so a live
client decodes exactly what the trace holds.

Real-time safety: none of this is on the real-time path (the drain thread and the writer's
caller run it).
"""

from __future__ import annotations

import json

import numpy as np

from .. import record
from .format import (
    HEADER_FIELDS,
    JOINT_FIELDS,
    LEVELS,
    ROS1_NUMPY,
    joint_sample_schema,
    loop_timing_schema,
    schema_dtype,
)


class RowEncoder:
    """Fills ros1 payload arrays (``JointSample`` per side, ``LoopTiming``) from record rows.

    The destinations are structured arrays of :attr:`joint_payload` / :attr:`timing_payload`,
    possibly views into a bigger record array (the writer's message records), so a batch is
    encoded without a copy."""

    def __init__(self, n_joints: int):
        self.n_joints = n = int(n_joints)
        self.stride = record.stride(n)
        self.joint_payload = schema_dtype(joint_sample_schema(n))
        self.timing_payload = schema_dtype(loop_timing_schema())
        self._cols = {
            side: {f: np.array([record.index(f, side, j, n) for j in range(n)])
                   for f in record.JOINT}
            for side in record.SIDES
        }
        self._hcols = {f: record.index(f) for f in record.HEADER}

    def fill(self, rows: np.ndarray, master: np.ndarray, slave: np.ndarray,
             timing: np.ndarray) -> None:
        """Encode ``rows`` ((n, stride) float64) into the three payload arrays (length n).
        Integer fields that a cast would change are refused (ValueError), never wrapped."""
        for f in record.HEADER:
            name, typ, _ = HEADER_FIELDS[f]
            timing[name] = exact(rows[:, self._hcols[f]], typ, f)
        k = timing["k"]
        for data, side in ((master, "master"), (slave, "slave")):
            data["k"] = k
            for f in record.JOINT:
                name, typ, _ = JOINT_FIELDS[f]
                cols = rows[:, self._cols[side][f]]
                data[name] = cols if typ == "float64" else exact(cols, typ, f"{side}.{f}")

    def payloads(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``rows`` as three new payload arrays (master, slave, timing); ``a[i].tobytes()`` is
        message i's ros1 payload."""
        n = len(rows)
        out = (np.empty(n, self.joint_payload), np.empty(n, self.joint_payload),
               np.empty(n, self.timing_payload))
        self.fill(rows, *out)
        return out


def exact(values: np.ndarray, typ: str, what: str) -> np.ndarray:
    """``values`` cast to the ros1 integer type, refusing anything the cast would change."""
    dt = np.dtype(ROS1_NUMPY[typ])
    if dt.kind == "f":
        return values
    with np.errstate(invalid="ignore", over="ignore"):
        out = values.astype(dt)
        ok = np.array_equal(out.astype(np.float64), values)
    if not ok:
        raise ValueError(f"{what} must hold integers representable as {typ}")
    return out


def log_payload(ns: int, level: str, message: str, name: str = "bilateral") -> bytes:
    """The ``foxglove.Log`` JSON of an event at ``ns`` (ValueError for an unknown level)."""
    try:
        lvl = LEVELS[level.lower()]
    except (KeyError, AttributeError):
        raise ValueError(f"level must be one of {', '.join(LEVELS)}, got {level!r}") from None
    return json.dumps(
        {"timestamp": {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000},
         "level": lvl, "message": str(message), "name": str(name), "file": "", "line": 0},
        separators=(",", ":"), ensure_ascii=False).encode()
