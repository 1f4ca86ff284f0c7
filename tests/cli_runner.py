"""The one way tests run the `bilateral` command line: `python -m bilateral.cli` in a child
process, with the interpreter that runs the tests (so the editable install under test is the
one exercised, not whatever `bilateral` is first on PATH)."""

from __future__ import annotations

import subprocess
import sys

PY = [sys.executable, "-m", "bilateral.cli"]


def one_line(stderr: str) -> str:
    """The single non-blank line of ``stderr``: bad input must be said in one line, with no
    traceback."""
    lines = [x for x in stderr.strip().splitlines() if x.strip()]
    assert "Traceback" not in stderr, stderr
    assert len(lines) == 1, stderr
    return lines[0]


def run_cli(*args, cwd=None, timeout: float = 300, check_rc: int | None = None,
            check_one_line: bool = False) -> subprocess.CompletedProcess:
    """Run ``bilateral *args`` and return the finished process (text stdout and stderr).

    ``check_rc`` asserts the exit code (the message carries the tails of both streams);
    ``check_one_line`` asserts that stderr is one line and no traceback."""
    p = subprocess.run([*PY, *map(str, args)], capture_output=True, text=True,
                       timeout=timeout, cwd=cwd)
    if check_rc is not None:
        assert p.returncode == check_rc, (p.returncode, p.stdout[-3000:], p.stderr[-3000:])
    if check_one_line:
        one_line(p.stderr)
    return p
