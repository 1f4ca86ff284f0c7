"""MCAP traces of a run: the one import for writing, reading and the format.

``TraceWriter`` (``writer``) writes a run; ``read_trace`` and ``iter_rows`` (``reader``) read
it back, through ``TraceScan`` (``scan``), which steps over damage and lists it as ``Problem``
and ``ChunkInfo`` records (``decode``); the topics and schemas live in ``format``.  This module
gathers them, as ``can`` gathers python-can's pieces, so callers never need to know which file
a name lives in.  ``check`` (``inspect --check``), ``recover`` (``inspect --recover``),
``diff`` (``inspect --against``) and ``staging`` are imported as modules where they are used.
"""

from __future__ import annotations

from .decode import ChunkInfo, Problem
from .format import LOG_SCHEMA, TOPICS, joint_sample_schema, loop_timing_schema
from .reader import Trace, iter_rows, read_trace
from .scan import TraceScan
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
