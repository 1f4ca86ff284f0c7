"""Where each value of a configuration was written: a file and line (line 0 for the dict given
to load_dict), or which ``--set``.

A key path (``Key``) names a value: str parts for mapping keys, int parts for list indices.
yaml_source.py records the line of every value and key as it reads a document, overrides.py
records the ``--set`` that replaced one, and the checks blame what they find here.
"""

from __future__ import annotations

from typing import Any

Key = tuple  # a key path: str for mapping keys, int for list indices
Where = tuple  # (file, line)


class _Origins:
    """Where each value, and each key naming a value, was written, by key path."""

    def __init__(self, file: str, root_line: int):
        self.root: Where = (file, root_line)
        self.values: dict[Key, Where] = {}
        self.keys: dict[Key, Where] = {}

    def of_value(self, path: Key) -> Where:
        return self._lookup(self.values, path)

    def of_key(self, path: Key) -> Where:
        return self._lookup(self.keys, path)

    def _lookup(self, table: dict, path: Key) -> Where:
        # Nothing recorded (a dict's value, or a key that is missing): blame the nearest parent.
        while path:
            if path in table:
                return table[path]
            path = path[:-1]
        return self.root

    def replace(self, path: Key, value: Any, where: Where) -> None:
        for table in (self.values, self.keys):
            for p in [p for p in table if p[: len(path)] == path]:
                del table[p]
        for p, _ in _walk(path, value):
            self.values[p] = self.keys[p] = where


def _walk(path: Key, value: Any):
    yield path, value
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _walk(path + (k,), v)
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _walk(path + (i,), v)

