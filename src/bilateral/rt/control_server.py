"""A JSON-lines control socket: the one used by `bilateral run` (for `bilateral ctl`) and by
`bilateral hil` (for fault injection).  One reply line per request line; a connection may
carry any number of requests.  Served from a daemon thread, never from a real-time one.

The server exists so that an e-stop always gets through, whatever other local clients do:

* one selector thread, non-blocking sockets, no thread per client: a client that connects and
  never sends, or sends one byte a second, holds no thread and blocks no one;
* a listen backlog as deep as the kernel allows, and each new connection read at once (a
  client's request is usually in the socket before it is accepted), so a burst of connects
  costs a retry at worst (see ``control_client``), never a refusal;
* at most ``max_connections`` open; past that the least recently active idle one is dropped,
  or failing that the least recently active one whose client does not read its replies;
* when every one of them is busy, a new connection is still read: if its first request is
  an urgent one (``urgent``: the e-stop and stop), it is answered, and anything else is told
  the server is busy (at most ``PROBATION`` such connections wait for their first line; a
  newcomer takes the place of the oldest, and of any that has waited ``PROBATION_S``);
* the listening socket is served first in each round and again every ``ACCEPT_EVERY_S``
  while other clients' requests are parsed, and a connection's turn ends after ``_TURN``
  lines or ``READ_SIZE`` bytes of them, so a flood of long lines delays a new client by
  milliseconds, not by a round of every connection;
* request lines of at most ``max_line`` bytes (the daemon's memory is mlocked): a longer one
  gets an error reply and the connection is closed;
* the handler answers light requests inline; for a heavy one it returns a
  ``concurrent.futures.Future`` and the reply goes out when it completes, while the thread
  goes on serving everyone else;
* a client that goes away is not an error: nothing is logged.

The socket file is claimed by ``unix_socket.bind_unix``: mode 0600 before anyone can
connect, and only a stale socket of this user is ever replaced.  Its refusals, SocketInUse
and SocketPathError, are importable from here too.
"""

from __future__ import annotations

import collections
import errno
import functools
import json
import os
import selectors
import socket
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future

from .unix_socket import SocketInUse, SocketPathError, bind_unix

__all__ = ["JsonLineServer", "SocketInUse", "SocketPathError"]

MAX_LINE = 64 * 1024        # bytes per request line; a `set` value is a few characters
MAX_CONNECTIONS = 128       # open at once; each holds at most MAX_LINE + one read of buffer
MAX_REPLY_BUFFER = 1 << 20  # a client that sends and never reads is dropped past this
READ_SIZE = 64 * 1024
_TURN = 32                  # accepts, and requests per connection, before serving the others
PROBATION = 32              # connections past the table waiting for an urgent first line
PROBATION_S = 1.0           # past this, such a connection makes way for any newcomer
ACCEPT_EVERY_S = 0.005      # a round of other clients' requests yields to new ones this often
BUSY = {"ok": False, "error": "busy: too many connections"}


class _Conn:
    __slots__ = ("close_after", "closed", "eof", "events", "inbuf", "outbuf", "pending",
                 "probation", "sock")

    def __init__(self, sock: socket.socket, probation: float | None = None):
        self.sock = sock
        # admitted past a full table (its monotonic time): one urgent request, or "busy"
        self.probation = probation
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.pending: Future | None = None   # a heavy request's reply, not yet ready
        self.eof = False            # no more reading: the peer closed, or we are closing
        self.close_after = False    # close once outbuf is flushed
        self.closed = False
        self.events = 0             # what the selector watches for (0: not registered)


class JsonLineServer:
    """Serve ``handler(request: dict) -> dict | Future[dict]`` on a Unix socket at ``path``.

    ``log``, if given, gets one line for a handler that raised (a bug); clients that misbehave
    or go away are not logged.  ``urgent(request)`` says which requests are answered even when
    every connection is busy; the handler must answer those at once (a dict, not a Future)."""

    def __init__(self, path: str, handler: Callable[[dict], dict | Future], mode: int = 0o600,
                 name: str = "control", max_line: int = MAX_LINE,
                 max_connections: int = MAX_CONNECTIONS, log: Callable[[str], None] | None = None,
                 urgent: Callable[[dict], bool] | None = None):
        self.path, self.handler, self.log, self.urgent = path, handler, log, urgent
        self.max_line, self.max_connections = max_line, max_connections
        self._sock, self._ident = bind_unix(path, mode)
        self._sock.setblocking(False)
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._sock, selectors.EVENT_READ, None)
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        # least recently active first: the one dropped when the table is full
        self._conns: collections.OrderedDict[_Conn, None] = collections.OrderedDict()
        self._probation: collections.OrderedDict[_Conn, None] = collections.OrderedDict()
        self._ready: set[_Conn] = set()        # complete lines waiting for their turn
        self._done: collections.deque = collections.deque()   # (conn, future) from workers
        self._closing = False
        self.dropped = 0            # connections dropped to make room (for tests and status)
        self._thread = threading.Thread(target=self._serve, name=name, daemon=True)
        self._thread.start()

    # -- the selector thread ---------------------------------------------------------------

    def _serve(self) -> None:
        listener = self._sel.get_key(self._sock)
        try:
            while not self._closing:
                events = self._sel.select(0 if self._ready else None)
                # new connections first: an e-stop may be among them
                events.sort(key=lambda kv: kv[0] is not listener)
                turn = time.monotonic()
                for key, ev in events:
                    self._guarded(self._event, key, ev)
                    turn = self._between(listener, turn)
                for c in list(self._ready):
                    self._ready.discard(c)
                    if not c.closed:
                        self._guarded(self._pump, c)
                    turn = self._between(listener, turn)
        finally:
            for c in list(self._conns) + list(self._probation):
                self._drop(c)
            self._sel.close()

    def _between(self, listener, turn: float) -> float:
        """Between two clients' turns: once ACCEPT_EVERY_S has gone by, take the connections
        that came meanwhile."""
        now = time.monotonic()
        if now - turn < ACCEPT_EVERY_S:
            return turn
        self._guarded(self._event, listener, selectors.EVENT_READ)
        return time.monotonic()

    def _guarded(self, fn, *args) -> None:
        """A bug met while serving one client must not stop the server: an e-stop may be
        next in line.  That client is dropped and the error logged once."""
        try:
            fn(*args)
        except Exception as e:  # noqa: BLE001 - the docstring says why
            self._internal(e)
            c = args[0] if isinstance(args[0], _Conn) else getattr(args[0], "data", None)
            if isinstance(c, _Conn):
                self._drop(c)

    def _event(self, key, ev) -> None:
        if key.data is None:
            self._accept()
        elif key.data == "wake":
            self._drain_wake()
        else:
            c = key.data
            if ev & selectors.EVENT_READ:
                self._read(c)
            if not c.closed:
                self._pump(c)

    def _accept(self) -> None:
        start = time.monotonic()
        for _ in range(_TURN):
            try:
                s, _ = self._sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:
                if e.errno in (errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM):
                    # out of descriptors: make room, the pending client is taken next turn
                    if not self._evict():
                        time.sleep(0.01)
                    return
                return   # closed under us
            s.setblocking(False)
            if len(self._conns) >= self.max_connections and not self._evict():
                # every connection has a request in flight: this one is heard for an urgent
                # request only (its line is usually in the socket already)
                c = self._on_probation(s)
                if c is None:
                    continue
            else:
                c = _Conn(s)
                self._conns[c] = None
            self._read(c)       # its request is usually there already: serve it now
            if c.closed:
                continue
            if time.monotonic() - start < ACCEPT_EVERY_S or self._urgent_first(c):
                self._pump(c)
            else:               # a burst of them: its turn comes in this round, in order
                self._ready.add(c)
                self._watch(c)

    def _urgent_first(self, c: _Conn) -> bool:
        """Whether the first line ``c`` has sent is an urgent request (served before the
        connections accepted ahead of it)."""
        i = c.inbuf.find(b"\n", 0, self.max_line + 1)
        if self.urgent is None or i < 0:
            return False
        try:
            req = json.loads(bytes(c.inbuf[:i]).decode() or "{}")
        except (ValueError, RecursionError):
            return False
        return isinstance(req, dict) and bool(self.urgent(req))

    def _evict(self) -> bool:
        """Make room: drop the least recently active idle connection, or failing that the
        least recently active one whose replies wait for a client that does not read them
        (activity is a read or a reply that went out, so it has been quiet longest)."""
        for stuck_too in (False, True):
            for c in self._conns:
                if c.pending is None and (
                        (not c.outbuf and b"\n" not in c.inbuf) or (stuck_too and c.outbuf)):
                    self.dropped += 1
                    self._drop(c)
                    return True
        return False

    def _on_probation(self, s: socket.socket) -> _Conn | None:
        """A connection past a full table: heard for one urgent request.  The oldest waiting
        one (and any past PROBATION_S) is told the server is busy to make room."""
        if self.urgent is None:
            self._refuse(s)
            s.close()
            return None
        now = time.monotonic()
        for c in list(self._probation):
            assert c.probation is not None
            if len(self._probation) < PROBATION and now - c.probation < PROBATION_S:
                break
            self._refuse(c.sock)
            self._drop(c)
        c = _Conn(s, probation=now)
        self._probation[c] = None
        return c

    @staticmethod
    def _refuse(s: socket.socket) -> None:
        try:
            s.send((json.dumps(BUSY) + "\n").encode())
        except OSError:
            pass

    def _read(self, c: _Conn) -> None:
        try:
            data = c.sock.recv(READ_SIZE)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(c)
            return
        if not data:
            c.eof = True
            return
        c.inbuf += data
        if c.probation is None:
            self._conns.move_to_end(c)

    def _pump(self, c: _Conn) -> None:
        """Answer what ``c`` has sent, as far as its replies can go out; then watch it for
        what it needs next."""
        n = size = 0
        while not c.closed:
            if c.outbuf:
                if not self._flush(c):
                    break
                continue
            if c.close_after:
                self._drop(c)
                return
            if c.pending is not None:
                break
            if n >= _TURN or size >= READ_SIZE:
                self._ready.add(c)    # more lines, later: the others get their turn first
                break
            line = self._next_line(c)
            if line is None:
                if c.outbuf or c.close_after:
                    continue
                break
            n += 1
            size += len(line) + 1
            self._request(c, line)
        if not c.closed:
            self._watch(c)

    def _next_line(self, c: _Conn) -> bytes | None:
        i = c.inbuf.find(b"\n", 0, self.max_line + 1)
        if i >= 0:
            line = bytes(c.inbuf[:i])
            del c.inbuf[: i + 1]
            return line
        if len(c.inbuf) > self.max_line:
            c.inbuf = bytearray()
            self._queue(c, {"ok": False, "error": f"bad request: line longer than "
                                                  f"{self.max_line} bytes; closing"})
            c.eof = c.close_after = True
            return None
        if c.eof:
            if c.inbuf.strip():
                line = bytes(c.inbuf)   # a last request without its newline
                c.inbuf = bytearray()
                return line
            c.close_after = True
        return None

    def _request(self, c: _Conn, line: bytes) -> None:
        if c.probation is not None:
            # past a full table: the one request it is heard for, then it goes
            c.eof = c.close_after = True
            c.inbuf = bytearray()
        try:
            req = json.loads(line.decode() or "{}")
        except (ValueError, RecursionError) as e:   # UnicodeDecodeError is a ValueError
            self._queue(c, {"ok": False, "error": f"bad request: {str(e)[:200]}"})
            return
        if not isinstance(req, dict):
            self._queue(c, {"ok": False, "error": "bad request: expected a JSON object"})
            return
        if c.probation is not None and (self.urgent is None or not self.urgent(req)):
            self._queue(c, BUSY)
            return
        try:
            reply = self.handler(req)
        except Exception as e:  # noqa: BLE001 - a bug in the handler: serving goes on
            reply = self._internal(e)
        if isinstance(reply, Future):
            if c.probation is not None:   # urgent requests are answered at once: a bug
                reply = self._internal(RuntimeError(f"urgent request {req!r:.60} was deferred"))
                self._queue(c, reply)
                return
            c.pending = reply
            reply.add_done_callback(functools.partial(self._complete, c))
            return
        self._queue(c, reply)

    def _internal(self, e: BaseException) -> dict:
        msg = f"internal error: {type(e).__name__}: {e}"
        if self.log:
            self.log(f"control socket: {msg}")
        return {"ok": False, "error": msg}

    def _complete(self, c: _Conn, f: Future) -> None:
        """Any thread: a heavy request finished; hand it to the selector thread."""
        self._done.append((c, f))
        if self._closing:
            return   # the wake-up pipe may be closed, and its number reused
        try:
            os.write(self._wake_w, b"x")
        except (BlockingIOError, OSError):
            pass   # a wake-up is already pending, or we are closing

    def _drain_wake(self) -> None:
        try:
            while os.read(self._wake_r, 4096):
                pass
        except (BlockingIOError, OSError):
            pass
        while self._done:
            c, f = self._done.popleft()
            c.pending = None
            if c.closed:
                continue
            try:
                reply = f.result()
            except Exception as e:  # noqa: BLE001 - as in _request: serving goes on
                reply = self._internal(e)
            self._queue(c, reply)
            self._pump(c)

    def _queue(self, c: _Conn, reply: dict) -> None:
        c.outbuf += (json.dumps(reply, default=str) + "\n").encode()
        if len(c.outbuf) > MAX_REPLY_BUFFER:
            self._drop(c)      # it sends and never reads

    def _flush(self, c: _Conn) -> bool:
        """Send what is queued; True when all of it went out."""
        try:
            n = c.sock.send(c.outbuf)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError:      # the client went away: nothing to tell anyone
            self._drop(c)
            return False
        del c.outbuf[:n]
        if n and c.probation is None:
            self._conns.move_to_end(c)
        return not c.outbuf

    def _watch(self, c: _Conn) -> None:
        if c.outbuf:
            want = selectors.EVENT_WRITE
        elif c.pending is not None or c.eof or c in self._ready or b"\n" in c.inbuf:
            want = 0
        else:
            want = selectors.EVENT_READ
        if want == c.events:
            return
        if c.events == 0:
            self._sel.register(c.sock, want, c)
        elif want == 0:
            self._sel.unregister(c.sock)
        else:
            self._sel.modify(c.sock, want, c)
        c.events = want

    def _drop(self, c: _Conn) -> None:
        if c.closed:
            return
        c.closed = True
        if c.events:
            try:
                self._sel.unregister(c.sock)
            except (KeyError, ValueError, OSError):
                pass
            c.events = 0
        self._conns.pop(c, None)
        self._probation.pop(c, None)
        self._ready.discard(c)
        try:
            c.sock.close()
        except OSError:
            pass

    # -- any thread ------------------------------------------------------------------------

    @property
    def connections(self) -> int:
        return len(self._conns)

    def close(self) -> None:
        """Stop serving and remove the socket file (only if it is still ours)."""
        if self._closing:
            return
        self._closing = True
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass
        self._thread.join(5.0)
        self._sock.close()
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        try:
            st = os.lstat(self.path)
            if (st.st_dev, st.st_ino) == self._ident:
                os.unlink(self.path)
        except OSError:
            pass
