"""``--set key.path=value`` (and ``ctl set``): each override's value read as YAML, put into the
data at its key path, and recorded in the origins as ``label:i`` (the override's 1-based
position), so an error in it or in what it set names that override."""

from __future__ import annotations

from collections.abc import Sequence

from ..errors import ConfigError
from .messages import _got, _short
from .origins import _Origins
from .yaml_source import MAX_DEPTH, MAX_KEY_CHARS, MAX_SET_BYTES, _read_yaml


def _apply_overrides(data: dict, origins: _Origins, overrides: Sequence[str],
                     label: str = "--set") -> None:
    for i, text in enumerate(overrides, 1):
        text = str(text)
        key, sep, raw = text.partition("=")
        key = key.strip()
        parts = key.split(".")
        if not sep:
            raise ConfigError(label, i, key or "<empty>",
                              f"expected key.path=value, got {_short(text)}")
        if not all(parts):
            raise ConfigError(label, i, key or "<empty>",
                              f"empty key in {_short(text)}; expected key.path=value")
        if len(key) > MAX_KEY_CHARS or len(parts) >= MAX_DEPTH:
            raise ConfigError(label, i, key, f"a key path of {len(key)} characters and "
                              f"{len(parts)} parts; no key of the schema is that long")
        if len(raw) > MAX_SET_BYTES:
            raise ConfigError(label, i, key, f"a value of {len(raw)} characters; at most "
                              f"{MAX_SET_BYTES // 1024} KiB")
        try:
            value, _ = _read_yaml(raw, label, _Origins(label, i))
        except ConfigError as e:
            raise ConfigError(label, i, key, f"value {_short(raw.strip())}: {e.problem}") from None
        where = (label, i)
        node = data
        for j, part in enumerate(parts[:-1]):
            if node.get(part) is None:
                # Setting inside an absent or null section creates it (wall=null, then wall.x=...).
                node[part] = {}
                origins.replace(tuple(parts[: j + 1]), {}, where)
            elif not isinstance(node[part], dict):
                raise ConfigError(label, i, key,
                                  f"{'.'.join(parts[: j + 1])} is {_got(node[part])}, "
                                  "not a mapping")
            node = node[part]
        node[parts[-1]] = value
        origins.replace(tuple(parts), value, where)
