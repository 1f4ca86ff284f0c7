"""The exceptions bilateral raises on purpose, and the exit codes every command shares.

Catch BilateralError to catch them all.  Each error carries the exit code the CLI returns
for it; a subsystem's own error (``model.ModelError``, ``bus.can.drives.DriveError``, ...)
subclasses one of these and takes its code from here.
"""

from __future__ import annotations

EXIT_OK = 0
EXIT_FAILED = 1        # the command ran and something failed: a fault, a drive, a check
EXIT_BAD_INPUT = 2     # config, CLI, file or value: one line names what and where
EXIT_REFUSED = 3       # refused before anything moved: the stability gate (or `analyze`) says
                       # unstable, or a real bus without SCHED_FIFO
EXIT_BUSY = 4          # another bilateral process holds the bus, the socket or the file
EXIT_INTERRUPTED = 130  # SIGINT (Ctrl-C): the shell's 128 + 2


class BilateralError(Exception):
    """Base of every error bilateral raises deliberately (as opposed to a bug)."""

    exit_code = EXIT_FAILED


class BadInput(BilateralError):
    """Input that cannot be used as given (exit code 2)."""

    exit_code = EXIT_BAD_INPUT


class Refused(BilateralError):
    """Refused before anything moved (exit code 3): the stability gate, or a run on a real bus
    that could not get SCHED_FIFO."""

    exit_code = EXIT_REFUSED


class Busy(BilateralError):
    """Another bilateral process holds what this one needs: the bus channel, the control
    socket or the output file (exit code 4)."""

    exit_code = EXIT_BUSY


class ConfigError(BadInput):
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
