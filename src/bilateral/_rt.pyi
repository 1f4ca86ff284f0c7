"""Type stub of bilateral._rt, the C core (rt_ext/).  The constants are the contract with the
Python side (rt_ext/bilateral_rt.h; tests/test_contract.py compares the two)."""

from collections.abc import Sequence
from typing import Any, overload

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
FAULT_CHANNEL: int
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
ECAT_EMCY: int
ARCH_POSITION_POSITION: int
ARCH_FORCE_POSITION: int
ARCH_FOUR_CHANNEL: int
ARCH_IDENTIFY: int
PASSIVITY_NONE: int
PASSIVITY_OBSERVER: int
PASSIVITY_TDPA: int
CHAN_DELAY_CONSTANT: int
CHAN_DELAY_UNIFORM: int
CHAN_DELAY_TRACE: int
CHAN_LOSS_NONE: int
CHAN_LOSS_BERNOULLI: int
CHAN_LOSS_GILBERT: int
MAX_CHANNEL_TRACE: int
STREAM_CHANNEL: int
STREAM_JITTER: int
ECAT_REG_SM1: int
ECAT_MBX_PEEK: int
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
# the normal generator's ziggurat (rt_ext/plant.c): layer widths and their densities
ZIG_X: tuple[float, ...]
ZIG_F: tuple[float, ...]
ZIG_R: float
ZIG_MAX_TRIES: int
# the trace encoder's wire types (rt_ext/trace_encode.h)
TRACE_F64: int
TRACE_U64: int
TRACE_I64: int
TRACE_U32: int
TRACE_U8: int


class TraceEncoder:
    """Sample records to MCAP message records (rt_ext/trace_encode.c): TraceEncoder(k_col,
    t_col, messages), messages a sequence of (channel id, [(record column, TRACE_* type),
    ...]) that trace/writer.py builds from trace/format.py."""

    row_bytes: int
    def __init__(self, k_col: int, t_col: int,
                 messages: Sequence[tuple[int, Sequence[tuple[int, int]]]]) -> None: ...
    @overload
    def encode(self, rows: Any, /) -> bytes:
        """The message records of each row of the C-contiguous float64 (n, stride) rows, in
        order, with the GIL released: a new bytes, or written at the start of the writable
        buffer ``out`` (then the number of bytes written).  ValueError((row, message, field))
        for the first value the wire cannot carry exactly (message -1: the row's t or k)."""
    @overload
    def encode(self, rows: Any, out: Any, /) -> int: ...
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
    # the link (rt_ext/module_link.c; sim.attach_link and the supervisor drive them)
    def _attach_link(self, fd: int, side: int, lockstep: bool, lockstep_timeout: float,
                     emulate: bool, remote_host: str, remote_port: int,
                     first_wait: int, /) -> None: ...
    def _link_handshake(self, timeout_s: float, /) -> bool: ...
    def _link_stats(self) -> dict[str, int] | None: ...
    def attach_can(self, bus: Any, fd: int, master_nodes: Sequence[int],
                   slave_nodes: Sequence[int], wait_s: float, missing_limit: int, /) -> None: ...
    def can_stats(self) -> dict[str, int]:
        """The can driver's published counters and first fault cause (safe while it runs)."""
    def attach_ecat(self, ifname: str, n_slaves: int, stations: Sequence[int], wait_s: float,
                    wkc_missing_limit: int, dc: bool = False, ref_station: int = 0,
                    op_grace: int = 0,
                    mailboxes: Sequence[tuple[int, int] | None] | None = None) -> None:
        """The ethercat driver on its own AF_PACKET socket on ifname (OSError if it cannot);
        op_grace > 0: the slaves reach OP while the loop runs, within that many periods;
        mailboxes: each slave's SM1 (start, length), watched for an EMCY while it runs."""
    def ecat_exchange(self, controlwords: Sequence[int], wait_s: float,
                      /) -> dict[str, Any] | None:
        """One set-up frame before the loop runs: wkc, expected_wkc and the inputs (lists in
        bus order), or None if it did not come back."""
    def ecat_stats(self) -> dict[str, Any]:
        """The ethercat driver's published counters, AL states and first fault cause."""
    def driver_stats(self) -> dict[str, Any]:
        """ecat_stats() with the ethercat driver attached, else can_stats()."""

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

# The CiA 402 state machine every emulated drive shares (rt_ext/cia402.c): states are indices
# into CIA402_STATES, whose names are hil/cia402.py's.
CIA402_STATES: tuple[str, ...]

def cia402_next(state: int, controlword: int, /) -> int:
    """The state after controlword (a fault reset is an edge: the caller handles it)."""

def cia402_statusword(state: int, /) -> int:
    """The statusword's state bits of a state."""

class EcatSlaves:
    """An emulated EtherCAT segment (rt_ext/ecat_esc*.c, ecat_emu*.c): one ESC + CiA 402 drive
    per drive of spec (bilateral.model.loop_spec), positions 0..joints-1 the master side's
    joints, then the slave side's, in front of the one C plant.

    eeprom[i]: slave i's SII image (even length, >= 128 bytes; its config-area CRC is checked,
    its words 0x18-0x1B give the mailbox SyncManagers).  options: complete_access (bool,
    default True; reported in stats(), the CoE server enforces it), watchdog_off (the SM
    watchdog 0x0420 = 0 at power-up), lockstep (default True: the plant advances one period
    per cyclic frame, else by the wall clock), watchdog_ms (the drives' command watchdog at
    power-on, default 50), eeprom_read_bytes (4 or 8, default 8), priority (SCHED_FIFO of the
    thread, 0 none; falls back to normal, stats()["priority_ok"]), sample_ring (0, or a power
    of two: keep that many per-cycle plant samples for samples(), `bilateral hil --live`).

    A cyclic frame (a logical datagram reaching SM2/SM3 of a slave in SAFE-OP/OP) with a slave
    in OP is a plant cycle: the RxPDOs received since the last one are taken over, the plant
    is sensed and the TxPDOs written, then the frame's datagrams run.  Entering INIT gives a
    fresh plant (the drives' CiA 402 state stays).  While the thread runs, control calls are
    queued for it (applied within a wake-up) and readings are published snapshots."""

    n_slaves: int
    def __init__(self, spec: dict[str, Any], eeprom: Sequence[bytes],
                 options: dict[str, int | bool] = ...) -> None: ...
    def process(self, frame: bytes, /) -> bytes | None:
        """One Ethernet frame through every ESC (GIL released): the frame as it leaves the
        last slave, or None (not EtherCAT, malformed, or an injected drop/silence/link
        down; counted).  The thread's own code; refused while the thread runs."""
    def open(self, ifname: str, /) -> None:
        """An AF_PACKET socket for EtherType 0x88A4 on ifname (OSError saying why)."""
    def start(self) -> None: ...
    def stop(self) -> None: ...
    def close(self) -> None:
        """stop(), and close the socket."""
    def samples(self, out: Any, /) -> int:
        """Move up to len(out) / record.stride(joints) plant samples into the float64 buffer
        out, oldest first (record rows of the drive's view: the controller's fields NaN);
        the count.  0 without options sample_ring.  Never waits."""
    def mailbox_take(self, slave: int, /) -> bytes | None:
        """The master's message in SM0 (the whole buffer, header included), once."""
    def mailbox_put(self, slave: int, data: bytes, /) -> bool:
        """Fill SM1 and mark it full; False while the master has not read the last one."""
    def mailbox_fd(self) -> int:
        """An eventfd, readable when a mailbox message or an emergency waits (read 8 bytes
        to clear it)."""
    def emcy_take(self, slave: int, /) -> tuple[int, int] | None:
        """The drive's next emergency: (error code, error register); code 0 after a fault
        reset."""
    def al_status(self, slave: int, /) -> tuple[int, int]:
        """(AL status 0x0130, AL status code 0x0134)."""
    def inits(self, slave: int, /) -> int:
        """Times the slave entered INIT: each one a new session of its mailbox."""
    def set_al_error(self, slave: int, code: int, /) -> None:
        """A local error: OP -> SAFE-OP (else the state stays), error flag, that code."""
    def drive(self, slave: int, /) -> dict[str, Any]:
        """statusword, controlword, error_code, error_register, command_uv, cia402_state
        (index), cia402_name, output (V), watchdog_trips, fault_resets, fault_resets_refused,
        cycles, wkc, sm_watchdog_expiries."""
    def drive_set(self, slave: int, key: str, value: int, /) -> None:
        """controlword (as an SDO write of 0x6040), error_code (a drive fault with that
        0x603F), overcurrent (1 a fault, 2 one whose cause persists, 0 the cause gone),
        watchdog_ms (the drive's command watchdog, 0 off)."""
    def inject(self, name: str, n: int = 1, **kw: int) -> None:
        """Frame faults: drop (the next n frames unanswered), delay_us (the next n answered
        us= microseconds late), corrupt_wkc (n frames with every working counter one short),
        silent / link_down (n != 0 on, 0 off), clear."""
    def reset_plant(self) -> None:
        """A fresh plant, the drives at power-on."""
    def reg_write(self, slave: int, addr: int, data: bytes, /) -> None:
        """Write up to 8 bytes as the master would (its side effects included)."""
    def reg_read(self, slave: int, addr: int, n: int, /) -> bytes:
        """The ESC's memory (registers and process RAM); refused while the thread runs."""
    def stats(self) -> dict[str, Any]:
        """frames, malformed, foreign, dropped, silenced, link_down_frames, delayed,
        corrupted, cyclic, sent, send_errors, recv_errors, commands, sessions,
        work_ns_total, work_ns_max, plant_cycles, complete_access, lockstep, watchdog_off,
        priority_ok, wkc (per slave, its working-counter contributions)."""

class VcanHub:
    """The forwarding core of a virtual CAN hub (rt_ext/vcan_hub.h), for bus/can/hub.py: the
    data connections' frames fanned out in C; the hub's one thread calls every method."""

    def __init__(self) -> None: ...
    def watch(self, fd: int, /) -> None:
        """Report fd from run() when readable (listener, handshake, control connection)."""
    def unwatch(self, fd: int, /) -> None: ...
    def add(self, fd: int, own: bool, filters: list[tuple[int, int, int]] | None = None,
            /) -> int:
        """A data connection as the last receiver: its slot.  filters: (value, mask, want),
        want -1 any format, 0 standard, 1 extended, 2 never; None accepts all."""
    def remove(self, slot: int, /) -> None:
        """Out of the receivers; the fd stays open (the caller's socket)."""
    def set(self, slot: int, *, own: int = -1,
            filters: list[tuple[int, int, int]] | None = ...) -> None: ...
    def pump(self, slot: int, limit: int = ..., /) -> list[int]:
        """Forward what the node has written; the slots found dead."""
    def broadcast(self, frame: bytes, /) -> list[int]:
        """A bus-level frame (16 bytes) to every node; the slots found dead."""
    def counters(self, slot: int, /) -> tuple[int, int, int, int]:
        """(sent, received, dropped, invalid)."""
    def run(self, timeout: float, /) -> tuple[list[int], list[int]]:
        """Forward with the GIL released until a watched fd is ready, a node has died or
        timeout s (< 0: none) ran out: (ready watched fds, dead slots)."""

class CanEmu:
    """The CAN drive emulator's per-frame path (rt_ext/can_emu.h), for hil/can_emulator.py:
    SYNC -> plant -> TPDO and RPDO -> command on a thread that reads the bus fd while
    engaged; the state moves as dicts of can_emu_py.c's field names.  It reads and sends on
    its own dup of ``fd`` (closed by stop()) and holds ``plant`` (Plant.__init__ refuses to
    re-initialise it) until stop()."""

    def __init__(self, plant: Plant, fd: int, nodes: list[tuple[int, int]], n_joints: int,
                 lockstep: bool, period: float, h: float, saturation: float | None,
                 priority: int = 0) -> None: ...
    def start(self) -> bool:
        """Start the thread (disengaged); True when it runs at SCHED_FIFO ``priority``.
        RuntimeError once stopped."""
    def stop(self) -> None:
        """Join the thread, close the fd, release the plant (final)."""
    def engage(self, emu: dict[str, Any], drives: list[dict[str, Any]], /) -> None:
        """RuntimeError when engaged already or the thread is not running."""
    def disengage(self) -> tuple[dict[str, Any], list[dict[str, Any]], bytes | None, int] | None:
        """(emu state, drive states, the frame handed off (16 or 72 bytes) or None, why the
        thread stopped reading: 0 it did not, 1 a frame, 2 the bus failed or the thread
        exited, 3 a non-finite force reading, emu["bad_force"]); None when not engaged."""
    def snapshot(self) -> tuple[dict[str, Any], list[dict[str, Any]]]: ...
    def engaged(self) -> bool: ...
    def alive(self) -> bool:
        """The thread runs (started, not exited)."""
    def wait(self, timeout: float, /) -> bool:
        """A frame was handed off (or notify() called) within timeout s; GIL released."""
    def notify(self) -> None: ...
