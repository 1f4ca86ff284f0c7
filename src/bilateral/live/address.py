"""``[HOST:]PORT`` of ``--live``, and whether a host is this machine only."""

from __future__ import annotations

import ipaddress

from ..errors import ConfigError

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
_MAX_TEXT = 256


def parse(text: str, option: str = "--live") -> tuple[str, int]:
    """``PORT``, ``HOST:PORT`` or ``[V6]:PORT`` (port 0: any free one) -> (host, port)."""
    bad = ConfigError(option, 1, option.lstrip("-"),
                      f"expected [HOST:]PORT (e.g. 8765 or 0.0.0.0:8765), got {text[:60]!r}")
    if not isinstance(text, str) or not text or len(text) > _MAX_TEXT or text != text.strip():
        raise bad
    host, sep, port = text.rpartition(":")
    if not sep:
        host = DEFAULT_HOST
    elif host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    elif ":" in host:
        raise bad   # a bare IPv6 address needs its brackets: [::1]:8765
    if not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise bad
    return host, int(port)


def is_loopback(host: str) -> bool:
    """Whether only this machine can reach ``host``: a loopback address or ``localhost``.  A
    name other than localhost is not trusted to stay one (DNS can change it)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
