"""Lock-step simulation: the C loop (or its Python twin) on a virtual clock, in batches.

Batches keep memory flat however long the run, and let the caller stream every batch to a
trace and a summary as it comes.  The loop itself never sees Python between periods of a
batch: ``Loop.run`` releases the GIL and runs the whole batch in C, on a thread of its own,
so the next batch is computed while the caller summarises and writes this one (at most
:data:`PIPELINE_DEPTH` batches ahead; the order and the numbers are the same as in line).
"""

from __future__ import annotations

import math
import queue
import threading
from collections.abc import Iterator

import numpy as np

from . import bus, model, record, reference
from .config import Config
from .errors import BilateralError, Busy

BATCH = 4096
PIPELINE_DEPTH = 2      # batches the loop's thread may be ahead of the caller
LINK_RCVBUF = 4 << 20   # bytes of the link socket's receive buffer (where the kernel allows)


def make_loop(cfg: Config, impl: str = "c"):
    """The loop for cfg: ``impl`` is "c" (bilateral._rt) or "python" (the twin)."""
    spec = model.loop_spec(cfg)
    if impl == "c":
        from . import _rt

        return _rt.Loop(spec)
    if impl == "python":
        return reference.Loop(spec)
    raise ValueError(f"impl must be 'c' or 'python', not {impl!r}")


class LinkError(BilateralError):
    """The link could not be set up: the local address cannot be bound, or the peer did not
    answer within link.connect_timeout."""


def attach_link(cfg: Config, loop, lockstep: bool, handshake: bool = True):
    """Bind link.local, hand the socket to the C loop (which keeps its own copy) and, unless
    told not to, wait for the peer (link.connect_timeout).  None without a link."""
    import errno
    import socket

    if cfg.link is None:
        return None
    spec = model.link_spec(cfg)
    host, port = cfg.link.address(cfg.link.local)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        # room for a burst: lock-step cannot get back a datagram the kernel drops
        for opt in (getattr(socket, "SO_RCVBUFFORCE", None), socket.SO_RCVBUF):
            try:
                if opt is not None:
                    s.setsockopt(socket.SOL_SOCKET, opt, LINK_RCVBUF)
                    break
            except OSError:
                continue
        try:
            s.bind((host, port))
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                raise Busy(f"link.local {cfg.link.local} is in use (another bilateral run?)"
                           ) from None
            raise LinkError(f"link.local {cfg.link.local}: cannot bind: "
                            f"{e.strerror or e}") from None
        loop._attach_link(s.fileno(), spec["link_side"], lockstep,
                          spec["link_lockstep_timeout"], bool(spec["link_emulate"]),
                          spec["link_remote_host"], spec["link_remote_port"],
                          # real time: the first sample may take the start's own skew
                          math.ceil(cfg.link.connect_timeout / cfg.period))
    if handshake:
        link_handshake(cfg, loop)
    return loop


def link_handshake(cfg: Config, loop) -> None:
    assert cfg.link is not None
    if not loop._link_handshake(cfg.link.connect_timeout):
        raise LinkError(f"link: no answer from the peer at {cfg.link.remote} within "
                        f"{cfg.link.connect_timeout:g} s (link.connect_timeout)")


def batches(cfg: Config, impl: str = "c", n_periods: int | None = None,
            batch: int = BATCH, link_stats: dict | None = None,
            lookahead: int = PIPELINE_DEPTH) -> Iterator[np.ndarray]:
    """Yield the run's record rows, ``batch`` periods at a time.

    Each yielded array is fresh (the caller may keep it).  With a link, ``link_stats`` (if
    given) receives the link's counters at the end.  ``lookahead``: batches the loop may
    compute ahead of the caller on its own thread; 0 runs each batch only when the caller
    asks for it (a caller that acts on the rig between batches, e.g. a test's injection,
    needs that)."""
    loop = make_loop(cfg, impl)
    total = cfg.n_periods if n_periods is None else n_periods
    stride = record.stride(cfg.joints)
    drv = bus.driver(cfg)
    if drv.real_bus and impl != "c":
        raise ValueError(f"the {drv.name} driver runs in the C loop only")
    if cfg.link is not None and impl != "c":
        raise ValueError("a link runs in the C loop only")
    drives = drv.attach(cfg, loop, lockstep=True)
    attach_link(cfg, loop, lockstep=True)
    def periods(stop: threading.Event | None = None) -> Iterator[np.ndarray]:
        done = 0
        while done < total and not (stop is not None and stop.is_set()):
            n = min(batch, total - done)
            out = np.empty((n, stride))
            loop.run(out, n)
            done += n
            yield out

    if lookahead <= 0:
        try:
            yield from periods()
        finally:
            _finish(cfg, loop, drives, link_stats)
        return
    q: queue.Queue = queue.Queue(lookahead)
    stop = threading.Event()

    def put(item) -> None:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def produce() -> None:
        # the only thread that touches the loop until it is joined
        try:
            for out in periods(stop):
                put(out)
            put(None)
        except BaseException as e:  # noqa: BLE001 - handed to the caller, raised there
            put(e)

    worker = threading.Thread(target=produce, name="bilateral-sim-loop", daemon=True)
    try:
        worker.start()
        while True:
            item = q.get()
            if item is None:
                break
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        worker.join()
        _finish(cfg, loop, drives, link_stats)


def _finish(cfg: Config, loop, drives, link_stats: dict | None) -> None:
    if link_stats is not None and cfg.link is not None:
        link_stats.update(loop._link_stats() or {})
    if drives is not None:
        drives.release()
        drives.close()


def run(cfg: Config, impl: str = "c", n_periods: int | None = None) -> np.ndarray:
    """All rows of a run as one (periods, stride) array."""
    parts = list(batches(cfg, impl, n_periods))
    if not parts:
        return np.empty((0, record.stride(cfg.joints)))
    return np.concatenate(parts)
