"""The ``link`` section: this process runs one side, the peer process the other, over UDP
(rt_ext/link.c, docs/network.md, "Two processes").

    link:
      role: master                  # or slave: the side this process runs
      local: 127.0.0.1:47810        # HOST:PORT (IPv4) this side binds
      remote: 127.0.0.1:47811       # the peer's
      lockstep_timeout: 5.0         # s: `simulate` waits this long for the peer's sample
      connect_timeout: 10.0         # s: the start waits this long for the peer
      emulate: false                # real time: the channel model on top of the network

The defaults are loopback, the master on 47810 and the slave on 47811.  A link needs the
``channel`` section: its timeout is the silence that faults each side, and in lock-step its
model is the network.
"""

from __future__ import annotations

import dataclasses
import ipaddress
from typing import Any

from .messages import _got
from .origins import Key
from .schema import (
    DEFAULT_LINK_HOST,
    LINK_DEFAULT_PORTS,
    LINK_ROLES,
    MAX_LINK_AGE,
    MAX_LINK_TIMEOUT,
    Config,
    Link,
    channel_max_age,
)
from .validators import _Check


def _address(c: _Check, path: Key, v: Any) -> str:
    """HOST:PORT with an IPv4 literal (or localhost) and a port 1..65535, normalised."""
    text = c.text(path, v, limit=64)
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        c.fail(path, f"expected HOST:PORT (IPv4), got {_got(v)}")
    if host == "localhost":
        host = "127.0.0.1"
    try:
        addr = ipaddress.IPv4Address(host)
    except ValueError:
        c.fail(path, f"{host!r} is not an IPv4 address (the link is IPv4; names are not "
               "resolved)")
    if not (port.isascii() and port.isdigit()) or not 1 <= int(port) <= 65535:
        c.fail(path, f"the port must be 1..65535, got {port!r}")
    if addr.is_multicast or addr.is_unspecified or str(addr) == "255.255.255.255":
        c.fail(path, f"{addr} is not one host's address")
    return f"{addr}:{int(port)}"


def _link(c: _Check, path: Key, v: Any, cfg: Config) -> Config:
    m = c.mapping(path, v, ("role", "local", "remote", "lockstep_timeout", "connect_timeout",
                            "emulate"), ("role",))
    role = c.choice(path + ("role",), m["role"], LINK_ROLES)
    other = LINK_ROLES[1 - LINK_ROLES.index(role)]
    local = _address(c, path + ("local",),
                     m.get("local", f"{DEFAULT_LINK_HOST}:{LINK_DEFAULT_PORTS[role]}"))
    remote = _address(c, path + ("remote",),
                      m.get("remote", f"{DEFAULT_LINK_HOST}:{LINK_DEFAULT_PORTS[other]}"))
    if local == remote:
        c.fail(path + ("remote",), f"the peer's address is this side's own ({local})")
    timeouts = {k: c.number(path + (k,), m.get(k, getattr(Link, k)), gt=0, hi=MAX_LINK_TIMEOUT,
                            unit=" s")
                for k in ("lockstep_timeout", "connect_timeout")}
    emulate = m.get("emulate", Link.emulate)
    if not isinstance(emulate, bool):
        c.fail(path + ("emulate",), f"expected true or false, got {_got(emulate)}")
    if cfg.driver != "sim":
        c.fail(path, f"a link runs with driver 'sim' only for now, not {cfg.driver!r}")
    if cfg.channel is None:
        c.fail(path, "a link needs a channel section: channel.timeout is the silence that "
               "faults each side, and lock-step runs its model as the network")
    if cfg.controller.passivity != "none":
        c.fail(path, f"controller.passivity {cfg.controller.passivity!r} with a link: the "
               "link's datagram does not carry the passivity observer's energy yet, so the "
               "far side's would be guessed")
    if cfg.channel.jitter:
        c.fail(path, "channel.jitter with a link: the two processes' plants would jitter "
               "apart")
    age = channel_max_age(cfg.channel.timeout, cfg.period)
    if age > MAX_LINK_AGE:
        c.fail(path, f"channel.timeout {cfg.channel.timeout:g} s is {age} samples; with a link "
               f"at most {MAX_LINK_AGE} (the receive ring holds that many)")
    return dataclasses.replace(cfg, link=Link(role=role, local=local, remote=remote,
                                              emulate=emulate, **timeouts))
