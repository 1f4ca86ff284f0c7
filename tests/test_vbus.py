"""The bilateral virtual CAN bus (python-can interface "bilateral") against vcan's semantics.

Frames are built and checked here with this file's own packer (not vbus's), so a packing bug
in vbus cannot cancel itself out.  Nodes in other processes are this file run as a script
(``python tests/test_vbus.py peer|idle ...``), see ``_main`` at the bottom.
"""

from __future__ import annotations

import errno
import itertools
import json
import os
import re
import select
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import uuid

import can
import pytest

pytestmark = pytest.mark.bus

FRAME = struct.Struct("<IB3x8s")      # Linux struct can_frame, independent of protocol.py
EFF, RTR, ERR = 0x80000000, 0x40000000, 0x20000000
_ids = itertools.count()


def unique_channel(tag="vb"):
    return f"{tag}{os.getpid()}-{next(_ids)}"


def pack(can_id, data=b"", dlc=None):
    return FRAME.pack(can_id, len(data) if dlc is None else dlc, data)


def msg_to_frame(m: can.Message) -> bytes:
    can_id = m.arbitration_id | (EFF if m.is_extended_id else 0) | \
        (RTR if m.is_remote_frame else 0) | (ERR if m.is_error_frame else 0)
    return FRAME.pack(can_id, m.dlc, bytes(m.data))


def frame_to_msg(frame: bytes) -> can.Message:
    can_id, dlc, data = FRAME.unpack(frame)
    rtr = bool(can_id & RTR)
    return can.Message(arbitration_id=can_id & 0x1FFFFFFF, is_extended_id=bool(can_id & EFF),
                       is_remote_frame=rtr, dlc=dlc, data=b"" if rtr else data[:dlc])


def read_raw(fd, timeout=1.0):
    """One message from a raw fd, read with room for more than 16 bytes so extra framing
    would show up as a wrong length."""
    if not select.select([fd], [], [], timeout)[0]:
        return None
    return os.read(fd, 72)


def drain_raw(fd, quiet=0.2):
    out = []
    while (f := read_raw(fd, quiet)) is not None:
        out.append(f)
    return out


def drain(bus, quiet=0.2):
    out = []
    while (m := bus.recv(quiet)) is not None:
        out.append(m)
    return out


# ---- the frames the cross-process peers send ----------------------------------------------
def peer_frame(node: int, seq: int) -> bytes:
    """Deterministic, canonical (zero padding, no data on RTR) frame number ``seq`` of ``node``:
    extended and standard ids, RTR, every dlc 0..8; the sender is recoverable from the id."""
    dlc = seq % 9
    data = bytes((node * 37 + seq * 7 + i) & 0xFF for i in range(dlc))
    kind = seq % 4
    if kind == 0:
        return pack(EFF | (node << 24) | (seq & 0xFFFFFF), data)
    if kind == 3:
        return pack(RTR | (node << 8) | (seq & 0xFF), b"", dlc)
    return pack((node << 8) | (seq & 0xFF), data)


def sender_of(frame: bytes) -> int:
    can_id = FRAME.unpack(frame)[0]
    return (can_id >> 24) & 0x1F if can_id & EFF else (can_id >> 8) & 0x7


def spawn(role, *args):
    return subprocess.Popen([sys.executable, os.path.abspath(__file__), role, *map(str, args)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)


def hub_pids(bus):
    return {c["pid"] for c in bus.hub_stats()["clients"]}


def wait_for(pred, timeout=5.0, what="condition"):
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


@pytest.fixture
def open_bus():
    opened = []

    def _open(channel, interface="bilateral", **kw):
        bus = can.Bus(interface=interface, channel=channel, **kw)
        opened.append(bus)
        return bus

    yield _open
    for bus in opened:
        bus.shutdown()


# ---- plugin basics --------------------------------------------------------------------------
def test_entry_point_and_detected_configs(open_bus):
    from bilateral.bus.can.vbus import BilateralVirtualBus

    ch = unique_channel()
    bus = open_bus(ch)
    assert isinstance(bus, BilateralVirtualBus)
    assert bus.protocol == can.CanProtocol.CAN_20
    assert {"interface": "bilateral", "channel": ch} in \
        can.detect_available_configs(interfaces=["bilateral"])
    assert bus.stats() == {"sent": 0, "received": 0, "dropped": 0, "invalid": 0}


@pytest.mark.slow
def test_hub_exits_after_last_node_and_is_restarted(open_bus):
    from bilateral.bus.can.vbus import BilateralVirtualBus

    ch = unique_channel()
    a = can.Bus(interface="bilateral", channel=ch)
    first = a.hub_pid
    a.shutdown()
    running = lambda: {"interface": "bilateral", "channel": ch} in \
        BilateralVirtualBus._detect_available_configs()   # noqa: E731
    wait_for(lambda: not running(), 6.0, "the idle hub to exit")
    b, c = open_bus(ch), open_bus(ch)
    assert b.hub_pid == c.hub_pid != first
    b.send(can.Message(arbitration_id=0x42, data=b"\x01", is_extended_id=False))
    assert msg_to_frame(c.recv(2)) == pack(0x42, b"\x01")


# ---- cross-process broadcast ---------------------------------------------------------------
@pytest.mark.slow
def test_broadcast_across_processes_order_and_bytes():
    """Three peer processes start together on a channel with no hub (so they race to start
    it), then each sends 1000 frames in lock-step rounds of 50 (so no queue can overflow and
    any loss is a bug).  Peer 0 writes and reads raw 16-byte frames on fileno(), the others use
    send()/recv()."""
    nodes, rounds, burst = 3, 20, 50
    ch = unique_channel()
    procs = [spawn("peer", ch, i, nodes, rounds, burst) for i in range(nodes)]
    try:
        ready = [json.loads(p.stdout.readline()) for p in procs]
        assert len({r["hub_pid"] for r in ready}) == 1, f"peers ended on different hubs: {ready}"
        for p in procs:
            p.stdin.write("go\n")
            p.stdin.flush()
        results = [json.loads(p.communicate(timeout=25)[0]) for p in procs]
    finally:
        for p in procs:
            p.kill()
            p.wait()
    n = rounds * burst
    for me, res in enumerate(results):
        assert res["error"] is None, f"peer {me}: {res['error']}"
        assert res["extra"] == [], f"peer {me} got frames from itself or unknown senders"
        for other in range(nodes):
            if other == me:
                continue
            got = [bytes.fromhex(h) for h in res["got"][str(other)]]
            assert got == [peer_frame(other, s) for s in range(n)], \
                f"peer {me}: frames from peer {other} lost, reordered or altered"
        assert res["stats"] == {"sent": n, "received": (nodes - 1) * n, "dropped": 0,
                                "invalid": 0}


# ---- echo, filters, raw fd: back-to-back on the virtual bus and on real vcan -----------------
def _socketcan_unavailable():
    if not hasattr(socket, "AF_CAN"):
        return "socket.AF_CAN is missing"
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        return f"socket(AF_CAN, SOCK_RAW, CAN_RAW): {exc.strerror}"
    if not os.path.exists("/sys/class/net/vcan0"):
        return "no vcan0 interface (hil/setup-vcan.sh creates it)"
    return None


@pytest.fixture(params=[("bilateral", "vcanN"), ("socketcan", "vcan0")],
                ids=["bilateral-vcanN", "socketcan-vcan0"])
def b2b(request, open_bus):
    """A factory of nodes on one channel of the interface under test."""
    interface, channel = request.param
    if interface == "socketcan":
        why = _socketcan_unavailable()
        if why:
            pytest.skip(f"socketcan back-to-back skipped: AF_CAN/vcan is unavailable on this "
                        f"kernel ({why})")
    else:
        channel = f"vcan{os.getpid()}{next(_ids)}"
    return lambda **kw: open_bus(channel, interface, **kw)


B2B_FRAMES = [
    pack(0x000), pack(0x7FF, b"\xff" * 8), pack(0x123, b"\x01\x02\x03"),
    pack(EFF | 0x1FFFFFFF, b"\x00" * 8), pack(EFF | 0x0, b"\xaa"),
    pack(EFF | 0x18FF50E5, bytes(range(1, 9))),
    pack(RTR | 0x321, dlc=4), pack(EFF | RTR | 0x1234567, dlc=8),
] + [pack(0x100 + d, bytes(range(0x10, 0x10 + d))) for d in range(9)]


def test_b2b_frames_identical_as_messages_and_raw(b2b):
    a, b, raw = b2b(), b2b(), b2b()
    for f in B2B_FRAMES:
        a.send(frame_to_msg(f))
    got = [b.recv(2) for _ in B2B_FRAMES]
    assert [m and msg_to_frame(m) for m in got] == B2B_FRAMES
    assert all(not m.is_error_frame for m in got)
    assert [read_raw(raw.fileno(), 2) for _ in B2B_FRAMES] == B2B_FRAMES


@pytest.mark.slow
def test_b2b_own_frames_echoed_only_when_asked(b2b):
    quiet, echo, other = b2b(), b2b(receive_own_messages=True), b2b()
    quiet.send(frame_to_msg(pack(0x10, b"q")))
    echo.send(frame_to_msg(pack(0x11, b"e")))
    assert [msg_to_frame(m) for m in drain(other)] == [pack(0x10, b"q"), pack(0x11, b"e")]
    assert [msg_to_frame(m) for m in drain(echo)] == [pack(0x10, b"q"), pack(0x11, b"e")]
    assert [msg_to_frame(m) for m in drain(quiet)] == [pack(0x11, b"e")]


FILTER_MIX = [pack(0x100, b"a"), pack(0x1F0, b"b"), pack(0x200, b"c"), pack(RTR | 0x155, dlc=1),
              pack(EFF | 0x100, b"d"), pack(EFF | 0x1ABC0001, b"e"), pack(EFF | 0x1ABD0001, b"f"),
              pack(EFF | 0x1ABCFFFF, b"g")]


@pytest.mark.slow
def test_b2b_filters_apply_to_raw_fd_readers(b2b):
    tx = b2b()
    rx = b2b(can_filters=[{"can_id": 0x100, "can_mask": 0x700, "extended": False}])
    fd = rx.fileno()

    def burst():
        for f in FILTER_MIX:
            tx.send(frame_to_msg(f))
        return drain_raw(fd)

    assert burst() == [pack(0x100, b"a"), pack(0x1F0, b"b"), pack(RTR | 0x155, dlc=1)]
    rx.set_filters([{"can_id": 0x1ABC0000, "can_mask": 0x1FFF0000, "extended": True},
                    {"can_id": 0x200, "can_mask": 0x7FF, "extended": False}])
    assert burst() == [pack(0x200, b"c"), pack(EFF | 0x1ABC0001, b"e"),
                       pack(EFF | 0x1ABCFFFF, b"g")]
    # no "extended" key: the mask alone decides, standard and extended alike
    rx.set_filters([{"can_id": 0x100, "can_mask": 0x7FF}])
    assert burst() == [pack(0x100, b"a"), pack(EFF | 0x100, b"d")]
    rx.set_filters(None)
    assert burst() == FILTER_MIX


def test_b2b_raw_write_on_fileno_is_received(b2b):
    a, b, raw = b2b(), b2b(), b2b()
    frames = [pack(0x7E5, b"\x2f\x40\x60\x00\x06\x00\x00\x00"), pack(EFF | 0x1FFFFFFE, b"xyz"),
              pack(RTR | 0x701, dlc=1)]
    for f in frames:
        assert os.write(a.fileno(), f) == 16
    assert [msg_to_frame(b.recv(2)) for _ in frames] == frames
    assert [read_raw(raw.fileno(), 2) for _ in frames] == frames


# ---- bilateral-only behaviour ----------------------------------------------------------------
def test_malformed_raw_writes_are_counted_not_forwarded(open_bus):
    ch = unique_channel()
    a, b = open_bus(ch), open_bus(ch)
    fd = a.fileno()
    os.write(fd, b"\x23\x01\x00\x00\x02")                     # short
    os.write(fd, pack(0x123, b"\x01") + bytes(56))            # a canfd_frame's size
    os.write(fd, FRAME.pack(0x123, 9, bytes(8)))              # dlc > 8
    os.write(fd, pack(0x124, b"\x02"))
    assert drain_raw(b.fileno()) == [pack(0x124, b"\x02")]
    assert a.stats() == {"sent": 1, "received": 0, "dropped": 0, "invalid": 3}


def test_dead_node_is_removed_and_does_not_stall_others(open_bus):
    ch = unique_channel()
    a, b = open_bus(ch), open_bus(ch)
    victim = spawn("idle", ch)
    try:
        vpid = json.loads(victim.stdout.readline())["pid"]
        assert vpid in hub_pids(a)

        def exchange(start, n):
            sent = [pack(0x300 | (i & 0xFF), struct.pack("<I", i)) for i in range(start, start + n)]
            for k in range(0, n, 100):        # batches well inside one queue
                for f in sent[k:k + 100]:
                    a.send(frame_to_msg(f))
                assert [msg_to_frame(b.recv(2)) for _ in sent[k:k + 100]] == sent[k:k + 100]

        exchange(0, 600)                       # the victim never reads: its queue fills up
        os.kill(vpid, signal.SIGKILL)
        victim.wait(5)
        exchange(600, 1000)
        wait_for(lambda: vpid not in hub_pids(a), 3.0, "the hub to drop the dead node")
    finally:
        victim.kill()
        victim.wait()
    assert b.stats() == {"sent": 0, "received": 1600, "dropped": 0, "invalid": 0}


def test_slow_reader_loses_frames_counted_others_get_all(open_bus):
    ch = unique_channel()
    slow, tx, rx = open_bus(ch), open_bus(ch), open_bus(ch)
    n = 3000
    sent = [pack(EFF | i, struct.pack("<I", i)) for i in range(n)]
    for k in range(0, n, 100):
        for f in sent[k:k + 100]:
            tx.send(frame_to_msg(f))
        assert [msg_to_frame(rx.recv(2)) for _ in range(100)] == sent[k:k + 100]
    st = slow.stats()
    assert st["dropped"] > 0 and st["received"] + st["dropped"] == n, st
    assert rx.stats()["dropped"] == 0
    # what was queued is the first frames, in order; what was lost was counted, not hidden
    assert drain_raw(slow.fileno()) == sent[:st["received"]]
    # and once it reads again it gets new frames
    tx.send(frame_to_msg(pack(0x7, b"!")))
    assert read_raw(slow.fileno(), 2) == pack(0x7, b"!")


def test_error_injection_reaches_all_and_sets_state(open_bus):
    ch = unique_channel()
    a, b = open_bus(ch), open_bus(ch)
    # error frames pass any id filter, as on a SocketCAN socket with the error mask all ones
    raw = open_bus(ch, can_filters=[{"can_id": 0x7FF, "can_mask": 0x7FF, "extended": False}])
    assert a.state == b.state == can.BusState.ACTIVE

    a.inject_error("bus-off")
    busoff = pack(ERR | 0x40, bytes(8))
    assert read_raw(raw.fileno()) == busoff
    for bus in (a, b):                        # the injecting node hears it too
        m = bus.recv(2)
        assert m.is_error_frame and m.arbitration_id == 0x40 and m.dlc == 8
        assert bus.state == can.BusState.ERROR

    b.inject_error("error-passive")
    passive = pack(ERR | 0x04, b"\x00\x30" + bytes(6))
    assert read_raw(raw.fileno()) == passive
    for bus in (a, b):
        m = bus.recv(2)
        assert m.is_error_frame and m.arbitration_id == 0x04 and m.data[1] == 0x30
        assert bus.state == can.BusState.PASSIVE

    a.inject_error("error-active")
    for bus in (a, b):
        assert bus.recv(2).is_error_frame and bus.state == can.BusState.ACTIVE
    with pytest.raises(ValueError):
        a.inject_error("on-fire")


def _python_can_accepts(filters, frame) -> bool:
    """python-can's own rule (BusABC._matches_filters) on the id its socketcan parser gives,
    written out here rather than taken from hub_protocol, as the independent side."""
    can_id = FRAME.unpack(frame)[0]
    if not filters or can_id & ERR:
        return True
    ext = bool(can_id & EFF)
    arb = can_id & (0x1FFFFFFF if ext else 0x7FF)
    for f in filters:
        if "extended" in f and f["extended"] != ext:
            continue
        if (arb ^ f["can_id"]) & f["can_mask"] == 0:
            return True
    return False


def test_filters_decide_as_python_can_does_for_random_filters_and_ids(open_bus):
    """The hub's C core against python-can's rule: random filter sets (masks with bits above
    bit 28, ids outside the mask, with and without "extended") over random standard,
    extended and RTR ids.  An error frame, which passes every filter and follows the sender's
    earlier frames, closes each burst."""
    import random

    rnd = random.Random(16)
    ch = unique_channel()
    tx, rx = open_bus(ch), open_bus(ch)
    fd = rx.fileno()
    for _ in range(25):
        filters = []
        for _ in range(rnd.randint(1, 4)):
            f = {"can_id": rnd.choice([rnd.getrandbits(11), rnd.getrandbits(29),
                                       rnd.getrandbits(32)]),
                 "can_mask": rnd.choice([0x7FF, 0x700, 0x1FFFFFFF, 0x1FFF0000, 0xFFFFFFFF,
                                         rnd.getrandbits(32), 0])}
            if rnd.random() < 0.6:
                f["extended"] = rnd.random() < 0.5
            filters.append(f)
        rx.set_filters(filters)
        frames = []
        for _ in range(40):
            kind = rnd.randrange(3)
            if kind == 0:
                frames.append(pack(rnd.getrandbits(11), b"s"))
            elif kind == 1:
                frames.append(pack(EFF | rnd.getrandbits(29), b"e"))
            else:
                frames.append(pack(RTR | rnd.getrandbits(11), dlc=2))
            # ids that meet some filter exactly, so the accepting branch is exercised too
            f = rnd.choice(filters)
            want = f.get("extended", rnd.random() < 0.5)
            arb = f["can_id"] & f["can_mask"] & (0x1FFFFFFF if want else 0x7FF)
            frames.append(pack((EFF if want else 0) | arb, b"m"))
        for f in frames:
            os.write(tx.fileno(), f)
        tx.inject_error("error-active")
        got = []
        while (g := read_raw(fd, 2)) is not None and not FRAME.unpack(g)[0] & ERR:
            got.append(g)
        assert g is not None, "the closing error frame never came"
        assert got == [f for f in frames if _python_can_accepts(filters, f)], filters
    assert rx.stats()["dropped"] == 0


def test_python_can_logger_listens_across_processes(open_bus):
    ch = unique_channel()
    tx = open_bus(ch)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    # SIGINT back to default: under a non-interactive shell's `&` it arrives ignored, and
    # Python would then never raise KeyboardInterrupt in the logger.
    logger = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "bilateral", "-c", ch],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                              preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    lines, connected = [], threading.Event()

    def pump():
        for line in logger.stdout:
            lines.append(line)
            if line.startswith("Connected to BilateralVirtualBus"):
                connected.set()

    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    try:
        assert connected.wait(10), "logger did not connect: " + "".join(lines)
        frames = [pack(0x123, b"\xde\xad\xbe\xef"), pack(EFF | 0x1ABCDEF0, b"\x01"), pack(0x7FF)]
        for f in frames:
            tx.send(frame_to_msg(f))
        pat = re.compile(r"ID:\s+([0-9a-f]+)\s+([SX]) Rx.*DL:\s+(\d+)\s+((?:[0-9a-f]{2} ?)*)")
        wait_for(lambda: sum(bool(pat.search(x)) for x in lines) >= len(frames), 10,
                 "the logger to print the frames")
        logger.send_signal(signal.SIGINT)
        assert logger.wait(10) == 0, logger.stderr.read()
    finally:
        logger.kill()
        logger.wait()
    reader.join(2)
    seen = []
    for line in lines:
        if m := pat.search(line):
            can_id = int(m[1], 16) | (EFF if m[2] == "X" else 0)
            seen.append(pack(can_id, bytes.fromhex(m[4]), int(m[3])))
    assert seen == frames


# ---- subprocess nodes ------------------------------------------------------------------------
def _peer(channel, index, nodes, rounds, burst):
    bus = can.Bus(interface="bilateral", channel=channel)
    fd, raw = bus.fileno(), index == 0
    print(json.dumps({"pid": os.getpid(), "hub_pid": bus.hub_pid}), flush=True)
    if sys.stdin.readline().strip() != "go":
        return 2
    got = {str(s): [] for s in range(nodes) if s != index}
    extra, error = [], None
    deadline = time.monotonic() + 20

    def take(timeout):
        if raw:
            f = read_raw(fd, timeout)
        else:
            m = bus.recv(timeout)
            f = m and msg_to_frame(m)
        if f is not None:
            got.get(str(sender_of(f)), extra).append(f.hex())
        return f

    try:
        for r in range(rounds):
            for seq in range(r * burst, (r + 1) * burst):
                f = peer_frame(index, seq)
                if raw:
                    os.write(fd, f)
                else:
                    bus.send(frame_to_msg(f))
            need = (r + 1) * burst
            while any(len(v) < need for v in got.values()):
                if time.monotonic() > deadline or take(deadline - time.monotonic()) is None:
                    raise TimeoutError(f"round {r}: have {[len(v) for v in got.values()]}")
        while take(0.2) is not None:          # nothing more may come (no echo, no extras)
            pass
    except Exception as exc:  # noqa: BLE001  report it to the parent; don't hang the test
        error = repr(exc)
    print(json.dumps({"got": got, "extra": extra, "error": error, "stats": bus.stats()}),
          flush=True)
    bus.shutdown()
    return 0


def _idle(channel):
    bus = can.Bus(interface="bilateral", channel=channel)     # open, never read
    print(json.dumps({"pid": os.getpid()}), flush=True)
    time.sleep(60)
    bus.shutdown()
    return 0


def _main(argv):
    role, *args = argv
    if role == "peer":
        return _peer(args[0], *map(int, args[1:]))
    if role == "idle":
        return _idle(args[0])
    raise SystemExit(f"unknown role {role}")


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))


class _FailingCore:
    """A VcanHub whose add() fails as the real one does at its node cap (EMFILE) or out of
    memory; everything else is the real core's."""

    def __init__(self, core, exc):
        self._core, self.exc = core, exc

    def add(self, *a, **kw):
        if self.exc is not None:
            raise self.exc
        return self._core.add(*a, **kw)

    def __getattr__(self, name):
        return getattr(self._core, name)


@pytest.mark.parametrize("exc, says", [(OSError(errno.EMFILE, "full"), "1024 nodes"),
                                       (MemoryError(), "attach failed")])
def test_a_refused_attach_is_an_error_reply_and_the_hub_serves_on(exc, says):
    """The hub says "ok" to an attach only once the node is a receiver: the core's refusal (its
    node cap, no memory) is an error reply to that node, and the hub serves the next one."""
    from bilateral.bus.can import hub as hub_mod
    channel = f"cap{uuid.uuid4().hex[:8]}"
    listener = hub_mod.bind(channel)
    assert listener is not None
    h = hub_mod.Hub(channel, listener, idle_exit_s=2.0)
    h.core = _FailingCore(h.core, exc)
    t = threading.Thread(target=h.serve, daemon=True)
    t.start()
    try:
        with pytest.raises(can.CanInitializationError, match=says):
            can.Bus(interface="bilateral", channel=channel)
        h.core.exc = None
        a = can.Bus(interface="bilateral", channel=channel)
        b = can.Bus(interface="bilateral", channel=channel)
        try:
            assert a.hub_pid == os.getpid()             # the in-process hub, still serving
            a.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
            m = b.recv(5.0)
            assert m is not None and m.arbitration_id == 0x123
        finally:
            a.shutdown()
            b.shutdown()
    finally:
        t.join(10.0)
    assert not t.is_alive()
