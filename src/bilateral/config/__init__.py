"""Configuration: YAML files and presets -> validated, frozen dataclasses.

Every raw value remembers where it was written (file and line, or which ``--set``), so any
problem is reported as one line ``file:line: key.path: problem`` that an editor can jump to.
The model behind the fields is in DESIGN.md; the presets in ``presets/`` are worked examples.

Input is bounded before anything else sees it (the limits under "Bounds on input" below): only
regular files of at most 256 KiB, read without blocking; YAML at most 32 levels deep and 50 000
values, aliases expanded; numbers of at most 64 characters and in the ranges the model, the
analysis and the C loop compute with; d1 + d2 <= 32 samples; run names that are safe file names.
"""

from __future__ import annotations

import difflib
import hashlib
import json
import math
import os
import re
import stat
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, is_dataclass
from importlib import resources
from pathlib import Path
from typing import Any, NoReturn

import yaml

from .. import _rt
from ..errors import ConfigError

__all__ = [
    "ConfigError", "Plant", "Plants", "Delay", "Controller", "ForceProfile", "Operator", "Wall",
    "Environment", "Encoder", "ForceSensor", "Sensors", "Config",
    "preset_names", "load", "load_text", "load_dict", "with_overrides",
]

VELOCITY_MODES = ("exact", "difference", "filtered")
ACTUATION_MODES = ("immediate", "next_sample")
FORCE_TYPES = ("none", "step", "ramp", "table")

# ---------------------------------------------------------------------------------------------
# Bounds on input.  A configuration comes from a file, a --set, or `ctl set` on a live rig, so
# every limit here is what keeps a hostile or mistyped value from hanging, exhausting or
# crashing anything downstream: model.py, the analysis and the C loop only ever see values
# inside these ranges.

# The document.  Pure-Python PyYAML reads about 100-250 KiB/s at worst (one scalar per two
# bytes), so 256 KiB keeps any document under about two seconds; the presets are 2 KiB, and a
# force table of 14 000 points still fits.
MAX_BYTES = 256 * 1024
MAX_SET_BYTES = 64 * 1024      # one --set / ctl set value
# Values (mapping, list and scalar nodes) in one document, counted through aliases: a
# billion-laughs document expands exponentially, and the walk that records each value's line
# stops here instead.  A 256 KiB force table is about 42 000 values.
MAX_NODES = 50_000
MAX_DEPTH = 32   # the schema's deepest key path has 6 parts (operator.force.points[i][j])
MAX_NUMBER_CHARS = 64          # a 2**64 seed has 20 digits; 5000 digits hit Python's int limit
MAX_KEY_CHARS = 200

# Numbers.  Generous for real rigs in any consistent unit system (SI, or the paper's volts),
# and narrow enough that every product the ZOH, the closed-loop matrices and the C loop form
# stays many decades away from float overflow and underflow (k/m <= 2e24 keeps the exact ZOH
# finite at every period the T_max scan visits), and every count fits its integer.
MIN_PERIOD, MAX_PERIOD = 1e-5, 1.0   # s: 100 kHz to 1 Hz
MAX_PERIODS = 10**9                  # duration / period
BIG = 1e12        # gains, masses, damping, stiffness, forces, sensor coefficients, thresholds
SMALL = 1e-12     # smallest mass, gain, time constant, sensitivity, arm (reciprocals taken)
MAX_POSITION = 1e9   # rad (and rad/s for v0): an encoder's home count q0 * counts/rad stays < 2**62
MAX_TIME = 1e9       # s: force-profile times and release
MIN_ALPHA, MAX_ALPHA = 1e-6, 1e6     # position scaling
MIN_CUTOFF = 1e-3                    # Hz, velocity filter
MAX_TRACKING_TIME = 1e4              # s: with period >= 1e-5 s that is <= 1e9 periods (the C limit)
MIN_ENGAGE_VELOCITY, MAX_ENGAGE_VELOCITY = 1e-3, 1e6   # rad/s
MAX_RT_SECONDS = 60.0    # engage_time, max_stall, heartbeat_timeout: longer is no safety setting
MAX_WAIT_SECONDS = 3600.0            # can.lockstep_timeout, can.sdo_timeout
# Delays.  The exact analysis (the gate of analyze, simulate, run and ctl set) is a dense
# eigenvalue problem of size about 2 (d1 + d2) + 12, solved 800-1 500 times for the presets and
# up to about 7 400 times for a lightly damped plant at a long period (more aliasing points to
# scan), so its time grows with the cube of d1 + d2.  Measured on this 2-core VM (one BLAS
# thread, CPU time per eigenvalue problem): 1.1 ms at d1 + d2 = 32, 6 ms at 48, 11 ms at 64;
# a whole analysis of paper-simulation 1.6 s at 33 and 9.6 s at 65, of the light-damping worst
# case 15 s at 32 and 87 s at 64; memory under 160 MB throughout.  32 samples (32 ms at 1 kHz)
# keeps the gate to seconds for real configurations and bounded for any.
MAX_TOTAL_DELAY = 32
MAX_NAME = 64
_NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9._-]*")
MAX_TEXT = 256           # can.interface, can.channel


# ---------------------------------------------------------------------------------------------
# The configuration


@dataclass(frozen=True)
class Plant:
    """One side's motor, m q'' + b q' = tau + f_ext (DESIGN.md)."""

    mass: float
    damping: float
    q0: float = 0.0
    v0: float = 0.0
    # The identified M(s) = gain/(time_constant s + 1), when the file gave it that way: kept so
    # reports and to_dict() speak the user's terms.
    gain: float | None = None
    time_constant: float | None = None

    def to_dict(self) -> dict:
        if self.gain is not None:
            form = {"gain": self.gain, "time_constant": self.time_constant}
        else:
            form = {"mass": self.mass, "damping": self.damping}
        return {**form, "q0": self.q0, "v0": self.v0}


@dataclass(frozen=True)
class Plants:
    master: Plant
    slave: Plant


@dataclass(frozen=True)
class Delay:
    forward: int    # d1, samples master -> slave
    backward: int   # d2, samples slave -> master


@dataclass(frozen=True)
class Controller:
    kp: float
    kv: float
    kd: float
    pe: float
    alpha: float
    delay: Delay
    velocity: str
    filter_cutoff: float | None
    actuation: str
    saturation: float | None


@dataclass(frozen=True)
class ForceProfile:
    """The operator's intended force F*(t)."""

    type: str
    start: float | None = None
    end: float | None = None
    amplitude: float | None = None
    points: tuple[tuple[float, float], ...] = ()

    def breakpoints(self) -> tuple[tuple[float, float], ...]:
        """The profile as a piecewise-linear table, held constant outside its first and last
        points; a repeated time is a jump."""
        if self.type == "step":
            on = ((self.start, 0.0), (self.start, self.amplitude))
            return on if self.end is None else on + ((self.end, self.amplitude), (self.end, 0.0))
        if self.type == "ramp":
            return ((self.start, 0.0), (self.end, self.amplitude))
        if self.type == "table":
            return self.points
        return ((0.0, 0.0),)

    def to_dict(self) -> dict:
        if self.type in ("step", "ramp"):
            return {"type": self.type, "start": self.start, "end": self.end,
                    "amplitude": self.amplitude}
        if self.type == "table":
            return {"type": "table", "points": [list(p) for p in self.points]}
        return {"type": self.type}


@dataclass(frozen=True)
class Operator:
    stiffness: float
    damping: float
    force: ForceProfile = field(default_factory=lambda: ForceProfile("none"))
    # The hand lets go at this time (s): spring, damper and force leave the master.  An
    # operator can let go at any moment, which is why the analysis checks released modes.
    release: float | None = None


@dataclass(frozen=True)
class Wall:
    position: float
    stiffness: float
    damping: float


@dataclass(frozen=True)
class Environment:
    wall: Wall | None
    substeps: int = 10


@dataclass(frozen=True)
class Encoder:
    counts_per_rev: int
    register_bits: int


@dataclass(frozen=True)
class ForceSensor:
    sensitivity: float   # V/N
    arm: float           # m
    noise_std: float = 0.0   # V


@dataclass(frozen=True)
class Sensors:
    encoder: Encoder | None = None
    force: ForceSensor | None = None


@dataclass(frozen=True)
class Limits:
    """Fault thresholds checked every period inside the loop (null: not checked)."""

    position: float | None = None        # |q_meas| rad
    velocity: float | None = None        # |v_est| rad/s
    command: float | None = None         # |tau| before saturation
    tracking_error: float | None = None  # |alpha q_m[k-d1] - q_s[k]| rad ...
    tracking_time: float = 0.1           # ... for longer than this, s
    # while the coupling engages (start, and after a reset) the far side is blended in, never
    # jumped to: the blend is planned at 0.6 x this (rad/s) and holds while the measured
    # master-slave relative speed is over it
    engage_velocity: float = 0.5
    # a reset is refused while any joint's gap |q_s - alpha q_m| is over this (rad): while it
    # engages the slave follows the master's motion shifted by the gap, so the gap bounds how
    # far the slave can be from where the master puts it; the operator brings the handle back
    engage_gap: float = 1.0


OVERRUN_POLICIES = ("skip", "catch_up")


@dataclass(frozen=True)
class RealTime:
    """How `bilateral run` schedules the loop."""

    priority: int = 80              # SCHED_FIFO priority
    cpu: int | None = None          # pin the loop thread to this CPU
    spin_us: float = 0.0            # sleep until this long before the deadline, then spin
    overrun_policy: str = "skip"    # skip the missed periods and re-phase, or catch up
    overrun_limit: int = 10         # consecutive overruns that fault the loop
    # consecutive measured periods over T_max that fault it: the stability guarantee needs
    # the period sustained, and this VM's host pauses stretch a few periods in a row
    period_limit_periods: int = 20
    ring_capacity: int = 65536      # sample records between the loop and the trace writer
    heartbeat_timeout: float = 0.5  # s of supervisor silence that faults the loop
    lock_memory: bool = True        # mlockall
    dma_latency: bool = True        # hold /dev/cpu_dma_latency at 0 while running
    # s over which the coupling ramps in at start and after a reset (longer when
    # limits.engage_velocity needs it)
    engage_time: float = 0.5
    # a wake this late (s) faults the loop: the drives held the last command through it.
    # None: the drive watchdog (can.drive_watchdog_ms) on a bus; none on the sim driver,
    # whose plant stalls with the loop (supervisor.max_stall)
    max_stall: float | None = None


DRIVERS = ("sim", "can")


@dataclass(frozen=True)
class Can:
    """The `can` driver: CANopen drives on a bus python-can opens (docs/can.md, wire protocol)."""

    interface: str = "bilateral"     # python-can interface: bilateral (virtual) | socketcan | ...
    channel: str = "vcan0"
    master_node: int = 1             # node ids; joint j of a side is base + j
    slave_node: int = 2
    tpdo_wait_us: float = 800.0      # real time: longest wait for the TPDOs after SYNC
    lockstep_timeout: float = 2.0    # lock-step: wait this long for a TPDO, then count it missing
    tpdo_missing_limit: int = 3      # consecutive periods a drive may miss before the loop faults
    drive_watchdog_ms: int = 50      # written to the drives (0x2010): no command -> zero, fault
    heartbeat_ms: int = 100          # written to the drives (0x1017)
    sdo_timeout: float = 1.0         # s, per SDO transfer during set-up


@dataclass(frozen=True)
class Config:
    name: str
    period: float
    duration: float
    joints: int
    seed: int
    controller: Controller
    plant: Plants
    operator: Operator
    environment: Environment
    sensors: Sensors
    limits: Limits = field(default_factory=Limits)
    rt: RealTime = field(default_factory=RealTime)
    driver: str = "sim"
    can: Can = field(default_factory=Can)
    # Where it came from, not what it is: two equal configurations from different files compare
    # equal and hash the same.
    source: str = field(default="<dict>", compare=False)

    @property
    def n_periods(self) -> int:
        return round(self.duration / self.period)

    def to_dict(self) -> dict:
        """The configuration as YAML would spell it (without ``source``, which is not part of
        it); ``load_dict(cfg.to_dict()) == cfg``."""
        return {f.name: _plain(getattr(self, f.name)) for f in fields(self) if f.name != "source"}

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None)

    def hash(self) -> str:
        canonical = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"),
                               allow_nan=False)
        return hashlib.sha256(canonical.encode()).hexdigest()[:16]


def _plain(obj: Any) -> Any:
    if hasattr(obj, "to_dict"):
        return obj.to_dict()
    if is_dataclass(obj):
        return {f.name: _plain(getattr(obj, f.name)) for f in fields(obj)}
    return obj


# ---------------------------------------------------------------------------------------------
# Public entry points


def preset_names() -> list[str]:
    return sorted(p.name[: -len(".yaml")] for p in _presets().iterdir()
                  if p.name.endswith(".yaml"))


def load(spec: str, overrides: Sequence[str] = (), *, override_label: str = "--set") -> Config:
    """Load a preset by name, or a YAML file by path, then apply ``--set`` overrides.

    ``override_label`` names the overrides in messages (``--set:2: ...``; the control socket
    passes ``ctl set``)."""
    spec = str(spec)
    if spec in preset_names():
        preset = _presets() / f"{spec}.yaml"
        label, source, name, text = str(preset), f"preset:{spec}", spec, preset.read_text("utf-8")
    else:
        if not _exists(spec) and not _looks_like_path(spec):
            known = preset_names()
            close = difflib.get_close_matches(spec, known, n=1) if len(spec) <= 100 else []
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(spec, 1, "preset",
                              f"unknown preset {_short(spec)}{hint}; known presets: "
                              f"{', '.join(known)}; or give the path of a YAML file")
        text = _read_file(spec)
        label, source, name = spec, spec, _name_from_file(spec)
    data, origins = _parse(text, label)
    return _build(data, origins, overrides, source, name, override_label)


def load_text(text: str, label: str, overrides: Sequence[str] = (), *,
              override_label: str = "--set") -> Config:
    """Validate YAML text (a trace's embedded config, say) with the same bounds as a file;
    errors are located as ``label:line: ...``."""
    if len(text) > MAX_BYTES:
        raise ConfigError(label, 1, "<file>", f"larger than {MAX_BYTES // 1024} KiB")
    data, origins = _parse(text, label)
    return _build(data, origins, overrides, label, _name_from_file(label), override_label)


def load_dict(data: dict, source: str = "<dict>") -> Config:
    """Validate a plain dict as if it were a file; errors carry ``source`` and line 0."""
    origins = _Origins(source, 0)
    if not isinstance(data, dict):
        raise ConfigError(source, 0, "<root>", f"expected a mapping, got {_got(data)}")
    return _build(data, origins, (), source, _name_from_file(source))


def with_overrides(cfg: Config, overrides: Sequence[str], *,
                   override_label: str = "--set") -> Config:
    """``cfg`` with ``key.path=value`` overrides applied and the whole config validated again;
    errors name ``override_label`` and the override's 1-based position."""
    return _build(cfg.to_dict(), _Origins(cfg.source, 0), overrides, cfg.source, cfg.name,
                  override_label)


def _presets():
    return resources.files("bilateral") / "presets"


def _looks_like_path(spec: str) -> bool:
    return "/" in spec or "\\" in spec or spec.endswith((".yaml", ".yml"))


def _exists(spec: str) -> bool:
    try:
        os.stat(spec)
    except (OSError, ValueError):   # ValueError: an embedded NUL
        return False
    return True


def _read_file(spec: str) -> str:
    """The file's text, refusing without blocking anything that is not a regular file of at
    most MAX_BYTES: /dev/zero would fill memory, and a FIFO would block forever."""
    def fail(problem, line=1):
        raise ConfigError(spec, line, "<file>", problem)

    def refuse(mode):
        kind = ("a directory" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode)
                else "a character device" if stat.S_ISCHR(mode) else "a block device"
                if stat.S_ISBLK(mode) else "a socket" if stat.S_ISSOCK(mode) else "not a file")
        fail(f"{kind}, not a regular file; give a YAML file")

    try:
        # stat first, so a device is never even opened; fstat again after the open, in case
        # the path changed in between.  O_NONBLOCK: opening a FIFO must not wait for a writer.
        st = os.stat(spec)
        if not stat.S_ISREG(st.st_mode):
            refuse(st.st_mode)
        fd = os.open(spec, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except OSError as e:
        fail(f"cannot read: {e.strerror or e}")
    except ValueError as e:
        fail(f"cannot read: {e}")
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            refuse(st.st_mode)
        if st.st_size > MAX_BYTES:
            fail(f"{st.st_size} bytes, larger than {MAX_BYTES // 1024} KiB")
        chunks, total = [], 0
        while total <= MAX_BYTES:   # read at most MAX_BYTES + 1: the file may be growing
            chunk = os.read(fd, MAX_BYTES + 1 - total)
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
    except OSError as e:
        fail(f"cannot read: {e.strerror or e}")
    finally:
        os.close(fd)
    raw = b"".join(chunks)
    if len(raw) > MAX_BYTES:
        fail(f"larger than {MAX_BYTES // 1024} KiB")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as e:
        fail(f"not UTF-8 text (byte 0x{raw[e.start]:02x} at offset {e.start})",
             raw.count(b"\n", 0, e.start) + 1)


def _name_from_file(spec: str) -> str:
    """A run name from a file name that passes the name check: the stem, restricted to
    [A-Za-z0-9._-], no leading dot or dash, no '..', at most MAX_NAME characters."""
    stem = Path(spec.replace("\\", "/")).stem if spec else ""
    name = re.sub(r"[^A-Za-z0-9._-]", "_", stem)
    name = re.sub(r"\.{2,}", ".", name).lstrip(".-")[:MAX_NAME]
    return name or "config"


def _build(data: dict, origins: _Origins, overrides: Sequence[str], source: str,
           name: str, override_label: str = "--set") -> Config:
    data = _copy(data, origins)   # overrides must not reach the caller's dict
    _apply_overrides(data, origins, overrides, str(override_label))
    return _config(_Check(origins), data, name, source)


def _copy(v: Any, origins: _Origins) -> Any:
    """A deep copy of plain data, bounded like a YAML document (a dict from a socket or a
    cyclic one must fail as a ConfigError, not as a RecursionError)."""
    # twice the document bound: a config accepted from a file of MAX_NODES values comes back
    # through to_dict() with its defaults filled in, and with_overrides must still take it
    budget = [2 * MAX_NODES]

    def copy(x, path):
        budget[0] -= 1
        if budget[0] < 0 or len(path) > MAX_DEPTH:
            file, line = origins.of_value(path)
            what = (f"nested deeper than {MAX_DEPTH} levels" if len(path) > MAX_DEPTH
                    else f"more than {2 * MAX_NODES} values")
            raise ConfigError(file, line, _dotted(path[:MAX_DEPTH]), what)
        if isinstance(x, dict):
            return {k: copy(y, path + (k,)) for k, y in x.items()}
        if isinstance(x, (list, tuple)):
            return [copy(y, path + (i,)) for i, y in enumerate(x)]
        return x

    return copy(v, ())


# ---------------------------------------------------------------------------------------------
# Reading YAML with positions


class _TooBig(Exception):
    """A document over one of the bounds, found while composing it."""

    def __init__(self, line: int, path: tuple, problem: str):
        super().__init__(line, path, problem)
        self.line, self.path, self.problem = line, path, problem


class _Loader(yaml.SafeLoader):
    """SafeLoader that also reads 1e-3 and 5e2 as floats (YAML 1.1 wants 1.0e-3), and stops
    composing past MAX_DEPTH levels (PyYAML's composer recurses: deep nesting would be a
    RecursionError) or MAX_NODES nodes."""

    def __init__(self, stream):
        super().__init__(stream)
        self._composed = 0
        self._path: list = []

    def compose_node(self, parent, index):
        if parent is None:
            part = None
        elif isinstance(index, yaml.ScalarNode):
            part = index.value
        elif isinstance(index, int):
            part = index
        else:
            part = "<key>"
        if part is not None:
            self._path.append(part)
        try:
            self._composed += 1
            if len(self._path) >= MAX_DEPTH or self._composed > MAX_NODES:
                line = self.peek_event().start_mark.line + 1
                raise _TooBig(line, tuple(self._path),
                              f"nested deeper than {MAX_DEPTH} levels"
                              if len(self._path) >= MAX_DEPTH
                              else f"more than {MAX_NODES} values in the document")
            return super().compose_node(parent, index)
        finally:
            if part is not None:
                self._path.pop()


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)

Key = tuple  # a key path: str for mapping keys, int for list indices
Where = tuple  # (file, line)


class _Origins:
    """Where each value, and each key naming a value, was written, by key path."""

    def __init__(self, file: str, root_line: int):
        self.root: Where = (file, root_line)
        self.values: dict[Key, Where] = {}
        self.keys: dict[Key, Where] = {}

    def of_value(self, path: Key) -> Where:
        return self._lookup(self.values, path)

    def of_key(self, path: Key) -> Where:
        return self._lookup(self.keys, path)

    def _lookup(self, table: dict, path: Key) -> Where:
        # Nothing recorded (a dict's value, or a key that is missing): blame the nearest parent.
        while path:
            if path in table:
                return table[path]
            path = path[:-1]
        return self.root

    def replace(self, path: Key, value: Any, where: Where) -> None:
        for table in (self.values, self.keys):
            for p in [p for p in table if p[: len(path)] == path]:
                del table[p]
        for p, _ in _walk(path, value):
            self.values[p] = self.keys[p] = where


def _walk(path: Key, value: Any):
    yield path, value
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _walk(path + (k,), v)
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _walk(path + (i,), v)


def _parse(text: str, file: str) -> tuple[dict, _Origins]:
    origins = _Origins(file, 1)
    data, root_line = _read_yaml(text, file, origins)
    if not isinstance(data, dict):
        got = "an empty document" if data is None else _got(data)
        raise ConfigError(file, root_line, "<root>", f"expected a mapping, got {got}")
    return data, origins


def _read_yaml(text: str, file: str, origins: _Origins) -> tuple[Any, int]:
    """Parse one YAML document into plain data, filling ``origins``; returns (data, its line)."""
    loader = None
    try:
        loader = _Loader(text)   # the reader already rejects control characters here
        root = loader.get_single_node()
        if root is None:
            return None, 1
        return _Walk(loader, origins).node(root, (), ()), root.start_mark.line + 1
    except _TooBig as e:
        raise ConfigError(file, e.line, _dotted(e.path), e.problem) from None
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        problem = ", ".join(s for s in (e.context, e.problem) if s)
        raise ConfigError(file, mark.line + 1 if mark else 1, "<yaml>",
                          f"invalid YAML: {problem}") from None
    except yaml.YAMLError as e:
        raise ConfigError(file, 1, "<yaml>", f"invalid YAML: {e}") from None
    finally:
        if loader is not None:
            loader.dispose()


_NUMERIC_TAGS = ("tag:yaml.org,2002:int", "tag:yaml.org,2002:float")


class _Walk:
    """Builds plain data from a composed node, recording every node's line on the way.

    Aliases are expanded here (the composer shares the node), so this is where a
    billion-laughs document would cost exponential time and memory: every node visited,
    through aliases too, counts against MAX_NODES, and the key path against MAX_DEPTH."""

    def __init__(self, loader: _Loader, origins: _Origins):
        self.loader, self.origins = loader, origins
        self.file = origins.root[0]
        self.visited = 0

    def node(self, node: yaml.Node, path: Key, enclosing: tuple) -> Any:
        file, line, origins = self.file, node.start_mark.line + 1, self.origins
        if id(node) in enclosing:
            raise ConfigError(file, line, _dotted(path), "an alias may not refer to its own parent")
        self.visited += 1
        if self.visited > MAX_NODES:
            raise ConfigError(file, line, _dotted(path),
                              f"the document expands to more than {MAX_NODES} values (through"
                              " aliases); a configuration needs far fewer")
        if len(path) >= MAX_DEPTH:
            raise ConfigError(file, line, _dotted(path),
                              f"nested deeper than {MAX_DEPTH} levels (through aliases)")
        origins.values[path] = (file, line)
        enclosing += (id(node),)
        if isinstance(node, yaml.MappingNode):
            out: dict = {}
            for key_node, value_node in node.value:
                where = (file, key_node.start_mark.line + 1)
                key = (self.scalar(key_node, path + ("<key>",))
                       if isinstance(key_node, yaml.ScalarNode) else None)
                if not isinstance(key, str):
                    raise ConfigError(*where, _dotted(path + (_got(key),)),
                                      f"keys must be strings, got {_got(key)}")
                if key in out:
                    raise ConfigError(*where, _dotted(path + (key,)),
                                      "duplicate key (first on line "
                                      f"{origins.keys[path + (key,)][1]})")
                origins.keys[path + (key,)] = where
                out[key] = self.node(value_node, path + (key,), enclosing)
            return out
        if isinstance(node, yaml.SequenceNode):
            items = []
            for i, item in enumerate(node.value):
                origins.keys[path + (i,)] = (file, item.start_mark.line + 1)
                items.append(self.node(item, path + (i,), enclosing))
            return items
        return self.scalar(node, path)

    def scalar(self, node: yaml.Node, path: Key) -> Any:
        line = node.start_mark.line + 1
        if node.tag in _NUMERIC_TAGS and len(node.value) > MAX_NUMBER_CHARS:
            # int('1' * 5000) is a ValueError past Python's int-string limit, and 4000 digits
            # would be slow to convert and to print; no parameter needs more than 20
            raise ConfigError(self.file, line, _dotted(path),
                              f"a number of {len(node.value)} characters; at most "
                              f"{MAX_NUMBER_CHARS}")
        try:
            return self.loader.construct_object(node)
        except yaml.YAMLError:
            raise
        except (ValueError, OverflowError, TypeError) as e:   # e.g. the date 2001-02-30
            raise ConfigError(self.file, line, _dotted(path),
                              f"cannot read {_short(node.value)}: {e}") from None


def _apply_overrides(data: dict, origins: _Origins, overrides: Sequence[str],
                     label: str = "--set") -> None:
    for i, text in enumerate(overrides, 1):
        text = str(text)
        key, sep, raw = text.partition("=")
        key = key.strip()
        parts = key.split(".")
        if not sep:
            raise ConfigError(label, i, key or "<empty>",
                              f"expected key.path=value, got {_short(text)}")
        if not all(parts):
            raise ConfigError(label, i, key or "<empty>",
                              f"empty key in {_short(text)}; expected key.path=value")
        if len(key) > MAX_KEY_CHARS or len(parts) >= MAX_DEPTH:
            raise ConfigError(label, i, key, f"a key path of {len(key)} characters and "
                              f"{len(parts)} parts; no key of the schema is that long")
        if len(raw) > MAX_SET_BYTES:
            raise ConfigError(label, i, key, f"a value of {len(raw)} characters; at most "
                              f"{MAX_SET_BYTES // 1024} KiB")
        try:
            value, _ = _read_yaml(raw, label, _Origins(label, i))
        except ConfigError as e:
            raise ConfigError(label, i, key, f"value {_short(raw.strip())}: {e.problem}") from None
        where = (label, i)
        node = data
        for j, part in enumerate(parts[:-1]):
            if node.get(part) is None:
                # Setting inside an absent or null section creates it (wall=null, then wall.x=...).
                node[part] = {}
                origins.replace(tuple(parts[: j + 1]), {}, where)
            elif not isinstance(node[part], dict):
                raise ConfigError(label, i, key,
                                  f"{'.'.join(parts[: j + 1])} is {_got(node[part])}, "
                                  "not a mapping")
            node = node[part]
        node[parts[-1]] = value
        origins.replace(tuple(parts), value, where)


# ---------------------------------------------------------------------------------------------
# Validation


def _dotted(path: Key) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "<root>"


def _short(text: str, limit: int = 40) -> str:
    """repr of a user's text, cut to ``limit`` characters: messages stay one short line."""
    text = repr(text[: limit + 1])
    return text if len(text) <= limit else text[: limit - 4] + "...'"


def _got(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, dict):
        return "a mapping"
    if isinstance(v, (list, tuple)):
        return "a list"
    if isinstance(v, int) and v.bit_length() > 128:
        # repr of a 5000-digit int is a ValueError past Python's int-string limit
        return f"an integer of {v.bit_length()} bits"
    if isinstance(v, str):
        return _short(v)
    try:
        text = repr(v)
    except Exception:  # noqa: BLE001 - a foreign object from load_dict: its repr is not ours
        return f"a {type(v).__name__}"
    return text if len(text) <= 40 else text[:37] + "..."


class _Check:
    """Validators that raise ConfigError located at the offending value."""

    def __init__(self, origins: _Origins):
        self.origins = origins

    def fail(self, path: Key, problem: str, at: Where | None = None) -> NoReturn:
        file, line = at or self.origins.of_value(path)
        raise ConfigError(file, line, _dotted(path), problem)

    def mapping(self, path: Key, value: Any, allowed: Sequence[str], required: Sequence[str] = (),
                context: str = "") -> dict:
        if not isinstance(value, dict):
            self.fail(path, f"expected a mapping, got {_got(value)}")
        for k in value:
            if k not in allowed:
                word = str(k) if isinstance(k, str) else _got(k)
                close = difflib.get_close_matches(word, allowed, n=1) if len(word) <= 100 else []
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                self.fail(path + (word,),
                          f"unknown key{context}{hint}; allowed: {', '.join(allowed)}",
                          at=self.origins.of_key(path + (k,)))
        for k in required:
            if k not in value:
                self.fail(path + (k,), f"missing required key{context}",
                          at=self.origins.of_key(path))
        return value

    def number(self, path: Key, v: Any, *, gt: float | None = None, ge: float | None = None,
               lt: float | None = None, lt_what: str = "", lo: float | None = None,
               hi: float | None = None, unit: str = "") -> float:
        """A finite number; gt/ge/lt say what the quantity means (a mass is > 0), lo/hi what
        the model can compute with (the bounds at the top of this file)."""
        # bool is an int to Python, but `kp: yes` is a typo, not 1.0.
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            self.fail(path, f"expected a number, got {_got(v)}")
        try:
            x = float(v)
        except OverflowError:
            x = math.inf
        if not math.isfinite(x):
            self.fail(path, f"expected a finite number, got {_got(v)}")
        if gt is not None and not x > gt:
            self.fail(path, f"must be > {gt:g}, got {_got(v)}")
        if ge is not None and not x >= ge:
            self.fail(path, f"must be >= {ge:g}, got {_got(v)}")
        if lt is not None and not x < lt:
            self.fail(path, f"must be below {lt_what or f'{lt:g}'}, got {_got(v)}")
        self.within(path, x, lo, hi, unit)
        return x

    def within(self, path: Key, x: float, lo: float | None, hi: float | None, unit: str = "",
               what: str = "", at: Where | None = None) -> None:
        if (lo is None or x >= lo) and (hi is None or x <= hi):
            return
        if lo is not None and hi is not None:
            span = f"between {lo:g} and {hi:g}{unit}"
        else:
            span = f"at least {lo:g}{unit}" if lo is not None else f"at most {hi:g}{unit}"
        self.fail(path, f"{what or 'must be'} {span}, got {x:g}", at=at)

    def integer(self, path: Key, v: Any, lo: int, hi: int, what: str = "an integer",
                over: str = "") -> int:
        """An int in [lo, hi]; ``over`` says why hi is the cap, when that is not obvious."""
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(path, f"expected {what}, got {_got(v)}")
        if not lo <= v <= hi:
            why = f": {over}" if over and v > hi else ""
            self.fail(path, f"must be between {lo} and {hi}, got {_got(v)}{why}")
        return v

    def choice(self, path: Key, v: Any, choices: Sequence[str]) -> str:
        if not isinstance(v, str) or v not in choices:
            close = (difflib.get_close_matches(v, choices, n=1)
                     if isinstance(v, str) and len(v) <= 100 else [])
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            self.fail(path, f"expected one of {', '.join(choices)}, got {_got(v)}{hint}")
        return v

    def text(self, path: Key, v: Any, limit: int = MAX_TEXT) -> str:
        if not isinstance(v, str) or not v:
            self.fail(path, f"expected a non-empty string, got {_got(v)}")
        if len(v) > limit or not v.isprintable():
            self.fail(path, f"expected at most {limit} printable characters, got {_got(v)}")
        return v

    def name(self, path: Key, v: Any) -> str:
        """The run's name names its files ({name}.mcap in the working directory), so it is one
        safe file name: no separator, no '..', no leading dot or dash."""
        if not isinstance(v, str) or not v:
            self.fail(path, f"expected a non-empty string, got {_got(v)}")
        if len(v) > MAX_NAME:
            self.fail(path, f"at most {MAX_NAME} characters, got {len(v)}")
        if not _NAME_RE.fullmatch(v) or ".." in v:
            self.fail(path, "letters, digits, '_', '.' and '-' only, not starting with '.' or "
                      f"'-' and without '..' (it names the trace file), got {_got(v)}")
        return v


def _config(c: _Check, data: dict, default_name: str, source: str) -> Config:
    top = c.mapping((), data, ("name", "period", "duration", "joints", "seed", "controller",
                               "plant", "operator", "environment", "sensors", "limits", "rt",
                               "driver", "can"),
                    ("period", "duration", "controller", "plant", "operator"))
    name = c.name(("name",), top.get("name", default_name))
    period = c.number(("period",), top["period"], gt=0, lo=MIN_PERIOD, hi=MAX_PERIOD, unit=" s")
    duration = c.number(("duration",), top["duration"], gt=0)
    periods = duration / period
    if round(periods) < 1:
        c.fail(("duration",), f"must be at least one period ({period:g} s), got {duration:g}")
    if periods > MAX_PERIODS:
        c.fail(("duration",), f"{duration:g} s is {periods:.3g} periods of {period:g} s; at most "
               f"{MAX_PERIODS:.0e}")
    cfg = Config(
        name=name,
        period=period,
        duration=duration,
        joints=c.integer(("joints",), top.get("joints", 1), 1, _rt.MAX_JOINTS),
        seed=c.integer(("seed",), top.get("seed", 0), 0, 2**64 - 1),
        controller=_controller(c, ("controller",), top["controller"], period),
        plant=_plants(c, ("plant",), top["plant"]),
        operator=_operator(c, ("operator",), top["operator"]),
        environment=_environment(c, ("environment",), top.get("environment", {})),
        sensors=_sensors(c, ("sensors",), top.get("sensors", {})),
        limits=_limits(c, ("limits",), top.get("limits", {}), period),
        rt=_realtime(c, ("rt",), top.get("rt", {}), period),
        driver=c.choice(("driver",), top.get("driver", "sim"), DRIVERS),
        can=_can(c, ("can",), top.get("can", {})),
        source=source,
    )
    if cfg.driver == "can":
        _check_can(c, cfg)
    return cfg


def _can(c: _Check, path: Key, v: Any) -> Can:
    m = c.mapping(path, v, ("interface", "channel", "master_node", "slave_node", "tpdo_wait_us",
                            "lockstep_timeout", "tpdo_missing_limit", "drive_watchdog_ms",
                            "heartbeat_ms", "sdo_timeout"))
    d = Can()

    def get(key):
        return m.get(key, getattr(d, key))

    def seconds(key, hi):
        return c.number(path + (key,), get(key), gt=0, hi=hi, unit=" s")

    return Can(
        interface=c.text(path + ("interface",), get("interface")),
        channel=c.text(path + ("channel",), get("channel")),
        master_node=c.integer(path + ("master_node",), get("master_node"), 1, 127),
        slave_node=c.integer(path + ("slave_node",), get("slave_node"), 1, 127),
        tpdo_wait_us=c.number(path + ("tpdo_wait_us",), get("tpdo_wait_us"), gt=0, hi=1e6,
                              unit=" us"),
        lockstep_timeout=seconds("lockstep_timeout", MAX_WAIT_SECONDS),
        tpdo_missing_limit=c.integer(path + ("tpdo_missing_limit",), get("tpdo_missing_limit"),
                                     1, 10000),
        drive_watchdog_ms=c.integer(path + ("drive_watchdog_ms",), get("drive_watchdog_ms"),
                                    1, 65535),
        heartbeat_ms=c.integer(path + ("heartbeat_ms",), get("heartbeat_ms"), 0, 65535),
        sdo_timeout=seconds("sdo_timeout", MAX_WAIT_SECONDS),
    )


def _check_can(c: _Check, cfg: Config) -> None:
    """What the CAN path cannot do, said before anything opens a bus."""
    ctl = cfg.controller
    if ctl.actuation != "next_sample":
        c.fail(("controller", "actuation"), "driver can: CANopen drives apply a command at the "
               "next SYNC, so set controller.actuation: next_sample")
    if ctl.velocity == "exact":
        c.fail(("controller", "velocity"), "driver can: drives report positions, not true "
               "velocities; use difference or filtered")
    if cfg.sensors.encoder is None or cfg.sensors.force is None:
        c.fail(("sensors",), "driver can: drives report encoder counts and a force reading; "
               "configure sensors.encoder and sensors.force")
    if cfg.rt.max_stall is None and cfg.can.drive_watchdog_ms * 1e-3 < 2 * cfg.period:
        c.fail(("can", "drive_watchdog_ms"), f"must be at least two periods "
               f"({2e3 * cfg.period:g} ms): the drives would trip between two SYNCs, and it is "
               "the loop's stall bound (rt.max_stall)")
    from ..bus.can.protocol import ENCODER_WIRE_BITS

    if cfg.sensors.encoder.register_bits > ENCODER_WIRE_BITS:
        c.fail(("sensors", "encoder", "register_bits"),
               f"driver can: the TPDO carries a {ENCODER_WIRE_BITS}-bit encoder register (its "
               f"top byte echoes the SYNC counter, so a stale TPDO is seen); use at most "
               f"{ENCODER_WIRE_BITS}, got {cfg.sensors.encoder.register_bits}")
    n = cfg.joints
    a = set(range(cfg.can.master_node, cfg.can.master_node + n))
    b = set(range(cfg.can.slave_node, cfg.can.slave_node + n))
    if a & b or max(a | b) > 127:
        c.fail(("can", "slave_node"), f"node ids overlap or pass 127 with {n} joint(s) per side: "
               f"master {sorted(a)}, slave {sorted(b)}")


def _optional_positive(c: _Check, path: Key, v: Any, hi: float = BIG) -> float | None:
    return None if v is None else c.number(path, v, gt=0, hi=hi)


def _limits(c: _Check, path: Key, v: Any, period: float) -> Limits:
    m = c.mapping(path, v, ("position", "velocity", "command", "tracking_error", "tracking_time",
                            "engage_velocity", "engage_gap"))
    return Limits(
        position=_optional_positive(c, path + ("position",), m.get("position")),
        velocity=_optional_positive(c, path + ("velocity",), m.get("velocity")),
        command=_optional_positive(c, path + ("command",), m.get("command")),
        tracking_error=_optional_positive(c, path + ("tracking_error",), m.get("tracking_error")),
        # the loop counts it in periods, in a C int (<= 1e9)
        tracking_time=c.number(path + ("tracking_time",), m.get("tracking_time", 0.1), ge=0,
                               hi=MAX_TRACKING_TIME, unit=" s"),
        engage_velocity=c.number(path + ("engage_velocity",),
                                 m.get("engage_velocity", Limits.engage_velocity), gt=0,
                                 lo=MIN_ENGAGE_VELOCITY, hi=MAX_ENGAGE_VELOCITY, unit=" rad/s"),
        engage_gap=c.number(path + ("engage_gap",), m.get("engage_gap", Limits.engage_gap),
                            gt=0, hi=MAX_POSITION, unit=" rad"),
    )


def _realtime(c: _Check, path: Key, v: Any, period: float) -> RealTime:
    m = c.mapping(path, v, ("priority", "cpu", "spin_us", "overrun_policy", "overrun_limit",
                            "period_limit_periods", "ring_capacity", "heartbeat_timeout",
                            "lock_memory", "dma_latency", "engage_time", "max_stall"))
    d = RealTime()
    cpu = m.get("cpu")

    def flag(key):
        x = m.get(key, getattr(d, key))
        if not isinstance(x, bool):
            c.fail(path + (key,), f"expected true or false, got {_got(x)}")
        return x

    spin = c.number(path + ("spin_us",), m.get("spin_us", d.spin_us), ge=0)
    if spin * 1e-6 >= period:
        c.fail(path + ("spin_us",), f"must be below the period ({period * 1e6:g} us), got {spin:g}")
    ring = c.integer(path + ("ring_capacity",), m.get("ring_capacity", d.ring_capacity),
                     16, 1 << 24)
    if ring & (ring - 1):
        c.fail(path + ("ring_capacity",), f"must be a power of two, got {ring}")
    max_stall = m.get("max_stall")
    return RealTime(
        priority=c.integer(path + ("priority",), m.get("priority", d.priority), 1, 99),
        cpu=None if cpu is None else c.integer(path + ("cpu",), cpu, 0, 4095),
        spin_us=spin,
        overrun_policy=c.choice(path + ("overrun_policy",),
                                m.get("overrun_policy", d.overrun_policy),
                                OVERRUN_POLICIES),
        overrun_limit=c.integer(path + ("overrun_limit",), m.get("overrun_limit", d.overrun_limit),
                                1, 1_000_000),
        period_limit_periods=c.integer(path + ("period_limit_periods",),
                                       m.get("period_limit_periods", d.period_limit_periods),
                                       1, 1_000_000),
        ring_capacity=ring,
        heartbeat_timeout=c.number(path + ("heartbeat_timeout",),
                                   m.get("heartbeat_timeout", d.heartbeat_timeout), gt=0,
                                   hi=MAX_RT_SECONDS, unit=" s"),
        lock_memory=flag("lock_memory"),
        dma_latency=flag("dma_latency"),
        engage_time=c.number(path + ("engage_time",), m.get("engage_time", d.engage_time), ge=0,
                             hi=MAX_RT_SECONDS, unit=" s"),
        max_stall=None if max_stall is None else _max_stall(c, path, max_stall, period),
    )


def _max_stall(c: _Check, path: Key, v: Any, period: float) -> float:
    x = c.number(path + ("max_stall",), v, gt=0, hi=MAX_RT_SECONDS, unit=" s")
    if x < 2 * period:
        # the loop compares the gap between wakes, one period when all is well: below two
        # periods ordinary wake jitter would fault it
        c.fail(path + ("max_stall",), f"must be at least two periods ({2 * period:g} s), "
               f"got {x:g}")
    return x


def _controller(c: _Check, path: Key, v: Any, period: float) -> Controller:
    m = c.mapping(path, v, ("kp", "kv", "kd", "pe", "alpha", "delay", "velocity", "filter_cutoff",
                            "actuation", "saturation"),
                  ("kp", "kv", "kd", "pe", "delay", "velocity", "actuation"))
    gains = {k: c.number(path + (k,), m[k], ge=0, hi=BIG) for k in ("kp", "kv", "kd", "pe")}
    alpha = c.number(path + ("alpha",), m.get("alpha", 1.0), gt=0, lo=MIN_ALPHA, hi=MAX_ALPHA)

    d = c.mapping(path + ("delay",), m["delay"], ("forward", "backward"), ("forward", "backward"))
    delay = Delay(*(c.integer(path + ("delay", k), d[k], 0, MAX_TOTAL_DELAY,
                              "a whole number of samples", _DELAY_CAP)
                    for k in ("forward", "backward")))
    if delay.forward + delay.backward > MAX_TOTAL_DELAY:
        # blame the longer one: that is the one a --set made too long
        key = "forward" if delay.forward >= delay.backward else "backward"
        c.fail(path + ("delay", key),
               f"forward + backward = {delay.forward} + {delay.backward} samples; {_DELAY_CAP}")

    velocity = c.choice(path + ("velocity",), m["velocity"], VELOCITY_MODES)
    cutoff = m.get("filter_cutoff")
    if velocity == "filtered":
        if cutoff is None:
            # Blame the line that asked for filtering: it may be a --set.
            c.fail(path + ("filter_cutoff",), "required when velocity is 'filtered'",
                   at=c.origins.of_value(path + ("velocity",)))
        nyquist = 1 / (2 * period)
        cutoff = c.number(path + ("filter_cutoff",), cutoff, gt=0, lt=nyquist,
                          lt_what=f"the Nyquist rate 1/(2*period) = {nyquist:g} Hz",
                          lo=MIN_CUTOFF, unit=" Hz")
    elif cutoff is not None:
        c.fail(path + ("filter_cutoff",),
               f"only allowed when velocity is 'filtered' (velocity is {velocity!r}); remove it or"
               " set it to null")

    actuation = c.choice(path + ("actuation",), m["actuation"], ACTUATION_MODES)
    saturation = m.get("saturation")
    if saturation is not None:
        saturation = c.number(path + ("saturation",), saturation, gt=0, hi=BIG)
    return Controller(**gains, alpha=alpha, delay=delay, velocity=velocity, filter_cutoff=cutoff,
                      actuation=actuation, saturation=saturation)


_DELAY_CAP = (f"the cap on forward + backward is {MAX_TOTAL_DELAY} samples, where the stability "
              "gate's exact analysis takes seconds (its cost grows with the cube of the delay)")

_TRANSFER_FORM = ("gain", "time_constant")
_PHYSICAL_FORM = ("mass", "damping")


def _plants(c: _Check, path: Key, v: Any) -> Plants:
    m = c.mapping(path, v, ("master", "slave"), ("master", "slave"))
    return Plants(_plant(c, path + ("master",), m["master"]),
                  _plant(c, path + ("slave",), m["slave"]))


def _plant(c: _Check, path: Key, v: Any) -> Plant:
    m = c.mapping(path, v, (*_TRANSFER_FORM, *_PHYSICAL_FORM, "q0", "v0"))
    transfer = [k for k in m if k in _TRANSFER_FORM]
    physical = [k for k in m if k in _PHYSICAL_FORM]
    either = "give either gain and time_constant, or mass and damping"
    if transfer and physical:
        keys = list(m)
        second = max(transfer[0], physical[0], key=keys.index)
        c.fail(path + (second,), f"{either}, not both", at=c.origins.of_key(path + (second,)))
    form = _TRANSFER_FORM if transfer else _PHYSICAL_FORM if physical else None
    if form is None:
        c.fail(path, f"missing plant parameters: {either}", at=c.origins.of_key(path))
    for k in form:
        if k not in m:
            c.fail(path + (k,), f"missing required key ({' and '.join(form)} go together)",
                   at=c.origins.of_key(path))
    q0 = c.number(path + ("q0",), m.get("q0", 0.0), lo=-MAX_POSITION, hi=MAX_POSITION,
                  unit=" rad")
    v0 = c.number(path + ("v0",), m.get("v0", 0.0), lo=-MAX_POSITION, hi=MAX_POSITION,
                  unit=" rad/s")
    if form is _TRANSFER_FORM:
        gain = c.number(path + ("gain",), m["gain"], gt=0, lo=SMALL, hi=BIG)
        tau = c.number(path + ("time_constant",), m["time_constant"], gt=0, lo=SMALL, hi=BIG,
                       unit=" s")
        mass = tau / gain   # damping 1/gain is in range with the gain
        c.within(path + ("time_constant",), mass, SMALL, BIG,
                 what="time_constant/gain (the mass) must be")
        return Plant(mass=mass, damping=1 / gain, q0=q0, v0=v0, gain=gain, time_constant=tau)
    return Plant(mass=c.number(path + ("mass",), m["mass"], gt=0, lo=SMALL, hi=BIG),
                 damping=c.number(path + ("damping",), m["damping"], ge=0, hi=BIG), q0=q0, v0=v0)


def _operator(c: _Check, path: Key, v: Any) -> Operator:
    m = c.mapping(path, v, ("stiffness", "damping", "force", "release"), ("stiffness", "damping"))
    release = m.get("release")
    return Operator(stiffness=c.number(path + ("stiffness",), m["stiffness"], ge=0, hi=BIG),
                    damping=c.number(path + ("damping",), m["damping"], ge=0, hi=BIG),
                    force=_force(c, path + ("force",), m.get("force", {"type": "none"})),
                    release=None if release is None else c.number(
                        path + ("release",), release, ge=0, hi=MAX_TIME, unit=" s"))


_FORCE_KEYS = {
    "none": ("type",),
    "step": ("type", "start", "end", "amplitude"),
    "ramp": ("type", "start", "end", "amplitude"),
    "table": ("type", "points"),
}
_FORCE_REQUIRED = {
    "none": ("type",),
    "step": ("type", "start", "amplitude"),
    "ramp": ("type", "start", "end", "amplitude"),
    "table": ("type", "points"),
}


def _force(c: _Check, path: Key, v: Any) -> ForceProfile:
    m = c.mapping(path, v, ("type", "start", "end", "amplitude", "points"), ("type",))
    kind = c.choice(path + ("type",), m["type"], FORCE_TYPES)
    c.mapping(path, m, _FORCE_KEYS[kind], _FORCE_REQUIRED[kind], f" for type {kind!r}")

    def time(p, x):
        return c.number(p, x, ge=0, hi=MAX_TIME, unit=" s")

    def force(p, x):
        return c.number(p, x, lo=-BIG, hi=BIG)

    if kind in ("step", "ramp"):
        start = time(path + ("start",), m["start"])
        amplitude = force(path + ("amplitude",), m["amplitude"])
        end = m.get("end")
        if end is not None:
            end = c.number(path + ("end",), end, hi=MAX_TIME, unit=" s")
            if not end > start:
                c.fail(path + ("end",), f"must be after start ({start:g}), got {end:g}")
        return ForceProfile(kind, start=start, end=end, amplitude=amplitude)
    if kind == "table":
        pts = m["points"]
        if not isinstance(pts, (list, tuple)) or not pts:
            c.fail(path + ("points",),
                   f"expected a non-empty list of [time, force] pairs, got {_got(pts)}")
        points = []
        for i, p in enumerate(pts):
            pp = path + ("points", i)
            if not isinstance(p, (list, tuple)) or len(p) != 2:
                c.fail(pp, f"expected a [time, force] pair, got {_got(p)}")
            t = time(pp + (0,), p[0])
            if points and t < points[-1][0]:
                c.fail(pp + (0,), f"times must not decrease: {t:g} after {points[-1][0]:g}")
            points.append((t, force(pp + (1,), p[1])))
        return ForceProfile("table", points=tuple(points))
    return ForceProfile("none")


def _environment(c: _Check, path: Key, v: Any) -> Environment:
    m = c.mapping(path, v, ("wall", "substeps"))
    wall = m.get("wall")
    if wall is not None:
        wp = path + ("wall",)
        w = c.mapping(wp, wall, ("position", "stiffness", "damping"),
                      ("position", "stiffness", "damping"))
        wall = Wall(position=c.number(wp + ("position",), w["position"], lo=-MAX_POSITION,
                                      hi=MAX_POSITION, unit=" rad"),
                    stiffness=c.number(wp + ("stiffness",), w["stiffness"], ge=0, hi=BIG),
                    damping=c.number(wp + ("damping",), w["damping"], ge=0, hi=BIG))
    return Environment(wall=wall, substeps=c.integer(path + ("substeps",), m.get("substeps", 10),
                                                     1, _rt.MAX_SUBSTEPS))


def _sensors(c: _Check, path: Key, v: Any) -> Sensors:
    m = c.mapping(path, v, ("encoder", "force"))
    encoder = m.get("encoder")
    if encoder is not None:
        ep = path + ("encoder",)
        e = c.mapping(ep, encoder, ("counts_per_rev", "register_bits"),
                      ("counts_per_rev", "register_bits"))
        # The C core keeps counts in 32-bit registers.
        encoder = Encoder(counts_per_rev=c.integer(ep + ("counts_per_rev",), e["counts_per_rev"],
                                                   1, 2**31 - 1),
                          register_bits=c.integer(ep + ("register_bits",), e["register_bits"],
                                                  _rt.MIN_REGISTER_BITS, _rt.MAX_REGISTER_BITS))
    force = m.get("force")
    if force is not None:
        fp = path + ("force",)
        f = c.mapping(fp, force, ("sensitivity", "arm", "noise_std"), ("sensitivity", "arm"))
        force = ForceSensor(
            sensitivity=c.number(fp + ("sensitivity",), f["sensitivity"], gt=0, lo=SMALL, hi=BIG),
            arm=c.number(fp + ("arm",), f["arm"], gt=0, lo=SMALL, hi=BIG),
            noise_std=c.number(fp + ("noise_std",), f.get("noise_std", 0.0), ge=0, hi=BIG))
    return Sensors(encoder=encoder, force=force)
