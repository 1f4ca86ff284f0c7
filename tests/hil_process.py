"""`bilateral hil` in its own process with its fault-injection socket, for the CAN tests."""

from __future__ import annotations

import os
import signal
import subprocess
import time
import uuid

from cli_runner import PY

from bilateral.rt.control_client import request

RIG = os.path.join(os.path.dirname(__file__), "..", "hil", "rig.yaml")


def bilateral_bus_unavailable() -> str:
    """Why the project's virtual CAN bus cannot be opened here ("" when it can)."""
    import can

    try:
        can.Bus(interface="bilateral", channel=f"probe-{uuid.uuid4().hex[:8]}").shutdown()
        return ""
    except Exception as e:  # noqa: BLE001  any failure to open the bus means: skip, saying why
        return f"the virtual bus (interface 'bilateral') is not available: {type(e).__name__}: {e}"


class HilProcess:
    def __init__(self, tmp_path, channel, lockstep, *extra, interface="bilateral"):
        self.control = str(tmp_path / f"emu-{uuid.uuid4().hex[:6]}.sock")
        self.p = subprocess.Popen(
            PY + ["hil", RIG, "--interface", interface, "--channel", channel,
                  "--lockstep" if lockstep else "--wallclock", "--control", self.control,
                  *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 20
        while not os.path.exists(self.control):
            if self.p.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"emulator did not start: {self.p.stderr.read()}")
            time.sleep(0.05)

    def ask(self, **req) -> dict:
        return request(self.control, req, timeout=5)

    def close(self) -> str:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGINT)
            try:
                self.p.wait(5)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        return self.p.stderr.read()
