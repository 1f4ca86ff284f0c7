"""The exceptions bilateral raises on purpose: catch BilateralError to catch them all."""

from __future__ import annotations


class BilateralError(Exception):
    """Base of every error bilateral raises deliberately (as opposed to a bug)."""


class Busy(BilateralError):
    """Another bilateral process holds what this one needs: the bus channel, the control
    socket or the output file (exit code 4)."""

    exit_code = 4


class ConfigError(BilateralError):
    """A configuration problem, located as ``file:line: key.path: problem``.

    ``file`` is the path as the user gave it, ``"--set"`` for a command-line override (then
    ``line`` is the override's 1-based position) or the spec of an unknown preset. ``line`` is
    1-based; 0 means the value had no line (it came from a dict).
    """

    # A key path or a problem can echo what the user wrote (a 200 kB key, a deep path): cut
    # them, so the one line stays readable.  File names are paths and are kept whole.
    MAX_KEY = 200
    MAX_PROBLEM = 600

    def __init__(self, file: str, line: int, key: str, problem: str):
        # One line, always: the message goes to terminals, logs and editors' quickfix lists.
        file, key = (s if s.isprintable() else repr(s) for s in (str(file), str(key)))
        problem = " ".join(str(problem).split())
        key = key if len(key) <= self.MAX_KEY else key[: self.MAX_KEY - 3] + "..."
        if len(problem) > self.MAX_PROBLEM:
            problem = problem[: self.MAX_PROBLEM - 3] + "..."
        super().__init__(file, line, key, problem)
        self.file = file
        self.line = line
        self.key = key
        self.problem = problem

    def __str__(self) -> str:
        return f"{self.file}:{self.line}: {self.key}: {self.problem}"
