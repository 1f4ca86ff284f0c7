"""What a trace file holds: topics, ros1 schemas, record layouts, shared helpers.

A trace holds, per control period, one ``/master`` and one ``/slave`` message
(``bilateral/JointSample``) and one ``/loop/timing`` message (``bilateral/LoopTiming``), all
three ``ros1``-encoded so Foxglove plots them without plugins while every payload stays a
fixed-size little-endian struct that numpy reads in bulk.  Events go to ``/events`` as
JSON ``foxglove.Log``.  The resolved config is the ``config`` metadata record, the caller's run
summary the ``summary`` record written at close.  The writer (``writer``, ``container``) and
the readers (``decode``, ``scan``, ``indexed``) all take the layout from here, so they cannot
disagree on it.  Names without a leading underscore are shared by the package's modules; what
callers outside the package use is re-exported by its ``__init__``.
"""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np
from mcap.data_stream import RecordBuilder

from .. import record

MAGIC = b"\x89MCAP0\r\n"
# the file's last bytes: the footer record (opcode, length, 20-byte body), then the magic
FOOTER_TAIL = 9 + 20 + len(MAGIC)
LIBRARY = "bilateral.trace/1"

TOPICS = {"master": "/master", "slave": "/slave", "timing": "/loop/timing", "events": "/events"}
JOINT_SCHEMA_NAME = "bilateral/JointSample"
TIMING_SCHEMA_NAME = "bilateral/LoopTiming"
LOG_SCHEMA_NAME = "foxglove.Log"

# Message field name, ros1 type and unit comment for every record.py field.  Names are what a
# Foxglove user sees in the plot panel, so they spell out what the short record names mean.
JOINT_FIELDS = {
    "q": ("position", "float64", "rad: true plant position (simulation only, NaN on hardware)"),
    "v": ("velocity", "float64", "rad/s: true plant velocity (simulation only)"),
    "q_meas": ("position_measured", "float64", "rad: unwrapped measured position"),
    "v_est": ("velocity_estimate", "float64", "rad/s: velocity the controller used"),
    "enc_reg": ("encoder_count", "uint32", "counts: raw encoder counter register, after wrap"),
    "tau": ("controller_output", "float64",
            "plant input units (V on the rig): eq. 18 output before saturation"),
    "command": ("command", "float64", "plant input units (V on the rig): after saturation"),
    "applied": ("applied", "float64",
                "plant input units (V on the rig): command acting on the plant this period"),
    "f_ext": ("external_force", "float64",
              "plant force units: true external force at the sample (operator or wall)"),
    "f_meas": ("measured_force", "float64",
               "plant force units: force sensor reading converted to plant units"),
    "f_star": ("exogenous_force", "float64",
               "plant force units: exogenous force F*(t), the operator profile on the master"),
    "energy": ("passivity_energy", "float64",
               "plant input units x rad: the passivity observer, the far side's input energy "
               "as received minus this side's output energy (0 without controller.passivity)"),
    "damping": ("passivity_damping", "float64",
                "plant input units x s/rad: the passivity controller's damping this period"),
}
HEADER_FIELDS = {
    "k": ("k", "uint64", "period index"),
    "t": ("t", "float64", "s: sample time (virtual in lock-step, monotonic in real time)"),
    "wake_latency_ns": ("wake_latency_ns", "int64", "ns: how late the loop woke this period"),
    "compute_ns": ("compute_ns", "int64", "ns: read, update and write time"),
    "overruns": ("overruns", "uint64", "count: cumulative overruns"),
    "fault": ("fault", "uint32", "fault word, bit set; 0 means none"),
    "state": ("state", "uint8", "loop lifecycle state code"),
    "delay_forward": ("delay_forward", "uint32",
                      "samples: age of the master's sample the slave used, the delay applied"),
    "delay_backward": ("delay_backward", "uint32",
                       "samples: age of the slave's sample the master used, the delay applied"),
    "lost": ("lost", "uint8",
             "bits: 1 this period's master packet was lost, 2 the slave's"),
}
# Header fields a trace written before they existed lacks: read as NaN, not as damage.
OPTIONAL_HEADER = ("delay_forward", "delay_backward", "lost")
OPTIONAL_JOINT = ("energy", "damping")
# A field added to record.py must get a message field here, or traces would drop it silently.
if set(JOINT_FIELDS) != set(record.JOINT) or set(HEADER_FIELDS) != set(record.HEADER):
    raise RuntimeError("bilateral.trace field tables are out of step with bilateral.record")

ROS1_NUMPY = {
    "bool": "u1", "uint8": "u1", "int8": "i1", "uint16": "<u2", "int16": "<i2",
    "uint32": "<u4", "int32": "<i4", "uint64": "<u8", "int64": "<i8",
    "float32": "<f4", "float64": "<f8",
}

LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}
LEVEL_NAMES = {v: k for k, v in LEVELS.items()}
LEVEL_NAMES[0] = "unknown"

# foxglove.Log as Foxglove's JSON schema defines it (the core fields; Foxglove recognises the
# schema by its name, the text documents the payload).
LOG_SCHEMA = {
    "title": "foxglove.Log",
    "description": "A log message",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
            },
            "description": "Timestamp of log message",
        },
        "level": {
            "title": "foxglove.LogLevel",
            "description": "Log level",
            "oneOf": [
                {"title": "UNKNOWN", "const": 0, "description": "Unknown log level"},
                {"title": "DEBUG", "const": 1, "description": "Debug log level"},
                {"title": "INFO", "const": 2, "description": "Info log level"},
                {"title": "WARNING", "const": 3, "description": "Warning log level"},
                {"title": "ERROR", "const": 4, "description": "Error log level"},
                {"title": "FATAL", "const": 5, "description": "Fatal log level"},
            ],
        },
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}

RESERVED_METADATA = ("config", "summary")

# Message record prefix, see the MCAP spec: opcode, record length, channel id, sequence,
# log_time, publish_time.  Kept as a numpy dtype so a batch of messages is one array.
_MSG_HEADER = [("op", "u1"), ("len", "<u8"), ("chan", "<u2"), ("seq", "<u4"),
               ("log_time", "<u8"), ("publish_time", "<u8")]
MSG_HEADER_SIZE = 31
INDEX_ENTRY = np.dtype([("log_time", "<u8"), ("offset", "<u8")])
LEN_BYTES = np.arange(1, 9)  # where a record's u64 length sits after its opcode
REC_HEAD = np.dtype([("op", "u1"), ("len", "<u8"), ("chan", "<u2")])  # a message's first bytes
HEAD_BYTES = np.arange(REC_HEAD.itemsize)


# ----------------------------------------------------------------------------------- schemas


def joint_sample_schema(n_joints: int) -> str:
    """ros1msg text of ``bilateral/JointSample`` for ``n_joints`` joints."""
    lines = [
        f"# One side (master or slave) of one control period, {n_joints} joint(s).",
        "# Fixed-length arrays, indexed by joint.",
        "# period index; joins /master, /slave and /loop/timing",
        "uint64 k",
    ]
    for f in record.JOINT:
        name, typ, comment = JOINT_FIELDS[f]
        lines += [f"# {comment}", f"{typ}[{n_joints}] {name}"]
    return "\n".join(lines) + "\n"


def loop_timing_schema() -> str:
    """ros1msg text of ``bilateral/LoopTiming``."""
    lines = ["# Timing and status of one control period."]
    for f in record.HEADER:
        name, typ, comment = HEADER_FIELDS[f]
        lines += [f"# {comment}", f"{typ} {name}"]
    return "\n".join(lines) + "\n"


_FIELD_RE = re.compile(r"(\w+)(?:\[(\d+)\])?\s+(\w+)")


def schema_dtype(text: str) -> np.dtype:
    """Payload dtype of a flat ros1msg schema with scalars and fixed arrays only.

    The reader derives the layout from the schema stored in the file rather than from this
    module's tables, so a trace decodes by what it says it contains.
    """
    fields: list[tuple[Any, ...]] = []
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        m = _FIELD_RE.fullmatch(line)
        if m is None or m.group(1) not in ROS1_NUMPY:
            raise ValueError(f"unsupported ros1msg field in trace schema: {raw!r}")
        typ, count, name = m.groups()
        if count is None:
            fields.append((name, ROS1_NUMPY[typ]))
        else:
            fields.append((name, ROS1_NUMPY[typ], (int(count),)))
    return np.dtype(fields)


def payload_dtype(schema_name: str, text: str) -> np.dtype:
    """Payload dtype of a JointSample or LoopTiming schema, checked to hold every field the
    rows need (a schema damaged in the file must not pass for a valid one)."""
    dt = schema_dtype(text)
    if schema_name == JOINT_SCHEMA_NAME:
        need = {"k"} | {name for f, (name, _, _) in JOINT_FIELDS.items()
                        if f not in OPTIONAL_JOINT}
        shapes = {dt[name].shape for name, _, _ in JOINT_FIELDS.values()
                  if name in (dt.names or ())}
        if len(shapes) != 1 or len(next(iter(shapes))) != 1:
            raise ValueError(f"{schema_name} schema has joint fields of different lengths")
    else:
        need = {name for f, (name, _, _) in HEADER_FIELDS.items() if f not in OPTIONAL_HEADER}
    missing = need - set(dt.names or ())
    if missing:
        raise ValueError(f"{schema_name} schema lacks {', '.join(sorted(missing))}")
    return dt


def record_dtype(payload: np.dtype) -> np.dtype:
    return np.dtype(_MSG_HEADER + [("data", payload)])


def record_bytes(rec) -> bytes:
    b = RecordBuilder()
    rec.write(b)
    return b.end()


def time_ns(t: float) -> int:
    t = float(t)
    if not math.isfinite(t) or t < 0:
        raise ValueError(f"trace time must be finite and >= 0, got {t!r}")
    return round(t * 1e9)


def json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"summary value of type {type(o).__name__} is not JSON serialisable")

