"""The faults the CAN drive emulator injects on request (``DriveEmulator.inject``, the control
socket's JSON objects; see ``control``).

``{"cmd": "drop", "node": N, "n": 3}``: do not send the next n TPDOs of node N;
``{"cmd": "delay", "node": N, "us": 500}``: send its TPDOs that long after the SYNC (0: on
time); ``{"cmd": "malformed", "node": N, "kind": "dlc", "n": 1, "dlc": 5}``: the next n TPDOs
with a wrong length, or ``"kind": "id"`` (``"id": 0x7FF``): their payload on a garbage id
instead; ``{"cmd": "overcurrent", "node": N}``: fault + EMCY 0x2310 (a fault reset clears it;
with ``"persist": true`` only after ``recover``); ``{"cmd": "silent", "node": N}``: the node
drops off the bus (no TPDO, heartbeat, EMCY or SDO; it hears nothing either, so its watchdog
runs out); ``{"cmd": "deaf", "node": N}``: it ignores RPDOs but goes on answering SYNC (its
watchdog trips in plain sight); ``{"cmd": "recover", "node": N}`` / ``{"cmd": "clear"}``: end
every injection on N / on all nodes.

The queries, answered by the emulator itself: ``counters`` (``{"counters": per node, "totals":
...}``), ``state`` (``{"nodes": {node: node_state}, "k": ..., "t": ...}``), ``stop``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

from .can_drive import CanDrive
from .control import int_arg, num_arg

__all__ = ["FAULT_COMMANDS", "QUERY_COMMANDS", "inject_fault"]

FAULT_COMMANDS = ("drop", "delay", "malformed", "overcurrent", "silent", "deaf", "recover",
                  "clear")
QUERY_COMMANDS = ("counters", "state", "stop")
DEFAULT_GARBAGE_ID = 0x7FF        # unused by the CiA 301 predefined connection set


def inject_fault(drives: Sequence[CanDrive], drive: Callable[[Any], CanDrive], cmd: str,
                 req: dict, now: float) -> None:
    """Apply fault command ``cmd`` (one of :data:`FAULT_COMMANDS`) with the arguments in
    ``req`` at wall time ``now``; ``drive(node)`` finds a node.  A bad argument raises
    ValueError (or KeyError, TypeError) before anything changes.  With the emulator's lock
    held."""
    if cmd in ("clear", "recover") and req.get("node") is None:
        for d in drives:
            d.recover(now)
        return
    d = drive(req.get("node"))
    if cmd == "drop":
        d.drop += int_arg(req, "n", 1, 0)
    elif cmd == "delay":
        d.delay_s = num_arg(req, "us", 0.0, 0.0) * 1e-6
    elif cmd == "malformed":
        kind = req.get("kind", "dlc")
        if kind == "dlc":
            spec = ("dlc", int_arg(req, "dlc", 5, 0, 7))
        elif kind == "id":
            spec = ("id", int_arg(req, "id", DEFAULT_GARBAGE_ID, 0, 0x7FF))
        else:
            raise ValueError(f"kind must be 'dlc' or 'id', not {kind!r}")
        d.malformed.extend([spec] * int_arg(req, "n", 1, 0))
    elif cmd == "overcurrent":
        persist = req.get("persist", False)
        if not isinstance(persist, bool):
            raise ValueError(f"persist must be true or false, got {persist!r}")
        d.overcurrent(persist, now)
    elif cmd == "deaf":
        d.deaf = True
    elif cmd == "silent":
        d.silent = True
        d.hb_due = math.inf
    else:  # recover, clear one node
        d.recover(now)
