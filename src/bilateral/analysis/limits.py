"""Stability limits in the period: the exact T_max of each mode, and the paper's bound.

* **the exact limit**: T_max, the smallest period at which the spectral radius of the closed
  loop (linear_loop.py) reaches 1, found by a scan plus bisection.  Windows that re-stabilise
  above T_max are reported too: stability need not be monotone in T.
* **eq. 21**, the paper's closed-form condition ``b > Kp T + 2 Kd - 2 Pe - 2 Kv`` per side,
  reported as the paper's claim together with what it leaves out (``ASSUMPTIONS_EQ21``);
* **the Kd rule** of [27]: ``Kd >= (nu / 2) Kp`` with ``nu = (d1 + d2) T``.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from .. import model
from ..config import Config
from .linear_loop import LinearLoop, is_stable, spectral_radius

ASSUMPTIONS_EQ21 = (
    "the paper's small-gain bound via a bilinear transform (Section III, eq. 21)",
    "ignores the mass, the delays, the velocity filter, the actuation timing and the "
    "operator and environment dynamics; only each side's damping b enters",
    "its Kd, Pe and Kv terms enter with different signs although they multiply the same "
    "velocity; this tool reports it as the paper's claim, not as a guarantee",
)
SCAN_POINTS_PER_DECADE = 60
SCAN_DECADES_BELOW = 2.0
SCAN_DECADES_ABOVE = 2.0
REL_TOL = 1e-6


# ---- T_max: scan plus bisection -----------------------------------------------------------

@dataclass
class Limit:
    mode: str
    spectral_radius: float          # at the configured period
    T_max: float                    # smallest period with spectral radius >= 1 (inf: none found)
    windows: list                   # [(lo, hi)] re-stabilising windows above T_max
    scan: tuple                     # (lo, hi) of the scanned periods
    unstable_everywhere: bool = False

    @property
    def non_monotone(self) -> bool:
        return bool(self.windows)

    def to_dict(self) -> dict:
        return {
            "spectral_radius": self.spectral_radius,
            "T_max": None if math.isinf(self.T_max) else self.T_max,
            "T_max_note": ("no crossing up to the end of the scan" if math.isinf(self.T_max)
                           else "not asymptotically stable at any scanned period (marginal)"
                           if self.unstable_everywhere and abs(self.spectral_radius - 1) < 1e-6
                           else "unstable at every scanned period" if self.unstable_everywhere
                           else ""),
            "non_monotone": self.non_monotone,
            "stable_windows_above_T_max": [list(w) for w in self.windows],
            "scan": list(self.scan),
        }


def bisect_boundary(holds, lo, hi, lo_holds: bool, rel_tol: float = REL_TOL) -> float:
    """The boundary between lo (where holds() is lo_holds) and hi, to rel_tol relative; the
    side of it where holds() is True."""
    lo, hi = float(lo), float(hi)
    while hi - lo > rel_tol * hi:
        mid = 0.5 * (lo + hi)
        if holds(mid) == lo_holds:
            lo = mid
        else:
            hi = mid
    return hi if lo_holds else lo


def windows_above(holds, grid, flags, first: int,
                  rel_tol: float = REL_TOL) -> list[tuple[float, float]]:
    """The windows above grid[first] where holds() is True again (flags: holds on the grid),
    each edge bisected: the re-stabilising windows of a T_max scan."""
    windows = []
    n, i = len(grid), first
    while i < n:
        if flags[i]:
            j = i
            while j + 1 < n and flags[j + 1]:
                j += 1
            w_lo = bisect_boundary(holds, grid[i - 1], grid[i], False, rel_tol)
            w_hi = (bisect_boundary(holds, grid[j], grid[j + 1], True, rel_tol)
                    if j + 1 < n else grid[j])
            windows.append((w_lo, w_hi))
            i = j + 1
        else:
            i += 1
    return windows


def _bisect(f, lo, hi, lo_stable: bool) -> float:
    """Boundary between lo (stable iff lo_stable) and hi, to REL_TOL relative."""
    return bisect_boundary(lambda T: is_stable(f(T)), lo, hi, lo_stable)


def _resonances(loop: LinearLoop, mode: str, lo: float, hi: float) -> list[float]:
    """Periods where a lightly damped plant mode aliases (T = k pi / omega_d): narrow
    unstable bands sit there, and a geometric grid can step over them."""
    held, contact = mode.startswith("held"), mode.endswith("contact")
    out = []
    for m, b, k, bg in ((loop.m_m, loop.b_m, loop.op_k if held else 0.0,
                         loop.op_b if held else 0.0),
                        (loop.m_s, loop.b_s, loop.wall_k if contact else 0.0,
                         loop.wall_b if contact else 0.0)):
        lam = np.linalg.eigvals(model.side_matrices(m, b, k, bg)[0])
        for w in np.abs(lam.imag):
            if w <= 0:
                continue
            for kk in range(1, 200):
                T = kk * math.pi / w
                if T > hi:
                    break
                if T >= lo:
                    out += [T * (1 - 2e-3), T, T * (1 + 2e-3)]
    return out


def default_scan(loop: LinearLoop, period: float) -> tuple[float, float]:
    """The periods the exact limit's scan covers by default (find_limit): from
    min(T/100, 10 us) to max(100 T, 1 s), or to the filter's Nyquist limit."""
    lo = min(period * 10 ** -SCAN_DECADES_BELOW, 1e-5)
    hi = min(max(period * 10 ** SCAN_DECADES_ABOVE, 1.0), loop.max_period())
    return lo, hi


def find_limit(loop: LinearLoop, mode: str, period: float, scan=None) -> Limit:
    """T_max and the re-stabilising windows above it, by a scan plus bisection.

    The scan covers a physical range, not one tied to the configured period alone (from
    min(T/100, 10 us) to max(100 T, 1 s), or to the filter's Nyquist limit), on a geometric
    grid with the plant's aliasing periods added, refined where the spectral radius comes
    within 2% of 1."""
    lo, hi = scan if scan else default_scan(loop, period)
    n = max(8, int(SCAN_POINTS_PER_DECADE * math.log10(hi / lo)) + 1)
    grid = sorted(set([float(T) for T in np.geomspace(lo, hi, n)]
                      + _resonances(loop, mode, lo, hi)))
    rho = lambda T: spectral_radius(loop, T, mode)  # noqa: E731
    r = [rho(T) for T in grid]
    # refine intervals that come close to the boundary without crossing it on the grid
    extra = []
    for (a, b), (ra, rb) in zip(itertools.pairwise(grid), itertools.pairwise(r), strict=True):
        # rising toward 1 (at small T the radius falls away from 1 and needs nothing)
        if is_stable(ra) and is_stable(rb) and rb > 0.98 and rb > ra:
            extra += [float(x) for x in np.geomspace(a, b, 5)[1:-1]]
    if extra:
        pts = sorted(zip(grid + extra, r + [rho(T) for T in extra], strict=True))
        grid, r = [p[0] for p in pts], [p[1] for p in pts]
    n = len(grid)
    stable = [is_stable(x) for x in r]
    at_cfg = rho(period) if period <= loop.max_period() else math.inf
    unstable_everywhere = False
    if not stable[0]:
        # look further down before declaring it unstable at every period
        T = lo
        t_max = 0.0
        for _ in range(40):
            T *= 0.5
            if is_stable(rho(T)):
                t_max = _bisect(rho, T, 2 * T, lo_stable=True)
                break
        else:
            unstable_everywhere = True
        lo = min(lo, T)
        first = 0
    elif all(stable):
        return Limit(mode, at_cfg, math.inf, [], (lo, hi))
    else:
        first = stable.index(False)
        t_max = _bisect(rho, grid[first - 1], grid[first], lo_stable=True)
    windows = windows_above(lambda T: is_stable(rho(T)), grid, stable, first)
    return Limit(mode, at_cfg, t_max, windows, (lo, hi), unstable_everywhere)


# ---- the paper's bound and rule -----------------------------------------------------------

def eq21(cfg: Config) -> dict:
    """T_max per side from b > Kp T + 2Kd - 2Pe - 2Kv (the paper's eq. 21)."""
    c = cfg.controller
    out = {}
    for side in ("master", "slave"):
        b = getattr(cfg.plant, side).damping
        slack = b - 2 * c.kd + 2 * c.pe + 2 * c.kv
        if c.kp > 0:  # noqa: SIM108 - one nested ternary would hide the two cases
            t = slack / c.kp if slack > 0 else 0.0
        else:
            t = math.inf if slack > 0 else 0.0
        out[side] = t
    out["min"] = min(out["master"], out["slave"])
    out["holds_at_period"] = cfg.period < out["min"]
    return out


def kd_rule(cfg: Config) -> dict:
    c = cfg.controller
    nu = (c.delay.forward + c.delay.backward) * cfg.period
    need = 0.5 * nu * c.kp
    return {"nu": nu, "kd": c.kd, "kd_min": need, "ok": c.kd >= need}


# ---- every mode ---------------------------------------------------------------------------

def limits(cfg: Config) -> dict[str, Limit]:
    """The exact limit of every mode the configured rig can be in."""
    loop = LinearLoop.from_config(cfg)
    return {m: find_limit(loop, m, cfg.period) for m in loop.modes()}
