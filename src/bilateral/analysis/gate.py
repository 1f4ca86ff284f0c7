"""The stability gate: the exact analysis decides before anything moves.

``gate`` gives the verdict on a configuration's period: refused at or above the exact T_max
of any mode (limits.py).  ``simulate`` and ``run`` both call ``gate_or_refuse`` before they
open a bus or a trace, and the daemon's ``ctl set`` gates a new value through gate_worker;
``bilateral analyze`` explains the same verdict at length (stability.analyze).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..config import Config
from ..errors import Refused
from .limits import Limit, limits
from .linear_loop import is_stable


@dataclass
class GateResult:
    ok: bool
    mode: str
    T_max: float
    margin: float        # 1 - T / T_max (negative: beyond the limit)
    message: str


def gate(cfg: Config, lims: dict[str, Limit] | None = None) -> GateResult:
    """Refuse a period at or above the exact T_max of any mode."""
    lims = lims or limits(cfg)
    worst = min(lims.values(), key=lambda lim: lim.T_max)
    T = cfg.period
    margin = 1.0 - T / worst.T_max if worst.T_max > 0 and not math.isinf(worst.T_max) else (
        1.0 if math.isinf(worst.T_max) else -math.inf)
    ok = T < worst.T_max and is_stable(worst.spectral_radius)
    if math.isinf(worst.T_max):
        text = (f"period {T * 1e3:g} ms: stable in every mode, no stability limit up to "
                f"{worst.scan[1] * 1e3:g} ms")
    elif worst.unstable_everywhere:
        kind = ("only marginally stable (an eigenvalue on the unit circle, e.g. Kp = 0 leaves "
                "a position free)" if abs(worst.spectral_radius - 1) < 1e-6 else "unstable")
        text = (f"period {T * 1e3:g} ms: mode {worst.mode} is {kind} at every period down "
                f"to {worst.scan[0] * 1e3:.3g} ms")
    else:
        rel = "below" if ok else "at or above"
        text = (f"period {T * 1e3:g} ms is {rel} the exact stability limit T_max = "
                f"{worst.T_max * 1e3:.4g} ms of mode {worst.mode} (margin {100 * margin:+.1f}%)")
    return GateResult(ok, worst.mode, worst.T_max, margin, text)



def gate_or_refuse(cfg: Config, allow_unstable: bool) -> GateResult:
    """The gate's verdict on cfg; raises Refused (exit 3) for an unstable period unless
    allow_unstable."""
    g = gate(cfg)
    if not g.ok and not allow_unstable:
        raise Refused(f"refused: {g.message}; see `bilateral analyze`, or pass "
                      "--allow-unstable to run it anyway")
    return g
