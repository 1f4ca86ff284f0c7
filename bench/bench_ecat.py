"""EtherCAT cycle round trip on a veth pair: the project's emulator against a C echo.

The loop's driver (``Loop.attach_ecat``) sends its cyclic frame and waits for it, in C, once
per call of ``ecat_exchange``; ``ecat_stats()["rtt_ns_last"]`` is its send-to-return time.
The same frame goes first to ``bench/ecat_echo.c`` (the kernel and the pair alone), then to
``bilateral hil --bus ethercat`` (the ESC emulation and the drive model), in the same run, at
one frame per millisecond.  Prints p50/p99 of each and the ratio.  Root (veth, AF_PACKET).

    python bench/bench_ecat.py [--frames 5000]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
import uuid

import numpy as np

from bilateral import _rt, config, model

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RIG = os.path.join(ROOT, "hil", "rig-ecat.yaml")


def rtts(ifname: str, frames: int, period_s: float = 1e-3) -> np.ndarray:
    cfg = config.load(RIG)
    loop = _rt.Loop(model.loop_spec(cfg))
    n = 2 * cfg.joints
    loop.attach_ecat(ifname, n, list(range(0x1001, 0x1001 + n)), 0.01, 1000)
    out = []
    next_t = time.monotonic()
    for _ in range(frames):
        if loop.ecat_exchange([0x06] * n, 0.01) is not None:
            out.append(loop.ecat_stats()["rtt_ns_last"] / 1e3)
        next_t += period_s
        time.sleep(max(0.0, next_t - time.monotonic()))
    return np.array(out)


def wait_ready(proc: subprocess.Popen) -> None:
    assert proc.stderr is not None
    proc.stderr.readline()      # both say so once their socket is open
    if proc.poll() is not None:
        sys.exit(f"bench_ecat: the peer exited: {proc.communicate()}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=5000)
    args = ap.parse_args()
    name = f"eb{uuid.uuid4().hex[:6]}"
    subprocess.run(["ip", "link", "add", name, "type", "veth", "peer", "name", name + "s"],
                   check=True)
    try:
        for n in (name, name + "s"):
            subprocess.run(["ip", "link", "set", n, "up"], check=True)
        exe = os.path.join(tempfile.mkdtemp(), "ecat_echo")
        subprocess.run(["gcc", "-O2", "-o", exe, os.path.join(ROOT, "bench", "ecat_echo.c")],
                       check=True)
        results: dict[str, list] = {}
        echo = ("C echo (baseline)", [exe, name + "s"])
        emu = ("bilateral hil --bus ethercat", [sys.executable, "-m", "bilateral.cli", "hil",
                                                RIG, "--bus", "ethercat", "--interface",
                                                name + "s"])
        # alternated, twice each: the CPU's idle and frequency states drift over a run, and
        # whichever ran first would pay for the warm-up
        for label, cmd in (echo, emu, echo, emu):
            peer = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                    text=True)
            try:
                wait_ready(peer)
                time.sleep(0.2)
                results.setdefault(label, []).append(rtts(name, args.frames))
            finally:
                peer.terminate()
                peer.communicate(timeout=30)
        joined = {label: np.concatenate(parts) for label, parts in results.items()}
        base = joined["C echo (baseline)"]
        for label, r in joined.items():
            p50, p99 = np.percentile(r, 50), np.percentile(r, 99)
            print(f"{label:32s} {len(r):6d} frames  p50 {p50:7.1f} us  p99 {p99:7.1f} us  "
                  f"(x{p50 / np.percentile(base, 50):.2f}, x{p99 / np.percentile(base, 99):.2f})")
    finally:
        subprocess.run(["ip", "link", "del", name], capture_output=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
