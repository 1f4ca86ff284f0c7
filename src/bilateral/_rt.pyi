"""Type stub of bilateral._rt, the C core (rt_ext/).  The constants are the contract with the
Python side (rt_ext/bilateral_rt.h; tests/test_contract.py compares the two)."""

from collections.abc import Sequence
from typing import Any

Buffer = Any  # a writable float64 buffer (numpy array); collections.abc.Buffer is 3.12+

ACT_IMMEDIATE: int
ACT_NEXT_SAMPLE: int
CAN_BUS_GONE: int
CAN_BUS_OFF: int
CAN_DRIVE_FAULT: int
CAN_EMCY: int
CAN_ENCODER_BITS: int
CAN_ERROR_PASSIVE: int
CAN_NOT_ENABLED: int
CAN_TPDO_MISSING: int
CAN_TPDO_STALE: int
CAN_TX_ERROR: int
FAULT_COMMAND: int
FAULT_DRIVER: int
FAULT_ESTOP: int
FAULT_HEARTBEAT: int
FAULT_NONFINITE: int
FAULT_OVERRUN: int
FAULT_PERIOD: int
FAULT_POSITION: int
FAULT_STALL: int
FAULT_TRACKING: int
FAULT_VELOCITY: int
HEADER_FIELDS: tuple[str, ...]
HIST_BINS: int
JOINT_FIELDS: tuple[str, ...]
MAX_COUNT_PERIODS: int
MAX_DELAY: int
# EtherCAT process data and frame constants (rt_ext/ecat_pdo.h)
ECAT_ETHERTYPE: int
ECAT_CYCLIC_INDEX: int
ECAT_LOGICAL_BASE: int
ECAT_RX_CONTROLWORD: int
ECAT_RX_COMMAND: int
ECAT_RX_BYTES: int
ECAT_TX_STATUSWORD: int
ECAT_TX_POSITION: int
ECAT_TX_FORCE: int
ECAT_TX_ERROR: int
ECAT_TX_BYTES: int
ECAT_OD_CONTROLWORD: int
ECAT_OD_STATUSWORD: int
ECAT_OD_POSITION: int
ECAT_OD_ERROR_CODE: int
ECAT_OD_COMMAND: int
ECAT_OD_FORCE: int
ECAT_OD_RXPDO_MAP: int
ECAT_OD_TXPDO_MAP: int
ECAT_OD_RXPDO_ASSIGN: int
ECAT_OD_TXPDO_ASSIGN: int
ECAT_SM2_START: int
ECAT_SM3_START: int
ECAT_MBX_OUT_START: int
ECAT_MBX_IN_START: int
ECAT_MBX_SIZE: int
ECAT_WKC_SHORT: int
ECAT_FRAME_LOST: int
ECAT_LINK_DOWN: int
ECAT_NOT_OP: int
ECAT_DRIVE_FAULT: int
ECAT_NOT_ENABLED: int
ECAT_SEND_ERROR: int
MAX_JOINTS: int
MAX_REGISTER_BITS: int
MAX_SUBSTEPS: int
MIN_REGISTER_BITS: int
MODE_CONTACT: int
MODE_FREE: int
STATE_ARMED: int
STATE_CONFIGURED: int
STATE_ENGAGING: int
STATE_FAULT: int
STATE_RUNNING: int
STATE_STOPPED: int
STATE_STOPPING: int
SYNC_COUNTER_MAX: int
TINY: float
VEL_DIFFERENCE: int
VEL_EXACT: int
VEL_FILTERED: int
WIRE_COMMAND_MAX_STEPS: float
WIRE_COMMAND_STEPS_PER_V: float
WIRE_FORCE_MAX_STEPS: float
WIRE_FORCE_STEPS_PER_N: float

def probe_rt(priority: int, /) -> int:
    """0 when a thread can get SCHED_FIFO at this priority, else the errno."""

def filter_run(a: float, x: Buffer, y: Buffer, y0: float, /) -> None:
    """The controller's velocity smoother over a float64 buffer, into y."""

def gauss(seed: int, stream: int, out: Buffer, /) -> None:
    """The sensor noise stream (splitmix64 + Box-Muller) into a float64 buffer."""

class Loop:
    """The C loop: Loop(spec) with the dict built by bilateral.model.loop_spec()."""

    k: int
    stride: int
    def __init__(self, spec: dict[str, Any]) -> None: ...
    def run(self, out: Buffer, n: int) -> None:
        """n lock-step periods (GIL released), records into out[n * stride]."""
    def reset(self) -> None: ...
    def command(self, estop: bool | None = None, reset: bool = False) -> None:
        """E-stop and reset between lock-step batches."""
    def status(self) -> dict[str, int]:
        """Lock-step only: periods, fault, fault_active, state, reset_pending."""
    def attach_can(self, bus: Any, fd: int, master_nodes: Sequence[int],
                   slave_nodes: Sequence[int], wait_s: float, missing_limit: int, /) -> None: ...
    def can_stats(self) -> dict[str, int]:
        """The can driver's published counters and first fault cause (safe while it runs)."""
    def attach_ecat(self, ifname: str, n_slaves: int, stations: Sequence[int], wait_s: float,
                    wkc_missing_limit: int, dc: bool = False, ref_station: int = 0) -> None:
        """The ethercat driver on its own AF_PACKET socket on ifname (OSError if it cannot)."""
    def ecat_exchange(self, controlwords: Sequence[int], wait_s: float,
                      /) -> dict[str, Any] | None:
        """One set-up frame before the loop runs: wkc, expected_wkc and the inputs (lists in
        bus order), or None if it did not come back."""
    def ecat_stats(self) -> dict[str, Any]:
        """The ethercat driver's published counters, AL states and first fault cause."""

class Plant:
    """The plant alone, for the drive emulators: Plant(spec) with the dict built by
    bilateral.model.loop_spec() (its controller keys are ignored)."""

    def __init__(self, spec: dict[str, Any]) -> None: ...
    def sense(self, t: float, out: Buffer, /) -> None:
        """Readings at t into out: per side then joint, encoder register, force sensor (V),
        q, v, f_ext, f* (12 * joints float64)."""
    def advance(self, t: float, applied: Buffer, n_sub: int = -1, /) -> None:
        """Hold applied (2 * joints float64, master joints first) from t: one period
        (n_sub < 0, the loop's own step) or n_sub sub-steps of T/substeps."""
    def reset(self) -> None:
        """Back to q0, v0 and t = 0, the noise streams reseeded."""

class RealTime:
    """The hard-period runner of a Loop: RealTime(loop, params)."""

    def __init__(self, loop: Loop, params: dict[str, int]) -> None: ...
    def start(self) -> dict[str, int]: ...
    def command(self, **fields: float) -> None:
        """Write the mailbox: kp, kv, kd, pe, tmax_ns, estop, stop, force_stop, reset, ..."""
    def heartbeat(self) -> None: ...
    def drain(self, out: Buffer, /) -> int: ...
    def join(self, timeout: float = -1, /) -> bool: ...
    def status(self) -> dict[str, Any]: ...
    def histogram(self, out: Buffer, /) -> None: ...
