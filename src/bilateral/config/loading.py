"""The entry points: a preset or a file (load), YAML text (load_text), a dict (load_dict), or a
Config again with overrides (with_overrides).  Each reads its input (yaml_source.py), copies
it, applies the overrides (overrides.py) and builds the checked Config (checks.py)."""

from __future__ import annotations

import difflib
import os
import re
from collections.abc import Sequence
from importlib import resources
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from .checks import _config
from .messages import _dotted, _got, _short
from .origins import _Origins
from .overrides import _apply_overrides
from .schema import MAX_NAME, Config
from .validators import _Check
from .yaml_source import MAX_BYTES, MAX_DEPTH, MAX_NODES, _parse, _read_file


def preset_names() -> list[str]:
    return sorted(p.name[: -len(".yaml")] for p in _presets().iterdir()
                  if p.name.endswith(".yaml"))


def load(spec: str, overrides: Sequence[str] = (), *, override_label: str = "--set") -> Config:
    """Load a preset by name, or a YAML file by path, then apply ``--set`` overrides.

    ``override_label`` names the overrides in messages (``--set:2: ...``; the control socket
    passes ``ctl set``)."""
    spec = str(spec)
    if spec in preset_names():
        preset = _presets() / f"{spec}.yaml"
        label, source, name, text = str(preset), f"preset:{spec}", spec, preset.read_text("utf-8")
    else:
        if not _exists(spec) and not _looks_like_path(spec):
            known = preset_names()
            close = difflib.get_close_matches(spec, known, n=1) if len(spec) <= 100 else []
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(spec, 1, "preset",
                              f"unknown preset {_short(spec)}{hint}; known presets: "
                              f"{', '.join(known)}; or give the path of a YAML file")
        text = _read_file(spec)
        label, source, name = spec, spec, _name_from_file(spec)
    data, origins = _parse(text, label)
    return _build(data, origins, overrides, source, name, override_label)


def load_text(text: str, label: str, overrides: Sequence[str] = (), *,
              override_label: str = "--set") -> Config:
    """Validate YAML text (a trace's embedded config, say) with the same bounds as a file;
    errors are located as ``label:line: ...``."""
    if len(text) > MAX_BYTES:
        raise ConfigError(label, 1, "<file>", f"larger than {MAX_BYTES // 1024} KiB")
    data, origins = _parse(text, label)
    return _build(data, origins, overrides, label, _name_from_file(label), override_label)


def load_dict(data: dict, source: str = "<dict>") -> Config:
    """Validate a plain dict as if it were a file; errors carry ``source`` and line 0."""
    origins = _Origins(source, 0)
    if not isinstance(data, dict):
        raise ConfigError(source, 0, "<root>", f"expected a mapping, got {_got(data)}")
    return _build(data, origins, (), source, _name_from_file(source))


def with_overrides(cfg: Config, overrides: Sequence[str], *,
                   override_label: str = "--set") -> Config:
    """``cfg`` with ``key.path=value`` overrides applied and the whole config validated again;
    errors name ``override_label`` and the override's 1-based position."""
    return _build(cfg.to_dict(), _Origins(cfg.source, 0), overrides, cfg.source, cfg.name,
                  override_label)


def _presets():
    return resources.files("bilateral") / "presets"


def _looks_like_path(spec: str) -> bool:
    return "/" in spec or "\\" in spec or spec.endswith((".yaml", ".yml"))


def _exists(spec: str) -> bool:
    try:
        os.stat(spec)
    except (OSError, ValueError):   # ValueError: an embedded NUL
        return False
    return True


def _name_from_file(spec: str) -> str:
    """A run name from a file name that passes the name check: the stem, restricted to
    [A-Za-z0-9._-], no leading dot or dash, no '..', at most MAX_NAME characters."""
    stem = Path(spec.replace("\\", "/")).stem if spec else ""
    name = re.sub(r"[^A-Za-z0-9._-]", "_", stem)
    name = re.sub(r"\.{2,}", ".", name).lstrip(".-")[:MAX_NAME]
    return name or "config"


def _build(data: dict, origins: _Origins, overrides: Sequence[str], source: str,
           name: str, override_label: str = "--set") -> Config:
    data = _copy(data, origins)   # overrides must not reach the caller's dict
    _apply_overrides(data, origins, overrides, str(override_label))
    return _config(_Check(origins), data, name, source)


def _copy(v: Any, origins: _Origins) -> Any:
    """A deep copy of plain data, bounded like a YAML document (a dict from a socket or a
    cyclic one must fail as a ConfigError, not as a RecursionError)."""
    # twice the document bound: a config accepted from a file of MAX_NODES values comes back
    # through to_dict() with its defaults filled in, and with_overrides must still take it
    budget = [2 * MAX_NODES]

    def copy(x, path):
        budget[0] -= 1
        if budget[0] < 0 or len(path) > MAX_DEPTH:
            file, line = origins.of_value(path)
            what = (f"nested deeper than {MAX_DEPTH} levels" if len(path) > MAX_DEPTH
                    else f"more than {2 * MAX_NODES} values")
            raise ConfigError(file, line, _dotted(path[:MAX_DEPTH]), what)
        if isinstance(x, dict):
            return {k: copy(y, path + (k,)) for k, y in x.items()}
        if isinstance(x, (list, tuple)):
            return [copy(y, path + (i,)) for i, y in enumerate(x)]
        return x

    return copy(v, ())

