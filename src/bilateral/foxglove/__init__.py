"""Foxglove layout for bilateral traces.

``bilateral-layout.json`` is a Foxglove layout file (the JSON that "Layouts -> Export" writes and
"Import from file..." reads): the paper's plots of a trace, operator force, master and slave
positions, master and slave forces, loop timing, plus the loop state/fault transitions and the
``/events`` log.  Every series is a message path into the topics ``bilateral.trace`` writes, e.g.
``/master.position_measured[0]`` (topic, then field, then joint index), timed by receive time,
which in an MCAP file is the message's log_time, the sample time here.
"""

from __future__ import annotations

import json
from importlib import resources
from typing import Any

__all__ = ["LAYOUT_PATH", "load_layout", "message_paths"]

LAYOUT_PATH = resources.files(__name__) / "bilateral-layout.json"


def load_layout() -> dict[str, Any]:
    """The packaged layout, parsed."""
    return json.loads(LAYOUT_PATH.read_text(encoding="utf-8"))


def message_paths(layout: dict[str, Any]) -> list[str]:
    """Every message path the layout's panels reference, in panel order, without repeats.

    Covers the places Foxglove panels keep them: a ``paths`` list of ``{"value": ...}`` series
    (Plot, State Transitions), a Plot's ``xAxisPath`` and a Log panel's ``topicToRender`` (a bare
    topic).  Plot reference lines (a series whose value is a number) and empty series are skipped.
    """
    out: list[str] = []
    for config in layout.get("configById", {}).values():
        found = [p.get("value") for p in config.get("paths", ()) if isinstance(p, dict)]
        found.append((config.get("xAxisPath") or {}).get("value"))
        found.append(config.get("topicToRender"))
        for path in found:
            if not isinstance(path, str) or not path.strip() or _is_number(path):
                continue
            if path not in out:
                out.append(path)
    return out


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True
