"""Configuration: YAML files and presets -> validated, frozen dataclasses.

Every raw value remembers where it was written (file and line, or which ``--set``), so any
problem is reported as one line ``file:line: key.path: problem`` that an editor can jump to.
The model behind the fields is in DESIGN.md; the presets in ``presets/`` are worked examples.

Input is bounded before anything else sees it: only regular files of at most 256 KiB, read
without blocking; YAML at most 32 levels deep and 50 000 values, aliases expanded; numbers of
at most 64 characters and in the ranges the model, the analysis and the C loop compute with;
d1 + d2 <= 32 samples; run names that are safe file names.

The package, in the order a configuration goes through it:

- ``loading``      the entry points: load (a preset or a file), load_text, load_dict,
                   with_overrides, preset_names
- ``yaml_source``  the bounded file read, and YAML parsed with the line of every value; the
                   bounds on the document (MAX_BYTES, MAX_SET_BYTES, MAX_NODES, MAX_DEPTH)
- ``origins``      where each value was written, by key path
- ``overrides``    ``--set key.path=value`` applied to the data, recorded in the origins
- ``schema``       the dataclasses, and the one declaration of each default and range
- ``checks``       a Config built from the data section by section, with the cross-field checks
- ``rig_checks``   the sections about running on a rig: limits, rt, can, ethercat (and what
                   driver can and driver ethercat need)
- ``validators``   the check of one value (number, integer, choice, mapping, text, name)
- ``messages``     how a message names a key path and quotes a user's value

This module is the public API; names with a leading underscore are the package's own.
"""

from __future__ import annotations

from ..errors import ConfigError
from .loading import _presets as _presets
from .loading import load, load_dict, load_text, preset_names, with_overrides
from .schema import (
    ACTUATION_MODES,
    BIG,
    COUNTS_PER_REV_RANGE,
    CPU_RANGE,
    DEFAULT_ALPHA,
    DEFAULT_JOINTS,
    DEFAULT_SEED,
    DELAY_RANGE,
    DRIVE_WATCHDOG_MS_RANGE,
    DRIVERS,
    FORCE_TYPES,
    HEARTBEAT_MS_RANGE,
    JOINTS_RANGE,
    MAX_ALPHA,
    MAX_ENGAGE_VELOCITY,
    MAX_FRAME_WAIT_US,
    MAX_NAME,
    MAX_PERIOD,
    MAX_PERIODS,
    MAX_POSITION,
    MAX_RT_SECONDS,
    MAX_TEXT,
    MAX_TIME,
    MAX_TOTAL_DELAY,
    MAX_TPDO_WAIT_US,
    MAX_TRACKING_TIME,
    MAX_WAIT_SECONDS,
    MIN_ALPHA,
    MIN_CUTOFF,
    MIN_ENGAGE_VELOCITY,
    MIN_PERIOD,
    NODE_RANGE,
    OVERRUN_LIMIT_RANGE,
    OVERRUN_POLICIES,
    PERIOD_LIMIT_PERIODS_RANGE,
    PRIORITY_RANGE,
    REGISTER_BITS_RANGE,
    RING_CAPACITY_RANGE,
    SEED_RANGE,
    SM_WATCHDOG_MS_RANGE,
    SMALL,
    SUBSTEPS_RANGE,
    TPDO_MISSING_LIMIT_RANGE,
    VELOCITY_MODES,
    WKC_MISSING_LIMIT_RANGE,
    Can,
    Config,
    Controller,
    Delay,
    Encoder,
    Environment,
    Ethercat,
    ForceProfile,
    ForceSensor,
    Limits,
    Live,
    Operator,
    Plant,
    Plants,
    RealTime,
    Sensors,
    Wall,
)
from .yaml_source import (
    MAX_BYTES,
    MAX_DEPTH,
    MAX_KEY_CHARS,
    MAX_NODES,
    MAX_NUMBER_CHARS,
    MAX_SET_BYTES,
)

__all__ = [
    "ConfigError", "Plant", "Plants", "Delay", "Controller", "ForceProfile", "Operator", "Wall",
    "Environment", "Encoder", "ForceSensor", "Sensors", "Limits", "RealTime", "Can", "Ethercat",
    "Live",
    "Config",
    "preset_names", "load", "load_text", "load_dict", "with_overrides",
    # the modes and choices
    "VELOCITY_MODES", "ACTUATION_MODES", "FORCE_TYPES", "OVERRUN_POLICIES", "DRIVERS",
    # the bounds on the document
    "MAX_BYTES", "MAX_SET_BYTES", "MAX_NODES", "MAX_DEPTH", "MAX_NUMBER_CHARS", "MAX_KEY_CHARS",
    # the ranges and defaults of the values
    "MIN_PERIOD", "MAX_PERIOD", "MAX_PERIODS", "BIG", "SMALL", "MAX_POSITION", "MAX_TIME",
    "MIN_ALPHA", "MAX_ALPHA", "MIN_CUTOFF", "MAX_TRACKING_TIME", "MIN_ENGAGE_VELOCITY",
    "MAX_ENGAGE_VELOCITY", "MAX_RT_SECONDS", "MAX_WAIT_SECONDS", "MAX_TOTAL_DELAY", "MAX_NAME",
    "MAX_TEXT", "JOINTS_RANGE", "SEED_RANGE", "DELAY_RANGE", "SUBSTEPS_RANGE",
    "COUNTS_PER_REV_RANGE", "REGISTER_BITS_RANGE", "PRIORITY_RANGE", "CPU_RANGE",
    "OVERRUN_LIMIT_RANGE", "PERIOD_LIMIT_PERIODS_RANGE", "RING_CAPACITY_RANGE", "NODE_RANGE",
    "TPDO_MISSING_LIMIT_RANGE", "DRIVE_WATCHDOG_MS_RANGE", "HEARTBEAT_MS_RANGE",
    "MAX_TPDO_WAIT_US", "WKC_MISSING_LIMIT_RANGE", "SM_WATCHDOG_MS_RANGE", "MAX_FRAME_WAIT_US",
    "DEFAULT_JOINTS", "DEFAULT_SEED", "DEFAULT_ALPHA",
]
