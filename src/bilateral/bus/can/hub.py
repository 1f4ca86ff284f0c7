"""The hub of one virtual CAN channel: ``python -m bilateral.bus.can.hub CHANNEL``.

This kernel has no vcan, so the virtual bus (``bilateral.bus.can.vbus``) needs something that
plays the role of the kernel's CAN core: one process per channel that every node connects to
and that fans each frame out to the other nodes.  ``BilateralVirtualBus`` starts it on demand;
running it by hand (in the foreground) is only useful for debugging.  The address, handshake
and control requests the nodes use are in ``hub_protocol``.

Delivery is vcan's: a frame reaches every other node whose filters accept it (its sender too
if it asked for its own messages), and all nodes see frames in the one order the hub handled
them, hence each sender's order.  Error frames (CAN_ERR_FLAG) bypass the id filters, as on a
SocketCAN socket whose error mask is all ones (python-can's default).

The frames never pass through Python: the data connections are the C core's
(``_rt.VcanHub``, rt_ext/vcan_hub.h), which waits in one epoll and forwards with the GIL
released, and returns to ``Hub`` only when a listener, handshake or control descriptor is
ready or a node has gone.  Python keeps the handshake, the control requests and the nodes'
bookkeeping.  The hub is one thread and never blocks: every send is non-blocking.  A node
whose queue is full loses that frame, and the loss is counted in its ``dropped``; a node that
has gone away is removed.  A slow or dead node therefore never delays anyone else.  The queue
is the hub-side socket's send buffer (``SNDBUF_BYTES``, a few hundred frames), like a CAN_RAW
socket's receive buffer.

This module must stay quick to import (the stdlib, ``hub_protocol`` and the wire layout of
``protocol``, which loads ``_rt``): it is started from a node's constructor.  It holds both
the forwarding core (``Hub``) and the process around it (bind, detach, priority, ``main``):
``python -m bilateral.bus.can.hub`` is the name the nodes start and look for, and the process
part is only the few functions that start the core.
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import secrets
import socket
import struct
import sys
import time
from typing import Any

from .hub_protocol import (
    CAN_EFF_MASK,
    CTL_MAX,
    ERROR_FRAMES,
    EXIT_IN_USE,
    EXIT_LISTENING,
    MAX_NODES,
    PROTOCOL_VERSION,
    Filters,
    address,
    compile_filters,
)

# Requested hub-side send buffer per data connection; Linux doubles it, so 212992 bytes, its
# usual default, about 280 queued frames.  Fixed rather than inherited so that how much a
# stalled node can absorb does not depend on the machine's wmem_default.
SNDBUF_BYTES = 106496
IDLE_EXIT_S = 2.0          # linger after the last node leaves, so back-to-back opens reuse us
HANDSHAKE_TIMEOUT_S = 5.0  # a connection that never says hello/attach is dropped

_SEND_FLAGS = socket.MSG_DONTWAIT | socket.MSG_NOSIGNAL


class _Client:
    __slots__ = ("id", "pid", "ctl", "data", "slot", "token", "own", "filters", "wire_filters")

    def __init__(self, cid: int, pid: int, ctl: socket.socket, token: str):
        self.id, self.pid, self.ctl, self.token = cid, pid, ctl, token
        self.data: socket.socket | None = None   # the data connection, once attached
        self.slot = -1                            # its slot in the C core, once attached
        self.own = False
        self.filters: Filters = None
        self.wire_filters: list | None = None     # as the node sent them, for `hub`


def _peer_pid(sock: socket.socket) -> int:
    try:
        creds = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
        return struct.unpack("3i", creds)[0]
    except OSError:
        return 0


def core_filters(filters: Filters) -> list[tuple[int, int, int]] | None:
    """Compiled filters (``hub_protocol.compile_filters``) as the C core takes them: (value,
    mask, want) with 32-bit value and mask, want -1 any format, 0 standard, 1 extended, 2 a
    filter no frame can pass.  The same decisions as ``accepts``: the arbitration id has 29
    bits at most, so only those bits of the mask matter, and a value with other bits never
    matches."""
    if filters is None:
        return None
    out = []
    for value, mask, want in filters:
        w = -1 if want is None else (1 if want else 0)
        if value & ~CAN_EFF_MASK:
            w = 2
        out.append((value & CAN_EFF_MASK, mask & CAN_EFF_MASK, w))
    return out


class Hub:
    """The hub's bookkeeping: handshakes, control requests, nodes joining and leaving.  The
    frames themselves never pass through Python: the data connections are the C core's
    (``_rt.VcanHub``, rt_ext/vcan_hub.h), which forwards them with the GIL released and hands
    back only the listener, handshake and control descriptors that are ready."""

    def __init__(self, channel: str, listener: socket.socket, idle_exit_s: float = IDLE_EXIT_S):
        from ... import _rt

        self.channel = channel
        self.listener = listener
        self.idle_exit_s = idle_exit_s
        self.core = _rt.VcanHub()
        # fd -> (kind, object): the socket for "listen" and "pending", the _Client for "ctl"
        self.handlers: dict[int, tuple[str, Any]] = {}
        self.pending: dict[int, tuple[socket.socket, float]] = {}   # fd -> (socket, accepted at)
        self.clients: dict[int, _Client] = {}     # id -> _Client
        self.by_token: dict[str, _Client] = {}    # token -> _Client awaiting its data connection
        self.by_slot: dict[int, _Client] = {}     # core slot -> attached _Client
        self.next_id = 1
        self.started = time.time()
        self.idle_since = time.monotonic()
        listener.setblocking(False)
        self._watch(listener, "listen", listener)

    # ---- bookkeeping ---------------------------------------------------------------------
    def _watch(self, sock: socket.socket, kind: str, obj: Any) -> None:
        self.handlers[sock.fileno()] = (kind, obj)
        self.core.watch(sock.fileno())

    def _unwatch(self, sock: socket.socket) -> None:
        fd = sock.fileno()
        if fd >= 0 and self.handlers.pop(fd, None) is not None:
            self.core.unwatch(fd)
        sock.close()

    def _remove(self, c: _Client) -> None:
        if self.clients.pop(c.id, None) is None:
            return
        self.by_token.pop(c.token, None)
        self._unwatch(c.ctl)
        if c.data is not None:
            if c.slot >= 0:
                self.core.remove(c.slot)
                self.by_slot.pop(c.slot, None)
                c.slot = -1
            c.data.close()
        if not self.clients:
            self.idle_since = time.monotonic()

    def _gone(self, slots: list[int]) -> None:
        for slot in slots:
            c = self.by_slot.get(slot)
            if c is not None:
                self._remove(c)

    def counters(self, c: _Client) -> dict[str, int]:
        if c.slot < 0:
            return {"sent": 0, "received": 0, "dropped": 0, "invalid": 0}
        sent, received, dropped, invalid = self.core.counters(c.slot)
        return {"sent": sent, "received": received, "dropped": dropped, "invalid": invalid}

    # ---- frames --------------------------------------------------------------------------
    def broadcast(self, frame: bytes) -> None:
        """A bus-level frame to every attached node whose filters pass it."""
        self._gone(self.core.broadcast(frame))

    # ---- connections ---------------------------------------------------------------------
    def _accept(self):
        while True:
            try:
                sock, _ = self.listener.accept()
            except BlockingIOError:
                return
            except OSError:
                # Out of fds, say: the connection stays queued and the listener readable, so
                # back off briefly instead of spinning on it.
                time.sleep(0.01)
                return
            sock.setblocking(False)
            self.pending[sock.fileno()] = (sock, time.monotonic())
            self._watch(sock, "pending", sock)

    @staticmethod
    def _reply(sock, obj) -> bool:
        try:
            sock.send(json.dumps(obj).encode(), _SEND_FLAGS)
            return True
        except OSError:
            return False

    def _first_message(self, sock):
        fd = sock.fileno()
        try:
            raw = sock.recv(CTL_MAX, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return
        except OSError:
            raw = b""
        del self.pending[fd]
        if not raw:
            self._unwatch(sock)
            return
        try:
            req = json.loads(raw)
            op = req["op"]
            if req.get("v") != PROTOCOL_VERSION:
                raise ValueError(f"protocol version {req.get('v')!r}, hub speaks "
                                 f"{PROTOCOL_VERSION}")
        except (ValueError, KeyError, TypeError) as exc:
            self._reply(sock, {"ok": False, "error": f"bad handshake: {exc}"})
            self._unwatch(sock)
            return
        if op == "hello":
            try:
                filters = compile_filters(req.get("filters"))
            except (ValueError, TypeError) as exc:
                self._reply(sock, {"ok": False, "error": f"bad filters: {exc}"})
                self._unwatch(sock)
                return
            c = _Client(self.next_id, _peer_pid(sock), sock, secrets.token_hex(16))
            self.next_id += 1
            c.own = bool(req.get("receive_own_messages", False))
            c.filters, c.wire_filters = filters, req.get("filters") or None
            self.clients[c.id] = c
            self.by_token[c.token] = c
            self.handlers[fd] = ("ctl", c)
            if not self._reply(sock, {"ok": True, "id": c.id, "token": c.token,
                                      "hub_pid": os.getpid()}):
                self._remove(c)
        elif op == "attach":
            # a token that is not a string (a JSON list is unhashable) is unknown, never a
            # TypeError out of serve() that would end the hub for every node
            token = req.get("token")
            found = self.by_token.pop(token, None) if isinstance(token, str) else None
            if found is None or found.data is not None:
                self._reply(sock, {"ok": False, "error": "unknown token"})
                self._unwatch(sock)
                return
            c = found
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SNDBUF_BYTES)
            # the data connection leaves Python's watch: from now on the core reads it
            self.handlers.pop(fd, None)
            self.core.unwatch(fd)
            c.data = sock
            # After the reply the connection carries frames only; joining the receivers here,
            # in the hub's single order, is what makes "constructed, then on the bus".  It is
            # joined first and answered after: this thread alone forwards (core.run), so no
            # frame can reach it before the reply, and "ok" is said only of a receiver.
            try:
                c.slot = self.core.add(fd, c.own, core_filters(c.filters))
            except (OSError, MemoryError) as exc:
                full = isinstance(exc, OSError) and exc.errno == errno.EMFILE
                self._reply(sock, {"ok": False, "error": f"the hub has {MAX_NODES} nodes "
                                   "attached, its limit" if full else f"attach failed: {exc}"})
                self._remove(c)
                return
            self.by_slot[c.slot] = c
            if not self._reply(sock, {"ok": True, "id": c.id}):
                self._remove(c)
        else:
            self._reply(sock, {"ok": False, "error": f"first message must be hello or attach, "
                                                     f"not {op!r}"})
            self._unwatch(sock)

    def _control(self, c: _Client):
        try:
            raw = c.ctl.recv(CTL_MAX, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return
        except OSError:
            raw = b""
        if not raw:
            self._remove(c)
            return
        if c.slot >= 0:
            # the request is ordered after the node's earlier frames
            self._gone(self.core.pump(c.slot))
            if c.id not in self.clients:
                return
        try:
            req = json.loads(raw)
            reply = self._handle(c, req)
        except (ValueError, KeyError, TypeError, MemoryError) as exc:
            # MemoryError: the core could not store a node's filters; that node's request
            # fails, the hub serves the others on
            reply = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
        # The node waits for this reply, so its queue has room; if not, it is broken.
        if not self._reply(c.ctl, reply):
            self._remove(c)

    def _handle(self, c: _Client, req) -> dict:
        op = req["op"]
        if op == "set":
            if "filters" in req:
                filters = compile_filters(req["filters"])
                c.filters, c.wire_filters = filters, req["filters"] or None
                if c.slot >= 0:
                    self.core.set(c.slot, filters=core_filters(filters))
            if "receive_own_messages" in req:
                c.own = bool(req["receive_own_messages"])
                if c.slot >= 0:
                    self.core.set(c.slot, own=int(c.own))
            return {"ok": True}
        if op == "stats":
            return {"ok": True, "id": c.id, **self.counters(c)}
        if op == "hub":
            return {"ok": True, "channel": self.channel, "hub_pid": os.getpid(),
                    "uptime_s": time.time() - self.started,
                    "clients": [{"id": x.id, "pid": x.pid, "attached": x.data is not None,
                                 "receive_own_messages": x.own, "filters": x.wire_filters,
                                 **self.counters(x)} for x in self.clients.values()]}
        if op == "inject_error":
            frame = ERROR_FRAMES.get(req["kind"])
            if frame is None:
                raise ValueError(f"unknown error kind {req['kind']!r}; "
                                 f"one of {sorted(ERROR_FRAMES)}")
            # A bus-level event: every node sees it, the injecting one included.
            self.broadcast(frame)
            return {"ok": True}
        raise ValueError(f"unknown op {op!r}")

    # ---- loop ----------------------------------------------------------------------------
    def _timeout(self, now):
        waits = []
        if not self.clients and not self.pending:
            waits.append(self.idle_since + self.idle_exit_s - now)
        if self.pending:
            waits.append(min(t for _, t in self.pending.values()) + HANDSHAKE_TIMEOUT_S - now)
        return max(0.0, min(waits)) if waits else -1

    def serve(self) -> None:
        while True:
            now = time.monotonic()
            for fd, (sock, t) in list(self.pending.items()):
                if now - t > HANDSHAKE_TIMEOUT_S:
                    del self.pending[fd]
                    self._unwatch(sock)
            if (not self.clients and not self.pending
                    and now - self.idle_since >= self.idle_exit_s):
                # One last look for a node that connected just now; one that connects after
                # this sees ECONNRESET or ECONNREFUSED and starts a new hub.
                self._accept()
                if not self.pending:
                    self.listener.close()
                    return
                continue
            # the frames are forwarded in here, with the GIL released
            ready, dead = self.core.run(self._timeout(now))
            self._gone(dead)
            for fd in ready:
                h = self.handlers.get(fd)
                if h is None:
                    continue
                kind, obj = h
                if kind == "ctl":
                    if obj.id in self.clients:
                        self._control(obj)
                elif kind == "pending":
                    if fd in self.pending:
                        self._first_message(obj)
                else:
                    self._accept()


def bind(channel: str) -> socket.socket | None:
    """The listening socket for ``channel``, or None when another hub already has it."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        sock.bind(address(channel))
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            return None
        raise
    sock.listen(128)
    return sock


def _daemonize() -> None:
    """Fork; the parent exits at once (so whoever started us can reap it), the child goes on
    with stdio on /dev/null and no hold on the starter's cwd."""
    if os.fork():
        os._exit(EXIT_LISTENING)
    devnull = os.open(os.devnull, os.O_RDWR)
    for fd in (0, 1, 2):
        os.dup2(devnull, fd)
    os.close(devnull)
    os.chdir("/")


def realtime_priority(priority: int) -> bool:
    """The hub stands in for the wire: let it preempt ordinary work, as a CAN controller
    would, when the process may (root or RLIMIT_RTPRIO); never required.  The garbage
    collector's pauses are the other source of milliseconds here: freeze what exists."""
    import gc

    gc.freeze()
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (PermissionError, OSError, AttributeError):
        return False


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bilateral.bus.can.hub",
                                 description="Hub of one bilateral virtual CAN channel.")
    ap.add_argument("channel")
    ap.add_argument("--detach", action="store_true",
                    help="bind, then fork into the background and exit 0 (3 if a hub for "
                         "CHANNEL already runs); what BilateralVirtualBus uses")
    ap.add_argument("--idle-exit", type=float, default=IDLE_EXIT_S, metavar="S",
                    help="exit S seconds after the last node left (default %(default)s)")
    args = ap.parse_args(argv)
    listener = bind(args.channel)
    if listener is None:
        if not args.detach:
            print(f"a hub for channel {args.channel!r} is already running", file=sys.stderr)
        return EXIT_IN_USE
    # Bound before forking: when the starter sees our exit status, the name already accepts.
    if args.detach:
        _daemonize()
    realtime_priority(60)
    try:
        Hub(args.channel, listener, args.idle_exit).serve()
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
