"""The client side of the control socket (`bilateral ctl`): one request, one reply, retried
until a deadline.

A full listen backlog (EAGAIN), a daemon still between bind and listen (ECONNREFUSED), and a
connection the server dropped to make room (closed before a reply) are all worth another try:
an e-stop must get through a burst of other clients.  A missing socket file is not: nothing
is running there.  Every request the daemon serves is safe to repeat (e-stop and reset are
idempotent, a repeated `set` sets the same value, and a connection is only ever dropped
before its request was read or after its reply was sent).
"""

from __future__ import annotations

import errno
import json
import socket
import struct
import time

from ..errors import BilateralError

DEFAULT_TIMEOUT_S = 5.0
MAX_REPLY = 4 << 20
# ECONNREFUSED on an existing socket file is usually a stale socket (no daemon); it is retried
# only this long, so that `ctl` against a dead run fails fast, but a daemon that is just
# starting (bound, not yet listening) is still reached.
REFUSED_GRACE_S = 0.5


class CtlError(BilateralError):
    """No reply: no daemon, or none within the deadline.  One line, exit code 1."""


class NoDaemon(CtlError):
    pass


def request(path: str, req: dict, timeout: float = DEFAULT_TIMEOUT_S) -> dict:
    """Send ``req`` to the daemon at ``path`` and return its reply, retrying until
    ``timeout`` seconds have passed."""
    line = (json.dumps(req) + "\n").encode()
    start = time.monotonic()
    deadline = start + timeout
    pause = 0.002
    last = "no attempt"
    while True:
        try:
            return _once(path, line, deadline)
        except FileNotFoundError:
            raise NoDaemon(f"no bilateral run is listening on {path} (no such socket)") from None
        except NotADirectoryError:
            raise NoDaemon(f"no bilateral run is listening on {path} (not a socket path)") \
                from None
        except ConnectionRefusedError:
            if time.monotonic() - start > min(REFUSED_GRACE_S, timeout):
                raise NoDaemon(f"no bilateral run is listening on {path} (connection refused: "
                               "a stale socket?)") from None
            last = "connection refused"
        except (BlockingIOError, InterruptedError):
            last = "the socket's backlog stayed full"
        except _Dropped as e:
            last = str(e)
        except _NoReply:
            # the request went out: sending it again could do it twice (a second `stop`
            # forces the stop), so this is final
            raise CtlError(f"the bilateral run on {path} did not answer within {timeout:g} s"
                           ) from None
        except PermissionError:
            raise CtlError(f"{path}: permission denied (the socket is mode 0600: run ctl as the "
                           "user that runs `bilateral run`)") from None
        except OSError as e:
            if e.errno in (errno.ECONNRESET, errno.EPIPE, errno.EAGAIN):
                last = "the connection was closed before a reply"
            else:
                raise CtlError(f"{path}: {e.strerror or e}") from None
        if time.monotonic() + pause >= deadline:
            raise CtlError(f"no reply from the bilateral run on {path} within {timeout:g} s "
                           f"({last})")
        time.sleep(pause)
        pause = min(pause * 2, 0.05)


class _Dropped(Exception):
    pass


class _NoReply(Exception):
    pass


def _once(path: str, line: bytes, deadline: float) -> dict:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        # A blocking connect with a send timeout waits in the kernel for room in a full
        # backlog and is woken by the daemon's next accept(); a non-blocking one would fail
        # at once (EAGAIN) and race the other clients by polling.
        wait = max(1e-3, deadline - time.monotonic())
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDTIMEO,
                     struct.pack("ll", int(wait), int(wait % 1 * 1e6)))
        s.connect(path)
        s.settimeout(max(1e-3, deadline - time.monotonic()))
        s.sendall(line)
        data = bytearray()
        while not data.endswith(b"\n"):
            s.settimeout(max(1e-3, deadline - time.monotonic()))
            try:
                chunk = s.recv(65536)
            except TimeoutError:
                raise _NoReply() from None
            if not chunk:
                raise _Dropped("the connection was closed before a reply")
            data += chunk
            if len(data) > MAX_REPLY:
                raise CtlError(f"{path}: a reply over {MAX_REPLY} bytes: not a bilateral run?")
    finally:
        s.close()
    try:
        reply = json.loads(data.decode())
    except ValueError:
        raise CtlError(f"{path}: a reply that is not JSON: not a bilateral run?") from None
    if not isinstance(reply, dict):
        raise CtlError(f"{path}: a reply that is not a JSON object: not a bilateral run?")
    if reply.get("error") == "busy: too many connections":
        raise _Dropped("the daemon had too many connections")
    if reply.get("reason") == "starting":   # not served yet, so safe to send again
        raise _Dropped(str(reply.get("error", "the run is still starting")))
    return reply
