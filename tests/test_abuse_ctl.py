"""Issue 10, "e-stop always gets through", and the control socket's hygiene.

The daemon is a real `bilateral run` (sim driver, running until stopped) and its clients are
real sockets and the real `bilateral ctl` code.  Each test reproduces a defect found by trying
the daemon as an attacker would: a connect burst that filled a backlog of 4, a YAML alias bomb
parsed inside the daemon, lines without a length limit, BrokenPipe tracebacks, `--socket`
deleting a regular file, exit codes that did not say what happened.

This VM is loaded and pauses 1-30 ms each second: counts decide, and every bound is generous.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from cli_runner import PY

from bilateral import _rt, cli
from bilateral.rt import control_client as ctl_client
from bilateral.rt.control_server import JsonLineServer, SocketInUse, SocketPathError


def alias_bomb(levels: int = 6, width: int = 9) -> str:
    """A YAML flow sequence that expands to width**levels scalars: 279 bytes for 6 levels."""
    parts = ["&a0 [" + ",".join(["1"] * width) + "]"]
    for i in range(1, levels + 1):
        parts.append(f"&a{i} [" + ",".join([f"*a{i - 1}"] * width) + "]")
    return "[" + ", ".join(parts) + "]"


class Daemon:
    def __init__(self, tmp_path: Path, *extra: str):
        self.sock = str(tmp_path / "ctl.sock")
        self.out = tmp_path / "run.mcap"
        self.err_path = tmp_path / "run.err"
        self._err = open(self.err_path, "w")  # noqa: SIM115  the run's stderr, for its life
        # rt.lock_memory=false: the shared VM's memory is not this test's to lock;
        # limits.engage_gap wide: these tests reset whenever the socket lets them, while the
        # preset's operator may have pushed the master away (tests/test_abuse_cli.py checks
        # the gap)
        self.proc = subprocess.Popen(
            PY + ["run", "paper-experiment", "--set", "rt.lock_memory=false",
                  "--set", "limits.engage_gap=100", "--duration", "0",
                  "-q", "--out", str(self.out), "--socket", self.sock, *extra],
            stdout=subprocess.DEVNULL, stderr=self._err)
        deadline = time.monotonic() + 60
        while True:
            assert self.proc.poll() is None, self.stderr()
            assert time.monotonic() < deadline, "the daemon did not come up"
            if os.path.exists(self.sock):
                try:
                    if ctl_client.request(self.sock, {"cmd": "status"}, 2.0).get("ok"):
                        break
                except ctl_client.CtlError:
                    pass
            time.sleep(0.05)

    def status(self) -> dict:
        r = ctl_client.request(self.sock, {"cmd": "status"}, 10.0)
        assert r["ok"], r
        return r["status"]

    def stderr(self) -> str:
        if not self._err.closed:
            self._err.flush()
        return self.err_path.read_text()

    def peak_rss_kb(self) -> int:
        with open(f"/proc/{self.proc.pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
        return 0

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._err.close()
        return self.proc.returncode


@pytest.fixture
def daemon(tmp_path):
    d = Daemon(tmp_path)
    try:
        yield d
    finally:
        d.stop()


def ctl(*argv: str) -> tuple[int, str, str]:
    """`bilateral ctl ...` through the real entry point, in this process (100 e-stops as
    subprocesses would spend the test's time starting Python)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(["ctl", *argv])
    return code, out.getvalue(), err.getvalue()


def estop_becomes(daemon: Daemon, engaged: bool, bound: float = 2.0) -> bool:
    """Whether the loop's active e-stop bit reads ``engaged`` within ``bound`` s: it reads its
    mailbox once a period (3 ms); a loaded VM gets 2 s."""
    deadline = time.monotonic() + bound
    while True:
        if bool(daemon.status()["fault_active"] & _rt.FAULT_ESTOP) == engaged:
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(0.003)


# ---- flooding clients --------------------------------------------------------------------------

BURST = r"""
import json, select, socket, sys
counts = {"connects": 0, "refused": 0}
while not select.select([sys.stdin], [], [], 0)[0]:
    held = []
    for _ in range(2000):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.setblocking(False)
        try:
            s.connect(sys.argv[1])
            counts["connects"] += 1
        except OSError:
            counts["refused"] += 1
        held.append(s)
    select.select([sys.stdin], [], [], 0.1)
    for s in held:
        s.close()
print(json.dumps(counts))
"""


class Flood:
    """Local clients doing what a careless or hostile one would, each on its own thread, until
    stopped; ``counts`` says what each achieved."""

    def __init__(self, path: str):
        self.path = path
        self.stop = threading.Event()
        self.counts: dict[str, int] = {}
        self.lock = threading.Lock()
        self.threads = [threading.Thread(target=f, daemon=True) for f in (
            self.connect_burst, self.connect_burst, self.slow_writers, self.long_lines,
            self.hang_ups, lambda: self.heavy_sets(alias_bomb()),
            lambda: self.heavy_sets(alias_bomb()), lambda: self.heavy_sets("7"))]

    def count(self, what: str, n: int = 1) -> None:
        with self.lock:
            self.counts[what] = self.counts.get(what, 0) + n

    def __enter__(self):
        for t in self.threads:
            t.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        for t in self.threads:
            t.join(60)

    def _sock(self, blocking=False):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.setblocking(blocking)
        return s

    def connect_burst(self):
        """Another process opening connections as fast as it can, 2000 at a time, holding
        them and never sending: the burst that found a backlog of 4 full (18 of 20 `ctl
        status` failed with BlockingIOError)."""
        p = subprocess.Popen([sys.executable, "-c", BURST, self.path], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
        self.stop.wait()
        out, _ = p.communicate("", timeout=60)
        for k, v in json.loads(out).items():
            self.count(f"burst {k}", v)

    def slow_writers(self):
        """20 clients trickling one byte every 20 ms of a line that never ends."""
        conns = []
        while not self.stop.is_set():
            while len(conns) < 20:
                s = self._sock(True)
                s.settimeout(1.0)
                try:
                    s.connect(self.path)
                    conns.append(s)
                except OSError:
                    s.close()
                    break
            for s in list(conns):
                try:
                    s.send(b"{")
                    self.count("slow bytes")
                except OSError:   # dropped to make room, or over the line limit: reconnect
                    conns.remove(s)
                    s.close()
            self.stop.wait(0.02)
        for s in conns:
            s.close()

    def long_lines(self):
        """1 MiB lines: each must be answered with the limit's error, then closed."""
        while not self.stop.is_set():
            s = self._sock(True)
            s.settimeout(10.0)
            try:
                s.connect(self.path)
                with contextlib.suppress(OSError):
                    s.sendall(b'{"cmd": "status", "pad": "' + b"x" * (1 << 20))
                reply = s.recv(65536)
                if b"longer than" in reply:
                    self.count("long lines refused")
                elif not reply:   # an idle partial line: dropped to make room for the burst
                    self.count("long lines dropped")
                else:
                    self.count("long lines other reply")
            except OSError:
                self.count("long lines no reply")
            finally:
                s.close()
            self.stop.wait(0.05)

    def hang_ups(self):
        """Ask for a status, then go away without reading it (BrokenPipe on the server)."""
        while not self.stop.is_set():
            s = self._sock(True)
            s.settimeout(1.0)
            try:
                s.connect(self.path)
                s.sendall(b'{"cmd": "status"}\n' * 50)
                self.count("hang ups")
            except OSError:
                pass
            finally:
                s.close()
            self.stop.wait(0.005)

    def heavy_sets(self, value: str):
        kind = "valid set" if value == "7" else "bomb set"
        while not self.stop.is_set():
            try:
                r = ctl_client.request(self.path, {"cmd": "set", "key": "controller.kp",
                                                   "value": value}, 40.0)
                self.count(f"{kind} {'ok' if r['ok'] else r.get('reason')}")
            except ctl_client.CtlError:
                self.count(f"{kind} no reply")
            self.stop.wait(0.05)


def _bursts(counts: dict) -> int:
    return counts.get("burst connects", 0) + counts.get("burst refused", 0)


@pytest.mark.realtime
@pytest.mark.slow
def test_every_estop_gets_through_a_flood_and_the_loop_keeps_its_heartbeat(daemon):
    """100 `ctl estop` / `ctl estop --release`, alternating, while other clients burst-connect,
    trickle, send over-long lines, hang up, and run alias-bomb and valid `set`s in parallel:
    each call exits 0 and the loop's e-stop bit follows it; the loop never loses its heartbeat;
    the daemon logs no traceback and its memory stays bounded."""
    took_effect, codes, lines = 0, [], []
    with Flood(daemon.sock) as flood:
        # the flood at full strength before the first e-stop: waited for by its counts, not
        # by time, so a loaded machine only makes it slower
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not (
                flood.counts.get("hang ups", 0) >= 5
                and flood.counts.get("long lines refused", 0) >= 1):
            time.sleep(0.05)
        at_start = dict(flood.counts)
        for i in range(100):
            engage = i % 2 == 0
            code, _, err = ctl("estop", *([] if engage else ["--release"]), "--socket", daemon.sock)
            codes.append(code)
            lines.append(err)
            took_effect += estop_becomes(daemon, engage)
        time.sleep(0.5)
    counts = flood.counts
    print(counts)
    st = daemon.status()
    hwm_kb = daemon.peak_rss_kb()
    code = daemon.stop()
    log = daemon.stderr()
    assert codes == [0] * 100, [ln for ln in lines if ln]
    assert took_effect == 100
    assert not st["fault"] & _rt.FAULT_HEARTBEAT, st
    assert "Traceback" not in log and "BrokenPipe" not in log, log[-3000:]
    # the flood happened, went on while the e-stops went through, and each abuse got its
    # answer
    # (the burst processes say what they did when they stop: millions, here)
    assert _bursts(counts) >= 4000, counts
    assert at_start.get("hang ups", 0) >= 5, at_start
    assert counts.get("hang ups", 0) > at_start["hang ups"], (at_start, counts)
    assert counts.get("long lines refused", 0) >= 1, counts
    assert counts.get("long lines other reply", 0) == 0, counts
    assert counts.get("bomb set ok", 0) == 0, counts
    assert counts.get("bomb set bad_input", 0) + counts.get("bomb set failed", 0) >= 1, counts
    # the bomb was parsed in a worker: the daemon's peak memory is its own (~200 MB), not
    # the 838 MB the bomb took in it before
    assert hwm_kb < 500_000, hwm_kb
    assert code == 1   # released, but the e-stop fault stays latched until a reset
    assert daemon.out.exists()


@pytest.mark.realtime
@pytest.mark.slow
def test_a_second_set_while_one_is_checked_is_refused_as_busy(daemon):
    a, b = (socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) for _ in range(2))
    with a, b:
        for s in (a, b):
            s.settimeout(30)
            s.connect(daemon.sock)
        a.sendall(b'{"cmd": "set", "key": "controller.kp", "value": "6"}\n')
        time.sleep(0.05)
        b.sendall(b'{"cmd": "set", "key": "controller.kp", "value": "5"}\n')
        rb = json.loads(b.makefile().readline())
        busy_code, _, busy_err = ctl("set", "controller.kp=4", "--socket", daemon.sock)
        # the e-stop path is not behind the gate: served while the set is still checked
        code, _, _ = ctl("estop", "--socket", daemon.sock)
        engaged = estop_becomes(daemon, True)
        ra = json.loads(a.makefile().readline())
    assert ra["ok"], ra
    assert not rb["ok"] and rb["reason"] == "busy", rb
    assert busy_code == 4 and "busy" in busy_err, busy_err
    assert code == 0 and engaged


@pytest.mark.realtime
@pytest.mark.slow
def test_ctl_exit_codes_and_messages(daemon, tmp_path):
    s = ["--socket", daemon.sock]
    code, out, _ = ctl("status", *s)
    assert code == 0 and out.startswith("state running")
    code, _, err = ctl("set", "controller.kp=abc", *s)
    assert code == 2 and err.startswith("ctl set: controller.kp:") and "abc" in err
    assert err.count("\n") == 1
    code, _, err = ctl("set", "controller.alpha=1", *s)
    assert code == 2 and err.startswith("ctl set: controller.alpha:"), err
    code, _, err = ctl("set", "controller.kp", *s)
    assert code == 2 and err.startswith("ctl set:"), err
    code, _, err = ctl("set", "controller.kp=1e6", *s)
    assert code == 3 and "stability gate" in err, err
    code, _, err = ctl("set", f"controller.kp={alias_bomb()}", *s)
    assert code in (1, 2) and err.startswith(("ctl set:", "bilateral ctl:")), err
    assert err.count("\n") == 1
    code, out, err = ctl("set", "controller.kp=6", *s)
    assert code == 0 and out.startswith("ok: period"), err
    # no daemon: exit 1, one line, no traceback, fast (a stale socket is not retried for long)
    code, _, err = ctl("status", "--socket", str(tmp_path / "nothing.sock"))
    assert code == 1 and err.startswith("bilateral ctl: no bilateral run") and err.count("\n") == 1
    stale = tmp_path / "stale.sock"
    s2 = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s2.bind(str(stale))
    s2.close()
    t0 = time.monotonic()
    code, _, err = ctl("estop", "--socket", str(stale))
    assert code == 1 and "no bilateral run" in err and time.monotonic() - t0 < 4.0


@pytest.mark.realtime
@pytest.mark.slow
def test_reset_reports_a_refusal_and_a_clearance(daemon):
    s = ["--socket", daemon.sock]
    assert ctl("estop", *s)[0] == 0
    code, _, err = ctl("reset", *s)
    assert code == 1 and "reset refused: still in fault: e-stop" in err, err
    assert ctl("estop", "--release", *s)[0] == 0
    code, out, err = ctl("reset", "--json", *s)
    reply = json.loads(out)
    assert code == 0 and reply["cleared"], (reply, err)
    daemon.stop()
    from bilateral.trace import read_trace

    msgs = [e["message"] for e in read_trace(daemon.out).events]
    assert "reset refused: still in fault: e-stop" in msgs
    assert any(m.startswith("fault cleared by reset (e-stop)") and "engage" in m for m in msgs)
    assert "reset requested" not in msgs


# ---- the socket file ---------------------------------------------------------------------------

def _run_on(tmp_path, sock_path) -> subprocess.CompletedProcess:
    return subprocess.run(PY + ["run", "paper-experiment", "--set", "rt.lock_memory=false",
                                "--duration", "0.2", "-q", "--out", str(tmp_path / "t.mcap"),
                                "--socket", str(sock_path)],
                          check=False, capture_output=True, text=True, timeout=60)


def _one_clean_line(r):
    assert "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


@pytest.mark.realtime
@pytest.mark.slow
def test_socket_on_a_regular_file_is_refused_and_the_file_kept(tmp_path):
    f = tmp_path / "precious.txt"
    f.write_bytes(b"lab notes\n" * 100)
    r = _run_on(tmp_path, f)
    assert r.returncode == 2, r.stderr
    _one_clean_line(r)
    assert "regular file" in r.stderr and "not a socket" in r.stderr
    assert f.read_bytes() == b"lab notes\n" * 100
    assert not (tmp_path / "t.mcap").exists()


@pytest.mark.realtime
def test_socket_on_a_directory_is_refused_without_a_traceback(tmp_path):
    d = tmp_path / "adir"
    d.mkdir()
    (d / "inside").write_text("x")
    r = _run_on(tmp_path, d)
    assert r.returncode == 2, r.stderr
    _one_clean_line(r)
    assert "directory" in r.stderr
    assert (d / "inside").read_text() == "x"
    assert not (tmp_path / "t.mcap").exists()


@pytest.mark.realtime
def test_socket_of_a_live_run_is_refused_and_left_serving(tmp_path):
    path = str(tmp_path / "live.sock")
    server = JsonLineServer(path, lambda req: {"ok": True, "pong": 1})
    try:
        r = _run_on(tmp_path, path)
        assert r.returncode == 4, r.stderr   # busy, like the run's other single-instance claims
        _one_clean_line(r)
        assert "refused" in r.stderr and "listening" in r.stderr
        assert ctl_client.request(path, {"cmd": "ping"}, 5.0) == {"ok": True, "pong": 1}
        assert not (tmp_path / "t.mcap").exists()
    finally:
        server.close()
    assert not os.path.exists(path)


def test_stale_socket_is_replaced_and_others_are_not(tmp_path):
    stale = str(tmp_path / "stale.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(stale)
    s.close()   # a process that died: the file stays, nobody listens
    server = JsonLineServer(stale, lambda req: {"ok": True})
    try:
        assert ctl_client.request(stale, {}, 5.0) == {"ok": True}
    finally:
        server.close()
    # a stale socket of another user is not ours to delete
    theirs = str(tmp_path / "theirs.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(theirs)
    s.close()
    if os.geteuid() == 0:
        os.chown(theirs, 12345, 12345)
        with pytest.raises(SocketInUse):
            JsonLineServer(theirs, lambda req: {})
        assert stat.S_ISSOCK(os.lstat(theirs).st_mode)
    link = tmp_path / "link.sock"
    link.symlink_to(tmp_path / "precious")
    (tmp_path / "precious").write_text("keep")
    with pytest.raises(SocketPathError):
        JsonLineServer(str(link), lambda req: {})
    assert (tmp_path / "precious").read_text() == "keep" and link.is_symlink()


@pytest.mark.realtime
@pytest.mark.slow
def test_socket_is_mode_0600_from_the_start(tmp_path, daemon):
    assert stat.S_IMODE(os.stat(daemon.sock).st_mode) == 0o600
    # and under a permissive umask too
    old = os.umask(0)
    try:
        server = JsonLineServer(str(tmp_path / "u.sock"), lambda req: {})
    finally:
        os.umask(old)
    try:
        assert stat.S_IMODE(os.stat(tmp_path / "u.sock").st_mode) == 0o600
    finally:
        server.close()


# ---- the server itself -------------------------------------------------------------------------

def test_request_lines_have_a_length_limit(tmp_path):
    path = str(tmp_path / "l.sock")
    seen = []
    server = JsonLineServer(path, lambda req: seen.append(req) or {"ok": True})
    try:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(20)
        s.connect(path)
        with contextlib.suppress(OSError):   # the server closes while we still send
            for _ in range(300):             # 300 x 64 KiB = 19 MiB without a newline
                s.sendall(b"x" * 65536)
        reply = s.recv(65536)
        s.close()
        assert b"longer than 65536 bytes" in reply
        assert json.loads(reply.decode().splitlines()[0])["ok"] is False
        # the limit is the line, not the connection: a line of 60 KiB passes
        pad = "y" * 60000
        assert ctl_client.request(path, {"cmd": "x", "pad": pad}, 5.0) == {"ok": True}
        assert len(seen) == 1 and seen[0]["pad"] == pad
        assert server.connections <= 1
    finally:
        server.close()


def test_clients_that_never_send_hold_no_one_up(tmp_path):
    """More idle connections than the server keeps: the oldest idle ones are dropped, and a
    real request still gets its reply."""
    path = str(tmp_path / "c.sock")
    server = JsonLineServer(path, lambda req: {"ok": True}, max_connections=16)
    idle = []
    try:
        for _ in range(200):
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.connect(path)
            idle.append(s)
        for _ in range(20):
            assert ctl_client.request(path, {"cmd": "status"}, 5.0) == {"ok": True}
        assert server.connections <= 16
        assert server.dropped >= 200 - 16
    finally:
        for s in idle:
            s.close()
        server.close()


def test_a_slow_handler_does_not_block_other_clients(tmp_path):
    from concurrent.futures import Future

    path = str(tmp_path / "f.sock")
    gate = threading.Event()

    def handler(req):
        if req.get("cmd") == "slow":
            f = Future()
            threading.Thread(target=lambda: (gate.wait(30), f.set_result({"ok": "slow"})),
                             daemon=True).start()
            return f
        return {"ok": "fast"}

    server = JsonLineServer(path, handler)
    try:
        slow = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        slow.settimeout(30)
        slow.connect(path)
        slow.sendall(b'{"cmd": "slow"}\n{"cmd": "after"}\n')
        for _ in range(10):
            assert ctl_client.request(path, {"cmd": "fast"}, 5.0) == {"ok": "fast"}
        gate.set()
        f = slow.makefile()
        # replies in request order on the slow connection
        assert json.loads(f.readline()) == {"ok": "slow"}
        assert json.loads(f.readline()) == {"ok": "fast"}
        slow.close()
    finally:
        server.close()


# ---- clients that hold every connection (a review's findings, 2026-12-18) -----------------------

def _stuff(path: str, line: bytes, n: int) -> socket.socket:
    """A connection that sends ``n`` copies of ``line`` and never reads a reply."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.connect(path)
    s.setblocking(False)
    with contextlib.suppress(BlockingIOError):
        s.sendall(line * n)
    return s


def _raw_request(path: str, req: dict) -> dict:
    """One request on a connection of its own, no retries: the server's first answer."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(10)
        s.connect(path)
        s.sendall(json.dumps(req).encode() + b"\n")
        return json.loads(s.makefile().readline())


def test_clients_that_never_read_their_replies_hold_no_one_up(tmp_path):
    """A full table of clients that send requests and never read the replies (the server
    stops reading them once their replies back up): the longest quiet of them makes room,
    and a new client's request is answered, not refused as busy."""
    path = str(tmp_path / "r.sock")
    server = JsonLineServer(path, lambda req: {"ok": True, "pad": "z" * 200}, max_connections=8)
    stuck = []
    try:
        stuck = [_stuff(path, b'{"cmd": "status"}\n', 5000) for _ in range(8)]
        # while the server still works through their requests, a newcomer is told it is
        # busy; once their replies back up, one of them makes room (before, never)
        deadline = time.monotonic() + 30
        while not _raw_request(path, {"cmd": "status"})["ok"]:
            assert time.monotonic() < deadline, "every new client refused as busy"
            time.sleep(0.05)
        for _ in range(5):
            assert _raw_request(path, {"cmd": "status"})["ok"] is True
        # each newcomer leaves after its reply, so a dropped one's place stays free: at
        # least one was dropped, never more than were stuck
        assert 1 <= server.dropped <= 8 and server.connections <= 8
    finally:
        for s in stuck:
            s.close()
        server.close()


def test_an_urgent_request_is_heard_when_every_connection_is_busy(tmp_path):
    """Every connection waits on a heavy request that does not finish, so none can be
    dropped: a new connection is still heard for an urgent request (the e-stop), and told
    the server is busy for anything else; silent ones past the table do not block it."""
    from concurrent.futures import Future

    path = str(tmp_path / "u.sock")
    never: list[Future] = []

    def handler(req):
        if req.get("cmd") == "slow":
            never.append(Future())
            return never[-1]
        return {"ok": True, "did": req.get("cmd")}

    server = JsonLineServer(path, handler, max_connections=8,
                            urgent=lambda req: req.get("cmd") == "estop")
    held = []
    try:
        held = [_stuff(path, b'{"cmd": "slow"}\n', 1) for _ in range(8)]
        deadline = time.monotonic() + 20
        while len(never) < 8:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        silent = []
        for _ in range(40):      # more than PROBATION, and none of them sends a line
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.connect(path)
            silent.append(s)
        held += silent
        for _ in range(5):
            assert _raw_request(path, {"cmd": "estop"}) == {"ok": True, "did": "estop"}
            assert _raw_request(path, {"cmd": "status"}) == {
                "ok": False, "error": "busy: too many connections"}
        assert server.connections == 8 and server.dropped == 0
    finally:
        for f in never:
            f.set_result({"ok": True})
        for s in held:
            s.close()
        server.close()


def test_a_flood_of_slow_requests_lets_a_new_client_in_between(tmp_path):
    """Sixteen clients each with eight requests queued that take 3 ms apiece: a new client's
    request is served after a few of them, not after the round of every queued one (the
    listening socket is looked at every ACCEPT_EVERY_S, and a turn is bounded)."""
    path = str(tmp_path / "s.sock")
    handled = []

    def handler(req):
        if req.get("cmd") == "flood":
            time.sleep(0.003)
        handled.append(req.get("cmd"))
        return {"ok": True}

    server = JsonLineServer(path, handler, urgent=lambda req: req.get("cmd") == "estop")
    flood = []
    try:
        line = json.dumps({"cmd": "flood", "pad": "p" * 2000}).encode() + b"\n"
        flood = [_stuff(path, line, 8) for _ in range(16)]
        deadline = time.monotonic() + 20
        while "flood" not in handled:      # the round has begun
            assert time.monotonic() < deadline
            time.sleep(0.001)
        before = len(handled)
        assert _raw_request(path, {"cmd": "estop"}) == {"ok": True}
        after = handled.index("estop")
        assert after - before < 16 * 8 // 4, (before, after)
    finally:
        for s in flood:
            s.close()
        server.close()


@pytest.mark.realtime
@pytest.mark.slow
def test_an_unreadable_engage_engages_and_repeats_are_not_all_logged(daemon):
    """`engage` that is not true or false is refused and engages (it never releases); and a
    client repeating the e-stop writes a bounded number of events, not one a request."""
    s = ["--socket", daemon.sock]
    assert ctl("estop", *s)[0] == 0 and estop_becomes(daemon, True)
    for bad in (None, 0, "", [], {}, "false"):
        r = ctl_client.request(daemon.sock, {"cmd": "estop", "engage": bad}, 5.0)
        assert r["ok"] is False and r["reason"] == "bad_input", r
        assert "engage" in r["error"] and "engaged" in r["error"]
        assert estop_becomes(daemon, True)
    assert ctl("estop", "--release", *s)[0] == 0 and estop_becomes(daemon, False)
    for _ in range(500):
        assert ctl_client.request(daemon.sock, {"cmd": "estop"}, 5.0) == {"ok": True}
    assert estop_becomes(daemon, True)
    daemon.stop()
    from bilateral.trace import read_trace

    events = [e["message"] for e in read_trace(daemon.out).events]
    engaged = [m for m in events if m.startswith("e-stop engaged")]
    # the changes of state always, repeats as the bucket allows (its burst, and its rate
    # over the seconds the 500 took)
    assert 3 <= len(engaged) <= 60, len(engaged)
    assert any("e-stop released" in m for m in events)
    assert any("not logged" in m for m in events) or len(engaged) < 20


def test_the_token_bucket_lets_a_burst_then_its_rate_through_and_counts_the_rest(monkeypatch):
    """The rate limit on client-caused events and the live view's statuses, on a clock the
    test moves: a burst of 3, then 2 a second; each refusal is counted and handed to the next
    one let through; ``always`` goes through past the limit."""
    from bilateral.rt import rate_limit

    now = [100.0]
    monkeypatch.setattr(rate_limit.time, "monotonic", lambda: now[0])
    b = rate_limit.TokenBucket(3, 2.0)
    assert [b.take() for _ in range(5)] == [0, 0, 0, None, None]
    now[0] += 0.5                      # one token back
    assert b.take() == 2 and b.take() is None
    assert b.take(always=True) == 1    # past the limit, and it says what was held back
    now[0] += 10.0                     # refilled to the burst, not beyond
    assert [b.take() for _ in range(4)] == [0, 0, 0, None]
