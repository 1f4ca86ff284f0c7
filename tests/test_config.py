"""Config loading: presets, round trips, overrides, and errors located as
file:line: key: problem."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bilateral import config
from bilateral.config import ConfigError, ForceProfile, load, load_dict, with_overrides
from bilateral.errors import BilateralError

# A small valid file; the bad-input tests edit one line of it.
BASE = """\
period: 0.01
duration: 1.0
controller:
  kp: 1.0
  kv: 1.0
  kd: 1.0
  pe: 0.0
  delay: {forward: 1, backward: 1}
  velocity: difference
  actuation: immediate
plant:
  master: {mass: 1.0, damping: 1.0}
  slave: {gain: 1.0, time_constant: 0.5}
operator:
  stiffness: 1.0
  damping: 0.1
"""


def write(tmp_path, text, name="cfg.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def edit(old, new, text=BASE):
    assert old in text, old
    return text.replace(old, new, 1)


def line_of(text, needle):
    return next(i for i, line in enumerate(text.splitlines(), 1) if needle in line)


def expect_error(tmp_path, text, key, needle, overrides=()):
    """Load ``text`` and check the error is one line located at the line containing ``needle``."""
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load(path, overrides)
    err = info.value
    message = str(err)
    line = 1 if needle is None else line_of(text, needle)
    assert message.startswith(f"{path}:{line}: {key}: "), message
    assert "\n" not in message
    assert (err.file, err.line, err.key) == (path, line, key)
    assert message == f"{err.file}:{err.line}: {err.key}: {err.problem}"
    return err


# --- presets and derived values --------------------------------------------------------------


def test_preset_names():
    assert {"paper-simulation", "paper-experiment"} <= set(config.preset_names())


def test_paper_simulation():
    cfg = load("paper-simulation")
    assert cfg.source == "preset:paper-simulation"
    assert cfg.name == "paper-simulation"
    for side in (cfg.plant.master, cfg.plant.slave):
        assert side.mass == pytest.approx(0.5, abs=1e-12)
        assert side.damping == pytest.approx(1.0, abs=1e-12)
        assert (side.gain, side.time_constant) == (1.0, 0.5)
    assert cfg.n_periods == 5000
    assert cfg.controller.delay == config.Delay(1, 1)
    assert cfg.controller.velocity == "difference" and cfg.controller.filter_cutoff is None
    assert cfg.controller.saturation is None
    assert cfg.environment.wall == config.Wall(4.0, 1000.0, 1.0)
    assert cfg.sensors == config.Sensors(None, None)
    assert cfg.operator.force.breakpoints() == ((10.0, 0.0), (10.0, 60.0), (20.0, 60.0),
                                                (20.0, 0.0))


def test_paper_experiment():
    cfg = load("paper-experiment")
    for side in (cfg.plant.master, cfg.plant.slave):
        assert abs(side.mass - 1.217 / 19.34) < 1e-12
        assert abs(side.damping - 1 / 19.34) < 1e-12
    assert cfg.n_periods == 10000
    assert cfg.controller.velocity == "filtered" and cfg.controller.filter_cutoff == 50.0
    assert cfg.controller.saturation == 5.0
    assert cfg.sensors.encoder == config.Encoder(4096, 18)
    assert cfg.sensors.force == config.ForceSensor(4.054, 0.1, 0.01)
    points = cfg.operator.force.breakpoints()
    assert points[0] == (0.0, 0.0) and points[-1] == (30.0, 0.0) and len(points) == 14


def test_defaults_and_file_stem(tmp_path):
    cfg = load(write(tmp_path, BASE, "my-rig.yaml"))
    assert cfg.name == "my-rig"
    assert (cfg.joints, cfg.seed) == (1, 0)
    assert cfg.controller.alpha == 1.0
    assert cfg.environment == config.Environment(wall=None, substeps=10)
    assert cfg.sensors == config.Sensors(encoder=None, force=None)
    assert cfg.operator.force == ForceProfile("none")
    assert cfg.plant.master == config.Plant(mass=1.0, damping=1.0)
    assert cfg.n_periods == 100


def test_frozen():
    cfg = load("paper-simulation")
    with pytest.raises(AttributeError):
        cfg.period = 1.0


def test_breakpoints():
    assert ForceProfile("none").breakpoints() == ((0.0, 0.0),)
    assert ForceProfile("step", start=1.0, amplitude=2.0).breakpoints() == ((1.0, 0.0), (1.0, 2.0))
    assert ForceProfile("ramp", start=1.0, end=3.0, amplitude=2.0).breakpoints() == (
        (1.0, 0.0), (3.0, 2.0))
    table = ((0.0, 0.0), (1.0, 1.0), (1.0, 0.5))
    assert ForceProfile("table", points=table).breakpoints() == table


# --- round trips and hashes ----------------------------------------------------------------


@pytest.mark.parametrize("name", ["paper-simulation", "paper-experiment"])
def test_round_trip(name, tmp_path):
    cfg = load(name)
    again = load_dict(cfg.to_dict(), source=cfg.source)
    assert again == cfg and again.to_dict() == cfg.to_dict()
    from_yaml = load(write(tmp_path, cfg.to_yaml()))
    assert from_yaml == cfg and from_yaml.hash() == cfg.hash()


def test_round_trip_keeps_plant_form(tmp_path):
    cfg = load(write(tmp_path, BASE))
    plant = cfg.to_dict()["plant"]
    assert set(plant["master"]) == {"mass", "damping", "q0", "v0"}
    assert set(plant["slave"]) == {"gain", "time_constant", "q0", "v0"}
    assert load_dict(cfg.to_dict()) == cfg


def test_hash():
    a, b = load("paper-simulation"), load("paper-simulation")
    assert a.hash() == b.hash() and len(a.hash()) == 16
    int(a.hash(), 16)
    assert load_dict(a.to_dict(), source="elsewhere").hash() == a.hash()  # source not hashed
    assert with_overrides(a, ["controller.kp=1.5"]).hash() != a.hash()
    assert with_overrides(a, ["seed=2"]).hash() != a.hash()
    assert load("paper-experiment").hash() != a.hash()


def test_int_and_float_spellings_hash_alike(tmp_path):
    assert load(write(tmp_path, edit("duration: 1.0", "duration: 1"))).hash() == \
        load(write(tmp_path, BASE)).hash()


# --- overrides -------------------------------------------------------------------------------


def test_overrides():
    cfg = load("paper-simulation", ["controller.kp=2.5", "controller.delay.forward=3",
                                    "environment.wall=null"])
    assert cfg.controller.kp == 2.5
    assert cfg.controller.delay == config.Delay(3, 1)
    assert cfg.environment.wall is None
    assert load("paper-simulation").controller.kp == 1.0


def test_overrides_apply_in_order_before_validation():
    cfg = load("paper-simulation", ["controller.filter_cutoff=40", "controller.velocity=filtered"])
    assert (cfg.controller.velocity, cfg.controller.filter_cutoff) == ("filtered", 40.0)
    assert load("paper-simulation", ["seed=3", "seed=4"]).seed == 4
    # a section made null, then rebuilt key by key
    cfg = load("paper-simulation", ["environment.wall=null", "environment.wall.position=1",
                                    "environment.wall.stiffness=2", "environment.wall.damping=0"])
    assert cfg.environment.wall == config.Wall(1.0, 2.0, 0.0)


@pytest.mark.parametrize("text, value", [("1e-3", 1e-3), ("5e2", 500.0), ("2.5E+1", 25.0),
                                         ("-1e1", None), ("3", 3.0)])
def test_override_numbers(text, value):
    if value is None:
        with pytest.raises(ConfigError, match="must be >= 0"):
            load("paper-simulation", [f"controller.kp={text}"])
    else:
        kp = load("paper-simulation", [f"controller.kp={text}"]).controller.kp
        assert isinstance(kp, float) and kp == value


def test_file_exponent_numbers(tmp_path):
    cfg = load(write(tmp_path, edit("period: 0.01", "period: 1e-3")))
    assert cfg.period == 1e-3 and cfg.n_periods == 1000


def test_with_overrides():
    base = load("paper-experiment")
    cfg = with_overrides(base, ["controller.kp=2.5", "plant.master={mass: 2, damping: 0}"])
    assert cfg.controller.kp == 2.5 and cfg.source == base.source and cfg.name == base.name
    assert cfg.plant.master == config.Plant(mass=2.0, damping=0.0)
    assert cfg.plant.slave == base.plant.slave
    with pytest.raises(ConfigError) as info:
        with_overrides(base, ["seed=1", "controller.kp=-1"])
    assert str(info.value).startswith("--set:2: controller.kp: ")


def test_load_dict_does_not_mutate():
    data = load("paper-simulation").to_dict()
    snapshot = repr(data)
    load_dict(data)
    assert repr(data) == snapshot


# --- errors from files -----------------------------------------------------------------------


def test_unknown_key_suggests(tmp_path):
    err = expect_error(tmp_path, edit("  kv: 1.0", "  kv: 1.0\n  kpp: 1.0"), "controller.kpp",
                       "kpp:")
    assert "did you mean 'kp'?" in err.problem
    assert "allowed: kp, kv, kd, pe, alpha" in err.problem


def test_unknown_top_level_key(tmp_path):
    err = expect_error(tmp_path, BASE + "enviroment: {}\n", "enviroment", "enviroment:")
    assert "did you mean 'environment'?" in err.problem


@pytest.mark.parametrize("bad, got", [("abc", "'abc'"), ("true", "true"), ("[1]", "a list"),
                                      ("null", "null"), ("'1.0'", "'1.0'")])
def test_wrong_type(tmp_path, bad, got):
    err = expect_error(tmp_path, edit("  kp: 1.0", f"  kp: {bad}"), "controller.kp", "kp:")
    assert err.problem == f"expected a number, got {got}"


@pytest.mark.parametrize("bad", [".nan", ".inf", "-.inf", "1e999"])
def test_non_finite(tmp_path, bad):
    err = expect_error(tmp_path, edit("  kd: 1.0", f"  kd: {bad}"), "controller.kd", "kd:")
    assert "finite" in err.problem


@pytest.mark.parametrize("mass", ["0", "-1.0", "0.0"])
def test_mass_not_positive(tmp_path, mass):
    text = edit("master: {mass: 1.0,", f"master: {{mass: {mass},")
    err = expect_error(tmp_path, text, "plant.master.mass", "master:")
    assert "must be > 0" in err.problem


def test_gain_not_positive(tmp_path):
    text = edit("slave: {gain: 1.0,", "slave: {gain: -2,")
    expect_error(tmp_path, text, "plant.slave.gain", "slave:")


def test_plant_forms_do_not_mix(tmp_path):
    text = edit("  master: {mass: 1.0, damping: 1.0}",
                "  master:\n    mass: 1.0\n    damping: 1.0\n    gain: 2.0")
    err = expect_error(tmp_path, text, "plant.master.gain", "gain: 2.0")
    assert "not both" in err.problem


def test_plant_form_incomplete(tmp_path):
    text = edit("  slave: {gain: 1.0, time_constant: 0.5}", "  slave:\n    gain: 1.0")
    err = expect_error(tmp_path, text, "plant.slave.time_constant", "slave:")
    assert "missing required key" in err.problem


@pytest.mark.parametrize("period", ["0", "-0.01", "0.0"])
def test_period_not_positive(tmp_path, period):
    err = expect_error(tmp_path, edit("period: 0.01", f"period: {period}"), "period", "period:")
    assert "must be > 0" in err.problem


@pytest.mark.parametrize("bad, problem", [
    ("1.5", "expected a whole number of samples, got 1.5"),
    ("1.0", "expected a whole number of samples, got 1.0"),
    ("true", "expected a whole number of samples, got true"),
    ("'1'", "expected a whole number of samples, got '1'"),
    ("-1", "must be between 0 and 32, got -1"),
    ("33", "must be between 0 and 32, got 33: the cap on forward + backward is 32"),
])
def test_bad_delay(tmp_path, bad, problem):
    text = edit("  delay: {forward: 1, backward: 1}",
                f"  delay:\n    forward: 0\n    backward: {bad}")
    err = expect_error(tmp_path, text, "controller.delay.backward", "backward:")
    assert err.problem.startswith(problem)


def test_missing_required_key(tmp_path):
    err = expect_error(tmp_path, edit("  kd: 1.0\n", ""), "controller.kd", "controller:")
    assert err.problem == "missing required key"


def test_missing_top_level_key(tmp_path):
    text = "# a comment\n" + edit("duration: 1.0\n", "")
    expect_error(tmp_path, text, "duration", None)


def test_missing_nested_in_flow_mapping(tmp_path):
    text = edit("  delay: {forward: 1, backward: 1}", "  delay: {forward: 1}")
    expect_error(tmp_path, text, "controller.delay.backward", "delay:")


@pytest.mark.parametrize("key, old, new", [
    ("controller.velocity", "  velocity: difference", "  velocity: diference"),
    ("controller.actuation", "  actuation: immediate", "  actuation: later"),
])
def test_bad_enum(tmp_path, key, old, new):
    err = expect_error(tmp_path, edit(old, new), key, new.strip())
    assert "expected one of" in err.problem
    if key == "controller.velocity":
        assert "exact, difference, filtered" in err.problem
        assert "did you mean 'difference'" in err.problem
    else:
        assert "immediate, next_sample" in err.problem


def test_filter_cutoff_above_nyquist(tmp_path):
    # period 0.01 s: Nyquist 50 Hz
    text = edit("  velocity: difference", "  velocity: filtered\n  filter_cutoff: 60")
    err = expect_error(tmp_path, text, "controller.filter_cutoff", "filter_cutoff:")
    assert "Nyquist" in err.problem and "50 Hz" in err.problem
    text = edit("  velocity: difference", "  velocity: filtered\n  filter_cutoff: 50")
    expect_error(tmp_path, text, "controller.filter_cutoff", "filter_cutoff:")
    text = edit("  velocity: difference", "  velocity: filtered\n  filter_cutoff: 49.9")
    assert load(write(tmp_path, text)).controller.filter_cutoff == 49.9


def test_filter_cutoff_required_iff_filtered(tmp_path):
    err = expect_error(tmp_path, edit("  velocity: difference", "  velocity: filtered"),
                       "controller.filter_cutoff", "velocity: filtered")
    assert "required" in err.problem
    text = edit("  velocity: difference", "  velocity: exact\n  filter_cutoff: 10")
    err = expect_error(tmp_path, text, "controller.filter_cutoff", "filter_cutoff:")
    assert "only allowed" in err.problem
    text = edit("  velocity: difference", "  velocity: exact\n  filter_cutoff: null")
    assert load(write(tmp_path, text)).controller.filter_cutoff is None


@pytest.mark.parametrize("key, old, new", [
    ("joints", "period: 0.01", "joints: 17\nperiod: 0.01"),
    ("joints", "period: 0.01", "joints: 1.0\nperiod: 0.01"),
    ("seed", "period: 0.01", "seed: -1\nperiod: 0.01"),
    ("seed", "period: 0.01", f"seed: {2**64}\nperiod: 0.01"),
    ("name", "period: 0.01", "name: 12\nperiod: 0.01"),
    ("duration", "duration: 1.0", "duration: 0.001"),
    ("controller.alpha", "  pe: 0.0", "  pe: 0.0\n  alpha: 0"),
    ("controller.kv", "  kv: 1.0", "  kv: -1.0"),
    ("controller.saturation", "  pe: 0.0", "  pe: 0.0\n  saturation: 0"),
    ("operator.stiffness", "  stiffness: 1.0", "  stiffness: -1"),
])
def test_range_violations(tmp_path, key, old, new):
    needle = new.splitlines()[-1] if key.startswith("controller.") else new.splitlines()[0]
    expect_error(tmp_path, edit(old, new), key, needle)


def test_large_seed_ok(tmp_path):
    assert load(write(tmp_path, f"seed: {2**64 - 1}\n" + BASE)).seed == 2**64 - 1


ENV = """\
environment:
  wall: {position: 1.0, stiffness: 10.0, damping: 0.0}
  substeps: 5
sensors:
  encoder: {counts_per_rev: 4096, register_bits: 16}
  force: {sensitivity: 4.0, arm: 0.1}
"""


def test_environment_and_sensors(tmp_path):
    cfg = load(write(tmp_path, BASE + ENV))
    assert cfg.environment == config.Environment(config.Wall(1.0, 10.0, 0.0), 5)
    assert cfg.sensors.encoder == config.Encoder(4096, 16)
    assert cfg.sensors.force == config.ForceSensor(4.0, 0.1, 0.0)


@pytest.mark.parametrize("key, old, new", [
    ("environment.substeps", "substeps: 5", "substeps: 0"),
    ("environment.wall.stiffness", "stiffness: 10.0", "stiffness: -1"),
    ("sensors.encoder.register_bits", "register_bits: 16", "register_bits: 33"),
    ("sensors.encoder.counts_per_rev", "counts_per_rev: 4096", "counts_per_rev: 0"),
    ("sensors.force.arm", "arm: 0.1", "arm: 0"),
])
def test_environment_and_sensor_errors(tmp_path, key, old, new):
    expect_error(tmp_path, edit(old, new, BASE + ENV), key, new)


FORCES = {
    "step": "  force: {type: step, start: 1.0, amplitude: 2.0}",
    "ramp": "  force: {type: ramp, start: 1.0, end: 2.0, amplitude: 2.0}",
    "table": ("  force:\n    type: table\n    points:\n      - [0.0, 0.0]\n      - [1.0, 1.0]\n"
              "      - [1.0, 0.0]"),
}


@pytest.mark.parametrize("kind", FORCES)
def test_force_profiles(tmp_path, kind):
    force = load(write(tmp_path, BASE + FORCES[kind] + "\n")).operator.force
    assert force.type == kind
    expected = {"step": ((1.0, 0.0), (1.0, 2.0)), "ramp": ((1.0, 0.0), (2.0, 2.0)),
                "table": ((0.0, 0.0), (1.0, 1.0), (1.0, 0.0))}[kind]
    assert force.breakpoints() == expected


@pytest.mark.parametrize("text, key, needle, problem", [
    ("  force: {type: pulse}", "operator.force.type", "force:", "expected one of none, step"),
    ("  force: {type: none, start: 1}", "operator.force.start", "force:", "for type 'none'"),
    ("  force: {type: step, amplitude: 1}", "operator.force.start", "force:", "missing"),
    ("  force: {type: step, start: 2, end: 2, amplitude: 1}", "operator.force.end", "force:",
     "after"),
    ("  force: {type: step, start: -1, amplitude: 1}", "operator.force.start", "force:", ">= 0"),
    ("  force: {type: ramp, start: 0, amplitude: 1}", "operator.force.end", "force:", "missing"),
    # a null end passed the checks and crashed `simulate` in the model with a TypeError
    ("  force: {type: ramp, start: 1, end: null, amplitude: 2}", "operator.force.end", "force:",
     "expected a number, got null"),
    ("  force: {type: table, points: []}", "operator.force.points", "force:", "non-empty"),
    ("  force:\n    type: table\n    points:\n      - [0, 0]\n      - [2, 1]\n      - [1, 1]",
     "operator.force.points[2][0]", "[1, 1]", "must not decrease"),
    ("  force:\n    type: table\n    points:\n      - [0, 0]\n      - [1, 2, 3]",
     "operator.force.points[1]", "[1, 2, 3]", "pair"),
])
def test_force_errors(tmp_path, text, key, needle, problem):
    err = expect_error(tmp_path, BASE + text + "\n", key, needle)
    assert problem in err.problem


def test_unknown_preset():
    with pytest.raises(ConfigError) as info:
        load("paper-simulaton")
    message = str(info.value)
    assert message.startswith("paper-simulaton:1: preset: ")
    assert "did you mean 'paper-simulation'" in message
    assert "paper-experiment" in message and "\n" not in message


def test_missing_file(tmp_path):
    path = str(tmp_path / "nope.yaml")
    with pytest.raises(ConfigError) as info:
        load(path)
    assert str(info.value).startswith(f"{path}:1: <file>: ")


def test_invalid_yaml(tmp_path):
    text = edit("  kv: 1.0", "  kv: [1.0, 2.0")
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load(path)
    err = info.value
    assert err.file == path and err.key == "<yaml>" and err.line >= line_of(text, "kv:")
    assert "\n" not in str(err)


def test_bad_indentation_reports_yaml_line(tmp_path):
    text = "period: 0.01\nduration: 1.0\n  controller: x\n"
    expect_error(tmp_path, text, "<yaml>", "controller:")


@pytest.mark.parametrize("text, needle", [("- 1\n- 2\n", "- 1"), ("", None), ("# nothing\n", None),
                                          ("just a string\n", "just")])
def test_top_level_not_mapping(tmp_path, text, needle):
    err = expect_error(tmp_path, text, "<root>", needle)
    assert "expected a mapping" in err.problem


def test_duplicate_key(tmp_path):
    err = expect_error(tmp_path, BASE + "period: 0.02\n", "period", "period: 0.02")
    assert "duplicate key (first on line 1)" in err.problem


def test_non_string_key(tmp_path):
    expect_error(tmp_path, BASE + "1: 2\n", "1", "1: 2")


def test_error_types():
    assert issubclass(ConfigError, BilateralError)
    err = ConfigError("f.yaml", 3, "a.b", "bad\nthing")
    assert str(err) == "f.yaml:3: a.b: bad thing"


# --- errors from --set -----------------------------------------------------------------------


@pytest.mark.parametrize("overrides, expected", [
    (["seed=1", "controller.kp"], "--set:2: controller.kp: expected key.path=value"),
    (["=3"], "--set:1: <empty>: empty key"),
    (["controller..kp=3"], "--set:1: controller..kp: empty key"),
    (["controller.kp=abc"], "--set:1: controller.kp: expected a number, got 'abc'"),
    (["seed=1", "seed=2", "controller.kp=-1"], "--set:3: controller.kp: must be >= 0"),
    (["controller.kpp=1"], "--set:1: controller.kpp: unknown key (did you mean 'kp'?)"),
    (["controller.kp.x=1"], "--set:1: controller.kp.x: controller.kp is 1.0, not a mapping"),
    (["controller.kp=[1"], "--set:1: controller.kp: value '[1': invalid YAML"),
    (["controller.delay.forward=1.5"],
     "--set:1: controller.delay.forward: expected a whole number"),
    (["controller.velocity=fast"], "--set:1: controller.velocity: expected one of"),
    (["controller.velocity=filtered"], "--set:1: controller.filter_cutoff: required"),
    (["period=0"], "--set:1: period: must be > 0"),
    (["environment.wall={position: 1}"], "--set:1: environment.wall.stiffness: missing required"),
])
def test_set_errors(overrides, expected):
    with pytest.raises(ConfigError) as info:
        load("paper-simulation", overrides)
    assert str(info.value).startswith(expected), str(info.value)
    assert "\n" not in str(info.value)


def test_set_error_for_nyquist():
    with pytest.raises(ConfigError) as info:
        load("paper-experiment", ["controller.filter_cutoff=200"])
    assert str(info.value).startswith(
        "--set:1: controller.filter_cutoff: must be below the Nyquist")


def test_file_errors_still_point_at_file(tmp_path):
    # an override elsewhere does not steal the blame for a bad value in the file
    text = edit("  kp: 1.0", "  kp: x")
    expect_error(tmp_path, text, "controller.kp", "kp:", overrides=["controller.kv=2"])


def test_load_dict_errors_have_line_zero():
    data = load("paper-simulation").to_dict()
    data["controller"]["kp"] = "abc"
    with pytest.raises(ConfigError) as info:
        load_dict(data, source="mine")
    assert str(info.value) == "mine:0: controller.kp: expected a number, got 'abc'"
    del data["period"]
    with pytest.raises(ConfigError, match=r"^<dict>:0: period: missing required key$"):
        load_dict(data)
    with pytest.raises(ConfigError, match=r"^<dict>:0: <root>: expected a mapping"):
        load_dict([1, 2])


# --- properties ------------------------------------------------------------------------------

finite = st.floats(min_value=0, max_value=1e9, allow_nan=False, allow_infinity=False)


@settings(max_examples=50, deadline=None)
@given(kp=finite, kd=finite, forward=st.integers(0, 31), seed=st.integers(0, 2**64 - 1))
@pytest.mark.slow
def test_round_trip_property(kp, kd, forward, seed):
    cfg = with_overrides(load("paper-simulation"),
                         [f"controller.kp={kp!r}", f"controller.kd={kd!r}",
                          f"controller.delay.forward={forward}", f"seed={seed}"])
    assert (cfg.controller.kp, cfg.controller.kd, cfg.controller.delay.forward, cfg.seed) == (
        kp, kd, forward, seed)
    assert load_dict(cfg.to_dict()) == cfg
    import yaml
    assert load_dict(yaml.safe_load(cfg.to_yaml())) == cfg


@settings(max_examples=200, deadline=None)
@given(text=st.text(max_size=30))
@pytest.mark.slow
def test_any_override_is_accepted_or_a_config_error(text):
    for override in (text, f"controller.kp={text}", f"plant.master={text}"):
        try:
            cfg = load("paper-simulation", [override])
        except ConfigError as e:
            assert "\n" not in str(e) and e.file == "--set" and e.line == 1
        else:
            assert isinstance(cfg, config.Config) and math.isfinite(cfg.controller.kp)
