"""Single-instance locks: one run per bus channel and one per control socket.

A run claims its locks before it opens anything, so a second run that is refused has sent no
frame and touched no socket (a second `bilateral run` used to do the whole drive set-up, and
its NMT stop faulted the live run, before it found the socket in use).

The locks are ``flock`` locks on small files: the kernel drops them when the process dies,
however it dies, so a crash never leaves a stale lock behind.  The file holds the owner's pid,
for the refusal message only; the lock, not the file's content, is what counts.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import re
import stat

from .. import bus
from ..errors import BilateralError, Busy


def lock_dir() -> str:
    """Where the bus locks live: machine-wide, so runs of different users exclude each
    other on a shared bus.  /run/lock on a normal system; else a per-user directory."""
    for d in ("/run/lock", "/var/lock"):
        if os.path.isdir(d) and os.access(d, os.W_OK | os.X_OK):
            return os.path.join(d, "bilateral")
    base = os.environ.get("XDG_RUNTIME_DIR") or f"/tmp/bilateral-{os.getuid()}"
    return os.path.join(base, "locks")


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]", "_", text)[:80] or "_"


class Lock:
    """An exclusive, non-blocking flock on ``path``; ``what`` names it in messages."""

    def __init__(self, path: str, what: str):
        self.path, self.what = path, what
        self.fd: int | None = None

    def acquire(self) -> Lock:
        d = os.path.dirname(self.path)
        shared = d.startswith(("/run/lock", "/var/lock"))
        try:
            if not os.path.isdir(d):
                os.makedirs(d, mode=0o700, exist_ok=True)
                if shared:
                    # like /run/lock itself: every user's runs lock here (the umask would have
                    # left it writable by its creator alone); sticky, so none removes another's
                    os.chmod(d, 0o1777)
            # O_NOFOLLOW: a hostile local user's symlink in a shared directory must not make
            # us truncate or lock some other file
            if os.path.islink(d):
                raise OSError(0, "its directory is a symlink")
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
        except OSError as e:
            raise BilateralError(f"cannot create the lock {self.path} for {self.what}: "
                                 f"{e.strerror}") from None
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
            # a FIFO, a device, or a hard link someone planted to another file: it is not ours
            # to truncate (nor to block on)
            os.close(fd)
            raise BilateralError(f"refused: the lock {self.path} for {self.what} is not a plain "
                                 "file of its own; remove it")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                owner = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            except OSError:
                owner = "?"
            os.close(fd)
            raise Busy(f"refused: another bilateral run (pid {owner}) holds {self.what} "
                       f"(lock {self.path})") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self.fd = fd
        return self

    def release(self) -> None:
        fd, self.fd = self.fd, None
        if fd is not None:
            os.close(fd)  # drops the flock; the file stays, harmless and reusable

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()


def bus_lock(interface: str, channel: str) -> Lock:
    """The lock of one bus channel (e.g. socketcan can0, or the virtual bus's vcan0)."""
    return Lock(os.path.join(lock_dir(), f"bus-{_safe(interface)}-{_safe(channel)}.lock"),
                f"the bus {interface}:{channel}")


def run_locks(cfg, socket_path: str | None = None) -> list[Lock]:
    """The locks a run of ``cfg`` takes before it opens anything: its bus channel (a
    ``driver: can`` config) and, for the daemon, its control socket."""
    channel = bus.driver(cfg).channel(cfg)
    locks = [] if channel is None else [bus_lock(*channel)]
    if socket_path is not None:
        locks.append(socket_lock(socket_path))
    return locks


def socket_lock(socket_path: str) -> Lock:
    """The lock of one control socket, named by a hash of its absolute path (kept with the
    other locks, not beside the socket, so nothing is left in the user's directory)."""
    key = hashlib.sha256(os.path.abspath(socket_path).encode()).hexdigest()[:20]
    return Lock(os.path.join(lock_dir(), f"socket-{key}.lock"),
                f"the control socket {socket_path}")


class Claims:
    """Several locks taken in order and released together (the first refusal releases
    what was taken)."""

    def __init__(self, *locks: Lock):
        self.locks = locks
        self.held: list[Lock] = []

    def acquire(self) -> Claims:
        try:
            for lk in self.locks:
                self.held.append(lk.acquire())
        except BaseException:
            self.release()
            raise
        return self

    def release(self) -> None:
        while self.held:
            self.held.pop().release()
