"""Reading a configuration's text: a bounded file read, and YAML parsed into plain data with the
line of every value and key recorded (origins.py).

Input is bounded before anything else sees it: only regular files of at most MAX_BYTES, read
without blocking; YAML at most MAX_DEPTH levels deep and MAX_NODES values, aliases expanded;
numbers of at most MAX_NUMBER_CHARS characters.
"""

from __future__ import annotations

import os
import re
import stat
from collections.abc import Callable
from typing import Any, NoReturn

import yaml

from ..errors import ConfigError
from .messages import _dotted, _got, _short
from .origins import Key, _Origins

# Bounds on the document.  A configuration comes from a file, a --set, or `ctl set` on a live
# rig, so each keeps a hostile or mistyped document from hanging the reader, exhausting memory
# or crashing it; the ranges of the values themselves are in schema.py.
#
# Pure-Python PyYAML reads about 100-250 KiB/s at worst (one scalar per two
# bytes), so 256 KiB keeps any document under about two seconds; the presets are 2 KiB, and a
# force table of 14 000 points still fits.
MAX_BYTES = 256 * 1024
MAX_SET_BYTES = 64 * 1024      # one --set / ctl set value
# Values (mapping, list and scalar nodes) in one document, counted through aliases: a
# billion-laughs document expands exponentially, and the walk that records each value's line
# stops here instead.  A 256 KiB force table is about 42 000 values.
MAX_NODES = 50_000
MAX_DEPTH = 32   # the schema's deepest key path has 6 parts (operator.force.points[i][j])
MAX_NUMBER_CHARS = 64          # a 2**64 seed has 20 digits; 5000 digits hit Python's int limit
MAX_KEY_CHARS = 200


def _read_file(spec: str) -> str:
    """The config file's text: read_bounded at MAX_BYTES, as UTF-8, errors as ConfigError."""
    def fail(problem: str, line: int = 1) -> NoReturn:
        raise ConfigError(spec, line, "<file>", problem)

    raw = read_bounded(spec, MAX_BYTES, "a YAML file", fail)
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as e:
        fail(f"not UTF-8 text (byte 0x{raw[e.start]:02x} at offset {e.start})",
             raw.count(b"\n", 0, e.start) + 1)


def read_bounded(spec: str, max_bytes: int, wanted: str,
                 fail: Callable[[str], NoReturn]) -> bytes:
    """The bytes of the regular file ``spec``, refusing without blocking anything else or
    anything over ``max_bytes``: /dev/zero would fill memory, and a FIFO would block forever.
    ``fail(problem)`` raises the caller's one-line error; ``wanted`` names what to give."""
    def refuse(mode: int) -> NoReturn:
        kind = ("a directory" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode)
                else "a character device" if stat.S_ISCHR(mode) else "a block device"
                if stat.S_ISBLK(mode) else "a socket" if stat.S_ISSOCK(mode) else "not a file")
        fail(f"{kind}, not a regular file; give {wanted}")

    limit = f"{max_bytes // 1024} KiB"
    try:
        # stat first, so a device is never even opened; fstat again after the open, in case
        # the path changed in between.  O_NONBLOCK: opening a FIFO must not wait for a writer.
        st = os.stat(spec)
        if not stat.S_ISREG(st.st_mode):
            refuse(st.st_mode)
        fd = os.open(spec, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except OSError as e:
        fail(f"cannot read: {e.strerror or e}")
    except ValueError as e:
        fail(f"cannot read: {e}")
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            refuse(st.st_mode)
        if st.st_size > max_bytes:
            fail(f"{st.st_size} bytes, larger than {limit}")
        chunks, total = [], 0
        while total <= max_bytes:   # read at most max_bytes + 1: the file may be growing
            chunk = os.read(fd, max_bytes + 1 - total)
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
    except OSError as e:
        fail(f"cannot read: {e.strerror or e}")
    finally:
        os.close(fd)
    raw = b"".join(chunks)
    if len(raw) > max_bytes:
        fail(f"larger than {limit}")
    return raw


class _TooBig(Exception):
    """A document over one of the bounds, found while composing it."""

    def __init__(self, line: int, path: tuple, problem: str):
        super().__init__(line, path, problem)
        self.line, self.path, self.problem = line, path, problem


class _Loader(yaml.SafeLoader):
    """SafeLoader that also reads 1e-3 and 5e2 as floats (YAML 1.1 wants 1.0e-3), and stops
    composing past MAX_DEPTH levels (PyYAML's composer recurses: deep nesting would be a
    RecursionError) or MAX_NODES nodes."""

    def __init__(self, stream):
        super().__init__(stream)
        self._composed = 0
        self._path: list = []

    def compose_node(self, parent, index):
        if parent is None:
            part = None
        elif isinstance(index, yaml.ScalarNode):
            part = index.value
        elif isinstance(index, int):
            part = index
        else:
            part = "<key>"
        if part is not None:
            self._path.append(part)
        try:
            self._composed += 1
            if len(self._path) >= MAX_DEPTH or self._composed > MAX_NODES:
                line = self.peek_event().start_mark.line + 1
                raise _TooBig(line, tuple(self._path),
                              f"nested deeper than {MAX_DEPTH} levels"
                              if len(self._path) >= MAX_DEPTH
                              else f"more than {MAX_NODES} values in the document")
            return super().compose_node(parent, index)
        finally:
            if part is not None:
                self._path.pop()


def _no_base_60(construct):
    """YAML 1.1 reads 1:30 as 90 (base 60): a time or a ratio silently becomes something
    else, so a plain scalar with a colon that resolved to a number is refused."""
    def checked(loader, node):
        if isinstance(node.value, str) and ":" in node.value:
            raise yaml.constructor.ConstructorError(
                None, None, f"{node.value!r} is a base-60 number in YAML 1.1 "
                f"({construct(loader, node)!r}): write the number itself, or quote it",
                node.start_mark)
        return construct(loader, node)
    return checked


_Loader.add_constructor("tag:yaml.org,2002:int",
                        _no_base_60(yaml.SafeLoader.construct_yaml_int))
_Loader.add_constructor("tag:yaml.org,2002:float",
                        _no_base_60(yaml.SafeLoader.construct_yaml_float))
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


def _parse(text: str, file: str) -> tuple[dict, _Origins]:
    origins = _Origins(file, 1)
    data, root_line = _read_yaml(text, file, origins)
    if not isinstance(data, dict):
        got = "an empty document" if data is None else _got(data)
        raise ConfigError(file, root_line, "<root>", f"expected a mapping, got {got}")
    return data, origins


def _read_yaml(text: str, file: str, origins: _Origins) -> tuple[Any, int]:
    """Parse one YAML document into plain data, filling ``origins``; returns (data, its line)."""
    loader = None
    try:
        loader = _Loader(text)   # the reader already rejects control characters here
        root = loader.get_single_node()
        if root is None:
            return None, 1
        return _Walk(loader, origins).node(root, (), ()), root.start_mark.line + 1
    except _TooBig as e:
        raise ConfigError(file, e.line, _dotted(e.path), e.problem) from None
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        problem = ", ".join(s for s in (e.context, e.problem) if s)
        raise ConfigError(file, mark.line + 1 if mark else 1, "<yaml>",
                          f"invalid YAML: {problem}") from None
    except yaml.YAMLError as e:
        raise ConfigError(file, 1, "<yaml>", f"invalid YAML: {e}") from None
    finally:
        if loader is not None:
            loader.dispose()


_NUMERIC_TAGS = ("tag:yaml.org,2002:int", "tag:yaml.org,2002:float")


class _Walk:
    """Builds plain data from a composed node, recording every node's line on the way.

    Aliases are expanded here (the composer shares the node), so this is where a
    billion-laughs document would cost exponential time and memory: every node visited,
    through aliases too, counts against MAX_NODES, and the key path against MAX_DEPTH."""

    def __init__(self, loader: _Loader, origins: _Origins):
        self.loader, self.origins = loader, origins
        self.file = origins.root[0]
        self.visited = 0

    def node(self, node: yaml.Node, path: Key, enclosing: tuple) -> Any:
        file, line, origins = self.file, node.start_mark.line + 1, self.origins
        if id(node) in enclosing:
            raise ConfigError(file, line, _dotted(path), "an alias may not refer to its own parent")
        self.visited += 1
        if self.visited > MAX_NODES:
            raise ConfigError(file, line, _dotted(path),
                              f"the document expands to more than {MAX_NODES} values (through"
                              " aliases); a configuration needs far fewer")
        if len(path) >= MAX_DEPTH:
            raise ConfigError(file, line, _dotted(path),
                              f"nested deeper than {MAX_DEPTH} levels (through aliases)")
        origins.values[path] = (file, line)
        enclosing += (id(node),)
        if isinstance(node, yaml.MappingNode):
            out: dict = {}
            for key_node, value_node in node.value:
                where = (file, key_node.start_mark.line + 1)
                key = (self.scalar(key_node, path + ("<key>",))
                       if isinstance(key_node, yaml.ScalarNode) else None)
                if not isinstance(key, str):
                    raise ConfigError(*where, _dotted(path + (_got(key),)),
                                      f"keys must be strings, got {_got(key)}")
                if key in out:
                    raise ConfigError(*where, _dotted(path + (key,)),
                                      "duplicate key (first on line "
                                      f"{origins.keys[path + (key,)][1]})")
                origins.keys[path + (key,)] = where
                out[key] = self.node(value_node, path + (key,), enclosing)
            return out
        if isinstance(node, yaml.SequenceNode):
            items = []
            for i, item in enumerate(node.value):
                origins.keys[path + (i,)] = (file, item.start_mark.line + 1)
                items.append(self.node(item, path + (i,), enclosing))
            return items
        return self.scalar(node, path)

    def scalar(self, node: yaml.Node, path: Key) -> Any:
        line = node.start_mark.line + 1
        if node.tag in _NUMERIC_TAGS and len(node.value) > MAX_NUMBER_CHARS:
            # int('1' * 5000) is a ValueError past Python's int-string limit, and 4000 digits
            # would be slow to convert and to print; no parameter needs more than 20
            raise ConfigError(self.file, line, _dotted(path),
                              f"a number of {len(node.value)} characters; at most "
                              f"{MAX_NUMBER_CHARS}")
        try:
            return self.loader.construct_object(node)
        except yaml.YAMLError:
            raise
        except (ValueError, OverflowError, TypeError) as e:   # e.g. the date 2001-02-30
            raise ConfigError(self.file, line, _dotted(path),
                              f"cannot read {_short(node.value)}: {e}") from None
