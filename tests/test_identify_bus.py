"""`bilateral identify` through the buses (issue 17): the excitation goes out through the
normal driver to the emulated drives, and the fit recovers their plant.

- Lock-step over CAN (the virtual bus and `bilateral hil --lockstep`) and over EtherCAT (a
  veth pair and the project's emulator) give the very samples, and so the very fit, of the
  in-process simulation.
- In real time over each (`bilateral hil` on the wall clock), the fit recovers the plant to
  within a few percent: the wall-clock plant's periods jitter around T on this VM.

The emulators emulate the operator too; the identify section they are given (`--set
identify.side=master`) takes the emulated hand off the handle, as a real operator lets go.
"""

from __future__ import annotations

import json
import os
import subprocess
import threading
import uuid

import host_pauses
import numpy as np
import pytest
from cli_runner import PY, run_cli
from hil_process import HilProcess

from bilateral import config, record, sim

pytestmark = [pytest.mark.bus, pytest.mark.slow]

HERE = os.path.dirname(__file__)
RIG = os.path.join(HERE, "..", "hil", "rig.yaml")
RIG_ECAT = os.path.join(HERE, "..", "hil", "rig-ecat.yaml")
HAND_OFF = ("--set", "identify.side=master")
# in real time past this VM's host pauses (host_pauses.py); the fit splits at the late
# periods (identify/data.py)
CAN_PAUSES = host_pauses.cli(host_pauses.CAN)
ECAT_PAUSES = host_pauses.cli(host_pauses.ECAT)
PAPER = (19.34, 1.217)


def identify_json(*args, cwd) -> dict:
    p = run_cli("identify", *args, "--json", "-q", cwd=cwd, timeout=180)
    assert p.returncode == 0, (p.stdout[-2000:], p.stderr[-2000:])
    return json.loads(p.stdout)


def test_lockstep_over_can_gives_the_in_process_fit(tmp_path):
    channel = f"t{uuid.uuid4().hex[:8]}"
    emu = HilProcess(tmp_path, channel, True, *HAND_OFF)
    try:
        over_bus = identify_json(RIG, "--lockstep", "--duration", "6", "--set",
                                 "can.interface=bilateral", "--set", f"can.channel={channel}",
                                 "--out", tmp_path / "can.mcap", cwd=tmp_path)
    finally:
        emu.close()
    here = identify_json(RIG, "--duration", "6", "--set", "driver=sim", "--out",
                         tmp_path / "sim.mcap", cwd=tmp_path)
    for key in ("gain", "time_constant", "mass", "damping"):
        assert over_bus[key] == pytest.approx(here[key], rel=1e-9), key
    assert over_bus["gain"] == pytest.approx(PAPER[0], rel=2e-3)


@pytest.mark.realtime
def test_real_time_over_can_recovers_the_emulated_motor(tmp_path):
    channel = f"t{uuid.uuid4().hex[:8]}"
    emu = HilProcess(tmp_path, channel, False, *HAND_OFF)
    try:
        doc = identify_json(RIG, "--duration", "6", "--set", "can.interface=bilateral",
                            "--set", f"can.channel={channel}", *CAN_PAUSES,
                            "--out", tmp_path / "rt.mcap", cwd=tmp_path)
    finally:
        emu.close()
    print(f"identify over CAN in real time: gain {doc['gain']:.5g}, time constant "
          f"{doc['time_constant']:.5g} s, {doc['off_period']} periods off T")
    assert doc["gain"] == pytest.approx(PAPER[0], rel=0.05)
    assert doc["time_constant"] == pytest.approx(PAPER[1], rel=0.05)


def _ethercat_skip() -> str | None:
    from test_ethercat import VETH_WHY

    return VETH_WHY


@pytest.mark.skipif(_ethercat_skip() is not None,
                    reason=f"veth tests skipped: {_ethercat_skip()}")
def test_lockstep_over_ethercat_gives_the_in_process_samples(veth):
    from test_ethercat import _setup_or_skip

    ours, theirs = veth
    cfg = config.load(RIG_ECAT, ["identify.side=master", "duration=6",
                                 f"ethercat.interface={ours}"])
    emu = _setup_or_skip(cfg, ours, theirs)
    try:
        over_bus = sim.run(cfg, "c")
    finally:
        emu.stop()
        emu.close()
    here = sim.run(config.with_overrides(cfg, ["driver=sim"]), "c")
    for f in ("q_meas", "tau", "command", "applied", "fault"):
        for side in ((None,) if f == "fault" else record.SIDES):
            np.testing.assert_array_equal(over_bus[:, record.index(f, side)],
                                          here[:, record.index(f, side)], err_msg=f"{f} {side}")
    assert np.ptp(over_bus[:, record.index("q_meas", "master")]) > 0.1


@pytest.mark.realtime
@pytest.mark.skipif(_ethercat_skip() is not None,
                    reason=f"veth tests skipped: {_ethercat_skip()}")
def test_real_time_over_ethercat_recovers_the_emulated_motor(veth, tmp_path):
    ours, theirs = veth
    emu = subprocess.Popen([*PY, "hil", RIG_ECAT, "--bus", "ethercat", "--interface", theirs,
                            *HAND_OFF], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True)
    try:
        ready = threading.Thread(target=lambda: emu.stderr.readline(), daemon=True)
        ready.start()
        ready.join(60)
        assert emu.poll() is None, emu.communicate()
        doc = identify_json(RIG_ECAT, "--duration", "6", "--set", f"ethercat.interface={ours}",
                            *ECAT_PAUSES, "--out", tmp_path / "ecat.mcap", cwd=tmp_path)
    finally:
        emu.terminate()
        emu.communicate(timeout=30)
    print(f"identify over EtherCAT in real time: gain {doc['gain']:.5g}, time constant "
          f"{doc['time_constant']:.5g} s, {doc['off_period']} periods off T")
    assert doc["gain"] == pytest.approx(PAPER[0], rel=0.05)
    assert doc["time_constant"] == pytest.approx(PAPER[1], rel=0.05)
