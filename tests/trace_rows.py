"""Synthetic record rows for the trace tests: every field over the whole range its
record.py meaning allows, so a writer or reader that narrows a type shows it."""

from __future__ import annotations

import numpy as np

from bilateral import record

CONFIG = dict(config_name="paper-simulation", config_hash="sha256:abc123",
              config_yaml="period: 0.001\ngains: {Kp: 1.0}\n")


def make_rows(n_joints: int, n_rows: int, seed: int = 0, *, k0: int = 0, dt: float = 1e-3,
              jitter: bool = False) -> np.ndarray:
    """Rows with every field in the range its record.py meaning allows."""
    rng = np.random.default_rng(seed)
    rows = rng.normal(scale=10.0, size=(n_rows, record.stride(n_joints)))
    k = k0 + np.arange(n_rows)
    steps = rng.uniform(0.2, 3.0, n_rows) * dt if jitter else np.full(n_rows, dt)
    rows[:, record.index("k")] = k
    rows[:, record.index("t")] = np.cumsum(steps) - steps[0] + k0 * dt
    rows[:, record.index("wake_latency_ns")] = rng.integers(-2**40, 2**40, n_rows)
    rows[:, record.index("compute_ns")] = rng.integers(0, 2**40, n_rows)
    rows[:, record.index("overruns")] = rng.integers(0, 2**52, n_rows)
    rows[:, record.index("fault")] = rng.integers(0, 2**32, n_rows)
    rows[:, record.index("state")] = rng.integers(0, 256, n_rows)
    rows[:, record.index("delay_forward")] = rng.integers(0, 2**32, n_rows)
    rows[:, record.index("delay_backward")] = rng.integers(0, 2**32, n_rows)
    rows[:, record.index("lost")] = rng.integers(0, 4, n_rows)
    for side in record.SIDES:
        for j in range(n_joints):
            rows[:, record.index("enc_reg", side, j, n_joints)] = rng.integers(0, 2**32, n_rows)
    # Hardware rows carry NaN for the simulation-only fields; they must survive bit for bit.
    rows[rng.random(n_rows) < 0.1, record.index("q", "master", 0, n_joints)] = np.nan
    return rows


def bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a).view(np.uint64)
