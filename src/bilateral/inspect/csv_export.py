"""One CSV row per period, streamed: `bilateral inspect --csv`."""

from __future__ import annotations

import math

import numpy as np

from .. import record


class CsvExport:
    """One CSV row per period with every record field, streamed as the batches pass.

    Floats are written as Python's shortest round-trip repr, so reading the CSV back gives
    the trace's values bit for bit; integer fields are written as integers, NaN as ``nan``.
    """

    INTEGER = frozenset({"k", "wake_latency_ns", "compute_ns", "overruns", "fault", "state",
                         "enc_reg"})

    def __init__(self, out, n_joints: int):
        self.file = open(out, "w", newline="")  # noqa: SIM115 - close() closes it
        names = record.column_names(n_joints)
        self.int_cols = [i for i, n in enumerate(names)
                         if n.split("[")[0].split(".")[-1] in self.INTEGER]
        self.file.write(",".join(names) + "\n")

    def update(self, rows: np.ndarray) -> None:
        vals = rows.tolist()
        ints = self.int_cols
        lines = []
        for r in vals:
            for i in ints:
                x = r[i]
                if x == x and abs(x) != math.inf:
                    r[i] = int(x)
            lines.append(",".join(map(repr, r)))
        lines.append("")
        self.file.write("\n".join(lines))

    def close(self) -> None:
        self.file.close()
