"""Building a Config from plain data (_config): the top level and the model's sections
(controller, plant, operator, environment, sensors), each key checked against its range and
default in schema.py, and the checks across fields where they arise (a filter cutoff below
Nyquist, d1 + d2 within the cap, force-table times that do not decrease).  The rig's sections
(limits, rt, can, ethercat) and what ``driver: can`` and ``driver: ethercat`` need are in
rig_checks.py.

Every failure is a ConfigError at the line of the value to blame, which is the one to change:
a missing filter_cutoff blames the line asking for filtering, a d1 + d2 over the cap the
longer delay.
"""

from __future__ import annotations

import math
from typing import Any

from .channel_checks import _channel, _check_jitter
from .identify_checks import _identify
from .link_checks import _link
from .messages import _got
from .origins import Key
from .rig_checks import (
    _can,
    _check_can,
    _check_ethercat,
    _ethercat,
    _limits,
    _live,
    _realtime,
)
from .schema import (
    ACTUATION_MODES,
    ARCHITECTURES,
    BIG,
    COUNTS_PER_REV_RANGE,
    DEFAULT_ALPHA,
    DEFAULT_ARCHITECTURE,
    DEFAULT_JOINTS,
    DEFAULT_SEED,
    DELAY_RANGE,
    DRIVERS,
    FORCE_GAIN_KEYS,
    FORCE_GAIN_RANGES,
    FORCE_TYPES,
    JOINTS_RANGE,
    MAX_ALPHA,
    MAX_DAMPING_RANGE,
    MAX_MULTISINE_COMPONENTS,
    MAX_PERIOD,
    MAX_PERIODS,
    MAX_POSITION,
    MAX_PROFILE_POINTS,
    MAX_TIME,
    MAX_TOTAL_DELAY,
    MIN_ALPHA,
    MIN_CUTOFF,
    MIN_PERIOD,
    MULTISINE_PERIOD_TOLERANCE,
    MULTISINE_PHASES,
    PASSIVITY_MODES,
    REGISTER_BITS_RANGE,
    SEED_RANGE,
    SMALL,
    SUBSTEPS_RANGE,
    VELOCITY_MODES,
    Config,
    Controller,
    Delay,
    Encoder,
    Environment,
    ForceGains,
    ForceProfile,
    ForceSensor,
    Operator,
    Plant,
    Plants,
    Sensors,
    Wall,
)
from .validators import _Check


def _config(c: _Check, data: dict, default_name: str, source: str) -> Config:
    top = c.mapping((), data, ("name", "period", "duration", "joints", "seed", "controller",
                               "plant", "operator", "environment", "sensors", "limits", "rt",
                               "driver", "can", "ethercat", "live", "channel", "link", "identify"),
                    ("period", "duration", "controller", "plant", "operator"))
    name = c.name(("name",), top.get("name", default_name))
    period = c.number(("period",), top["period"], gt=0, lo=MIN_PERIOD, hi=MAX_PERIOD, unit=" s")
    duration = c.number(("duration",), top["duration"], gt=0)
    periods = duration / period
    # the bound first: a duration near the float maximum makes periods inf, which round() refuses
    if not periods <= MAX_PERIODS:
        c.fail(("duration",), f"{duration:g} s is {periods:.3g} periods of {period:g} s; at most "
               f"{MAX_PERIODS:.0e}")
    if round(periods) < 1:
        c.fail(("duration",), f"must be at least one period ({period:g} s), got {duration:g}")
    controller = _controller(c, ("controller",), top["controller"], period)
    cfg = Config(
        name=name,
        period=period,
        duration=duration,
        joints=c.integer(("joints",), top.get("joints", DEFAULT_JOINTS), *JOINTS_RANGE),
        seed=c.integer(("seed",), top.get("seed", DEFAULT_SEED), *SEED_RANGE),
        controller=controller,
        plant=_plants(c, ("plant",), top["plant"]),
        operator=_operator(c, ("operator",), top["operator"]),
        environment=_environment(c, ("environment",), top.get("environment", {})),
        sensors=_sensors(c, ("sensors",), top.get("sensors", {})),
        limits=_limits(c, ("limits",), top.get("limits", {}), period),
        rt=_realtime(c, ("rt",), top.get("rt", {}), period),
        driver=c.choice(("driver",), top.get("driver", Config.driver), DRIVERS),
        can=_can(c, ("can",), top.get("can", {})),
        ethercat=_ethercat(c, ("ethercat",), top.get("ethercat", {})),
        live=_live(c, ("live",), top.get("live", {})),
        channel=(None if top.get("channel") is None else
                 _channel(c, ("channel",), top["channel"], period,
                          (controller.delay.forward, controller.delay.backward), source)),
        source=source,
    )
    _check_multisine(c, cfg)
    _check_jitter(c, cfg)
    if top.get("link") is not None:
        cfg = _link(c, ("link",), top["link"], cfg)
    if top.get("identify") is not None:
        cfg = _identify(c, ("identify",), top["identify"], cfg)
    if cfg.driver == "can":
        _check_can(c, cfg)
    elif cfg.driver == "ethercat":
        _check_ethercat(c, cfg)
    return cfg


def _controller(c: _Check, path: Key, v: Any, period: float) -> Controller:
    m = c.mapping(path, v, ("kp", "kv", "kd", "pe", "alpha", "delay", "velocity", "filter_cutoff",
                            "actuation", "saturation", "architecture", "force", "passivity",
                            "max_damping"),
                  ("kp", "kv", "kd", "pe", "delay", "velocity", "actuation"))
    gains = {k: c.number(path + (k,), m[k], ge=0, hi=BIG) for k in ("kp", "kv", "kd", "pe")}
    alpha = c.number(path + ("alpha",), m.get("alpha", DEFAULT_ALPHA), gt=0, lo=MIN_ALPHA,
                     hi=MAX_ALPHA)

    d = c.mapping(path + ("delay",), m["delay"], ("forward", "backward"), ("forward", "backward"))
    delay = Delay(*(c.integer(path + ("delay", k), d[k], *DELAY_RANGE,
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
    architecture = c.choice(path + ("architecture",),
                            m.get("architecture", DEFAULT_ARCHITECTURE), ARCHITECTURES)
    force = _force_gains(c, path + ("force",), m.get("force"), architecture)
    passivity = c.choice(path + ("passivity",), m.get("passivity", "none"), PASSIVITY_MODES)
    if "max_damping" in m and passivity != "tdpa":
        c.fail(path + ("max_damping",), "only used with passivity 'tdpa'")
    max_damping = (None if m.get("max_damping") is None else
                   c.number(path + ("max_damping",), m["max_damping"], gt=0,
                            lo=MAX_DAMPING_RANGE[0], hi=MAX_DAMPING_RANGE[1]))
    return Controller(**gains, alpha=alpha, delay=delay, velocity=velocity, filter_cutoff=cutoff,
                      actuation=actuation, saturation=saturation, architecture=architecture,
                      force=force, passivity=passivity, max_damping=max_damping)


def _force_gains(c: _Check, path: Key, v: Any, architecture: str) -> ForceGains:
    """controller.force: only the gains the architecture reads, each in its range."""
    if v is None:
        return ForceGains()
    allowed = FORCE_GAIN_KEYS[architecture]
    if not allowed:
        c.fail(path, f"only used by the force-position and four-channel architectures "
                     f"(architecture is {architecture!r}); remove it or set it to null",
               at=c.origins.of_key(path))
    m = c.mapping(path, v, allowed, context=f" for architecture {architecture!r}")
    return ForceGains(**{k: c.number(path + (k,), x, lo=FORCE_GAIN_RANGES[k][0],
                                     hi=FORCE_GAIN_RANGES[k][1]) for k, x in m.items()})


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
    q0 = c.number(path + ("q0",), m.get("q0", Plant.q0), lo=-MAX_POSITION, hi=MAX_POSITION,
                  unit=" rad")
    v0 = c.number(path + ("v0",), m.get("v0", Plant.v0), lo=-MAX_POSITION, hi=MAX_POSITION,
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
    "multisine": ("type", "start", "end", "f_lo", "f_hi", "spacing", "amplitude", "rms",
                  "phases", "offset"),
}
_FORCE_REQUIRED = {
    "none": ("type",),
    "step": ("type", "start", "amplitude"),
    "ramp": ("type", "start", "end", "amplitude"),
    "table": ("type", "points"),
    "multisine": ("type", "start", "end", "f_lo", "f_hi", "spacing"),
}


def _force(c: _Check, path: Key, v: Any) -> ForceProfile:
    m = c.mapping(path, v, _FORCE_KEYS["multisine"] + ("points",), ("type",))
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
        # a step may hold for ever (end null); a ramp needs its end, or it has no slope
        if end is not None or kind == "ramp":
            end = c.number(path + ("end",), end, hi=MAX_TIME, unit=" s")
            if not end > start:
                c.fail(path + ("end",), f"must be after start ({start:g}), got {end:g}")
        return ForceProfile(kind, start=start, end=end, amplitude=amplitude)
    if kind == "table":
        pts = m["points"]
        if not isinstance(pts, (list, tuple)) or not pts:
            c.fail(path + ("points",),
                   f"expected a non-empty list of [time, force] pairs, got {_got(pts)}")
        points: list[tuple[float, float]] = []
        for i, p in enumerate(pts):
            pp = path + ("points", i)
            if not isinstance(p, (list, tuple)) or len(p) != 2:
                c.fail(pp, f"expected a [time, force] pair, got {_got(p)}")
            t = time(pp + (0,), p[0])
            if points and t < points[-1][0]:
                c.fail(pp + (0,), f"times must not decrease: {t:g} after {points[-1][0]:g}")
            points.append((t, force(pp + (1,), p[1])))
        return ForceProfile("table", points=tuple(points))
    if kind == "multisine":
        return _multisine(c, path, m, time, force)
    return ForceProfile("none")


def _multisine(c: _Check, path: Key, m: dict, time, force) -> ForceProfile:
    """What a multisine's keys say alone; what they need of the period and the sub-steps is
    checked by _check_multisine once those are known."""
    start = time(path + ("start",), m["start"])
    end = time(path + ("end",), m["end"])
    if not end > start:
        c.fail(path + ("end",), f"must be after start ({start:g}), got {end:g}")
    f_lo = c.number(path + ("f_lo",), m["f_lo"], gt=0, hi=BIG, unit=" Hz")
    f_hi = c.number(path + ("f_hi",), m["f_hi"], gt=0, hi=BIG, unit=" Hz")
    if not f_hi >= f_lo:
        c.fail(path + ("f_hi",), f"must be >= f_lo ({f_lo:g} Hz), got {f_hi:g}")
    spacing = c.number(path + ("spacing",), m["spacing"], gt=0, hi=BIG, unit=" Hz")
    given = [k for k in ("amplitude", "rms") if k in m]
    if len(given) != 1:
        c.fail(path + ((given[1],) if given else ()),
               "give exactly one of amplitude (N, the peak of each component) and rms (N, of "
               "the whole signal)", at=c.origins.of_key(path + ((given[1],) if given else ())))
    size = c.number(path + (given[0],), m[given[0]], gt=0, hi=BIG)
    phases = c.choice(path + ("phases",), m.get("phases", ForceProfile.phases),
                      MULTISINE_PHASES)
    offset = force(path + ("offset",), m.get("offset", ForceProfile.offset))
    return ForceProfile("multisine", start=start, end=end, f_lo=f_lo, f_hi=f_hi,
                        spacing=spacing, phases=phases, offset=offset,
                        amplitude=size if given[0] == "amplitude" else None,
                        rms=size if given[0] == "rms" else None)


def _check_multisine(c: _Check, cfg: Config) -> None:
    """A multisine against the loop: its components below Nyquist, its period a whole number
    of samples (so a periodogram of one period or more has no leakage), its count and its
    table within bounds."""
    fp = cfg.operator.force
    if fp.type != "multisine" or fp.spacing is None or fp.f_hi is None or fp.f_lo is None:
        return
    path: Key = ("operator", "force")
    T = cfg.period
    nyquist = 1 / (2 * T)
    if not fp.f_hi < nyquist:
        c.fail(path + ("f_hi",), f"must be below the Nyquist rate 1/(2*period) = {nyquist:g} Hz,"
               f" got {fp.f_hi:g}")
    ratio = 1.0 / (fp.spacing * T)
    n_p = round(ratio)
    if n_p < 2 or abs(ratio - n_p) > MULTISINE_PERIOD_TOLERANCE * ratio:
        near = sorted({max(2, math.floor(ratio)), max(2, math.ceil(ratio))})
        c.fail(path + ("spacing",),
               f"1/spacing = {1 / fp.spacing:.6g} s is {ratio:.6g} periods of {T:g} s; it must "
               f"be a whole number of periods, so that the multisine repeats in whole samples: "
               + " or ".join(f"{1 / (n * T):.9g} Hz ({n} periods)" for n in near))
    m, f0, a, _ = fp.multisine_lines(T)
    if not m:
        c.fail(path + ("spacing",), f"no multiple of {f0:.6g} Hz lies in f_lo..f_hi = "
               f"{fp.f_lo:g}..{fp.f_hi:g} Hz")
    if len(m) > MAX_MULTISINE_COMPONENTS:
        c.fail(path + ("spacing",), f"{len(m)} components of {f0:.6g} Hz spacing lie in f_lo.."
               f"f_hi; at most {MAX_MULTISINE_COMPONENTS}")
    size_key = "rms" if fp.rms is not None else "amplitude"
    c.within(path + (size_key,), len(m) * a + abs(fp.offset),
             None, BIG, what="its peak, n x amplitude + |offset|, must be")
    assert fp.start is not None and fp.end is not None   # _multisine sets both
    points = (fp.end - fp.start) / T * (cfg.environment.substeps + 1)
    if points > MAX_PROFILE_POINTS:
        c.fail(path + ("end",), f"the multisine is a table with a point at every sample and "
               f"sub-step: {points:.3g} points from start to end, at most "
               f"{MAX_PROFILE_POINTS:.0e} (a shorter one, or fewer environment.substeps)")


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
    substeps = c.integer(path + ("substeps",), m.get("substeps", Environment.substeps),
                         *SUBSTEPS_RANGE)
    return Environment(wall=wall, substeps=substeps)


def _sensors(c: _Check, path: Key, v: Any) -> Sensors:
    m = c.mapping(path, v, ("encoder", "force"))
    encoder = m.get("encoder")
    if encoder is not None:
        ep = path + ("encoder",)
        e = c.mapping(ep, encoder, ("counts_per_rev", "register_bits"),
                      ("counts_per_rev", "register_bits"))
        encoder = Encoder(counts_per_rev=c.integer(ep + ("counts_per_rev",), e["counts_per_rev"],
                                                   *COUNTS_PER_REV_RANGE),
                          register_bits=c.integer(ep + ("register_bits",), e["register_bits"],
                                                  *REGISTER_BITS_RANGE))
    force = m.get("force")
    if force is not None:
        fp = path + ("force",)
        f = c.mapping(fp, force, ("sensitivity", "arm", "noise_std"), ("sensitivity", "arm"))
        force = ForceSensor(
            sensitivity=c.number(fp + ("sensitivity",), f["sensitivity"], gt=0, lo=SMALL, hi=BIG),
            arm=c.number(fp + ("arm",), f["arm"], gt=0, lo=SMALL, hi=BIG),
            noise_std=c.number(fp + ("noise_std",), f.get("noise_std", ForceSensor.noise_std),
                               ge=0, hi=BIG))
    return Sensors(encoder=encoder, force=force)
