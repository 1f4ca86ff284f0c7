"""Claim a Unix socket path for a listening server, without ever deleting what is not ours.

The socket file is mode 0600 (or the mode asked for) before anyone can connect: bind, chmod,
then listen.  What is already at the path is replaced only when it is a stale socket (a
socket file of this user that refuses connections); a regular file, a directory, a symlink,
another user's socket or a live socket are refused, and the refusal says which.
"""

from __future__ import annotations

import errno
import os
import socket
import stat

from ..errors import BadInput, Busy

# The kernel caps the backlog at net.core.somaxconn (4096 on current kernels); asking for more
# than SOMAXCONN gets whatever that sysctl was raised to.
BACKLOG = max(socket.SOMAXCONN, 65535)


class SocketInUse(Busy):
    """Another live process already listens on the path (busy, as for the other
    single-instance refusals of `bilateral run`)."""


class SocketPathError(BadInput):
    """The path cannot be a control socket: it is something else, or cannot be created."""


def _describe(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISREG(mode):
        return "a regular file"
    if stat.S_ISLNK(mode):
        return "a symbolic link"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    return "not a socket"


def bind_unix(path: str, mode: int = 0o600, backlog: int = BACKLOG) -> tuple[socket.socket, tuple]:
    """A listening AF_UNIX socket at ``path`` with file mode ``mode``, and the (st_dev, st_ino)
    of its file.  Replaces only a stale socket of this user; raises SocketInUse for a live one,
    SocketPathError for anything else at the path or a path that cannot be bound."""
    for attempt in range(3):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            s.bind(path)
        except OSError as e:
            s.close()
            if e.errno == errno.EADDRINUSE and attempt < 2:
                _remove_stale(path)
                continue
            if e.errno == errno.EADDRINUSE:
                raise SocketInUse(f"{path} keeps being re-created by another process") from None
            raise SocketPathError(f"{path}: cannot create the control socket: "
                                  f"{e.strerror or e}") from None
        try:
            # before listen() nobody can connect, so the mode is right before it matters
            os.chmod(path, mode)
            st = os.lstat(path)
            s.listen(backlog)
        except OSError as e:
            s.close()
            raise SocketPathError(f"{path}: cannot set up the control socket: "
                                  f"{e.strerror or e}") from None
        return s, (st.st_dev, st.st_ino)
    raise AssertionError("unreachable")


def _remove_stale(path: str) -> None:
    """Unlink ``path`` if, and only if, it is a socket of ours that nobody listens on."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return   # gone meanwhile: bind again
    except OSError as e:
        raise SocketPathError(f"{path}: {e.strerror}") from None
    if not stat.S_ISSOCK(st.st_mode):
        raise SocketPathError(f"{path} exists and is {_describe(st.st_mode)}, not a socket: "
                              "refusing to replace it; give another path") from None
    if st.st_uid != os.geteuid():
        raise SocketInUse(f"{path} is a socket of uid {st.st_uid}, not ours: refusing to "
                          "replace it; give another path")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.setblocking(False)
    try:
        probe.connect(path)
    except ConnectionRefusedError:
        pass     # nobody listening: left behind by a process that died
    except FileNotFoundError:
        return
    except BlockingIOError:
        raise SocketInUse(f"another process is listening on {path}") from None
    except OSError as e:
        raise SocketInUse(f"{path}: a socket that cannot be probed ({e.strerror}): refusing "
                          "to replace it") from None
    else:
        raise SocketInUse(f"another process is listening on {path}")
    finally:
        probe.close()
    try:
        again = os.lstat(path)
        if (again.st_dev, again.st_ino) == (st.st_dev, st.st_ino):
            os.unlink(path)
    except FileNotFoundError:
        pass
    except OSError as e:
        raise SocketPathError(f"{path}: cannot remove the stale socket: {e.strerror}") from None
