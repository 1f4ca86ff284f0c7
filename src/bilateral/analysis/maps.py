"""Stability maps over one or two parameters, and design suggestions.

A 2-D map is a heat map of the spectral radius (worst mode) with the exact boundary
(spectral radius 1) and the eq. 21 boundary drawn over it.  A 1-D map gives T_max against
the parameter (or the spectral radius against the period when the axis is the period).
Points are computed in a process pool using every core.
"""

from __future__ import annotations

import math
import os
import textwrap
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace

import numpy as np

from .. import config as config_mod
from ..config import Config, ConfigError
from ..config.schema import MAX_PERIOD, MIN_PERIOD
from . import stability, two_port

# a 200 x 200 map: about 90 s on a 2-core machine (60 x 60 takes 7.9 s, docs/performance.md)
MAX_MAP_POINTS = 40_000


@dataclass(frozen=True)
class Axis:
    key: str
    lo: float
    hi: float
    n: int

    @property
    def values(self) -> np.ndarray:
        return np.linspace(self.lo, self.hi, self.n)

    @classmethod
    def parse(cls, text: str, index: int) -> Axis:
        """``KEY=LO:HI:N``; errors name the --map argument like --set errors do."""
        def bad(problem):
            return ConfigError("--map", index, text.split("=", 1)[0] or "<axis>", problem)

        if "=" not in text:
            raise bad(f"expected KEY=LO:HI:N, got {text!r}")
        key, spec = text.split("=", 1)
        parts = spec.split(":")
        if len(parts) != 3:
            raise bad(f"expected LO:HI:N after '=', got {spec!r}")
        try:
            lo, hi, n = float(parts[0]), float(parts[1]), int(parts[2])
        except ValueError:
            raise bad(f"LO and HI must be numbers and N an integer, got {spec!r}") from None
        if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
            raise bad(f"need finite LO < HI, got {lo:g}:{hi:g}")
        if not 2 <= n <= 1000:
            raise bad(f"N must be 2..1000, got {n}")
        return cls(key, lo, hi, n)


def check_axes(cfg: Config, axes: list[Axis]) -> None:
    """At most two axes, on different keys, each checked by ``check_axis``, and at most
    MAX_MAP_POINTS points between them."""
    if len(axes) > 2:
        raise ConfigError("--map", 3, axes[2].key, "at most two --map axes")
    for i, ax in enumerate(axes):
        check_axis(cfg, ax, i + 1)
    if len(axes) == 2 and axes[0].key == axes[1].key:
        raise ConfigError("--map", 2, axes[1].key, "the same key as the first --map axis")
    points = math.prod(ax.n for ax in axes)
    if points > MAX_MAP_POINTS:
        raise ConfigError("--map", len(axes), axes[-1].key,
                          f"{' x '.join(str(ax.n) for ax in axes)} = {points} points; at most "
                          f"{MAX_MAP_POINTS} (each point is an exact analysis of the closed loop)")


def check_axis(cfg: Config, ax: Axis, index: int) -> None:
    """The axis must be the period or a numeric key of the config."""
    if ax.key == "period":
        if not (MIN_PERIOD <= ax.lo and ax.hi <= MAX_PERIOD):
            raise ConfigError("--map", index, ax.key,
                              f"periods must be between {MIN_PERIOD:g} and {MAX_PERIOD:g} s, got "
                              f"{ax.lo:g}:{ax.hi:g}")
        return
    v = _lookup(cfg, ax.key)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError("--map", index, ax.key,
                          "not a numeric key of the config (e.g. controller.kp, "
                          "plant.slave.mass, environment.wall.stiffness)")


def _lookup(cfg, key):
    obj = cfg
    for part in key.split("."):
        if not hasattr(obj, part):
            return None
        obj = getattr(obj, part)
    return obj


def _apply(cfg: Config, key: str, value: float) -> Config | None:
    """cfg with key=value, or None where that value makes no valid config."""
    if key == "period":
        return replace(cfg, period=float(value))
    current = _lookup(cfg, key)
    # value is a NumPy scalar off the axis grid, and round() of one stays a float before NumPy 2
    text = str(int(round(value))) if isinstance(current, int) else repr(float(value))  # noqa: RUF046
    try:
        return config_mod.with_overrides(cfg, [f"{key}={text}"])
    except ConfigError:
        return None


# frequencies per Llewellyn evaluation in a map (before refinement): a map has many points
MAP_GRID = 600


def _worst_rho(cfg: Config, T: float) -> float:
    loop = stability.LinearLoop.from_config(cfg)
    if T > loop.max_period():
        return math.nan  # the configured filter cannot be realised at this period
    return max(stability.spectral_radius(loop, T, m) for m in loop.modes())


def _eq21_margin(cfg: Config) -> float:
    """Positive where eq. 21 holds: min_b - (Kp T + 2Kd - 2Pe - 2Kv)."""
    c = cfg.controller
    b = min(cfg.plant.master.damping, cfg.plant.slave.damping)
    return b - (c.kp * cfg.period + 2 * c.kd - 2 * c.pe - 2 * c.kv)


def _absolute_margin(cfg: Config) -> float:
    """Llewellyn's margin at the config's period (two_port.evaluate; >= 0: absolutely stable),
    NaN where the criterion does not apply (velocity 'exact', a filter past Nyquist)."""
    loop = stability.LinearLoop.from_config(cfg)
    if loop.velocity == "exact" or cfg.period > loop.max_period():
        return math.nan
    return two_port.evaluate(loop, cfg.period, grid=MAP_GRID).margin


def _absolute_limit(cfg: Config) -> float:
    loop = stability.LinearLoop.from_config(cfg)
    if loop.velocity == "exact":
        return math.nan
    t = two_port.absolute_limit(loop, cfg.period, steps=20, rtol=1e-3, grid=MAP_GRID)
    return math.nan if t is None else t


def _eq10_holds(cfg: Config) -> float:
    """Where the paper's eq. 10-11 (free robots) holds at the config's period, 1 - its peak
    away from w -> 0 (> 0); where not, at most -1e-3 (-(peak - 1) when the peak is why): a
    map's contour at 0 is its boundary, and follows the peak where that decides."""
    from .small_gain import Params, evaluate, holds

    p = Params.from_config(cfg)
    ok = holds(cfg.period, p)
    peak = evaluate(cfg.period, p)["peak"] if p.defined else None
    if peak is None or not math.isfinite(peak):
        return 1.0 if ok else -1.0
    return max(1.0 - peak, 1e-3) if ok else min(1.0 - peak, -1e-3)


def _point_2d(args):
    cfg, ax, ay, i, j = args
    c = _apply(cfg, ax.key, ax.values[i])
    c = _apply(c, ay.key, ay.values[j]) if c is not None else None
    if c is None:
        return i, j, math.nan, math.nan, math.nan, math.nan
    return (i, j, _worst_rho(c, c.period), _eq21_margin(c), _absolute_margin(c),
            _eq10_holds(c))


def _point_1d(args):
    cfg, ax, i = args
    c = _apply(cfg, ax.key, ax.values[i])
    if c is None:
        return i, {}, math.nan
    if ax.key == "period":
        loop = stability.LinearLoop.from_config(c)
        T = c.period
        rho = {m: (stability.spectral_radius(loop, T, m) if T <= loop.max_period() else math.nan)
               for m in loop.modes()}
        return i, rho, stability.eq21(c)["min"], _absolute_margin(c)
    lims = stability.limits(c)
    return (i, {m: lim.T_max for m, lim in lims.items()}, stability.eq21(c)["min"],
            _absolute_limit(c))


def _pool_map(fn, jobs, progress=None):
    workers = os.cpu_count() or 1
    out = []
    with ProcessPoolExecutor(max_workers=workers) as ex:
        chunk = max(1, len(jobs) // (workers * 16))
        for k, r in enumerate(ex.map(fn, jobs, chunksize=chunk)):
            out.append(r)
            if progress:
                progress(k + 1)
    return out


def map_2d(cfg: Config, ax: Axis, ay: Axis, progress=None):
    """(worst spectral radius, eq. 21's margin, Llewellyn's margin, eq. 10's +-1) on the
    grid."""
    jobs = [(cfg, ax, ay, i, j) for i in range(ax.n) for j in range(ay.n)]
    rho = np.full((ax.n, ay.n), math.nan)
    m21 = np.full((ax.n, ay.n), math.nan)
    mabs = np.full((ax.n, ay.n), math.nan)
    m10 = np.full((ax.n, ay.n), math.nan)
    for i, j, r, m, a, e in _pool_map(_point_2d, jobs, progress):
        rho[i, j], m21[i, j], mabs[i, j], m10[i, j] = r, m, a, e
    return rho, m21, mabs, m10


def map_1d(cfg: Config, ax: Axis, progress=None):
    """(per mode: spectral radius over the periods, or T_max over the key; eq. 21's T_max;
    Llewellyn's margin over the periods, or T_max_absolute over the key)."""
    jobs = [(cfg, ax, i) for i in range(ax.n)]
    res = sorted(_pool_map(_point_1d, jobs, progress), key=lambda r: r[0])
    modes = sorted({m for _, d, _, _ in res for m in d}, key=stability.MODES.index)
    values = {m: np.array([d.get(m, math.nan) for _, d, _, _ in res]) for m in modes}
    eq21 = np.array([e for _, _, e, _ in res])
    absolute = np.array([a for _, _, _, a in res])
    return values, eq21, absolute


# Units of the keys a map may sweep (docs/model-and-config.md): forces, and so gains, are in
# the plant's units (V on the rig; trace.format.JOINT_FIELDS)
AXIS_UNITS = {
    "period": "s", "duration": "s",
    "controller.kp": "V/rad", "controller.kv": "V s/rad", "controller.kd": "V s/rad",
    "controller.pe": "V s/rad", "controller.alpha": "dimensionless",
    "controller.delay.forward": "samples", "controller.delay.backward": "samples",
    "controller.filter_cutoff": "Hz", "controller.saturation": "V",
    "controller.max_damping": "V s/rad",
    "controller.force.feedback": "dimensionless", "controller.force.feedforward": "dimensionless",
    "controller.force.local_master": "dimensionless",
    "controller.force.local_slave": "dimensionless",
    "plant.master.mass": "V s^2/rad", "plant.slave.mass": "V s^2/rad",
    "plant.master.damping": "V s/rad", "plant.slave.damping": "V s/rad",
    "plant.master.q0": "rad", "plant.slave.q0": "rad",
    "plant.master.v0": "rad/s", "plant.slave.v0": "rad/s",
    "operator.stiffness": "V/rad", "operator.damping": "V s/rad", "operator.release": "s",
    "environment.wall.position": "rad", "environment.wall.stiffness": "V/rad",
    "environment.wall.damping": "V s/rad",
    "sensors.force.sensitivity": "V/N", "sensors.force.arm": "m",
    "sensors.force.noise_std": "N", "channel.jitter": "s", "channel.timeout": "s",
}
# the modes' curves, apart from eq. 21's orange and Llewellyn's green
MODE_COLORS = {"held-free": "tab:blue", "held-contact": "tab:red",
               "released-free": "tab:purple", "released-contact": "tab:brown"}


def axis_label(key: str, period_unit: str = "s") -> str:
    """``KEY (unit)``; the period is ``T (s)`` (or ``T (ms)``)."""
    if key == "period":
        return f"T ({period_unit})"
    unit = AXIS_UNITS.get(key)
    return f"{key} ({unit})" if unit else key


def _title(cfg, what: str, verdict: str | None) -> str:
    from ..inspect.plots import caption

    return f"{cfg.name}: {what}\n{caption(cfg, verdict)}"


def scan_end(cfg: Config, key: str, value: float) -> float:
    """The longest period the exact limit's scan covers at ``key = value`` (limits.find_limit's
    default scan): where T_max is inf the loop is stable at least up to this."""
    from .limits import default_scan

    c = _apply(cfg, key, value)
    if c is None:
        return math.nan
    return default_scan(stability.LinearLoop.from_config(c), c.period)[1]


def _inside(v: float, lo: float, hi: float) -> bool:
    return math.isfinite(v) and lo <= v <= hi


def build_2d(cfg, ax, ay, rho, m21, mabs=None, m10=None, verdict=None):
    """The 2-D map as a Figure: the worst spectral radius, the boundaries the grid crosses
    (a boundary the map does not cross has no line and so no legend entry), the configured
    point when it lies in the map."""
    from matplotlib.colors import TwoSlopeNorm

    from ..inspect.plots import new_figure

    X, Y = np.meshgrid(ax.values, ay.values, indexing="ij")
    fig = new_figure(8, 7)
    a = fig.add_subplot()
    finite = rho[np.isfinite(rho)]
    lo = float(min(finite.min(), 0.99)) if finite.size else 0.9
    hi = float(min(max(finite.max(), 1.01), 2.0)) if finite.size else 1.1
    mesh = a.pcolormesh(X, Y, np.clip(rho, lo, hi), shading="nearest", cmap="RdBu_r",
                        norm=TwoSlopeNorm(vmin=lo, vcenter=1.0, vmax=hi))
    fig.colorbar(mesh, ax=a, label="spectral radius, worst mode "
                 "(dimensionless; clipped at 2)")
    absent = []

    def boundary(z, level, label, **kw):
        if z is not None and np.nanmin(z) < level < np.nanmax(z):
            a.contour(X, Y, z, levels=[level], **kw)
            a.plot([], [], color=kw["colors"], ls=kw.get("linestyles", "-"),
                   lw=kw["linewidths"], label=label)
        elif z is not None:
            absent.append(label.split(",")[0].split(":")[0])

    boundary(rho, 1.0, "exact boundary, configured terminations (rho = 1)", colors="k",
             linewidths=2)
    boundary(m21, 0.0, "eq. 21 boundary", colors="tab:orange", linewidths=2,
             linestyles="--")
    boundary(mabs, 0.0, "absolute (Llewellyn) boundary: every passive termination",
             colors="tab:green", linewidths=2, linestyles="-.")
    boundary(m10, 0.0, "eq. 10-11 boundary", colors="tab:purple", linewidths=1.5,
             linestyles=":")
    x0, y0 = getattr_path(cfg, ax.key), getattr_path(cfg, ay.key)
    if ax.key == "period":
        x0 = cfg.period
    if ay.key == "period":
        y0 = cfg.period
    if _inside(x0, ax.lo, ax.hi) and _inside(y0, ay.lo, ay.hi):
        a.plot([x0], [y0], "k*", ms=12, label=f"{cfg.name} (configured)")
    else:
        absent.append(f"{cfg.name}'s configured point (outside the map)")
    a.set_xlabel(axis_label(ax.key))
    a.set_ylabel(axis_label(ay.key))
    a.set_title(_title(cfg, "stability map (grey: no valid config)", verdict), fontsize=9)
    a.set_facecolor("0.8")
    handles, labels = a.get_legend_handles_labels()
    if handles or absent:
        # below the figure: the colour bar has the right of the axes
        fig.legend(handles, labels, loc="outside lower center", ncols=2, fontsize=8,
                   title=(textwrap.fill("not in this map: " + ", ".join(absent), 80)
                          if absent else None),
                   title_fontsize=8)
    return fig


def plot_2d(path, cfg, ax, ay, rho, m21, mabs=None, m10=None, verdict=None):
    build_2d(cfg, ax, ay, rho, m21, mabs, m10, verdict).savefig(path, dpi=100)


def build_1d(cfg, ax, values, eq21, absolute=None, verdict=None, scan_ends=None):
    """The 1-D map as a Figure.  Over a config key: T_max per mode, and where the exact
    scan found no limit (T_max inf) a marker at the scan's end, "stable to the end of the
    scan" (``scan_ends``: the scan's end per point, default :func:`scan_end`)."""
    from ..inspect.plots import legend_outside, new_figure

    fig = new_figure(10, 5)
    a = fig.add_subplot()
    x = ax.values
    notes = []
    if ax.key == "period":
        for m, v in values.items():
            a.plot(x * 1e3, v, color=MODE_COLORS.get(m), label=f"exact, {m}")
        a.axhline(1.0, color="k", lw=1, label="rho = 1 (stability boundary)")
        e = float(eq21[0]) if len(eq21) else math.nan
        if _inside(e, ax.lo, ax.hi):
            a.axvline(e * 1e3, color="tab:orange", ls="--", label="eq. 21 T_max")
        elif not math.isnan(e):
            notes.append("eq. 21 T_max " + (f"{e * 1e3:.4g} ms" if math.isfinite(e)
                                            else "none") + ", outside the map")
        if absolute is not None and (absolute < 0).any() and (absolute >= 0).any():
            fails = x[np.flatnonzero(absolute < 0)[0]] * 1e3
            a.axvline(fails, color="tab:green", ls="-.", label="absolute (Llewellyn) fails")
        a.set_xlabel(axis_label("period", "ms"))
        a.set_ylabel("spectral radius (dimensionless)")
    else:
        ends = (np.array([scan_end(cfg, ax.key, xi) for xi in x]) if scan_ends is None
                else np.asarray(scan_ends, dtype=float))
        for m, v in values.items():
            v = np.asarray(v, dtype=float)
            if np.isfinite(v).any():
                a.plot(x, np.where(np.isfinite(v), v, np.nan) * 1e3, color=MODE_COLORS.get(m),
                       label=f"exact T_max, {m}")
        # the loop's limit is its modes' smallest: where no mode crosses within the scan,
        # the loop is stable at least to the scan's end, which is drawn there
        worst = (np.min(np.array([np.asarray(v, dtype=float) for v in values.values()]), axis=0)
                 if values else np.full(len(x), math.nan))
        beyond = np.isposinf(worst) & np.isfinite(ends)
        beyond_any = bool(beyond.any())
        if beyond_any:
            span = sorted({float(f"{e * 1e3:.4g}") for e in ends[beyond]})
            at = (f"{span[0]:g} ms" if len(span) == 1 else f"{span[0]:g}-{span[-1]:g} ms")
            a.plot(x, np.where(beyond, ends, np.nan) * 1e3, color="k", ls=":", marker="^",
                   ms=8, mfc="white", gid="beyond-scan",
                   label=f"exact: stable to the end of the scan (no T_max up to {at})")
        e21 = np.where(np.isfinite(eq21), eq21, np.nan)
        if np.isfinite(e21).any():
            a.plot(x, e21 * 1e3, color="tab:orange", ls="--", label="eq. 21 T_max")
        if absolute is not None and np.isfinite(absolute).any():
            a.plot(x, absolute * 1e3, color="tab:green", ls="-.",
                   label="T_max_absolute (Llewellyn)")
        a.axhline(cfg.period * 1e3, color="k", lw=1, ls=":", label="configured period")
        a.set_xlabel(axis_label(ax.key))
        a.set_ylabel("T_max (ms)")
        shown = np.concatenate([np.asarray(ln.get_ydata(), dtype=float)
                                for ln in a.get_lines()])
        shown = shown[np.isfinite(shown) & (shown > 0)]
        if beyond_any and shown.size and shown.max() > 50 * shown.min():
            a.set_yscale("log")     # a 1 s scan end and a few ms of T_max both readable
    what = f"T_max over {ax.key}" if ax.key != "period" else "spectral radius over T"
    a.set_title(_title(cfg, what + ("; " + "; ".join(notes) if notes else ""), verdict),
                fontsize=9)
    a.grid(alpha=0.3)
    legend_outside(a)
    return fig


def plot_1d(path, cfg, ax, values, eq21, absolute=None, verdict=None):
    build_1d(cfg, ax, values, eq21, absolute, verdict).savefig(path, dpi=100)


def getattr_path(cfg, key):
    obj = cfg
    for part in key.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            return math.nan
    return obj if isinstance(obj, (int, float)) else math.nan


# ---- suggestions ---------------------------------------------------------------------------

def _stable_up_to(cfg: Config, T_lim: float) -> bool:
    """Stable in every mode at every period up to T_lim (so T_max >= T_lim)."""
    loop = stability.LinearLoop.from_config(cfg)
    if T_lim > loop.max_period():
        return False
    for m in loop.modes():
        lim = stability.find_limit(loop, m, T_lim, scan=(T_lim / 100, T_lim))
        if lim.T_max < T_lim:
            return False
    return True


def suggest(cfg: Config, margin: float = 0.8, lims=None) -> dict:
    """Largest period, and largest Kp at the configured period, with T <= margin * T_max."""
    lims = lims or stability.limits(cfg)
    t_max = min(lim.T_max for lim in lims.values())
    period = margin * t_max if math.isfinite(t_max) else None
    need = cfg.period / margin

    def ok(kp):
        return _stable_up_to(replace(cfg, controller=replace(cfg.controller, kp=kp)), need)

    # Kp = 0 leaves each side's position free (marginal), so search from the configured Kp:
    # up while it keeps the margin, else down.
    kp0 = max(cfg.controller.kp, 1e-6)
    kp_best = None
    if ok(kp0):
        lo, hi = kp0, 2 * kp0
        while ok(hi) and hi < 1e9:
            lo, hi = hi, hi * 2
    else:
        lo, hi = kp0 / 2, kp0
        while not ok(lo) and lo > kp0 * 1e-6:
            lo, hi = lo / 2, lo
        if not ok(lo):
            lo = None
    if lo is not None and hi < 1e9:
        while hi - lo > 1e-5 * hi:
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if ok(mid) else (lo, mid)
        kp_best = lo
    return {"margin": margin, "period": period, "kp": kp_best,
            "kp_note": "" if kp_best is not None else
            ("no Kp keeps this margin" if lo is None else "no limit found below 1e9")}
