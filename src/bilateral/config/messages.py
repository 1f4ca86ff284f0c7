"""How a message names a key path and quotes what the user wrote: one short line each, however
long or strange the value (a 5000-digit integer, a foreign object from load_dict)."""

from __future__ import annotations

from typing import Any

from .origins import Key


def _dotted(path: Key) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "<root>"


def _short(text: str, limit: int = 40) -> str:
    """repr of a user's text, cut to ``limit`` characters: messages stay one short line."""
    text = repr(text[: limit + 1])
    return text if len(text) <= limit else text[: limit - 4] + "...'"


def _got(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, dict):
        return "a mapping"
    if isinstance(v, (list, tuple)):
        return "a list"
    if isinstance(v, int) and v.bit_length() > 128:
        # repr of a 5000-digit int is a ValueError past Python's int-string limit
        return f"an integer of {v.bit_length()} bits"
    if isinstance(v, str):
        return _short(v)
    try:
        text = repr(v)
    except Exception:  # noqa: BLE001 - a foreign object from load_dict: its repr is not ours
        return f"a {type(v).__name__}"
    return text if len(text) <= 40 else text[:37] + "..."

