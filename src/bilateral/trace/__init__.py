"""MCAP traces of a run: the one import for writing, reading and the format.

``TraceWriter`` (``trace_writer``) writes a run; ``read_trace``, ``iter_rows`` and ``TraceScan``
(``trace_reader``) read it back, stepping over damage; the topics and schemas live in
``trace_format``.  This module gathers them, as ``can`` gathers python-can's pieces, so
callers never need to know which file a name lives in.
"""

from __future__ import annotations

from .format import LOG_SCHEMA, TOPICS, joint_sample_schema, loop_timing_schema
from .reader import ChunkInfo, Problem, Trace, TraceScan, iter_rows, read_trace
from .writer import TraceWriter  # re-exported

__all__ = [
    "TraceWriter",
    "Trace",
    "TraceScan",
    "Problem",
    "ChunkInfo",
    "read_trace",
    "iter_rows",
    "joint_sample_schema",
    "loop_timing_schema",
    "LOG_SCHEMA",
    "TOPICS",
]
