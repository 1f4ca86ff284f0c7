"""Transparency: the impedance the operator feels, Z_t(e^{jwT}) = F_h / V_m, against the
environment's Z_e, from the exact linear model.

The operator's force F_h is taken as held over each period (as the commands are) and the
master's velocity as its interval average vbar = (q[k+1] - q[k]) / T, the two-port's port
variables (``two_port``), so that F_h vbar T is the energy the operator puts in per period.

Two constructions, which tests/test_absolute.py holds equal:

- :func:`transmitted`: the closed loop of ``linear_loop`` with the operator released (no
  hand spring or damper: the operator is the source) and the slave free or against the
  config's wall, with F_h as an input to the master's plant;
- :func:`transmitted_hybrid`: the paper's composition through the two-port's hybrid matrix,
  Z_in = (h11 + dh Z_L) / (1 + h22 Z_L) with dh = h11 h22 - h12 h21, Z_L the slave robot with
  the environment as a discrete termination, plus the master robot the operator pushes on.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from .. import model
from ..config import Config
from . import two_port
from .linear_loop import LinearLoop, closed_loop, resolvent

BAND_DB = 3.0        # the transparent band: |Z_t / Z_e| within this of 0 dB ...
BAND_DEG = 30.0      # ... and its phase within this of 0


def _source_loop(loop: LinearLoop) -> LinearLoop:
    """The operator as the source: no hand spring or damper on the master."""
    return replace(loop, op_k=0.0, op_b=0.0)


def transmitted(loop: LinearLoop, T: float, w: np.ndarray, contact: bool) -> np.ndarray:
    """Z_t at w (rad/s) from the closed loop with the operator's force as its input
    (closed_loop's operator_input column: it drives the master's plant, and a force sensor
    on the master reads it): x[k+1] = A x[k] + b F_h[k], vbar_m[k] = c x[k] + d F_h[k]."""
    lp = _source_loop(loop)
    mode = "released-contact" if contact else "released-free"
    A_in, _ = closed_loop(lp, T, mode, operator_input=True)
    n = A_in.shape[0] - 1
    A, b = A_in[:n, :n], A_in[:n, n]
    # the layout puts the master's position first (linear_loop._Layout)
    c = (A[0] - np.eye(n)[0]) / T
    d = b[0] / T
    z = np.exp(1j * np.asarray(w, dtype=float) * T)
    y = resolvent(A, b[:, None], z)[..., 0]
    return 1.0 / (y @ c + d)


def robot_admittance(m: float, b: float, k: float, bg: float, T: float,
                     w: np.ndarray) -> np.ndarray:
    """vbar / F for a robot of mass m and damping b (with a spring k and damper bg to ground)
    driven by a force held over each period: the exact ZOH of the plant."""
    phi, gam = model.zoh(*model.side_matrices(m, b, k, bg), T)
    z = np.exp(1j * np.asarray(w, dtype=float) * T)
    c = (phi[0] - np.eye(2)[0]) / T
    out = np.empty(len(z), dtype=complex)
    for i, zi in enumerate(z):
        out[i] = c @ np.linalg.solve(zi * np.eye(2) - phi, gam) + gam[0] / T
    return out


def transmitted_hybrid(loop: LinearLoop, T: float, w: np.ndarray, contact: bool) -> np.ndarray:
    """Z_t by the two-port's hybrid matrix: the robots' own dampers are inside the two-port
    (two_port's placement), so each robot, as the termination, is its admittance's inverse
    less that damper."""
    lp = _source_loop(loop)
    H = two_port.hybrid(two_port.impedance(lp, T, w))
    ke, be = (lp.wall_k, lp.wall_b) if contact else (0.0, 0.0)
    Z_L = 1.0 / robot_admittance(lp.m_s, lp.b_s, ke, be, T, w) - lp.b_s
    h11, h12, h21, h22 = H[:, 0, 0], H[:, 0, 1], H[:, 1, 0], H[:, 1, 1]
    dh = h11 * h22 - h12 * h21
    Z_in = (h11 + dh * Z_L) / (1.0 + h22 * Z_L)
    return 1.0 / robot_admittance(lp.m_m, lp.b_m, 0.0, 0.0, T, w) - lp.b_m + Z_in


def wall_impedance(loop: LinearLoop, w: np.ndarray) -> np.ndarray:
    """The wall as the operator should feel it: k / (jw) + b."""
    return loop.wall_k / (1j * np.asarray(w)) + loop.wall_b


def _band(w: np.ndarray, ratio: np.ndarray) -> tuple[float, float] | None:
    """The widest contiguous band (rad/s) where Z_t / Z_e is within BAND_DB of 0 dB and
    within BAND_DEG of 0 degrees: the magnitude alone would count the crossing where the
    master's inertia matches the wall's stiffness, 150 degrees out of phase, as transparent."""
    ok = (np.abs(20 * np.log10(np.abs(ratio))) <= BAND_DB) & \
        (np.abs(np.degrees(np.angle(ratio))) <= BAND_DEG)
    best, start = None, None
    for i, v in enumerate(np.append(ok, False)):
        if v and start is None:
            start = i
        elif not v and start is not None:
            if best is None or w[i - 1] / w[start] > best[1] / best[0]:
                best = (float(w[start]), float(w[i - 1]))
            start = None
    return best


def frequencies(T: float, n: int = 400) -> np.ndarray:
    return np.geomspace(2 * math.pi * 0.01, 0.999 * math.pi / T, n)


def report(cfg: Config) -> dict:
    """``analyze --transparency``: Z_t in free space and against the wall, |Z_t / Z_e| with
    the band within +-3 dB."""
    loop = LinearLoop.from_config(cfg)
    T = cfg.period
    w = frequencies(T)
    free = transmitted(loop, T, w, contact=False)
    out = {"frequency_hz": (w / (2 * math.pi)).tolist(),
           "free": {"magnitude": np.abs(free).tolist(),
                    "phase_deg": np.degrees(np.angle(free)).tolist(),
                    "at_hz": {str(f): float(abs(transmitted(loop, T, np.array([2 * math.pi * f]),
                                                            False)[0]))
                              for f in (1.0, 10.0) if 2 * math.pi * f < math.pi / T}},
           "wall": None}
    if loop.has_wall and loop.wall_k > 0:
        wall = transmitted(loop, T, w, contact=True)
        ratio = wall / wall_impedance(loop, w)
        db = 20 * np.log10(np.abs(ratio))
        band = _band(w, ratio)
        out["wall"] = {"magnitude": np.abs(wall).tolist(),
                       "phase_deg": np.degrees(np.angle(wall)).tolist(),
                       "ratio_db": db.tolist(),
                       "ratio_phase_deg": np.degrees(np.angle(ratio)).tolist(),
                       "band_hz": None if band is None else [b / (2 * math.pi) for b in band],
                       "low_frequency_ratio_db": float(db[0])}
    return out


def build_figure(cfg: Config, rep: dict, verdict: str | None = None):
    """The Bode plot of :func:`report`'s ``rep`` as a Figure (None when it covers nothing)."""
    from ..inspect.plots import caption, legend_outside, new_figure

    if rep.get("covered") is False:
        return None     # nothing to draw (the report says why)
    f = np.array(rep["frequency_hz"])
    fig = new_figure(9, 6)
    a1, a2 = fig.subplots(2, 1, sharex=True)
    a1.loglog(f, rep["free"]["magnitude"], label="|Z_t|, free space")
    if rep["wall"]:
        a1.loglog(f, rep["wall"]["magnitude"], label="|Z_t|, against the wall")
        loop = LinearLoop.from_config(cfg)
        a1.loglog(f, np.abs(wall_impedance(loop, 2 * math.pi * f)), "k--", lw=1,
                  label="|Z_e|, the wall")
        a2.semilogx(f, rep["wall"]["ratio_db"], label="|Z_t / Z_e| (dB)")
        a2.axhspan(-BAND_DB, BAND_DB, color="tab:green", alpha=0.15,
                   label=f"within +-{BAND_DB:g} dB")
        a2.set_ylabel("|Z_t / Z_e| (dB)")
    else:
        a2.semilogx(f, rep["free"]["phase_deg"], label="phase of Z_t, free space")
        a2.set_ylabel("phase of Z_t (deg)")
    a1.set_ylabel("|Z_t| (V s/rad)")
    a1.set_xlabel("frequency (Hz)")
    a1.tick_params(labelbottom=True)
    a2.set_xlabel("frequency (Hz)")
    fig.suptitle(f"{cfg.name}: transmitted impedance\n{caption(cfg, verdict)}", fontsize=9)
    for a in (a1, a2):
        a.grid(alpha=0.3, which="both")
        legend_outside(a)
    return fig


def plot(path, cfg: Config, rep: dict, verdict: str | None = None) -> None:
    fig = build_figure(cfg, rep, verdict)
    if fig is not None:
        fig.savefig(path, dpi=100)
