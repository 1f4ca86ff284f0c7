"""Absolute stability: the sampled loop as a two-port, Llewellyn's criterion on its hybrid
matrix H(e^{jwT}) (the paper's eq. 4-5, with h12 and h21 of the opposite sign: the slave
port's velocity here points into the two-port, the paper's -v_s out of it, which changes
neither the criterion nor Z_t), the largest period that keeps it, and a passive termination
that destabilises the loop when it fails.

"Stable" is what passivity gives: no growing mode.  Marginal modes remain possible - free
positions when Kp = 0, an undamped operator or environment ringing on its own - as they do
for the exact analysis's rigid-body drift.

The port variables.  At each robot the port force is the command held over period k (a ZOH
force), and the port velocity the interval average vbar[k] = (q[k+1] - q[k]) / T.  A force
held over the period does work f[k] (q[k+1] - q[k]) = f[k] vbar[k] T in it, exactly: the
product of the port variables is the energy that crosses the port in a period.  (With the
sampled velocity v(kT) as the port velocity the response from the held force is strictly
proper, Re h11 -> 0 from below at high frequency, and the criterion fails at every T.)

The placement.  The two-port is the controller and the channel (eq. 18, the delays, the
velocity estimator and filter, the actuation timing, all from ``linear_loop``), plus each
robot's viscous damping b as a discrete damper at its port, force -b vbar[k].  The robot's
mass, and whatever the operator and the environment are, form the terminations.  This
placement covers every passive, linear time-invariant, continuous termination by
construction:

    the robot driven by a held force f[k] + the physical damper -b q'(t) + a passive
    operator (or environment) takes in, over period k, f[k] vbar[k] T of work, and
    dissipates at least  integral b q'^2 dt >= b T vbar[k]^2  in its damper (Cauchy-Schwarz:
    the integral of q'^2 over the period is at least (integral q')^2 / T).  So what is left
    when the discrete damper b vbar is taken out, the termination seen by the two-port, takes
    in sum (f[k] - b vbar[k]) vbar[k] T >= -(stored energy at the start): it is passive.

Llewellyn's criterion on the two-port is then sufficient for stability with any passive
operator and environment, masses included.  Putting the robots' masses inside the two-port
as well would be less conservative, but its port variables would be the continuous force and
velocity of the terminations, which no discrete two-port describes exactly; the property test
(tests/test_absolute.py) checks the claim the other way round, against the exact loop.

The force architectures (force-position, four-channel) read the force sensors, a signal
inside that termination, so for them the ports move to the sensors: the two-port is the whole
loop with the robots in it (``linear_loop.sensor_ports``), and its port variables are the
force each termination exerts on its robot, held over the period, which its sensor reads,
and the interval-average velocity.  Their product is again the energy per period, and the
criterion (on the admittance Y) then covers every termination whose force is held over the
period and passive in these variables: f[k] = -Z_d(z) vbar[k] with Z_d positive real, which
needs a direct feedthrough (f[k] from the same period's vbar[k]: an implicit or predictive
termination).  No causal sampled renderer but zero is one (a strictly proper positive-real
Z_d vanishes: its real part's mean on the circle is Z_d(inf) = 0): a rendered spring
f[k] = -K q[k] has Re Z_d = -K T / 2 and, stiffer than about 2 b / T, destabilises the loop
the criterion passes.  Nor does it cover a continuous contact: the sensor samples a force
that varies within the period, which no discrete two-port of these variables describes.  So
at the sensors ``report`` always searches continuous terminations too, and says what it
found; a stiff continuous hand on a sampled force sensor is the classic way such a loop goes
unstable, and the rig's four-channel preset has one.  Where the criterion fails, some
positive-real held-force termination does destabilise the loop (tests/test_sensor_ports.py).

Sign convention: power into the two-port at each port, f v >= 0 when the termination pushes
on it.  Impedance form Z (f = Z v, f the force the termination exerts on the two-port), hybrid
form [f1, v2] = H [v1, f2] (port 1 the master, port 2 the slave).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ..config import Config
from ..model import ModelError
from .linear_loop import (
    MARGINAL,
    LinearLoop,
    closed_loop,
    controller_ports,
    is_stable,
    resolvent,
    sensor_ports,
    spectral_radius,
    spectrum,
)

ASSUMPTIONS_ABSOLUTE = (
    "two-port: eq. 18, the delay lines, the velocity estimator and filter, the actuation "
    "timing and each robot's damping b (as a discrete damper at its port); terminations: the "
    "robot's mass with any passive operator or environment",
    "port variables: the command held over a period and the interval-average velocity, whose "
    "product is the energy that crosses the port in a period",
    "left out as in the exact analysis: quantisation, noise, saturation",
    "velocity 'exact' is not covered: the sampled velocity is not a function of the samples",
)
ASSUMPTIONS_SENSOR_PORTS = (
    "two-port: the whole loop with both robots in it (the architecture's controller, the "
    "delay lines, the velocity estimator and filter, the actuation timing, each robot's mass "
    "and damping); terminations: the operator and the environment beyond the force sensors",
    "port variables: the force each termination exerts on its robot, held over a period (what "
    "its sensor reads), and the interval-average velocity, whose product is the energy that "
    "crosses the port in a period",
    "covered: every held-force termination passive in these variables (positive real, with "
    "a direct feedthrough: implicit or predictive); not covered: a causal rendered "
    "environment (a rendered spring stiffer than ~2 b/T destabilises it) and a continuous "
    "contact, searched instead for a destabilising spring, damper and mass",
    "left out as in the exact analysis: quantisation, noise, saturation",
)
GRID = 4000          # frequencies on (0, pi/T], log-spaced, before refinement
REFINE = 60          # points of each refinement around a local minimum
PLATEAU = 1e-6       # the worst margin this close to the lowest frequency's: its w -> 0 limit
SCAN_GRID = 500      # frequencies per period of absolute_limit's scan (its bisection: GRID)


def at_sensors(loop: LinearLoop) -> bool:
    """Whether the ports sit at the force sensors (the architectures that read them) rather
    than at the robots' commands (eq. 18)."""
    return loop.reads_forces()


def admittance(loop: LinearLoop, T: float, w: np.ndarray) -> np.ndarray:
    """Y(e^{jwT}), shape (len(w), 2, 2), of the ports at the sensors: each robot's
    interval-average velocity over the held forces the terminations exert on the robots
    (master, slave), power into the two-port positive."""
    A, B, C, D = sensor_ports(loop, T)
    z = np.exp(1j * np.asarray(w, dtype=float) * T)
    return C[None, :, :] @ resolvent(A, B, z) + D[None, :, :]


def immittance(loop: LinearLoop, T: float, w: np.ndarray) -> np.ndarray:
    """The form the criterion is decided on: Z at the commands, Y at the sensors."""
    return admittance(loop, T, w) if at_sensors(loop) else impedance(loop, T, w)


def impedance(loop: LinearLoop, T: float, w: np.ndarray) -> np.ndarray:
    """Z(e^{jwT}), shape (len(w), 2, 2): the force each termination exerts on the two-port
    (master, slave) over the port velocities, power into the two-port positive."""
    A, B, C = controller_ports(loop, T)
    z = np.exp(1j * np.asarray(w, dtype=float) * T)
    # u = C (zI - A)^-1 B vbar is the command the controller drives each robot with; the
    # termination feels -u and the discrete damper's b vbar
    Zc = C[None, :, :] @ resolvent(A, B, z)
    return -Zc + np.diag([loop.b_m, loop.b_s])[None, :, :]


def hybrid(Z: np.ndarray) -> np.ndarray:
    """H from Z: [f1, v2] = H [v1, f2]."""
    z11, z12, z21, z22 = Z[:, 0, 0], Z[:, 0, 1], Z[:, 1, 0], Z[:, 1, 1]
    H = np.empty_like(Z)
    H[:, 0, 0] = z11 - z12 * z21 / z22
    H[:, 0, 1] = z12 / z22
    H[:, 1, 0] = -z21 / z22
    H[:, 1, 1] = 1.0 / z22
    return H


def llewellyn(P: np.ndarray) -> np.ndarray:
    """Per frequency, the three quantities Llewellyn's criterion needs non-negative, on an
    immittance matrix P (H, or Z): Re p11, Re p22, 2 Re p11 Re p22 - Re(p12 p21) - |p12 p21|;
    shape (len, 3)."""
    r11, r22 = P[:, 0, 0].real, P[:, 1, 1].real
    p = P[:, 0, 1] * P[:, 1, 0]
    return np.stack([r11, r22, 2 * r11 * r22 - p.real - np.abs(p)], axis=1)


def rollett(P: np.ndarray) -> np.ndarray:
    """Rollett's eta = (2 Re p11 Re p22 - Re(p12 p21)) / |p12 p21|, the same number for every
    immittance form of the two-port; >= 1 is the third condition."""
    p = P[:, 0, 1] * P[:, 1, 0]
    return (2 * P[:, 0, 0].real * P[:, 1, 1].real - p.real) / np.abs(p)


def _scales(loop: LinearLoop, T: float) -> tuple[float, float]:
    """Each port's damping scale: its robot's b plus every gain of eq. 18 that acts as a
    damping at that port (Kp T, over a period)."""
    g = loop.kv + loop.kd + loop.pe + loop.kp * T
    # z11, z22 and z12 z21 do not depend on alpha (diag(1, alpha) makes the stiffness
    # symmetric), so neither does the scale
    return loop.b_m + g, loop.b_s + g


def coupling(P: np.ndarray) -> np.ndarray:
    """Re(p12 p21) + |p12 p21|, without the cancellation of its two terms where Re(p12 p21)
    < 0 (at low frequency |z12 z21| grows as 1/w^2 while the sum stays small): there it is
    (Im p)^2 / (|p| - Re p)."""
    p = P[:, 0, 1] * P[:, 1, 0]
    a = np.abs(p)
    with np.errstate(divide="ignore", invalid="ignore"):
        folded = np.where(a - p.real > 0, p.imag ** 2 / (a - p.real), 0.0)
    return np.where(p.real >= 0, p.real + a, folded)


def _margins(loop: LinearLoop, T: float, P: np.ndarray) -> np.ndarray:
    """The three conditions on P (Z at the commands, Y at the sensors), each made
    dimensionless by a fixed physical scale (so that they stay finite as w -> 0, where
    |z12 z21| grows as 1/w^2), the third with its coupling term free of cancellation and a
    rounding allowance of its product term; the criterion holds at a frequency where all
    three are >= 0.  Shape (len, 3)."""
    s1, s2 = _scales(loop, T)
    if at_sensors(loop):                 # an admittance: its scale is the inverse
        s1, s2 = 1.0 / s1, 1.0 / s2
    r11, r22 = P[:, 0, 0].real, P[:, 1, 1].real
    product = 2 * r11 * r22
    third = product - coupling(P) + 1e3 * np.finfo(float).eps * np.abs(product)
    m = np.stack([r11 / s1, r22 / s2, third / (s1 * s2)], axis=1)
    return np.where(np.isfinite(m), m, -np.inf)


@dataclass(frozen=True)
class Absolute:
    holds: bool
    margin: float            # the worst of the three conditions on its scale, >= 0: holds
    frequency: float         # rad/s of the worst point; 0.0: the limit w -> 0
    which: str               # which of the three is worst there
    period: float

    def to_dict(self) -> dict:
        return {"holds": self.holds, "margin": self.margin, "frequency": self.frequency,
                "frequency_hz": self.frequency / (2 * math.pi), "condition": self.which,
                "period": self.period}


# each of the three holds on H exactly where it holds on Z (Rollett's eta is the same on both)
CONDITIONS = ("the master port's passivity (Re h11 >= 0)",
              "the slave port's passivity (Re h22 >= 0)",
              "the coupling (2 Re h11 Re h22 - Re(h12 h21) - |h12 h21| >= 0)")
# at the sensors the criterion is decided on the admittance Y
CONDITIONS_Y = ("the master port's passivity (Re y11 >= 0)",
                "the slave port's passivity (Re y22 >= 0)",
                "the coupling (2 Re y11 Re y22 - Re(y12 y21) - |y12 y21| >= 0)")
CONDITION_OWN = ("the two-port's own stability (the loop with no operator and no environment "
                 "has a growing mode)")


def _grid(T: float, n: int = GRID) -> np.ndarray:
    """(0, pi/T]: log-spaced from well below the loop's bandwidth up to Nyquist, with the
    Nyquist frequency itself (where a sampled loop's narrow failures sit, z = -1)."""
    wn = math.pi / T
    return np.unique(np.concatenate([np.geomspace(wn * 1e-6, wn, n),
                                     np.linspace(wn / n, wn, n)]))


def evaluate(loop: LinearLoop, T: float, grid: int = GRID) -> Absolute:
    """Llewellyn's criterion at period T over (0, pi/T], refined around the lowest local
    minima of the margin so that a narrow failure between grid points is found.  Decided on
    the impedance form (the same verdict as on H, better conditioned at low frequency);
    the margin reported is the worst of the three conditions, each on its physical scale."""
    if at_sensors(loop):
        own = _own_instability(loop, T)
        if own is not None:
            return own
    w = _grid(T, grid)
    m = np.min(_margins(loop, T, immittance(loop, T, w)), axis=1)
    interior = np.flatnonzero((m[1:-1] <= m[:-2]) & (m[1:-1] <= m[2:])) + 1
    candidates = sorted(set(interior.tolist()) | {int(np.argmin(m)), len(w) - 1},
                        key=lambda i: m[i])[:8]
    best_w, best_m = float(w[int(np.argmin(m))]), float(np.min(m))
    for i in candidates:
        wf = np.linspace(w[max(i - 1, 0)], w[min(i + 1, len(w) - 1)], REFINE)
        mf = np.min(_margins(loop, T, immittance(loop, T, wf)), axis=1)
        j = int(np.argmin(mf))
        if mf[j] < best_m:
            best_w, best_m = float(wf[j]), float(mf[j])
    mb = _margins(loop, T, immittance(loop, T, np.array([best_w])))[0]
    if best_w <= 1e3 * w[0] and abs(m[0] - best_m) <= PLATEAU * max(1.0, abs(best_m)):
        best_w = 0.0     # the margin's infimum is its limit as w -> 0: no frequency of its own
    names = CONDITIONS_Y if at_sensors(loop) else CONDITIONS
    return Absolute(holds=best_m >= 0.0, margin=best_m, frequency=best_w,
                    which=names[int(np.argmin(mb))], period=T)


def _own_instability(loop: LinearLoop, T: float) -> Absolute | None:
    """Llewellyn's criterion presumes a stable two-port.  At the commands it is, by
    construction (the controller's poles are its integrators, its filter and its delay
    lines); at the sensors the two-port is the whole loop with nothing attached, which can
    itself be unstable - then no termination at all is a passive one that destabilises it.
    The dominant mode as a failure, or None."""
    try:
        A, e = closed_loop(loop, T, "released-free")
    except ModelError:
        return Absolute(False, -math.inf, math.pi / T, CONDITION_OWN, T)
    lam = spectrum(A, e)
    if len(lam) == 0:
        return None
    i = int(np.argmax(np.abs(lam)))
    rho = float(abs(lam[i]))
    if rho <= 1.0 + MARGINAL:
        return None
    return Absolute(False, 1.0 - rho, abs(float(np.angle(lam[i]))) / T, CONDITION_OWN, T)


def absolute_limit(loop: LinearLoop, period: float, hi_factor: float = 20.0,
                   steps: int = 40, rtol: float = 1e-5, grid: int = GRID) -> float | None:
    """T_max_absolute: the largest period up to which the criterion holds from the shortest
    period scanned on (a scan, then a bisection at the first failure, as for T_max); None
    when it fails already at the shortest.  The scan runs on a grid of SCAN_GRID
    frequencies, refined as always; the bisection, and the point before it, on ``grid``."""
    hi = min(hi_factor * period, loop.max_period())
    Ts = np.geomspace(period / hi_factor, hi, steps)
    scan = min(grid, SCAN_GRID)
    if not evaluate(loop, float(Ts[0]), grid).holds:
        return None
    prev = float(Ts[0])
    for T in Ts[1:]:
        if not evaluate(loop, float(T), scan).holds:
            if not evaluate(loop, prev, grid).holds:
                up = prev           # the coarse scan passed a failure the fine grid sees
                lo = float(Ts[0])
            else:
                lo, up = prev, float(T)
            for _ in range(60):
                mid = math.sqrt(lo * up)
                if evaluate(loop, mid, grid).holds:
                    lo = mid
                else:
                    up = mid
                if up / lo - 1 < rtol:
                    break
            return lo
        prev = float(T)
    return math.inf


# ---- a counterexample ------------------------------------------------------------------------


@dataclass(frozen=True)
class Termination:
    """A passive operator (on the master) and environment (on the slave): an added mass, a
    spring and a damper each, all >= 0."""
    op_m: float
    op_k: float
    op_b: float
    env_m: float
    env_k: float
    env_b: float

    def apply(self, loop: LinearLoop) -> LinearLoop:
        return replace(loop, m_m=loop.m_m + self.op_m, m_s=loop.m_s + self.env_m,
                       op_k=self.op_k, op_b=self.op_b, wall_k=self.env_k, wall_b=self.env_b,
                       has_wall=True)

    def describe(self) -> str:
        """In the plant's units: position in rad, force as the command, in V."""
        def part(m, k, b):
            bits = [f"stiffness {k:.3g} V/rad" if k else "",
                    f"damping {b:.3g} V s/rad" if b else "",
                    f"added mass {m:.3g} V s^2/rad" if m else ""]
            return ", ".join(x for x in bits if x)
        op = part(self.op_m, self.op_k, self.op_b)
        env = part(self.env_m, self.env_k, self.env_b)
        sides = ([f"an operator of {op}"] if op else []) + (
            [f"an environment of {env}"] if env else [])
        return " and ".join(sides) or "no operator and no environment"


def rho_with(loop: LinearLoop, T: float, term: Termination) -> float:
    """The exact closed loop's spectral radius with these terminations (linear_loop's held
    operator and wall contact, the mass added to each robot)."""
    return spectral_radius(term.apply(loop), T, "held-contact")


def counterexample(loop: LinearLoop, T: float, seed: int = 0,
                   budget: int = 3000) -> tuple[Termination, float] | None:
    """A passive termination that makes the exact loop unstable at T, searched by
    differential evolution over decades of mass, stiffness and damping (scaled by the
    robots' own), or None if none was found within ``budget`` evaluations."""
    from scipy.optimize import differential_evolution

    m0, b0 = max(loop.m_m, loop.m_s), max(loop.b_m, loop.b_s)
    k0 = b0 / T
    # log10 of (mass / m0, stiffness / k0, damping / b0) per side; -9 stands for none
    bounds = [(-9, 3), (-9, 5), (-9, 3)] * 2

    def term(x) -> Termination:
        def v(e, s):
            return 0.0 if e <= -8.5 else s * 10.0 ** e
        return Termination(v(x[0], m0), v(x[1], k0), v(x[2], b0),
                           v(x[3], m0), v(x[4], k0), v(x[5], b0))

    found: list[tuple[Termination, float]] = []

    def cost(x) -> float:
        t = term(x)
        r = rho_with(loop, T, t)
        if not math.isfinite(r):
            r = 10.0
        if not is_stable(r) and r > 1.0 + 1e-6:
            found.append((t, r))
        return -r

    def stop(*_args, **_kw) -> bool:
        return bool(found)

    popsize = 15
    differential_evolution(cost, bounds, seed=seed, maxiter=max(1, budget // (popsize * 6)),
                           popsize=popsize, tol=0, polish=False, callback=stop)
    if not found:
        return None
    return _simplified(loop, T, *max(found, key=lambda tr: tr[1]))


def _simplified(loop: LinearLoop, T: float, t: Termination, r: float) -> tuple[Termination, float]:
    """The termination with every part it does not need removed (the search leaves traces of
    1e-10 of this and that): each part, smallest first, set to zero while the loop stays
    unstable without it."""
    fields = sorted(t.__dict__, key=lambda f: getattr(t, f))
    for f in fields:
        if getattr(t, f) == 0.0:
            continue
        trial = replace(t, **{f: 0.0})
        rt = rho_with(loop, T, trial)
        if math.isfinite(rt) and not is_stable(rt) and rt > 1.0 + 1e-6:
            t, r = trial, rt
    return t, r


EQUALITY = 1e-9     # the coupling condition within this of its terms' size: met with equality


def equality_everywhere(loop: LinearLoop, T: float, grid: int = SCAN_GRID) -> bool:
    """Whether the coupling condition holds with equality (to rounding) at nearly every
    frequency (90 % of a grid), as for the ideal four-channel, whose Y has rank one; then the
    margin and its frequency mean nothing, and the verdict is marginal."""
    P = immittance(loop, T, _grid(T, grid))
    r11, r22 = P[:, 0, 0].real, P[:, 1, 1].real
    p = P[:, 0, 1] * P[:, 1, 0]
    size = 2 * np.abs(r11 * r22) + np.abs(p.real) + np.abs(p)
    third = 2 * r11 * r22 - coupling(P)
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = np.abs(third) / size
    return bool(np.mean(rel <= EQUALITY) >= 0.9)


def _ce_dict(ce: tuple[Termination, float] | None) -> dict | None:
    if ce is None:
        return None
    t, r = ce
    return {"termination": t.__dict__, "spectral_radius": r, "text": t.describe()}


def report(cfg: Config, search: bool = True) -> dict:
    """What ``analyze`` says about absolute stability at the config's period."""
    loop = LinearLoop.from_config(cfg)
    T = cfg.period
    sensors = at_sensors(loop)
    assumptions = list(ASSUMPTIONS_SENSOR_PORTS if sensors else ASSUMPTIONS_ABSOLUTE)
    if loop.velocity == "exact" and not sensors:
        return {"covered": False, "reason": ASSUMPTIONS_ABSOLUTE[3], "assumptions": assumptions}
    ev = evaluate(loop, T)
    out = {"covered": True, "ports": "sensors" if sensors else "commands", **ev.to_dict(),
           "equality_everywhere": ev.holds and equality_everywhere(loop, T),
           "T_max_absolute": absolute_limit(loop, T), "assumptions": assumptions,
           "counterexample": None}
    if out["T_max_absolute"] is not None and math.isinf(out["T_max_absolute"]):
        out["T_max_absolute"] = None
        # the end of absolute_limit's scan: the filter's own limit may come first
        out["T_max_absolute_beyond"] = min(20.0 * T, loop.max_period())
    if search and (not ev.holds or sensors):
        # at the sensors a continuous contact is outside what the criterion covers, so the
        # search runs whatever it says: it is the only word on a physical hand and wall
        out["counterexample"] = _ce_dict(counterexample(loop, T))
    return out


def verdict_line(cfg: Config) -> str:
    """One line for a run's start-up report: the criterion at the config's period only (no
    limit, no search: tens of ms)."""
    loop = LinearLoop.from_config(cfg)
    if loop.velocity == "exact" and not at_sensors(loop):
        return "not evaluated (velocity 'exact')"
    try:
        ev = evaluate(loop, cfg.period)
    except ValueError as e:
        return f"not evaluated ({e})"
    at = f"margin {ev.margin:+.3g} at {_where(ev)}"
    if at_sensors(loop):
        if ev.holds:
            return (f"YES for held-force terminations passive in the period's variables, {at}; "
                    "a continuous hand or wall, or a causal rendered one, is not covered "
                    "(`bilateral analyze` searches a continuous one)")
        return (f"NO, {at}: stable only with the operator and environment the config "
                "describes")
    if ev.holds:
        marginal = "; marginal: Kp = 0 leaves the positions free" if loop.kp == 0 else ""
        return (f"YES, {at}: no growing mode with any passive operator and environment"
                + marginal)
    return (f"NO, {at}: stable only with the operator and environment the config describes "
            "(`bilateral analyze` finds one that is not)")


def _where(ev: Absolute) -> str:
    return "w -> 0" if ev.frequency == 0.0 else f"{ev.frequency / (2 * math.pi):.4g} Hz"
