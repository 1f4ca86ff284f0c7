"""python-can interface ``bilateral``: a virtual CAN bus with vcan semantics across processes.

``can.Bus(interface="bilateral", channel="vcan0")`` behaves like a CAN_RAW socket on a vcan
interface: a frame one node sends reaches every other node on the channel (whose filters accept
it), in the order it was sent, and is not echoed to its sender unless
``receive_own_messages=True``.  It exists because this kernel has no AF_CAN/vcan; on machines
that have them, ``interface="socketcan"`` is the same bus (see hil/setup-vcan.sh).

The frames are Linux ``struct can_frame`` bytes end to end: ``bus.fileno()`` is a
SOCK_SEQPACKET socket on which every message is exactly one 16-byte ``struct can_frame``, so
C code can read()/write() it exactly as it would a CAN_RAW socket.  The filters of
``can_filters``/``set_filters()`` are applied by the hub, so raw fd readers see only matching
frames too.

Per channel one hub process (``bilateral.bus.can.hub``; ``hub_protocol`` documents the wire) fans
the frames out; the first node that finds none starts it, and it exits a couple of seconds
after its last node has left.  Extras over python-can's API: ``stats()`` (this node's frames
sent/received/dropped), ``hub_stats()`` (every node on the channel) and ``inject_error(kind)``
(a SocketCAN error frame to every node: "bus-off", "error-passive", ...).
"""

from __future__ import annotations

import json
import math
import os
import select
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import can
from can import BusABC, BusState, CanProtocol, Message

from . import hub_protocol as hub
from .hub_protocol import (
    CAN_EFF_FLAG,
    CAN_EFF_MASK,
    CAN_ERR_BUSOFF,
    CAN_ERR_CRTL,
    CAN_ERR_CRTL_ACTIVE,
    CAN_ERR_CRTL_RX_PASSIVE,
    CAN_ERR_CRTL_RX_WARNING,
    CAN_ERR_CRTL_TX_PASSIVE,
    CAN_ERR_CRTL_TX_WARNING,
    CAN_ERR_FLAG,
    CAN_ERR_RESTARTED,
    CAN_MAX_DLEN,
    CAN_RTR_FLAG,
    CAN_SFF_MASK,
    ERROR_FRAMES,
    PROTOCOL_VERSION,
)
from .protocol import CAN_FRAME

__all__ = ["BilateralVirtualBus", "message_to_frame", "frame_to_message", "ERROR_KINDS"]

ERROR_KINDS = tuple(ERROR_FRAMES)
CONNECT_TIMEOUT_S = 5.0
REQUEST_TIMEOUT_S = 5.0
_RECV_SIZE = 128      # larger than a frame, so a wrong-size message could not hide
_PASSIVE = CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE
_WARNING = CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING


def message_to_frame(msg: Message) -> bytes:
    """Pack like python-can's socketcan backend (``build_can_frame``) for classic frames."""
    if msg.is_fd:
        raise ValueError("the bilateral virtual bus carries classic CAN only (no CAN FD)")
    data = bytes(msg.data or b"")
    if msg.dlc > CAN_MAX_DLEN or len(data) > CAN_MAX_DLEN:
        raise ValueError(f"classic CAN frame has at most 8 data bytes (dlc {msg.dlc}, "
                         f"{len(data)} bytes)")
    can_id = msg.arbitration_id
    if msg.is_extended_id:
        can_id |= CAN_EFF_FLAG
    if msg.is_remote_frame:
        can_id |= CAN_RTR_FLAG
    if msg.is_error_frame:
        can_id |= CAN_ERR_FLAG
    return CAN_FRAME.pack(can_id, msg.dlc, data)     # '8s' zero-pads the data


def frame_to_message(frame: bytes, timestamp: float, channel: Any = None) -> Message:
    """Unpack like python-can's socketcan backend (``capture_message``)."""
    can_id, dlc, data = CAN_FRAME.unpack(frame)
    ext = bool(can_id & CAN_EFF_FLAG)
    return Message(timestamp=timestamp, channel=channel,
                   arbitration_id=can_id & (CAN_EFF_MASK if ext else CAN_SFF_MASK),
                   is_extended_id=ext, is_remote_frame=bool(can_id & CAN_RTR_FLAG),
                   is_error_frame=bool(can_id & CAN_ERR_FLAG), is_rx=True,
                   dlc=dlc, data=data[:dlc])


def _wire_filters(filters) -> list | None:
    if not filters:
        return None
    return [[int(f["can_id"]), int(f["can_mask"]),
             None if f.get("extended") is None else bool(f["extended"])] for f in filters]


def _start_hub(channel: str, timeout: float) -> None:
    """Run ``python -m bilateral.bus.can.hub --detach CHANNEL``; it returns once a hub (this one,
    or one another node started first) is listening on the channel."""
    import bilateral
    # The hub must be this very code, whatever the caller's sys.path or install looks like.
    root = str(Path(bilateral.__file__).resolve().parent.parent)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    try:
        # stderr is a pipe only until the hub daemonizes (then /dev/null), so a hub that
        # cannot even start says why here.
        proc = subprocess.run([sys.executable, "-m", "bilateral.bus.can.hub", "--detach", channel],
                              stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, start_new_session=True, env=env,
                              timeout=max(timeout, 0.5))
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise can.CanInitializationError(f"cannot start the hub for {channel!r}: {exc}") from exc
    if proc.returncode not in (hub.EXIT_LISTENING, hub.EXIT_IN_USE):
        raise can.CanInitializationError(
            f"hub for {channel!r} exited with {proc.returncode}: "
            f"{proc.stderr.decode(errors='replace').strip()}")


def _wait(sock: socket.socket, event: int, timeout: float | None) -> bool:
    # poll, not select: select() fails outright on fds >= 1024 in fd-heavy processes.  One
    # poll object per call, because CPython refuses concurrent poll() on a shared one.
    p = select.poll()
    p.register(sock, event)
    return bool(p.poll(-1 if timeout is None else max(0, math.ceil(timeout * 1000))))


class _Retry(Exception):
    """The hub went away mid-handshake (it was just exiting): connect again."""


def _recv_json(sock: socket.socket) -> dict:
    raw = sock.recv(hub.CTL_MAX)
    if not raw:
        raise _Retry("hub closed the connection")
    return json.loads(raw)


class BilateralVirtualBus(BusABC):
    """A node on a bilateral virtual CAN channel (any name; ``"vcan0"`` if none is given).

    :param receive_own_messages: also deliver this node's frames back to it (as vcan does
        with CAN_RAW_RECV_OWN_MSGS).
    :param connect_timeout: seconds to find or start the hub and join the channel.
    """

    def __init__(self, channel: Any = None, can_filters=None, receive_own_messages: bool = False,
                 connect_timeout: float = CONNECT_TIMEOUT_S, **kwargs: Any):
        if kwargs.get("fd"):
            raise can.CanInterfaceNotImplementedError(
                "the bilateral virtual bus carries classic CAN only (no CAN FD)")
        self.channel = "vcan0" if channel is None else str(channel)
        self._address = hub.address(self.channel)
        self._lock = threading.Lock()
        self._state = BusState.ACTIVE
        self._can_protocol = CanProtocol.CAN_20
        self._filters_sent = _wire_filters(can_filters)
        self._ctl, self._data, hello = self._join(bool(receive_own_messages), self._filters_sent,
                                                  connect_timeout)
        self.node_id = hello["id"]
        self.hub_pid = hello["hub_pid"]
        self.channel_info = (f"bilateral virtual CAN channel {self.channel!r} "
                             f"(node {self.node_id}, hub pid {self.hub_pid})")
        try:
            super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)
        except Exception:
            self._close_sockets()
            raise

    # ---- joining ------------------------------------------------------------------------
    def _join(self, own: bool, filters, timeout: float):
        deadline = time.monotonic() + timeout
        last: BaseException | None = None
        while (left := deadline - time.monotonic()) > 0:
            ctl = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            data = None
            try:
                ctl.settimeout(left)
                try:
                    ctl.connect(self._address)
                except (ConnectionRefusedError, FileNotFoundError) as exc:
                    last = exc
                    ctl.close()
                    _start_hub(self.channel, deadline - time.monotonic())
                    continue
                # Filters go in the hello, so no unfiltered frame can slip in before them.
                ctl.send(json.dumps({"op": "hello", "v": PROTOCOL_VERSION,
                                     "receive_own_messages": own, "filters": filters}).encode())
                hello = _recv_json(ctl)
                if not hello.get("ok"):
                    raise can.CanInitializationError(f"hub refused us: {hello.get('error')}")
                data = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
                data.settimeout(max(deadline - time.monotonic(), 0.1))
                data.connect(self._address)
                data.send(json.dumps({"op": "attach", "v": PROTOCOL_VERSION,
                                      "token": hello["token"]}).encode())
                ack = _recv_json(data)
                if not ack.get("ok"):
                    raise can.CanInitializationError(f"hub refused data link: {ack.get('error')}")
                # Blocking, like a fresh CAN_RAW socket: the C loop may set O_NONBLOCK itself;
                # Python-side timeouts use poll() and MSG_DONTWAIT instead.
                data.settimeout(None)
                ctl.settimeout(REQUEST_TIMEOUT_S)
                return ctl, data, hello
            except (_Retry, ConnectionError, TimeoutError) as exc:
                last = exc
                ctl.close()
                if data is not None:
                    data.close()
                time.sleep(0.005)
            except BaseException:
                ctl.close()
                if data is not None:
                    data.close()
                raise
        raise can.CanInitializationError(
            f"could not join bilateral virtual CAN channel {self.channel!r} within "
            f"{timeout} s: {last}")

    def _request(self, **req) -> dict:
        if self._is_shutdown:
            raise can.CanOperationError("bus is shut down")
        with self._lock:
            try:
                self._ctl.send(json.dumps(req).encode())
                reply = _recv_json(self._ctl)
            except (_Retry, OSError) as exc:
                raise can.CanOperationError(f"hub of {self.channel!r} is gone: {exc}") from exc
        if not reply.pop("ok", False):
            raise can.CanOperationError(f"hub refused {req['op']!r}: {reply.get('error')}")
        return reply

    # ---- python-can interface -------------------------------------------------------------
    def send(self, msg: Message, timeout: float | None = None) -> None:
        """Send one frame; ``timeout=None`` blocks while this node's send queue is full, a
        number waits at most that long and then raises CanOperationError."""
        frame = message_to_frame(msg)
        try:
            if timeout is None:
                self._data.send(frame, socket.MSG_NOSIGNAL)
                return
            try:
                self._data.send(frame, socket.MSG_DONTWAIT | socket.MSG_NOSIGNAL)
            except BlockingIOError:
                if not _wait(self._data, select.POLLOUT, timeout):
                    raise can.CanOperationError("Transmit buffer full") from None
                self._data.send(frame, socket.MSG_DONTWAIT | socket.MSG_NOSIGNAL)
        except BlockingIOError:
            raise can.CanOperationError("Transmit buffer full") from None
        except (OSError, ValueError) as exc:
            raise can.CanOperationError(f"Failed to transmit: {exc}",
                                        getattr(exc, "errno", None)) from exc

    def _recv_internal(self, timeout: float | None):
        sock = self._data
        try:
            try:
                frame = sock.recv(_RECV_SIZE, socket.MSG_DONTWAIT)
            except BlockingIOError:
                if timeout is not None and timeout <= 0:
                    return None, True
                if not _wait(sock, select.POLLIN, timeout):
                    return None, True
                try:
                    frame = sock.recv(_RECV_SIZE, socket.MSG_DONTWAIT)
                except BlockingIOError:     # another thread read it first
                    return None, True
        except (OSError, ValueError) as exc:
            raise can.CanOperationError(f"Failed to receive: {exc}",
                                        getattr(exc, "errno", None)) from exc
        timestamp = time.time()
        if not frame:
            raise can.CanOperationError(f"hub of {self.channel!r} closed the connection")
        msg = frame_to_message(frame, timestamp, self.channel)
        if msg.is_error_frame:
            self._track_state(msg)
        # The hub has filtered already (and lets error frames through, like SocketCAN).
        return msg, True

    def _track_state(self, msg: Message) -> None:
        cls, d1 = msg.arbitration_id, (msg.data[1] if len(msg.data) > 1 else 0)
        if cls & CAN_ERR_BUSOFF:
            self._state = BusState.ERROR
        elif cls & CAN_ERR_CRTL and d1 & _PASSIVE:
            self._state = BusState.PASSIVE
        elif cls & CAN_ERR_CRTL and d1 & (CAN_ERR_CRTL_ACTIVE | _WARNING):
            self._state = BusState.ACTIVE       # warning is still error-active
        elif cls & CAN_ERR_RESTARTED:
            self._state = BusState.ACTIVE

    @property
    def state(self) -> BusState:
        """From the error frames this node has received through ``recv()`` (a raw fd reader
        sees them too but does not update this)."""
        return self._state

    @state.setter
    def state(self, new_state: BusState) -> None:
        # as BusABC's: the state follows the error frames; no node can set the channel's
        raise NotImplementedError("Property is not implemented.")

    def _apply_filters(self, filters) -> None:
        wire = _wire_filters(filters)
        if wire == self._filters_sent:
            return   # e.g. BusABC.__init__ re-applying what the hello already set
        self._request(op="set", filters=wire)
        self._filters_sent = wire

    def fileno(self) -> int:
        return self._data.fileno()

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        self._close_sockets()

    def _close_sockets(self) -> None:
        for s in (getattr(self, "_data", None), getattr(self, "_ctl", None)):
            if s is not None:
                s.close()

    @staticmethod
    def _detect_available_configs():
        """Channels whose hub is running now (read from /proc/net/unix)."""
        prefix = "@" + hub.ADDRESS_PREFIX[1:].decode()
        found = []
        try:
            with open("/proc/net/unix") as f:
                next(f)
                for line in f:
                    parts = line.split(None, 7)
                    # Flags 00010000 = listening (__SO_ACCEPTCON), type 0005 = SEQPACKET
                    if (len(parts) == 8 and parts[3] == "00010000" and parts[4] == "0005"
                            and parts[7].startswith(prefix)):
                        name = parts[7].rstrip("\n")[len(prefix):]
                        if name not in found:
                            found.append(name)
        except OSError:
            return []
        return [{"interface": "bilateral", "channel": name} for name in found]

    # ---- extras -----------------------------------------------------------------------------
    def stats(self) -> dict:
        """This node's counters, as the hub keeps them: ``sent`` (frames it wrote),
        ``received`` (queued to it), ``dropped`` (lost because its queue was full) and
        ``invalid`` (raw writes that were not one 16-byte classic frame)."""
        r = self._request(op="stats")
        return {k: r[k] for k in ("sent", "received", "dropped", "invalid")}

    def hub_stats(self) -> dict:
        """The hub's view of the channel: its pid and every node (id, pid, counters)."""
        return self._request(op="hub")

    def set_receive_own_messages(self, on: bool) -> None:
        self._request(op="set", receive_own_messages=bool(on))

    def inject_error(self, kind: str) -> None:
        """Broadcast a SocketCAN error frame to every node on the channel, this one included:
        ``"bus-off"`` (CAN_ERR_BUSOFF), ``"error-passive"`` (CAN_ERR_CRTL, rx/tx passive),
        ``"error-warning"``, ``"error-active"`` (back to active) or ``"restarted"``."""
        if kind not in ERROR_FRAMES:
            raise ValueError(f"unknown error kind {kind!r}; one of {', '.join(ERROR_KINDS)}")
        self._request(op="inject_error", kind=kind)
