"""Bad input, as a new user or an attacker would give it (issue 10, item 3 and the classes of
"Bad input gets tracebacks or hangs").

Each class is run through the real CLI (``simulate`` and ``analyze``, in a subprocess, in a
scratch working directory) and must end in exit 2 with exactly one line on stderr naming the
file (or ``--set``), the line and the key, with no traceback and nothing written.  The same
input given to ``config.load`` in-process must fail within the issue's 5 s.  Before the fix
these gave RecursionError, OverflowError, ValueError, TypeError, ZeroDivisionError,
ENAMETOOLONG, MemoryError, hung (FIFO, alias bombs, long delays), or wrote a trace outside
the working directory.
"""

from __future__ import annotations

import copy
import math
import os
import re
import socket
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cli_runner
import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bilateral import config, model, record, sim
from bilateral.analysis import stability
from bilateral.config import ConfigError

PRESETS = Path(str(config._presets()))
SIMULATION = (PRESETS / "paper-simulation.yaml").read_text()
EXPERIMENT = (PRESETS / "paper-experiment.yaml").read_text()
BOUND_S = 5.0       # the bound for refusing a bad input
HANG_S = 60.0       # a CLI run past this is a hang


def edit_line(text: str, startswith: str, new: str) -> tuple[str, int]:
    """Replace the one line that starts with ``startswith``; returns (text, its 1-based line)."""
    lines = text.splitlines()
    [n] = [i for i, line in enumerate(lines) if line.startswith(startswith)]
    lines[n] = new
    return "\n".join(lines) + "\n", n + 1


def alias_bomb(levels: int, width: int = 10) -> str:
    """A billion-laughs value in flow style: ``width ** levels`` leaves in a few hundred bytes."""
    parts = ["&l0 [" + ", ".join(["lol"] * width) + "]"]
    parts += [f"&l{i} [" + ", ".join([f"*l{i - 1}"] * width) + "]" for i in range(1, levels)]
    return "[" + ", ".join(parts) + "]"


@dataclass
class Case:
    """One bad input: what to run, and where the one-line error must point."""

    spec: str | Callable[[Path], str]       # preset name, or writes the input under a dir
    overrides: list[str] = field(default_factory=list)
    where: str = ""                         # expected file:line
    key: str = ""                           # expected key path (a prefix for deep paths)
    problem: str = ""                       # a phrase the problem must contain
    nested: bool = False                    # the input lives two directories down
    cli: bool = True                        # also through the CLI (one per class of the issue)


def file_with(name: str, text: str | bytes) -> Callable[[Path], str]:
    def make(d: Path) -> str:
        p = d / name
        (p.write_bytes if isinstance(text, bytes) else p.write_text)(text)
        return name
    return make


def fifo(d: Path) -> str:
    os.mkfifo(d / "cfg.fifo")
    return "cfg.fifo"


def directory(d: Path) -> str:
    (d / "cfg.yaml").mkdir()
    return "cfg.yaml"


DEEP, DEEP_LINE = edit_line(SIMULATION, "  kp:", "  kp: " + "[" * 5000 + "]" * 5000)
DIGITS, DIGITS_LINE = edit_line(SIMULATION, "seed:", "seed: " + "1" * 5000)
LONG_NAME, LONG_NAME_LINE = edit_line(SIMULATION, "name:", "name: " + "a" * 300)
ESCAPE, ESCAPE_LINE = edit_line(SIMULATION, "name:", "name: ../../escaped")
BOMB, BOMB_LINE = edit_line(SIMULATION, "  kp:", "  kp: " + alias_bomb(7))
BIG = SIMULATION + "# " + "x" * (1 << 20) + "\n"
NOT_UTF8 = SIMULATION.encode() + b"# \xff\xfe\n"

CASES = {
    "deep nesting": Case(file_with("deep.yaml", DEEP), where=f"deep.yaml:{DEEP_LINE}",
                         key="controller.kp[0][0]", problem="nested deeper than"),
    "period 5e-324": Case("paper-simulation", ["period=5e-324"], "--set:1", "period",
                          "between 1e-05 and 1 s"),
    "5000-digit number": Case(file_with("digits.yaml", DIGITS), where=f"digits.yaml:{DIGITS_LINE}",
                              key="seed", problem="5000 characters"),
    "tracking_time 1e300": Case("paper-experiment", ["limits.tracking_time=1e300"], "--set:1",
                                "limits.tracking_time", "at most"),
    "q0 1e300 with an encoder": Case("paper-experiment", ["plant.master.q0=1e300"], "--set:1",
                                     "plant.master.q0", "between"),
    "gain 1e300 (mass underflows)": Case(
        "paper-simulation", ["plant.master={gain: 1e300, time_constant: 1e-300}"], "--set:1",
        "plant.master.gain", "between 1e-12 and 1e+12"),
    "mass time_constant/gain underflows": Case(
        "paper-simulation", ["plant.master={gain: 1e12, time_constant: 1e-12}"], "--set:1",
        "plant.master.time_constant", "the mass", cli=False),
    "300-character name": Case(file_with("longname.yaml", LONG_NAME),
                               where=f"longname.yaml:{LONG_NAME_LINE}", key="name",
                               problem="at most 64 characters"),
    "/dev/zero": Case("/dev/zero", where="/dev/zero:1", key="<file>",
                      problem="not a regular file"),
    "a FIFO": Case(fifo, where="cfg.fifo:1", key="<file>", problem="a FIFO"),
    "a directory": Case(directory, where="cfg.yaml:1", key="<file>", problem="a directory",
                        cli=False),
    "delay 1000": Case("paper-experiment", ["controller.delay.forward=1000"], "--set:1",
                       "controller.delay.forward", "cap on forward + backward is 32"),
    "delay 10000": Case("paper-experiment", ["controller.delay.forward=10000"], "--set:1",
                        "controller.delay.forward", "cap on forward + backward is 32", cli=False),
    "delay sum over the cap": Case("paper-simulation", ["controller.delay.forward=32"], "--set:1",
                                   "controller.delay.forward", "32 + 1 samples", cli=False),
    "wall stiffness 1e300": Case("paper-simulation", ["environment.wall.stiffness=1e300"],
                                 "--set:1", "environment.wall.stiffness", "at most"),
    "name ../../escaped": Case(file_with("escape.yaml", ESCAPE), where=f"escape.yaml:{ESCAPE_LINE}",
                               key="name", problem="names the trace file", nested=True),
    "alias bomb in a file": Case(file_with("bomb.yaml", BOMB), where=f"bomb.yaml:{BOMB_LINE}",
                                 key="controller.kp", problem="through aliases"),
    "alias bomb in --set": Case("paper-simulation", [f"controller.kp={alias_bomb(6)}"], "--set:1",
                                "controller.kp", "through aliases"),
    "file over the size limit": Case(file_with("big.yaml", BIG), where="big.yaml:1", key="<file>",
                                     problem="larger than 256 KiB"),
    "not UTF-8": Case(file_with("latin.yaml", NOT_UTF8),
                      where=f"latin.yaml:{SIMULATION.count(chr(10)) + 1}", key="<file>",
                      problem="not UTF-8", cli=False),
}


def snapshot(root: Path) -> dict:
    """Every entry under root with its type, size and modification time."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            st_ = os.lstat(p)
            out[str(p.relative_to(root))] = (st_.st_mode, st_.st_size, st_.st_mtime_ns)
    return out


def run_cli(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    try:
        return cli_runner.run_cli(*args, cwd=cwd, timeout=HANG_S)
    except subprocess.TimeoutExpired:
        pytest.fail(f"bilateral {' '.join(a[:60] for a in args)} hung for over {HANG_S:g} s")


def prepare(case: Case, root: Path) -> tuple[Path, str]:
    """The working directory (the input lives there) and the config argument."""
    cwd = root / "a" / "b" if case.nested else root
    cwd.mkdir(parents=True, exist_ok=True)
    spec = case.spec(cwd) if callable(case.spec) else case.spec
    return cwd, spec


def check_line(line: str, case: Case) -> None:
    assert line.startswith(f"{case.where}: {case.key}"), line
    assert re.match(r"^[^:]+:\d+: \S+: ", line), line
    assert case.problem in line, line


@pytest.mark.parametrize("name", [n for n, c in CASES.items() if c.cli])
@pytest.mark.slow
def test_bad_input_is_one_located_line_exit_2_and_writes_nothing(tmp_path, name):
    case = CASES[name]
    cwd, spec = prepare(case, tmp_path)
    sets = [a for o in case.overrides for a in ("--set", o)]
    before = snapshot(tmp_path)
    # both commands at once: the machine has two cores, and the suite must stay fast
    with ThreadPoolExecutor(2) as pool:
        runs = list(pool.map(lambda cmd: run_cli([cmd, spec, *sets], cwd), ["simulate", "analyze"]))
    for r in runs:
        assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
        assert "Traceback" not in r.stderr
        lines = r.stderr.splitlines()
        assert len(lines) == 1, r.stderr[-2000:]
        check_line(lines[0], case)
    assert runs[0].stderr == runs[1].stderr
    assert snapshot(tmp_path) == before, "a refused run wrote or changed a file"


def _load_in_thread(spec: str, overrides: list[str]):
    """config.load in a daemon thread (a FIFO could block it for good); returns (finished,
    [outcome, seconds])."""
    result: list = []

    def target():
        t0 = time.monotonic()
        try:
            result.append(config.load(spec, overrides))
        except BaseException as e:   # noqa: BLE001 - the test reports whatever it was
            result.append(e)
        result.append(time.monotonic() - t0)

    th = threading.Thread(target=target, daemon=True)
    th.start()
    th.join(BOUND_S)
    return not th.is_alive(), result


@pytest.mark.parametrize("name", list(CASES))
def test_config_load_refuses_within_the_bound(tmp_path, name):
    case = CASES[name]
    cwd, spec = prepare(case, tmp_path)
    where = case.where
    if callable(case.spec):   # in-process the file is named by its full path
        spec = str(cwd / spec)
        where = str(cwd / case.where)
    finished, result = _load_in_thread(spec, case.overrides)
    if not finished and case.spec is fifo:
        # unblock a reader stuck in open(): a writer that opens and closes at once
        os.close(os.open(spec, os.O_WRONLY | os.O_NONBLOCK))
    assert finished, f"config.load of {name} took over {BOUND_S:g} s"
    outcome, seconds = result
    assert isinstance(outcome, ConfigError), repr(outcome)[:500]
    assert seconds < BOUND_S
    message = str(outcome)
    assert "\n" not in message and len(message) < 1000
    assert message == f"{outcome.file}:{outcome.line}: {outcome.key}: {outcome.problem}"
    check_line(message, Case(case.spec, where=where, key=case.key, problem=case.problem))


@pytest.mark.slow
def test_bounds_leave_the_presets_and_a_long_force_table_alone(tmp_path):
    """The limits are far from what a real configuration needs: a 10 000-point force table
    (about 180 KiB, 30 000 values) and d1 + d2 = 32 load."""
    cfg = config.load("paper-experiment")
    points = [[round(i * 0.003, 3), round(math.sin(i / 100), 4)] for i in range(10_000)]
    data = cfg.to_dict()
    data["operator"]["force"] = {"type": "table", "points": points}
    data["controller"]["delay"] = {"forward": 16, "backward": 16}
    f = tmp_path / "table.yaml"
    f.write_text(yaml.safe_dump(data, default_flow_style=None))
    assert f.stat().st_size < config.MAX_BYTES
    big = config.load(str(f))
    assert len(big.operator.force.points) == 10_000
    assert big.controller.delay == config.Delay(16, 16)
    model.loop_spec(big)


@pytest.mark.parametrize("stem, name", [
    ("my rig (v2)", "my_rig__v2_"), (".hidden", "hidden"), ("..x", "x"), ("a" * 300, "a" * 64),
    ("-dash", "dash"), ("ok.name-1", "ok.name-1"), ("ünï", "_n_"),
])
def test_the_default_name_from_a_file_name_is_a_safe_file_name(tmp_path, stem, name):
    target = tmp_path / f"{stem[:200]}.yaml"
    target.write_text(SIMULATION.replace("name: paper-simulation\n", ""))
    assert config.load(str(target)).name == name


def test_override_label_names_the_control_socket():
    base = config.load("paper-simulation")
    with pytest.raises(ConfigError) as info:
        config.with_overrides(base, ["seed=1", "controller.kp=abc"], override_label="ctl set")
    assert str(info.value).startswith("ctl set:2: controller.kp: expected a number")
    with pytest.raises(ConfigError) as info:
        config.load("paper-simulation", [f"controller.kp={alias_bomb(6)}"],
                    override_label="ctl set")
    assert str(info.value).startswith("ctl set:1: controller.kp: ")
    # the default stays --set
    with pytest.raises(ConfigError, match=r"^--set:1: controller\.kp: "):
        config.with_overrides(base, ["controller.kp=abc"])


def test_load_dict_is_bounded_too():
    """A dict from a socket or a caller is walked with the same depth and size bounds."""
    data = config.load("paper-simulation").to_dict()
    deep: list = []
    for _ in range(5000):
        deep = [deep]
    data["controller"]["kp"] = deep
    with pytest.raises(ConfigError, match=r"^<dict>:0: controller\.kp\[0\]"):
        config.load_dict(data)
    cyclic: list = []
    cyclic.append(cyclic)
    data["controller"]["kp"] = cyclic
    with pytest.raises(ConfigError, match="nested deeper"):
        config.load_dict(data)
    data["controller"]["kp"] = 10 ** 5000
    with pytest.raises(ConfigError, match="expected a finite number, got an integer of"):
        config.load_dict(data)


def test_load_text_bounds_an_embedded_config():
    """A trace carries its config as YAML text; a crafted trace must not hang the reader."""
    assert config.load_text(config.load("paper-simulation").to_yaml(), "t.mcap:config") == \
        config.load("paper-simulation")
    t0 = time.monotonic()
    with pytest.raises(ConfigError, match=r"^t\.mcap:config:\d+: controller\.kp.*through aliases"):
        config.load_text(BOMB, "t.mcap:config")
    with pytest.raises(ConfigError, match=r"^t\.mcap:config:1: <file>: larger than 256 KiB"):
        config.load_text(BIG, "t.mcap:config")
    assert time.monotonic() - t0 < BOUND_S


@pytest.mark.parametrize("d1, d2", [(32, 0), (0, 32), (16, 16)])
def test_the_c_loop_runs_every_delay_up_to_the_cap(d1, d2):
    """The cap is the analysis's, not the loop's: rt_ext takes delays up to 1e6.  At the cap
    the C loop agrees bit for bit with its Python twin, and eq. 18 sees the far side exactly
    d1 (d2) samples late: with Kv = Kd = Pe = 0, tau_s[k] = -Kp (q_s[k] - q_m[k - d1])."""
    kp = 2.0
    cfg = config.load("paper-simulation", [
        f"controller.delay.forward={d1}", f"controller.delay.backward={d2}", f"controller.kp={kp}",
        "controller.kv=0", "controller.kd=0", "controller.pe=0", "controller.velocity=exact",
        "plant.master.q0=0.5", "rt.engage_time=0", "duration=3"])
    c = np.concatenate(list(sim.batches(cfg, "c")))
    py = np.concatenate(list(sim.batches(cfg, "python")))
    assert np.array_equal(c, py, equal_nan=True)
    col = {(f, side): c[:, record.index(f, side, 0, 1)] for f in ("q_meas", "tau")
           for side in ("master", "slave")}
    qm, qs = col["q_meas", "master"], col["q_meas", "slave"]
    k = np.arange(max(d1, d2), len(c))
    assert np.allclose(col["tau", "slave"][k], -kp * (qs[k] - qm[k - d1]), rtol=0, atol=1e-12)
    assert np.allclose(col["tau", "master"][k], -kp * (qm[k] - qs[k - d2]), rtol=0, atol=1e-12)
    assert np.ptp(qm) > 1e-3   # the sides moved: the check is not 0 == 0


# --- a property over mutated presets -------------------------------------------------------

PRESET_DATA = {p: yaml.safe_load((PRESETS / f"{p}.yaml").read_text())
               for p in ("paper-simulation", "paper-experiment")}
DIGITS_TOKEN = "__five_thousand_digits__"


def _paths(node, path=()):
    yield path
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, path + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, path + (i,))


PRESET_PATHS = {p: [q for q in _paths(d) if q] for p, d in PRESET_DATA.items()}


def _parent(data, path):
    """The container holding path's last part, or None when an earlier mutation removed or
    replaced the way there (mutations go into the preset's own keys, not into each other)."""
    node = data
    for part in path[:-1]:
        try:
            node = node[part]
        except (KeyError, IndexError, TypeError):
            return None
    if isinstance(node, dict) and path[-1] in node:
        return node
    if isinstance(node, list) and isinstance(path[-1], int) and path[-1] < len(node):
        return node
    return None


def _bomb(levels: int):
    x = ["lol"] * 10
    for _ in range(levels):
        x = [x] * 10     # shared: safe_dump writes anchors and aliases
    return x


def _deep(levels: int):
    x: list = [1.0]
    for _ in range(levels):
        x = [x]
    return x


def _cyclic():
    x: list = []
    x.append(x)
    return x


NUMBERS = st.sampled_from([1e300, -1e300, 5e-324, -5e-324, 1e-300, 0, -0.0, -1, 1e12, 1e13,
                           10**30, 2**64, -(2**63), math.nan, math.inf, -math.inf, 1e9, 1e-12,
                           1e-5, 33, 1000, 10_000]) | st.floats() | st.integers()
STRINGS = st.sampled_from(["a" * 300, "../../escaped", ".hidden", "x/y", "nul\x00l", "",
                           DIGITS_TOKEN, "1" * 70, "2001-02-30", "0x" + "f" * 60]) | \
    st.text(max_size=20)
SHAPES = st.sampled_from([True, None, [], {}, [1, 2], {"a": 1}, [[0, 0]], {"type": "table"}]) | \
    st.integers(1, 7).map(_bomb) | st.integers(20, 60).map(_deep) | st.just("__cyclic__")


@st.composite
def mutated_preset(draw):
    preset = draw(st.sampled_from(sorted(PRESET_DATA)))
    data = copy.deepcopy(PRESET_DATA[preset])
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(PRESET_PATHS[preset]))
        parent = _parent(data, path)
        if parent is None:
            continue
        old = parent[path[-1]]
        action = draw(st.sampled_from(["delete", "number", "scale", "string", "shape"]))
        if action == "delete":
            del parent[path[-1]]
            continue
        if action == "scale" and isinstance(old, (int, float)) and not isinstance(old, bool):
            new = old * 10.0 ** draw(st.integers(-330, 308)) if old else 1e300
        elif action in ("number", "scale"):
            new = draw(NUMBERS)
        elif action == "string":
            new = draw(STRINGS)
        else:
            new = draw(SHAPES)
        parent[path[-1]] = _cyclic() if new == "__cyclic__" else new
    text = yaml.safe_dump(data, sort_keys=False, allow_unicode=True)
    return text.replace(DIGITS_TOKEN, "1" * 5000)


@settings(max_examples=200, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(text=mutated_preset())
@pytest.mark.slow
def test_any_mutated_preset_loads_and_builds_or_is_one_located_line(text):
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "mutant.yaml")
        with open(path, "w", encoding="utf-8") as f:
            f.write(text)
        t0 = time.monotonic()
        try:
            cfg = config.load(path)
        except ConfigError as e:
            message = str(e)
            assert e.file == path and e.line >= 1, message
            assert "\n" not in message and len(message) < 1000
            assert message == f"{e.file}:{e.line}: {e.key}: {e.problem}"
            assert e.key, message
            return
        finally:
            assert time.monotonic() - t0 < BOUND_S
    # accepted: the model, the C loop and the exact analysis all take it
    spec = model.loop_spec(cfg)
    loop = sim.make_loop(cfg, "c")
    out = np.empty((4, record.stride(cfg.joints)))
    loop.run(out, 4)
    lin = stability.LinearLoop.from_config(cfg)
    for mode in lin.modes():
        stability.spectral_radius(lin, cfg.period, mode)
    assert spec["d1"] + spec["d2"] <= config.MAX_TOTAL_DELAY
    assert config.with_overrides(cfg, []) == cfg


# ---- a CLI review's findings (2026-12-18): each was a traceback, an exit other than 2, a
# message naming the wrong option, or a run with no bound ------------------------------------

LONG = "b" * 250 + ".mcap"
REVIEW = [
    # a huge or infinite --duration: a traceback after the drives were set up, on a bus
    (("run", "{rig}", "-q", "--socket", "{tmp}/s.sock", "--out", "{tmp}/r.mcap",
      "--duration", "1e300"), "--duration:1: duration: 1e+300 s is"),
    (("run", "-q", "--socket", "{tmp}/s.sock", "--out", "{tmp}/r.mcap", "--duration", "inf"),
     "--duration:1: duration: must be >= 0 s and finite"),
    # duration / period overflowing to inf in the config's own check
    (("analyze", "--set", "duration=1e308"), "--set:1: duration: 1e+308 s is inf periods"),
    (("simulate", "-q", "--no-trace", "--set", "period=0.00001", "--set", "duration=1e304"),
     "--set:2: duration:"),
    # --periods without an upper bound filled the disk
    (("simulate", "-q", "--periods", "1000000000000", "--out", "{tmp}/big.mcap"),
     "--periods:1: periods: must be between 1 and 1e+09"),
    # maps: hours of analyses, the same key twice, periods outside the config's range
    (("analyze", "--no-validate", "--no-absolute", "--map", "controller.kp=0:10:1000",
      "--map", "controller.kd=0:1:1000", "--plot", "{tmp}/m.png"),
     "--map:2: controller.kd: 1000 x 1000 = 1000000 points; at most 40000"),
    (("analyze", "--map", "controller.kp=0:10:5", "--map", "controller.kp=0:1:5", "--plot",
      "{tmp}/m.png"), "--map:2: controller.kp: the same key as the first --map axis"),
    (("analyze", "--map", "period=5e-324:1e-323:2", "--plot", "{tmp}/m.png"),
     "--map:1: period: periods must be between 1e-05 and 1 s"),
    # an output name the staging suffix makes too long: exit 1 after the gate, naming .partial
    (("simulate", "-q", "--periods", "10", "--out", "{tmp}/" + LONG),
     "--out:1: out: the file name is 255 bytes; at most"),
    # identify's own flags were reported as a --set the user never typed
    (("identify", "-q", "--duration", "nan", "--out", "{tmp}/i.mcap"),
     "--duration:1: duration: expected a number"),
    (("identify", "-q", "--band", "20", "0.2", "--out", "{tmp}/i.mcap"),
     "--band:1: identify.excitation.f_hi: must be > 20"),
    # empty paths silently meant the defaults
    (("simulate", "-q", "--periods", "10", "--out", ""), "--out:1: out: an empty path"),
    (("run", "-q", "--socket", "", "--duration", "0.1"), "--socket:1: socket: an empty path"),
    (("ctl", "status", "--socket", ""), "bilateral ctl: --socket: an empty path"),
    (("ctl", "status", "--socket", "{tmp}/x", "--timeout", "1e6"),
     "--timeout must be > 0 and < 1e6 s"),
    # YAML 1.1's base 60: 1:30 read as 90
    (("analyze", "--set", "controller.kp=1:30"), "'1:30' is a base-60 number in YAML 1.1 (90)"),
    # the CAN emulator checked its node ids after joining the bus, and never its priority
    (("hil", "--channel", "rv{uid}", "--nodes", "0,2"), "bilateral hil: --nodes: node ids"),
    (("hil", "--channel", "rv{uid}", "--watchdog-ms", "70000"),
     "bilateral hil: --watchdog-ms: 70000 is not in 0..65535"),
    (("hil", "--channel", "rv{uid}", "--priority", "1000"),
     "bilateral hil: --priority: 1000 is not in 0..99"),
]


@pytest.mark.parametrize("argv, said", REVIEW, ids=[" ".join(a[:3]) for a, _ in REVIEW])
def test_review_cases_are_bad_input_in_one_line_and_touch_nothing(tmp_path, argv, said):
    import uuid

    from bilateral.bus.can import hub_protocol

    uid = uuid.uuid4().hex[:8]
    rig = Path(__file__).resolve().parent.parent / "hil" / "rig.yaml"
    args = [a.format(tmp=tmp_path, rig=rig, uid=uid) for a in argv]
    (tmp_path / "r.mcap").write_bytes(b"precious")
    r = cli_runner.run_cli(*args, cwd=tmp_path, timeout=60)
    assert r.returncode == 2, (r.returncode, r.stdout[-2000:], r.stderr[-2000:])
    assert said in cli_runner.one_line(r.stderr)
    assert (tmp_path / "r.mcap").read_bytes() == b"precious"
    # nothing written beside it, and no bus opened: the rig's channel and the emulator's have
    # no hub
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.mcap"]
    cfg = config.load(str(rig))
    for channel in (cfg.can.channel, f"rv{uid}"):
        # no hub listens on that channel
        with socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET) as s, \
                pytest.raises(ConnectionRefusedError):
            s.connect(hub_protocol.address(channel))
