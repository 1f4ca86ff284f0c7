"""`bilateral simulate` end to end: trace, determinism, plots, and bad input."""

import struct
from pathlib import Path

import cli_runner
import numpy as np
import pytest
from mcap.reader import make_reader

from bilateral import cli, config, sim
from bilateral.inspect import plots
from bilateral.trace import read_trace


def run_cli(*args, cwd=None):
    return cli_runner.run_cli(*args, cwd=cwd, timeout=120)


@pytest.mark.slow
def test_simulate_writes_a_trace_the_mcap_reader_reads(tmp_path):
    out = tmp_path / "t.mcap"
    r = run_cli("simulate", "paper-simulation", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "verdict   STABLE" in r.stdout
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic for c in summary.channels.values()}
        assert {"/master", "/slave", "/loop/timing", "/events"} <= topics
        counts = summary.statistics.channel_message_counts
        by_topic = {summary.channels[cid].topic: n for cid, n in counts.items()}
        cfg = config.load("paper-simulation")
        assert (by_topic["/master"] == by_topic["/slave"] == by_topic["/loop/timing"]
                == cfg.n_periods)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["config"]["hash"] == cfg.hash()
        assert config.load_dict(__import__("yaml").safe_load(meta["config"]["yaml"])) == cfg
    # the trace holds exactly what the loop computed
    t = read_trace(out)
    np.testing.assert_array_equal(t.rows, sim.run(cfg))
    assert t.summary["verdict"] == "stable"
    assert any("verdict" in e["message"] for e in t.events)


@pytest.mark.parametrize("compression", ["lz4", "none"])
def test_simulate_compression_choice_reads_back_through_mcap(tmp_path, compression):
    """`--compression`: every chunk says what it is, mcap's own reader (its lz4 and zstd
    decompressors) gives back the rows the loop computed, and the check finds it clean."""
    out = tmp_path / "t.mcap"
    r = run_cli("simulate", "paper-experiment", "-q", "--periods", "4000", "--out", str(out),
                "--compression", compression)
    assert r.returncode == 0, r.stderr
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert {ci.compression for ci in summary.chunk_indexes} == {
            "" if compression == "none" else compression}
        ks = [struct.unpack_from("<Q", m.data)[0]
              for _, ch, m in reader.iter_messages(topics=["/loop/timing"])]
    assert ks == list(range(4000))
    cfg = config.load("paper-experiment")
    np.testing.assert_array_equal(read_trace(out).rows, sim.run(cfg, n_periods=4000))
    c = run_cli("inspect", str(out), "--check")
    assert c.returncode == 0 and "clean" in c.stdout, c.stdout + c.stderr


def test_same_config_same_bytes(tmp_path):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    for p in (a, b):
        assert cli.main(["simulate", "paper-experiment", "--out", str(p), "-q"]) == 0
    assert a.read_bytes() == b.read_bytes()


def test_twin_gives_the_same_trace(tmp_path):
    a, b = tmp_path / "c.mcap", tmp_path / "py.mcap"
    assert cli.main(["simulate", "paper-simulation", "--out", str(a), "-q",
                     "--periods", "800"]) == 0
    assert cli.main(["simulate", "paper-simulation", "--out", str(b), "-q", "--periods", "800",
                     "--impl", "python"]) == 0
    np.testing.assert_array_equal(read_trace(a).rows, read_trace(b).rows)


def test_plot_is_a_png_of_the_expected_size(tmp_path):
    png = tmp_path / "fig.png"
    assert cli.main(["simulate", "paper-simulation", "--no-trace", "--plot", str(png), "-q"]) == 0
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    w, h = struct.unpack(">II", data[16:24])
    assert (w, h) == plots.figure_size_px(3) == (900, 855)
    assert len(data) > 30_000  # three panels of curves, not a blank canvas


def test_default_runs_the_embedded_preset(tmp_path):
    r = run_cli("simulate", "-q", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / f"{cli.DEFAULT_PRESET}.mcap").exists()


PRESET_FILE = Path(str(config._presets())) / "paper-simulation.yaml"

BAD = [
    # (line of the preset to replace, its replacement, key the error must name)
    ("  kp: 1.0", "  kpp: 1.0", "controller.kpp"),               # unknown key
    ("  kp: 1.0", "  kp: fast", "controller.kp"),                 # wrong type
    ("  master: {gain: 1.0, time_constant: 0.5}", "  master: {mass: -1.0, damping: 1.0}",
     "plant.master.mass"),                                        # non-positive mass
    ("period: 0.006", "period: 0", "period"),                     # non-positive period
    ("    forward: 1 ", "    forward: 1.5 ", "controller.delay.forward"),  # non-integer delay
    ("    backward: 1 ", "    backward: true ", "controller.delay.backward"),
    ("  velocity: difference", "  velocity: psychic", "controller.velocity"),  # bad enum
]


@pytest.mark.parametrize("old,new,key", BAD)
def test_bad_config_file_is_one_line_exit_2_and_no_trace(tmp_path, old, new, key):
    lines = PRESET_FILE.read_text().splitlines()
    [n] = [i for i, line in enumerate(lines) if line.startswith(old)]
    lines[n] = lines[n].replace(old, new)
    f = tmp_path / "bad.yaml"
    f.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out.mcap"
    r = run_cli("simulate", str(f), "--out", str(out))
    assert r.returncode == 2
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"{f}:{n + 1}: {key}: "), r.stderr
    assert not out.exists()


@pytest.mark.parametrize("args,expected", [
    (["no-such-preset"], "no-such-preset:1: preset:"),
    (["paper-simulation", "--set", "controller.kp=abc"], "--set:1: controller.kp:"),
    (["paper-simulation", "--set", "period=1", "--set", "joints=99"], "--set:2: joints:"),
    (["paper-simulation", "--set", "controller.delay.backward=true"],
     "--set:1: controller.delay.backward:"),
    (["paper-simulation", "--set", "nonsense"], "--set:1:"),
])
def test_bad_preset_or_override_is_one_line_exit_2(tmp_path, args, expected):
    out = tmp_path / "out.mcap"
    r = run_cli("simulate", *args, "--out", str(out))
    assert r.returncode == 2
    assert r.stderr.strip().startswith(expected), r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_missing_required_key_names_the_key(tmp_path):
    d = config.load("paper-simulation").to_dict()
    del d["controller"]["kp"]
    import yaml

    f = tmp_path / "m.yaml"
    f.write_text(yaml.safe_dump(d, sort_keys=False))
    r = run_cli("simulate", str(f), "--out", str(tmp_path / "o.mcap"))
    assert r.returncode == 2 and "controller.kp" in r.stderr and f"{f}:" in r.stderr
    assert not (tmp_path / "o.mcap").exists()
