"""From a Config to the numbers the loop runs on.

This is the one place where the continuous model (docs/model-and-config.md) becomes
discrete: the exact zero-order-hold matrices (scipy's matrix exponential), the velocity
filter's pole, and the operator's force profile as a breakpoint table.  The C core and the
Python twin both take the dict that :func:`loop_spec` returns, so they cannot disagree about
the model, only about the arithmetic, which is what the conformance suite checks.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm

from . import _rt
from .config import Config
from .config.schema import ChannelDirection, channel_max_age, jitter_substeps
from .errors import BadInput


class ModelError(BadInput):
    """A valid config whose numbers make no usable discrete model."""

VELOCITY_CODES = {"exact": _rt.VEL_EXACT, "difference": _rt.VEL_DIFFERENCE,
                  "filtered": _rt.VEL_FILTERED}
RESET_WINDOW_S = 1.0  # s a reset request stays pending (rt_ext/bilateral_rt.h, reset_pending)
ACTUATION_CODES = {"immediate": _rt.ACT_IMMEDIATE, "next_sample": _rt.ACT_NEXT_SAMPLE}
# rt_ext/bilateral_rt.h enum bl_architecture (the C core range-checks the code it is given)
ARCHITECTURE_CODES = {"position-position": _rt.ARCH_POSITION_POSITION,
                      "force-position": _rt.ARCH_FORCE_POSITION,
                      "four-channel": _rt.ARCH_FOUR_CHANNEL}


def side_matrices(mass: float, damping: float, k: float, b: float) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (A, B) of m q'' + (damping + b) q' + k q = u, state x = (q, q')."""
    a = np.array([[0.0, 1.0], [-k / mass, -(damping + b) / mass]])
    bb = np.array([0.0, 1.0 / mass])
    return a, bb


def zoh(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation of x' = A x + B u with u held over dt.

    Uses the block-matrix exponential expm([[A, B], [0, 0]] dt) = [[Phi, Gamma], [0, 1]],
    which stays exact when A is singular (a free mass), unlike A^-1 (Phi - I) B.
    """
    n = a.shape[0]
    m = np.zeros((n + 1, n + 1))
    m[:n, :n] = a
    m[:n, n] = b
    e = expm(m * dt)
    if not np.isfinite(e).all():
        raise ModelError(f"the exact ZOH over {dt:g} s is not finite (stiffness {-a[1, 0]:g} per "
                         f"unit mass, damping {-a[1, 1]:g}): the values are too extreme")
    return e[:n, :n], e[:n, n]


def filter_pole(cutoff_hz: float, period: float) -> float:
    """Pole a of y[k] = a y[k-1] + (1 - a) x[k] whose -3 dB point is exactly cutoff_hz.

    The usual a = exp(-2 pi fc T) puts the corner 8% high at the rig's 50 Hz and 3 ms
    (fc T = 0.15); solving |H(e^{j w_c T})|^2 = 1/2 for a instead gives
    a^2 - 2 (2 - cos w_c T) a + 1 = 0, whose root inside the unit circle is taken.
    """
    c = 2.0 - math.cos(2.0 * math.pi * cutoff_hz * period)
    return c - math.sqrt(c * c - 1.0)


def _zoh_pair(mass, damping, k, b, wall, dt) -> list[float]:
    """[phi(4), gam(2)] for free space then for wall contact, flattened for the C spec."""
    out: list[float] = []
    for extra_k, extra_b in ((0.0, 0.0), (wall.stiffness, wall.damping) if wall else (0.0, 0.0)):
        phi, gam = zoh(*side_matrices(mass, damping, k + extra_k, b + extra_b), dt)
        out.extend(float(x) for x in phi.ravel())
        out.extend(float(x) for x in gam)
    return out


def loop_spec(cfg: Config) -> dict:
    """The flat parameter dict taken by both ``_rt.Loop`` and ``reference.Loop``."""
    c = cfg.controller
    T = cfg.period
    h = T / cfg.environment.substeps
    wall = cfg.environment.wall
    op = cfg.operator

    def side(plant, ground_k, ground_b, wall_cfg, has_profile, release=None, name=""):
        try:
            return _side(plant, ground_k, ground_b, wall_cfg, has_profile, release)
        except ModelError as e:
            raise ModelError(f"config: {name}: {e}") from None

    def _side(plant, ground_k, ground_b, wall_cfg, has_profile, release=None):
        return {
            "mass": plant.mass,
            "damping": plant.damping,
            "ground_k": ground_k,
            "ground_b": ground_b,
            "has_wall": int(wall_cfg is not None),
            "wall_q": wall_cfg.position if wall_cfg else 0.0,
            "wall_k": wall_cfg.stiffness if wall_cfg else 0.0,
            "wall_b": wall_cfg.damping if wall_cfg else 0.0,
            "has_profile": int(has_profile),
            "q0": plant.q0,
            "v0": plant.v0,
            "step": _zoh_pair(plant.mass, plant.damping, ground_k, ground_b, wall_cfg, T),
            "sub": _zoh_pair(plant.mass, plant.damping, ground_k, ground_b, wall_cfg, h),
            "has_release": int(release is not None),
            "release_t": release if release is not None else 0.0,
            # after the hand lets go: the same plant without the grounded spring-damper
            "step_rel": _zoh_pair(plant.mass, plant.damping, 0.0, 0.0, wall_cfg, T),
            "sub_rel": _zoh_pair(plant.mass, plant.damping, 0.0, 0.0, wall_cfg, h),
        }

    # a multisine has a point at each instant this loop evaluates the force
    bp = op.force.breakpoints(T, cfg.environment.substeps)
    if not all(math.isfinite(x) for x in (1.0 / T, 1.0 / c.alpha)):
        raise ModelError("period and alpha must have finite reciprocals")
    if c.velocity == "filtered" and c.filter_cutoff is None:   # the config requires it
        raise ModelError("velocity 'filtered' needs controller.filter_cutoff")
    enc = cfg.sensors.encoder
    fs = cfg.sensors.force
    spec = {
        "n_joints": cfg.joints,
        "period": T,
        "substeps": cfg.environment.substeps,
        "flush_tiny": 1,
        "seed_lo": cfg.seed & 0xFFFFFFFF,
        "seed_hi": cfg.seed >> 32,
        "kp": c.kp,
        "kv": c.kv,
        "kd": c.kd,
        "pe": c.pe,
        "alpha": c.alpha,
        "d1": c.delay.forward,
        "d2": c.delay.backward,
        "velocity": VELOCITY_CODES[c.velocity],
        "filter_a": (filter_pole(c.filter_cutoff, T)
                     if c.velocity == "filtered" and c.filter_cutoff is not None else 0.0),
        "actuation": ACTUATION_CODES[c.actuation],
        "u_max": c.saturation if c.saturation is not None else 0.0,
        # controller.architecture and its force-channel gains (controller.c; position-position
        # reads none of them)
        "architecture": ARCHITECTURE_CODES[c.architecture],
        "c2": c.force.feedback,
        "c3": c.force.feedforward,
        "c5": c.force.local_slave,
        "c6": c.force.local_master,
        # controller.passivity (controller.c, the passivity layer)
        "passivity": PASSIVITY_CODES[c.passivity],
        "max_damping": max_damping(cfg),
        # architecture identify's driven drive and centring gain (controller.c)
        "ident_side": 0,
        "ident_joint": 0,
        "ident_kc": 0.0,
        "has_encoder": int(enc is not None),
        "rad_per_count": 2.0 * math.pi / enc.counts_per_rev if enc else 0.0,
        "register_bits": enc.register_bits if enc else 32,
        # where the encoders start counting from: the plants' start positions (on the rig,
        # the homed position; 0 after power-up)
        "enc_home": [float(math.floor(p.q0 / (2.0 * math.pi / enc.counts_per_rev))) if enc else 0.0
                     for p in (cfg.plant.master, cfg.plant.slave)],
        "has_force": int(fs is not None),
        "sensitivity": fs.sensitivity if fs else 1.0,
        "arm": fs.arm if fs else 1.0,
        "noise_std": fs.noise_std if fs else 0.0,
        # fault thresholds (0: not checked)
        "limit_position": cfg.limits.position or 0.0,
        "limit_velocity": cfg.limits.velocity or 0.0,
        "limit_command": cfg.limits.command or 0.0,
        "limit_tracking": cfg.limits.tracking_error or 0.0,
        "tracking_periods": max(1, math.ceil(cfg.limits.tracking_time / T - 1e-9)),
        # how long a reset request waits for the drives to recover (a CiA 402 fault reset and
        # state-machine walk takes a few periods per drive) before it is dropped
        "reset_periods": max(1, math.ceil(RESET_WINDOW_S / T - 1e-9)),
        # gentle engagement (rt_ext/bilateral_rt.h, bl_loop.offset): the start/reset offset
        # goes to zero over engage_time, planned at 0.6 x engage_velocity and held while the
        # measured relative speed is over engage_velocity (loop.c); 0 periods: none
        "engage_periods": cfg.rt.engage_time / T,
        "engage_step_max": cfg.limits.engage_velocity * T,
        # The operator holds the master; the wall stands in front of the slave.
        "plant": [
            side(cfg.plant.master, op.stiffness, op.damping, None, True, op.release,
                 name="plant.master with operator.stiffness/damping"),
            side(cfg.plant.slave, 0.0, 0.0, wall, False,
                 name="plant.slave with environment.wall"),
        ],
        "profile_t": [float(t) for t, _ in bp],
        "profile_f": [float(f) for _, f in bp],
        **channel_spec(cfg),
        **link_spec(cfg),
    }
    if cfg.identify is not None:
        # one drive excited alone: the operator off the handle (no grip, no force), the
        # table the excitation, no coupling to engage or track (docs/identify.md)
        from .identify import excitation, plan

        ident = cfg.identify
        spec["architecture"] = _rt.ARCH_IDENTIFY
        spec["ident_side"] = 0 if ident.side == "master" else 1
        spec["ident_joint"] = ident.joint
        spec["ident_kc"] = plan.centring_gain(cfg)
        spec["profile_t"], spec["profile_f"] = excitation.table(
            ident.excitation, T, cfg.n_periods, cfg.seed)
        spec["plant"][0] = side(cfg.plant.master, 0.0, 0.0, None, False,
                                name="plant.master")
        spec["limit_tracking"] = 0.0
        spec["engage_periods"] = 0.0
    return spec


def max_damping(cfg: Config) -> float:
    """The passivity controller's bound: controller.max_damping, or half the largest damping a
    sampled damper can put on the lighter robot without ringing it by itself (about 2 m / T
    with a ZOH: the analysis gate checks the bound in use with the exact model)."""
    c = cfg.controller
    if c.max_damping is not None:
        return c.max_damping
    return min(cfg.plant.master.mass, cfg.plant.slave.mass) / cfg.period


PASSIVITY_CODES = {"none": _rt.PASSIVITY_NONE, "observer": _rt.PASSIVITY_OBSERVER,
                   "tdpa": _rt.PASSIVITY_TDPA}
CHANNEL_DELAY_CODES = {"constant": _rt.CHAN_DELAY_CONSTANT, "uniform": _rt.CHAN_DELAY_UNIFORM,
                       "trace": _rt.CHAN_DELAY_TRACE}
CHANNEL_LOSS_CODES = {"none": _rt.CHAN_LOSS_NONE, "bernoulli": _rt.CHAN_LOSS_BERNOULLI,
                      "gilbert-elliott": _rt.CHAN_LOSS_GILBERT}


def channel_spec(cfg: Config) -> dict:
    """The loop spec's channel keys (rt_ext/channel.c): has_channel 0 without a channel
    section, the constant delays then being d1, d2 as before."""
    ch = cfg.channel
    out: dict = {"has_channel": int(ch is not None),
                 "jitter_sub": (0 if ch is None else
                                jitter_substeps(ch.jitter, cfg.period, cfg.environment.substeps))}
    delays = (cfg.controller.delay.forward, cfg.controller.delay.backward)
    for key, i in (("fwd", 0), ("bwd", 1)):
        # without a channel section: a constant delay that loses nothing, aged d at most
        one = (ch.forward if i == 0 else ch.backward) if ch is not None else ChannelDirection()
        dl, ls = one.delay, one.loss
        lo, hi = (delays[i], delays[i]) if dl.type == "constant" else (dl.min, dl.max)
        out.update({
            f"chan_{key}_delay_type": CHANNEL_DELAY_CODES[dl.type],
            f"chan_{key}_d_min": lo, f"chan_{key}_d_max": hi,
            f"chan_{key}_loss_type": CHANNEL_LOSS_CODES[ls.type],
            f"chan_{key}_loss_rate": ls.rate, f"chan_{key}_p_gb": ls.p_good_bad,
            f"chan_{key}_p_bg": ls.p_bad_good, f"chan_{key}_loss_good": ls.loss_good,
            f"chan_{key}_loss_bad": ls.loss_bad,
            f"chan_{key}_max_age": (channel_max_age(ch.timeout, cfg.period) if ch is not None
                                    else hi),
            f"chan_{key}_trace": list(dl.samples),
        })
    return out



def link_spec(cfg: Config) -> dict:
    """The loop spec's link keys (rt_ext/link.c), none without a link section.  The Loop
    itself does not read them: sim.attach_link hands them to Loop._attach_link with the
    socket it binds."""
    lk = cfg.link
    if lk is None:
        return {}
    host, port = lk.address(lk.remote)
    return {"link_side": 0 if lk.role == "master" else 1, "link_local": lk.local,
            "link_remote_host": host, "link_remote_port": port,
            "link_lockstep_timeout": lk.lockstep_timeout,
            "link_connect_timeout": lk.connect_timeout, "link_emulate": int(lk.emulate)}
