"""`bilateral hil --live`: the emulated drives' side of the rig as a Foxglove live view.

Every plant cycle (a SYNC on CAN, a cyclic frame on EtherCAT) leaves one sample of what the
drives see: the plant's true position and velocity, the encoder register, the force sensor
in plant units, the output each drive applies, the external and exogenous forces.  It is
published on ``/master`` and ``/slave`` with the trace's schema (``bilateral/JointSample``),
so the shipped layout's plots of those topics work; the controller's fields (measured
position, velocity estimate, eq. 18's output, the passivity terms) are NaN, since the drive
side does not know them, and there is no ``/loop/timing``: the loop runs in the controller's
process.

The samples wait in a bounded queue (CAN: a deque the SYNC path appends to; EtherCAT: the C
frame thread's ring, ``EcatSlaves.samples``), and a thread of this module takes them every
:data:`FEED_INTERVAL_S` and hands them to the server.  A full queue drops the oldest
(CAN) or the newest (EtherCAT) samples: the drives never wait for a viewer.
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Any

import numpy as np

from .. import record
from ..config import Config
from ..live import LiveOptions
from ..live.server import LiveStream

__all__ = ["FEED_INTERVAL_S", "LiveFeed", "SAMPLE_QUEUE"]

FEED_INTERVAL_S = 0.01
SAMPLE_QUEUE = 8192   # plant cycles held for the feed: 8 s at 1 kHz


class LiveFeed:
    """The live view of an emulator.  ``start(source)``: ``source`` is a callable returning
    the record rows that arrived since it was last called (:func:`can_source`,
    :func:`ecat_source`)."""

    def __init__(self, cfg: Config, opts: LiveOptions, name: str):
        # binds the port now (Busy / BadInput), before the caller opens its bus
        self.stream = LiveStream(cfg, opts.host, opts.port, name=name,
                                 topics=("master", "slave"))
        self._source: Any = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bilateral-hil-live",
                                        daemon=True)

    @property
    def url(self) -> str:
        return self.stream.url

    def start(self, source) -> LiveFeed:
        self._source = source
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(FEED_INTERVAL_S):
            rows = self._source()
            if len(rows):
                self.stream.rows(rows)

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5)
        if self._thread.is_alive():
            self.stream.server.stop()   # the feed is stuck in the SDK: no flush beside it
        else:
            self.stream.close()


def can_source(cfg: Config, plant: Any):
    """The CAN emulator's samples: its plant (``plant_drive.DrivenPlant``) appends each
    cycle's readings and outputs to ``plant.live``; this turns them into record rows."""
    from .plant_drive import READINGS_PER_DRIVE

    n = cfg.joints
    q: deque = deque(maxlen=SAMPLE_QUEUE)
    plant.live = q
    stride = record.stride(n)
    fs = cfg.sensors.force
    scale = fs.sensitivity if fs is not None else 1.0
    cols = {f: np.array([record.index(f, side, j, n) for side in record.SIDES for j in range(n)])
            for f in record.JOINT}
    nan_fields = ("q_meas", "v_est", "tau", "energy", "damping")

    def take() -> np.ndarray:
        got = []
        while True:
            try:
                got.append(q.popleft())
            except IndexError:
                break
        rows = np.zeros((len(got), stride))
        if not got:
            return rows
        rows[:, record.index("k")] = [g[0] for g in got]
        rows[:, record.index("t")] = [g[1] for g in got]
        r = np.array([g[2] for g in got]).reshape(len(got), 2 * n, READINGS_PER_DRIVE)
        u = np.array([g[3] for g in got])
        # _rt.Plant.sense: encoder register, force sensor (V), q, v, f_ext, f*
        rows[:, cols["enc_reg"]] = r[:, :, 0]
        rows[:, cols["f_meas"]] = r[:, :, 1] * scale if fs is not None else r[:, :, 1]
        rows[:, cols["q"]] = r[:, :, 2]
        rows[:, cols["v"]] = r[:, :, 3]
        rows[:, cols["f_ext"]] = r[:, :, 4]
        rows[:, cols["f_star"]] = r[:, :, 5]
        rows[:, cols["command"]] = u
        rows[:, cols["applied"]] = u
        for f in nan_fields:
            rows[:, cols[f]] = np.nan
        return rows

    return take


def ecat_source(cfg: Config, seg: Any):
    """The EtherCAT emulator's samples: the C frame thread's ring (``sample_ring``)."""
    stride = record.stride(cfg.joints)
    buf = np.empty(4096 * stride)

    def take() -> np.ndarray:
        parts = []
        while True:
            n = seg.samples(buf)
            if not n:
                break
            parts.append(buf[: n * stride].reshape(n, stride).copy())
        return np.concatenate(parts) if parts else np.empty((0, stride))

    return take
