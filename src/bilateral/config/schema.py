"""The schema: the configuration's frozen dataclasses, and the one declaration of each default
and range.

A default is the dataclass field's own where the field can carry one; the few a file may leave
out whose field cannot (a field without a default follows them) are the DEFAULT_* below.  A
range is a constant here, and where it is a limit of the C core it is the C core's constant,
from ``_rt``, so the two sides cannot disagree (tests/test_contract.py).  checks.py and
rig_checks.py take both from here.  The model behind the fields is in DESIGN.md.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any

import numpy as np
import yaml

from .. import _rt
from .. import bus as _bus

VELOCITY_MODES = ("exact", "difference", "filtered")
ACTUATION_MODES = ("immediate", "next_sample")
# controller.architecture (docs/model-and-config.md, "Architectures"); the first is eq. 18
ARCHITECTURES = ("position-position", "force-position", "four-channel")
DEFAULT_ARCHITECTURE = ARCHITECTURES[0]
# controller.force: which gains each architecture reads (c2 feedback, c3 feedforward, c6 and c5
# the local force feedback of master and slave), their defaults and their ranges.  A channel
# gain above 10 or a local one at -1 (which cancels the robot's own contact force) is no
# teleoperator setting; the gate still decides what is stable within them.
FORCE_GAIN_KEYS = {"position-position": (), "force-position": ("feedback",),
                   "four-channel": ("feedback", "feedforward", "local_master", "local_slave")}
FORCE_GAIN_RANGES = {"feedback": (0.0, 10.0), "feedforward": (0.0, 10.0),
                     "local_master": (-0.99, 10.0), "local_slave": (-0.99, 10.0)}
FORCE_TYPES = ("none", "step", "ramp", "table", "multisine")
MULTISINE_PHASES = ("schroeder", "zero")

# ---------------------------------------------------------------------------------------------
# Ranges.  A configuration comes from a file, a --set, or `ctl set` on a live rig, so every
# limit here is what keeps a hostile or mistyped value from hanging, exhausting or crashing
# anything downstream: model.py, the analysis and the C loop only ever see values inside these
# ranges.  (The bounds on the document itself are in yaml_source.py.)

# Numbers.  Generous for real rigs in any consistent unit system (SI, or the paper's volts),
# and narrow enough that every product the ZOH, the closed-loop matrices and the C loop form
# stays many decades away from float overflow and underflow (k/m <= 2e24 keeps the exact ZOH
# finite at every period the T_max scan visits), and every count fits its integer.
MIN_PERIOD, MAX_PERIOD = 1e-5, 1.0   # s: 100 kHz to 1 Hz
MAX_PERIODS = 10**9                  # duration / period
BIG = 1e12        # gains, masses, damping, stiffness, forces, sensor coefficients, thresholds
SMALL = 1e-12     # smallest mass, gain, time constant, sensitivity, arm (reciprocals taken)
MAX_POSITION = 1e9   # rad (and rad/s for v0): an encoder's home count q0 * counts/rad stays < 2**62
MAX_TIME = 1e9       # s: force-profile times and release
# A multisine is handed to the loop as a breakpoint table with a point at every instant the
# loop evaluates the force (each sample and each sub-step midpoint, model.loop_spec): 2e6
# points are 32 MB in the C copy and ~1 s to build; 550 s of multisine at the rig's 3 ms with
# 10 sub-steps.  1 000 components keep a period's evaluation (components x points) bounded.
MAX_MULTISINE_COMPONENTS = 1000
MAX_PROFILE_POINTS = 2_000_000
# 1/spacing must be this close (relative) to a whole number of periods; the frequencies used
# are then exactly multiples of 1/(N T), N that whole number
MULTISINE_PERIOD_TOLERANCE = 1e-6
MIN_ALPHA, MAX_ALPHA = 1e-6, 1e6     # position scaling
MIN_CUTOFF = 1e-3                    # Hz, velocity filter
MAX_TRACKING_TIME = 1e4              # s: with period >= 1e-5 s that is <= 1e9 periods (the C limit)
MIN_ENGAGE_VELOCITY, MAX_ENGAGE_VELOCITY = 1e-3, 1e6   # rad/s
MAX_RT_SECONDS = 60.0    # engage_time, max_stall, heartbeat_timeout: longer is no safety setting
MAX_WAIT_SECONDS = 3600.0            # can.lockstep_timeout, can.sdo_timeout
# Delays.  The exact analysis (the gate of analyze, simulate, run and ctl set) is a dense
# eigenvalue problem of size about 2 (d1 + d2) + 12, solved 800-1 500 times for the presets and
# up to about 7 400 times for a lightly damped plant at a long period (more aliasing points to
# scan), so its time grows with the cube of d1 + d2.  Measured on this 2-core VM (one BLAS
# thread, CPU time per eigenvalue problem): 1.1 ms at d1 + d2 = 32, 6 ms at 48, 11 ms at 64;
# a whole analysis of paper-simulation 1.6 s at 33 and 9.6 s at 65, of the light-damping worst
# case 15 s at 32 and 87 s at 64; memory under 160 MB throughout.  32 samples (32 ms at 1 kHz)
# keeps the gate to seconds for real configurations and bounded for any.
MAX_TOTAL_DELAY = 32
MAX_NAME = 64
_NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9._-]*")
MAX_TEXT = 256           # can.interface, can.channel

# Integer settings, (lowest, highest).
JOINTS_RANGE = (1, _rt.MAX_JOINTS)
SEED_RANGE = (0, 2**64 - 1)
DELAY_RANGE = (0, MAX_TOTAL_DELAY)       # forward, backward; MAX_TOTAL_DELAY caps the sum too
SUBSTEPS_RANGE = (1, _rt.MAX_SUBSTEPS)
COUNTS_PER_REV_RANGE = (1, 2**31 - 1)    # the C core keeps counts in 32-bit registers
REGISTER_BITS_RANGE = (_rt.MIN_REGISTER_BITS, _rt.MAX_REGISTER_BITS)
PRIORITY_RANGE = (1, 99)                 # SCHED_FIFO
CPU_RANGE = (0, 4095)
OVERRUN_LIMIT_RANGE = (1, 1_000_000)
PERIOD_LIMIT_PERIODS_RANGE = (1, 1_000_000)
RING_CAPACITY_RANGE = (16, 1 << 24)      # and a power of two
LIVE_RATE_RANGE = (1.0, 10_000.0)        # Hz: live.rate
LIVE_BACKLOG_RANGE = (16, 65_536)        # messages: live.backlog
NODE_RANGE = (1, 127)                    # CANopen node ids, for every joint of a side
TPDO_MISSING_LIMIT_RANGE = (1, 10000)
DRIVE_WATCHDOG_MS_RANGE = (1, 65535)
HEARTBEAT_MS_RANGE = (0, 65535)
MAX_TPDO_WAIT_US = 1e6
WKC_MISSING_LIMIT_RANGE = (1, 10000)
# The ESC's SM watchdog counts in units of its divider (0x0400; 2498 -> 100 us) in a u16 (0x0420)
SM_WATCHDOG_MS_RANGE = (1, 6553)
MAX_FRAME_WAIT_US = 1e6

# The defaults of settings a file may leave out whose field cannot carry one: a field without
# a default follows each, and the field order is the order to_dict() and to_yaml() write.
DEFAULT_JOINTS = 1
DEFAULT_SEED = 0
DEFAULT_ALPHA = 1.0


# ---------------------------------------------------------------------------------------------
# The configuration


@dataclass(frozen=True)
class Plant:
    """One side's motor, m q'' + b q' = tau + f_ext (DESIGN.md)."""

    mass: float
    damping: float
    q0: float = 0.0
    v0: float = 0.0
    # The identified M(s) = gain/(time_constant s + 1), when the file gave it that way: kept so
    # reports and to_dict() speak the user's terms.
    gain: float | None = None
    time_constant: float | None = None

    def to_dict(self) -> dict:
        if self.gain is not None:
            form = {"gain": self.gain, "time_constant": self.time_constant}
        else:
            form = {"mass": self.mass, "damping": self.damping}
        return {**form, "q0": self.q0, "v0": self.v0}


@dataclass(frozen=True)
class Plants:
    master: Plant
    slave: Plant


@dataclass(frozen=True)
class Delay:
    forward: int    # d1, samples master -> slave
    backward: int   # d2, samples slave -> master


@dataclass(frozen=True)
class ForceGains:
    """controller.force: the force channels' gains (Lawrence's c2, c3, c6, c5)."""

    feedback: float = 1.0       # c2: the slave's measured force, to the master
    feedforward: float = 1.0    # c3: the master's measured force, to the slave
    local_master: float = 0.0   # c6: the master's own measured force
    local_slave: float = 0.0    # c5: the slave's own measured force


PASSIVITY_MODES = ("none", "observer", "tdpa")
MAX_DAMPING_RANGE = (0.0, 1e6)   # plant input units x s/rad


@dataclass(frozen=True)
class Controller:
    kp: float
    kv: float
    kd: float
    pe: float
    alpha: float
    delay: Delay
    velocity: str
    filter_cutoff: float | None
    actuation: str
    saturation: float | None
    architecture: str = DEFAULT_ARCHITECTURE
    force: ForceGains = field(default_factory=ForceGains)
    passivity: str = "none"                          # none | observer | tdpa
    # the passivity controller's bound; None: model.default_max_damping (half the largest
    # damping a sampled damper can apply to the lighter robot, ~2 m / T)
    max_damping: float | None = None

    def to_dict(self) -> dict:
        # position-position with the default gains is left out: a config (the trace that
        # embeds it, its hash) reads as it did before architectures existed; so is the
        # passivity layer when off
        out = {f.name: _plain(getattr(self, f.name)) for f in fields(self)
               if f.name not in ("architecture", "force", "passivity", "max_damping")}
        if self.passivity != "none":
            out["passivity"] = self.passivity
        if self.max_damping is not None:
            out["max_damping"] = self.max_damping
        if self.architecture != DEFAULT_ARCHITECTURE:
            out["architecture"] = self.architecture
        if self.force != ForceGains():
            # only the gains the architecture reads (the config allows no others)
            out["force"] = {k: getattr(self.force, k) for k in FORCE_GAIN_KEYS[self.architecture]}
        return out


@dataclass(frozen=True)
class ForceProfile:
    """The operator's intended force F*(t).

    A ``multisine`` is F*(t) = offset + a sum_i cos(2 pi f_i (t - start) + phi_i) on
    [start, end), 0 outside: f_i the multiples of ``spacing`` in [f_lo, f_hi], each of peak
    ``a`` (``amplitude``, or from the total ``rms``: a = rms sqrt(2/n)), with Schroeder's
    phases phi_i = -pi i (i - 1)/n (i = 1..n) or all zero (docs/model-and-config.md).
    """

    type: str
    start: float | None = None
    end: float | None = None
    amplitude: float | None = None
    points: tuple[tuple[float, float], ...] = ()
    # multisine
    f_lo: float | None = None
    f_hi: float | None = None
    spacing: float | None = None
    rms: float | None = None
    phases: str = "schroeder"
    offset: float = 0.0

    def breakpoints(self, period: float | None = None,
                    substeps: int = 1) -> tuple[tuple[float, float], ...]:
        """The profile as a piecewise-linear table, held constant outside its first and last
        points; a repeated time is a jump.

        A multisine's table has a point at each instant a loop of this ``period`` and
        ``substeps`` evaluates the force (k T, and k T + (s + 1/2) T/substeps, computed as the
        C core and the twin compute them), so both read its exact value there.  Without a
        period, a table of 8 points per cycle of its highest component (for plots and for
        where the profile last changes).
        """
        if self.type in ("step", "ramp"):
            start, amplitude = self._given(self.start), self._given(self.amplitude)
            if self.type == "step":
                on = ((start, 0.0), (start, amplitude))
                return on if self.end is None else on + ((self.end, amplitude), (self.end, 0.0))
            return ((start, 0.0), (self._given(self.end), amplitude))
        if self.type == "table":
            return self.points
        if self.type == "multisine":
            return self._multisine_table(period, substeps)
        return ((0.0, 0.0),)

    def _given(self, x: float | None) -> float:
        if x is None:
            # load() never builds such a profile; a hand-made one must not become a table of None
            raise ValueError(f"a {self.type} profile needs a start and an amplitude, and a ramp"
                             f" an end: {self!r}")
        return x

    # -- multisine

    def multisine_samples(self, period: float) -> int:
        """N: the multisine repeats every N periods of the loop (1/spacing = N T)."""
        if self.type != "multisine" or self.spacing is None:
            raise ValueError(f"not a multisine: {self!r}")
        return max(1, round(1.0 / (self.spacing * period)))

    def multisine_lines(self, period: float | None = None
                        ) -> tuple[list[int], float, float, list[float]]:
        """(m_i, f0, a, phi_i): the components are f_i = m_i f0, each of peak a and phase
        phi_i; f0 = 1/(N T) exactly for a loop of that period, else ``spacing``."""
        if self.f_lo is None or self.f_hi is None or self.spacing is None:
            raise ValueError(f"a multisine needs f_lo, f_hi and spacing: {self!r}")
        f0 = self.spacing if period is None else 1.0 / (self.multisine_samples(period) * period)
        lo = math.ceil(self.f_lo / f0 * (1.0 - 1e-9))
        hi = math.floor(self.f_hi / f0 * (1.0 + 1e-9))
        m = list(range(max(lo, 1), hi + 1))
        n = len(m)
        if self.amplitude is not None:
            a = self.amplitude
        elif self.rms is not None:
            a = self.rms * math.sqrt(2.0 / n) if n else 0.0
        else:
            raise ValueError(f"a multisine needs an amplitude or an rms: {self!r}")
        if self.phases == "zero":
            phi = [0.0] * n
        else:   # Schroeder (1970): a flat spectrum with a low crest factor
            phi = [-math.pi * i * (i - 1) / n for i in range(1, n + 1)]
        return m, f0, a, phi

    def multisine_value(self, tau: np.ndarray, period: float | None = None) -> np.ndarray:
        """offset + a sum_i cos(2 pi f_i tau + phi_i) at the times tau since start."""
        m, f0, a, phi = self.multisine_lines(period)
        tau = np.asarray(tau, dtype=float)
        out = np.zeros_like(tau)
        for mi, p in zip(m, phi, strict=True):
            out += np.cos(2.0 * math.pi * (mi * f0) * tau + p)
        return self.offset + a * out

    def _multisine_table(self, period: float | None,
                         substeps: int) -> tuple[tuple[float, float], ...]:
        start, end = self._given(self.start), self._given(self.end)
        if period is None:
            # its own grid: 8 points per cycle of f_hi, at most 1e5 points
            step = max(1.0 / (8.0 * (self.f_hi or 1.0)), (end - start) / 1e5)
            t = start + step * np.arange(math.ceil((end - start) / step))
            t = t[t < end]
            f = self.multisine_value(t - start)
        else:
            t, f = self._multisine_grid(start, end, period, substeps)
        pts: list[tuple[float, float]] = [(start, 0.0)]
        if not (len(t) and t[0] == start):
            pts.append((start, float(self.multisine_value(np.zeros(1), period)[0])))
        pts.extend(zip(t.tolist(), f.tolist(), strict=True))
        pts.append((end, pts[-1][1]))
        pts.append((end, 0.0))
        return tuple(pts)

    def _multisine_grid(self, start: float, end: float, period: float,
                        substeps: int) -> tuple[np.ndarray, np.ndarray]:
        """The loop's evaluation instants in [start, end) and F* there.

        The times are the C core's floats (loop.c t = k T; sim.h t + (k + 0.5) h with
        h = T/substeps).  The values are those of the ideal instants, computed over one period
        of the multisine from whole-number phases ((m j) mod N)/N and repeated, so F* is
        exactly periodic in the samples."""
        T = period
        h = T / float(substeps)
        off = np.concatenate(([0.0], (np.arange(substeps, dtype=float) + 0.5) * h))
        k0 = max(0, math.floor(start / T) - 1)
        k1 = math.ceil(end / T) + 1
        k = np.arange(k0, k1 + 1, dtype=float)
        times = (k * T)[:, None] + off[None, :]          # float(k) * T, then + (s + 0.5) * h
        n_p = self.multisine_samples(T)
        m, f0, a, phi = self.multisine_lines(T)
        # ideal time since start of point (j, s): (k0 + j) T + off_s - start
        #   = (j mod N) T + [k0 T + off_s - start]  (mod the multisine's period N T)
        c = k0 * T + off - start
        block = np.zeros((n_p, substeps + 1))
        j = np.arange(n_p)
        for mi, p in zip(m, phi, strict=True):
            whole = 2.0 * math.pi * ((mi * j) % n_p) / n_p    # 2 pi m f0 j T, exactly periodic
            block += np.cos(whole[:, None] + (2.0 * math.pi * mi * f0 * c + p)[None, :])
        block = self.offset + a * block
        reps = -(-len(k) // n_p)
        values = np.tile(block, (reps, 1))[:len(k)]
        keep = (times >= start) & (times < end)
        t, f = times[keep], values[keep]
        if len(t) > 1 and not np.all(np.diff(t) > 0):
            raise ValueError("the multisine's evaluation instants do not increase: the period "
                             "is too small for these times")
        return t, f

    def to_dict(self) -> dict:
        if self.type in ("step", "ramp"):
            return {"type": self.type, "start": self.start, "end": self.end,
                    "amplitude": self.amplitude}
        if self.type == "table":
            return {"type": "table", "points": [list(p) for p in self.points]}
        if self.type == "multisine":
            size = ({"amplitude": self.amplitude} if self.amplitude is not None
                    else {"rms": self.rms})
            return {"type": "multisine", "start": self.start, "end": self.end,
                    "f_lo": self.f_lo, "f_hi": self.f_hi, "spacing": self.spacing, **size,
                    "phases": self.phases, "offset": self.offset}
        return {"type": self.type}


@dataclass(frozen=True)
class Operator:
    stiffness: float
    damping: float
    force: ForceProfile = field(default_factory=lambda: ForceProfile("none"))
    # The hand lets go at this time (s): spring, damper and force leave the master.  An
    # operator can let go at any moment, which is why the analysis checks released modes.
    release: float | None = None


@dataclass(frozen=True)
class Wall:
    position: float
    stiffness: float
    damping: float


@dataclass(frozen=True)
class Environment:
    wall: Wall | None
    substeps: int = 10


@dataclass(frozen=True)
class Encoder:
    counts_per_rev: int
    register_bits: int


@dataclass(frozen=True)
class ForceSensor:
    sensitivity: float   # V/N
    arm: float           # m
    noise_std: float = 0.0   # V


@dataclass(frozen=True)
class Sensors:
    encoder: Encoder | None = None
    force: ForceSensor | None = None


@dataclass(frozen=True)
class Limits:
    """Fault thresholds checked every period inside the loop (null: not checked)."""

    position: float | None = None        # |q_meas| rad
    velocity: float | None = None        # |v_est| rad/s
    command: float | None = None         # |tau| before saturation
    tracking_error: float | None = None  # |alpha q_m[k-d1] - q_s[k]| rad ...
    tracking_time: float = 0.1           # ... for longer than this, s
    # while the coupling engages (start, and after a reset) the far side is blended in, never
    # jumped to: the blend is planned at 0.6 x this (rad/s) and holds while the measured
    # master-slave relative speed is over it
    engage_velocity: float = 0.5
    # a reset is refused while any joint's gap |q_s - alpha q_m| is over this (rad): while it
    # engages the slave follows the master's motion shifted by the gap, so the gap bounds how
    # far the slave can be from where the master puts it; the operator brings the handle back
    engage_gap: float = 1.0


OVERRUN_POLICIES = ("skip", "catch_up")


@dataclass(frozen=True)
class RealTime:
    """How `bilateral run` schedules the loop."""

    priority: int = 80              # SCHED_FIFO priority
    cpu: int | None = None          # pin the loop thread to this CPU
    spin_us: float = 0.0            # sleep until this long before the deadline, then spin
    overrun_policy: str = "skip"    # skip the missed periods and re-phase, or catch up
    overrun_limit: int = 10         # consecutive overruns that fault the loop
    # consecutive measured periods over T_max that fault it: the stability guarantee needs
    # the period sustained, and this VM's host pauses stretch a few periods in a row
    period_limit_periods: int = 20
    ring_capacity: int = 65536      # sample records between the loop and the trace writer
    heartbeat_timeout: float = 0.5  # s of supervisor silence that faults the loop
    lock_memory: bool = True        # mlockall
    dma_latency: bool = True        # hold /dev/cpu_dma_latency at 0 while running
    # s over which the coupling ramps in at start and after a reset (longer when
    # limits.engage_velocity needs it)
    engage_time: float = 0.5
    # a wake this late (s) faults the loop: the drives held the last command through it.
    # None: the drive watchdog (can.drive_watchdog_ms) on a bus; none on the sim driver,
    # whose plant stalls with the loop (supervisor.max_stall)
    max_stall: float | None = None


DRIVERS = tuple(_bus.DRIVERS)    # the bus registry names them; a config chooses one


@dataclass(frozen=True)
class Can:
    """The `can` driver: CANopen drives on a bus python-can opens (docs/can.md, wire protocol)."""

    interface: str = "bilateral"     # python-can interface: bilateral (virtual) | socketcan | ...
    channel: str = "vcan0"
    master_node: int = 1             # node ids; joint j of a side is base + j
    slave_node: int = 2
    tpdo_wait_us: float = 800.0      # real time: longest wait for the TPDOs after SYNC
    lockstep_timeout: float = 2.0    # lock-step: wait this long for a TPDO, then count it missing
    tpdo_missing_limit: int = 3      # consecutive periods a drive may miss before the loop faults
    drive_watchdog_ms: int = 50      # written to the drives (0x2010): no command -> zero, fault
    heartbeat_ms: int = 100          # written to the drives (0x1017)
    sdo_timeout: float = 1.0         # s, per SDO transfer during set-up


@dataclass(frozen=True)
class Ethercat:
    """The `ethercat` driver: CoE CiA 402 drives on one NIC (docs/ethercat.md)."""

    interface: str = "ecat0"          # the NIC wired to the drives (the veth end without them)
    esi: str | None = None            # ESI file the drives' identity is checked against;
    # None: the packaged one (bilateral/bus/ethercat/bilateral-drive.xml)
    frame_wait_us: float = 500.0      # real time: longest wait for the cyclic frame's return
    lockstep_timeout: float = 2.0     # lock-step: wait this long for it, then count it lost
    wkc_missing_limit: int = 3        # consecutive periods short (or lost) before the loop faults
    dc: bool = True                   # distributed clocks: SYNC0 at the period, FRMW 0x0910
    sm_watchdog_ms: int = 100         # written to each ESC (0x0420): no frame -> SAFE-OP, zero
    drive_watchdog_ms: int = 50       # written to the drives (0x2010): no command -> zero, fault
    sdo_timeout: float = 1.0          # s, per SDO transfer during set-up
    state_timeout: float = 2.0        # s, per AL state transition during set-up


@dataclass(frozen=True)
class Live:
    """The Foxglove WebSocket stream of `bilateral run --live` and `bilateral hil --live`
    (docs/live.md).  Not part of the model: it changes what a client sees, never the loop."""

    rate: float = 200.0   # Hz: at most this many messages a topic a second (min/max decimated)
    # messages queued for each client; a client that does not read loses the oldest, so it
    # costs the server this much memory and never a wait
    backlog: int = 1024


# identify: `bilateral identify`'s excitation of one drive (docs/identify.md)
EXCITATIONS = ("prbs", "chirp")
IDENTIFY_SIDES = ("master", "slave")
MAX_IDENTIFY_PERIODS = 1_000_000      # an excitation table has at most 2 points a period
EXCITATION_BAND_RANGE = (1e-4, 1e5)   # Hz
CENTRING_RANGE = (0.0, 1e6)           # V/rad
# f_hi x period a PRBS may reach: its clock is at most the loop's rate, and its sinc^2 is
# 2.4 dB down at 0.4 of the clock (identify/excitation.py)
PRBS_MAX_F_HI = 0.4


@dataclass(frozen=True)
class Excitation:
    """The voltage put on the driven drive: a PRBS (a maximum-length sequence of +-amplitude,
    its clock and length set by the band) or a logarithmic chirp of that amplitude sweeping
    f_lo to f_hi over the run."""

    type: str = "prbs"
    amplitude: float = 1.0    # V
    f_lo: float = 0.2         # Hz
    f_hi: float = 20.0        # Hz
    seed: int | None = None   # the PRBS's start state (None: the config's seed)


@dataclass(frozen=True)
class Identify:
    """controller.architecture becomes identify: no coupling; ``side``'s ``joint`` gets the
    excitation plus -centring (q_meas - q_meas[0]), every other drive zero.  Nobody holds the
    handle: the operator section is ignored."""

    side: str = "master"
    joint: int = 0
    # V/rad; None: chosen from the config's model (docs/identify.md), stated by the command
    centring: float | None = None
    excitation: Excitation = field(default_factory=Excitation)


# channel: the network between the sides (docs/network.md).  Ages are held in the delay lines,
# so the longest a channel may wait (timeout / period) is capped like a delay: memory is
# 3 x 8 bytes x joints per sample of it, each way.
CHANNEL_DELAYS = ("constant", "uniform", "trace")
CHANNEL_LOSSES = ("none", "bernoulli", "gilbert-elliott")
CHANNEL_TRACE_UNITS = ("s", "ms", "samples")
MAX_CHANNEL_AGE = 100_000             # samples: timeout / period
MAX_CHANNEL_TRACE = 100_000           # entries of a replayed delay table (the C core takes 1e6)
MAX_CHANNEL_TRACE_BYTES = 4_000_000   # of its CSV file
DEFAULT_CHANNEL_TIMEOUT = 0.1         # s


def jitter_substeps(jitter: float, period: float, substeps: int) -> int:
    """channel.jitter in the plant's sub-steps h = period / substeps (rt_ext/sim.h)."""
    return round(jitter / (period / substeps))


def channel_max_age(timeout: float, period: float) -> int:
    """The oldest sample, in periods, a receiver may still use: whole periods within the
    timeout (what rt_ext/channel.c gets as max_age)."""
    return math.floor(timeout / period + 1e-9)


@dataclass(frozen=True)
class ChannelDelay:
    """How long each packet takes, in whole samples: constant (controller.delay's), uniform in
    [min, max], or replayed cyclically from ``samples`` (from a CSV of measured delays)."""

    type: str = "constant"
    min: int = 0
    max: int = 0
    samples: tuple[int, ...] = ()

    def to_dict(self) -> dict:
        d: dict[str, Any] = {"type": self.type}
        if self.type == "uniform":
            d.update(min=self.min, max=self.max)
        elif self.type == "trace":
            d["samples"] = list(self.samples)
        return d


@dataclass(frozen=True)
class ChannelLoss:
    """Which packets never arrive: none, Bernoulli with ``rate``, or Gilbert-Elliott bursts
    (per packet the state moves good -> bad with p_good_bad, bad -> good with p_bad_good,
    then the packet is lost with the state's loss_good or loss_bad)."""

    type: str = "none"
    rate: float = 0.0
    p_good_bad: float = 0.0
    p_bad_good: float = 1.0
    loss_good: float = 0.0
    loss_bad: float = 1.0

    def to_dict(self) -> dict:
        d: dict[str, Any] = {"type": self.type}
        if self.type == "bernoulli":
            d["rate"] = self.rate
        elif self.type == "gilbert-elliott":
            d.update(p_good_bad=self.p_good_bad, p_bad_good=self.p_bad_good,
                     loss_good=self.loss_good, loss_bad=self.loss_bad)
        return d


@dataclass(frozen=True)
class ChannelDirection:
    delay: ChannelDelay = field(default_factory=ChannelDelay)
    loss: ChannelLoss = field(default_factory=ChannelLoss)


@dataclass(frozen=True)
class Channel:
    """The network model between master and slave (rt_ext/channel.c): per direction a delay
    and a loss model; the receiver holds the newest sample, and faults when that is older
    than ``timeout``."""

    timeout: float = DEFAULT_CHANNEL_TIMEOUT
    forward: ChannelDirection = field(default_factory=ChannelDirection)    # master -> slave
    backward: ChannelDirection = field(default_factory=ChannelDirection)   # slave -> master
    # s: each period lasts T + a uniform jitter in [-jitter, jitter], in whole plant sub-steps
    # (simulated plant, lock-step); the controller still takes it for T
    jitter: float = 0.0


# link: one side per process, the other over UDP (rt_ext/link.c, docs/network.md, "Two processes")
LINK_ROLES = ("master", "slave")
LINK_DEFAULT_PORTS = {"master": 47810, "slave": 47811}
DEFAULT_LINK_HOST = "127.0.0.1"
DEFAULT_LINK_LOCKSTEP_TIMEOUT = 5.0    # s
DEFAULT_LINK_CONNECT_TIMEOUT = 10.0    # s
MAX_LINK_TIMEOUT = 600.0               # s, either
MAX_LINK_AGE = 10_000                  # samples: channel.timeout / period with a link (its ring)


@dataclass(frozen=True)
class Link:
    """This process runs ``role``'s side only; the other side is the peer process at
    ``remote`` (HOST:PORT, IPv4), reached from ``local``.  ``lockstep_timeout``: how long a
    lock-step period waits for the peer's sample; ``connect_timeout``: how long the start
    waits for the peer; ``emulate``: in real time, the channel model's delay and loss on top
    of the network's (lock-step always runs the model: it is the network there)."""

    role: str = "master"
    local: str = f"{DEFAULT_LINK_HOST}:{LINK_DEFAULT_PORTS['master']}"
    remote: str = f"{DEFAULT_LINK_HOST}:{LINK_DEFAULT_PORTS['slave']}"
    lockstep_timeout: float = DEFAULT_LINK_LOCKSTEP_TIMEOUT
    connect_timeout: float = DEFAULT_LINK_CONNECT_TIMEOUT
    emulate: bool = False

    @staticmethod
    def address(text: str) -> tuple[str, int]:
        host, port = text.rsplit(":", 1)
        return host, int(port)


@dataclass(frozen=True)
class Config:
    name: str
    period: float
    duration: float
    joints: int
    seed: int
    controller: Controller
    plant: Plants
    operator: Operator
    environment: Environment
    sensors: Sensors
    limits: Limits = field(default_factory=Limits)
    rt: RealTime = field(default_factory=RealTime)
    driver: str = "sim"
    can: Can = field(default_factory=Can)
    ethercat: Ethercat = field(default_factory=Ethercat)
    live: Live = field(default_factory=Live)
    channel: Channel | None = None    # None: the constant delays of controller.delay
    link: Link | None = None          # None: both sides in this process
    identify: Identify | None = None  # None: the coupled loop; else one drive excited alone
    # Where it came from, not what it is: two equal configurations from different files compare
    # equal and hash the same.
    source: str = field(default="<dict>", compare=False)

    @property
    def n_periods(self) -> int:
        return round(self.duration / self.period)

    def to_dict(self) -> dict:
        """The configuration as YAML would spell it (without ``source``, which is not part of
        it); ``load_dict(cfg.to_dict()) == cfg``."""
        # the ethercat and live sections at their defaults are left out: a config (and the
        # trace that embeds it, and its hash) reads as it did before the section existed, and
        # load_dict fills the defaults back in
        default_ecat = self.ethercat == Ethercat()
        default_live = self.live == Live()
        # and no channel section without a channel model, for the same reason
        return {f.name: _plain(getattr(self, f.name)) for f in fields(self)
                if f.name != "source" and not (f.name == "ethercat" and default_ecat)
                and not (f.name == "live" and default_live)
                and not (f.name == "channel" and self.channel is None)
                and not (f.name == "link" and self.link is None)
                and not (f.name == "identify" and self.identify is None)}

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None)

    def hash(self) -> str:
        canonical = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"),
                               allow_nan=False)
        return hashlib.sha256(canonical.encode()).hexdigest()[:16]


def _plain(obj: Any) -> Any:
    if hasattr(obj, "to_dict"):
        return obj.to_dict()
    if is_dataclass(obj):
        return {f.name: _plain(getattr(obj, f.name)) for f in fields(obj)}
    return obj

