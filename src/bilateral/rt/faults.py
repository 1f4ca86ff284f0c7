"""Names for the loop's fault bits and lifecycle states (the codes come from the C core)."""

from __future__ import annotations

from .. import _rt

FAULTS = {
    _rt.FAULT_OVERRUN: "overrun (consecutive overruns over the limit)",
    _rt.FAULT_NONFINITE: "non-finite input (NaN or Inf)",
    _rt.FAULT_POSITION: "position limit",
    _rt.FAULT_VELOCITY: "velocity limit",
    _rt.FAULT_COMMAND: "command limit",
    _rt.FAULT_TRACKING: "tracking error over its threshold too long",
    _rt.FAULT_HEARTBEAT: "supervisor heartbeat lost",
    _rt.FAULT_ESTOP: "e-stop",
    _rt.FAULT_PERIOD: "measured period over the exact T_max",
    _rt.FAULT_DRIVER: "driver error",
    _rt.FAULT_STALL: "stall (a wake later than rt.max_stall: the drives held the last command)",
    _rt.FAULT_CHANNEL: "channel (no newer sample from the far side for longer than "
                       "channel.timeout)",
}

STATES = {
    _rt.STATE_CONFIGURED: "configured",
    _rt.STATE_ARMED: "armed",
    _rt.STATE_RUNNING: "running",
    _rt.STATE_STOPPING: "stopping",
    _rt.STATE_STOPPED: "stopped",
    _rt.STATE_FAULT: "fault",
    _rt.STATE_ENGAGING: "engaging",
}


CAN_CAUSES = {
    _rt.CAN_TPDO_MISSING: "TPDO missing", _rt.CAN_EMCY: "EMCY",
    _rt.CAN_DRIVE_FAULT: "drive in fault (statusword)",
    _rt.CAN_NOT_ENABLED: "drive left operation enabled (statusword)",
    _rt.CAN_BUS_OFF: "bus-off", _rt.CAN_ERROR_PASSIVE: "error-passive",
    _rt.CAN_TX_ERROR: "transmit error", _rt.CAN_BUS_GONE: "bus gone (end of stream)",
    _rt.CAN_TPDO_STALE: "TPDO stale (answers an older SYNC)",
}


ECAT_CAUSES = {
    _rt.ECAT_WKC_SHORT: "working counter short", _rt.ECAT_FRAME_LOST: "frame not returned",
    _rt.ECAT_LINK_DOWN: "link down", _rt.ECAT_NOT_OP: "slave left OP",
    _rt.ECAT_DRIVE_FAULT: "drive in fault (statusword)",
    _rt.ECAT_NOT_ENABLED: "drive left operation enabled (statusword)",
    _rt.ECAT_SEND_ERROR: "frame could not be sent",
    _rt.ECAT_EMCY: "EMCY from the drive (mailbox)",
}


def describe_ecat(stats: dict) -> str:
    """Which slave and why, from Loop.ecat_stats(), for a driver fault: 'slave 2 (slave joint
    0): slave left OP: SAFE-OP + error, AL status code 0x001b (Sync manager watchdog)'."""
    kind = stats.get("fault_kind", 0)
    if not kind:
        return ""
    code, pos = stats["fault_code"], stats["fault_slave"]
    what = ECAT_CAUSES.get(kind, f"cause {kind}")
    where = "bus: "
    if pos:
        n = max(1, len(stats.get("al", ())) // 2)
        side, j = ("master", pos - 1) if pos - 1 < n else ("slave", pos - 1 - n)
        where = f"slave {pos - 1} ({side} joint {j}): "
    from ..bus.ethercat import protocol

    detail = ""
    if kind in (_rt.ECAT_WKC_SHORT,):
        detail = f": {code & 0xFFFF} of {code >> 16}"
    elif kind == _rt.ECAT_FRAME_LOST:
        detail = f" for {code} periods"
    elif kind == _rt.ECAT_NOT_OP:
        al = code >> 16
        detail = (f": {protocol.al_state_name(code & 0xFFFF)}, AL status code 0x{al:04x} "
                  f"({protocol.al_code_name(al)})")
    elif kind in (_rt.ECAT_DRIVE_FAULT, _rt.ECAT_EMCY):
        err = code & 0xFFFF
        if kind == _rt.ECAT_EMCY:
            return (where + what + f": error code 0x{err:04x} "
                    f"({protocol.emcy_name(err)}), error register "
                    f"0x{code >> 16 & 0xFF:02x}")
        detail = (f" 0x{code >> 16:04x}, error code 0x{err:04x} "
                  f"({protocol.emcy_name(err)})")
    elif kind == _rt.ECAT_NOT_ENABLED:
        detail = f" 0x{code:04x} ({protocol.state_402(code)})"
    elif kind in (_rt.ECAT_LINK_DOWN, _rt.ECAT_SEND_ERROR) and code:
        import os

        detail = f" ({os.strerror(code)})"
    return where + what + detail


def describe_driver(stats: dict | None) -> str:
    """Which drive and why, from Loop.can_stats() or Loop.ecat_stats(), for a driver fault."""
    if not stats or not stats.get("fault_kind"):
        return ""
    if stats.get("bus") == "ethercat":
        return describe_ecat(stats)
    kind = stats["fault_kind"]
    what = CAN_CAUSES.get(kind, f"cause {kind}")
    node = f"drive {stats['fault_node']}: " if stats["fault_node"] else "bus: "
    code = stats["fault_code"]
    detail = {1: f" for {code} periods", 9: f" for {code} periods", 2: f" 0x{code:04x}",
              3: f" 0x{code:04x}", 4: f" 0x{code:04x}"}.get(kind, "")
    if kind == 2:
        from ..bus.can import protocol

        detail += f" ({protocol.emcy_name(code)})"
    return node + what + detail


def describe(word: int) -> str:
    """'e-stop, tracking error ...' for a fault word, 'none' for 0."""
    word = int(word)
    names = [name for bit, name in FAULTS.items() if word & bit]
    return ", ".join(names) if names else "none"
