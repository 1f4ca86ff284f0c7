"""`bilateral inspect`: the summary against numbers computed directly from the samples, the
unstable verdict, plots, CSV, --against and --json against the schema in the repo."""

from __future__ import annotations

import io
import json
import math
import struct
import subprocess
from importlib import resources
from pathlib import Path

import jsonschema
import numpy as np
import pytest
import yaml
from cli_runner import PY, run_cli
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk

from bilateral import config, record
from bilateral.inspect import accumulators, plots
from bilateral.inspect import report as insp
from bilateral.trace import TraceWriter, read_trace


def simulated(tmp_path_factory, name, preset, *args):
    path = tmp_path_factory.mktemp("inspect") / f"{name}.mcap"
    run_cli("simulate", preset, *args, "--out", path, "-q", check_rc=0)
    return path


def rewrite(path, rows, tr, config_yaml=None, metadata=None):
    """``rows`` written as a trace with ``tr``'s config (or ``config_yaml``)."""
    with TraceWriter(path, n_joints=tr.n_joints, config_name=tr.config_name,
                     config_hash=tr.config_hash,
                     config_yaml=tr.config_yaml if config_yaml is None else config_yaml,
                     metadata=metadata) as w:
        w.write(rows)
    return path


@pytest.fixture(scope="module")
def sim_trace(tmp_path_factory):
    """The paper-simulation preset, simulated whole (30 s, a wall contact, delays of 1)."""
    return simulated(tmp_path_factory, "ps", "paper-simulation")


@pytest.fixture(scope="module")
def unstable_trace(tmp_path_factory):
    return simulated(tmp_path_factory, "unstable", "paper-simulation", "--set", "period=0.04",
                     "--allow-unstable")


@pytest.fixture(scope="module")
def experiment_trace(tmp_path_factory):
    return simulated(tmp_path_factory, "pe", "paper-experiment")


def schema():
    text = resources.files("bilateral").joinpath("schemas/inspect.schema.json").read_text()
    s = json.loads(text)
    jsonschema.Draft202012Validator.check_schema(s)
    return s


def delayed(x, d):
    """x[k - d], the history primed with x[0] as the loop primes its delay lines."""
    return np.concatenate([np.full(d, x[0]), x[: len(x) - d]]) if d else x


def rms_max(e):
    i = int(np.argmax(np.abs(e)))
    return math.sqrt(np.mean(e * e)), abs(e[i]), i


# ------------------------------------------------------------------- summary from the samples


@pytest.mark.slow
def test_summary_matches_values_computed_from_the_samples(sim_trace):
    tr = read_trace(sim_trace)
    cfg = config.load("paper-simulation")
    r, _, _ = insp.inspect_trace(sim_trace)
    col = tr.column
    t, k = col("t"), col("k")
    T = cfg.period
    a, d1, d2 = cfg.controller.alpha, cfg.controller.delay.forward, cfg.controller.delay.backward
    assert (d1, d2) == (1, 1)  # the preset's delays: the shifts below are really exercised

    run = r["run"]
    assert run["periods"] == len(tr.rows) == cfg.n_periods
    assert run["duration"] == pytest.approx(cfg.duration)
    assert run["period"] == T and run["period_measured"] == pytest.approx(T, rel=1e-12)
    assert (run["first_k"], run["last_k"]) == (0, cfg.n_periods - 1)
    assert run["config_name"] == "paper-simulation" and run["config_hash"] == cfg.hash()
    assert run["driver"] == "sim" and run["mode"] == "lock-step"
    assert run["signals"].startswith("plant truth")

    qm, qs = col("q", "master"), col("q", "slave")
    fh, fe = col("f_ext", "master"), col("f_ext", "slave")
    tp = r["transparency"]
    for got, e in ((tp["position_slave"][0], a * delayed(qm, d1) - qs),
                   (tp["position_master"][0], qm - delayed(qs, d2) / a),
                   (tp["force"][0], fh + delayed(fe, d2) / a)):
        rms, mx, i = rms_max(e)
        assert got["rms"] == pytest.approx(rms, rel=1e-12)
        assert got["max"] == pytest.approx(mx, rel=1e-12)
        assert got["max_k"] == int(k[i]) and got["max_t"] == t[i]
    # the slave-side error is what the run's own summary computed while simulating
    assert tp["position_slave"][0]["rms"] == pytest.approx(tr.summary["tracking_error_rms"],
                                                           rel=1e-12)

    # contacts: entries into the wall, re-entries within REBOUND_S folded into one impact
    wall = cfg.environment.wall.position
    inside = qs > wall
    entries = np.flatnonzero(inside & ~np.concatenate([[False], inside[:-1]]))
    exits = np.flatnonzero(~inside & np.concatenate([[False], inside[:-1]]))
    groups = []
    for i in entries:
        prev_exit = exits[exits < i]
        if groups and len(prev_exit) and t[i] - t[prev_exit[-1]] <= accumulators.REBOUND_S:
            groups[-1].append(i)
        else:
            groups.append([i])
    c = r["contacts"][0]
    assert len(c["impacts"]) == len(groups) >= 1
    assert c["contacts"] == len(entries)
    assert c["time_in_contact"] == pytest.approx(inside.sum() * T)
    vs = col("v", "slave")
    for g, imp in zip(groups, c["impacts"], strict=True):
        end = exits[exits > g[-1]]
        stop = end[0] if len(end) else len(t)
        assert imp["t"] == t[g[0]]
        assert imp["speed"] == pytest.approx(abs(vs[g[0] - 1]))
        assert imp["peak_force"] == pytest.approx(np.abs(fe[g[0]:stop][inside[g[0]:stop]]).max())
    assert c["peak_force"] == pytest.approx(np.abs(fe[inside]).max())

    # energy: the held command's exact work, and the external forces' by the trapezoid rule
    en = r["energy"]
    e_ctrl = sum(float(np.sum(col("applied", s)[:-1] * np.diff(col("q", s))))
                 for s in record.SIDES)
    cum = np.cumsum(sum(col("applied", s)[:-1] * np.diff(col("q", s)) for s in record.SIDES))
    assert en["controller_net"] == pytest.approx(e_ctrl, rel=1e-9)
    assert en["controller_peak"] == pytest.approx(max(0.0, cum.max()), abs=1e-12)
    e_op = float(np.sum(0.5 * (fh[1:] + fh[:-1]) * np.diff(qm)))
    assert en["operator"] == pytest.approx(e_op, rel=1e-9)

    # ... and a physical check of the whole: the work done on the plants equals the kinetic
    # energy gained plus what their damping dissipated (b v^2, integrated from the samples)
    m, b = 0.5, 1.0  # M(s) = 2/(s + 2), DESIGN.md
    assert cfg.plant.master.mass == pytest.approx(m)
    assert cfg.plant.master.damping == pytest.approx(b)
    ke = sum(0.5 * m * (col("v", s)[-1] ** 2 - col("v", s)[0] ** 2) for s in record.SIDES)
    diss = sum(float(np.trapezoid(b * col("v", s) ** 2, t)) for s in record.SIDES)
    work = en["controller_net"] + en["operator"] + en["environment"]
    assert work == pytest.approx(ke + diss, rel=0.02)

    assert r["verdict"]["verdict"] == "stable" == tr.summary["verdict"]
    assert r["faults"] == [] and r["timing"]["periods_absent"] == 0
    assert [e["message"] for e in r["events"]] == [e["message"] for e in tr.events]


def test_streamed_in_small_batches_gives_the_same_summary(sim_trace, monkeypatch):
    whole, _, _ = insp.inspect_trace(sim_trace)
    monkeypatch.setattr(insp, "BATCH_ROWS", 7)
    small, _, _ = insp.inspect_trace(sim_trace)

    def close(x, y, path=""):
        if isinstance(x, dict):
            assert x.keys() == y.keys(), path
            for key in x:
                close(x[key], y[key], f"{path}.{key}")
        elif isinstance(x, list):
            assert len(x) == len(y), path
            for i, (u, v) in enumerate(zip(x, y, strict=True)):
                close(u, v, f"{path}[{i}]")
        elif isinstance(x, float):
            assert x == pytest.approx(y, rel=1e-9, abs=1e-12), path
        else:
            assert x == y, path

    close(whole, small)


@pytest.mark.slow
def test_unstable_run_is_reported_unstable(unstable_trace):
    p = run_cli("inspect", unstable_trace, "--json", check_rc=0)
    r = json.loads(p.stdout)
    assert r["verdict"]["verdict"] == "unstable"
    # a diverging loop is one that keeps injecting energy
    assert r["energy"]["controller_final_tenth"] > 0
    assert r["energy"]["controller_net"] > 1e3 * abs(r["energy"]["environment"]) > 0
    text = run_cli("inspect", unstable_trace, check_rc=0).stdout
    assert "verdict   UNSTABLE" in text


# --------------------------------------------------------------------------- a real-time trace


def rt_like_trace(path, sim_path, seed=3):
    """The simulated rows dressed as a real-time run: known wake latencies, a skipped
    deadline, two periods lost to the ring, and an e-stop fault that zeroes the command."""
    tr = read_trace(sim_path)
    rows = tr.rows.copy()
    n = len(rows)
    T = 0.006
    rng = np.random.default_rng(seed)
    lat = np.rint(rng.lognormal(np.log(25e3), 0.6, n))
    lat[[100, 2000, 3000]] = [650e3, 1.2e6, 30e6]   # late ones, beyond the histogram too
    rows[:, record.index("wake_latency_ns")] = lat
    rows[:, record.index("compute_ns")] = np.rint(rng.uniform(500, 4000, n))
    t = rows[:, record.index("t")].copy()
    t[1500:] += 3 * T                           # three deadlines skipped before k = 1500
    rows[:, record.index("t")] = t
    fault_k = 4000
    rows[fault_k:, record.index("fault")] = 128      # e-stop
    for s in record.SIDES:
        rows[fault_k + 1:, record.index("command", s)] = 0.0
    keep = np.ones(n, bool)
    keep[[2500, 2501]] = False                  # lost in the ring
    with TraceWriter(path, n_joints=1, config_name=tr.config_name, config_hash=tr.config_hash,
                     config_yaml=tr.config_yaml,
                     metadata={"run": {"mode": "real-time", "driver": "sim"},
                               "startup": {"scheduler": "SCHED_FIFO priority 80"}}) as w:
        w.write(rows[keep])
        w.log(t[fault_k], "error", "fault 0x80: e-stop; safe state")
    return rows[keep], lat[keep]


def test_realtime_timing_faults_and_gaps_from_the_samples(tmp_path, sim_trace):
    _rows, lat = rt_like_trace(tmp_path / "rt.mcap", sim_trace)
    r, _, _ = insp.inspect_trace(tmp_path / "rt.mcap")
    tm = r["timing"]
    assert r["run"]["scheduler"] == "SCHED_FIFO priority 80"
    assert tm["clock"].startswith("monotonic")
    # percentiles at 1 us resolution: the inverted-CDF quantile, floored to whole us
    for key, p in (("p50", 50), ("p99", 99), ("p99_9", 99.9)):
        want = math.floor(np.quantile(lat, p / 100, method="inverted_cdf") / 1e3)
        assert tm["wake_latency_us"][key] == want, key
    assert tm["wake_latency_us"]["max"] == pytest.approx(30e3)
    assert tm["late_over_500us"] == int((lat > 500e3).sum()) == 3
    assert tm["periods_missed"] == 3
    assert tm["periods_absent"] == 2 and tm["gaps"] == [{"first_k": 2500, "periods": 2}]
    assert sum(tm["latency_histogram_us"].values()) == len(lat)
    (f,) = r["faults"]
    assert f["k"] == 4000 and f["word"] == 128 and "e-stop" in f["names"]
    assert f["periods_to_zero_command"] == 1 and f["cleared_t"] is None
    assert "fault" in r["verdict"]["loop"]
    jsonschema.validate(json.loads(json.dumps(r)), schema(),
                        cls=jsonschema.Draft202012Validator)


# ----------------------------------------------------------------------------- plots and CSV


def png_size(path):
    data = Path(path).read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


@pytest.mark.slow
def test_plots_are_pngs_of_the_expected_size(tmp_path, sim_trace):
    _rows, _ = rt_like_trace(tmp_path / "rt.mcap", sim_trace)
    out = tmp_path / "inspect.png"
    p = run_cli("inspect", tmp_path / "rt.mcap", "--plot", out, check_rc=0)
    assert png_size(out) == plots.figure_size_px(4)
    assert f"{plots.figure_size_px(4)[0]}x{plots.figure_size_px(4)[1]} px" in p.stdout
    import matplotlib.image as mpimg

    img = mpimg.imread(out)
    # something was drawn: many distinct colours, and the fault marker's purple among them
    flat = (img[:, :, :3] * 255).astype(np.uint8).reshape(-1, 3)
    assert len(np.unique(flat, axis=0)) > 50
    purple = np.array([148, 103, 189])  # tab:purple
    assert (np.abs(flat.astype(int) - purple).sum(axis=1) < 30).sum() > 100

    sim_png = tmp_path / "sim.png"
    run_cli("inspect", sim_trace, "--plot", sim_png, check_rc=0)
    assert png_size(sim_png) == plots.figure_size_px(3)   # lock-step: no latency panel
    sim_img = (mpimg.imread(sim_png)[:, :, :3] * 255).astype(np.uint8).reshape(-1, 3)
    assert (np.abs(sim_img.astype(int) - purple).sum(axis=1) < 30).sum() == 0  # no faults


def test_envelope_keeps_every_extreme():
    rng = np.random.default_rng(0)
    n = 100_003
    rows = np.zeros((n, record.stride(1)))
    rows[:, record.index("t")] = np.arange(n) * 1e-3
    q = rng.normal(size=n)
    q[77_777] = 50.0
    rows[:, record.index("q", "master")] = q
    env = plots.Envelope(1, cap=500)
    for i in range(0, n, 997):
        env.update(rows[i:i + 997])
    tq, yq = env.series()["q_m"]
    assert len(tq) <= 4 * 500 + 2
    assert yq.max() == 50.0 and yq.min() == q.min()
    assert tq[np.argmax(yq)] <= 77.777 < tq[np.argmax(yq)] + env.width * 1e-3 + 1e-9


@pytest.mark.slow
def test_csv_has_every_field_of_every_period_bit_for_bit(tmp_path, sim_trace):
    out = tmp_path / "t.csv"
    run_cli("inspect", sim_trace, "--csv", out, check_rc=0)
    with open(out) as f:
        header = f.readline().strip().split(",")
    assert header == record.column_names(1)
    data = np.loadtxt(out, delimiter=",", skiprows=1)
    rows = read_trace(sim_trace).rows
    assert data.shape == rows.shape
    assert np.array_equal(data.view(np.uint64), rows.view(np.uint64))


# ----------------------------------------------------------------------------------- against


@pytest.mark.slow
def test_against_finds_an_injected_difference_at_its_sample(tmp_path, sim_trace):
    tr = read_trace(sim_trace)
    rows = tr.rows.copy()
    k_bad = 1234
    rows[k_bad, record.index("command", "slave")] += 0.25
    other = rewrite(tmp_path / "changed.mcap", rows, tr)

    p = run_cli("inspect", sim_trace, "--against", other, "--json", check_rc=1)
    cmp = json.loads(p.stdout)["comparison"]
    assert cmp["periods_matched"] == len(rows) and not cmp["same"]
    (f,) = [f for f in cmp["fields"] if f["periods_differ"]]
    assert f["field"] == "slave.command[0]"
    assert f["k"] == f["first_k"] == k_bad and f["periods_differ"] == 1
    assert f["t"] == tr.rows[k_bad, record.index("t")]
    assert f["max_abs_diff"] == pytest.approx(0.25)
    assert f["b"] - f["a"] == pytest.approx(0.25)
    assert "slave.command[0]" in run_cli("inspect", sim_trace, "--against", other).stdout

    # within a tolerance above the change: the same
    run_cli("inspect", sim_trace, "--against", other, "--tolerance", "0.3", check_rc=0)
    # a trace against itself: equal everywhere, exit 0
    run_cli("inspect", sim_trace, "--against", sim_trace, check_rc=0)


@pytest.mark.slow
def test_against_matches_periods_by_index_not_position(tmp_path, sim_trace):
    from bilateral.trace import diff as trace_diff

    tr = read_trace(sim_trace)
    keep = np.ones(len(tr.rows), bool)
    keep[[10, 3000, 3001]] = False
    nan_rows = tr.rows.copy()
    nan_rows[:, record.index("q", "master")] = np.nan  # as hardware writes the truth
    for name, rows in (("dropped", tr.rows[keep]), ("nan", nan_rows)):
        rewrite(tmp_path / f"{name}.mcap", rows, tr)
    c = trace_diff.compare(sim_trace, tmp_path / "dropped.mcap")
    assert (c.matched, c.only_a, c.only_b) == (len(tr.rows) - 3, 3, 0)
    assert not c.differing and not c.same
    # every field compared: NaN against a number is an infinite difference
    c = trace_diff.compare(sim_trace, tmp_path / "nan.mcap", fields="all")
    (f,) = c.differing
    assert f.name == "master.q[0]" and f.max_abs == math.inf
    # rows where the first trace had exactly 0 also differ: every period
    assert f.n_differ == len(tr.rows) and f.first_k == 0
    c = trace_diff.compare(tmp_path / "nan.mcap", tmp_path / "nan.mcap")
    assert c.same
    # by default a truth field one trace does not have is left out, and said so
    c = trace_diff.compare(sim_trace, tmp_path / "nan.mcap")
    assert c.same and not c.differing
    assert [n for n, _ in c.left_out] == ["master.q[0]"] and "nan.mcap" in c.left_out[0][1]


# -------------------------------------------------------------------------------------- json


@pytest.mark.slow
def test_json_validates_against_the_schema_in_the_repo(sim_trace, unstable_trace):
    s = schema()
    v = jsonschema.Draft202012Validator(s)
    for args in ((sim_trace,), (unstable_trace, "--against", sim_trace),
                 (sim_trace, "--check")):
        p = run_cli("inspect", *args, "--json")
        assert p.returncode in (0, 1), p.stderr
        doc = json.loads(p.stdout)
        errors = list(v.iter_errors(doc))
        assert not errors, [e.message for e in errors[:3]]
    # the schema is not vacuous: a wrong verdict or a missing section is refused
    bad = dict(doc, verdict=dict(doc["verdict"], verdict="probably fine"))
    assert list(v.iter_errors(bad))
    assert list(v.iter_errors({k: x for k, x in doc.items() if k != "energy"}))


# --------------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("args, needle", [
    (("/no/such/trace.mcap",), "/no/such/trace.mcap:0: trace: no such file"),
    (("{tr}", "--plot", "/no/such/dir/x.png"), "--plot:1: plot: no such directory"),
    (("{tr}", "--against", "{cfg}"), "not an MCAP file"),
    (("{tr}", "--tolerance", "-1"), "tolerance: must be finite and >= 0"),
    (("{tr}", "--tolerance", "inf"), "tolerance: must be finite and >= 0"),
    (("{tr}", "--recover", "{tr}"), "it would be overwritten"),
    (("{tr}", "--csv", "{tr}"), "it would be overwritten"),
    (("{tr}", "--plot", "{tmp}/x.jpg"), "the figure is a PNG"),
    (("{tr}", "--plot", "{tmp}/x.png", "--joint", "3"), "the trace has 1 joint(s)"),
    (("{tr}", "--against", "{short}"), "the trace holds no complete period"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, sim_trace, args, needle):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump({"a": 1}))
    short = tmp_path / "short.mcap"
    short.write_bytes(Path(sim_trace).read_bytes()[:3000])   # header and schemas only
    before = Path(sim_trace).read_bytes()
    args = [a.format(tr=sim_trace, cfg=cfg, tmp=tmp_path, short=short) for a in args]
    p = run_cli("inspect", *args, check_rc=2)
    assert needle in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert p.stdout == ""
    assert Path(sim_trace).read_bytes() == before
    # nothing half-written: no output and no staging file left behind
    assert sorted(x.name for x in tmp_path.iterdir()) == ["c.yaml", "short.mcap"]


# --------------------------------------------------------------------- real real-time traces


@pytest.mark.realtime
@pytest.mark.slow
def test_realtime_run_with_an_estop_explained(tmp_path):
    import time

    from bilateral import _rt
    from bilateral.rt.supervisor import RunOptions, Supervisor

    cfg = config.load("paper-experiment", ["rt.lock_memory=false"])
    out = tmp_path / "rt.mcap"

    def hook(s):
        time.sleep(0.4)
        s.estop(True)

    opts = RunOptions(out=out, duration=1.0, status=False, socket_path=str(tmp_path / "c.sock"),
                      on_running=hook)
    sup = Supervisor(cfg, opts, log=lambda m: None)
    assert sup.run() == 1  # ended in fault
    r, _, _ = insp.inspect_trace(out)
    tr = read_trace(out)
    assert r["run"]["mode"] == "real-time" and r["run"]["complete"]
    assert r["run"]["scheduler"] == sup.startup["scheduler"]
    assert r["timing"]["ring_drops"] == 0 == r["timing"]["periods_absent"]
    assert r["timing"]["overruns"] == tr.summary["loop"]["overruns"]
    # the loop's own histogram (C, every period) and the trace's agree to the bin
    lat = r["timing"]["wake_latency_us"]
    assert abs(lat["p50"] - tr.summary["loop"]["latency_us_p50"]) <= 1
    assert lat["max"] == pytest.approx(tr.summary["loop"]["max_latency_ns"] / 1e3)
    (f,) = r["faults"]
    assert f["word"] & _rt.FAULT_ESTOP and "e-stop" in f["names"]
    assert f["periods_to_zero_command"] == 0      # the same period: the loop's promise
    fault = tr.column("fault")
    assert f["k"] == int(tr.column("k")[np.argmax(fault != 0)])
    assert any("e-stop" in e["message"] for e in r["events"])
    text = "\n".join(insp.format_report(r))
    assert "fault     t = " in text and "zero command 0 periods later" in text


@pytest.mark.realtime
@pytest.mark.slow
def test_trace_cut_off_by_sigkill_is_still_explained(tmp_path):
    import signal
    import time

    out = tmp_path / "killed.mcap"
    staging = tmp_path / "killed.mcap.partial"   # renamed to out only when the run ends
    p = subprocess.Popen([*PY, "run", "paper-experiment", "--duration", "0", "-q", "--out",
                          str(out), "--socket", str(tmp_path / "s.sock")],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (not staging.exists()
                                               or staging.stat().st_size < 200_000):
            time.sleep(0.1)
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=20)
    assert not out.exists()
    r = json.loads(run_cli("inspect", staging, "--json", check_rc=0).stdout)
    assert r["run"]["complete"] is False
    assert r["run"]["scheduler"].startswith(("SCHED_FIFO", "SCHED_OTHER"))
    assert r["run"]["periods"] > 100 and r["timing"]["periods_absent"] == 0
    assert r["verdict"]["stored"] is None
    assert "INCOMPLETE" in run_cli("inspect", staging, check_rc=0).stdout


def test_layout_command_writes_the_packaged_layout(tmp_path):
    from bilateral.foxglove import LAYOUT_PATH

    out = tmp_path / "lay.json"
    run_cli("layout", out, check_rc=0)
    assert out.read_bytes() == LAYOUT_PATH.read_bytes()
    assert "configById" in json.loads(out.read_text())


# ------------------------------------------------------------------ traces from elsewhere


@pytest.mark.slow
def test_hardware_trace_without_a_wall_finds_contacts_by_force(tmp_path, experiment_trace):
    """A rig's trace: no plant truth, and no wall in the config.  Contact is then the
    measured environment force above the sensor's noise floor, and the impacts found must be
    the ones the wall-based detector finds on the truth."""
    tr = read_trace(experiment_trace)
    truth, _, _ = insp.inspect_trace(experiment_trace)
    rows = tr.rows.copy()
    for s in record.SIDES:
        for f in ("q", "v", "f_ext"):
            rows[:, record.index(f, s)] = np.nan
    cfg = yaml.safe_load(tr.config_yaml)
    del cfg["environment"]["wall"]
    hw = rewrite(tmp_path / "hw.mcap", rows, tr, yaml.safe_dump(cfg))
    r, _, _ = insp.inspect_trace(hw)
    assert r["run"]["signals"].startswith("measured")
    c, c_true = r["contacts"][0], truth["contacts"][0]
    sigma = 0.01 * 4.054   # noise_std (N) x sensitivity (V/N): the preset's sensor
    assert c["force_threshold"] == pytest.approx(6 * sigma)
    assert len(c["impacts"]) == len(c_true["impacts"]) == 3
    for got, want in zip(c["impacts"], c_true["impacts"], strict=True):
        assert abs(got["t"] - want["t"]) < 0.1
        assert got["peak_force"] == pytest.approx(want["peak_force"], rel=0.05, abs=6 * sigma)
    assert c["time_in_contact"] == pytest.approx(c_true["time_in_contact"], rel=0.1)


def test_unusable_config_is_inconclusive_and_read_leniently(tmp_path, experiment_trace):
    tr = read_trace(experiment_trace)
    cfg = yaml.safe_load(tr.config_yaml)
    cfg["controller"]["actuation"] = "someday"          # a key this version refuses
    cfg["controller"]["delay"]["forward"] = 2
    bad = rewrite(tmp_path / "old.mcap", tr.rows, tr, yaml.safe_dump(cfg))
    r, _, _ = insp.inspect_trace(bad)
    assert "actuation" in r["run"]["config_error"]
    assert r["verdict"]["verdict"] == "inconclusive"
    assert r["transparency"]["forward_delay"] == 2            # still read from the YAML
    assert r["contacts"][0]["wall"] == 3.5


def test_a_fault_that_clears_is_not_reported_as_the_ending(tmp_path, experiment_trace):
    tr = read_trace(experiment_trace)
    rows = tr.rows.copy()
    ifault = record.index("fault")
    rows[3000:3100, ifault] = 4        # position limit ...
    rows[3050:3100, ifault] = 4 | 128  # ... and an e-stop on top, then both clear
    rows[8000:, ifault] = 128          # a second e-stop that stays
    r, _, _ = insp.inspect_trace(rewrite(tmp_path / "f.mcap", rows, tr))
    f = r["faults"]
    assert [x["k"] for x in f] == [3000, 3050, 8000]
    t = tr.column("t")
    assert f[0]["cleared_t"] == f[1]["cleared_t"] == t[3100] and f[2]["cleared_t"] is None
    assert "ended in fault" in r["verdict"]["loop"] and "e-stop" in r["verdict"]["loop"]
    assert f"since t = {t[8000]:.3f} s" in r["verdict"]["loop"]
    rows[8000:, ifault] = 0
    r, _, _ = insp.inspect_trace(rewrite(tmp_path / "g.mcap", rows, tr))
    assert "all cleared" in r["verdict"]["loop"]


@pytest.mark.slow
def test_nonfinite_values_become_null_in_json(tmp_path, experiment_trace):
    tr = read_trace(experiment_trace)
    rows = tr.rows.copy()
    first_entry = truth_k = int(np.argmax(tr.column("q", "slave") > 3.5))
    rows[first_entry - 1, record.index("v", "slave")] = np.nan   # the impact speed's sample
    p = run_cli("inspect", rewrite(tmp_path / "n.mcap", rows, tr), "--json", check_rc=0)
    doc = json.loads(p.stdout)     # strict JSON: no NaN token
    jsonschema.validate(doc, schema(), cls=jsonschema.Draft202012Validator)
    imp = doc["contacts"][0]["impacts"][0]
    assert imp["k"] == truth_k and imp["speed"] is None


@pytest.mark.slow
def test_against_refuses_to_call_different_joint_counts_equal(tmp_path, sim_trace):
    p2 = tmp_path / "j2.mcap"
    run_cli("simulate", "paper-simulation", "--set", "joints=2", "--periods", "500",
            "--out", p2, "-q", check_rc=0)
    p = run_cli("inspect", p2, "--against", sim_trace, "--json", check_rc=1)
    cmp = json.loads(p.stdout)["comparison"]
    assert cmp["joints"] == [2, 1] and cmp["same"] is False
    assert "DIFFERENT JOINT COUNTS" in run_cli("inspect", p2, "--against", sim_trace).stdout


# -------------------------------------------------------------------------------- --check


def chunk_spans(path):
    """(offset, length, first k, last k) of every chunk, from mcap's own reader."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        out = []
        for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            f.seek(ci.chunk_start_offset + 9)
            chunk = Chunk.read(ReadDataStream(io.BytesIO(f.read(ci.chunk_length - 9))))
            ks = [struct.unpack_from("<Q", m.data)[0] for m in breakup_chunk(chunk)
                  if isinstance(m, Message) and summary.channels[m.channel_id].topic == "/master"]
            if ks:
                out.append((ci.chunk_start_offset, ci.chunk_length, min(ks), max(ks)))
    return out


@pytest.mark.slow
def test_check_and_recover_a_truncated_and_a_corrupted_trace(tmp_path, sim_trace):
    data = Path(sim_trace).read_bytes()
    rows = read_trace(sim_trace).rows
    spans = chunk_spans(sim_trace)
    clean = run_cli("inspect", sim_trace, "--check", "--json", check_rc=0)
    assert json.loads(clean.stdout)["check"]["damaged"] is False

    # cut in the middle of a late chunk, as a crash would
    off, length, k_cut, _ = spans[-3]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: off + length // 2])
    p = run_cli("inspect", cut, "--check", "--json", check_rc=1)
    doc = json.loads(p.stdout)
    assert doc["check"]["damaged"] is True
    assert doc["run"]["periods"] == k_cut and doc["run"]["last_k"] == k_cut - 1
    assert doc["run"]["complete"] is False
    assert any("truncated" in pr["what"] for pr in doc["integrity"]["problems"])
    text = run_cli("inspect", cut, "--check", check_rc=1).stdout
    assert "DAMAGED" in text

    # flip bytes inside a middle chunk's compressed data: that chunk is lost, nothing else
    off, length, k0, k1 = spans[len(spans) // 2]
    bad = bytearray(data)
    for i in range(off + length // 2, off + length // 2 + 16):
        bad[i] ^= 0xFF
    corrupt = tmp_path / "corrupt.mcap"
    corrupt.write_bytes(bytes(bad))
    p = run_cli("inspect", corrupt, "--check", "--json", check_rc=1)
    doc = json.loads(p.stdout)
    assert doc["timing"]["gaps"] == [{"first_k": k0, "periods": k1 - k0 + 1}]
    assert doc["run"]["periods"] == len(rows) - (k1 - k0 + 1)
    assert doc["check"]["damaged"] is True

    # --recover: a complete, clean trace of every surviving period, bit for bit
    fixed = tmp_path / "fixed.mcap"
    # a successful recovery exits 0; the source's damage is still in the report
    p = run_cli("inspect", corrupt, "--recover", fixed, "--json", check_rc=0)
    doc = json.loads(p.stdout)
    assert doc["check"]["damaged"] is True and doc["recovery"]["written"] is True
    run_cli("inspect", fixed, "--check", check_rc=0)
    got = read_trace(fixed)
    keep = (rows[:, record.index("k")] < k0) | (rows[:, record.index("k")] > k1)
    assert got.complete
    assert np.array_equal(got.rows.view(np.uint64), rows[keep].view(np.uint64))
    assert any("recovered" in e["message"] for e in got.events)
