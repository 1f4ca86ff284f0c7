"""The ``channel`` section: the network model between master and slave (docs/network.md).

    channel:
      timeout: 0.05                 # s: the newest sample older than this faults the loop
      forward:                      # master -> slave
        delay: {type: uniform, min: 0, max: 3}          # samples
        loss: {type: bernoulli, rate: 0.01}
      backward:                     # slave -> master
        delay: {type: trace, file: ping.csv, unit: ms}  # or samples: [1, 2, 2, 5]
        loss: {type: gilbert-elliott, p_good_bad: 0.01, p_bad_good: 0.3, loss_bad: 0.5}

A delay trace from a file is read once, here, into whole samples: a packet delayed by x
arrives at the first sample at or after it, ceil(x / T).  The config then holds the samples
themselves, so a trace's embedded config replays the same network without the file.
"""

from __future__ import annotations

import math
import os
import re
from typing import Any

from .messages import _got
from .origins import Key
from .schema import (
    CHANNEL_DELAYS,
    CHANNEL_LOSSES,
    CHANNEL_TRACE_UNITS,
    DEFAULT_CHANNEL_TIMEOUT,
    MAX_CHANNEL_AGE,
    MAX_CHANNEL_TRACE,
    MAX_CHANNEL_TRACE_BYTES,
    MAX_TOTAL_DELAY,
    SUBSTEPS_RANGE,
    Channel,
    ChannelDelay,
    ChannelDirection,
    ChannelLoss,
    Config,
    channel_max_age,
    jitter_substeps,
)
from .validators import _Check
from .yaml_source import read_bounded

_UNIT_S = {"s": 1.0, "ms": 1e-3}
# a plain decimal number: no '1_000', no 'inf', no other script's digits
_NUMBER = re.compile(r"[+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?", re.ASCII)


def _channel(c: _Check, path: Key, v: Any, period: float, delays: tuple[int, int],
             source: str) -> Channel:
    m = c.mapping(path, v, ("timeout", "forward", "backward", "jitter"))
    jitter = c.number(path + ("jitter",), m.get("jitter", 0.0), ge=0, lt=period,
                      lt_what=f"the period ({period:g} s)", unit=" s")
    timeout = c.number(path + ("timeout",), m.get("timeout", DEFAULT_CHANNEL_TIMEOUT), gt=0,
                       hi=MAX_CHANNEL_AGE * period, unit=" s")
    max_age = channel_max_age(timeout, period)
    dirs, longest = [], []
    for name, d in zip(("forward", "backward"), delays, strict=True):
        p = path + (name,)
        one = _direction(c, p, m.get(name, {}), period, source)
        longest.append(d if one.delay.type == "constant" else one.delay.max)
        if longest[-1] > max_age:
            c.fail(path + ("timeout",) if "timeout" in m else p,
                   f"channel.timeout {timeout:g} s is {max_age} samples, shorter than the "
                   f"{name} delay of up to {longest[-1]} samples: every packet would time out")
        dirs.append(one)
    if sum(longest) > MAX_TOTAL_DELAY:
        # the gate checks every pair the channel can hold with the exact analysis
        key = "forward" if longest[0] >= longest[1] else "backward"
        c.fail(path + (key, "delay"),
               f"the longest delays forward + backward are {longest[0]} + {longest[1]} "
               f"samples; the cap is {MAX_TOTAL_DELAY}, as for controller.delay (the gate's "
               "exact analysis of every pair they can hold takes seconds beyond it)")
    return Channel(timeout=timeout, forward=dirs[0], backward=dirs[1], jitter=jitter)


def _check_jitter(c: _Check, cfg: Config) -> None:
    """channel.jitter against the plant's sub-step and the driver, once both are known."""
    ch = cfg.channel
    if ch is None or ch.jitter == 0.0:
        return
    path = ("channel", "jitter")
    if cfg.driver != "sim":
        c.fail(path, f"needs driver: sim (the simulated plant in lock-step); with driver "
               f"{cfg.driver!r} the drives keep their own clock")
    n = cfg.environment.substeps
    h = cfg.period / n
    j = jitter_substeps(ch.jitter, cfg.period, n)
    if j == 0:
        c.fail(path, f"{ch.jitter:g} s is below half the plant's sub-step period / "
               f"environment.substeps = {h:g} s; raise environment.substeps")
    if j >= n:
        c.fail(path, f"{ch.jitter:g} s is {j} sub-steps of {h:g} s; at most {n - 1} (a "
               "period must last at least one)")
    if n + j > SUBSTEPS_RANGE[1]:
        c.fail(path, f"environment.substeps {n} + the jitter's {j} sub-steps is over "
               f"{SUBSTEPS_RANGE[1]}")


def _direction(c: _Check, path: Key, v: Any, period: float, source: str) -> ChannelDirection:
    m = c.mapping(path, v, ("delay", "loss"))
    return ChannelDirection(delay=_delay(c, path + ("delay",), m.get("delay", {}), period, source),
                            loss=_loss(c, path + ("loss",), m.get("loss", {})))


def _delay(c: _Check, path: Key, v: Any, period: float, source: str) -> ChannelDelay:
    m = c.mapping(path, v, ("type", "min", "max", "samples", "file", "unit"))
    kind = c.choice(path + ("type",), m.get("type", "constant"), CHANNEL_DELAYS)
    allowed = {"constant": (), "uniform": ("min", "max"),
               "trace": ("samples", "file", "unit")}[kind]
    for k in m:
        if k != "type" and k not in allowed:
            c.fail(path + (k,), f"not used by a {kind!r} delay; it takes: "
                   f"{', '.join(('type',) + allowed)}")
    if kind == "uniform":
        lo = c.integer(path + ("min",), m.get("min", 0), 0, MAX_CHANNEL_AGE)
        hi = c.integer(path + ("max",), m.get("max", lo), 0, MAX_CHANNEL_AGE)
        if hi < lo:
            c.fail(path + ("max",), f"must be >= min ({lo}), got {hi}")
        return ChannelDelay(type=kind, min=lo, max=hi)
    if kind == "trace":
        if ("samples" in m) == ("file" in m):
            c.fail(path, "a 'trace' delay needs exactly one of samples (a list of delays in "
                   "samples) and file (a CSV of measured delays)")
        if "samples" in m:
            if "unit" in m:
                c.fail(path + ("unit",), "only with file: samples are whole samples already")
            samples = _samples(c, path + ("samples",), m["samples"])
        else:
            unit = c.choice(path + ("unit",), m.get("unit", "s"), CHANNEL_TRACE_UNITS)
            samples = _read_trace(c, path + ("file",), m["file"], unit, period, source)
        return ChannelDelay(type=kind, min=min(samples), max=max(samples), samples=samples)
    return ChannelDelay()


def _samples(c: _Check, path: Key, v: Any) -> tuple[int, ...]:
    if not isinstance(v, list) or not v:
        c.fail(path, f"expected a non-empty list of delays in samples, got {_got(v)}")
    if len(v) > MAX_CHANNEL_TRACE:
        c.fail(path, f"{len(v)} entries; at most {MAX_CHANNEL_TRACE}")
    return tuple(c.integer(path + (i,), x, 0, MAX_CHANNEL_AGE) for i, x in enumerate(v))


def _read_trace(c: _Check, path: Key, v: Any, unit: str, period: float,
                source: str) -> tuple[int, ...]:
    """The first column of each non-empty, non-comment line; bounded in bytes and entries."""
    name = c.text(path, v, limit=4096)
    base = os.path.dirname(source) if os.path.isfile(source) else os.getcwd()
    file = name if os.path.isabs(name) else os.path.join(base, name)
    raw = read_bounded(file, MAX_CHANNEL_TRACE_BYTES, "a CSV file of delays",
                       lambda problem: c.fail(path, f"{file}: {problem}"))
    try:
        text = raw.decode("utf-8-sig")      # a byte-order mark is not part of the first line
    except UnicodeDecodeError:
        c.fail(path, f"{file} is not UTF-8 text")
    out: list[int] = []
    seen = False                            # a non-comment line met: only the first may be a header
    for lineno, line in enumerate(text.splitlines(), 1):
        cell = line.split("#", 1)[0].split(",", 1)[0].strip()
        if not cell:
            continue
        first, seen = not seen, True
        if not _NUMBER.fullmatch(cell):
            if first:         # a header line
                continue
            c.fail(path, f"{file}:{lineno}: expected a delay, got {cell[:40]!r}")
        x = float(cell)
        if not math.isfinite(x) or x < 0:
            c.fail(path, f"{file}:{lineno}: a delay must be finite and >= 0, got {cell[:40]!r}")
        y = x if unit == "samples" else x * _UNIT_S[unit] / period
        if not y <= MAX_CHANNEL_AGE:
            c.fail(path, f"{file}:{lineno}: {cell[:40]} {unit} is over {MAX_CHANNEL_AGE} "
                   "samples")
        if unit == "samples":
            if x != int(x):
                c.fail(path, f"{file}:{lineno}: unit 'samples' takes whole samples, got {x:g}")
            d = int(x)
        else:
            # first usable at the first sample at or after its arrival
            d = math.ceil(y - 1e-9)
        out.append(d)
        if len(out) > MAX_CHANNEL_TRACE:
            c.fail(path, f"{file} has over {MAX_CHANNEL_TRACE} delays")
    if not out:
        c.fail(path, f"{file} holds no delay")
    return tuple(out)


def _loss(c: _Check, path: Key, v: Any) -> ChannelLoss:
    m = c.mapping(path, v, ("type", "rate", "p_good_bad", "p_bad_good", "loss_good",
                            "loss_bad"))
    kind = c.choice(path + ("type",), m.get("type", "none"), CHANNEL_LOSSES)
    allowed = {"none": (), "bernoulli": ("rate",),
               "gilbert-elliott": ("p_good_bad", "p_bad_good", "loss_good", "loss_bad")}[kind]
    for k in m:
        if k != "type" and k not in allowed:
            c.fail(path + (k,), f"not used by loss {kind!r}; it takes: "
                   f"{', '.join(('type',) + allowed) }")
    d = ChannelLoss()

    def prob(key: str, default: float) -> float:
        return c.number(path + (key,), m.get(key, default), ge=0, lo=0, hi=1)

    if kind == "bernoulli":
        return ChannelLoss(type=kind, rate=prob("rate", d.rate))
    if kind == "gilbert-elliott":
        return ChannelLoss(type=kind, p_good_bad=prob("p_good_bad", d.p_good_bad),
                           p_bad_good=prob("p_bad_good", d.p_bad_good),
                           loss_good=prob("loss_good", d.loss_good),
                           loss_bad=prob("loss_bad", d.loss_bad))
    return d
