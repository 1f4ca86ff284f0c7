"""Smaller defects of issue 10 found on the command line: each reproduced as it was found."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest
import yaml
from cli_runner import PY, run_cli

from bilateral import config
from bilateral.trace import read_trace

ROOT = Path(__file__).resolve().parents[1]


def test_allow_unstable_never_silently_lets_go_at_the_start(tmp_path):
    """`simulate --allow-unstable` set operator.release = 0 on a config whose force profile
    never changes: the operator let go before the run began, and only stderr said so."""
    r = run_cli("simulate", str(ROOT / "hil" / "rig-sim.yaml"), "--set", "period=0.008",
             "--set", "duration=4", "--allow-unstable", "-q", "--out", "u.mcap", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    note = [x for x in r.stdout.splitlines() if x.strip().startswith("operator")]
    assert len(note) == 1 and "lets go at t = 2 s" in note[0], r.stdout
    t = read_trace(tmp_path / "u.mcap")
    events = [e for e in t.events if "lets go" in e["message"]]
    assert len(events) == 1 and "t = 2 s" in events[0]["message"]
    assert yaml.safe_load(t.config_yaml)["operator"]["release"] == 2.0


@pytest.mark.realtime
@pytest.mark.slow
def test_run_summary_lists_the_faults_that_were_cleared(tmp_path):
    """The run's own summary omitted faults that were cleared, and showed a refused reset
    only as 'reset requested'."""
    import time

    sock = str(tmp_path / "c.sock")
    # ended by `ctl stop`, not by its duration: each client call costs a Python start-up,
    # which a loaded machine can stretch past a short run
    run = subprocess.Popen([*PY, "run", "paper-experiment",
                            "--duration", "60", "--socket", sock, "--out", "c.mcap", "-q"],
                           cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True)
    try:
        end = time.monotonic() + 30
        while not Path(sock).exists():
            assert time.monotonic() < end and run.poll() is None
            time.sleep(0.05)
        def call(*a):
            return run_cli(*a, "--socket", sock, cwd=tmp_path, timeout=60)

        assert call("ctl", "estop").returncode == 0
        refused = call("ctl", "reset")            # the e-stop is still engaged
        assert refused.returncode == 1 and "reset refused" in refused.stderr
        assert call("ctl", "estop", "--release").returncode == 0
        assert call("ctl", "reset").returncode == 0
        assert call("ctl", "stop").returncode == 0
        out, err = run.communicate(timeout=60)
    finally:
        if run.poll() is None:
            run.kill()
    assert run.returncode == 0, err
    lines = [x for x in out.splitlines() if x.strip().startswith("fault ")]
    assert len(lines) == 1 and "e-stop" in lines[0] and "cleared at t =" in lines[0], out
    t = read_trace(tmp_path / "c.mcap")
    msgs = [e["message"] for e in t.events]
    assert any(m.startswith("reset refused: still in fault: e-stop") for m in msgs), msgs
    assert not any(m == "reset requested" for m in msgs)
    assert t.summary["faults"][0]["cleared_k"] is not None


@pytest.mark.slow
def test_analyze_says_when_a_check_cannot_run_instead_of_blaming_a_set(tmp_path):
    """A valid config whose contact equilibrium lies outside the model's ranges (the
    operator's stiffness near the bound) made the nonlinear check build overrides the schema
    refuses, and the message named a --set the user never gave."""
    r = run_cli("analyze", "paper-simulation", "--set", "operator.stiffness=1e11", "--json",
             cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    v = json.loads(r.stdout)["validation"]
    assert [x["outcome"] for x in v] == ["not run", "not run"]
    assert all("outside the model's range" in x["measure"] for x in v)
    text = run_cli("analyze", "paper-simulation", "--set", "operator.stiffness=1e11", cwd=tmp_path)
    assert text.returncode == 0 and "Traceback" not in text.stderr
    assert text.stdout.count("not run") == 2


def test_a_can_rig_with_a_register_wider_than_the_tpdo_is_bad_input(tmp_path):
    """The TPDO carries 24 register bits and the SYNC-counter echo: a wider register would
    be cut on the wire, so the config says so before anything opens a bus."""
    r = run_cli("analyze", str(ROOT / "hil" / "rig.yaml"), "--set",
             "sensors.encoder.register_bits=32", cwd=tmp_path)
    assert r.returncode == 2
    line = r.stderr.strip()
    assert "\n" not in line and ":1: sensors.encoder.register_bits: driver can" in line
    assert "at most 24" in line


def test_the_stall_bound_is_the_drive_watchdog_on_a_bus_and_off_in_process():
    from bilateral import config
    from bilateral.rt.supervisor import max_stall

    rig = str(ROOT / "hil" / "rig.yaml")
    assert max_stall(config.load(rig)) == 0.05
    assert max_stall(config.load(rig, ["can.drive_watchdog_ms=20"])) == 0.02
    assert max_stall(config.load("paper-experiment")) == 0.0
    assert max_stall(config.load("paper-experiment", ["rt.max_stall=0.1"])) == 0.1


@pytest.mark.realtime
@pytest.mark.slow
def test_reset_is_refused_while_the_master_is_far_from_the_slave(tmp_path):
    """A reset with the master 8.9 rad from the slave was accepted: while the coupling
    engaged, the slave followed the master's return shifted by the gap, 9 rad into a place
    the run never went.  The reset is refused until the handle is back within
    limits.engage_gap, as dVRK aligns before it teleoperates."""
    import time

    import numpy as np

    sock = str(tmp_path / "g.sock")
    # e-stopped before the first push (2-3 s), the master is pushed on alone: at 5.5 s the
    # slave has coasted to about 3 rad and the master is at about 4.4 (gap about -1.4)
    # a long run, ended by `ctl stop` below: the test's own client calls take time on a
    # loaded machine, and the reset must reach a run that is still going
    run = subprocess.Popen([*PY, "run", "paper-experiment",
                            "--duration", "60", "--socket", sock, "--out", "g.mcap", "-q",
                            "--set", "limits.engage_gap=0.5"],
                           cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True)

    def call(*a):
        return run_cli(*a, "--socket", sock, cwd=tmp_path, timeout=60)

    try:
        end = time.monotonic() + 30
        while not Path(sock).exists():
            assert time.monotonic() < end and run.poll() is None
            time.sleep(0.05)
        assert call("ctl", "estop").returncode == 0
        # wait on the run's own clock, not the wall's: the reset must come while the master
        # is pushed on alone (3-7 s), however long the client calls take here
        T = config.load("paper-experiment").period
        while True:
            st = json.loads(call("ctl", "status", "--json").stdout)
            if st["status"]["periods"] * T >= 5.5:
                break
            assert run.poll() is None
            time.sleep(0.1)
        assert call("ctl", "estop", "--release").returncode == 0
        far = call("ctl", "reset")
        assert call("ctl", "stop").returncode == 0
        run.communicate(timeout=60)
    finally:
        if run.poll() is None:
            run.kill()
    assert far.returncode == 1 and "limits.engage_gap 0.5 rad" in far.stderr, far.stderr
    assert "bring the handle back" in far.stderr
    t = read_trace(tmp_path / "g.mcap")
    estop = (t.rows[:, 5].astype(int) & 0x80) != 0
    assert estop[int(np.flatnonzero(estop)[0]):].all()   # it never re-engaged
    msgs = [e["message"] for e in t.events]
    assert sum(m.startswith("reset refused: joint 0: the slave is") for m in msgs) == 1


@pytest.mark.realtime
def test_the_gap_check_reads_every_joint_of_the_last_period():
    import numpy as np

    from bilateral import config, record
    from bilateral.rt.supervisor import RunOptions, Supervisor

    cfg = config.load("paper-experiment", ["joints=2", "controller.alpha=2",
                                           "limits.engage_gap=0.3"])
    sup = Supervisor(cfg, RunOptions(out=Path("unused.mcap")))
    assert sup.commands.gap_too_large() == ""                 # nothing drained yet: no refusal
    row = np.zeros(record.stride(2))
    sup.last_row = row
    row[record.index("q_meas", "master", 1, 2)] = 1.0
    row[record.index("q_meas", "slave", 1, 2)] = 2.2  # alpha q_m = 2: a gap of 0.2
    assert sup.commands.gap_too_large() == ""
    row[record.index("q_meas", "slave", 1, 2)] = 1.6  # a gap of -0.4
    assert sup.commands.gap_too_large().startswith("joint 1: the slave is -0.4 rad")
    row[record.index("q_meas", "slave", 1, 2)] = float("nan")
    assert sup.commands.gap_too_large().startswith("joint 1:")


@pytest.mark.slow
def test_a_stall_bound_below_two_periods_is_bad_input(tmp_path):
    """The stall check compares the gap between wakes: a bound below two periods would fault
    on ordinary jitter (rt.max_stall=1e-4 at T = 3 ms tripped on any 100 us late wake)."""
    r = run_cli("analyze", "paper-experiment", "--set", "rt.max_stall=0.001", "--no-validate",
             cwd=tmp_path)
    assert r.returncode == 2 and "rt.max_stall: must be at least two periods" in r.stderr
    r = run_cli("analyze", str(ROOT / "hil" / "rig.yaml"), "--set", "can.drive_watchdog_ms=1",
             "--no-validate", cwd=tmp_path)
    assert r.returncode == 2 and "can.drive_watchdog_ms: must be at least two periods" in r.stderr


@pytest.mark.slow
def test_ctl_bad_input_is_exit_2_before_any_connection(tmp_path):
    """A socket path too long for AF_UNIX and a `set` value over the request limit were
    exit 1 (a failure), where `run` calls the same path bad input."""
    long_path = str(tmp_path / ("x" * 120))
    r = run_cli("ctl", "status", "--socket", long_path, cwd=tmp_path)
    assert r.returncode == 2 and "at most 107" in r.stderr.strip()
    r = run_cli("ctl", "set", "controller.kp=" + "1" * 70_000, "--socket",
             str(tmp_path / "none.sock"), cwd=tmp_path)
    assert r.returncode == 2 and r.stderr.startswith("ctl set: the assignment is longer than")


def test_a_lock_file_planted_as_a_hard_link_is_refused_and_its_target_kept(tmp_path):
    """Lock files live in a shared directory: a hostile local user's hard link there must not
    make a run truncate the file it points at."""
    from bilateral.errors import BilateralError
    from bilateral.rt.locks import Lock

    victim = tmp_path / "victim"
    victim.write_text("keep me")
    os.link(victim, tmp_path / "bus.lock")
    with pytest.raises(BilateralError, match="not a plain file"):
        Lock(str(tmp_path / "bus.lock"), "the bus").acquire()
    assert victim.read_text() == "keep me"
    with Lock(str(tmp_path / "own.lock"), "the bus"):
        assert (tmp_path / "own.lock").read_text().strip() == str(os.getpid())
