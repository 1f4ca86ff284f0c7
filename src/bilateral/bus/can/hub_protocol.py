"""The protocol between the nodes of a virtual CAN channel (``vbus``) and its hub (``hub``):
the address, the handshake, the frames, the error frames and the filters.  Both ends import it;
like the hub, it must stay quick to import.

Address: the Linux *abstract* Unix socket ``"\\0bilateral-vcan-" + CHANNEL``, SOCK_SEQPACKET.
Abstract names vanish with the process that bound them, so a crashed hub leaves nothing stale
behind, and bind() settles the race between nodes that each started a hub: the loser gets
EADDRINUSE and exits (``EXIT_IN_USE``).

Wire protocol (one SOCK_SEQPACKET message each; JSON objects are UTF-8):

* Each node opens two connections.  The *control* connection starts with
  ``{"op": "hello", "v": 1, "receive_own_messages": bool, "filters": [[can_id, can_mask,
  extended], ...] | null}`` and gets ``{"ok": true, "id": N, "token": HEX, "hub_pid": P}``.
* The *data* connection's first message is ``{"op": "attach", "v": 1, "token": HEX}``; the hub
  answers on it with ``{"ok": true, "id": N}`` once the node is a receiver, or with ``{"ok":
  false, "error": TEXT}`` (and closes both connections) when it cannot be: at most
  ``MAX_NODES`` (1024, rt_ext/vcan_hub.h's BL_VCAN_MAX_NODES) nodes are attached at a time.
  From then on every message in either direction is exactly one 16-byte Linux ``struct
  can_frame`` (``<IB3x8s``), nothing else, so C code can read()/write() the socket as it would
  a CAN_RAW socket.
* Later control requests, each answered by one reply ``{"ok": true, ...}`` or
  ``{"ok": false, "error": TEXT}``: ``set`` (``receive_own_messages`` and/or ``filters``),
  ``stats`` (this node's ``sent``/``received``/``dropped``/``invalid``), ``hub`` (all nodes), and
  ``inject_error`` (``kind``: one of ``ERROR_FRAMES``).  Before acting on a control request the
  hub first forwards whatever that node has already written on its data connection, so a
  request is ordered after the node's earlier frames (stats count them; an injected error
  follows them).

Filters are matched as python-can matches them (``accepts``); error frames (CAN_ERR_FLAG)
bypass them, as on a SocketCAN socket whose error mask is all ones (python-can's default).
"""

from __future__ import annotations

from .protocol import CAN_FRAME

PROTOCOL_VERSION = 1
ADDRESS_PREFIX = b"\0bilateral-vcan-"
MAX_CHANNEL_BYTES = 108 - len(ADDRESS_PREFIX)   # sun_path is 108 bytes
FRAME_SIZE = CAN_FRAME.size                       # 16

CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_SFF_MASK = 0x000007FF
CAN_EFF_MASK = 0x1FFFFFFF
CAN_MAX_DLEN = 8

# <linux/can/error.h>
CAN_ERR_DLC = 8
CAN_ERR_CRTL = 0x00000004
CAN_ERR_BUSOFF = 0x00000040
CAN_ERR_RESTARTED = 0x00000100
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40


def _error_frame(cls: int, data1: int = 0) -> bytes:
    return CAN_FRAME.pack(CAN_ERR_FLAG | cls, CAN_ERR_DLC, bytes([0, data1, 0, 0, 0, 0, 0, 0]))


# What a SocketCAN driver delivers for each state change.  "bus-off" and "error-passive" are
# the faults; the others exist so a test can bring the node back.
ERROR_FRAMES = {
    "bus-off": _error_frame(CAN_ERR_BUSOFF),
    "error-passive": _error_frame(CAN_ERR_CRTL, CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE),
    "error-warning": _error_frame(CAN_ERR_CRTL, CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING),
    "error-active": _error_frame(CAN_ERR_CRTL, CAN_ERR_CRTL_ACTIVE),
    "restarted": _error_frame(CAN_ERR_RESTARTED),
}

CTL_MAX = 1 << 16          # bytes in one control message
MAX_NODES = 1024           # attached nodes at a time (rt_ext/vcan_hub.h: BL_VCAN_MAX_NODES)

# the exit status of ``python -m bilateral.bus.can.hub --detach``
EXIT_LISTENING = 0
EXIT_IN_USE = 3            # another hub holds the name: fine, connect to it

# compiled filters: (can_id & mask, mask, want_eff) each; None accepts everything
Filters = tuple[tuple[int, int, int | None], ...] | None


def address(channel: str) -> bytes:
    name = str(channel).encode()
    if not name or b"\0" in name or len(name) > MAX_CHANNEL_BYTES:
        raise ValueError(f"channel name must be 1..{MAX_CHANNEL_BYTES} bytes without NUL: "
                         f"{channel!r}")
    return ADDRESS_PREFIX + name


def compile_filters(filters: list | None) -> Filters:
    """Wire filters -> tuple of (can_id & mask, mask, want_eff) or None (= accept all).

    ``want_eff`` is None when the filter has no "extended" key.  Matching mirrors python-can's
    ``BusABC._matches_filters`` on the arbitration id as python-can's socketcan parser would
    extract it (11 bits for standard frames, 29 for extended)."""
    if not filters:
        return None
    out: list[tuple[int, int, int | None]] = []
    for f in filters:
        can_id, can_mask, ext = f
        can_id, can_mask = int(can_id), int(can_mask)
        want = None if ext is None else (CAN_EFF_FLAG if ext else 0)
        out.append((can_id & can_mask, can_mask, want))
    return tuple(out)


def accepts(filters: Filters, word: int) -> bool:
    if filters is None or word & CAN_ERR_FLAG:
        return True
    eff = word & CAN_EFF_FLAG
    arb = word & (CAN_EFF_MASK if eff else CAN_SFF_MASK)
    for can_id, mask, want in filters:
        if want is not None and want != eff:
            continue
        if arb & mask == can_id:
            return True
    return False
