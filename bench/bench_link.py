"""The UDP link's round trip on localhost against a C UDP echo, in the same run.

    python bench/bench_link.py

- link: two processes run the loop lock-step over the link (paper-experiment with a
  zero-delay channel), and the master times each period alone (Loop.run of one period):
  its datagram out, the slave's period, the slave's datagram back.  That is one round trip
  of the link plus two periods of the loop and the Python call around one.
- echo: bench/udp_echo.c, a blocking C client and echo server, the same 412-byte datagram.
Prints p50/p99 of each, medians over REPEATS runs.  Not a test: the machine is shared.
"""

from __future__ import annotations

import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

N = 5000
REPEATS = 3
HERE = os.path.dirname(os.path.abspath(__file__))


def ports(n):
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    out = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return out


def cfg_for(role, a, b):
    from bilateral import config

    d = config.load("paper-experiment").to_dict()
    d["duration"] = 30.0
    d["channel"] = {"timeout": 0.05}
    d["controller"]["delay"] = {"forward": 0, "backward": 0}
    mine, peer = (a, b) if role == "master" else (b, a)
    d["link"] = {"role": role, "local": f"127.0.0.1:{mine}", "remote": f"127.0.0.1:{peer}"}
    return config.load_dict(d)


def side(role, a, b, n):
    """One side: n + 100 lock-step periods; the master prints its period times in ns."""
    from bilateral import record, sim

    cfg = cfg_for(role, a, b)
    loop = sim.make_loop(cfg)
    sim.attach_link(cfg, loop, lockstep=True)
    out = np.empty(record.stride(cfg.joints))
    times = []
    for _ in range(n + 100):
        t0 = time.perf_counter_ns()
        loop.run(out, 1)
        times.append(time.perf_counter_ns() - t0)
    if role == "master":
        print("\n".join(map(str, times[100:])))


def link_run():
    a, b = ports(2)
    slave = subprocess.Popen([sys.executable, __file__, "--side", "slave", str(a), str(b)],
                             stdout=subprocess.DEVNULL)
    m = subprocess.run([sys.executable, __file__, "--side", "master", str(a), str(b)],
                       capture_output=True, text=True, check=True)
    slave.wait(60)
    return np.array([int(x) for x in m.stdout.split()])


def echo_run(exe):
    (p,) = ports(1)
    srv = subprocess.Popen([exe, "serve", str(p), str(N + 100)])
    time.sleep(0.2)
    c = subprocess.run([exe, "ping", str(p), str(N + 100)], capture_output=True, text=True,
                       check=True)
    srv.wait(10)
    return np.array([int(x) for x in c.stdout.split()])[100:]


def main():
    with tempfile.TemporaryDirectory() as tmp:
        exe = os.path.join(tmp, "udp_echo")
        subprocess.run(["gcc", "-O2", "-o", exe, os.path.join(HERE, "udp_echo.c")], check=True)
        res: dict[str, list] = {"link": [], "echo": []}
        for _ in range(REPEATS):
            for name, fn in (("link", link_run), ("echo", lambda: echo_run(exe))):
                t = fn()
                res[name].append((np.percentile(t, 50), np.percentile(t, 99)))
    for name, label in (("link", "link, lock-step period (master <-> slave)"),
                        ("echo", "C UDP echo round trip")):
        p50 = statistics.median(x[0] for x in res[name]) / 1e3
        p99 = statistics.median(x[1] for x in res[name]) / 1e3
        print(f"{label:44s} p50 {p50:7.1f} us   p99 {p99:7.1f} us")


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--side":
        side(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), N)
    else:
        main()
