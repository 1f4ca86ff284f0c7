"""A fit as a user reads it: the text report, the JSON, the plot, and what the stability
gate's T_max becomes with the identified plant."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..config import Config
from ..config.schema import Plant
from .data import Samples
from .fit import MAX_RELATIVE_CI, Fit


def identified_config(cfg: Config, side: str, f: Fit) -> Config:
    """cfg with the driven side's plant replaced by the fit (start state kept), and without
    its identify section: the config the rig would then run."""
    old = cfg.plant.master if side == "master" else cfg.plant.slave
    new = Plant(mass=f.mass, damping=f.damping, q0=old.q0, v0=old.v0, gain=f.gain,
                time_constant=f.time_constant)
    plants = dataclasses.replace(cfg.plant, **{side: new})
    return dataclasses.replace(cfg, plant=plants, identify=None)


def t_max(cfg: Config) -> float:
    """The gate's exact T_max (the worst mode) of cfg's coupled loop."""
    from ..analysis.limits import limits

    return min(lim.T_max for lim in limits(dataclasses.replace(cfg, identify=None)).values())


def gate_line(cfg: Config, side: str, f: Fit) -> tuple[str, dict]:
    before = t_max(cfg)
    after = t_max(identified_config(cfg, side, f))

    def ms(x: float) -> str:
        return "no limit" if math.isinf(x) else f"{x * 1e3:.4g} ms"

    T = cfg.period
    verdict = ("stable" if T < after else "UNSTABLE") + f" at the config's {T * 1e3:g} ms"
    text = (f"T_max {ms(after)} with the identified {side}, against {ms(before)} with the "
            f"config's model: {verdict}")
    return text, {"t_max_identified": after, "t_max_config": before, "period": T,
                  "stable_at_period": T < after}


def plant_block(f: Fit) -> dict:
    return {"gain": float(f"{f.gain:.6g}"), "time_constant": float(f"{f.time_constant:.6g}")}


def text(f: Fit, s: Samples, cfg: Config, source: str, gate: str) -> list[str]:
    conf = f"{100 * f.confidence:g}%"
    lines = [f"identify {s.side} joint {s.joint} from {source}: {f.n} samples at "
             f"{s.period * 1e3:g} ms ({f.n * s.period:g} s)"
             + (", input the applied command plus the measured force" if s.with_force else "")]
    span = float(np.ptp(s.y[:f.n])) if f.n else 0.0
    counts = f" ({span / s.quantum:.0f} counts)" if s.quantum else ""
    lines.append(f"  data      applied command RMS {float(np.sqrt(np.mean(s.applied ** 2))):.3g} V,"
                 f" position span {span:.3g} rad{counts}: enough excitation (the gain's and "
                 f"the time constant's intervals within +-{100 * MAX_RELATIVE_CI:g}%)")
    if s.truncated:
        lines.append(f"  read      {s.truncated}")
    if s.damage:
        lines.append(f"  damage    {s.damage}")
    if s.off_period:
        lines.append(f"  timing    {s.off_period} of {f.n} sample times more than half a period "
                     "off: the fit takes every period as T")
    if s.stopped:
        lines.append(f"  stopped   {s.stopped}; fitted the {f.n} samples before it")
    lines.append(f"  model     M(s) = {f.gain:.5g}/({f.time_constant:.5g} s + 1): "
                 f"{f.mass:.5g} q'' + {f.damping:.5g} q' = u"
                 + (f" - {f.friction:.4g} sign(q')" if f.friction is not None else "")
                 + (f", input delayed {f.delay} samples" if f.delay else ""))
    for name, label, value, unit in (("gain", "gain", f.gain, "(rad/s)/V"),
                                     ("time_constant", "time c.", f.time_constant, "s"),
                                     ("mass", "mass", f.mass, "V s^2/rad"),
                                     ("damping", "damping", f.damping, "V s/rad"),
                                     ("friction", "friction", f.friction, "V")):
        if value is None:
            continue
        lo, hi = f.ci[name]
        lines.append(f"  {label:<9} {value:<12.6g} {unit:<10} {conf} {lo:.6g} .. {hi:.6g}")
    rms = (f"{f.residual_rms / f.quantum:.3g} counts (quantisation alone "
           f"{1 / math.sqrt(12):.3g})" if f.quantum else f"{f.residual_rms:.3g} rad")
    lines.append(f"  fit       {f.fit_percent:.2f}% of the position, "
                 f"{f.velocity_fit_percent:.1f}% of its per-period motion; residual RMS {rms}")
    if f.segments > 1:
        lines.append(f"  stretches {f.segments}, split at late periods, each from its own start "
                     f"state: {f.used} of {f.n} samples fitted")
    if len(f.delay_ssr) > 1:
        lines.append(f"  delay     {f.delay} samples (searched 0..{max(f.delay_ssr)})")
    lines.append(f"  gate      {gate}")
    return lines


def plot(f: Fit, s: Samples, out, title: str) -> None:
    """The figure as PNG into ``out`` (a path or a binary file)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.signal import welch

    t = np.arange(f.n) * s.period
    fig, ax = plt.subplots(3, 1, figsize=(9, 8), constrained_layout=True)
    ax[0].plot(t, f.measured, label="measured q", lw=1.0)
    ax[0].plot(t, f.predicted, label="model q", lw=1.0, ls="--")
    ax[0].set_ylabel("rad")
    ax[0].legend(loc="upper right")
    ax[0].set_title(title)
    r = f.measured - f.predicted        # NaN where a stretch too short was left out
    scale, unit = (1.0 / f.quantum, "counts") if f.quantum else (1.0, "rad")
    ax[1].plot(t, r * scale, lw=0.6)
    ax[1].set_ylabel(f"residual, {unit}")
    ax[1].set_xlabel("t, s")
    fitted = r[np.isfinite(r)] * scale
    fr, pxx = welch(fitted, fs=1.0 / s.period, nperseg=min(4096, fitted.size))
    ax[2].loglog(fr[1:], pxx[1:])
    if f.quantum:
        # white quantisation noise of one count: 1/12 count^2 spread over 0..fs/2
        ax[2].axhline((1.0 / 12.0) * 2.0 * s.period, color="k", ls=":",
                      label="quantisation alone")
        ax[2].legend(loc="upper right")
    ax[2].set_xlabel("Hz")
    ax[2].set_ylabel(f"residual PSD, {unit}^2/Hz")
    fig.savefig(out, dpi=100, format="png")
    plt.close(fig)
