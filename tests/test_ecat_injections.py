"""The EtherCAT drive emulator's fault injections against the project's own master.

``EcatEmulator.inject`` (the ``--control`` socket's JSON lines) on one end of a veth pair, the
``ethercat`` driver (pysoem set-up, then ``rt_ext/ecat_driver.c``) on the other, in lock-step:
the emulator advances one period per cyclic frame, so each injection lands between two known
periods.  For each one: run clean until the operator pushes (every axis commanded), inject,
then step one period at a time and find the first period with the loop's fault flag.  From
that period on the recorded command must be zero on every axis; the cause the loop names then
(``Loop.ecat_stats()``, ``faults.describe_driver``) must be the injection's; and, where frames
still flow, the drives must have received zero over the wire (the emulator's own view).

"Periods to zero" counts the periods run after the injection: 1 is the first period after it.
The measured values are printed as a table at the end of the module (``pytest -s``).

One emulator for the module; the master is attached once and re-attached only after a test
that leaves a slave out of OP (no in-band walk brings a slave back to OP).  Every test starts
from ``Bench.ready``: the emulator's ``recover`` and ``reset`` (a fresh plant, its drives
powered up in switch on disabled), the loop's fault reset walking them up in-band, then a
clean run.

The set-up differs from the rig's in two values, both so that the frames a test withholds do
not bring a second cause in: ``lockstep_timeout`` 50 ms (each lost frame costs that, not 2 s)
and ``sm_watchdog_ms`` 2000 (the ESC's watchdog runs on the wall clock even in lock-step; at
100 ms it would expire while ``wkc_missing_limit`` lost frames are waited for, and a slave out
of OP is then the cause the loop keeps).  Needs root for the veth pair; skips, saying why,
without.
"""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest
from conftest import make_veth
from test_ethercat import (
    RIG,
    VETH_WHY,
    _setup_or_skip,
    needs_veth,
    wait_for_carrier,
    wait_for_no_carrier,
)

from bilateral import _rt, bus, config, model, record
from bilateral.bus.ethercat import protocol as ep
from bilateral.rt import faults

pytestmark = [needs_veth, pytest.mark.bus]

SETS = ("ethercat.lockstep_timeout=0.05", "ethercat.sm_watchdog_ms=2000")
# the rig's operator pushes from t = 2 s (hil/rig-ecat.yaml): by 2.5 s every axis is commanded
CLEAN_PERIODS = 2500
AL_STATUS_CODE_SYNC_ERROR = 0x001A

TABLE: list[tuple[str, str, str, str]] = []   # injection, bound, measured, cause
WALKS: list[tuple[str, int]] = []              # a loop reset: periods until the fault cleared


def _cfg(ours: str):
    return config.load(RIG, [f"ethercat.interface={ours}", *SETS])


def _command_cols(cfg) -> list[int]:
    return [record.index("command", side, j, cfg.joints) for side in record.SIDES
            for j in range(cfg.joints)]


@dataclass
class Measured:
    first: int | None          # periods from the injection to the fault flag (and zero)
    rows: np.ndarray           # one per period after the injection
    stats: list[dict]          # Loop.ecat_stats() after each of those periods
    before: dict               # Loop.ecat_stats() just before the injection

    @property
    def cause(self) -> dict:
        """ecat_stats() in the first faulted period: the cause the loop named then."""
        assert self.first is not None
        return self.stats[self.first - 1]


class Bench:
    """The emulator (in this process) and the master on one veth pair, in lock-step."""

    def __init__(self, cfg, ours: str, theirs: str):
        self.cfg, self.ours, self.theirs = cfg, ours, theirs
        self.emu = _setup_or_skip(cfg, ours, theirs)
        self.loop = None
        self.drives = None
        self.attaches = 0
        self.fault_col = record.index("fault")
        self.cmd_cols = _command_cols(cfg)
        self.reset_periods = model.loop_spec(cfg)["reset_periods"]
        self.limit = cfg.ethercat.wkc_missing_limit

    # -- the master ----------------------------------------------------------------------------

    def attach(self) -> None:
        self.detach()
        self.loop = _rt.Loop(model.loop_spec(self.cfg))
        self.drives = bus.driver(self.cfg).attach(self.cfg, self.loop, lockstep=True)
        self.attaches += 1

    def detach(self) -> None:
        d, self.drives = self.drives, None
        if d is not None:
            try:
                d.release()
            finally:
                d.close()
        self.loop = None

    def close(self) -> None:
        try:
            self.detach()
        finally:
            self.emu.stop()
            self.emu.close()

    # -- running -------------------------------------------------------------------------------

    def run(self, n: int) -> np.ndarray:
        assert self.loop is not None
        out = np.zeros((n, self.loop.stride))
        self.loop.run(out, n)
        return out

    def step(self, n: int, each=None) -> tuple[np.ndarray, list[dict]]:
        """n periods one at a time: the rows and ecat_stats() after each; each(i) after
        period i, when given."""
        rows, stats = [], []
        for i in range(n):
            rows.append(self.run(1)[0])
            stats.append(self.loop.ecat_stats())
            if each is not None:
                each(i)
        return np.array(rows), stats

    def faulted(self) -> bool:
        return bool(self.loop.status()["fault"])

    def inject(self, req: dict) -> None:
        assert self.emu.inject(req) == {"ok": True}, req

    def drive(self, i: int) -> dict:
        return self.emu.slave_state(i)

    def reset_walk(self, periods: int | None = None) -> tuple[int | None, np.ndarray]:
        """The loop's fault reset (``bilateral ctl reset`` in lock-step): request it, run up to
        ``periods`` (default: the request's own window, reset_periods, and a few more) one at a
        time; (periods until the fault flag cleared, or None; the rows)."""
        n = self.reset_periods + 5 if periods is None else periods
        self.loop.command(reset=True)
        rows, _ = self.step(n) if n <= 50 else (self.run(n), None)
        clear = np.nonzero(rows[:, self.fault_col] == 0)[0]
        return (int(clear[0]) + 1 if clear.size else None), rows

    def ready(self) -> np.ndarray:
        """A running loop with every axis commanded: the emulator's injections ended, a fresh
        plant, the drives walked up in-band by the loop's reset (re-attached when that cannot
        work: a slave out of OP).  Returns the last clean rows."""
        self.inject({"cmd": "recover"})
        if self.loop is not None:
            self.inject({"cmd": "reset"})           # drives to switch on disabled, plant at 0
            self.run(50)                             # the jump back settles in the filters
            back, _ = self.reset_walk()
            if back is None or any(self.drive(i)["al_state"] != "OP"
                                   for i in range(self.emu.n)):
                self.attach()
        else:
            self.attach()
        rows = self.run(CLEAN_PERIODS)
        assert (rows[:, self.fault_col] == 0).all(), self.loop.ecat_stats()
        # the check that the command goes to zero can fail: it was not zero before
        assert (rows[-1, self.cmd_cols] != 0).all(), rows[-1, self.cmd_cols]
        for i in range(self.emu.n):
            d = self.drive(i)
            assert d["cia402_name"] == "operation enabled" and d["command_uv"] != 0, d
        return rows

    def measure(self, req: dict, periods: int, send=None, then=None) -> Measured:
        """Inject ``req`` (through ``send`` instead of in-process when given), call ``then``,
        step ``periods`` periods, and find the first with the fault flag; from it on, zero on
        every axis."""
        before = self.loop.ecat_stats()
        if send is None:
            self.inject(req)
        else:
            assert send(req) == {"ok": True}, req
        if then is not None:
            then()
        rows, stats = self.step(periods)
        fault = rows[:, self.fault_col]
        hit = np.nonzero(fault)[0]
        first = int(hit[0]) + 1 if hit.size else None
        if first is not None:
            assert (fault[first - 1:] != 0).all(), "the fault did not latch"
            zero = rows[first - 1:][:, self.cmd_cols]
            assert (zero == 0).all(), f"nonzero command after the fault: {zero[zero != 0][:4]}"
        return Measured(first, rows, stats, before)

    def wire_zero(self) -> None:
        """Every drive received zero: two frames carry it there (the next_sample drive takes
        the command of one frame at the next)."""
        self.run(2)
        for i in range(self.emu.n):
            d = self.drive(i)
            assert d["command_uv"] == 0 and d["output"] == 0.0, d


@pytest.fixture(scope="module")
def bench():
    if VETH_WHY is not None:
        pytest.skip(VETH_WHY)
    ours, theirs = make_veth("ei")
    b = None
    try:
        b = Bench(_cfg(ours), ours, theirs)
        b.attach()
        yield b
    finally:
        if b is not None:
            b.close()
        subprocess.run(["ip", "link", "del", ours], capture_output=True)
        if TABLE:
            print("\nperiods from the injection to zero command on every axis (lock-step, "
                  f"wkc_missing_limit {b.limit if b else '?'}, {b.attaches if b else 0} "
                  "set-ups):")
            print(f"{'injection':44} {'bound':>6} {'measured':>9}  cause named")
            for what, bound, got, cause in TABLE:
                print(f"{what:44} {bound:>6} {got:>9}  {cause}")
        for what, n in WALKS:
            print(f"{what}: fault cleared {n} periods after the reset request")


def _note(what: str, bound, m: Measured) -> None:
    cause = faults.describe_driver(m.cause) if m.first is not None else "(no fault)"
    TABLE.append((what, str(bound), str(m.first if m.first is not None else "-"), cause))


def _expect(m: Measured, kind: int | tuple[int, ...], bound: int) -> str:
    """The fault came within ``bound`` periods, named ``kind`` (or one of them); its
    description."""
    assert m.first is not None, f"no fault in {len(m.rows)} periods: {m.stats[-1]}"
    assert m.first <= bound, (m.first, m.cause)
    kinds = kind if isinstance(kind, tuple) else (kind,)
    assert m.cause["fault_kind"] in kinds, m.cause
    text = faults.describe_driver(m.cause)
    assert text, m.cause
    return text


# ---- the frame: lost, late, short --------------------------------------------------------------


def test_drop_short_of_the_limit_is_no_fault_and_at_the_limit_is_frame_lost(bench):
    bench.ready()
    lim = bench.limit
    m = bench.measure({"cmd": "drop", "n": lim - 1}, lim + 5)
    assert m.first is None, m.stats[-1]
    assert m.stats[-1]["lost"] - m.before["lost"] == lim - 1   # the loop saw each drop
    m = bench.measure({"cmd": "drop", "n": lim}, lim + 5)
    text = _expect(m, _rt.ECAT_FRAME_LOST, lim)
    assert m.first == lim
    assert m.cause["fault_code"] == lim and f"frame not returned for {lim} periods" in text
    _note(f"drop n={lim}", lim, m)
    bench.wire_zero()          # the frames flow again: they carry zero


def test_corrupt_wkc_short_of_the_limit_is_no_fault_and_at_the_limit_is_wkc_short(bench):
    bench.ready()
    lim = bench.limit
    m = bench.measure({"cmd": "corrupt_wkc", "n": lim - 1}, lim + 5)
    assert m.first is None, m.stats[-1]
    assert m.stats[-1]["wkc_short"] - m.before["wkc_short"] == lim - 1
    m = bench.measure({"cmd": "corrupt_wkc", "n": lim}, lim + 5)
    text = _expect(m, _rt.ECAT_WKC_SHORT, lim)
    assert m.first == lim
    expected = ep.expected_wkc(bench.emu.n)
    # the emulator takes one off each datagram's counter
    assert m.cause["fault_code"] == (expected - 1) | expected << 16, hex(m.cause["fault_code"])
    assert f"working counter short: {expected - 1} of {expected}" in text
    _note(f"corrupt_wkc n={lim}", lim, m)
    bench.wire_zero()          # a corrupted frame still went through the ESCs


def test_delay_within_the_wait_is_no_fault_and_beyond_it_is_frame_lost(bench):
    bench.ready()
    lim = bench.limit
    wait_s = bench.cfg.ethercat.lockstep_timeout
    delayed = bench.emu.totals()["delayed"]
    m = bench.measure({"cmd": "delay", "n": 5, "us": 2000}, 10)
    assert m.first is None and m.stats[-1]["lost"] == m.before["lost"], m.stats[-1]
    assert bench.emu.totals()["delayed"] - delayed == 5
    assert m.stats[-1]["rtt_ns_max"] >= 2_000_000      # the frames did come back 2 ms late
    # each frame back 10 x the wait after it was sent: lost, lim in a row.  (A loop descheduled
    # past its deadline takes a frame that is back by then; the margin is for a loaded host.)
    us = round(10 * wait_s * 1e6)
    m = bench.measure({"cmd": "delay", "n": lim, "us": us}, lim + 3)
    _expect(m, _rt.ECAT_FRAME_LOST, lim)
    assert m.first == lim
    _note(f"delay n={lim} us={us}", lim, m)
    bench.inject({"cmd": "recover"})            # the frames still queued go back undelayed
    bench.run(30)               # the late frames drain (counted late, never taken)
    assert bench.loop.ecat_stats()["late"] > m.before["late"]
    bench.wire_zero()


def test_silent_is_frame_lost_and_after_recover_the_loop_reset_brings_it_back(bench):
    bench.ready()
    lim = bench.limit
    m = bench.measure({"cmd": "silent"}, lim + 3)
    _expect(m, _rt.ECAT_FRAME_LOST, lim)
    assert m.first == lim
    _note("silent", lim, m)
    bench.inject({"cmd": "recover"})
    bench.run(5)
    assert bench.faulted()      # frames again, but the fault stays latched until a reset
    bench.wire_zero()
    recoveries = bench.loop.ecat_stats()["recoveries"]
    back, _ = bench.reset_walk(50)
    assert back is not None, bench.loop.ecat_stats()
    WALKS.append(("loop reset after silent + emulator recover", back))
    stats = bench.loop.ecat_stats()
    assert stats["fault_kind"] == 0 and stats["recoveries"] == recoveries + 1
    assert not bench.faulted()


def test_link_flap_zeroes_every_axis_within_the_frame_limit(bench):
    bench.ready()
    lim = bench.limit
    m = bench.measure({"cmd": "link_flap", "ms": 60_000}, lim + 3)
    _expect(m, (_rt.ECAT_FRAME_LOST, _rt.ECAT_LINK_DOWN), lim)
    _note("link_flap ms=60000", lim, m)
    bench.inject({"cmd": "recover"})                    # the link back before its timer
    wait_for_carrier(bench.ours, True)                  # ... and back, before frames go
    bench.wire_zero()


def test_link_flap_is_named_link_down_within_one_period(bench):
    """The emulator takes its end of the pair down: the master's end has no carrier, as when
    a cable is pulled, and the loop names it at once."""
    bench.ready()
    m = bench.measure({"cmd": "link_flap", "ms": 60_000}, bench.limit + 3,
                      then=lambda: wait_for_no_carrier(bench.ours))
    bench.inject({"cmd": "recover"})
    wait_for_carrier(bench.ours, True)
    _expect(m, _rt.ECAT_LINK_DOWN, 1)


# ---- a slave out of OP -------------------------------------------------------------------------


def _al_read_next(bench: Bench) -> int:
    """The slave whose AL status the loop's next frame reads.  One period is run: each ESC
    counts what it added to the working counters, and the slave read in it added the
    FPRD's 1 on top of what every slave adds (LRW 3, DC FRMW 1), and 1 more when its mailbox
    is full (the loop's EMCY watch peeks at the same slave's; a message nobody read, here
    the answer SOEM had repeated while config_map held the GIL, stays there)."""
    before = [bench.drive(i)["wkc"] for i in range(bench.emu.n)]
    bench.run(1)
    added = [bench.drive(i)["wkc"] - w for i, w in enumerate(before)]
    read = [i for i, a in enumerate(added) if a == max(added)]
    assert len(read) == 1 and max(added) > min(added), added
    return (read[0] + 1) % bench.emu.n


@pytest.mark.slow
@pytest.mark.parametrize("req,code,read_first", [
    ({"cmd": "al_error", "slave": 1, "code": AL_STATUS_CODE_SYNC_ERROR},
     AL_STATUS_CODE_SYNC_ERROR, True),
    ({"cmd": "al_error", "slave": 1, "code": AL_STATUS_CODE_SYNC_ERROR},
     AL_STATUS_CODE_SYNC_ERROR, False),
    ({"cmd": "watchdog", "slave": 0}, 0x001B, True),
], ids=["al_error-read-next", "al_error-read-last", "watchdog-read-next"])
def test_a_slave_leaving_op_is_not_op_with_its_al_code_in_words(bench, req, code, read_first):
    """Injected when the next frame reads that slave's AL status (1 period), or when it reads
    every other slave first (2 x joints periods, the bound)."""
    bench.ready()
    slave, n = req["slave"], bench.emu.n
    # the frames until the loop reads this slave: 0 with read_first, n - 1 without
    while (_al_read_next(bench) == slave) != read_first:
        pass
    bound = n                       # the AL status is read one slave per period
    try:
        m = bench.measure(req, bound + 3)
        text = _expect(m, _rt.ECAT_NOT_OP, bound)
        assert m.first == (1 if read_first else n)
        assert m.cause["fault_slave"] == slave + 1
        assert m.cause["fault_code"] == (ep.AL_SAFEOP | 0x10) | code << 16, \
            hex(m.cause["fault_code"])
        j = slave % bench.cfg.joints
        side = "master" if slave < bench.cfg.joints else "slave"
        assert text.startswith(f"slave {slave} ({side} joint {j}): slave left OP: "
                               "SAFE-OP + error")
        assert f"0x{code:04x}" in text and ep.al_code_name(code) in text
        _note(f"{req['cmd']} slave={slave}, AL read "
              f"{'next' if read_first else 'last'}", bound, m)
        d = bench.drive(slave)
        assert d["al_state"] == "SAFE-OP" and d["al_error"] and d["al_code"] == code
        assert d["output"] == 0.0            # the drive out of OP zeroed its own output
        # a slave out of OP cannot be walked back in-band: the reset does not clear the fault
        back, _ = bench.reset_walk(20)
        assert back is None and bench.faulted()
        assert bench.loop.ecat_stats()["fault_kind"] == _rt.ECAT_NOT_OP
        bench.run(2)
        for i in range(n):
            if i != slave:                   # the slaves still in OP get the loop's zero
                assert bench.drive(i)["command_uv"] == 0
    finally:
        bench.attach()           # only a new set-up brings the slave back to OP


# ---- the drive: overcurrent, and its fault reset -----------------------------------------------


def _walk_seen(bench: Bench, slave: int, periods: int):
    """The loop's reset requested, then ``periods`` periods one at a time: the drive's CiA 402
    states as the emulator had it after each (repeats dropped), the periods until the loop's
    fault cleared (None: it did not), and the controlwords the drive got."""
    states: list[str] = []
    cws: list[int] = []

    def look(_i):
        d = bench.drive(slave)
        if not states or states[-1] != d["cia402_name"]:
            states.append(d["cia402_name"])
        if not cws or cws[-1] != d["controlword"]:
            cws.append(d["controlword"])

    bench.loop.command(reset=True)
    rows, _ = bench.step(periods, look)
    clear = np.nonzero(rows[:, bench.fault_col] == 0)[0]
    return states, (int(clear[0]) + 1 if clear.size else None), cws


def test_overcurrent_is_a_drive_fault_and_the_loop_reset_walks_it_back_in_band(bench):
    bench.ready()
    slave = 1
    resets = bench.drive(slave)["fault_resets"]
    m = bench.measure({"cmd": "overcurrent", "slave": slave}, 5)
    text = _expect(m, _rt.ECAT_DRIVE_FAULT, 1)
    assert m.cause["fault_slave"] == slave + 1
    assert m.cause["fault_code"] == 0x2310 | 0x0008 << 16, hex(m.cause["fault_code"])
    assert "error code 0x2310" in text and ep.EMCY_NAMES[0x2310] in text
    _note(f"overcurrent slave={slave}", 1, m)
    d = bench.drive(slave)
    assert d["cia402_name"] == "fault" and d["error_code"] == 0x2310 and d["output"] == 0.0
    bench.wire_zero()
    sent = bench.loop.ecat_stats()["fault_resets_sent"]
    states, cleared, cws = _walk_seen(bench, slave, 12)
    # the CiA 402 fault reset, in-band, each state confirmed before the next controlword
    assert states == ["fault", "switch on disabled", "ready to switch on", "switched on",
                      "operation enabled"], states
    # the drive takes a frame's controlword at the next cycle, so the statusword after the
    # edge still says fault: the walk's 0x00 then (bit 7 low again, for a next edge)
    assert cws == [ep.CW_ENABLE_OPERATION, ep.CW_FAULT_RESET, ep.CW_DISABLE_VOLTAGE,
                   ep.CW_SHUTDOWN, ep.CW_SWITCH_ON, ep.CW_ENABLE_OPERATION], \
        [hex(c) for c in cws]
    # each of the walk's 4 steps takes 2 periods: the drive takes a frame's controlword at the
    # next cycle, and its statusword comes back in the frame after; then 1 period reads
    # operation enabled and clears
    assert cleared is not None and cleared <= 9, cleared
    WALKS.append((f"loop reset after overcurrent slave={slave}", cleared))
    stats = bench.loop.ecat_stats()
    assert stats["fault_kind"] == 0 and stats["fault_resets_sent"] == sent + 1
    assert bench.drive(slave)["fault_resets"] == resets + 1
    # commanded again once the coupling has engaged
    rows = bench.run(800)
    assert (rows[:, bench.fault_col] == 0).all() and (rows[-1, bench.cmd_cols] != 0).all()
    assert bench.drive(slave)["command_uv"] != 0


def test_persisting_overcurrent_refuses_the_reset_until_the_emulator_recovers(bench):
    bench.ready()
    slave = 0
    refused = bench.drive(slave)["fault_resets_refused"]
    m = bench.measure({"cmd": "overcurrent", "slave": slave, "persist": True}, 5)
    _expect(m, _rt.ECAT_DRIVE_FAULT, 1)
    assert m.cause["fault_slave"] == slave + 1
    _note(f"overcurrent slave={slave} persist", 1, m)
    # the walk sends its rising edges for the whole reset window; each is refused
    back, rows = bench.reset_walk()
    assert back is None and bench.faulted()
    assert (rows[:, bench.cmd_cols] == 0).all()
    d = bench.drive(slave)
    assert d["cia402_name"] == "fault" and d["fault_resets_refused"] > refused, d
    # the cause gone: the drive stays in fault until a new reset edge
    bench.inject({"cmd": "recover"})
    rows = bench.run(50)
    assert (rows[:, bench.fault_col] != 0).all() and bench.drive(slave)["cia402_name"] == "fault"
    states, cleared, _ = _walk_seen(bench, slave, 12)
    assert cleared is not None, bench.loop.ecat_stats()
    assert states[0] == "fault" and states[-1] == "operation enabled", states
    WALKS.append((f"loop reset after emulator recover, persisting overcurrent slave={slave}",
                  cleared))
    for i in range(bench.emu.n):
        assert bench.drive(i)["cia402_name"] == "operation enabled"


# ---- reset: a fresh plant, its drives powered up ----------------------------------------------


def test_reset_powers_the_drives_up_disabled_which_faults_and_the_reset_walks_back(bench):
    bench.ready()
    m = bench.measure({"cmd": "reset"}, 5)
    text = _expect(m, _rt.ECAT_NOT_ENABLED, 1)
    assert m.cause["fault_slave"] == 1       # the first drive the loop checks
    assert m.cause["fault_code"] == 0x0040 and "switch on disabled" in text, text
    _note("reset", 1, m)
    bench.wire_zero()
    bench.run(50)
    states, cleared, _ = _walk_seen(bench, 0, 10)
    assert states == ["switch on disabled", "ready to switch on", "switched on",
                      "operation enabled"], states
    assert cleared is not None, bench.loop.ecat_stats()
    WALKS.append(("loop reset after the emulator's reset", cleared))


# ---- the wire path: the control socket of `bilateral hil --bus ethercat` -----------------------


@pytest.mark.slow
def test_injections_through_the_control_socket_of_a_hil_subprocess(veth, tmp_path):
    from cli_runner import PY

    from bilateral.rt.control_client import request

    ours, theirs = veth
    cfg = _cfg(ours)
    path = str(tmp_path / "ecat.sock")
    proc = subprocess.Popen([*PY, "hil", RIG, "--bus", "ethercat", "--interface", theirs,
                             "--lockstep", "--control", path],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    loop = drives = None
    try:
        # the emulator says so once its socket is open: a scan before that finds nobody
        ready = threading.Thread(target=proc.stderr.readline, daemon=True)
        ready.start()
        ready.join(60)
        deadline = time.monotonic() + 20
        while not os.path.exists(path):
            assert proc.poll() is None and time.monotonic() < deadline, "no control socket"
            time.sleep(0.05)

        def ask(req):
            return request(path, req, timeout=5)

        loop = _rt.Loop(model.loop_spec(cfg))
        drives = bus.driver(cfg).attach(cfg, loop, lockstep=True)
        fcol, cols = record.index("fault"), _command_cols(cfg)
        out = np.zeros((CLEAN_PERIODS, loop.stride))
        loop.run(out, CLEAN_PERIODS)
        assert (out[:, fcol] == 0).all() and (out[-1, cols] != 0).all()
        assert not ask({"cmd": "frobnicate"})["ok"]
        assert not ask({"cmd": "overcurrent", "slave": 2 * cfg.joints})["ok"]

        def measure(req, periods):
            assert ask(req) == {"ok": True}, req
            rows, stats = [], []
            for _ in range(periods):
                row = np.zeros((1, loop.stride))
                loop.run(row, 1)
                rows.append(row[0])
                stats.append(loop.ecat_stats())
            rows = np.array(rows)
            hit = np.nonzero(rows[:, fcol])[0]
            assert hit.size, stats[-1]
            first = int(hit[0]) + 1
            assert (rows[first - 1:][:, cols] == 0).all()
            return first, stats[first - 1]

        first, cause = measure({"cmd": "overcurrent", "slave": 1, "persist": True}, 5)
        assert first == 1 and cause["fault_kind"] == _rt.ECAT_DRIVE_FAULT
        assert cause["fault_slave"] == 2 and "0x2310" in faults.describe_driver(cause)
        TABLE.append(("overcurrent slave=1 persist (control socket)", "1", str(first),
                      faults.describe_driver(cause)))
        state = ask({"cmd": "state"})
        assert state["ok"] and state["slaves"][1]["cia402_name"] == "fault"
        # refused while the cause persists, accepted after the socket's recover
        loop.command(reset=True)
        out = np.zeros((model.loop_spec(cfg)["reset_periods"] + 5, loop.stride))
        loop.run(out, len(out))
        assert loop.status()["fault"]
        assert ask({"cmd": "state"})["slaves"][1]["fault_resets_refused"] > 0
        assert ask({"cmd": "recover"}) == {"ok": True}
        loop.command(reset=True)
        out = np.zeros((12, loop.stride))
        loop.run(out, 12)
        assert not loop.status()["fault"], loop.ecat_stats()
        slaves = ask({"cmd": "state"})["slaves"]
        assert [s["cia402_name"] for s in slaves] == ["operation enabled"] * 2 * cfg.joints
        counters = ask({"cmd": "counters"})["counters"]
        assert counters["cyclic"] >= CLEAN_PERIODS and counters["emcy_sent"] >= 2
    finally:
        if drives is not None:
            drives.release()
            drives.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
        err = proc.stderr.read() if proc.stderr else ""
    assert proc.returncode == 0, err
