"""What several commands share: the config arguments, output and trace path checks, the
progress bar, JSON that can spell a diverged run, and the one-line message on stderr."""

from __future__ import annotations

import argparse
import math
import os
import stat
import sys
import time
from pathlib import Path

from ..errors import ConfigError

DEFAULT_PRESET = "paper-experiment"


def say(command: str, message: str) -> None:
    """One line on stderr, named by the command: ``bilateral simulate: ...``."""
    print(f"bilateral {command}: {message}", file=sys.stderr)


def config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", nargs="?", default=DEFAULT_PRESET,
                   help=f"preset name or YAML file (default: {DEFAULT_PRESET})")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set controller.kp=2.5 (repeatable)")


def writable(path, option: str) -> Path:
    """Check an output path before anything runs, so a typo costs nothing."""
    if not str(path):
        raise ConfigError(option, 1, option.lstrip("-"), "an empty path")
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if p.is_dir():
        raise ConfigError(option, 1, option.lstrip("-"), f"{p} is a directory, not a file")
    if os.path.lexists(p) and not stat.S_ISREG(os.lstat(p).st_mode):
        # an output replaces a regular file only: never a device (as root, --out /dev/null
        # once replaced the device node), a FIFO, a socket, or a symlink
        kind = file_kind(os.lstat(p).st_mode)
        raise ConfigError(option, 1, option.lstrip("-"),
                          f"{p} is {kind}, not a regular file; outputs never replace one")
    if not parent.is_dir():
        raise ConfigError(option, 1, option.lstrip("-"), f"no such directory {parent}")
    if not os.access(parent, os.W_OK):
        raise ConfigError(option, 1, option.lstrip("-"), f"cannot write in {parent}")
    from ..trace.staging import NAME_HEADROOM

    try:
        name_max = os.pathconf(parent, "PC_NAME_MAX")
    except (OSError, ValueError):
        name_max = 255
    size = len(os.fsencode(p.name))
    if size + NAME_HEADROOM > name_max:
        raise ConfigError(option, 1, option.lstrip("-"),
                          f"the file name is {size} bytes; at most {name_max - NAME_HEADROOM} "
                          f"here (its staging and kept-aside names add {NAME_HEADROOM})")
    return p


def file_kind(mode: int) -> str:
    """What a file that is not a regular one is, for the message that refuses it."""
    for test, name in ((stat.S_ISLNK, "a symlink"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISFIFO, "a FIFO"),
                       (stat.S_ISSOCK, "a socket"), (stat.S_ISDIR, "a directory")):
        if test(mode):
            return name
    return "not a regular file"


def not_an_identification(cfg, command: str) -> None:
    """`simulate` and `run` teleoperate: a config with an identify section excites one drive
    instead, and only `bilateral identify` runs it (and fits what it measured)."""
    if cfg.identify is not None:
        from ..errors import BadInput

        raise BadInput(f"{cfg.source}: has an identify section, which excites one drive "
                       f"instead of teleoperating: run it with `bilateral identify`, not "
                       f"`bilateral {command}`")


def check_model(cfg) -> None:
    """Build the discrete model once: extreme values fail here with a clear message."""
    from .. import model

    model.loop_spec(cfg)


class Progress:
    """A progress bar on stderr that appears only once a run has taken about a second."""

    def __init__(self, total: int, label: str, enabled: bool = True, after_s: float = 1.0):
        self.total, self.label = total, label
        self.enabled = enabled and sys.stderr.isatty()
        self.t0 = time.monotonic()
        self.after_s = after_s
        self.shown = False
        self.last = 0.0

    def update(self, done: int) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self.t0 < self.after_s or (now - self.last < 0.1 and done < self.total):
            return
        self.last = now
        self.shown = True
        frac = done / self.total if self.total else 1.0
        bar = "#" * int(30 * frac)
        rate = done / max(now - self.t0, 1e-9)
        eta = (self.total - done) / rate if rate > 0 else 0.0
        sys.stderr.write(f"\r{self.label} [{bar:<30}] {100 * frac:5.1f}%  eta {eta:4.0f} s")
        sys.stderr.flush()

    def close(self) -> None:
        if self.shown:
            sys.stderr.write("\n")
            sys.stderr.flush()


def jsonable(x):
    """x with NaN and Inf as None (JSON cannot spell them) and NumPy scalars as Python's."""
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if hasattr(x, "item"):
        return jsonable(x.item())
    return x
