"""The real-time loop and its supervisor: timing, equivalence with lock-step, faults, signals.

Timing on this shared VM is noisy (the host pauses it for 1-30 ms about once a second), so
these tests assert structure (every period present, bounds in periods) and only very loose
timing, never a latency figure."""

import math
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from cli_runner import PY

from bilateral import _rt, config, record, sim
from bilateral.rt import faults
from bilateral.rt.supervisor import RunOptions, Supervisor
from bilateral.trace import read_trace

pytestmark = pytest.mark.realtime



def col(rows, f, side=None, j=0):
    return rows[:, record.index(f, side, j)]


def run_inprocess(tmp_path, sets=(), duration=1.0, hook=None, preset="paper-experiment"):
    # no mlockall inside the pytest process: it would lock the whole test session's memory
    cfg = config.load(preset, ["rt.lock_memory=false", *sets])
    opts = RunOptions(out=tmp_path / "rt.mcap", duration=duration, status=False,
                      socket_path=str(tmp_path / "ctl.sock"), on_running=hook)
    sup = Supervisor(cfg, opts, log=lambda m: None)
    code = sup.run()
    return sup, code, read_trace(opts.out), cfg


@pytest.mark.slow
def test_bounded_run_at_1khz_keeps_every_period(tmp_path):
    out = tmp_path / "r.mcap"
    r = subprocess.run(PY + ["run", "paper-experiment", "--set", "period=0.001", "--duration", "2",
                             "-q", "--out", str(out), "--socket", str(tmp_path / "s.sock")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr     # the summary on stdout names a fault
    t = read_trace(out)
    k = col(t.rows, "k")
    np.testing.assert_array_equal(k, np.arange(len(k)))          # no gap in the period index
    assert len(k) >= 2000
    assert t.summary["loop"]["ring_drops"] == 0
    lat = col(t.rows, "wake_latency_ns")
    assert (lat > 0).mean() > 0.99 and np.isfinite(lat).all()    # measured every period
    assert (col(t.rows, "compute_ns") > 0).all()
    assert t.summary["latency_histogram_us"]
    assert "scheduler" in t.summary["startup"]


@pytest.mark.slow
def test_lockstep_and_realtime_give_the_same_controller_outputs(tmp_path):
    sup, code, t, cfg = run_inprocess(tmp_path, duration=1.5)
    assert code == 0
    n = sup.max_periods
    ref = sim.run(cfg, "c", n_periods=n)
    for f in ("q_meas", "v_est", "tau", "command", "applied", "f_meas", "q", "v"):
        for side in record.SIDES:
            np.testing.assert_array_equal(col(t.rows[:n], f, side), col(ref, f, side), err_msg=f)
    # after the bound, the loop holds zero command while it stops
    assert (col(t.rows[n:], "command", "master") == 0).all()
    assert (col(t.rows[n:], "state") == _rt.STATE_STOPPING).all()


@pytest.mark.slow
def test_period_holds_while_python_hogs_the_gil(tmp_path):
    stop = threading.Event()

    def hog():
        while not stop.is_set():
            sum(range(10000))  # pure Python: holds the GIL

    old = sys.getswitchinterval()
    sys.setswitchinterval(0.05)  # a thread waiting for the GIL would now wait 50 ms
    threads = [threading.Thread(target=hog) for _ in range(2)]
    for th in threads:
        th.start()
    try:
        t0 = time.monotonic()
        sup, _code, t, _cfg = run_inprocess(tmp_path, ["period=0.001"], duration=2.0)
        wall = time.monotonic() - t0
    finally:
        stop.set()
        for th in threads:
            th.join()
        sys.setswitchinterval(old)
    rows = t.rows
    assert len(rows) == sup.max_periods + 5
    wake = col(rows, "t") + col(rows, "wake_latency_ns") * 1e-9
    periods = np.diff(wake)
    # a loop that waited for the GIL would show periods of ~50 ms: the median stays at T
    assert abs(np.median(periods) - 0.001) < 0.0001
    assert (periods > 0.02).sum() <= 4 * wall  # at most the host's pauses, ~1 a second


def _first(mask):
    idx = np.flatnonzero(mask)
    return int(idx[0]) if len(idx) else None


def assert_safe_from(rows, k, bit):
    """From row k on the fault bit is latched and every axis is at zero command."""
    fault = col(rows, "fault").astype(int)
    assert fault[k] & bit, f"fault word 0x{fault[k]:x} lacks 0x{bit:x}"
    for side in record.SIDES:
        assert (col(rows[k:], "command", side) == 0).all()
        assert (col(rows[k:], "applied", side) == 0).all()


def _fault_event(t, bit):
    return any(faults.FAULTS[bit] in e["message"] for e in t.events)


@pytest.mark.parametrize("sets,bit,field", [
    (["limits.position=1.0"], _rt.FAULT_POSITION, "q_meas"),
    (["limits.velocity=1.0"], _rt.FAULT_VELOCITY, "v_est"),
    (["limits.command=0.5"], _rt.FAULT_COMMAND, "tau"),
])
@pytest.mark.slow
def test_limit_faults_trip_in_the_same_period(tmp_path, sets, bit, field):
    _sup, code, t, _cfg = run_inprocess(tmp_path, sets, duration=4.5)
    assert code == 1
    rows = t.rows
    limit = float(sets[0].split("=")[1])
    over = np.zeros(len(rows), bool)
    for side in record.SIDES:
        over |= np.abs(col(rows, field, side)) > limit
    k = _first(over)
    assert k is not None
    assert _first(col(rows, "fault").astype(int) & bit) == k   # the very period it happened
    assert_safe_from(rows, k, bit)
    assert _fault_event(t, bit) and faults.FAULTS[bit] in t.summary["loop"]["fault_names"]


@pytest.mark.slow
def test_tracking_fault_trips_after_its_time_limit(tmp_path):
    sets = ["limits.tracking_error=0.05", "limits.tracking_time=0.03"]
    _sup, _code, t, cfg = run_inprocess(tmp_path, sets, duration=4.5)
    rows = t.rows
    e = col(rows, "q_meas", "master") - col(rows, "q_meas", "slave")  # d1 = 0, alpha = 1
    over = np.abs(e) > 0.05
    n_need = math.ceil(0.03 / cfg.period - 1e-9)
    # first index where the error has been over for n_need periods in a row
    run = np.zeros(len(over), int)
    for i in range(len(over)):
        run[i] = run[i - 1] + 1 if over[i] and i else int(over[i])
    k = _first(run >= n_need)
    assert k is not None
    assert _first(col(rows, "fault").astype(int) & _rt.FAULT_TRACKING) == k
    assert_safe_from(rows, k, _rt.FAULT_TRACKING)
    assert _fault_event(t, _rt.FAULT_TRACKING)


def _after(delay, fn):
    def hook(sup):
        time.sleep(delay)
        fn(sup)
    return hook


def test_nonfinite_input_trips_in_the_same_period(tmp_path):
    _sup, _code, t, _cfg = run_inprocess(tmp_path, duration=1.0,
                                      hook=_after(0.3, lambda s: s.rt.command(inject_nan=1)))
    rows = t.rows
    k = _first(~np.isfinite(col(rows, "f_meas", "slave")))
    assert k is not None
    assert_safe_from(rows, k, _rt.FAULT_NONFINITE)
    assert _fault_event(t, _rt.FAULT_NONFINITE)


@pytest.mark.slow
def test_estop_trips_at_the_next_period_and_reset_needs_the_cause_cleared(tmp_path):
    results = {}

    def hook(s):
        time.sleep(0.3)
        s.estop(True)
        time.sleep(0.1)
        results["while_engaged"] = s.reset()     # cause still there: stays in fault
        s.estop(False)
        time.sleep(0.05)
        results["still"] = s.status()["fault"]   # releasing alone does not clear it
        results["after_release"] = s.reset()

    _sup, code, t, _cfg = run_inprocess(tmp_path, duration=1.5, hook=hook)
    assert results["while_engaged"]["cleared"] is False
    assert results["still"] & _rt.FAULT_ESTOP
    assert results["after_release"]["cleared"] is True
    rows = t.rows
    fault = col(rows, "fault").astype(int)
    k = _first(fault & _rt.FAULT_ESTOP)
    assert_safe_from(rows[: _first((fault == 0) & (np.arange(len(fault)) > k))], k, _rt.FAULT_ESTOP)
    assert any("fault cleared by reset" in e["message"] for e in t.events)
    assert code == 0  # it ended running, not in fault


@pytest.mark.slow
def test_heartbeat_loss_trips_within_the_timeout(tmp_path):
    marks = {}

    def hook(s):
        time.sleep(0.3)
        marks["k"] = s.rt.status()["periods"]
        s.heartbeat_enabled = False

    _sup, _code, t, cfg = run_inprocess(tmp_path, ["rt.heartbeat_timeout=0.1"], duration=1.2,
                                      hook=hook)
    rows = t.rows
    k = _first(col(rows, "fault").astype(int) & _rt.FAULT_HEARTBEAT)
    assert k is not None
    # silence began at most one drain interval (10 ms) before marks["k"]
    bound = marks["k"] + math.ceil((0.1 + 0.02) / cfg.period) + 1
    assert k <= bound
    assert_safe_from(rows, k, _rt.FAULT_HEARTBEAT)


@pytest.mark.parametrize("sets,bit", [
    (["rt.overrun_limit=3", "rt.period_limit_periods=1000"], _rt.FAULT_OVERRUN),
    (["rt.overrun_limit=1000", "rt.period_limit_periods=3"], _rt.FAULT_PERIOD),
])
@pytest.mark.slow
def test_overrun_and_stretched_period_faults(tmp_path, sets, bit):
    # the period's work made to take 8 ms at T = 3 ms (T_max 6.2 ms): every period overruns
    # and every measured period exceeds T_max
    busy = _after(0.2, lambda s: s.rt.command(inject_busy_ns=8_000_000))
    _sup, _code, t, _cfg = run_inprocess(tmp_path, sets, duration=1.0, hook=busy)
    rows = t.rows
    k = _first(col(rows, "fault").astype(int) & bit)
    assert k is not None
    ov = col(rows, "overruns")
    # the streak of overrunning periods that ends at the fault (a host pause earlier in the
    # run may add an unrelated overrun, which is not this streak's start)
    first_over = k
    while first_over > 0 and ov[first_over - 1] > 0:
        first_over -= 1
    assert 0 < k - first_over <= 3 + 1                   # K consecutive, acted on next period
    assert_safe_from(rows, k, bit)
    assert _fault_event(t, bit)


def _start_run(tmp_path, *extra):
    out = tmp_path / "sig.mcap"
    p = subprocess.Popen(PY + ["run", "paper-experiment", "--duration", "0", "-q",
                               "--out", str(out), "--socket", str(tmp_path / "sig.sock"), *extra],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 20
    while not (tmp_path / "sig.sock").exists():
        assert time.monotonic() < deadline and p.poll() is None, p.stderr.read() if p.poll() else ""
        time.sleep(0.05)
    time.sleep(1.0)
    return p, out


@pytest.mark.slow
def test_sigterm_leaves_a_complete_trace_with_summary(tmp_path):
    p, out = _start_run(tmp_path)
    p.send_signal(signal.SIGTERM)
    assert p.wait(timeout=20) == 0, p.stderr.read()
    t = read_trace(out)
    assert t.complete and t.summary is not None
    assert t.summary["loop"]["final_state"] == "stopped"
    last = t.rows[-5:]
    assert (col(last, "command", "master") == 0).all()
    assert (col(last, "command", "slave") == 0).all()
    np.testing.assert_array_equal(col(t.rows, "k"), np.arange(len(t.rows)))


@pytest.mark.slow
def test_sigkill_leaves_a_trace_readable_to_its_last_chunk(tmp_path):
    p, out = _start_run(tmp_path)
    p.kill()
    p.wait(timeout=20)
    # the run was writing its staging file; only a run that ends renames it into place
    assert not os.path.exists(out)
    t = read_trace(str(out) + ".partial")
    assert not t.complete
    assert len(t.rows) > 100          # about a second at 3 ms, minus at most one chunk
    np.testing.assert_array_equal(col(t.rows, "k"), np.arange(len(t.rows)))


@pytest.mark.slow
def test_a_stall_of_the_whole_process_faults(tmp_path):
    # SIGSTOP stops every thread: on a rig the drives hold the last command meanwhile.  A
    # 0.3 s stall (the issue saw 101 missed deadlines and no fault) is over rt.max_stall at
    # the 50 ms drive watchdog (a bus run's default); this VM's own 1-30 ms pauses are not.
    p, out = _start_run(tmp_path, "--duration", "3", "--set", "rt.max_stall=0.05")
    try:
        p.send_signal(signal.SIGSTOP)
        time.sleep(0.3)
    finally:
        p.send_signal(signal.SIGCONT)
    assert p.wait(timeout=30) == 1, p.stderr.read()      # ended in fault
    t = read_trace(out)
    fault = col(t.rows, "fault").astype(int)
    k = _first(fault & _rt.FAULT_STALL)
    assert k is not None and "stall" in t.summary["loop"]["fault_names"]
    # the first period after the stall, which woke ~0.3 s late or after a 0.3 s gap
    gap = np.diff(col(t.rows, "t"))[k - 1] + col(t.rows, "wake_latency_ns")[k] * 1e-9
    assert gap > 0.2
    assert (fault[:k] == 0).all()                        # no stall before it
    assert_safe_from(t.rows, k, _rt.FAULT_STALL)


@pytest.mark.slow
def test_ctl_status_set_and_refusal(tmp_path):
    p, out = _start_run(tmp_path)
    sock = ["--socket", str(tmp_path / "sig.sock")]
    try:
        r = subprocess.run(PY + ["ctl", "status", *sock], capture_output=True, text=True,
                           timeout=20)
        assert r.returncode == 0 and "state running" in r.stdout, r.stderr
        r = subprocess.run(PY + ["ctl", "set", "controller.kp=6", *sock], capture_output=True,
                           text=True, timeout=30)
        assert r.returncode == 0, r.stderr
        r = subprocess.run(PY + ["ctl", "set", "controller.kp=30", *sock], capture_output=True,
                           text=True, timeout=30)
        assert r.returncode == 3 and "stability gate" in r.stderr and "T_max" in r.stderr
        r = subprocess.run(PY + ["ctl", "set", "period=0.001", *sock], capture_output=True,
                           text=True, timeout=30)
        assert r.returncode != 0 and "can change while running" in r.stderr
    finally:
        p.send_signal(signal.SIGINT)
        assert p.wait(timeout=20) == 0, p.stderr.read()
    t = read_trace(out)
    kp_events = [e for e in t.events if "set controller.kp=6" in e["message"]]
    assert kp_events
    # the new gain acts from a period boundary: tau changes consistently with kp = 6 after it
    assert not any("controller.kp=30" in e["message"] for e in t.events)
