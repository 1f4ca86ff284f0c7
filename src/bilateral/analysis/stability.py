"""Is a configuration stable before a motor moves?  The paper's bound and the exact answer,
and how far the full nonlinear simulation agrees: `bilateral analyze`'s report.

Three things are computed for a Config:

* **eq. 21**, the paper's closed-form condition ``b > Kp T + 2 Kd - 2 Pe - 2 Kv`` per side,
  reported as the paper's claim together with what it leaves out (limits.py);
* **the Kd rule** of [27]: ``Kd >= (nu / 2) Kp`` with ``nu = (d1 + d2) T`` (limits.py);
* **the exact limit**: the linear discrete-time closed loop of the sampled system
  (linear_loop.py), built state by state from the same model the C loop runs, for every mode
  the rig can be in.  Its spectral radius at the configured period, and T_max, the smallest
  period at which the spectral radius reaches 1, found by a scan plus bisection (limits.py).
  Windows that re-stabilise above T_max are reported too: stability need not be monotone in
  T.  The gate (gate.py) refuses a period at or above it.

Left out of the exact analysis, and said so in every report: encoder quantisation, sensor
noise, command saturation, and the wall's one-sidedness (each mode is linear; switching
between them is not analysed).  `validate` runs the full nonlinear simulation around T_max
to show how much those matter: that check (``mode_config``, ``nonlinear_check``) and the
report (``analyze``) are here.

The names of the parts are importable from here too (``stability.LinearLoop``,
``stability.limits``, ``stability.gate``, ...): the maps, the tests and the benches use them.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ..config import Config
from ..errors import ConfigError
from .gate import GateResult, gate
from .limits import ASSUMPTIONS_EQ21, Limit, eq21, find_limit, kd_rule, limits
from .linear_loop import (
    ASSUMPTIONS_EXACT,
    MARGINAL,
    MODES,
    LinearLoop,
    closed_loop,
    is_stable,
    plant_matrices,
    spectral_radius,
    spectrum,
)

__all__ = [
    "ASSUMPTIONS_EQ21", "ASSUMPTIONS_EXACT", "MARGINAL", "MODES", "GateResult", "Limit",
    "LinearLoop", "analyze", "closed_loop", "eq21", "find_limit", "gate", "is_stable",
    "kd_rule", "limits", "mode_config", "nonlinear_check", "plant_matrices",
    "spectral_radius", "spectrum", "with_period",
]

DECAY_FACTOR = 0.5   # nonlinear check: the offset must at least halve to count as decayed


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
        # contact modes exist only when a wall is configured (LinearLoop.modes)
        assert wall is not None, f"mode {mode} without a wall"
        depth = 0.05
        qs = wall.position + depth
        if cfg.controller.architecture == "position-position":
            # slave: 0 = -Kp (q_s - a q_m) - K_e depth; master: 0 = F - K_h q_m - Kp (q_m - q_s/a)
            qm = (kp * qs + wall.stiffness * depth) / (a * kp)
            force = kh * qm + kp * (qm - qs / a)
        else:
            qm, force = _force_architecture_rest(cfg, kh, qs, -wall.stiffness * depth)
    else:
        qm = qs = 0.0
        if wall is not None:
            sets += ["environment.wall=null"]
    sets += [f"operator.force={{type: step, start: 0.0, amplitude: {force!r}}}",
             f"plant.slave.q0={qs!r}", f"plant.master.q0={qm + 0.1!r}", "operator.release=null",
             # the check measures the loop's own decay from the offset: no start-up blend
             "rt.engage_time=0"]
    return config_mod.with_overrides(cfg, sets), (qm, qs)


def _force_architecture_rest(cfg: Config, kh: float, qs: float, fs: float) -> tuple[float, float]:
    """(q_m, F): the master's rest position and the constant operator force that hold the
    slave at q_s in the wall (its force fs on the slave) under a force-sensing architecture,
    from the law at rest (velocities 0, so delays do not matter; the measured forces are
    f_m = F - K_h q_m on the master and fs on the slave):
    force-position  slave 0 = -Kp (q_s - a q_m) + fs;  master 0 = c2 a fs + F - K_h q_m
    four-channel    slave 0 = -Kp (q_s - a q_m) + c3 f_m / a + (1 + c5) fs
                    master 0 = -Kp (q_m - q_s / a) + c2 a fs + (1 + c6) f_m"""
    c, f = cfg.controller, cfg.controller.force
    a, kp = c.alpha, c.kp
    if c.architecture == "force-position":
        qm = (kp * qs - fs) / (kp * a)
        return qm, kh * qm - f.feedback * a * fs
    c2, c3, c5, c6 = f.feedback, f.feedforward, f.local_slave, f.local_master
    M = np.array([[kp * a - c3 * kh / a, c3 / a], [-kp - (1 + c6) * kh, 1 + c6]])
    rhs = np.array([kp * qs - (1 + c5) * fs, -kp * qs / a - c2 * a * fs])
    qm, force = np.linalg.solve(M, rhs)
    return float(qm), float(force)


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
    wall = c.environment.wall
    if mode.endswith("contact") and wall is not None and np.any(qs <= wall.position):
        notes.append("the slave left the wall")
    return {**base, "outcome": outcome,
            "measure": (f"{what}: RMS over the last tenth is {growth:.3g}x that over the first "
                        f"tenth (peak {peak:.3g} rad)"
                        + "".join(f"; {n_}" for n_ in notes)),
            "first_rms": first, "last_rms": last, "growth": growth}


def network(cfg: Config) -> dict | None:
    """The channel's variable delay (analysis/variable_delay.py): every constant pair of the
    delays it can hold, and arbitrary switching of the ages up to the timeout where it loses
    packets (up to its longest delay where it does not); None without a channel model or
    with constant delays and no losses."""
    from ..config.schema import channel_max_age
    from . import variable_delay
    from .gate import channel_ages

    if cfg.channel is None:
        return None
    fwd, bwd, _ = channel_ages(cfg)
    top = channel_max_age(cfg.channel.timeout, cfg.period)
    ages = tuple(top if one.loss.type != "none" else hi
                 for one, (_, hi) in ((cfg.channel.forward, fwd), (cfg.channel.backward, bwd)))
    d = cfg.controller.delay
    if (fwd == (d.forward, d.forward) == (ages[0], ages[0])
            and bwd == (d.backward, d.backward) == (ages[1], ages[1])):
        return None     # the constant delays the exact analysis above has
    return variable_delay.report(cfg, cfg.period, fwd, bwd, (ages[0], ages[1]))


def analyze(cfg: Config, validate: bool = True, absolute: bool = True) -> dict:
    """The full report as one JSON-ready dict; ``absolute``: with Llewellyn's criterion on the
    two-port (``two_port.report``), its limit and, where it fails, a counterexample."""
    from . import two_port
    from .small_gain import eq10

    lims = limits(cfg)
    g = gate(cfg, lims)
    report = {
        "config": cfg.name,
        "config_hash": cfg.hash(),
        "period": cfg.period,
        "eq21_T_max": eq21(cfg),
        "eq21_assumptions": list(ASSUMPTIONS_EQ21),
        "eq10": eq10(cfg),
        "kd_rule": kd_rule(cfg),
        "kd_rule_ok": kd_rule(cfg)["ok"],
        "modes": {m: lim.to_dict() for m, lim in lims.items()},
        "T_max": None if math.isinf(g.T_max) else g.T_max,
        "critical_mode": g.mode,
        "margin": g.margin if math.isfinite(g.margin) else None,
        "stable": g.ok,
        "verdict": g.message,
        "exact_assumptions": list(ASSUMPTIONS_EXACT),
        "absolute": two_port.report(cfg) if absolute else None,
        "network": network(cfg),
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
