"""The stability gate: the exact analysis decides before anything moves.

``simulate`` and ``run`` both call ``gate_or_refuse`` before they open a bus or a trace;
``bilateral analyze`` explains the same verdict at length.
"""

from __future__ import annotations

from ..config import Config
from ..errors import Refused
from . import stability


def gate_or_refuse(cfg: Config, allow_unstable: bool) -> stability.GateResult:
    """The gate's verdict on cfg; raises Refused (exit 3) for an unstable period unless
    allow_unstable."""
    g = stability.gate(cfg)
    if not g.ok and not allow_unstable:
        raise Refused(f"refused: {g.message}; see `bilateral analyze`, or pass "
                      "--allow-unstable to run it anyway")
    return g
