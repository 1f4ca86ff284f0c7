"""What `bilateral identify` knows before anything moves, from the config's own model.

* ``centring_gain``: identify.centring, or the gain chosen here: the weakest of a doubling
  series from m (pi f_lo / 2)^2 (a loop a quarter of the way to the band's low edge) whose
  predicted excursion stays within half the room the position limit leaves.
* ``predict``: the run on the config's model, linear and without quantisation, as two
  scipy ``lfilter`` calls: excursion, speed and command against the loop's limits.
* ``centring_verdict``: the centring loop's closed-loop poles at the period, for the gate.

The model is the one being identified, so it can be wrong: a run is refused when the
prediction comes within PREDICTION_MARGIN of a limit, and the loop's own limits still stop a
run that goes further than predicted.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from .. import model
from ..config import Config
from ..config.schema import Plant
from . import excitation

PREDICTION_MARGIN = 0.8     # of a limit: the most the predicted run may reach
ROOM_FRACTION = 0.5         # of the position limit's room: what the chosen centring aims at
MAX_DOUBLINGS = 40
MARGINAL = 1e-9


def driven_plant(cfg: Config) -> Plant:
    assert cfg.identify is not None
    return cfg.plant.master if cfg.identify.side == "master" else cfg.plant.slave


def closed_loop(cfg: Config, kc: float, plant: Plant | None = None) -> tuple[np.ndarray, np.ndarray,
                                                                          np.ndarray]:
    """(A, B, C) of the driven drive under the centring loop, input the excitation, outputs
    (q - q[0], v): x = (q, v), plus the command in flight with next-sample actuation."""
    p = plant or driven_plant(cfg)
    phi, gam = model.zoh(*model.side_matrices(p.mass, p.damping, 0.0, 0.0), cfg.period)
    if cfg.controller.actuation == "next_sample":
        # u[k] = e[k-1] - kc q[k-1]: the drive applies the previous period's command
        a = np.array([[phi[0, 0], phi[0, 1], gam[0]],
                      [phi[1, 0], phi[1, 1], gam[1]],
                      [-kc, 0.0, 0.0]])
        b = np.array([0.0, 0.0, 1.0])
        c = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    else:
        a = phi - kc * np.outer(gam, [1.0, 0.0])
        b = gam.copy()
        c = np.eye(2)
    return a, b, c


def spectral_radius(cfg: Config, kc: float, plant: Plant | None = None) -> float:
    a, _, _ = closed_loop(cfg, kc, plant)
    return float(max(abs(np.linalg.eigvals(a))))


@dataclass(frozen=True)
class Prediction:
    kc: float
    peak_excursion: float     # rad, |q - q0|
    peak_position: float      # rad, |q|
    peak_velocity: float      # rad/s
    peak_command: float       # V, before saturation
    trip: str | None          # the first limit the run comes within the margin of, and when
    spectral_radius: float


def _response(a, b, c, e: np.ndarray) -> np.ndarray:
    """Outputs (rows) of x+ = A x + B e, y = C x from rest, by transfer functions."""
    from scipy.signal import ss2tf

    out = np.empty((c.shape[0], e.size))
    for i in range(c.shape[0]):
        num, den = ss2tf(a, b[:, None], c[i:i + 1], np.zeros((1, 1)))
        out[i] = lfilter(num[0], den, e)
    return out


def predict(cfg: Config, kc: float | None = None) -> Prediction:
    assert cfg.identify is not None
    kc = centring_gain(cfg) if kc is None else kc
    ex = cfg.identify.excitation
    e = excitation.samples(ex, cfg.period, cfg.n_periods, cfg.seed)
    rho = spectral_radius(cfg, kc)
    a, b, c = closed_loop(cfg, kc)
    if rho > 1.0 + MARGINAL:
        return Prediction(kc, math.inf, math.inf, math.inf, math.inf,
                          f"the centring loop is unstable (spectral radius {rho:.6f})", rho)
    dq, v = _response(a, b, c, e)
    q0 = driven_plant(cfg).q0
    u = e - kc * dq
    lim = cfg.limits
    trip = None
    for name, series, limit, unit in (("position", q0 + dq, lim.position, "rad"),
                                      ("velocity", v, lim.velocity, "rad/s"),
                                      ("command", u, lim.command, "V")):
        if limit is None:
            continue
        over = np.flatnonzero(np.abs(series) > PREDICTION_MARGIN * limit)
        if over.size:
            k = int(over[0])
            trip = (f"the config's model predicts |{name}| {abs(series[k]):.3g} {unit} at "
                    f"t = {k * cfg.period:.3f} s, over {PREDICTION_MARGIN:.0%} of limits."
                    f"{name} ({limit:g} {unit})")
            break
    wall = cfg.environment.wall
    if trip is None and cfg.identify.side == "slave" and wall is not None:
        reach = np.flatnonzero(q0 + dq >= wall.position)
        if reach.size:
            trip = (f"the config's model predicts the slave reaches environment.wall "
                    f"({wall.position:g} rad) at t = {reach[0] * cfg.period:.3f} s; the fit "
                    "needs a free motor: lower the amplitude or raise the centring")
    return Prediction(kc, float(np.max(np.abs(dq))), float(np.max(np.abs(q0 + dq))),
                      float(np.max(np.abs(v))), float(np.max(np.abs(u))), trip, rho)


def centring_gain(cfg: Config) -> float:
    """identify.centring, or the chosen gain (module docstring)."""
    assert cfg.identify is not None
    if cfg.identify.centring is not None:
        return cfg.identify.centring
    try:
        return _chosen_gain(cfg)
    except TypeError:   # a config that does not hash (never one load() builds)
        return _chosen_gain.__wrapped__(cfg)


@functools.lru_cache(maxsize=16)
def _chosen_gain(cfg: Config) -> float:
    assert cfg.identify is not None
    p = driven_plant(cfg)
    ex = cfg.identify.excitation
    kc = p.mass * (math.pi * ex.f_lo / 2.0) ** 2
    room = (cfg.limits.position - abs(p.q0)) if cfg.limits.position is not None else math.inf
    if not room > 0:
        return kc
    best = kc
    for _ in range(MAX_DOUBLINGS):
        pr = predict(cfg, kc)
        if pr.spectral_radius > 1.0 - MARGINAL:
            break                       # stiffer only rings more: keep the last stable one
        best = kc
        if pr.peak_excursion <= ROOM_FRACTION * room:
            return kc
        kc *= 2.0
    return best


def centring_t_max(cfg: Config, kc: float) -> float:
    """The longest period at which the centring loop stays stable on the config's model
    (inf: at every period up to 1 s), by bisection on its spectral radius."""
    import dataclasses

    def stable(T: float) -> bool:
        return spectral_radius(dataclasses.replace(cfg, period=T), kc) <= 1.0 + MARGINAL

    if kc <= 0.0 or stable(1.0):
        return math.inf
    lo, hi = cfg.period if stable(cfg.period) else 0.0, 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    return hi
