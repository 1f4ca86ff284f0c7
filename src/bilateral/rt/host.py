"""What a run reads from, or holds on, the host it runs on: the kernel's preemption model
(reported at start-up and in the trace), the /dev/cpu_dma_latency hold, and where the control
socket lives by default (the user's runtime directory)."""

from __future__ import annotations

import os
import platform
import struct
from pathlib import Path


def default_socket_path() -> str:
    run = os.environ.get("XDG_RUNTIME_DIR")
    if run and os.path.isdir(run):
        return os.path.join(run, "bilateral.sock")
    return f"/tmp/bilateral-{os.getuid()}.sock"


def kernel_preemption() -> str:
    v = platform.uname().version
    rt_flag = Path("/sys/kernel/realtime")
    if rt_flag.exists() and rt_flag.read_text().strip() == "1":
        return "PREEMPT_RT (/sys/kernel/realtime = 1)"
    for tag in ("PREEMPT_RT", "PREEMPT_DYNAMIC", "PREEMPT"):
        if tag in v:
            return tag + (" (not a real-time kernel)" if tag != "PREEMPT_RT" else "")
    return "none (voluntary or server preemption)"


class DmaLatencyHold:
    """Hold /dev/cpu_dma_latency at 0 us while open: the CPU stays out of deep idle states,
    which halved the median wake-up latency on this machine."""

    def __init__(self, enabled: bool):
        self.fd: int | None = None
        self.status = "not requested"
        if not enabled:
            return
        try:
            self.fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
            os.write(self.fd, struct.pack("i", 0))
            self.status = "held at 0 us"
        except OSError as e:
            self.fd = None
            self.status = f"not held ({e.strerror})"

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None
