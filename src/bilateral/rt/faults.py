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


def describe_driver(stats: dict | None) -> str:
    """Which drive and why, from Loop.can_stats(), for a driver fault."""
    if not stats or not stats.get("fault_kind"):
        return ""
    kind = stats["fault_kind"]
    what = CAN_CAUSES.get(kind, f"cause {kind}")
    node = f"drive {stats['fault_node']}: " if stats["fault_node"] else "bus: "
    code = stats["fault_code"]
    detail = {1: f" for {code} periods", 9: f" for {code} periods", 2: f" 0x{code:04x}",
              3: f" 0x{code:04x}", 4: f" 0x{code:04x}"}.get(kind, "")
    if kind == 2:
        from ..bus.can import protocol

        detail += f" ({protocol.EMCY_NAMES.get(code, 'unknown code')})"
    return node + what + detail


def describe(word: int) -> str:
    """'e-stop, tracking error ...' for a fault word, 'none' for 0."""
    word = int(word)
    names = [name for bit, name in FAULTS.items() if word & bit]
    return ", ".join(names) if names else "none"
