"""`bilateral layout`: write the Foxglove layout that shows the paper's plots."""

from __future__ import annotations

from ..errors import EXIT_OK
from .common import writable


def add_parser(sub) -> None:
    lay = sub.add_parser("layout", help="write the Foxglove layout with the paper's plots")
    lay.add_argument("out", nargs="?", default="bilateral-layout.json",
                     help="where to write it (default: bilateral-layout.json)")
    lay.set_defaults(func=cmd_layout)


def cmd_layout(args) -> int:
    from ..foxglove import LAYOUT_PATH

    out = writable(args.out, "--out")
    try:
        out.write_bytes(LAYOUT_PATH.read_bytes())
    except OSError as e:
        e.filename = e.filename or str(out)
        raise
    print(f"{out}: Foxglove layout (paper plots, loop timing, state, events); in Foxglove: "
          "Layouts -> Import from file...")
    return EXIT_OK

