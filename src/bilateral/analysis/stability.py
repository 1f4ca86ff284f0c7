"""Is a configuration stable before a motor moves?  The paper's bound and the exact answer.

Three things are computed for a Config:

* **eq. 21**, the paper's closed-form condition ``b > Kp T + 2 Kd - 2 Pe - 2 Kv`` per side,
  reported as the paper's claim together with what it leaves out;
* **the Kd rule** of [27]: ``Kd >= (nu / 2) Kp`` with ``nu = (d1 + d2) T``;
* **the exact limit**: the linear discrete-time closed loop of the sampled system, built
  state by state from the same model the C loop runs (exact ZOH plants, delay lines, the
  configured velocity estimator with its filter state, the actuation timing, the operator's
  spring-damper, the wall as a spring while in contact), for every mode the rig can be in.
  Its spectral radius at the configured period, and T_max, the smallest period at which the
  spectral radius reaches 1, found by a scan plus bisection.  Windows that re-stabilise
  above T_max are reported too: stability need not be monotone in T.

Left out of the exact analysis, and said so in every report: encoder quantisation, sensor
noise, command saturation, and the wall's one-sidedness (each mode is linear; switching
between them is not analysed).  `validate` runs the full nonlinear simulation around T_max
to show how much those matter.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from .. import model
from ..config import Config
from ..errors import ConfigError

MODES = ("held-free", "held-contact", "released-free", "released-contact")
ASSUMPTIONS_EXACT = (
    "linear model of the configured loop: exact ZOH plants, delay lines, velocity estimator "
    "and filter states, actuation timing, operator spring-damper, wall as a spring in contact",
    "left out: encoder quantisation, sensor noise, command saturation, the wall's "
    "one-sidedness (each mode is analysed as a linear system)",
    "delays are whole samples, so they scale with the period",
    "in a mode with no grounding spring (operator released, slave free) the rigid-body "
    "drift of both sides together is an equilibrium, not an instability, and is factored out",
)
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
MARGINAL = 1e-9      # spectral radius this close to 1 counts as not asymptotically stable
DECAY_FACTOR = 0.5   # nonlinear check: the offset must at least halve to count as decayed


# ---- the linear loop --------------------------------------------------------------------

@dataclass(frozen=True)
class LinearLoop:
    """What the exact analysis needs of a Config; periods are supplied per evaluation."""

    m_m: float
    b_m: float
    m_s: float
    b_s: float
    kp: float
    kv: float
    kd: float
    pe: float
    alpha: float
    d1: int
    d2: int
    velocity: str
    cutoff: float | None
    actuation: str
    op_k: float
    op_b: float
    wall_k: float
    wall_b: float
    has_wall: bool

    @classmethod
    def from_config(cls, cfg: Config) -> LinearLoop:
        c, w = cfg.controller, cfg.environment.wall
        return cls(
            m_m=cfg.plant.master.mass, b_m=cfg.plant.master.damping,
            m_s=cfg.plant.slave.mass, b_s=cfg.plant.slave.damping,
            kp=c.kp, kv=c.kv, kd=c.kd, pe=c.pe, alpha=c.alpha,
            d1=c.delay.forward, d2=c.delay.backward, velocity=c.velocity,
            cutoff=c.filter_cutoff, actuation=c.actuation,
            op_k=cfg.operator.stiffness, op_b=cfg.operator.damping,
            wall_k=w.stiffness if w else 0.0, wall_b=w.damping if w else 0.0,
            has_wall=w is not None,
        )

    def modes(self) -> tuple[str, ...]:
        """The modes the rig can be in: contact only exists when a wall is configured."""
        return tuple(m for m in MODES if self.has_wall or not m.endswith("contact"))

    def max_period(self) -> float:
        """Largest period the model is defined for (the filter needs its cutoff < Nyquist)."""
        if self.velocity == "filtered":
            return 0.5 / self.cutoff * (1 - 1e-9)
        return math.inf


class _Layout:
    """Indices of the closed-loop state vector x[k] (the state just before sample k)."""

    def __init__(self, loop: LinearLoop):
        n = 0

        def take(count):
            nonlocal n
            idx = list(range(n, n + count))
            n += count
            return idx

        self.qm, self.vm, self.qs, self.vs = take(4)
        uses_prev = loop.velocity in ("difference", "filtered")
        self.pm, self.ps = take(2) if uses_prev else (None, None)      # previous positions
        self.fm, self.fs = take(2) if loop.velocity == "filtered" else (None, None)
        self.line_qm = take(loop.d1)   # master samples k-1 .. k-d1 on the way to the slave
        self.line_vm = take(loop.d1)
        self.line_qs = take(loop.d2)
        self.line_vs = take(loop.d2)
        self.um, self.us = take(2) if loop.actuation == "next_sample" else (None, None)
        self.n = n

    def rigid_body(self, alpha: float) -> np.ndarray:
        """Both sides displaced together (slave by alpha times the master): eq. 18 sees no
        error, so in a mode with nothing grounding the sides this is an equilibrium."""
        e = np.zeros(self.n)
        for i in [self.qm, self.pm, *self.line_qm]:
            if i is not None:
                e[i] = 1.0
        for i in [self.qs, self.ps, *self.line_qs]:
            if i is not None:
                e[i] = alpha
        return e


@lru_cache(maxsize=4096)
def _plant(m, b, k, bg, T):
    # modes share plants (held/released master, free/contact slave) at the same period
    return model.zoh(*model.side_matrices(m, b, k, bg), T)


def plant_matrices(loop: LinearLoop, T: float, mode: str):
    """(Phi, Gamma) of master and slave over one period in a mode."""
    held = mode.startswith("held")
    contact = mode.endswith("contact")
    pm = _plant(loop.m_m, loop.b_m, loop.op_k if held else 0.0, loop.op_b if held else 0.0, T)
    ps = _plant(loop.m_s, loop.b_s, loop.wall_k if contact else 0.0,
                loop.wall_b if contact else 0.0, T)
    return pm, ps


def closed_loop(loop: LinearLoop, T: float, mode: str, plants=None):
    """x[k+1] = A x[k] for the configured loop in ``mode`` at period T.

    Returns (A, e): e is the rigid-body direction, an exact eigenvector with eigenvalue 1,
    when no spring grounds the sides, else None.  Built row by row from the same
    per-sample equations as rt_ext/controller.c, with quantisation and saturation left out.
    """
    L = _Layout(loop)
    n = L.n
    (phi_m, gam_m), (phi_s, gam_s) = plants or plant_matrices(loop, T, mode)

    def unit(i):
        r = np.zeros(n)
        r[i] = 1.0
        return r

    qm, vm, qs, vs = unit(L.qm), unit(L.vm), unit(L.qs), unit(L.vs)

    def estimate(q, v, prev, filt):
        if loop.velocity == "exact":
            return v
        vd = (q - unit(prev)) / T
        if loop.velocity == "difference":
            return vd
        a = model.filter_pole(loop.cutoff, T)
        return a * unit(filt) + (1.0 - a) * vd

    est_m = estimate(qm, vm, L.pm, L.fm)
    est_s = estimate(qs, vs, L.ps, L.fs)
    # what arrives over the channel: the sample sent d periods ago
    qm_d = unit(L.line_qm[-1]) if loop.d1 else qm
    vm_d = unit(L.line_vm[-1]) if loop.d1 else est_m
    qs_d = unit(L.line_qs[-1]) if loop.d2 else qs
    vs_d = unit(L.line_vs[-1]) if loop.d2 else est_s

    a_ = loop.alpha
    tau_m = (-loop.kv * (est_m - vs_d / a_) - (loop.kd + loop.pe) * est_m
             - loop.kp * (qm - qs_d / a_))
    tau_s = (-loop.kv * (est_s - a_ * vm_d) - (loop.kd + loop.pe) * est_s
             - loop.kp * (qs - a_ * qm_d))
    if loop.actuation == "next_sample":
        app_m, app_s = unit(L.um), unit(L.us)
    else:
        app_m, app_s = tau_m, tau_s

    A = np.zeros((n, n))
    A[[L.qm, L.vm]] = phi_m @ np.vstack([qm, vm]) + np.outer(gam_m, app_m)
    A[[L.qs, L.vs]] = phi_s @ np.vstack([qs, vs]) + np.outer(gam_s, app_s)
    if L.pm is not None:
        A[L.pm], A[L.ps] = qm, qs
    if L.fm is not None:
        A[L.fm], A[L.fs] = est_m, est_s
    for line, newest in ((L.line_qm, qm), (L.line_vm, est_m), (L.line_qs, qs), (L.line_vs, est_s)):
        if line:
            A[line[0]] = newest
            for i in range(1, len(line)):
                A[line[i]] = unit(line[i - 1])
    if L.um is not None:
        A[L.um], A[L.us] = tau_m, tau_s

    # Decided from the structure, not from A e == e numerically: a spring of 1e-200 does
    # ground the sides, and then the eigenvalue near 1 is real (if absurdly slow).
    held, contact = mode.startswith("held"), mode.endswith("contact")
    if (held and loop.op_k > 0) or (contact and loop.wall_k > 0):
        return A, None
    return A, L.rigid_body(loop.alpha)


def spectrum(A: np.ndarray, e: np.ndarray | None) -> np.ndarray:
    """Eigenvalues of A, with the rigid-body eigenvalue 1 factored out when e is given.

    In an orthonormal basis [e/|e|, Q], A is block upper-triangular (A e = e), so the rest
    of the spectrum is that of the lower-right block: exact, no guessing which 1 to drop."""
    if e is None:
        return np.linalg.eigvals(A)
    n = len(e)
    basis, _ = np.linalg.qr(np.column_stack([e, np.eye(n)]))
    B = basis[:, :n]
    if B[:, 0] @ e < 0:
        B[:, 0] = -B[:, 0]
    Ab = B.T @ A @ B
    return np.linalg.eigvals(Ab[1:, 1:])


def spectral_radius(loop: LinearLoop, T: float, mode: str, plants=None) -> float:
    try:
        A, e = closed_loop(loop, T, mode, plants)
    except model.ModelError:
        return math.inf  # no finite discrete model at this period: certainly not stable
    if not np.isfinite(A).all():
        return math.inf
    lam = spectrum(A, e)
    return float(np.max(np.abs(lam))) if len(lam) else 0.0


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


def _bisect(f, lo, hi, lo_stable: bool) -> float:
    """Boundary between lo (stable iff lo_stable) and hi, to REL_TOL relative."""
    lo, hi = float(lo), float(hi)
    while hi - lo > REL_TOL * hi:
        mid = 0.5 * (lo + hi)
        if _is_stable(f(mid)) == lo_stable:
            lo = mid
        else:
            hi = mid
    return hi if lo_stable else lo


def _is_stable(rho: float) -> bool:
    """Asymptotically stable.  An eigenvalue within MARGINAL of the unit circle is not: a
    structural integrator (Kp = 0 leaves a side's position free) sits at 1 +- 1e-16, and
    treating its rounding as stable or unstable would make noise of the answer."""
    return rho < 1.0 - MARGINAL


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


def find_limit(loop: LinearLoop, mode: str, period: float, scan=None) -> Limit:
    """T_max and the re-stabilising windows above it, by a scan plus bisection.

    The scan covers a physical range, not one tied to the configured period alone (from
    min(T/100, 10 us) to max(100 T, 1 s), or to the filter's Nyquist limit), on a geometric
    grid with the plant's aliasing periods added, refined where the spectral radius comes
    within 2% of 1."""
    lo = min(period * 10 ** -SCAN_DECADES_BELOW, 1e-5)
    hi = min(max(period * 10 ** SCAN_DECADES_ABOVE, 1.0), loop.max_period())
    if scan:
        lo, hi = scan
    n = max(8, int(SCAN_POINTS_PER_DECADE * math.log10(hi / lo)) + 1)
    grid = sorted(set([float(T) for T in np.geomspace(lo, hi, n)]
                      + _resonances(loop, mode, lo, hi)))
    rho = lambda T: spectral_radius(loop, T, mode)  # noqa: E731
    r = [rho(T) for T in grid]
    # refine intervals that come close to the boundary without crossing it on the grid
    extra = []
    for (a, b), (ra, rb) in zip(itertools.pairwise(grid), itertools.pairwise(r), strict=True):
        # rising toward 1 (at small T the radius falls away from 1 and needs nothing)
        if _is_stable(ra) and _is_stable(rb) and rb > 0.98 and rb > ra:
            extra += [float(x) for x in np.geomspace(a, b, 5)[1:-1]]
    if extra:
        pts = sorted(zip(grid + extra, r + [rho(T) for T in extra], strict=True))
        grid, r = [p[0] for p in pts], [p[1] for p in pts]
    n = len(grid)
    stable = [_is_stable(x) for x in r]
    at_cfg = rho(period) if period <= loop.max_period() else math.inf
    unstable_everywhere = False
    if not stable[0]:
        # look further down before declaring it unstable at every period
        T = lo
        t_max = 0.0
        for _ in range(40):
            T *= 0.5
            if _is_stable(rho(T)):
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
    windows = []
    i = first
    while i < n:
        if stable[i]:
            j = i
            while j + 1 < n and stable[j + 1]:
                j += 1
            w_lo = _bisect(rho, grid[i - 1], grid[i], lo_stable=False)
            w_hi = _bisect(rho, grid[j], grid[j + 1], lo_stable=True) if j + 1 < n else grid[j]
            windows.append((w_lo, w_hi))
            i = j + 1
        else:
            i += 1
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


# ---- the whole analysis ---------------------------------------------------------------------

def limits(cfg: Config) -> dict[str, Limit]:
    loop = LinearLoop.from_config(cfg)
    return {m: find_limit(loop, m, cfg.period) for m in loop.modes()}


@dataclass
class GateResult:
    ok: bool
    mode: str
    T_max: float
    margin: float        # 1 - T / T_max (negative: beyond the limit)
    message: str


def gate(cfg: Config, lims: dict[str, Limit] | None = None) -> GateResult:
    """Refuse a period at or above the exact T_max of any mode."""
    lims = lims or limits(cfg)
    worst = min(lims.values(), key=lambda lim: lim.T_max)
    T = cfg.period
    margin = 1.0 - T / worst.T_max if worst.T_max > 0 and not math.isinf(worst.T_max) else (
        1.0 if math.isinf(worst.T_max) else -math.inf)
    ok = T < worst.T_max and _is_stable(worst.spectral_radius)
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
    return GateResult(ok, worst.mode, worst.T_max, margin, text)


def with_period(cfg: Config, T: float) -> Config:
    """cfg at another period, the run length kept."""
    return replace(cfg, period=T)


def mode_config(cfg: Config, mode: str) -> tuple[Config, tuple[float, float]]:
    """cfg put into a mode for a nonlinear check, starting 0.1 rad (master) off the mode's
    equilibrium so there is something to decay or grow.  Returns (config, (q_m, q_s) at
    the equilibrium).

    Released: no hand (no spring, damper or force).  Free: no wall.  Contact: a constant
    force on the master holds the slave 0.05 rad inside the wall at rest, so the linear
    contact mode is the one exercised (with nothing pressing, the slave would just leave
    the wall and the check would test free space instead).  A constant force changes the
    equilibrium, not the dynamics."""
    from .. import config as config_mod

    released = mode.startswith("released")
    sets = []
    if released:
        sets += ["operator.stiffness=0", "operator.damping=0"]
    kh = 0.0 if released else cfg.operator.stiffness
    a, kp = cfg.controller.alpha, cfg.controller.kp
    wall = cfg.environment.wall
    force = 0.0
    if mode.endswith("contact") and kp > 0:
        depth = 0.05
        qs = wall.position + depth
        # slave: 0 = -Kp (q_s - a q_m) - K_e depth;  master: 0 = F - K_h q_m - Kp (q_m - q_s/a)
        qm = (kp * qs + wall.stiffness * depth) / (a * kp)
        force = kh * qm + kp * (qm - qs / a)
    else:
        qm = qs = 0.0
        if wall is not None:
            sets += ["environment.wall=null"]
    sets += [f"operator.force={{type: step, start: 0.0, amplitude: {force!r}}}",
             f"plant.slave.q0={qs!r}", f"plant.master.q0={qm + 0.1!r}", "operator.release=null",
             # the check measures the loop's own decay from the offset: no start-up blend
             "rt.engage_time=0"]
    return config_mod.with_overrides(cfg, sets), (qm, qs)


def nonlinear_check(cfg: Config, mode: str, T: float, rho: float) -> dict:
    """Run the full nonlinear simulation (quantisation, saturation, one-sided wall) of cfg in
    ``mode`` at period T, from a 0.1 rad offset, and say whether the offset decayed.

    The measure is the distance from the mode's equilibrium: the master-slave error
    alpha q_m - q_s in free space (where both sides may drift together), both positions'
    deviations in contact.  "Decayed" means the RMS over the last tenth of the run is below
    half that over the first tenth; the run is long enough (12 e-folds of rho^k, at least
    2000 periods) for the linear prediction to show."""
    from .. import record, sim

    mc, (qm_eq, qs_eq) = mode_config(cfg, mode)
    # Always the in-process plant: analysis never touches a bus (on a `driver: can` config
    # this check once enabled the drives and ran one run at 1.1 T_max, unstable on purpose).
    c = replace(with_period(mc, T), driver="sim")
    log_rho = abs(math.log(rho)) if rho > 0 and rho != 1 else 1e-3
    n = int(min(200_000, max(2_000, 12.0 / max(log_rho, 1e-9))))
    rows = sim.run(c, "c", n_periods=n)
    qm = rows[:, record.index("q", "master", 0, c.joints)]
    qs = rows[:, record.index("q", "slave", 0, c.joints)]
    if mode.endswith("contact"):
        dev = np.hypot(qm - qm_eq, qs - qs_eq)
        what = "distance from the contact equilibrium"
    else:
        dev = c.controller.alpha * qm - qs
        what = "master-slave error"
    base = {"mode": mode, "period": T, "periods": n}
    if not np.isfinite(dev).all():
        return {**base, "outcome": "diverged", "measure": "the state became non-finite",
                "first_rms": None, "last_rms": None, "growth": math.inf}
    w = max(1, n // 10)
    first = float(np.sqrt(np.mean(dev[:w] ** 2)))
    last = float(np.sqrt(np.mean(dev[-w:] ** 2)))
    growth = last / first if first > 0 else math.inf
    peak = float(np.abs(dev).max())
    outcome = ("bounded, decayed" if growth < DECAY_FACTOR else
               "diverged" if growth > 1.0 and peak > 2.0 * max(first, 1e-12) * math.sqrt(2)
               else "bounded, did not decay")
    notes = []
    sat = c.controller.saturation
    if sat is not None and np.any(
            np.abs(rows[:, record.index("command", "slave", 0, c.joints)]) >= sat):
        notes.append("the command saturated")
    if mode.endswith("contact") and np.any(qs <= c.environment.wall.position):
        notes.append("the slave left the wall")
    return {**base, "outcome": outcome,
            "measure": (f"{what}: RMS over the last tenth is {growth:.3g}x that over the first "
                        f"tenth (peak {peak:.3g} rad)"
                        + "".join(f"; {n_}" for n_ in notes)),
            "first_rms": first, "last_rms": last, "growth": growth}


def analyze(cfg: Config, validate: bool = True) -> dict:
    """The full report as one JSON-ready dict."""
    lims = limits(cfg)
    g = gate(cfg, lims)
    report = {
        "config": cfg.name,
        "config_hash": cfg.hash(),
        "period": cfg.period,
        "eq21_T_max": eq21(cfg),
        "eq21_assumptions": list(ASSUMPTIONS_EQ21),
        "kd_rule": kd_rule(cfg),
        "kd_rule_ok": kd_rule(cfg)["ok"],
        "modes": {m: lim.to_dict() for m, lim in lims.items()},
        "T_max": None if math.isinf(g.T_max) else g.T_max,
        "critical_mode": g.mode,
        "margin": g.margin if math.isfinite(g.margin) else None,
        "stable": g.ok,
        "verdict": g.message,
        "exact_assumptions": list(ASSUMPTIONS_EXACT),
        "validation": None,
    }
    if validate and math.isfinite(g.T_max) and g.T_max > 0:
        loop = LinearLoop.from_config(cfg)
        checks = []
        for factor in (0.9, 1.1):
            T = factor * g.T_max
            if T > loop.max_period():
                continue
            rho = spectral_radius(loop, T, g.mode)
            try:
                res = nonlinear_check(cfg, g.mode, T, rho)
            except ConfigError as e:
                # the mode's equilibrium (it grows like the wall stiffness over Kp) lies
                # outside what the model computes with: say the check was not run, rather
                # than blame a --set the user never gave
                checks.append({"mode": g.mode, "period": T, "periods": 0, "factor": factor,
                               "spectral_radius": rho, "outcome": "not run",
                               "measure": f"the mode's equilibrium is outside the model's "
                                          f"range ({e.key}: {e.problem})",
                               "first_rms": None, "last_rms": None, "growth": None,
                               "agrees_with_linear": None})
                continue
            res["factor"] = factor
            res["spectral_radius"] = rho
            res["agrees_with_linear"] = (res["outcome"] == "bounded, decayed") == (rho < 1.0)
            checks.append(res)
        report["validation"] = checks
    return report
