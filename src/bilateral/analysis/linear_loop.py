"""The exact linear model of the configured loop: the closed loop x[k+1] = A x[k] of the
sampled system per mode, and its spectrum.

Built state by state from the same model the C loop runs (exact ZOH plants, delay lines, the
configured velocity estimator with its filter state, the actuation timing, the operator's
spring-damper, the wall as a spring while in contact), for every mode the rig can be in.
Left out, and said so in every report (``ASSUMPTIONS_EXACT``): encoder quantisation, sensor
noise, command saturation, and the wall's one-sidedness (each mode is linear; switching
between them is not analysed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from .. import model
from ..config import Config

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
# why the two-port (absolute stability, transparency) does not cover force channels
FORCE_SENSING_NOT_A_PORT = (
    "architecture {!r} is not covered: it reads the force sensors, a signal inside the "
    "termination, so the controller is not a two-port between the robots' port variables")
MARGINAL = 1e-9      # spectral radius this close to 1 counts as not asymptotically stable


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
    # controller.architecture and its force-channel gains (c2 feedback, c3 feedforward, c5
    # and c6 local force feedback of slave and master); defaults: eq. 18
    architecture: str = "position-position"
    c2: float = 1.0
    c3: float = 1.0
    c5: float = 0.0
    c6: float = 0.0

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
            architecture=c.architecture, c2=c.force.feedback, c3=c.force.feedforward,
            c5=c.force.local_slave, c6=c.force.local_master,
        )

    def reads_forces(self) -> bool:
        """Whether the controller reads the force sensors (every architecture but eq. 18)."""
        return self.architecture != "position-position"

    def modes(self) -> tuple[str, ...]:
        """The modes the rig can be in: contact only exists when a wall is configured."""
        return tuple(m for m in MODES if self.has_wall or not m.endswith("contact"))

    def max_period(self) -> float:
        """Largest period the model is defined for (the filter needs its cutoff < Nyquist)."""
        if self.velocity == "filtered":
            return 0.5 / self._cutoff() * (1 - 1e-9)
        return math.inf

    def _cutoff(self) -> float:
        # the config requires a cutoff with the filtered estimator (config.checks)
        assert self.cutoff is not None, "velocity 'filtered' without a filter_cutoff"
        return self.cutoff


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
        # the states a configuration has no use for are None
        self.pm: int | None
        self.ps: int | None
        self.fm: int | None
        self.fs: int | None
        self.um: int | None
        self.us: int | None
        uses_prev = loop.velocity in ("difference", "filtered")
        self.pm, self.ps = take(2) if uses_prev else (None, None)      # previous positions
        self.fm, self.fs = take(2) if loop.velocity == "filtered" else (None, None)
        self.line_qm = take(loop.d1)   # master samples k-1 .. k-d1 on the way to the slave
        self.line_vm = take(loop.d1)
        self.line_qs = take(loop.d2)
        self.line_vs = take(loop.d2)
        # measured forces on their way: the slave's to the master (force-position and
        # four-channel), the master's to the slave (four-channel)
        self.line_fm = take(loop.d1) if loop.architecture == "four-channel" else []
        self.line_fs = take(loop.d2) if loop.reads_forces() else []
        self.um, self.us = take(2) if loop.actuation == "next_sample" else (None, None)
        self.n = n
        # inputs after the state: the operator's force (closed_loop(operator_input=True),
        # sensor_ports) and the environment's (sensor_ports)
        self.operator_input: int | None = None
        self.environment_input: int | None = None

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


def termination_forces(loop: LinearLoop, mode: str, n: int, L: _Layout):
    """The measured forces at sample k as rows over x[k]: what each force sensor reads of its
    termination in the linear model (the sensor chain's scaling undone, its noise and ADC left
    out).  The operator's hand while held, -K_h q_m - B_h v_m (released: 0); the wall in
    contact, -K_e q_s - B_e v_s (free: 0), about the mode's equilibrium, as the plants of
    :func:`plant_matrices` have them (a constant force, the operator's F* or the wall's
    K_e q_wall, moves the equilibrium only)."""
    f_m, f_s = np.zeros(n), np.zeros(n)
    if mode.startswith("held"):
        f_m[L.qm], f_m[L.vm] = -loop.op_k, -loop.op_b
    if L.operator_input is not None:
        f_m[L.operator_input] = 1.0       # the operator's own force, an input (closed_loop)
    if mode.endswith("contact"):
        f_s[L.qs], f_s[L.vs] = -loop.wall_k, -loop.wall_b
    if L.environment_input is not None:
        f_s[L.environment_input] = 1.0    # the environment's force, an input (sensor_ports)
    return f_m, f_s


def _controller_rows(loop: LinearLoop, T: float, L: _Layout, mode: str | None = None,
                     ages: tuple[int, int] | None = None):
    """The controller's part of the state update, in rows over the state x[k]: what every
    state but the plants' becomes at k+1, and the command each plant is driven with over
    period k.  The per-sample equations of rt_ext/controller.c, quantisation and saturation
    left out.  An architecture that reads the force sensors needs the mode (what the sensors
    read is the termination's force, :func:`termination_forces`).  ``ages``: the controller
    reads the far sides' samples of these ages (forward, backward) from lines that may be
    longer (:func:`closed_loop_ages`); None, the configured delays, the lines' own lengths.
    Returns (rows: {state index: row}, drive_m, drive_s)."""
    n = L.n
    if loop.reads_forces() and mode is None:
        raise ValueError(f"architecture {loop.architecture!r} reads the force sensors: its "
                         "rows need the terminations (a mode)")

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
        a = model.filter_pole(loop._cutoff(), T)
        return a * unit(filt) + (1.0 - a) * vd

    est_m = estimate(qm, vm, L.pm, L.fm)
    est_s = estimate(qs, vs, L.ps, L.fs)
    # what arrives over the channel: the sample sent d periods ago (age a: line[a - 1])
    a1, a2 = (loop.d1, loop.d2) if ages is None else ages
    qm_d = unit(L.line_qm[a1 - 1]) if a1 else qm
    vm_d = unit(L.line_vm[a1 - 1]) if a1 else est_m
    qs_d = unit(L.line_qs[a2 - 1]) if a2 else qs
    vs_d = unit(L.line_vs[a2 - 1]) if a2 else est_s

    a_ = loop.alpha
    tau_m = (-loop.kv * (est_m - vs_d / a_) - (loop.kd + loop.pe) * est_m
             - loop.kp * (qm - qs_d / a_))
    tau_s = (-loop.kv * (est_s - a_ * vm_d) - (loop.kd + loop.pe) * est_s
             - loop.kp * (qs - a_ * qm_d))
    f_m = f_s = None
    if loop.reads_forces():
        assert mode is not None
        f_m, f_s = termination_forces(loop, mode, n, L)
        fs_d = unit(L.line_fs[a2 - 1]) if a2 else f_s
        if loop.architecture == "force-position":
            tau_m = loop.c2 * a_ * fs_d - (loop.kd + loop.pe) * est_m
        else:   # four-channel
            fm_d = unit(L.line_fm[a1 - 1]) if a1 else f_m
            tau_m = tau_m + loop.c2 * a_ * fs_d + loop.c6 * f_m
            tau_s = tau_s + loop.c3 * fm_d / a_ + loop.c5 * f_s
    if loop.actuation == "next_sample":
        app_m, app_s = unit(L.um), unit(L.us)
    else:
        app_m, app_s = tau_m, tau_s

    rows: dict[int, np.ndarray] = {}
    if L.pm is not None and L.ps is not None:
        rows[L.pm], rows[L.ps] = qm, qs
    if L.fm is not None and L.fs is not None:
        rows[L.fm], rows[L.fs] = est_m, est_s
    lines = [(L.line_qm, qm), (L.line_vm, est_m), (L.line_qs, qs), (L.line_vs, est_s)]
    if f_m is not None and f_s is not None:
        lines += [(L.line_fm, f_m), (L.line_fs, f_s)]
    for line, newest in lines:
        if line:
            rows[line[0]] = newest
            for i in range(1, len(line)):
                rows[line[i]] = unit(line[i - 1])
    if L.um is not None and L.us is not None:
        rows[L.um], rows[L.us] = tau_m, tau_s
    return rows, app_m, app_s


def _assemble(loop: LinearLoop, T: float, mode: str, L: _Layout, plants=None,
              ages: tuple[int, int] | None = None) -> np.ndarray:
    """A (L.n x L.n) of x[k+1] = A x[k]: the plants of ``mode`` driven by the controller's
    rows; a force input of the layout (its column, its row zero) drives its robot's plant as
    a force held over the period, and the force sensor on that robot reads it."""
    n = L.n
    (phi_m, gam_m), (phi_s, gam_s) = plants or plant_matrices(loop, T, mode)
    rows, app_m, app_s = _controller_rows(loop, T, L, mode, ages)
    eye = np.eye(n)
    A = np.zeros((n, n))
    A[[L.qm, L.vm]] = phi_m @ eye[[L.qm, L.vm]] + np.outer(gam_m, app_m)
    A[[L.qs, L.vs]] = phi_s @ eye[[L.qs, L.vs]] + np.outer(gam_s, app_s)
    for i, row in rows.items():
        A[i] = row
    if L.operator_input is not None:
        A[[L.qm, L.vm], L.operator_input] += gam_m
    if L.environment_input is not None:
        A[[L.qs, L.vs], L.environment_input] += gam_s
    return A


def closed_loop(loop: LinearLoop, T: float, mode: str, plants=None,
                operator_input: bool = False):
    """x[k+1] = A x[k] for the configured loop in ``mode`` at period T.

    Returns (A, e): e is the rigid-body direction, an exact eigenvector with eigenvalue 1,
    when no spring grounds the sides, else None.  Built row by row from the same
    per-sample equations as rt_ext/controller.c, with quantisation and saturation left out.

    ``operator_input``: one more column, last, for an operator's force F_h[k] held over the
    period: it drives the master's plant, and a force sensor on the master reads it (the
    force architectures pass it on); A's last row is zero, so the first n rows and the last
    column are x[k+1] = A x[k] + b F_h[k].  (e is then None.)
    """
    L = _Layout(loop)
    if operator_input:
        L.operator_input = L.n
        L.n += 1
    A = _assemble(loop, T, mode, L, plants)
    if operator_input:
        return A, None

    # Decided from the structure, not from A e == e numerically: a spring of 1e-200 does
    # ground the sides, and then the eigenvalue near 1 is real (if absurdly slow).
    held, contact = mode.startswith("held"), mode.endswith("contact")
    if (held and loop.op_k > 0) or (contact and loop.wall_k > 0):
        return A, None
    return A, L.rigid_body(loop.alpha)


def _grounded(loop: LinearLoop, mode: str) -> bool:
    held, contact = mode.startswith("held"), mode.endswith("contact")
    return (held and loop.op_k > 0) or (contact and loop.wall_k > 0)


def closed_loop_ages(loop: LinearLoop, T: float, mode: str, lengths: tuple[int, int],
                     ages: tuple[int, int], plants=None):
    """x[k+1] = A x[k] with delay lines of FIXED lengths (L1 forward, L2 backward) and the
    controller reading the far sides' samples of ages (a1, a2), a1 <= L1, a2 <= L2: one mode
    of the loop over a channel whose delay varies (analysis/variable_delay.py).

    Every age pair of the same lengths acts on the same state, so these matrices can be
    switched between.  The lines shift every sample whatever is read; entries older than
    the age read only feed the shift, so with ages = lengths this is :func:`closed_loop` of
    delays (L1, L2), and with smaller ages the spectrum is that of delays (a1, a2) plus zero
    eigenvalues.  Returns (A, e) as :func:`closed_loop` does; e (the rigid-body direction,
    when no spring grounds the sides) is the same for every age pair of the same lengths."""
    L1, L2 = (int(x) for x in lengths)
    a1, a2 = (int(x) for x in ages)
    if not (0 <= a1 <= L1 and 0 <= a2 <= L2):
        raise ValueError(f"ages {ages} outside the lines' lengths {lengths}")
    long = replace(loop, d1=L1, d2=L2)
    L = _Layout(long)
    A = _assemble(long, T, mode, L, plants, ages=(a1, a2))
    return A, (None if _grounded(loop, mode) else L.rigid_body(loop.alpha))


def controller_ports(loop: LinearLoop, T: float):
    """The controller and channel as a system from the two robots' interval-average
    velocities vbar[k] = (q[k+1] - q[k]) / T (master, slave) to the commands that drive
    them over period k: (A, B, C), x[k+1] = A x[k] + B vbar[k], u[k] = C x[k].

    The same rows as :func:`closed_loop` with each plant replaced by what the controller sees
    of it, its position, q[k+1] = q[k] + T vbar[k]: the estimator, the filter, the delay
    lines and the actuation are the loop's own.  No direct feedthrough: the command of
    period k is computed from samples taken at k and before.  The sampled velocity is not a
    function of the positions, so ``velocity: exact`` has no such system (ValueError)."""
    if loop.velocity == "exact":
        raise ValueError("velocity 'exact' reads the continuous velocity, which the port's "
                         "samples do not determine")
    if loop.reads_forces():
        raise ValueError(FORCE_SENSING_NOT_A_PORT.format(loop.architecture))
    L = _Layout(loop)
    n = L.n
    rows, app_m, app_s = _controller_rows(loop, T, L)
    A = np.zeros((n, n))
    A[L.qm, L.qm] = A[L.qs, L.qs] = 1.0     # the velocity states stay 0: nothing reads them
    for i, row in rows.items():
        A[i] = row
    B = np.zeros((n, 2))
    B[L.qm, 0] = B[L.qs, 1] = T
    C = np.vstack([app_m, app_s])
    return A, B, C


def sensor_ports(loop: LinearLoop, T: float):
    """The whole loop, robots included, as a system from the forces the operator and the
    environment exert on the robots, held over period k (master, slave), to the robots'
    interval-average velocities: (A, B, C, D), x[k+1] = A x[k] + B f[k], vbar[k] = C x[k] +
    D f[k].  Each force sensor reads its port's force, so this exists for every architecture
    (and for ``velocity: exact``: the robots' velocities are states here)."""
    L = _Layout(loop)
    n = L.n
    L.operator_input, L.environment_input = n, n + 1
    L.n += 2
    A_in = _assemble(loop, T, "released-free", L)
    A, B = A_in[:n, :n], A_in[:n, n:]
    q = [L.qm, L.qs]
    C = (A[q] - np.eye(n)[q]) / T
    D = B[q] / T
    return A, B, C, D


# complex entries of (zI - A) one batch of frequencies may hold: 4 M is 64 MB, so a loop at the
# largest delays (n ~ 110 states) still solves some 300 frequencies a batch
RESOLVENT_BATCH_ENTRIES = 4_000_000


def resolvent(A: np.ndarray, B: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(z_i I - A)^-1 B for every z_i, shape (len(z), n, m): frequency responses of x[k+1] =
    A x[k] + B u[k].  In batches of frequencies, so memory stays bounded whatever the
    number of states (the delays make it up to ~110)."""
    n = A.shape[0]
    B2 = B.reshape(n, -1).astype(complex)
    out = np.empty((len(z), n, B2.shape[1]), dtype=complex)
    step = max(1, RESOLVENT_BATCH_ENTRIES // (n * n))
    eye = np.eye(n)
    for i in range(0, len(z), step):
        zc = z[i:i + step]
        M = zc[:, None, None] * eye[None] - A[None]
        out[i:i + step] = np.linalg.solve(M, np.broadcast_to(B2, (len(zc), n, B2.shape[1])))
    return out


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


def is_stable(rho: float) -> bool:
    """Asymptotically stable.  An eigenvalue within MARGINAL of the unit circle is not: a
    structural integrator (Kp = 0 leaves a side's position free) sits at 1 +- 1e-16, and
    treating its rounding as stable or unstable would make noise of the answer."""
    return rho < 1.0 - MARGINAL

