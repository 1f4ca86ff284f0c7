"""The samples a fit reads: the applied voltage and the measured position of one drive, from
a run's records or a trace's.

The fit takes the samples as contiguous, so they end at the first fault (after it the loop
holds zero command, which says nothing of the motor) and at the first gap in k (a damaged
chunk the trace reader stepped over).  A sample's instant is its scheduled time t plus how
late the loop woke for it (wake_latency_ns; both 0 and k T in lock-step).  Where the step
between two instants is off the period by half a period or more (a real-time wake-up late on
a loaded host, a skipped deadline), the drive held its command for longer than the model
assumes: the later sample starts a new stretch (``breaks``), which the fit gives a start
state of its own.  A trace whose instants step by other than its config's period is refused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .. import record
from ..config import Config
from ..config.schema import MAX_IDENTIFY_PERIODS
from ..errors import BadInput

MAX_FIT_PERIODS = MAX_IDENTIFY_PERIODS   # of a trace: the longest identification run
PERIOD_TOLERANCE = 0.01                  # of the period: the sample instants' median step
HEADER_FIELDS = ("k", "t", "fault", "wake_latency_ns")
FIELDS = ("q_meas", "applied", "f_meas")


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
    stopped: str | None       # what ended the usable data, and when
    total: int                # rows before truncation
    truncated: str | None = None  # what of a longer trace was read
    breaks: np.ndarray = field(default_factory=lambda: np.empty(0, dtype=np.int64))
    damage: str | None = None     # what the trace reader stepped over

    @property
    def off_period(self) -> int:
        """Late periods: samples whose step from the one before is half a period off."""
        return int(self.breaks.size)


def quantum(cfg: Config) -> float | None:
    enc = cfg.sensors.encoder
    return 2.0 * math.pi / enc.counts_per_rev if enc is not None else None


def _check_target(cfg: Config, side: str, joint: int) -> None:
    if side not in record.SIDES:
        raise BadInput(f"--side must be master or slave, got {side!r}")
    if not 0 <= joint < cfg.joints:
        raise BadInput(f"--joint {joint}: the config has {cfg.joints} joint(s)")


def from_rows(rows: np.ndarray, cfg: Config, side: str, joint: int,
              with_force: bool | None = None) -> Samples:
    """Samples of a run's rows (record.py's layout)."""
    _check_target(cfg, side, joint)
    n = cfg.joints
    cols = {f: rows[:, record.index(f)] for f in HEADER_FIELDS}
    cols.update({f: rows[:, record.index(f, side, joint, n)] for f in FIELDS})
    return from_columns(cols, cfg, side, joint, with_force)


def from_columns(cols: dict[str, np.ndarray], cfg: Config, side: str, joint: int,
                 with_force: bool | None = None) -> Samples:
    """``with_force`` None: add the measured force where a force sensor exists and the run
    was not an identification (in one nothing but noise touches the handle)."""
    from ..rt import faults

    k, t, fault = cols["k"], cols["t"], cols["fault"]
    total = k.size
    end, stopped = total, None
    bad = np.flatnonzero(~np.isfinite(fault) | (fault != 0))
    if bad.size:
        end = int(bad[0])
        word = fault[end]
        what = (faults.describe(int(word)) if math.isfinite(word) and 0 < word < 2**32
                else f"a fault word that is no fault word ({word!r})")
        stopped = f"the loop faulted at t = {t[end]:.3f} s (k {int(k[end])}): {what}"
    gap = np.flatnonzero(np.diff(k[:end]) != 1)
    if gap.size:
        end = int(gap[0]) + 1
        stopped = (f"the samples stop being contiguous after k {int(k[end - 1])} (next k "
                   f"{k[end]:.0f}): a stretch the trace lost")
    instant = t[:end] + 1e-9 * np.nan_to_num(cols["wake_latency_ns"][:end])
    dt = np.diff(instant)
    if dt.size:
        step = float(np.median(dt))
        if not abs(step - cfg.period) <= PERIOD_TOLERANCE * cfg.period:
            raise BadInput(f"the samples are {step:.6g} s apart, the config's period "
                           f"{cfg.period:g} s: they are not this config's")
    breaks = np.flatnonzero(~(np.abs(dt - cfg.period) < 0.5 * cfg.period)) + 1
    if with_force is None:
        with_force = cfg.identify is None and cfg.sensors.force is not None
    applied = np.array(cols["applied"][:end], dtype=np.float64)
    u = applied + cols["f_meas"][:end] if with_force else applied
    return Samples(u=u, applied=applied, y=np.array(cols["q_meas"][:end], dtype=np.float64),
                   period=cfg.period, quantum=quantum(cfg), side=side, joint=joint,
                   with_force=with_force, stopped=stopped, total=total, breaks=breaks)


def from_trace(path, side: str | None, joint: int | None,
               with_force: bool | None = None) -> tuple[Samples, Config]:
    """A trace's samples and its embedded config.  The side and joint default to the
    trace's identify section, and to the master's joint 0 without one.  The rows stream
    past (trace.TraceScan) and only the seven columns a fit reads of the first
    MAX_FIT_PERIODS periods are kept (56 MB, and a copy while they are put together)."""
    from .. import config as config_mod
    from ..trace.scan import TraceScan

    def embedded(sc) -> Config:
        text = sc.config.get("yaml", "")
        if not text:
            # another writer's file may put the config after the samples: a whole first
            # pass finds it there
            first = TraceScan(path)
            for _ in first.blocks():
                pass
            text = first.config.get("yaml", "")
        if not text:
            raise BadInput(f"{path}: the trace embeds no config, so its period and encoder "
                           "are unknown")
        return config_mod.load_text(text, f"{path} (embedded config)")

    sc = TraceScan(path)
    cfg: Config | None = None
    kept: list[np.ndarray] = []
    n_rows = 0
    more = False
    idx: list[int] = []
    try:
        for block in sc.blocks():
            if not idx:
                cfg = embedded(sc)
                if cfg.joints != sc.n_joints:
                    raise BadInput(f"{path}: the embedded config has {cfg.joints} joint(s), "
                                   f"the samples {sc.n_joints}")
                ident = cfg.identify
                side = side or (ident.side if ident else "master")
                joint = joint if joint is not None else (ident.joint if ident else 0)
                _check_target(cfg, side, joint)
                idx = [record.index(f) for f in HEADER_FIELDS]
                idx += [record.index(f, side, joint, cfg.joints) for f in FIELDS]
            if n_rows >= MAX_FIT_PERIODS:
                more = True
                break
            take = block[:MAX_FIT_PERIODS - n_rows, idx]
            kept.append(take)
            n_rows += take.shape[0]
            more = more or take.shape[0] < block.shape[0]
    except (OSError, ValueError) as e:
        raise BadInput(f"{path}: cannot read the trace: {e}") from None
    if cfg is None or side is None or joint is None:
        raise BadInput(f"{path}: no bilateral samples in this file")
    names = (*HEADER_FIELDS, *FIELDS)
    cols = np.concatenate(kept) if kept else np.empty((0, len(names)))
    del kept
    k = cols[:, 0]
    if k.size > 1 and np.any(k[1:] < k[:-1]):     # a foreign writer's split periods
        cols = cols[np.argsort(k, kind="stable")]
    out = from_columns({n: cols[:, i] for i, n in enumerate(names)}, cfg, side, joint,
                       with_force)
    if more:
        out.truncated = f"the first {MAX_FIT_PERIODS:,} periods of a longer trace"
    if sc.problems:
        out.damage = (f"the trace reader stepped over {len(sc.problems)} damaged stretch(es): "
                      f"{sc.problems[0].what}")
    return out, cfg
