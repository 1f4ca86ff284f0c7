"""The UDP link (rt_ext/link.c, config ``link:``): master and slave as two processes on
127.0.0.1.  Lock-step, each process's trace equals the in-process run's in every column it
owns, bit for bit, over a channel model with random delays and losses both ways; also with
hostile datagrams (wrong size, bad CRC, wrong side, a sequence far ahead, replays, a flood,
a foreign sender) injected by a relay between them, which are dropped and counted.  A peer
that dies: the survivor faults with FAULT_CHANNEL exactly when its newest far sample gets
older than channel.timeout, and holds zero command.  Bad ``link:`` sections: one line,
exit 2.  Nothing here passes or fails on timing."""

from __future__ import annotations

import os
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import zlib

import numpy as np
import pytest
import yaml
from cli_runner import PY, one_line, run_cli

from bilateral import _rt, config, record
from bilateral.trace.reader import read_trace

CHANNEL = {"timeout": 0.05,
           "forward": {"delay": {"type": "uniform", "min": 0, "max": 4},
                       "loss": {"type": "bernoulli", "rate": 0.2}},
           "backward": {"delay": {"type": "uniform", "min": 1, "max": 3},
                        "loss": {"type": "gilbert-elliott", "p_good_bad": 0.05,
                                 "p_bad_good": 0.3, "loss_good": 0.01, "loss_bad": 0.8}}}
SIZE = 412   # link.h BL_LINK_DATAGRAM: 24 + 3 * 8 * 16 + 4


def _free_ports(n: int) -> list[int]:
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    except OSError as e:
        print(f"skipped: cannot make UDP sockets on 127.0.0.1: {e}")
        pytest.skip(f"cannot make UDP sockets on 127.0.0.1: {e}")
    finally:
        for s in socks:
            s.close()


def base(duration: float = 12.0, preset: str = "paper-experiment") -> dict:
    d = config.load(preset).to_dict()
    d["duration"] = duration
    d["channel"] = CHANNEL
    return d


def write_pair(tmp_path, d: dict, m_local: int, m_remote: int, s_local: int,
               s_remote: int, **link) -> tuple:
    paths = []
    for role, lp, rp in (("master", m_local, m_remote), ("slave", s_local, s_remote)):
        e = dict(d, name=f"link-{role}",
                 link={"role": role, "local": f"127.0.0.1:{lp}", "remote": f"127.0.0.1:{rp}",
                       **link})
        p = tmp_path / f"{role}.yaml"
        p.write_text(yaml.safe_dump(e))
        paths.append(p)
    (tmp_path / "base.yaml").write_text(yaml.safe_dump(d))
    return tuple(paths)


# the channel's delays reach pairs the gate calls unstable at 3 ms (4 + 3 on the rig): the
# lock-step comparisons run them anyway, being about bit identity, not stability
def run_pair(tmp_path, args=("simulate", "-q", "--allow-unstable"), timeout=240):
    procs = {role: subprocess.Popen([*PY, *args, str(tmp_path / f"{role}.yaml"), "--out",
                                     str(tmp_path / f"{role}.mcap")], cwd=tmp_path,
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for role in ("master", "slave")}
    out = {}
    for role, p in procs.items():
        o, e = p.communicate(timeout=timeout)
        out[role] = (p.returncode, o, e)
    return out


def owned(side: str, n: int = 1) -> list[int]:
    cols = [record.index(f) for f in ("k", "t", "fault", "state", "delay_forward",
                                      "delay_backward", "lost")]
    return cols + [record.index(f, side, j, n) for j in range(n) for f in record.JOINT]


def assert_owned_equal(rows, ref, side):
    assert rows.shape == ref.shape
    for c in owned(side):
        a, b = rows[:, c].view(np.uint64), ref[:, c].view(np.uint64)
        bad = np.flatnonzero(a != b)
        assert not len(bad), (f"{side} column {record.column_names(1)[c]} differs from the "
                              f"in-process run first at k {bad[0]}: {rows[bad[0], c]!r} != "
                              f"{ref[bad[0], c]!r}")


def in_process(tmp_path):
    run_cli("simulate", "-q", "--allow-unstable", tmp_path / "base.yaml", "--out",
            tmp_path / "base.mcap",
            cwd=tmp_path, check_rc=0)
    return read_trace(tmp_path / "base.mcap").rows


@pytest.mark.parametrize("preset", ["paper-experiment", "paper-experiment-four-channel"])
def test_two_processes_in_lockstep_equal_the_in_process_run_bit_for_bit(tmp_path, preset):
    a, b = _free_ports(2)
    write_pair(tmp_path, base(12.0, preset), a, b, b, a)
    out = run_pair(tmp_path)
    for role, (rc, o, e) in out.items():
        assert rc == 0, (role, o[-2000:], e[-2000:])
    ref = in_process(tmp_path)
    # the run is not trivial: the channel delayed and lost packets, and the slave moved
    assert ref[:, record.index("lost")].max() == 3
    assert ref[:, record.index("delay_forward")].max() >= 4
    assert np.ptp(ref[:, record.index("q", "slave", 0, 1)]) > 1.0
    for side in ("master", "slave"):
        assert_owned_equal(read_trace(tmp_path / f"{side}.mcap").rows, ref, side)


def test_a_config_with_a_link_differs_from_none_only_by_the_section():
    d = base(1.0)
    d["link"] = {"role": "slave"}
    cfg = config.load_dict(d)
    assert cfg.link is not None and cfg.link.local == "127.0.0.1:47811"
    assert cfg.link.remote == "127.0.0.1:47810"
    assert config.load_dict(cfg.to_dict()) == cfg
    assert "link" not in config.load_dict(base(1.0)).to_dict()


# ---- hostile datagrams ---------------------------------------------------------------------

def _crc_fix(b: bytearray) -> bytes:
    b[SIZE - 4:] = struct.pack("<I", zlib.crc32(bytes(b[:SIZE - 4])))
    return bytes(b)


class Relay:
    """Forwards master <-> slave, and towards the slave injects hostile datagrams from the
    address the slave expects (so only its checks stand between them and the loop)."""

    def __init__(self, to_master: socket.socket, to_slave: socket.socket, m_addr, s_addr):
        self.a, self.b, self.m, self.s = to_master, to_slave, m_addr, s_addr
        self.stop = False
        self.injected: dict[str, int] = {}
        self.n = 0
        self.last_valid: bytes | None = None

    def hit(self, what: str, data: bytes, count: int = 1) -> None:
        for _ in range(count):
            self.b.sendto(data, self.s)
        self.injected[what] = self.injected.get(what, 0) + count

    def forward_to_slave(self, data: bytes) -> None:
        self.n += 1
        valid = len(data) == SIZE and not data[7] & 1
        if valid and self.n % 7 == 0:
            seq = struct.unpack_from("<Q", data, 8)[0]
            g = bytearray(data)
            self.hit("bad_size", data[:-1])
            self.hit("bad_size", data + b"\0")
            g2 = bytearray(data)
            g2[100] ^= 0xFF
            self.hit("bad_crc", bytes(g2))
            g3 = bytearray(data)
            g3[6] = 1                       # "from the slave": the slave's own side
            self.hit("bad_role", _crc_fix(g3))
            struct.pack_into("<Q", g, 8, seq + 1_000_000)
            self.hit("bad_seq", _crc_fix(g))
            g4 = bytearray(data)
            g4[0] ^= 1
            self.hit("bad_magic", _crc_fix(g4))
        if self.n % 500 == 0:
            self.hit("flood", os.urandom(SIZE), 200)
        self.b.sendto(data, self.s)
        if valid and self.last_valid is not None and self.n % 5 == 0:
            self.hit("replay", self.last_valid)   # an older sequence, sent again
        if valid:
            self.last_valid = data

    def run(self) -> None:
        import select

        while not self.stop:
            r, _, _ = select.select([self.a, self.b], [], [], 0.1)
            for s in r:
                data, _src = s.recvfrom(2048)
                if s is self.a:
                    self.forward_to_slave(data)
                else:
                    self.a.sendto(data, self.m)


def test_hostile_datagrams_are_dropped_counted_and_change_nothing(tmp_path):
    pm, ps, ra, rb = _free_ports(4)
    write_pair(tmp_path, base(6.0), pm, ra, ps, rb)
    to_m = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    to_s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    to_m.bind(("127.0.0.1", ra))
    to_s.bind(("127.0.0.1", rb))
    relay = Relay(to_m, to_s, ("127.0.0.1", pm), ("127.0.0.1", ps))
    th = threading.Thread(target=relay.run, daemon=True)
    th.start()
    foreign = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        procs = {role: subprocess.Popen(
            [*PY, "simulate", "-q", "--allow-unstable", str(tmp_path / f"{role}.yaml"), "--out",
             str(tmp_path / f"{role}.mcap")], cwd=tmp_path, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True) for role in ("master", "slave")}
        sent = 0
        while procs["slave"].poll() is None and sent < 20000:   # a stranger too
            foreign.sendto(b"x" * SIZE, ("127.0.0.1", ps))
            sent += 1
            time.sleep(0.005)
        out = {role: p.communicate(timeout=240) + (p.returncode,) for role, p in procs.items()}
    finally:
        relay.stop = True
        th.join(5)
        for s in (to_m, to_s, foreign):
            s.close()
    for role, (o, e, rc) in out.items():
        assert rc == 0, (role, o[-2000:], e[-2000:])
    ref = in_process(tmp_path)
    for side in ("master", "slave"):
        assert_owned_equal(read_trace(tmp_path / f"{side}.mcap").rows, ref, side)
    line = next(x for x in out["slave"][0].splitlines() if x.strip().startswith("link "))
    counts = {k: int(v) for k, v in re.findall(r"(\w+) (\d+)", line.split(": ", 1)[1])}
    inj = relay.injected

    def counted(got, sent):
        # the relay may inject one of a kind after the receiver's last drain: never counted
        return sent - 1 <= got <= sent

    assert inj["bad_size"] and inj["bad_crc"] and inj["bad_role"] and inj["bad_seq"]
    assert counted(counts["bad_size"], inj["bad_size"])
    assert counted(counts["bad_role"], inj["bad_role"])
    assert counted(counts["bad_seq"], inj["bad_seq"])
    # random bytes of the right size: a bad magic, or (1 in 2^32) a bad CRC
    assert counted(counts["bad_crc"] + counts["bad_magic"],
                   inj["bad_crc"] + inj["bad_magic"] + inj.get("flood", 0))
    assert counted(counts["stale"] + counts["duplicate"], inj["replay"])
    assert 0 < counts["foreign"] <= sent   # those sent before it bound went nowhere
    assert counts["rx"] == len(ref)
    assert counts["wait_timeouts"] == 0


# ---- a peer that dies ------------------------------------------------------------------------

def test_a_dying_peer_faults_the_survivor_with_zero_command(tmp_path):
    a, b = _free_ports(2)
    d = base(30.0)
    d["period"] = 0.001       # the channel's every constant pair stable there (the gate's)
    d["rt"] = dict(d.get("rt", {}), lock_memory=False, dma_latency=False)
    write_pair(tmp_path, d, a, b, b, a)
    procs = {role: subprocess.Popen(
        [*PY, "run", "-q", "--allow-soft-rt", "--socket", str(tmp_path / f"{role}.sock"),
         str(tmp_path / f"{role}.yaml"), "--out", str(tmp_path / f"{role}.mcap")],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for role in ("master", "slave")}
    try:
        # let both run (the handshake included), then kill the slave outright
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not all(
                (tmp_path / f"{r}.sock").exists() for r in ("master", "slave")):
            time.sleep(0.1)
        time.sleep(3.0)
        procs["slave"].send_signal(signal.SIGKILL)
        procs["slave"].wait(30)
        time.sleep(1.0)
        procs["master"].send_signal(signal.SIGINT)
        o, e = procs["master"].communicate(timeout=60)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    assert procs["master"].returncode == 1, (o[-2000:], e[-2000:])
    t = read_trace(tmp_path / "master.mcap")
    rows = t.rows
    fault = rows[:, record.index("fault")].astype(np.int64)
    age = rows[:, record.index("delay_backward")]
    first = int(np.flatnonzero(fault)[0])
    max_age = int(np.floor(CHANNEL["timeout"] / d["period"] + 1e-9))
    assert fault[first] == _rt.FAULT_CHANNEL, fault[first]
    assert first > 500   # it ran coupled first
    # the survivor's newest far sample aged one period a period up to max_age, and the first
    # period past that faulted: the silence it took is channel.timeout to the period (where
    # the climb started depends on how late the last datagram came, so that is not checked)
    tail = age[:first]
    assert tail[-1] == max_age
    assert np.all(np.diff(tail[-(max_age // 2):]) == 1)
    cmd = rows[first:, record.index("command", "master", 0, 1)]
    applied = rows[first + 1:, record.index("applied", "master", 0, 1)]
    assert np.all(cmd == 0.0) and np.all(applied == 0.0)
    assert np.all(fault[first:] & _rt.FAULT_CHANNEL)


# ---- bad input ---------------------------------------------------------------------------------

@pytest.mark.parametrize("link, expect", [
    ({"role": "boss"}, "link.role"),
    ({"role": "master", "local": "127.0.0.1"}, "link.local: expected HOST:PORT"),
    ({"role": "master", "remote": "example.org:1"}, "not an IPv4 address"),
    ({"role": "master", "remote": "127.0.0.1:0"}, "port must be 1..65535"),
    ({"role": "master", "local": "127.0.0.1:5", "remote": "127.0.0.1:5"}, "this side's own"),
    ({"role": "master", "lockstep_timeout": 0}, "link.lockstep_timeout"),
    ({"role": "master", "lockstep_timeout": 1e9}, "link.lockstep_timeout"),
    ({"role": "master", "emulate": "yes"}, "link.emulate"),
    ({"role": "master", "colour": 1}, "unknown key"),
    ({"local": "127.0.0.1:5"}, "link.role: missing"),
])
def test_bad_link_sections_are_one_line_and_exit_2(tmp_path, link, expect):
    d = base(1.0)
    d["link"] = link
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(d))
    r = run_cli("simulate", p, "--no-trace", "-q", cwd=tmp_path, timeout=60, check_rc=2)
    assert expect in one_line(r.stderr), r.stderr


@pytest.mark.parametrize("extra, expect", [
    ({"controller": {"passivity": "tdpa"}}, "does not carry the passivity"),
    ({"channel": {"jitter": 0.0006}}, "jitter apart"),
])
def test_what_a_link_does_not_carry_is_refused(tmp_path, extra, expect):
    d = base(1.0)
    d["link"] = {"role": "master"}
    for k, v in extra.items():
        d[k] = {**d[k], **v}
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(d))
    r = run_cli("simulate", p, "--no-trace", "-q", cwd=tmp_path, timeout=60, check_rc=2)
    assert expect in one_line(r.stderr), r.stderr


def test_a_link_needs_a_channel_section(tmp_path):
    d = config.load("paper-experiment").to_dict()
    d["link"] = {"role": "master"}
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(d))
    r = run_cli("simulate", p, "--no-trace", "-q", cwd=tmp_path, timeout=60, check_rc=2)
    assert "needs a channel section" in one_line(r.stderr)


def test_a_lockstep_peer_that_never_comes_is_one_line_exit_1(tmp_path):
    a, b = _free_ports(2)
    # at 1 ms the channel's every constant pair is stable: the gate lets it through
    write_pair(tmp_path, {**base(1.0), "period": 0.001}, a, b, b, a, connect_timeout=0.5)
    r = run_cli("simulate", tmp_path / "master.yaml", "--no-trace", "-q", cwd=tmp_path,
                timeout=120, check_rc=1)
    assert "no answer from the peer" in one_line(r.stderr)


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))


def test_a_forged_far_future_first_sample_cannot_set_the_counter_offset(tmp_path):
    """Real time, before any sample: the first sequence number sets the offset between the
    two processes' counters, so one beyond connect_timeout's periods is dropped as a bad
    sequence; a plausible one is taken.  (The master's loop is stepped by Loop.run with the
    link in real-time mode; the peer is a bare socket at the slave's address.)"""
    from bilateral import model, sim

    a, b = _free_ports(2)
    d = {**base(1.0), "period": 0.001}
    d["link"] = {"role": "master", "local": f"127.0.0.1:{a}", "remote": f"127.0.0.1:{b}",
                 "connect_timeout": 1.0}
    cfg = config.load_dict(d)
    loop = _rt.Loop(model.loop_spec(cfg))
    sim.attach_link(cfg, loop, lockstep=False, handshake=False)
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", b))

    def sample(seq: int) -> bytes:
        g = bytearray(SIZE)
        g[0:4] = struct.pack("<I", 0x4B4E4C42)              # "BLNK"
        g[4:6] = struct.pack("<H", 1)
        g[6] = 1                                            # from the slave's side
        g[8:16] = struct.pack("<Q", seq)
        g[20:22] = struct.pack("<H", 1)                     # one joint
        return _crc_fix(g)

    out = np.empty((4, loop.stride))
    try:
        peer.sendto(sample(2**62), ("127.0.0.1", a))
        time.sleep(0.05)
        loop.run(out, 2)
        stats = loop._link_stats()
        assert stats["bad_seq"] == 1 and stats["rx"] == 0, stats
        peer.sendto(sample(3), ("127.0.0.1", a))
        time.sleep(0.05)
        loop.run(out, 2)
        stats = loop._link_stats()
        assert stats["bad_seq"] == 1 and stats["rx"] == 1, stats
    finally:
        peer.close()
