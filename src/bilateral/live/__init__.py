"""Watching the rig live: a Foxglove WebSocket stream of a run (``bilateral run --live``) or
of the emulated drives (``bilateral hil --live``), and, with ``--live-control``, the live
gains and an e-stop from the Foxglove app (docs/live.md).

``server.LiveStream`` is the server and its channels (the trace's topics, schemas and
encodings); ``decimate`` the min/max decimation to ``live.rate``; ``control`` the parameters
and the e-stop service; ``address`` the ``[HOST:]PORT`` of the command line.  The stream is
fed from the drain thread, never the real-time one.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["LiveOptions"]


@dataclass(frozen=True)
class LiveOptions:
    """What the command line asked of the live view."""

    host: str
    port: int
    control: bool = False
    token: str | None = None
