"""`bilateral hil ...`: the drive emulator (hil.can_emulator), handed its arguments whole so
its own parser reads them."""

from __future__ import annotations

import sys

from ..errors import EXIT_BAD_INPUT, ConfigError


def add_parser(sub) -> None:
    # listed for `bilateral --help` only: `main` hands `hil ...` over before parsing
    sub.add_parser("hil", help="the drive emulator: CiA 402 drives on a CAN bus or, with "
                              "--bus ethercat, EtherCAT (hil --help)")


def main(argv: list[str]) -> int:
    from ..hil import can_emulator as emulator

    try:
        return emulator.main(argv)
    except ConfigError as e:
        print(str(e), file=sys.stderr)
        return EXIT_BAD_INPUT
