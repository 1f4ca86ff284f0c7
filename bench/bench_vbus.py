"""Latency and throughput of the bilateral virtual CAN bus, with python-can's ``virtual``
interface measured in the same run as the baseline.

    python bench/bench_vbus.py [--frames 20000] [--runs 3]

Latency is one-way send -> receive, ping-pong paced (the next ping leaves only after the pong
came back, so nothing queues and the number is the path itself): the ping carries its
CLOCK_MONOTONIC send time, which every process shares, and the receiver subtracts it from its
own receipt time.

* ``bilateral, python-can``: two processes, ``bus.send()`` / ``bus.recv()``;
* ``bilateral, raw fd``: two processes, ``os.write()`` / ``os.read()`` of 16-byte frames on
  ``bus.fileno()``, i.e. what the C loop sees (the hub hop without python-can);
* ``virtual (python-can)``: two threads of one process (it cannot cross processes).

Throughput: lossless frames/s, the sender waiting for an ack frame after every window of
``WINDOW`` frames (without pacing a Python receiver falls behind and the hub drops frames,
counted in ``stats()["dropped"]``).

Prints medians over runs.  Not a test: no pass/fail, the machines are shared and noisy.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import statistics
import struct
import threading
import time
from typing import cast

import can
import numpy as np

from bilateral.bus.can.vbus import BilateralVirtualBus

WARMUP = 500
WINDOW = 128
PING, PONG, DATA, ACK = 0x101, 0x102, 0x103, 0x104
STAMP = struct.Struct("<Q")
FRAME = struct.Struct("<IB3x8s")


def _channel(tag):
    return f"bench{os.getpid()}-{tag}"


def _open(channel) -> BilateralVirtualBus:
    # through python-can's interface registry, as a user opens it; its factory says BusABC
    return cast(BilateralVirtualBus, can.Bus(interface="bilateral", channel=channel))


# ---- one node's half, for any transport --------------------------------------------------------
class _Api:
    def __init__(self, bus):
        self.bus = bus

    def send(self, can_id, payload):
        self.bus.send(can.Message(arbitration_id=can_id, data=payload, is_extended_id=False))

    def recv(self):
        m = self.bus.recv(5)
        if m is None:
            raise TimeoutError("frame lost")
        return m.arbitration_id, bytes(m.data)


class _Raw:
    def __init__(self, bus):
        self.bus, self.fd = bus, bus.fileno()

    def send(self, can_id, payload):
        os.write(self.fd, FRAME.pack(can_id, len(payload), payload))

    def recv(self):
        can_id, dlc, data = FRAME.unpack(os.read(self.fd, 16))
        return can_id, data[:dlc]


def _answer(node, n_ping, n_data):
    """The far end: record one-way latency of each ping and answer it, then count data frames
    and ack every window."""
    lat = np.empty(n_ping)
    for i in range(n_ping):
        can_id, data = node.recv()
        lat[i] = time.monotonic_ns() - STAMP.unpack(data)[0]
        node.send(PONG, data)
    got = 0
    while got < n_data:
        can_id, _ = node.recv()
        got += can_id == DATA
        if got % WINDOW == 0 or got == n_data:
            node.send(ACK, b"")
    return lat


def _drive(node, n_ping, n_data):
    for _ in range(n_ping):
        node.send(PING, STAMP.pack(time.monotonic_ns()))
        node.recv()
    t0 = time.perf_counter()
    payload = bytes(8)
    for k in range(n_data):
        node.send(DATA, payload)
        if (k + 1) % WINDOW == 0 or k + 1 == n_data:
            node.recv()
    return n_data / (time.perf_counter() - t0)


def _child(channel, raw, n_ping, n_data, conn):
    bus = _open(channel)
    conn.send("ready")
    lat = _answer((_Raw if raw else _Api)(bus), n_ping, n_data)
    conn.send((lat, bus.stats()))
    bus.shutdown()


def run_bilateral(raw, n_ping, n_data, tag):
    channel = _channel(tag)
    ctx = mp.get_context("fork")
    here, there = ctx.Pipe()
    proc = ctx.Process(target=_child, args=(channel, raw, n_ping, n_data, there))
    proc.start()     # before our bus exists, so the child does not inherit its sockets
    bus = _open(channel)
    here.recv()
    fps = _drive((_Raw if raw else _Api)(bus), n_ping, n_data)
    lat, child_stats = here.recv()
    proc.join()
    dropped = child_stats["dropped"] + bus.stats()["dropped"]
    bus.shutdown()
    return lat[WARMUP:] / 1e3, fps, dropped


def run_virtual(n_ping, n_data, tag):
    channel = _channel(tag)
    a = can.Bus(interface="virtual", channel=channel)
    b = can.Bus(interface="virtual", channel=channel)
    out: dict[str, np.ndarray] = {}
    t = threading.Thread(target=lambda: out.update(lat=_answer(_Api(b), n_ping, n_data)))
    t.start()
    fps = _drive(_Api(a), n_ping, n_data)
    t.join()
    a.shutdown()
    b.shutdown()
    return out["lat"][WARMUP:] / 1e3, fps, 0


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=20000, help="pings per run (latency)")
    ap.add_argument("--data", type=int, default=50000, help="frames per run (throughput)")
    ap.add_argument("--runs", type=int, default=3)
    a = ap.parse_args()
    n_ping = a.frames + WARMUP
    cases = {
        "bilateral, python-can": lambda r: run_bilateral(False, n_ping, a.data, f"api{r}"),
        "bilateral, raw fd": lambda r: run_bilateral(True, n_ping, a.data, f"raw{r}"),
        "virtual (python-can)": lambda r: run_virtual(n_ping, a.data, f"virt{r}"),
    }
    print(f"python-can {can.__version__}, Python {platform.python_version()}, "
          f"{os.cpu_count()} CPUs; {a.frames} pings and {a.data} frames per run, "
          f"median of {a.runs} runs")
    print(f"  {'one-way latency, us':<24} {'p50':>7} {'p99':>7} {'max':>8}   {'frames/s':>9}"
          f"  dropped")
    for name, case in cases.items():
        p50, p99, mx, fps, dropped = [], [], [], [], 0
        for r in range(a.runs):
            lat, rate, d = case(r)
            p50.append(np.percentile(lat, 50))
            p99.append(np.percentile(lat, 99))
            mx.append(lat.max())
            fps.append(rate)
            dropped += d
        med = statistics.median
        print(f"  {name:<24} {med(p50):7.1f} {med(p99):7.1f} {med(mx):8.0f}   "
              f"{med(fps):9.0f}  {dropped}")


if __name__ == "__main__":
    main()
