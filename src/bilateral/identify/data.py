"""The samples a fit reads: the applied voltage and the measured position of one drive, from
a run's records or a trace's, up to the first fault (after it the loop holds zero command,
which says nothing of the motor)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import record
from ..config import Config
from ..errors import BadInput


@dataclass
class Samples:
    u: np.ndarray             # V over each period (the applied column), + the measured force
    applied: np.ndarray       # the applied column alone
    y: np.ndarray             # rad, measured (unwrapped encoder) position
    period: float
    quantum: float | None     # rad a count; None: no encoder
    side: str
    joint: int
    with_force: bool          # the measured external force is part of u
    stopped: str | None       # the fault that ended the usable data, and when
    total: int                # rows before truncation


def quantum(cfg: Config) -> float | None:
    enc = cfg.sensors.encoder
    return 2.0 * math.pi / enc.counts_per_rev if enc is not None else None


def from_rows(rows: np.ndarray, cfg: Config, side: str, joint: int,
              with_force: bool | None = None) -> Samples:
    """``with_force`` None: add the measured force where a force sensor exists and the run
    was not an identification (in one nothing but noise touches the handle)."""
    from ..rt import faults

    if side not in record.SIDES:
        raise BadInput(f"--side must be master or slave, got {side!r}")
    if not 0 <= joint < cfg.joints:
        raise BadInput(f"--joint {joint}: the config has {cfg.joints} joint(s)")
    n = cfg.joints

    def col(name: str) -> np.ndarray:
        return rows[:, record.index(name, side, joint, n)]

    fault = rows[:, record.index("fault")]
    bad = np.flatnonzero(fault != 0)
    stopped = None
    end = rows.shape[0]
    if bad.size:
        end = int(bad[0])
        k = end
        stopped = (f"the loop faulted at t = {rows[k, record.index('t')]:.3f} s (k {k}): "
                   f"{faults.describe(int(fault[k]))}")
    if with_force is None:
        with_force = cfg.identify is None and cfg.sensors.force is not None
    applied = col("applied")[:end].copy()
    u = applied + col("f_meas")[:end] if with_force else applied
    return Samples(u=u, applied=applied, y=col("q_meas")[:end].copy(), period=cfg.period,
                   quantum=quantum(cfg), side=side, joint=joint, with_force=with_force,
                   stopped=stopped, total=rows.shape[0])


def from_trace(path, side: str | None, joint: int | None,
               with_force: bool | None = None) -> tuple[Samples, Config]:
    """A trace's samples and its embedded config.  The side and joint default to the
    trace's identify section, and to the master's joint 0 without one."""
    from .. import config as config_mod
    from ..trace import read_trace

    try:
        tr = read_trace(path)
    except (OSError, ValueError) as e:
        raise BadInput(f"{path}: cannot read the trace: {e}") from None
    if not tr.config_yaml:
        raise BadInput(f"{path}: the trace embeds no config, so its period and encoder are "
                       "unknown")
    cfg = config_mod.load_text(tr.config_yaml, f"{path} (embedded config)")
    ident = cfg.identify
    side = side or (ident.side if ident else "master")
    joint = joint if joint is not None else (ident.joint if ident else 0)
    return from_rows(tr.rows, cfg, side, joint, with_force), cfg
