"""The ``identify`` section: one drive excited alone, for `bilateral identify` (docs/identify.md).

    identify:
      side: master          # the drive the excitation drives; the other side stays at zero
      joint: 0
      centring: 0.05        # V/rad of the slow position loop (omitted: chosen from the model)
      excitation:
        type: prbs          # or chirp
        amplitude: 1.0      # V
        f_lo: 0.2           # Hz: the band the excitation covers
        f_hi: 20.0
        seed: 1             # the PRBS's start state (omitted: the config's seed)

The checks across sections: an amplitude the loop's own limits would fault on in the first
period is refused here, and so is what identification cannot share the loop with (a channel,
a link, the passivity layer).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from .origins import Key
from .schema import (
    CENTRING_RANGE,
    EXCITATION_BAND_RANGE,
    EXCITATIONS,
    IDENTIFY_SIDES,
    MAX_IDENTIFY_PERIODS,
    PRBS_MAX_F_HI,
    SEED_RANGE,
    Config,
    Excitation,
    Identify,
)
from .validators import _Check


def _identify(c: _Check, path: Key, v: Any, cfg: Config) -> Config:
    m = c.mapping(path, v, ("side", "joint", "centring", "excitation"))
    d = Identify()
    side = c.choice(path + ("side",), m.get("side", d.side), IDENTIFY_SIDES)
    joint = c.integer(path + ("joint",), m.get("joint", d.joint), 0, cfg.joints - 1,
                      over=f"the config has {cfg.joints} joint(s)")
    centring = m.get("centring")
    if centring is not None:
        centring = c.number(path + ("centring",), centring, ge=0, lo=CENTRING_RANGE[0],
                            hi=CENTRING_RANGE[1], unit=" V/rad")
    ex = _excitation(c, path + ("excitation",), m.get("excitation", {}), cfg)
    ident = Identify(side=side, joint=joint, centring=centring, excitation=ex)
    where = path + ("side",)
    if cfg.channel is not None or cfg.link is not None:
        c.fail(where, "identification drives one drive alone: remove the channel and link "
               "sections")
    if cfg.controller.passivity != "none":
        c.fail(where, "identification runs without the passivity layer: set "
               "controller.passivity to none")
    if cfg.driver != "sim" and (cfg.limits.position is None or (
            cfg.controller.saturation is None and cfg.limits.command is None)):
        c.fail(where, f"an identification over a real bus ({cfg.driver}) needs limits.position "
               "and controller.saturation or limits.command: nothing else bounds the motion")
    if cfg.n_periods > MAX_IDENTIFY_PERIODS:
        c.fail(("duration",), f"an identification run is at most {MAX_IDENTIFY_PERIODS:.0e} "
               f"periods, got {cfg.n_periods}")
    return dataclasses.replace(cfg, identify=ident)


def _excitation(c: _Check, path: Key, v: Any, cfg: Config) -> Excitation:
    m = c.mapping(path, v, ("type", "amplitude", "f_lo", "f_hi", "seed"))
    d = Excitation()
    kind = c.choice(path + ("type",), m.get("type", d.type), EXCITATIONS)
    amp = c.number(path + ("amplitude",), m.get("amplitude", d.amplitude), gt=0, hi=1e6,
                   unit=" V")
    lo, hi = EXCITATION_BAND_RANGE
    f_lo = c.number(path + ("f_lo",), m.get("f_lo", d.f_lo), gt=0, lo=lo, hi=hi, unit=" Hz")
    nyquist = 1 / (2 * cfg.period)
    f_hi = c.number(path + ("f_hi",), m.get("f_hi", d.f_hi), gt=f_lo, lo=lo, hi=hi, unit=" Hz")
    if not f_hi < nyquist:
        c.fail(path + ("f_hi",), f"must be below the Nyquist rate 1/(2*period) = {nyquist:g} "
               f"Hz, got {f_hi:g}")
    if kind == "prbs" and f_hi > PRBS_MAX_F_HI / cfg.period:
        c.fail(path + ("f_hi",), f"a PRBS clocked at the loop's rate is flat to 2.4 dB only up "
               f"to {PRBS_MAX_F_HI:g}/period = {PRBS_MAX_F_HI / cfg.period:g} Hz, got "
               f"{f_hi:g} (a chirp reaches Nyquist)")
    if f_lo * cfg.duration < 1:
        c.fail(path + ("f_lo",), f"a run of {cfg.duration:g} s holds no whole cycle of "
               f"{f_lo:g} Hz: raise f_lo to at least {1 / cfg.duration:.3g} Hz or run longer")
    seed = m.get("seed")
    if seed is not None:
        seed = c.integer(path + ("seed",), seed, *SEED_RANGE)
    sat = cfg.controller.saturation
    if sat is not None and amp > sat:
        c.fail(path + ("amplitude",), f"{amp:g} V is over controller.saturation ({sat:g} V): "
               "the drive would clip it")
    lim = cfg.limits.command
    if lim is not None and amp >= lim:
        c.fail(path + ("amplitude",), f"{amp:g} V is at or over limits.command ({lim:g} V): "
               "the loop would fault in its first period")
    return Excitation(type=kind, amplitude=amp, f_lo=f_lo, f_hi=f_hi, seed=seed)
