"""Nothing touches a bus unless a run means it to (issue 10, item 1).

Each test listens on the bus with python-can's own logger (`python -m can.logger`), a client
this project did not write, and counts the frames.  Every test first proves its logger hears:
it sends one frame of its own and finds it in the log, so a deaf logger cannot pass a test.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import can
import host_pauses
import pytest
from cli_runner import PY, run_cli
from hil_process import bilateral_bus_unavailable

from bilateral import _rt, record

ROOT = Path(__file__).resolve().parents[1]
RIG = str(ROOT / "hil" / "rig.yaml")
PROBE_ID = 0x7E5   # a COB-ID nothing of ours uses (LSS range)


_NO_BUS = bilateral_bus_unavailable()
pytestmark = pytest.mark.skipif(bool(_NO_BUS), reason=_NO_BUS or "-")


def _cli(*args, cwd=None, timeout=180):
    return run_cli(*args, cwd=cwd, timeout=timeout)


class Logger:
    """python-can's logger on a channel, printing every frame (unbuffered) to a file."""

    def __init__(self, channel: str, path: Path):
        self.channel, self.path = channel, path
        self._out = open(path, "w")  # noqa: SIM115  the logger child writes it until stop()
        self.proc = subprocess.Popen(
            [sys.executable, "-u", "-m", "can.logger", "-i", "bilateral", "-c", channel],
            stdout=self._out, stderr=subprocess.STDOUT)
        try:
            self._probe()
        except BaseException:
            self.stop()   # never leave a logger (and its hub) behind
            raise

    def _probe(self) -> None:
        """Send probe frames until the logger has printed one: it is listening."""
        bus = can.Bus(interface="bilateral", channel=self.channel)
        try:
            end = time.monotonic() + 30
            while time.monotonic() < end:
                bus.send(can.Message(arbitration_id=PROBE_ID, data=b"probe",
                                     is_extended_id=False))
                time.sleep(0.2)
                if any(cid == PROBE_ID for cid, _ in self.frames(probes=True)):
                    return
            raise AssertionError(f"can.logger never logged a probe frame on {self.channel}")
        finally:
            bus.shutdown()

    def frames(self, probes: bool = False) -> list[tuple[int, bytes]]:
        """(COB-ID, data) of every frame printed, the probes left out."""
        out = []
        for line in self.path.read_text().splitlines():
            # "Timestamp: 1797316872.383616    ID:      080    S Rx    DL:  1    01   Channel: x"
            parts = line.split()
            if not parts or parts[0] != "Timestamp:" or "ID:" not in parts:
                continue
            cid = int(parts[parts.index("ID:") + 1], 16)
            dl = int(parts[parts.index("DL:") + 1])
            data = bytes(int(x, 16) for x in parts[parts.index("DL:") + 2:][:dl])
            if probes or cid != PROBE_ID:
                out.append((cid, data))
        return out

    def stop(self) -> list[tuple[int, bytes]]:
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._out.close()
        return self.frames()


@pytest.fixture
def channel():
    return f"abuse-{uuid.uuid4().hex[:8]}"


@pytest.mark.bus
def test_analyze_of_a_can_config_sends_no_frame(tmp_path, channel):
    """`analyze` once ran its nonlinear check through the CAN driver: SDO set-up, drives
    enabled, 282 606 SYNCs.  Now its validation runs on the in-process plant only."""
    log = Logger(channel, tmp_path / "bus.log")
    try:
        r = _cli("analyze", RIG, "--set", f"can.channel={channel}", "--json", cwd=tmp_path)
    finally:
        frames = log.stop()
    assert r.returncode in (0, 3), r.stderr
    report = json.loads(r.stdout)
    assert report["validation"], "the nonlinear validation must have run (it is what drove the bus)"
    assert frames == []
    assert sorted(os.listdir(tmp_path)) == ["bus.log"]


@pytest.mark.bus
@pytest.mark.realtime
@pytest.mark.slow
def test_gate_refused_run_and_simulate_send_no_frame(tmp_path, channel):
    """A run the gate refuses (T far above T_max) never opens the bus."""
    log = Logger(channel, tmp_path / "bus.log")
    try:
        for cmd in ("run", "simulate"):
            r = _cli(cmd, RIG, "--set", f"can.channel={channel}", "--set", "period=0.008",
                     "--socket" if cmd == "run" else "--out",
                     str(tmp_path / ("s.sock" if cmd == "run" else "t.mcap")), cwd=tmp_path)
            assert r.returncode == 3, r.stderr
            assert "refused" in r.stderr and "Traceback" not in r.stderr
    finally:
        frames = log.stop()
    assert frames == []
    assert sorted(os.listdir(tmp_path)) == ["bus.log"]


def _wait_running(sock: str, proc, timeout=60.0) -> dict:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        assert proc.poll() is None, proc.communicate()[1]
        r = _cli("ctl", "status", "--json", "--socket", sock, timeout=30)
        if r.returncode == 0:
            st = json.loads(r.stdout)["status"]
            if st["periods"] > 100:
                return st
        time.sleep(0.2)
    raise AssertionError("the first run never came up")


@pytest.mark.bus
@pytest.mark.realtime
@pytest.mark.slow
def test_second_run_on_a_live_bus_sends_no_frame_and_the_live_run_goes_on(tmp_path, channel):
    """A second `run` used to do the whole drive set-up (NMT, SDO, the CiA 402 walk, NMT
    stop) before it found the socket in use, and the live run faulted with `drive 1: TPDO
    missing`.  Now it is refused by the bus lock before it opens anything."""
    hil = subprocess.Popen([*PY, "hil", RIG, "--channel",
                            channel, "--wallclock"], stderr=subprocess.PIPE, text=True)
    first = None
    sock1 = str(tmp_path / "one.sock")
    try:
        time.sleep(1.0)
        first = subprocess.Popen(
            # the live run must not fault by itself in this VM's host pauses
            [*PY, "run", RIG, "--set", f"can.channel={channel}",
             *host_pauses.cli(host_pauses.CAN),
             "--duration", "0", "--socket", sock1, "--out", str(tmp_path / "one.mcap"), "-q",
             "--allow-soft-rt"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            cwd=tmp_path)
        _wait_running(sock1, first)
        (tmp_path / "two.mcap").write_bytes(b"an older trace")
        log = Logger(channel, tmp_path / "bus.log")
        try:
            results = []
            # the same bus with another socket, then the same socket too
            for sock in (str(tmp_path / "two.sock"), sock1):
                results.append(_cli("run", RIG, "--set", f"can.channel={channel}", "--duration",
                                    "5", "--socket", sock, "--out", str(tmp_path / "two.mcap"),
                                    "-q", "--allow-soft-rt", cwd=tmp_path))
            time.sleep(0.5)
        finally:
            frames = log.stop()
        for r in results:
            assert r.returncode == 4, r.stderr
            lines = r.stderr.strip().splitlines()
            assert len(lines) == 1 and "another bilateral run" in lines[0], r.stderr
            assert f"bilateral:{channel}" in lines[0]
        # what a second run's set-up would have sent: NMT (0x000) and SDO requests (0x600+n)
        setup = [(cid, d) for cid, d in frames if cid == 0x000 or 0x600 < cid < 0x680]
        assert setup == []
        assert any(cid == 0x080 for cid, _ in frames), "the live run's SYNCs must be seen"
        assert (tmp_path / "two.mcap").read_bytes() == b"an older trace"
        assert not (tmp_path / "two.mcap.partial").exists()
        st = json.loads(_cli("ctl", "status", "--json", "--socket", sock1).stdout)["status"]
        assert st["fault"] == 0, st
    finally:
        if first is not None:
            first.send_signal(signal.SIGINT)
            out, err = first.communicate(timeout=60)
        hil.terminate()
        hil.communicate(timeout=30)
    assert first.returncode == 0, err
    assert "FAULT" not in out


@pytest.mark.bus
@pytest.mark.realtime
@pytest.mark.slow
def test_estop_during_drive_setup_holds_from_the_first_period(tmp_path, channel):
    """E-stop gets through even before the loop exists: the drive set-up (SDO, the CiA 402
    walk) enables the drives seconds before the first period, and an e-stop sent then used to
    be answered 'still starting' until the client gave up."""
    from bilateral.rt.control_client import request
    from bilateral.trace import read_trace

    hil = subprocess.Popen([*PY, "hil", RIG, "--channel",
                            channel, "--wallclock"], stderr=subprocess.PIPE, text=True)
    sock = tmp_path / "e.sock"
    run = None
    try:
        time.sleep(1.0)
        run = subprocess.Popen(
            [*PY, "run", RIG, "--set", f"can.channel={channel}",
             "--duration", "2", "--socket", str(sock), "--out", str(tmp_path / "e.mcap"), "-q",
             "--allow-soft-rt"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        end = time.monotonic() + 60
        while not sock.exists():
            assert time.monotonic() < end and run.poll() is None, run.communicate()
            time.sleep(0.002)
        reply = request(str(sock), {"cmd": "estop", "engage": True}, timeout=10)
        assert reply["ok"], reply
        _out, err = run.communicate(timeout=120)
    finally:
        if run is not None and run.poll() is None:
            run.kill()
        hil.terminate()
        hil.communicate(timeout=30)
    assert run.returncode == 1, err          # ended in the e-stop fault
    assert reply.get("latched"), "the e-stop arrived after set-up: the test did not test it"
    t = read_trace(tmp_path / "e.mcap")
    rows = t.rows
    fault = rows[:, record.index("fault")].astype(int)
    # it came during set-up: the loop never ran a period with the coupling on
    assert len(rows) > 100 and (fault & _rt.FAULT_ESTOP != 0).all()
    for side in ("master", "slave"):
        assert (rows[:, record.index("command", side, 0, 1)] == 0).all()
    assert any("e-stop engaged during start-up" in e["message"] for e in t.events)
