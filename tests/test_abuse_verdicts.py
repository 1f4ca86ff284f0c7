"""Issue 10, verdicts and inspect: each test reproduces a defect found by trying the tools as a
new user would, and checks the numbers against the rows read back (numpy) or a second
construction (the linear analysis, a longer run of the same loop).

- a stable run cut short was called UNSTABLE;
- a free slave held at the 1 uV command rounding was called UNSTABLE;
- a loop that is stable but decays slowly was called UNSTABLE after 30 s;
- the run's own summary left out the faults that were cleared;
- `inspect hil.mcap --against sim.mcap` always exited 1 (the bus trace has no plant truth);
- `inspect --recover` exited 1 after a successful recovery.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from cli_runner import PY, run_cli

from bilateral import _rt, config, record, sim
from bilateral.analysis import stability
from bilateral.inspect import summary
from bilateral.rt import faults
from bilateral.trace import TraceWriter, read_trace

RIG = str(Path(__file__).resolve().parent.parent / "hil" / "rig.yaml")
TRUTH = ("q", "v", "f_ext", "f_star")


def window_rms(rows, cfg, t0=0.0):
    """Velocity RMS (both sides' truth) over consecutive 0.5 s windows from t0."""
    t = rows[:, record.index("t")]
    v2 = sum(rows[:, record.index("v", s)] ** 2 for s in record.SIDES)
    n = round(summary.WINDOW_S / cfg.period)
    v2 = v2[t >= t0 - 1e-12]
    m = len(v2) // n
    return np.sqrt(v2[: m * n].reshape(m, n).mean(axis=1))


def summarise(cfg, rows):
    acc = summary.for_config(cfg)
    acc.update(rows)
    return acc.result()


# ------------------------------------------------------------------------ a run cut short


@pytest.mark.slow
def test_a_stable_run_cut_short_is_inconclusive_and_says_how_long_it_needs(tmp_path):
    cut = tmp_path / "cut.mcap"
    p = run_cli("simulate", "paper-experiment", "--periods", "5600", "--out", cut, "-q",
                check_rc=0)
    assert "verdict   INCONCLUSIVE: the run is too short to judge" in p.stdout
    tr = read_trace(cut)
    s = tr.summary
    assert s["verdict"] == "inconclusive"
    need = s["verdict_detail"]["periods_needed"]

    # what the rows say, independently: the operator's force last changed at 15 s, and the
    # motion since is dying out (each later second slower) but not yet below 5% of its peak
    cfg = config.load("paper-experiment")
    rows = tr.rows
    fstar = rows[:, record.index("f_star", "master")]
    t = rows[:, record.index("t")]
    t_quiet = t[np.flatnonzero(np.diff(fstar) != 0)[-1] + 1]
    assert t_quiet == pytest.approx(15.0, abs=cfg.period)
    peak = window_rms(rows, cfg).max()
    quiet = window_rms(rows, cfg, t_quiet)
    assert len(quiet) >= 3
    assert np.all(np.diff(quiet) < 0)
    assert quiet[-1] > summary.SETTLE_FRACTION * peak

    # the claim "a run of `need` periods with the force constant from 15 s settles", checked
    # by running exactly that: the same loop with the profile held at 0 after 15 s
    held = ["operator.force.points=[[0,0],[2,0],[3,2.2],[6,2.2],[7,0],[11,0],[11.5,3],"
            "[14,3],[15,0]]"]
    cfg_held = config.load("paper-experiment", held)
    r = summarise(cfg_held, sim.run(cfg_held, "c", n_periods=need))
    assert r["verdict"] == "stable", r["reason"]
    # ... and it is no loose bound: a run a few windows shorter still cannot show it
    r = summarise(cfg_held, sim.run(cfg_held, "c", n_periods=need - 2 * int(0.5 / cfg.period)))
    assert r["verdict"] == "inconclusive", r["reason"]

    # the whole preset stays STABLE
    full = tmp_path / "full.mcap"
    p = run_cli("simulate", "paper-experiment", "--out", full, "-q", check_rc=0)
    assert "verdict   STABLE" in p.stdout and read_trace(full).summary["verdict"] == "stable"
    # and inspect says the same of both traces
    assert json.loads(run_cli("inspect", cut, "--json", check_rc=0).stdout)["verdict"][
        "verdict"] == "inconclusive"
    assert json.loads(run_cli("inspect", full, "--json", check_rc=0).stdout)["verdict"][
        "verdict"] == "stable"


def test_a_slow_but_stable_loop_is_inconclusive_until_its_time_constant_has_passed():
    # operator released, slave free, CANopen timing at 2 ms: 3.5% inside T_max, so the
    # released-free mode decays with a 69 s time constant
    sets = ["operator.force={type: none}", "environment.wall=null", "sensors.encoder=null",
            "sensors.force=null", "operator.release=0", "period=0.002",
            "controller.actuation=next_sample", "plant.slave.q0=0.05"]
    cfg = config.load("paper-experiment", sets)
    assert stability.gate(cfg).ok
    rows = sim.run(cfg, "c")
    r = summarise(cfg, rows)
    assert r["verdict"] == "inconclusive", r["reason"]
    d = r["verdict_detail"]
    assert d["mode"] == "released-free"
    # the time constant the verdict quotes is the one the motion shows: the slope of the
    # log velocity RMS over the run, fitted with numpy
    w = window_rms(rows, cfg, 1.0)
    slope = np.polyfit(np.arange(len(w)) * summary.WINDOW_S, np.log(w), 1)[0]
    assert d["time_constant"] == pytest.approx(-1 / slope, rel=0.1)
    assert d["periods_needed"] * cfg.period >= summary.SETTLE_TAUS * d["time_constant"]
    # the run length it asks for is the right one to within a quarter: shorter, still not
    # settled; longer, settled
    for factor, want in ((0.8, "inconclusive"), (1.25, "stable")):
        long = config.with_overrides(cfg, [f"duration={factor * d['periods_needed'] * cfg.period}"])
        acc = summary.for_config(long)
        for b in sim.batches(long, "c", long.n_periods):
            acc.update(b)
        r = acc.result()
        assert r["verdict"] == want, (factor, r["reason"])


# --------------------------------------------------------------- the quantisation floor


def test_a_free_slave_held_at_the_command_rounding_is_stable_not_unstable(tmp_path):
    # the operator's hand off, the slave 5 um off the master, ideal sensors: the error decays
    # to a few millionths of the offset, and then the wire's 1 uV command steps hold it there
    sets = ["operator.force={type: none}", "environment.wall=null", "sensors.encoder=null",
            "sensors.force=null", "operator.release=0", "plant.slave.q0=5e-6"]
    out = tmp_path / "free.mcap"
    p = run_cli("simulate", "paper-experiment", *[a for x in sets for a in ("--set", x)],
                "--out", out, "-q", check_rc=0)
    assert "verdict   STABLE" in p.stdout, p.stdout
    tr = read_trace(out)
    assert tr.summary["verdict"] == "stable"
    cfg = config.load("paper-experiment", sets)
    rows = tr.rows
    e = rows[:, record.index("q", "master")] - rows[:, record.index("q", "slave")]
    assert np.abs(e).min() < 1e-5 * 5e-6
    # held at the rounding: over the last 10 s every command is under one 1 uV step, so the
    # wire sends 0 or +-1 uV
    tail = rows[-int(10 / cfg.period):]
    for side in record.SIDES:
        assert np.abs(tail[:, record.index("tau", side)]).max() < 1e-6
    # the defect, from the rows: what is left moves at more than 5% of the run's peak (the
    # old settle test's threshold), so that test called it unstable ...
    w = window_rms(rows, cfg)
    final = w[-round(0.1 * len(w)):].max()
    assert final > summary.SETTLE_FRACTION * w.max()
    # ... but it is below what half a command step held on each plant sustains: 0.5 uV over
    # the damping b = 1 / 19.34 V s/rad of the preset's M(s) = 19.34 / (1.217 s + 1)
    floor = 0.5e-6 * 19.34 * 2
    assert final < floor
    assert tr.summary["verdict_detail"]["floor_sources"]["command"] == pytest.approx(
        floor, rel=1e-3)

    # the floor hides no real growth: with CANopen's next-sample actuation this loop is
    # unstable at 3 ms in the released-free mode (the linear analysis), and is called so
    bad = config.load("paper-experiment", sets[:-1] + ["controller.actuation=next_sample",
                                                       "plant.slave.q0=0.05"])
    assert stability.spectral_radius(stability.LinearLoop.from_config(bad), bad.period,
                                     "released-free") > 1
    r = summarise(bad, sim.run(bad, "c"))
    assert r["verdict"] == "unstable" and "grows" in r["reason"], r["reason"]


# ----------------------------------------------------------------- faults in the summary


@pytest.mark.realtime
@pytest.mark.slow
def test_the_run_summary_lists_every_fault_onset_and_when_it_cleared(tmp_path):
    from bilateral.rt.supervisor import RunOptions, Supervisor

    cfg = config.load("paper-experiment", ["rt.lock_memory=false"])
    out = tmp_path / "rt.mcap"
    replies = []

    def hook(s):
        time.sleep(0.3)
        s.estop(True)
        time.sleep(0.2)
        s.estop(False)
        replies.append(s.reset())

    opts = RunOptions(out=out, duration=1.5, status=False,
                      socket_path=str(tmp_path / "c.sock"), on_running=hook)
    sup = Supervisor(cfg, opts, log=lambda m: None)
    sup.run()
    assert replies and replies[0]["cleared"], replies
    tr = read_trace(out)
    stored = tr.summary["faults"]
    # independently, from the fault word in the rows: onsets where a bit appears, cleared at
    # the first zero word after
    word = tr.column("fault").astype(np.int64)
    k, t = tr.column("k"), tr.column("t")
    prev = np.concatenate([[0], word[:-1]])
    onsets = np.flatnonzero((word & ~prev) != 0)
    assert len(onsets) >= 1
    assert [f["k"] for f in stored] == [int(k[i]) for i in onsets]
    for f, i in zip(stored, onsets, strict=True):
        assert f["word"] == word[i] and f["names"] == faults.describe(int(word[i]))
        assert f["t"] == t[i]
        zero = np.flatnonzero(word[i:] == 0)
        assert f["cleared_k"] == int(k[i + zero[0]]) and f["cleared_t"] == t[i + zero[0]]
    assert stored[0]["word"] & _rt.FAULT_ESTOP
    assert word[-1] == 0         # cleared: the loop ended without a fault, and still it is listed
    # the same list as inspect recomputes from the samples
    from bilateral.inspect import report as insp

    r, _, _ = insp.inspect_trace(out)
    assert r["faults"] == stored


# ------------------------------------------------------------------------- --against


class Emulator:
    """`bilateral hil` (lock-step) in its own process; stopped by its pid."""

    def __init__(self, tmp_path, channel):
        self.control = str(tmp_path / f"emu-{uuid.uuid4().hex[:6]}.sock")
        self.p = subprocess.Popen([*PY, "hil", RIG, "--interface", "bilateral", "--channel",
                                   channel, "--lockstep", "--control", self.control],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 20
        while not os.path.exists(self.control):
            if self.p.poll() is not None or time.monotonic() > deadline:
                self.close()
                raise RuntimeError(f"emulator did not start: {self.p.stderr.read()}")
            time.sleep(0.05)

    def close(self):
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGINT)
            try:
                self.p.wait(10)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(10)


@pytest.fixture(scope="module")
def hil_pair(tmp_path_factory):
    """The README's pair: the C loop over the virtual bus against `bilateral hil`, lock-step,
    and the same config with the in-process sim driver."""
    d = tmp_path_factory.mktemp("hil")
    channel = f"v{uuid.uuid4().hex[:8]}"
    emu = Emulator(d, channel)
    try:
        run_cli("simulate", RIG, "--set", "can.interface=bilateral", "--set",
                f"can.channel={channel}", "--set", "duration=2", "--out", d / "hil.mcap", "-q",
                check_rc=0)
    finally:
        emu.close()
    run_cli("simulate", RIG, "--set", "driver=sim", "--set", "duration=2", "--out",
            d / "sim.mcap", "-q", check_rc=0)
    return d / "hil.mcap", d / "sim.mcap"


@pytest.mark.bus
@pytest.mark.slow
def test_against_a_hil_trace_compares_what_both_recorded(hil_pair, tmp_path):
    hil, simp = hil_pair
    a, b = read_trace(hil).rows, read_trace(simp).rows
    names = record.column_names(1)
    truth = [i for i, n in enumerate(names) if n.split(".")[-1].split("[")[0] in TRUTH]
    rest = [i for i in range(len(names)) if i not in truth]
    # the rows themselves: the bus trace has no truth, and every other field is bit-identical
    assert a.shape == b.shape and len(a) == 2000
    assert np.isnan(a[:, truth]).all() and np.isfinite(b[:, truth]).all()
    assert np.array_equal(a[:, rest].view(np.uint64), b[:, rest].view(np.uint64))

    p = run_cli("inspect", hil, "--against", simp, "--json", check_rc=0)
    cmp = json.loads(p.stdout)["comparison"]
    assert cmp["same"] is True and cmp["periods_matched"] == 2000
    assert sorted(x["field"] for x in cmp["left_out"]) == sorted(names[i] for i in truth)
    assert all(str(hil) in x["why"] for x in cmp["left_out"])
    assert cmp["fields_compared"] == len(rest)
    assert not any(f["periods_differ"] for f in cmp["fields"])
    text = run_cli("inspect", hil, "--against", simp, check_rc=0).stdout
    assert "left out (8 columns): q, v, f_ext, f_star" in text
    run_cli("inspect", hil, "--against", simp, "--fields", "measured", check_rc=0)
    run_cli("inspect", hil, "--against", simp, "--fields", "q_meas,slave.command[0]",
            check_rc=0)
    # every field: the truth differs everywhere, as before
    p = run_cli("inspect", hil, "--against", simp, "--fields", "all", "--json", check_rc=1)
    differ = {f["field"] for f in json.loads(p.stdout)["comparison"]["fields"]
              if f["periods_differ"]}
    assert differ == {names[i] for i in truth}

    # a real difference in a measured field still fails, with its place
    tr = read_trace(hil)
    rows = tr.rows.copy()
    rows[777, record.index("q_meas", "slave")] += 2 * math.pi / 4096   # one encoder count
    changed = tmp_path / "changed.mcap"
    with TraceWriter(changed, n_joints=1, config_name=tr.config_name,
                     config_hash=tr.config_hash, config_yaml=tr.config_yaml) as w:
        w.write(rows)
    p = run_cli("inspect", changed, "--against", simp, "--json", check_rc=1)
    (f,) = [f for f in json.loads(p.stdout)["comparison"]["fields"] if f["periods_differ"]]
    assert f["field"] == "slave.q_meas[0]" and f["k"] == 777 and f["periods_differ"] == 1
    # a measured field that is NaN throughout one trace is news, not a field to leave out
    rows = tr.rows.copy()
    rows[:, record.index("f_meas", "slave")] = np.nan
    dead = tmp_path / "dead.mcap"
    with TraceWriter(dead, n_joints=1, config_name=tr.config_name,
                     config_hash=tr.config_hash, config_yaml=tr.config_yaml) as w:
        w.write(rows)
    p = run_cli("inspect", dead, "--against", simp, "--json", check_rc=1)
    differ = [f["field"] for f in json.loads(p.stdout)["comparison"]["fields"]
              if f["periods_differ"]]
    assert differ == ["slave.f_meas[0]"]


@pytest.mark.parametrize("args, needle", [
    (("--fields", "q_mass"), "--fields:1: fields: unknown field 'q_mass'"),
    (("--fields", ","), "--fields:1: fields: no field named"),
    (("--fields", "slave.q[3]"), "unknown field 'slave.q[3]'"),
])
@pytest.mark.bus
@pytest.mark.slow
def test_bad_fields_are_one_line_exit_2(hil_pair, args, needle):
    hil, simp = hil_pair
    p = run_cli("inspect", hil, "--against", simp, *args, check_rc=2)
    assert needle in p.stderr and len(p.stderr.strip().splitlines()) == 1 and p.stdout == ""
    p = run_cli("inspect", hil, "--fields", "all", check_rc=2)
    assert "--fields:1: fields: only with --against" in p.stderr


# ------------------------------------------------------------------------- --recover


@pytest.mark.slow
def test_recover_exits_0_when_the_recovered_trace_checks_clean_and_1_when_it_fails(tmp_path):
    src = tmp_path / "pe.mcap"
    run_cli("simulate", "paper-simulation", "--periods", "3000", "--out", src, "-q",
            check_rc=0)
    data = src.read_bytes()
    cut = tmp_path / "crashed.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])           # the end lost, as in a crash
    run_cli("inspect", cut, "--check", check_rc=1)        # --check alone: damage is exit 1
    fixed = tmp_path / "fixed.mcap"
    p = run_cli("inspect", cut, "--recover", fixed, "--json", check_rc=0)
    doc = json.loads(p.stdout)
    assert doc["check"]["damaged"] is True                # the damage is still reported
    assert doc["recovery"] == {"out": str(fixed), "written": True, "error": None}
    text = run_cli("inspect", cut, "--recover", tmp_path / "fixed2.mcap", check_rc=0).stdout
    assert "DAMAGED" in text and "checks clean" in text
    run_cli("inspect", fixed, "--check", check_rc=0)
    got, want = read_trace(fixed).rows, read_trace(src).rows
    assert len(got) and np.array_equal(got.view(np.uint64), want[: len(got)].view(np.uint64))

    # nothing to recover (killed before its first chunk): exit 1, no output, nothing staged
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(data[:3000])
    out = tmp_path / "none.mcap"
    p = run_cli("inspect", empty, "--recover", out, "--json", check_rc=1)
    doc = json.loads(p.stdout)
    assert doc["recovery"]["written"] is False and doc["recovery"]["error"]
    assert not out.exists()
    assert not [x for x in tmp_path.iterdir() if x.name.startswith(".")]
