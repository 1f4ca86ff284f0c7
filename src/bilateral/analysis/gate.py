"""The stability gate: the exact analysis decides before anything moves.

``gate`` gives the verdict on a configuration's period: refused at or above the exact T_max
of any mode (limits.py).  ``simulate`` and ``run`` both call ``gate_or_refuse`` before they
open a bus or a trace, and the daemon's ``ctl set`` gates a new value through gate_worker;
``bilateral analyze`` explains the same verdict at length (stability.analyze).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from .. import model
from ..config import Config
from ..errors import Refused
from .limits import Limit, limits
from .linear_loop import MARGINAL, LinearLoop, is_stable, spectral_radius


@dataclass
class GateResult:
    ok: bool
    mode: str
    T_max: float
    margin: float        # 1 - T / T_max (negative: beyond the limit)
    message: str


def gate(cfg: Config, lims: dict[str, Limit] | None = None) -> GateResult:
    """Refuse a period at or above the exact T_max of any mode."""
    if cfg.identify is not None:
        return identify_gate(cfg)
    lims = lims or limits(cfg)
    worst = min(lims.values(), key=lambda lim: lim.T_max)
    T = cfg.period
    margin = 1.0 - T / worst.T_max if worst.T_max > 0 and not math.isinf(worst.T_max) else (
        1.0 if math.isinf(worst.T_max) else -math.inf)
    ok = T < worst.T_max and is_stable(worst.spectral_radius)
    if math.isinf(worst.T_max):
        text = (f"period {T * 1e3:g} ms: stable in every mode, no stability limit up to "
                f"{worst.scan[1] * 1e3:g} ms")
    elif worst.unstable_everywhere:
        kind = ("only marginally stable (an eigenvalue on the unit circle, e.g. Kp = 0 leaves "
                "a position free)" if abs(worst.spectral_radius - 1) < 1e-6 else "unstable")
        text = (f"period {T * 1e3:g} ms: mode {worst.mode} is {kind} at every period down "
                f"to {worst.scan[0] * 1e3:.3g} ms")
    else:
        rel = "below" if ok else "at or above"
        text = (f"period {T * 1e3:g} ms is {rel} the exact stability limit T_max = "
                f"{worst.T_max * 1e3:.4g} ms of mode {worst.mode} (margin {100 * margin:+.1f}%)")
    note, damper_ok = passivity_note(cfg, ok)
    text += f"; {note}" if note else ""
    channel_text, channel_ok = channel_note(cfg)
    text += f"; {channel_text}" if channel_text else ""
    return GateResult(ok and damper_ok and channel_ok, worst.mode, worst.T_max, margin, text)


def identify_gate(cfg: Config) -> GateResult:
    """An identification run (identify section): no coupling runs, so the verdict is the
    centring loop's, on the config's model, and the predicted run's against the limits
    (identify/plan.py)."""
    from ..identify import plan

    assert cfg.identify is not None
    ident = cfg.identify
    pr = plan.predict(cfg)
    rho = pr.spectral_radius
    T_max = plan.centring_t_max(cfg, pr.kc)
    margin = 1.0 - cfg.period / T_max if math.isfinite(T_max) else 1.0
    what = (f"identification of {ident.side} joint {ident.joint}: {ident.excitation.type} of "
            f"{ident.excitation.amplitude:g} V over {ident.excitation.f_lo:g}-"
            f"{ident.excitation.f_hi:g} Hz, centring {pr.kc:.4g} V/rad")
    if pr.trip is not None:
        return GateResult(False, "centring", T_max, margin, f"{what}: {pr.trip}")
    loop = (f"the centring loop is stable (spectral radius {rho:.6f}"
            + (f", T_max {T_max * 1e3:.4g} ms, margin {100 * margin:+.1f}%)"
               if math.isfinite(T_max) else ")"))
    return GateResult(True, "centring", T_max, margin,
                      f"{what}; {loop}; predicted peaks |q - q0| {pr.peak_excursion:.3g} rad, "
                      f"|v| {pr.peak_velocity:.3g} rad/s, |u| {pr.peak_command:.3g} V")


MAX_GATE_PAIRS = 1024   # constant delay pairs the gate checks (each: every mode's eigenvalues)


def channel_ages(cfg: Config) -> tuple[tuple[int, int], tuple[int, int], bool]:
    """The delays a channel can hold for as long as it likes, (lo, hi) forward and backward:
    [d_min, d_max] of its packets' delays; and whether it loses packets.  A loss is a
    transient - the previous packet stays in use, a period older each period, until a newer
    one arrives or the timeout faults - and switching through such ages is
    analysis/variable_delay.py's question, not a constant pair's."""
    ch = cfg.channel
    assert ch is not None
    out, lossy = [], False
    for one, d in ((ch.forward, cfg.controller.delay.forward),
                   (ch.backward, cfg.controller.delay.backward)):
        out.append((d, d) if one.delay.type == "constant" else (one.delay.min, one.delay.max))
        lossy = lossy or one.loss.type != "none"
    return out[0], out[1], lossy


def channel_note(cfg: Config) -> tuple[str, bool]:
    """The necessary condition of a variable channel: the loop stable at the period for every
    constant pair of delays the channel can hold (each could last).  Whether switching among
    them is stable too is `bilateral analyze`'s (analysis/variable_delay.py)."""
    if cfg.channel is None:
        return "", True
    jitter = (f"; the channel's jitter (+-{cfg.channel.jitter * 1e3:g} ms) is not analysed: "
              "every period is taken as T" if cfg.channel.jitter else "")
    text, ok = _channel_pairs_note(cfg)
    return ((text + jitter).lstrip("; "), ok)


def _channel_pairs_note(cfg: Config) -> tuple[str, bool]:
    fwd, bwd, lossy = channel_ages(cfg)
    later = "losses and switching: `bilateral analyze`" if lossy else (
        "switching among them: `bilateral analyze`")
    d = cfg.controller.delay
    if fwd == (d.forward, d.forward) and bwd == (d.backward, d.backward):
        # the constant delays the verdict above is of
        return ("" if not lossy else
                f"the channel loses packets: {later}"), True
    pairs = [(a, b) for a in range(fwd[0], fwd[1] + 1) for b in range(bwd[0], bwd[1] + 1)]
    if len(pairs) > MAX_GATE_PAIRS:
        return (f"refused: the channel can hold {len(pairs)} delay pairs ({fwd[0]}..{fwd[1]} "
                f"forward, {bwd[0]}..{bwd[1]} backward), more than the {MAX_GATE_PAIRS} the "
                "gate checks; narrow the delay ranges"), False
    loop = LinearLoop.from_config(cfg)
    worst: tuple[float, tuple[int, int], str] = (-1.0, pairs[0], "")
    for a, b in pairs:
        lp = replace(loop, d1=a, d2=b)
        for m in lp.modes():
            r = spectral_radius(lp, cfg.period, m)
            if r > worst[0]:
                worst = (r, (a, b), m)
    rho, pair, mode = worst
    span = (f"every constant delay pair the channel can hold ({fwd[0]}..{fwd[1]} forward, "
            f"{bwd[0]}..{bwd[1]} backward samples)")
    if not is_stable(rho):
        return (f"refused: not stable for {span}: delays {pair[0]} + {pair[1]} give spectral "
                f"radius {rho:.6f} in mode {mode}"), False
    return f"stable for {span} (worst {rho:.6f} at {pair[0]} + {pair[1]}, {mode}); {later}", True


def damper_stable(cfg: Config, beta: float) -> bool:
    """Whether a damper beta on each robot alone, on top of its own Kd + Pe + Kv (no coupling,
    no delay, the config's velocity estimate and actuation), keeps the sampled loop stable:
    what the passivity controller at its bound does to a robot."""
    loop = LinearLoop.from_config(cfg)
    # beta adds to what already damps the robot on its own velocity: Kd + Pe, and Kv's
    # local part
    own = loop.kd + loop.pe + loop.kv + beta
    alone = replace(loop, kp=0.0, kv=0.0, kd=own, pe=0.0, d1=0, d2=0, op_k=0.0, op_b=0.0,
                    has_wall=False, wall_k=0.0, wall_b=0.0, architecture="position-position")
    return spectral_radius(alone, cfg.period, "released-free") <= 1.0 + MARGINAL


def passivity_note(cfg: Config, loop_ok: bool) -> tuple[str, bool]:
    """What controller.passivity adds to the verdict, and whether its bound is usable."""
    mode = cfg.controller.passivity
    if mode == "none":
        return "", True
    if mode == "observer":
        return ("passivity observers on (recorded; nothing acts, the verdict above is the "
                "loop's)"), True
    beta = model.max_damping(cfg)
    if not damper_stable(cfg, beta):
        return (f"refused: controller.max_damping {beta:.4g} V s/rad is more than a sampled "
                "damper can put on the lighter robot at this period (it would ring the robot "
                "by itself); lower it"), False
    if loop_ok:
        return (f"TDPA on (damping up to {beta:.4g} V s/rad, only when the observed energy "
                "would go negative); the verdict above is of the loop without it"), True
    return (f"held only by TDPA: the loop itself is unstable; the passivity controller keeps "
            f"the observed network energy from going negative (to within a period's "
            f"prediction), with damping up to {beta:.4g} V s/rad; that is no stability margin, "
            "the sides may drift apart, and a fault or a saturated command defeats it"), True



def gate_or_refuse(cfg: Config, allow_unstable: bool) -> GateResult:
    """The gate's verdict on cfg; raises Refused (exit 3) for an unstable period unless
    allow_unstable."""
    g = gate(cfg)
    if not g.ok and cfg.identify is not None:
        # an identification's refusal is a predicted limit trip: nothing overrides it
        raise Refused(f"refused: {g.message}")
    if not g.ok and not allow_unstable:
        raise Refused(f"refused: {g.message}; see `bilateral analyze`, or pass "
                      "--allow-unstable to run it anyway")
    return g
