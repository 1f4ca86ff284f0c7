"""The check of one value: a number in its range, an integer, a choice, a mapping with its
allowed and required keys, a text, a run name.  Each failure is a ConfigError located at the
value (or the key) that is wrong, by the origins.

The ranges themselves are in schema.py; checks.py says which applies to which key.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Sequence
from typing import Any, NoReturn

from ..errors import ConfigError
from .messages import _dotted, _got
from .origins import Key, Where, _Origins
from .schema import _NAME_RE, MAX_NAME, MAX_TEXT


class _Check:
    """Validators that raise ConfigError located at the offending value."""

    def __init__(self, origins: _Origins):
        self.origins = origins

    def fail(self, path: Key, problem: str, at: Where | None = None) -> NoReturn:
        file, line = at or self.origins.of_value(path)
        raise ConfigError(file, line, _dotted(path), problem)

    def mapping(self, path: Key, value: Any, allowed: Sequence[str], required: Sequence[str] = (),
                context: str = "") -> dict:
        if not isinstance(value, dict):
            self.fail(path, f"expected a mapping, got {_got(value)}")
        for k in value:
            if k not in allowed:
                word = str(k) if isinstance(k, str) else _got(k)
                close = difflib.get_close_matches(word, allowed, n=1) if len(word) <= 100 else []
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                self.fail(path + (word,),
                          f"unknown key{context}{hint}; allowed: {', '.join(allowed)}",
                          at=self.origins.of_key(path + (k,)))
        for k in required:
            if k not in value:
                self.fail(path + (k,), f"missing required key{context}",
                          at=self.origins.of_key(path))
        return value

    def number(self, path: Key, v: Any, *, gt: float | None = None, ge: float | None = None,
               lt: float | None = None, lt_what: str = "", lo: float | None = None,
               hi: float | None = None, unit: str = "") -> float:
        """A finite number; gt/ge/lt say what the quantity means (a mass is > 0), lo/hi what
        the model can compute with (the ranges in schema.py)."""
        # bool is an int to Python, but `kp: yes` is a typo, not 1.0.
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            self.fail(path, f"expected a number, got {_got(v)}")
        try:
            x = float(v)
        except OverflowError:
            x = math.inf
        if not math.isfinite(x):
            self.fail(path, f"expected a finite number, got {_got(v)}")
        if gt is not None and not x > gt:
            self.fail(path, f"must be > {gt:g}, got {_got(v)}")
        if ge is not None and not x >= ge:
            self.fail(path, f"must be >= {ge:g}, got {_got(v)}")
        if lt is not None and not x < lt:
            self.fail(path, f"must be below {lt_what or f'{lt:g}'}, got {_got(v)}")
        self.within(path, x, lo, hi, unit)
        return x

    def within(self, path: Key, x: float, lo: float | None, hi: float | None, unit: str = "",
               what: str = "", at: Where | None = None) -> None:
        if (lo is None or x >= lo) and (hi is None or x <= hi):
            return
        if lo is not None and hi is not None:
            span = f"between {lo:g} and {hi:g}{unit}"
        else:
            span = f"at least {lo:g}{unit}" if lo is not None else f"at most {hi:g}{unit}"
        self.fail(path, f"{what or 'must be'} {span}, got {x:g}", at=at)

    def integer(self, path: Key, v: Any, lo: int, hi: int, what: str = "an integer",
                over: str = "") -> int:
        """An int in [lo, hi]; ``over`` says why hi is the cap, when that is not obvious."""
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(path, f"expected {what}, got {_got(v)}")
        if not lo <= v <= hi:
            why = f": {over}" if over and v > hi else ""
            self.fail(path, f"must be between {lo} and {hi}, got {_got(v)}{why}")
        return v

    def choice(self, path: Key, v: Any, choices: Sequence[str]) -> str:
        if not isinstance(v, str) or v not in choices:
            close = (difflib.get_close_matches(v, choices, n=1)
                     if isinstance(v, str) and len(v) <= 100 else [])
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            self.fail(path, f"expected one of {', '.join(choices)}, got {_got(v)}{hint}")
        return v

    def text(self, path: Key, v: Any, limit: int = MAX_TEXT) -> str:
        if not isinstance(v, str) or not v:
            self.fail(path, f"expected a non-empty string, got {_got(v)}")
        if len(v) > limit or not v.isprintable():
            self.fail(path, f"expected at most {limit} printable characters, got {_got(v)}")
        return v

    def name(self, path: Key, v: Any) -> str:
        """The run's name names its files ({name}.mcap in the working directory), so it is one
        safe file name: no separator, no '..', no leading dot or dash."""
        if not isinstance(v, str) or not v:
            self.fail(path, f"expected a non-empty string, got {_got(v)}")
        if len(v) > MAX_NAME:
            self.fail(path, f"at most {MAX_NAME} characters, got {len(v)}")
        if not _NAME_RE.fullmatch(v) or ".." in v:
            self.fail(path, "letters, digits, '_', '.' and '-' only, not starting with '.' or "
                      f"'-' and without '..' (it names the trace file), got {_got(v)}")
        return v
