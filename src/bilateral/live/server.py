"""The live stream: a Foxglove WebSocket server (the official ``foxglove-sdk``) publishing a
run's ``/master``, ``/slave``, ``/loop/timing`` and ``/events`` with the trace's own schemas and
encodings (``trace.encoding``), so the shipped layout works live unchanged.

Who calls what: :meth:`LiveStream.rows` and :meth:`LiveStream.event` are called by one
thread, the feeder (the run's drain thread; the emulator's publisher thread), never by the
real-time thread.  The SDK queues each message for each client (``live.backlog`` of them) and
drops a client's oldest data message when its queue is full, so a client that stops reading
loses its own messages and never makes the feeder wait.  Nothing is encoded while no client
subscribes.

The SDK's ``log`` holds the GIL for about 1.4 us per subscribed client and message, so many
clients would take the feeder's time (the drain also writes the trace and beats the loop's
heartbeat).  The view therefore has a budget: past :data:`BUDGET` of the feeder's time in a
second, the rest of that second's samples are not sent (counted in ``skipped``), and the view
says so once on ``/events``.  Each client costs the server at most ``live.backlog`` queued
messages (about 200 bytes each for one joint).
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Sequence

import numpy as np

from ..config import Config
from ..errors import BadInput, Busy
from ..trace.encoding import RowEncoder, log_payload
from ..trace.format import (
    JOINT_SCHEMA_NAME,
    LOG_SCHEMA,
    LOG_SCHEMA_NAME,
    TIMING_SCHEMA_NAME,
    TOPICS,
    joint_sample_schema,
    loop_timing_schema,
    time_ns,
)
from .decimate import Decimator, bin_periods

__all__ = ["LiveStream"]

ALL_TOPICS = ("master", "slave", "timing", "events")
BUDGET = 0.2          # s of the feeder's time a second the view may take
STOP_TIMEOUT_S = 2.0  # how long close() waits for the server to stop


class LiveStream:
    """A Foxglove WebSocket server on ``host:port`` for the rows of ``cfg``'s loop.

    ``topics``: which of master, slave, timing, events to publish (the drive emulator has no
    loop timing).  ``control``: a ``live.control.LiveControl`` (parameters and the e-stop
    service), or None for a view only.  Binding fails with :class:`Refused`, before the
    caller has touched anything: :class:`Busy` when the port is taken, :class:`BadInput` for an
    address that cannot be bound."""

    def __init__(self, cfg: Config, host: str, port: int, *, name: str,
                 topics: Sequence[str] = ALL_TOPICS, control=None):
        import foxglove
        from foxglove.websocket import Capability

        self.cfg = cfg
        self.ctx = ctx = foxglove.Context()
        caps, services, listener = [], [], None
        if control is not None:
            caps = [Capability.Parameters, Capability.Services]
            services = control.services()
            listener = control
        try:
            self.server = foxglove.start_server(
                name=name, host=host, port=port, context=ctx, capabilities=caps,
                server_listener=listener, supported_encodings=["json"], services=services,
                message_backlog_size=cfg.live.backlog)
        except RuntimeError as e:
            why = str(e).removeprefix("FoxgloveError: ")
            if "in use" in why:
                raise Busy(f"--live {host}:{port}: {why} (another run's live view? "
                           "--live PORT for a second one)") from None
            raise BadInput(f"--live {host}:{port}: {why}") from None
        if control is not None:
            control.attach(self.server)
        self.host, self.port = host, self.server.port
        n = cfg.joints
        joint = foxglove.Schema(name=JOINT_SCHEMA_NAME, encoding="ros1msg",
                                data=joint_sample_schema(n).encode())
        timing = foxglove.Schema(name=TIMING_SCHEMA_NAME, encoding="ros1msg",
                                 data=loop_timing_schema().encode())
        log = foxglove.Schema(name=LOG_SCHEMA_NAME, encoding="jsonschema",
                              data=json.dumps(LOG_SCHEMA).encode())
        specs = {"master": (joint, "ros1"), "slave": (joint, "ros1"),
                 "timing": (timing, "ros1"), "events": (log, "json")}
        self.channels = {
            t: foxglove.Channel(TOPICS[t], schema=specs[t][0], message_encoding=specs[t][1],
                                context=ctx)
            for t in topics}
        self._samples = [self.channels.get(t) for t in ("master", "slave", "timing")]
        self.encoder = RowEncoder(n)
        self.decimator = Decimator(bin_periods(cfg.period, cfg.live.rate))
        self.published = 0        # sample messages handed to the SDK (per topic)
        self.skipped = 0          # sample rows not sent: the budget was spent
        self._window = time.monotonic()
        self._spent = 0.0
        self._said_skip = False

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def rows(self, rows: np.ndarray) -> None:
        """A batch of the loop's rows (period order), decimated to ``live.rate``."""
        self._send(self.decimator.push(rows))

    def event(self, t: float, level: str, message: str) -> None:
        ch = self.channels.get("events")
        if ch is not None and ch.has_sinks():
            ns = time_ns(t)
            ch.log(log_payload(ns, level, message), log_time=ns)

    def _send(self, rows: np.ndarray) -> None:
        live = [ch for ch in self._samples if ch is not None and ch.has_sinks()]
        if not len(rows) or not live:
            return
        t0 = time.monotonic()
        if t0 - self._window >= 1.0:
            self._window, self._spent = t0, 0.0
        if self._spent > BUDGET:
            self.skipped += len(rows)
            if not self._said_skip:
                self._said_skip = True
                self.event(float(rows[-1, 1]), "warning",
                           f"live view: over its budget of {BUDGET:g} s a second (too many "
                           "clients?): samples are being skipped")
            return
        payloads = self.encoder.payloads(rows)
        ns = np.rint(rows[:, 1] * 1e9).astype(np.int64).tolist()
        for ch, data in zip(self._samples, payloads, strict=True):
            if ch is None or ch not in live:
                continue
            for i, t_ns in enumerate(ns):
                ch.log(data[i].tobytes(), log_time=t_ns)
        self.published += len(rows)
        self._spent += time.monotonic() - t0

    def close(self, timeout: float = STOP_TIMEOUT_S) -> bool:
        """Publish the bin held back, then stop the server (its clients are disconnected).
        False if the server had not stopped after ``timeout`` s: the SDK's stop waits for a
        TCP connection that never finished its handshake (a port scan, `nc`), so it goes on,
        on a daemon thread, and this run ends anyway."""
        try:
            tail = self.decimator.flush()
            if tail.size:
                self._send(tail)
        finally:
            stopper = threading.Thread(target=self.server.stop, name="bilateral-live-stop",
                                       daemon=True)
            stopper.start()
            stopper.join(timeout)
        return not stopper.is_alive()
