"""`bilateral` command line: the parser and the dispatch; each command is a module.

The package:

* ``common``      what several commands share: the config arguments, the output path check,
  the progress bar, JSON for a diverged run, the one-line message on stderr
* ``simulate``    the loop lock-step on a virtual clock, its trace and summary
* ``analyze``     the stability report, maps and suggestions
* ``run``         the loop in real time (the daemon)
* ``identify``    excite one drive and fit its motor model, or fit one from a trace
* ``inspect_cmd`` explain, plot, export, compare, check or recover a trace (named so that it
  does not read as the standard library's ``inspect``)
* ``layout``      the Foxglove layout
* ``hil``         the drive emulator, handed its arguments whole
* ``ctl``         one request to a running daemon

Exit codes are errors.py's: EXIT_OK (0) done; EXIT_FAILED (1) the run itself failed (a fault,
an I/O error, no drive answering); EXIT_BAD_INPUT (2) bad input (config, arguments, a path that
is not what it must be); EXIT_REFUSED (3) refused by the stability gate; EXIT_BUSY (4) another
bilateral run holds the bus, the control socket or the output file.  An interrupt exits 130,
the shell's code for SIGINT.  Every error is one line on stderr that names what is wrong and
where.
"""

from __future__ import annotations

import argparse
import os
import sys

from .. import __version__
from ..errors import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_INTERRUPTED, BilateralError, ConfigError
from . import analyze, ctl, hil, identify, inspect_cmd, layout, run, simulate
from .common import DEFAULT_PRESET, say

__all__ = ["DEFAULT_PRESET", "build_parser", "main"]

# in the order `bilateral --help` lists them
COMMANDS = (simulate, analyze, run, identify, inspect_cmd, layout, hil, ctl)


class _Parser(argparse.ArgumentParser):
    """argparse, but bad arguments exit 2 with one line, like every other bad input."""

    def error(self, message):
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="bilateral",
                     description="Sampled-data bilateral teleoperation controller (eq. 18).")
    parser.add_argument("--version", action="version", version=f"bilateral {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for command in COMMANDS:
        command.add_parser(sub)
    return parser


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["hil"]:
        return hil.main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_BAD_INPUT
    try:
        return args.func(args)
    except ConfigError as e:
        print(str(e), file=sys.stderr)
        return EXIT_BAD_INPUT
    except BilateralError as e:
        print(f"bilateral: {e}", file=sys.stderr)
        return getattr(e, "exit_code", EXIT_FAILED)
    except KeyboardInterrupt:
        print("bilateral: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_FAILED
    except OSError as e:
        # a full disk, a vanished directory, a read-only file system: one line, and the
        # staging rules (trace/staging.py) have already kept or removed the partial output
        where = f": {e.filename}" if e.filename else ""
        say(args.command, f"{e.strerror or e}{where}")
        return EXIT_FAILED
