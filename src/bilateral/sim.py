"""Lock-step simulation: the C loop (or its Python twin) on a virtual clock, in batches.

Batches keep memory flat however long the run, and let the caller stream every batch to a
trace and a summary as it comes.  The loop itself never sees Python between periods of a
batch: ``Loop.run`` releases the GIL and runs the whole batch in C.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from . import bus, model, record, reference
from .config import Config

BATCH = 4096


def make_loop(cfg: Config, impl: str = "c"):
    """The loop for cfg: ``impl`` is "c" (bilateral._rt) or "python" (the twin)."""
    spec = model.loop_spec(cfg)
    if impl == "c":
        from . import _rt

        return _rt.Loop(spec)
    if impl == "python":
        return reference.Loop(spec)
    raise ValueError(f"impl must be 'c' or 'python', not {impl!r}")


def batches(cfg: Config, impl: str = "c", n_periods: int | None = None,
            batch: int = BATCH) -> Iterator[np.ndarray]:
    """Yield the run's record rows, ``batch`` periods at a time.

    Each yielded array is fresh (the caller may keep it)."""
    loop = make_loop(cfg, impl)
    total = cfg.n_periods if n_periods is None else n_periods
    stride = record.stride(cfg.joints)
    drv = bus.driver(cfg)
    if drv.real_bus and impl != "c":
        raise ValueError(f"the {drv.name} driver runs in the C loop only")
    drives = drv.attach(cfg, loop, lockstep=True)
    try:
        done = 0
        while done < total:
            n = min(batch, total - done)
            out = np.empty((n, stride))
            loop.run(out, n)
            done += n
            yield out
    finally:
        if drives is not None:
            drives.release()
            drives.close()


def run(cfg: Config, impl: str = "c", n_periods: int | None = None) -> np.ndarray:
    """All rows of a run as one (periods, stride) array."""
    parts = list(batches(cfg, impl, n_periods))
    if not parts:
        return np.empty((0, record.stride(cfg.joints)))
    return np.concatenate(parts)
