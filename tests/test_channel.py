"""The channel model (rt_ext/channel.c, reference.Channel, config ``channel:``): the C core
and the twin to the bit; the ages the trace records against a brute-force reading of the
semantics (the newest packet that has arrived, held; a late one never replaces a newer one);
eq. 18 reading the far side's sample that old; the loss models' statistics; the timeout's
fault and its zero command; a constant-delay channel equal to no channel; bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from cli_runner import run_cli

from bilateral import _rt, config, record, sim


def cfg_with(channel: dict | None, preset: str = "paper-experiment", **top):
    d = config.load(preset).to_dict()
    d["duration"] = top.pop("duration", 2.0)
    if channel is not None:
        d["channel"] = channel
    d.update(top)
    return config.load_dict(d)


def col(rows, field, side=None, joint=0, n=1):
    return rows[:, record.index(field, side, joint, n)]


def channel_yaml(tmp_path, channel: dict, name: str = "c.yaml"):
    """The rig preset with this channel section, written as a config file."""
    import yaml
    d = config.load("paper-experiment").to_dict()
    d["channel"] = channel
    p = tmp_path / name
    p.write_text(yaml.safe_dump(d))
    return p


def analyze_refuses(path, *needles, timeout: float = 300):
    """`bilateral analyze PATH`: exit 2, one line naming every needle, no traceback."""
    r = run_cli("analyze", str(path), "--no-validate", timeout=timeout)
    err = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(err) == 1 and "Traceback" not in r.stderr, r.stderr
    assert all(n in err[0] for n in needles), r.stderr


UNIFORM_BERNOULLI = {"timeout": 0.05,
                     "forward": {"delay": {"type": "uniform", "min": 0, "max": 4},
                                 "loss": {"type": "bernoulli", "rate": 0.2}},
                     "backward": {"delay": {"type": "uniform", "min": 1, "max": 3},
                                  "loss": {"type": "gilbert-elliott", "p_good_bad": 0.05,
                                           "p_bad_good": 0.3, "loss_good": 0.01,
                                           "loss_bad": 0.8}}}
STABLE_NET = {"timeout": 0.05,
              "forward": {"delay": {"type": "uniform", "min": 0, "max": 2},
                          "loss": {"type": "bernoulli", "rate": 0.2}},
              "backward": {"loss": {"type": "gilbert-elliott", "p_good_bad": 0.05,
                                    "p_bad_good": 0.3, "loss_good": 0.01, "loss_bad": 0.8}}}
TRACE = {"timeout": 0.1,
         "forward": {"delay": {"type": "trace", "samples": [3, 0, 0, 7, 1, 1, 2, 9, 0, 4]},
                     "loss": {"type": "bernoulli", "rate": 0.1}},
         "backward": {"delay": {"type": "trace", "samples": [2, 5, 1]}}}


@pytest.mark.parametrize("channel", [UNIFORM_BERNOULLI, TRACE], ids=["uniform", "trace"])
@pytest.mark.parametrize("preset", ["paper-experiment", "paper-experiment-four-channel"])
def test_the_c_core_and_the_twin_agree_to_the_bit(channel, preset):
    cfg = cfg_with(channel, preset, duration=1.0)
    c, py = sim.run(cfg, "c"), sim.run(cfg, "python")
    np.testing.assert_array_equal(c, py)
    # and the network did something
    assert col(c, "lost").any() and len(np.unique(col(c, "delay_forward"))) > 2


def brute_force_ages(delays, lost, n):
    """age(j) = j - max{k <= j : k + d[k] <= j, k not lost}, the primed sample 0 standing in
    for a packet not yet arrived - straight from the definition, O(n * window)."""
    ages = np.empty(n, dtype=int)
    newest = 0
    for j in range(n):
        for k in range(j, newest, -1):
            if not lost[k] and k + delays[k] <= j:
                newest = k
                break
        ages[j] = j - newest
    return ages


def test_the_ages_are_the_newest_arrived_packet_held():
    cfg = cfg_with(TRACE, duration=1.0)
    rows = sim.run(cfg, "c")
    n = len(rows)
    fwd = TRACE["forward"]["delay"]["samples"]
    d = [fwd[k % len(fwd)] for k in range(n)]
    lost = (col(rows, "lost").astype(int) & 1).astype(bool)
    assert 0.05 < lost.mean() < 0.15               # the rate, roughly: it did lose packets
    np.testing.assert_array_equal(col(rows, "delay_forward"), brute_force_ages(d, lost, n))
    bwd = TRACE["backward"]["delay"]["samples"]
    d = [bwd[k % len(bwd)] for k in range(n)]
    np.testing.assert_array_equal(col(rows, "delay_backward"),
                                  brute_force_ages(d, np.zeros(n, bool), n))
    # reordering happened (a packet of delay 7 overtaken by later ones of delay 0), and the
    # late one was never used: ages only grow by one per period or drop
    a = col(rows, "delay_forward")
    assert (np.diff(a) <= 1).all() and (np.diff(a) < 0).any()


def test_eq18_reads_the_far_side_sample_that_old():
    """With Kv = Kd = Pe = 0 the slave's command is -Kp (q_s[k] - alpha q_m[k - age]) from
    the recorded measurements, and the master's -Kp (q_m[k] - q_s[k - age] / alpha)."""
    cfg = cfg_with(UNIFORM_BERNOULLI, duration=1.0)
    d = cfg.to_dict()
    d["controller"].update(kv=0.0, kd=0.0, pe=0.0)
    d["rt"]["engage_time"] = 0.0
    cfg = config.load_dict(d)
    rows = sim.run(cfg, "c")
    k = np.arange(len(rows))
    qm, qs = col(rows, "q_meas", "master"), col(rows, "q_meas", "slave")
    af, ab = col(rows, "delay_forward").astype(int), col(rows, "delay_backward").astype(int)
    kp, al = cfg.controller.kp, cfg.controller.alpha
    ok = col(rows, "fault") == 0
    np.testing.assert_allclose(col(rows, "tau", "slave")[ok],
                               (-kp * (qs - al * qm[k - af]))[ok], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(col(rows, "tau", "master")[ok],
                               (-kp * (qm - qs[k - ab] / al))[ok], rtol=1e-12, atol=1e-15)


def test_loss_statistics_are_the_models():
    """Bernoulli: the lost fraction within 4 sigma of the rate.  Gilbert-Elliott with a lossless
    good state and a lossy bad one (loss_bad = 1): the bursts' mean length is 1 / p_bad_good
    and their share of packets p_gb / (p_gb + p_bg)."""
    ch = {"timeout": 0.5,
          "forward": {"loss": {"type": "bernoulli", "rate": 0.07}},
          "backward": {"loss": {"type": "gilbert-elliott", "p_good_bad": 0.02,
                                "p_bad_good": 0.25, "loss_good": 0.0, "loss_bad": 1.0}}}
    cfg = cfg_with(ch, duration=150.0)
    rows = sim.run(cfg, "c")
    lost = col(rows, "lost").astype(int)
    n = len(rows)
    f = (lost & 1).mean()
    assert abs(f - 0.07) < 4 * math.sqrt(0.07 * 0.93 / n)
    b = ((lost >> 1) & 1).astype(np.int8)
    edges = np.diff(np.concatenate([[0], b, [0]]))
    lengths = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
    assert len(lengths) > 500
    # geometric lengths, mean 1/p and variance (1 - p)/p^2: 4 sigma of the mean
    assert abs(lengths.mean() - 4.0) < 4 * math.sqrt(0.75 / 0.25**2 / len(lengths))
    assert abs(b.mean() - 0.02 / 0.27) < 0.01, b.mean()


def test_a_silent_channel_faults_to_zero_command_and_a_reset_recovers():
    """Bursts of loss longer than the timeout: FAULT_CHANNEL latches, both commands are zero
    from that period on; the age the loop reads stays within the line."""
    ch = {"timeout": 0.03,
          "forward": {"loss": {"type": "gilbert-elliott", "p_good_bad": 0.002,
                               "p_bad_good": 0.02, "loss_good": 0.0, "loss_bad": 1.0}}}
    cfg = cfg_with(ch, duration=5.0)
    rows = sim.run(cfg, "c")
    fault = col(rows, "fault").astype(int)
    hit = np.flatnonzero(fault & _rt.FAULT_CHANNEL)
    assert len(hit), "no burst outlasted the timeout"
    first = int(hit[0])
    max_age = math.floor(0.03 / cfg.period + 1e-9)
    assert col(rows, "delay_forward")[first] == max_age
    assert (col(rows, "delay_forward") <= max_age).all()
    # zero command while latched: up to the end of the run, as no reset was asked
    for side in ("master", "slave"):
        assert (col(rows, "command", side)[first:] == 0.0).all()
    np.testing.assert_array_equal(rows, sim.run(cfg, "python"))
    # a reset once the packets flow again clears it, and the coupling comes back
    loop = sim.make_loop(cfg)
    stride = record.stride(cfg.joints)
    a = np.empty((first + 1, stride))
    loop.run(a, first + 1)
    back = first + 1
    while True:                     # until the age is within the timeout again
        b = np.empty((1, stride))
        loop.run(b, 1)
        back += 1
        if col(b, "delay_forward")[0] < max_age:
            break
    loop.command(reset=True)
    c = np.empty((2000, stride))
    loop.run(c, 2000)
    cleared = np.flatnonzero(col(c, "fault") == 0)
    assert len(cleared), "the reset did not clear the channel fault"
    assert (col(c, "command", "slave")[cleared] != 0.0).any()


def test_a_constant_channel_is_no_channel():
    base = cfg_with(None, duration=1.0)
    d = base.to_dict()
    d["controller"]["delay"] = {"forward": 2, "backward": 3}
    plain = config.load_dict(d)
    d["channel"] = {"timeout": 0.02}
    np.testing.assert_array_equal(sim.run(plain, "c"), sim.run(config.load_dict(d), "c"))


@pytest.mark.parametrize("channel,needle", [
    ({"timeout": 0.006, "forward": {"delay": {"type": "uniform", "min": 0, "max": 3}}},
     "channel.timeout"),
    ({"forward": {"delay": {"type": "uniform", "min": 4, "max": 2}}}, "channel.forward.delay.max"),
    ({"forward": {"delay": {"type": "trace"}}}, "channel.forward.delay"),
    ({"forward": {"delay": {"type": "trace", "samples": [1], "unit": "ms"}}},
     "channel.forward.delay.unit"),
    ({"backward": {"loss": {"type": "bernoulli", "rate": 1.5}}}, "channel.backward.loss.rate"),
    ({"backward": {"loss": {"type": "none", "rate": 0.1}}}, "channel.backward.loss.rate"),
    ({"forward": {"delay": {"type": "constant", "min": 1}}}, "channel.forward.delay.min"),
])
def test_bad_channel_sections_are_one_line_exit_2(tmp_path, channel, needle):
    analyze_refuses(channel_yaml(tmp_path, channel), needle)


def test_a_delay_trace_file_in_seconds_becomes_samples(tmp_path):
    """ping-style delays in ms: each packet is usable at the first sample at or after its
    arrival, ceil(x / T); a header line and comments are skipped; the config then holds the
    samples, so its dict reloads without the file."""
    f = tmp_path / "ping.csv"
    f.write_text("delay_ms,seq\n# measured\n0.4,1\n3.0,2\n6.2,3\n\n12.0,4\n")
    import yaml
    d = config.load("paper-experiment").to_dict()    # T = 3 ms
    d["channel"] = {"timeout": 0.05,
                    "backward": {"delay": {"type": "trace", "file": "ping.csv", "unit": "ms"}}}
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(d))
    cfg = config.load(str(p))
    assert cfg.channel.backward.delay.samples == (1, 1, 3, 4)
    again = config.load_dict(cfg.to_dict())
    assert again == cfg
    f.write_text("0.4\nabc\n")
    r = run_cli("analyze", str(p), "--no-validate")
    assert r.returncode == 2 and "ping.csv:2" in r.stderr


# ---- what inspect says ------------------------------------------------------------------


def test_inspect_reports_the_network_as_the_rows_show_it(tmp_path):
    """Delay percentiles, losses and the longest run of losses per direction, against the
    same numbers computed here from the run's rows; the report validates against its schema."""
    import json
    from importlib import resources

    import jsonschema
    import yaml
    cfg = cfg_with(STABLE_NET, duration=3.0)
    p = tmp_path / "net.yaml"
    d = cfg.to_dict()
    d["name"] = "net"
    p.write_text(yaml.safe_dump(d))
    run_cli("simulate", str(p), cwd=tmp_path, check_rc=0)
    r = json.loads(run_cli("inspect", str(tmp_path / "net.mcap"), "--json",
                           check_rc=0).stdout)
    schema = json.loads(resources.files("bilateral").joinpath(
        "schemas/inspect.schema.json").read_text())
    jsonschema.validate(r, schema, cls=jsonschema.Draft202012Validator)
    rows = sim.run(config.load(str(p)), "c")
    for name, field, bit in (("forward", "delay_forward", 0), ("backward", "delay_backward", 1)):
        got = r["network"][name]
        a = col(rows, field)
        lost = (col(rows, "lost").astype(int) >> bit) & 1
        runs = [len(x) for x in "".join(map(str, lost)).split("0") if x]
        assert got["periods"] == len(rows)
        assert (got["min"], got["max"]) == (a.min(), a.max())
        assert got["p50"] == np.percentile(a, 50, method="inverted_cdf")
        assert got["p99"] == np.percentile(a, 99, method="inverted_cdf")
        assert got["mean"] == pytest.approx(a.mean(), rel=1e-12)
        assert got["lost"] == lost.sum() and got["longest_loss_run"] == max(runs)
    text = run_cli("inspect", str(tmp_path / "net.mcap"), check_rc=0).stdout
    assert "network   forward: delay p50" in text and "longest run" in text


def test_a_trace_from_before_the_channel_model_still_reads(tmp_path):
    """A LoopTiming schema without delay_forward, delay_backward and lost (every trace
    written before them): the rows read, those columns NaN, and inspect reports no network."""
    import json

    import yaml
    from mcap.reader import make_reader
    from mcap.writer import Writer

    from bilateral.trace import read_trace
    from bilateral.trace.format import OPTIONAL_HEADER, loop_timing_schema, schema_dtype
    cfg = cfg_with(None, duration=1.0)
    p = tmp_path / "old.yaml"
    d = cfg.to_dict()
    d["name"] = "old"
    p.write_text(yaml.safe_dump(d))
    run_cli("simulate", str(p), cwd=tmp_path, check_rc=0)
    new_text = loop_timing_schema()
    old_lines, pending = [], ""
    for ln in new_text.splitlines():      # drop each optional field with its comment line
        if ln.startswith("#"):
            pending = ln
            continue
        if ln.split()[-1] in OPTIONAL_HEADER:
            continue
        old_lines += [pending, ln] if ln else []
    old_text = "\n".join(old_lines) + "\n"
    new_dt, old_dt = schema_dtype(new_text), schema_dtype(old_text)
    src, out = tmp_path / "old.mcap", tmp_path / "older.mcap"
    with open(src, "rb") as f, open(out, "wb") as g:
        reader = make_reader(f)
        w = Writer(g)
        w.start()
        ids: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            data, text = message.data, schema.data
            if channel.topic == "/loop/timing":
                rec = np.frombuffer(data, new_dt)
                data = np.array([tuple(rec[0][n] for n in old_dt.names)], old_dt).tobytes()
                text = old_text.encode()
            if channel.id not in ids:
                sid = w.register_schema(schema.name, schema.encoding, text)
                ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid)
            w.add_message(ids[channel.id], message.log_time, data, message.publish_time,
                          message.sequence)
        for m in reader.iter_metadata():
            w.add_metadata(m.name, m.metadata)
        w.finish()
    a, b = read_trace(src).rows, read_trace(out).rows
    gone = [record.index(f) for f in OPTIONAL_HEADER]
    assert np.isnan(b[:, gone]).all()
    rest = np.setdiff1d(np.arange(a.shape[1]), gone)
    np.testing.assert_array_equal(a[:, rest], b[:, rest])
    r = json.loads(run_cli("inspect", str(out), "--json", check_rc=0).stdout)
    assert r["network"]["forward"] == {"periods": 0}


def test_the_gate_checks_every_constant_pair_the_channel_can_hold():
    """Uniform delays [0, 4] forward and [1, 3] backward on the rig: the pair (4, 3) is
    unstable at 3 ms (its exact loop, built here with those constant delays, grows), so the
    gate refuses and names it; [0, 2] x [0, 0] passes, and says what it did not check."""
    from dataclasses import replace

    from bilateral.analysis import gate
    from bilateral.analysis.linear_loop import LinearLoop, is_stable, spectral_radius

    cfg = cfg_with(UNIFORM_BERNOULLI)
    g = gate.gate(cfg)
    assert not g.ok and "delays 4 + 3" in g.message
    lp = replace(LinearLoop.from_config(cfg), d1=4, d2=3)
    assert not is_stable(max(spectral_radius(lp, cfg.period, m) for m in lp.modes()))
    ok = gate.gate(cfg_with(STABLE_NET))
    assert ok.ok and "0..2 forward, 0..0 backward" in ok.message
    assert "losses and switching: `bilateral analyze`" in ok.message
    r = run_cli("analyze", "paper-experiment", "--no-validate")     # no channel: no word
    assert "channel can hold" not in r.stdout


def test_analyze_reports_the_channel_both_conditions():
    """`bilateral analyze` with a channel: every constant pair and the switched-system check
    (tests/test_variable_delay.py checks the analysis itself)."""
    sets = ["channel.timeout=0.003", "channel.forward.delay.type=uniform",
            "channel.forward.delay.max=1", "channel.backward.delay.type=uniform",
            "channel.backward.delay.max=1"]
    args = [x for s in sets for x in ("--set", s)]
    r = run_cli("analyze", "paper-experiment", "--no-validate", "--no-absolute", *args,
                "--json", check_rc=0)
    import json
    net = json.loads(r.stdout)["network"]
    assert [(p["forward"], p["backward"]) for p in net["constant_pairs"]] == [
        (0, 0), (0, 1), (1, 0), (1, 1)]
    assert net["necessary_holds"] and net["certified"]
    text = run_cli("analyze", "paper-experiment", "--no-validate", "--no-absolute", *args,
                   check_rc=0).stdout
    assert "variable delay: forward 0..1, backward 0..1" in text
    assert "STABLE under this channel" in text


# ---- sampling jitter ---------------------------------------------------------------------


def test_jittered_periods_are_whole_substeps_uniform_and_the_twins():
    cfg = cfg_with({"jitter": 0.0006}, duration=30.0)        # T 3 ms, 10 sub-steps of 0.3 ms
    c = sim.run(cfg, "c")
    short = cfg_with({"jitter": 0.0006}, duration=2.0)
    np.testing.assert_array_equal(sim.run(short, "c"), sim.run(short, "python"))
    dt = np.diff(col(c, "t"))
    steps = np.rint(dt / 0.0003).astype(int)
    np.testing.assert_allclose(dt, steps * 0.0003, rtol=0, atol=1e-12)
    values, counts = np.unique(steps, return_counts=True)
    assert values.tolist() == [8, 9, 10, 11, 12]
    # uniform: each count within 5 sigma of n/5
    n = len(dt)
    assert (np.abs(counts - n / 5) < 5 * math.sqrt(n * 0.2 * 0.8)).all(), counts


def test_the_gate_says_jitter_is_not_analysed():
    from bilateral.analysis import gate

    g = gate.gate(cfg_with({"jitter": 0.0006}))
    assert g.ok and "jitter (+-0.6 ms) is not analysed" in g.message


def test_the_plant_integrates_over_the_jittered_time():
    """No controller (all gains 0), the slave launched at 2 rad/s and left alone: its
    position at every recorded sample time is the motor's analytic free response
    q0 + v0 tau (1 - exp(-t / tau)) at that time, not at k T."""
    d = cfg_with({"jitter": 0.0009}, duration=3.0).to_dict()
    d["controller"].update(kp=0.0, kv=0.0, kd=0.0, pe=0.0)
    d["plant"]["slave"] = {"gain": 19.34, "time_constant": 1.217, "v0": 2.0}
    d["operator"]["force"] = {"type": "none"}
    d["environment"] = {"substeps": 10}
    d["rt"]["engage_time"] = 0.0
    cfg = config.load_dict(d)
    rows = sim.run(cfg)
    t = col(rows, "t")
    assert np.std(np.diff(t)) > 1e-4                     # it did jitter
    tau = 1.217
    want = 2.0 * tau * (1.0 - np.exp(-t / tau))
    np.testing.assert_allclose(col(rows, "q", "slave"), want, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("sets,needle", [
    ({"jitter": 0.0001}, "raise environment.substeps"),
    ({"jitter": 0.003}, "must be below the period"),
    ({"jitter": 0.0029}, "at most 9"),
])
def test_bad_jitter_is_one_line_exit_2(tmp_path, sets, needle):
    analyze_refuses(channel_yaml(tmp_path, sets), needle, "channel.jitter")


def test_a_single_channel_delay_other_than_controller_delay_is_gated():
    """A channel holding 4 + 4 samples while controller.delay says 0 + 0 (an independent
    review got it past the gate): refused as 4 + 4 is, through controller.delay too."""
    from bilateral.analysis import gate

    for delay in ({"type": "trace", "samples": [4]}, {"type": "uniform", "min": 4, "max": 4}):
        g = gate.gate(cfg_with({"timeout": 0.05, "forward": {"delay": delay},
                                "backward": {"delay": delay}}))
        assert not g.ok and "delays 4 + 4" in g.message, g.message
    d = cfg_with(None).to_dict()
    d["controller"]["delay"] = {"forward": 4, "backward": 4}
    assert not gate.gate(config.load_dict(d)).ok


@pytest.mark.parametrize("content,needle", [
    (b"\xef\xbb\xbf0.4\n3.0\n", None),                    # a BOM: both delays kept
    (b"delay\nx\n1.0\n", "expected a delay"),              # only the first line is a header
    (b"1.0\n1_000\n", "expected a delay"),
    (b"1e308\n", "samples"),
    (b"1.0\n\xd9\xa1\n", "expected a delay"),               # an Arabic-Indic digit
])
def test_delay_files_are_read_strictly(tmp_path, content, needle):
    (tmp_path / "d.csv").write_bytes(content)
    p = channel_yaml(tmp_path, {"timeout": 0.05, "forward": {"delay": {
        "type": "trace", "file": "d.csv", "unit": "ms"}}})
    if needle is None:
        assert config.load(str(p)).channel.forward.delay.samples == (1, 1)
        return
    analyze_refuses(p, needle)


def test_a_fifo_or_a_device_as_the_delay_file_is_refused_at_once(tmp_path):
    import os

    os.mkfifo(tmp_path / "fifo")
    for name in (str(tmp_path / "fifo"), "/dev/zero", str(tmp_path)):
        p = channel_yaml(tmp_path, {"forward": {"delay": {"type": "trace", "file": name}}})
        analyze_refuses(p, "not a regular file", timeout=30)


def test_channel_delays_are_capped_as_controller_delay_is():
    """forward + backward longest delays over 32 samples: one line, as controller.delay."""
    r = run_cli("analyze", "paper-experiment", "--no-validate", "--set", "channel.timeout=1",
                "--set", "channel.forward.delay.type=uniform",
                "--set", "channel.forward.delay.max=300")
    assert r.returncode == 2 and "the cap is 32" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
