"""The command-line options of the live view, shared by `bilateral run` and `bilateral hil`,
and their checks: all said before anything opens a port or touches a bus."""

from __future__ import annotations

import argparse
import os
import stat
from typing import NoReturn

from ..config.yaml_source import read_bounded
from ..errors import ConfigError
from . import LiveOptions
from .address import DEFAULT_HOST, DEFAULT_PORT, is_loopback, parse
from .control import MAX_TOKEN_BYTES, MIN_TOKEN_CHARS

MAX_TOKEN_FILE = 4096


def add_arguments(p: argparse.ArgumentParser, control: bool = True) -> None:
    p.add_argument("--live", nargs="?", const=str(DEFAULT_PORT), metavar="[HOST:]PORT",
                   help="serve a Foxglove WebSocket live view (Foxglove: Open connection -> "
                        f"Foxglove WebSocket); default host {DEFAULT_HOST}, port {DEFAULT_PORT}; "
                        "decimated to live.rate (docs/live.md)")
    if control:
        p.add_argument("--live-control", action="store_true",
                       help="let live clients change the live gains (through the stability "
                            "gate) and call the e-stop service; loopback only unless "
                            "--live-control-token is given")
        p.add_argument("--live-control-token", metavar="TOKEN|@FILE",
                       help=f"the token (at least {MIN_TOKEN_CHARS} characters, or @FILE holding "
                            "it) a live client sets as the parameter auth.token before it may "
                            "change gains; needed off loopback")


def from_args(args: argparse.Namespace) -> LiveOptions | None:
    """The live options asked for, checked (ConfigError, exit 2), or None without --live."""
    control = getattr(args, "live_control", False)
    token_arg = getattr(args, "live_control_token", None)
    if args.live is None:
        if control or token_arg is not None:
            opt = "--live-control" if control else "--live-control-token"
            raise ConfigError(opt, 1, opt.lstrip("-"), "needs --live [HOST:]PORT")
        return None
    host, port = parse(args.live)
    token = None if token_arg is None else _token(token_arg)
    if token is not None and not control:
        raise ConfigError("--live-control-token", 1, "live-control-token",
                          "is for --live-control; without it the live view changes nothing")
    if control and token is None and not is_loopback(host):
        raise ConfigError(
            "--live-control", 1, "live-control",
            f"{host} is reachable from other machines, and the Foxglove protocol has no "
            "authentication while a gain change moves motors: use a loopback address "
            "(127.0.0.1, the default) or give --live-control-token")
    return LiveOptions(host=host, port=port, control=control, token=token)


def _token(text: str) -> str:
    where = "--live-control-token"
    if text.startswith("@"):
        path = text[1:]

        def fail(problem: str) -> NoReturn:
            raise ConfigError(where, 1, "live-control-token", f"{path}: {problem}")

        try:
            mode = os.stat(path).st_mode
        except OSError as e:
            fail(f"cannot read: {e.strerror}")
        if stat.S_ISREG(mode) and mode & 0o077:
            fail(f"readable by others (mode {mode & 0o777:o}); chmod 600 it")
        data = read_bounded(path, MAX_TOKEN_FILE, "a file holding the token", fail)
        try:
            text = data.decode().strip()
        except UnicodeDecodeError:
            fail("not UTF-8 text")
    if len(text) < MIN_TOKEN_CHARS or not text.isprintable() \
            or len(text.encode()) > MAX_TOKEN_BYTES:
        raise ConfigError(where, 1, "live-control-token",
                          f"must be {MIN_TOKEN_CHARS} printable characters to "
                          f"{MAX_TOKEN_BYTES} bytes (got {len(text)} characters); e.g. "
                          "`openssl rand -hex 16`")
    return text
