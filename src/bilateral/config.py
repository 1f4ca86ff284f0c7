"""Configuration: YAML files and presets -> validated, frozen dataclasses.

Every raw value remembers where it was written (file and line, or which ``--set``), so any
problem is reported as one line ``file:line: key.path: problem`` that an editor can jump to.
The model behind the fields is in DESIGN.md; the presets in ``presets/`` are worked examples.
"""

from __future__ import annotations

import difflib
import hashlib
import json
import math
import re
from dataclasses import dataclass, field, fields, is_dataclass
from importlib import resources
from pathlib import Path
from typing import Any, NoReturn, Sequence

import yaml

from .errors import ConfigError

__all__ = [
    "ConfigError", "Plant", "Plants", "Delay", "Controller", "ForceProfile", "Operator", "Wall",
    "Environment", "Encoder", "ForceSensor", "Sensors", "Config",
    "preset_names", "load", "load_dict", "with_overrides",
]

VELOCITY_MODES = ("exact", "difference", "filtered")
ACTUATION_MODES = ("immediate", "next_sample")
FORCE_TYPES = ("none", "step", "ramp", "table")
MAX_DELAY = 10_000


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
    # while the coupling engages (start, and after a reset) no joint's master-slave relative
    # speed may exceed this, rad/s: a far side that moved away is blended in, never jumped to
    engage_velocity: float = 0.5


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
    # None: the drive watchdog (can.drive_watchdog_ms)
    max_stall: float | None = None


DRIVERS = ("sim", "can")


@dataclass(frozen=True)
class Can:
    """The `can` driver: CANopen drives on a bus python-can opens (README, wire protocol)."""

    interface: str = "bilateral"     # python-can interface: bilateral (virtual) | socketcan | ...
    channel: str = "vcan0"
    master_node: int = 1             # node ids; joint j of a side is base + j
    slave_node: int = 2
    tpdo_wait_us: float = 800.0      # real time: longest wait for the TPDOs after SYNC
    lockstep_timeout: float = 2.0    # lock-step: how long to wait for a TPDO before counting it missing
    tpdo_missing_limit: int = 3      # consecutive periods a drive may miss before the loop faults
    drive_watchdog_ms: int = 50      # written to the drives (0x2010): command missing -> zero, fault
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


def load(spec: str, overrides: Sequence[str] = ()) -> Config:
    """Load a preset by name, or a YAML file by path, then apply ``--set`` overrides."""
    spec = str(spec)
    if spec in preset_names():
        preset = _presets() / f"{spec}.yaml"
        label, source, name, text = str(preset), f"preset:{spec}", spec, preset.read_text("utf-8")
    else:
        path = Path(spec)
        if not path.exists() and not _looks_like_path(spec):
            known = preset_names()
            close = difflib.get_close_matches(spec, known, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(spec, 1, "preset",
                              f"unknown preset {spec!r}{hint}; known presets: {', '.join(known)};"
                              " or give the path of a YAML file")
        try:
            text = path.read_text("utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise ConfigError(spec, 1, "<file>", f"cannot read: {getattr(e, 'strerror', None) or e}")
        label, source, name = spec, spec, path.stem
    data, origins = _parse(text, label)
    return _build(data, origins, overrides, source, name)


def load_dict(data: dict, source: str = "<dict>") -> Config:
    """Validate a plain dict as if it were a file; errors carry ``source`` and line 0."""
    origins = _Origins(source, 0)
    if not isinstance(data, dict):
        raise ConfigError(source, 0, "<root>", f"expected a mapping, got {_got(data)}")
    return _build(data, origins, (), source, Path(source).stem)


def with_overrides(cfg: Config, overrides: Sequence[str]) -> Config:
    return _build(cfg.to_dict(), _Origins(cfg.source, 0), overrides, cfg.source, cfg.name)


def _presets():
    return resources.files("bilateral") / "presets"


def _looks_like_path(spec: str) -> bool:
    return "/" in spec or "\\" in spec or spec.endswith((".yaml", ".yml"))


def _build(data: dict, origins: _Origins, overrides: Sequence[str], source: str,
           name: str) -> Config:
    data = _copy(data)   # overrides must not reach the caller's dict
    _apply_overrides(data, origins, overrides)
    return _config(_Check(origins), data, name, source)


def _copy(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _copy(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_copy(x) for x in v]
    return v


# ---------------------------------------------------------------------------------------------
# Reading YAML with positions


class _Loader(yaml.SafeLoader):
    """SafeLoader that also reads 1e-3 and 5e2 as floats (YAML 1.1 wants 1.0e-3)."""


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
        return _from_node(loader, root, (), origins, ()), root.start_mark.line + 1
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        problem = ", ".join(s for s in (e.context, e.problem) if s)
        raise ConfigError(file, mark.line + 1 if mark else 1, "<yaml>", f"invalid YAML: {problem}")
    except yaml.YAMLError as e:
        raise ConfigError(file, 1, "<yaml>", f"invalid YAML: {e}")
    finally:
        if loader is not None:
            loader.dispose()


def _from_node(loader: _Loader, node: yaml.Node, path: Key, origins: _Origins,
               enclosing: tuple) -> Any:
    """Build plain data from a composed node, recording every node's line on the way."""
    file, line = origins.root[0], node.start_mark.line + 1
    if id(node) in enclosing:
        raise ConfigError(file, line, _dotted(path), "an alias may not refer to its own parent")
    origins.values[path] = (file, line)
    enclosing += (id(node),)
    if isinstance(node, yaml.MappingNode):
        out: dict = {}
        for key_node, value_node in node.value:
            key = loader.construct_object(key_node) if isinstance(key_node, yaml.ScalarNode) else None
            where = (file, key_node.start_mark.line + 1)
            if not isinstance(key, str):
                raise ConfigError(*where, _dotted(path + (str(key),)),
                                  f"keys must be strings, got {_got(key)}")
            if key in out:
                raise ConfigError(*where, _dotted(path + (key,)),
                                  f"duplicate key (first on line {origins.keys[path + (key,)][1]})")
            origins.keys[path + (key,)] = where
            out[key] = _from_node(loader, value_node, path + (key,), origins, enclosing)
        return out
    if isinstance(node, yaml.SequenceNode):
        items = []
        for i, item in enumerate(node.value):
            origins.keys[path + (i,)] = (file, item.start_mark.line + 1)
            items.append(_from_node(loader, item, path + (i,), origins, enclosing))
        return items
    return loader.construct_object(node)


def _apply_overrides(data: dict, origins: _Origins, overrides: Sequence[str]) -> None:
    for i, text in enumerate(overrides, 1):
        key, sep, raw = str(text).partition("=")
        key = key.strip()
        parts = key.split(".")
        if not sep:
            raise ConfigError("--set", i, key or "<empty>", f"expected key.path=value, got {text!r}")
        if not all(parts):
            raise ConfigError("--set", i, key or "<empty>",
                              f"empty key in {text!r}; expected key.path=value")
        try:
            value, _ = _read_yaml(raw, "--set", _Origins("--set", i))
        except ConfigError as e:
            raise ConfigError("--set", i, key, f"value {raw.strip()!r}: {e.problem}") from None
        where = ("--set", i)
        node = data
        for j, part in enumerate(parts[:-1]):
            if node.get(part) is None:
                # Setting inside an absent or null section creates it (wall=null, then wall.x=...).
                node[part] = {}
                origins.replace(tuple(parts[: j + 1]), {}, where)
            elif not isinstance(node[part], dict):
                raise ConfigError("--set", i, key,
                                  f"{'.'.join(parts[: j + 1])} is {_got(node[part])}, not a mapping")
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


def _got(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, dict):
        return "a mapping"
    if isinstance(v, (list, tuple)):
        return "a list"
    text = repr(v)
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
                close = difflib.get_close_matches(str(k), allowed, n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                self.fail(path + (str(k),),
                          f"unknown key{context}{hint}; allowed: {', '.join(allowed)}",
                          at=self.origins.of_key(path + (k,)))
        for k in required:
            if k not in value:
                self.fail(path + (k,), f"missing required key{context}", at=self.origins.of_key(path))
        return value

    def number(self, path: Key, v: Any, *, gt: float | None = None, ge: float | None = None,
               lt: float | None = None, lt_what: str = "") -> float:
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
            self.fail(path, f"must be > {gt:g}, got {v!r}")
        if ge is not None and not x >= ge:
            self.fail(path, f"must be >= {ge:g}, got {v!r}")
        if lt is not None and not x < lt:
            self.fail(path, f"must be below {lt_what or f'{lt:g}'}, got {v!r}")
        return x

    def integer(self, path: Key, v: Any, lo: int, hi: int, what: str = "an integer") -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(path, f"expected {what}, got {_got(v)}")
        if not lo <= v <= hi:
            self.fail(path, f"must be between {lo} and {hi}, got {v}")
        return v

    def choice(self, path: Key, v: Any, choices: Sequence[str]) -> str:
        if not isinstance(v, str) or v not in choices:
            close = difflib.get_close_matches(v, choices, n=1) if isinstance(v, str) else []
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            self.fail(path, f"expected one of {', '.join(choices)}, got {_got(v)}{hint}")
        return v


def _config(c: _Check, data: dict, default_name: str, source: str) -> Config:
    top = c.mapping((), data, ("name", "period", "duration", "joints", "seed", "controller",
                               "plant", "operator", "environment", "sensors", "limits", "rt",
                               "driver", "can"),
                    ("period", "duration", "controller", "plant", "operator"))
    name = top.get("name", default_name)
    if not isinstance(name, str) or not name:
        c.fail(("name",), f"expected a non-empty string, got {_got(name)}")
    period = c.number(("period",), top["period"], gt=0)
    duration = c.number(("duration",), top["duration"], gt=0)
    if round(duration / period) < 1:
        c.fail(("duration",), f"must be at least one period ({period:g} s), got {duration:g}")
    cfg = Config(
        name=name,
        period=period,
        duration=duration,
        joints=c.integer(("joints",), top.get("joints", 1), 1, 16),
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

    def text(key):
        x = m.get(key, getattr(d, key))
        if not isinstance(x, str) or not x:
            c.fail(path + (key,), f"expected a non-empty string, got {_got(x)}")
        return x

    out = Can(
        interface=text("interface"), channel=text("channel"),
        master_node=c.integer(path + ("master_node",), m.get("master_node", d.master_node), 1, 127),
        slave_node=c.integer(path + ("slave_node",), m.get("slave_node", d.slave_node), 1, 127),
        tpdo_wait_us=c.number(path + ("tpdo_wait_us",), m.get("tpdo_wait_us", d.tpdo_wait_us), gt=0),
        lockstep_timeout=c.number(path + ("lockstep_timeout",),
                                  m.get("lockstep_timeout", d.lockstep_timeout), gt=0),
        tpdo_missing_limit=c.integer(path + ("tpdo_missing_limit",),
                                     m.get("tpdo_missing_limit", d.tpdo_missing_limit), 1, 10000),
        drive_watchdog_ms=c.integer(path + ("drive_watchdog_ms",),
                                    m.get("drive_watchdog_ms", d.drive_watchdog_ms), 1, 65535),
        heartbeat_ms=c.integer(path + ("heartbeat_ms",), m.get("heartbeat_ms", d.heartbeat_ms),
                               0, 65535),
        sdo_timeout=c.number(path + ("sdo_timeout",), m.get("sdo_timeout", d.sdo_timeout), gt=0),
    )
    return out


def _check_can(c: _Check, cfg: "Config") -> None:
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
    n = cfg.joints
    a = set(range(cfg.can.master_node, cfg.can.master_node + n))
    b = set(range(cfg.can.slave_node, cfg.can.slave_node + n))
    if a & b or max(a | b) > 127:
        c.fail(("can", "slave_node"), f"node ids overlap or pass 127 with {n} joint(s) per side: "
               f"master {sorted(a)}, slave {sorted(b)}")


def _optional_positive(c: _Check, path: Key, v: Any) -> float | None:
    return None if v is None else c.number(path, v, gt=0)


def _limits(c: _Check, path: Key, v: Any, period: float) -> Limits:
    m = c.mapping(path, v, ("position", "velocity", "command", "tracking_error", "tracking_time",
                            "engage_velocity"))
    return Limits(
        position=_optional_positive(c, path + ("position",), m.get("position")),
        velocity=_optional_positive(c, path + ("velocity",), m.get("velocity")),
        command=_optional_positive(c, path + ("command",), m.get("command")),
        tracking_error=_optional_positive(c, path + ("tracking_error",), m.get("tracking_error")),
        tracking_time=c.number(path + ("tracking_time",), m.get("tracking_time", 0.1), ge=0),
        engage_velocity=c.number(path + ("engage_velocity",),
                                 m.get("engage_velocity", Limits.engage_velocity), gt=0),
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
    ring = c.integer(path + ("ring_capacity",), m.get("ring_capacity", d.ring_capacity), 16, 1 << 24)
    if ring & (ring - 1):
        c.fail(path + ("ring_capacity",), f"must be a power of two, got {ring}")
    return RealTime(
        priority=c.integer(path + ("priority",), m.get("priority", d.priority), 1, 99),
        cpu=None if cpu is None else c.integer(path + ("cpu",), cpu, 0, 4095),
        spin_us=spin,
        overrun_policy=c.choice(path + ("overrun_policy",), m.get("overrun_policy", d.overrun_policy),
                                OVERRUN_POLICIES),
        overrun_limit=c.integer(path + ("overrun_limit",), m.get("overrun_limit", d.overrun_limit),
                                1, 1_000_000),
        period_limit_periods=c.integer(path + ("period_limit_periods",),
                                       m.get("period_limit_periods", d.period_limit_periods),
                                       1, 1_000_000),
        ring_capacity=ring,
        heartbeat_timeout=c.number(path + ("heartbeat_timeout",),
                                   m.get("heartbeat_timeout", d.heartbeat_timeout), gt=0),
        lock_memory=flag("lock_memory"),
        dma_latency=flag("dma_latency"),
        engage_time=c.number(path + ("engage_time",), m.get("engage_time", d.engage_time), ge=0),
        max_stall=_optional_positive(c, path + ("max_stall",), m.get("max_stall")),
    )


def _controller(c: _Check, path: Key, v: Any, period: float) -> Controller:
    m = c.mapping(path, v, ("kp", "kv", "kd", "pe", "alpha", "delay", "velocity", "filter_cutoff",
                            "actuation", "saturation"),
                  ("kp", "kv", "kd", "pe", "delay", "velocity", "actuation"))
    gains = {k: c.number(path + (k,), m[k], ge=0) for k in ("kp", "kv", "kd", "pe")}
    alpha = c.number(path + ("alpha",), m.get("alpha", 1.0), gt=0)

    d = c.mapping(path + ("delay",), m["delay"], ("forward", "backward"), ("forward", "backward"))
    delay = Delay(*(c.integer(path + ("delay", k), d[k], 0, MAX_DELAY, "a whole number of samples")
                    for k in ("forward", "backward")))

    velocity = c.choice(path + ("velocity",), m["velocity"], VELOCITY_MODES)
    cutoff = m.get("filter_cutoff")
    if velocity == "filtered":
        if cutoff is None:
            # Blame the line that asked for filtering: it may be a --set.
            c.fail(path + ("filter_cutoff",), "required when velocity is 'filtered'",
                   at=c.origins.of_value(path + ("velocity",)))
        nyquist = 1 / (2 * period)
        cutoff = c.number(path + ("filter_cutoff",), cutoff, gt=0, lt=nyquist,
                          lt_what=f"the Nyquist rate 1/(2*period) = {nyquist:g} Hz")
    elif cutoff is not None:
        c.fail(path + ("filter_cutoff",),
               f"only allowed when velocity is 'filtered' (velocity is {velocity!r}); remove it or"
               " set it to null")

    actuation = c.choice(path + ("actuation",), m["actuation"], ACTUATION_MODES)
    saturation = m.get("saturation")
    if saturation is not None:
        saturation = c.number(path + ("saturation",), saturation, gt=0)
    return Controller(**gains, alpha=alpha, delay=delay, velocity=velocity, filter_cutoff=cutoff,
                      actuation=actuation, saturation=saturation)


_TRANSFER_FORM = ("gain", "time_constant")
_PHYSICAL_FORM = ("mass", "damping")


def _plants(c: _Check, path: Key, v: Any) -> Plants:
    m = c.mapping(path, v, ("master", "slave"), ("master", "slave"))
    return Plants(_plant(c, path + ("master",), m["master"]), _plant(c, path + ("slave",), m["slave"]))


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
    q0 = c.number(path + ("q0",), m.get("q0", 0.0))
    v0 = c.number(path + ("v0",), m.get("v0", 0.0))
    if form is _TRANSFER_FORM:
        gain = c.number(path + ("gain",), m["gain"], gt=0)
        tau = c.number(path + ("time_constant",), m["time_constant"], gt=0)
        return Plant(mass=tau / gain, damping=1 / gain, q0=q0, v0=v0, gain=gain, time_constant=tau)
    return Plant(mass=c.number(path + ("mass",), m["mass"], gt=0),
                 damping=c.number(path + ("damping",), m["damping"], ge=0), q0=q0, v0=v0)


def _operator(c: _Check, path: Key, v: Any) -> Operator:
    m = c.mapping(path, v, ("stiffness", "damping", "force", "release"), ("stiffness", "damping"))
    release = m.get("release")
    return Operator(stiffness=c.number(path + ("stiffness",), m["stiffness"], ge=0),
                    damping=c.number(path + ("damping",), m["damping"], ge=0),
                    force=_force(c, path + ("force",), m.get("force", {"type": "none"})),
                    release=None if release is None else c.number(path + ("release",), release, ge=0))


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
    if kind in ("step", "ramp"):
        start = c.number(path + ("start",), m["start"], ge=0)
        amplitude = c.number(path + ("amplitude",), m["amplitude"])
        end = m.get("end")
        if end is not None:
            end = c.number(path + ("end",), end)
            if not end > start:
                c.fail(path + ("end",), f"must be after start ({start:g}), got {end:g}")
        return ForceProfile(kind, start=start, end=end, amplitude=amplitude)
    if kind == "table":
        pts = m["points"]
        if not isinstance(pts, (list, tuple)) or not pts:
            c.fail(path + ("points",), f"expected a non-empty list of [time, force] pairs, got {_got(pts)}")
        points = []
        for i, p in enumerate(pts):
            pp = path + ("points", i)
            if not isinstance(p, (list, tuple)) or len(p) != 2:
                c.fail(pp, f"expected a [time, force] pair, got {_got(p)}")
            t = c.number(pp + (0,), p[0], ge=0)
            if points and t < points[-1][0]:
                c.fail(pp + (0,), f"times must not decrease: {t:g} after {points[-1][0]:g}")
            points.append((t, c.number(pp + (1,), p[1])))
        return ForceProfile("table", points=tuple(points))
    return ForceProfile("none")


def _environment(c: _Check, path: Key, v: Any) -> Environment:
    m = c.mapping(path, v, ("wall", "substeps"))
    wall = m.get("wall")
    if wall is not None:
        wp = path + ("wall",)
        w = c.mapping(wp, wall, ("position", "stiffness", "damping"),
                      ("position", "stiffness", "damping"))
        wall = Wall(position=c.number(wp + ("position",), w["position"]),
                    stiffness=c.number(wp + ("stiffness",), w["stiffness"], ge=0),
                    damping=c.number(wp + ("damping",), w["damping"], ge=0))
    return Environment(wall=wall, substeps=c.integer(path + ("substeps",), m.get("substeps", 10), 1, 1000))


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
                          register_bits=c.integer(ep + ("register_bits",), e["register_bits"], 2, 32))
    force = m.get("force")
    if force is not None:
        fp = path + ("force",)
        f = c.mapping(fp, force, ("sensitivity", "arm", "noise_std"), ("sensitivity", "arm"))
        force = ForceSensor(sensitivity=c.number(fp + ("sensitivity",), f["sensitivity"], gt=0),
                            arm=c.number(fp + ("arm",), f["arm"], gt=0),
                            noise_std=c.number(fp + ("noise_std",), f.get("noise_std", 0.0), ge=0))
    return Sensors(encoder=encoder, force=force)
