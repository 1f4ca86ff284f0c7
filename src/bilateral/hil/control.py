"""The emulators' control server: fault injection from another process, as JSON lines on a Unix
stream socket (``bilateral hil --control PATH``), e.g. ``{"cmd": "drop", "node": 2, "n": 3}``.

The socket is ``rt.control_server.JsonLineServer`` (mode 0600, one selector thread, bounded
lines); each request goes to the emulator's ``inject`` (see ``DriveEmulator.inject`` for the
commands), which answers ``{"ok": ...}``.  The argument checks every emulator's commands share
are here too.
"""

from __future__ import annotations

import math
from typing import Any, Protocol

from ..rt.control_server import JsonLineServer

__all__ = ["ControlServer", "Injectable", "int_arg", "num_arg"]


class Injectable(Protocol):
    def inject(self, req: dict) -> dict: ...


class ControlServer(JsonLineServer):
    """The control socket at ``path`` for ``emu``; served from a daemon thread until
    :meth:`close`."""

    def __init__(self, emu: Injectable, path: str):
        self.emu = emu
        super().__init__(path, emu.inject, mode=0o600, name="hil-control")


def int_arg(req: dict, key: str, default: int, lo: int, hi: int | None = None) -> int:
    """``req[key]`` (or ``default``), an integer in lo..hi; ValueError names the key."""
    v: Any = req.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or v != int(v):
        raise ValueError(f"{key} must be an integer, got {v!r}")
    v = int(v)
    if v < lo or (hi is not None and v > hi):
        raise ValueError(f"{key} must be in {lo}..{hi if hi is not None else ''}, got {v}")
    return v


def num_arg(req: dict, key: str, default: float, lo: float) -> float:
    """``req[key]`` (or ``default``), a finite number >= lo; ValueError names the key."""
    v = req.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < lo:
        raise ValueError(f"{key} must be a number >= {lo:g}, got {v!r}")
    return float(v)
