"""Pure-Python twin of the C core (rt_ext/): the same loop, readable next to the paper.

``reference.Loop`` has the signature of ``bilateral._rt.Loop`` (markupsafe-style: a C module
and a Python twin of the same interface), takes the same spec from ``model.loop_spec`` and
writes the same record rows.  Each function performs the floating-point operations of its C
counterpart in the same order, so the conformance suite (tests/test_conformance.py) can
require agreement to 1e-9 and in practice sees identical bits; the one intended difference is
none: both set states below 1e-200 to zero the same way (``flush``).

Not real-time: it allocates freely and runs about 50x slower than C.

One file, over 500 lines, on purpose: it is the C core read in one place, in the C's order
(the noise, force profile and plant of rt_ext/plant.c, the controller of controller.c, the
loop of loop.c, one section each).  A change to the C is checked against its twin section
here; spread over modules, the one sequence of operations that must match the C would be
too.
"""

from __future__ import annotations

import math

from . import _rt, record

MASK64 = (1 << 64) - 1
# the C core's codes, limits and scales: the contract (rt_ext/bilateral_rt.h), not a copy
VEL_EXACT, VEL_DIFFERENCE, VEL_FILTERED = _rt.VEL_EXACT, _rt.VEL_DIFFERENCE, _rt.VEL_FILTERED
ACT_IMMEDIATE, ACT_NEXT_SAMPLE = _rt.ACT_IMMEDIATE, _rt.ACT_NEXT_SAMPLE
MAX_JOINTS = _rt.MAX_JOINTS
STATE_RUNNING, STATE_STOPPING = _rt.STATE_RUNNING, _rt.STATE_STOPPING
STATE_FAULT, STATE_ENGAGING = _rt.STATE_FAULT, _rt.STATE_ENGAGING
FAULT_NONFINITE, FAULT_POSITION, FAULT_VELOCITY = (_rt.FAULT_NONFINITE, _rt.FAULT_POSITION,
                                                   _rt.FAULT_VELOCITY)
FAULT_COMMAND, FAULT_TRACKING = _rt.FAULT_COMMAND, _rt.FAULT_TRACKING
FAULT_ESTOP, FAULT_DRIVER = _rt.FAULT_ESTOP, _rt.FAULT_DRIVER
FAULT_CHANNEL = _rt.FAULT_CHANNEL
PASSIVITY_TDPA = _rt.PASSIVITY_TDPA
CHAN_DELAY_UNIFORM, CHAN_DELAY_TRACE = _rt.CHAN_DELAY_UNIFORM, _rt.CHAN_DELAY_TRACE
CHAN_LOSS_BERNOULLI, CHAN_LOSS_GILBERT = _rt.CHAN_LOSS_BERNOULLI, _rt.CHAN_LOSS_GILBERT
TINY = _rt.TINY
ZIG_X, ZIG_F, ZIG_R, ZIG_MAX_TRIES = _rt.ZIG_X, _rt.ZIG_F, _rt.ZIG_R, _rt.ZIG_MAX_TRIES


def flush(x: float, on) -> float:
    """States below 1e-200 are zero (rt_ext/bilateral_rt.h: the C loop avoids subnormals)."""
    return 0.0 if (on and -TINY < x < TINY) else x


ENGAGE_PEAK = 1.875  # peak slope of engage_profile
ENGAGE_RATE = 0.6  # the blend's planned peak rate, in limits.engage_velocity (bl_engage_profile)


def engage_profile(x: float) -> float:
    """Minimum-jerk step 10x^3 - 15x^4 + 6x^5 (bilateral_rt.h bl_engage_profile)."""
    return x * x * x * (10.0 + x * (-15.0 + 6.0 * x))


# ---- noise: splitmix64 + the ziggurat (rt_ext/plant.c) -------------------------------------

def _mix(z: int) -> int:
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
    return z ^ (z >> 31)


class Rng:
    def __init__(self, seed: int, stream: int):
        self.state = _mix(seed ^ _mix((stream + 1) & MASK64))

    def next(self) -> int:
        self.state = (self.state + 0x9E3779B97F4A7C15) & MASK64
        return _mix(self.state)

    def gauss(self) -> float:
        """A standard normal: the ziggurat of rt_ext/plant.c, on its own tables (_rt.ZIG_X,
        _rt.ZIG_F), operation for operation."""
        x_tab, f_tab = ZIG_X, ZIG_F
        tries = 0
        while tries < ZIG_MAX_TRIES:
            b = self.next()
            i = b & 0xFF
            sign = -1.0 if b & 0x100 else 1.0
            x = float(b >> 11) * 2.0**-53 * x_tab[i]
            if x < x_tab[i + 1]:
                return sign * x
            if i == 0:
                while True:
                    a = -math.log(float((self.next() >> 11) + 1) * 2.0**-53) * (1.0 / ZIG_R)
                    c = -math.log(float((self.next() >> 11) + 1) * 2.0**-53)
                    if not (c + c < a * a):
                        break
                    tries += 1
                    if tries >= ZIG_MAX_TRIES:
                        break
                return sign * (ZIG_R + a)
            if f_tab[i] + float(self.next() >> 11) * 2.0**-53 * (f_tab[i + 1] - f_tab[i]) \
                    < math.exp(-0.5 * x * x):
                return sign * x
            tries += 1
        return 0.0


# ---- operator force profile ------------------------------------------------------------------

class Profile:
    """Piecewise-linear F*(t), constant outside the table; equal times make a jump."""

    def __init__(self, t: list[float], f: list[float]):
        self.t, self.f = list(t), list(f)
        self.cursor = 0

    def __call__(self, t: float) -> float:
        ts, fs = self.t, self.f
        if not ts:
            return 0.0
        if t < ts[0]:
            return fs[0]
        c = self.cursor
        while c + 1 < len(ts) and ts[c + 1] <= t:
            c += 1
        self.cursor = c
        if c == len(ts) - 1:
            return fs[c]
        return fs[c] + (fs[c + 1] - fs[c]) * ((t - ts[c]) / (ts[c + 1] - ts[c]))

    def constant_on(self, t0: float, t1: float, v0: float) -> bool:
        """Whether F* stays at v0 over [t0, t1), so one exact step covers the period."""
        j = 0 if (self.t and t0 < self.t[0]) else self.cursor + 1
        while j < len(self.t):
            if self.f[j] != v0:
                return False
            if self.t[j] >= t1:
                return True
            j += 1
        return True


# ---- plant and sensor chain (the drive's side) ----------------------------------------------

class Side:
    """One side's plant m q'' + b q' = u + f_ext, its world, and its sensors."""

    def __init__(self, sp: dict, spec: dict, index: int):
        self.sp = spec
        self.p = sp
        self.has_wall = bool(sp["has_wall"])
        self.step = _zoh_modes(sp["step"])
        self.sub = _zoh_modes(sp["sub"])
        self.step_rel = _zoh_modes(sp["step_rel"])
        self.sub_rel = _zoh_modes(sp["sub_rel"])
        self.released = False
        n = spec["n_joints"]
        seed = spec["seed_lo"] | (spec["seed_hi"] << 32)
        self.q = [flush(sp["q0"], spec["flush_tiny"])] * n
        self.v = [flush(sp["v0"], spec["flush_tiny"])] * n
        self.rng = [Rng(seed, index * MAX_JOINTS + j) for j in range(n)]

    def in_contact(self, q: float) -> bool:
        return self.has_wall and q > self.p["wall_q"]

    def is_released(self, t: float) -> bool:
        """The operator has let go (from the first sample at or after the release time)."""
        return bool(self.p["has_release"]) and t >= self.p["release_t"]

    def external_force(self, q: float, v: float, f_star: float) -> float:
        """f_ext = F*(t) - K_h q - B_h q' + one-sided wall force (no hand once released)."""
        p = self.p
        fw = 0.0
        gk = 0.0 if self.released else p["ground_k"]
        gb = 0.0 if self.released else p["ground_b"]
        if self.in_contact(q):
            fw = -p["wall_k"] * (q - p["wall_q"]) - p["wall_b"] * v
        return f_star - gk * q - gb * v + fw

    def sense(self, j: int, f_star: float) -> dict:
        """What the drive reports at the sample: encoder register, force sensor, truth."""
        s = self.sp
        q, v = self.q[j], self.v[j]
        f_ext = self.external_force(q, v, f_star)
        m = {"q_true": q, "v_true": v, "f_ext": f_ext, "f_star": f_star, "q_ideal": q,
             "enc_reg": 0}
        if s["has_encoder"]:
            # an encoder counts edges (floor); the register keeps the count modulo 2^bits
            x = q * s["counts_per_rad"]
            if math.isfinite(x):
                full = float(1 << s["register_bits"])
                r = math.fmod(float(math.floor(x)), full)
                m["enc_reg"] = int(r + full if r < 0.0 else r)
        if s["has_force"]:
            volts = f_ext * s["inv_sensitivity"]  # the handle force in N
            if s["noise_std"] > 0.0:
                volts = volts + s["noise_std"] * self.rng[j].gauss()
            m["force_v"] = wire_force(volts)
        else:
            m["force_v"] = f_ext
        return m

    def advance_subs(self, j: int, fsub: list[float], u: float, n: int):
        """Hold u for n sub-steps, the force table at each one's midpoint (rt_ext/sim.h,
        bl_sim_jittered; plant.c bl_plant_advance_sub)."""
        u = wire_command(u)
        has_profile = bool(self.p["has_profile"]) and not self.released
        sub = self.sub_rel if self.released else self.sub
        q, v = self.q[j], self.v[j]
        for s in range(n):
            mode = int(self.in_contact(q))
            f = fsub[s] if has_profile else 0.0
            q, v = _apply(sub[mode], q, v, self._input(mode, u, f), self.sp["flush_tiny"])
        self.q[j], self.v[j] = q, v

    def _input(self, mode: int, u: float, f: float) -> float:
        # in contact the wall adds K_e q_w; its -K_e q part sits in the contact matrices
        return u + f + self.p["wall_k"] * self.p["wall_q"] if mode else u + f

    def advance(self, j: int, constant: bool, fsub: list[float], u: float, substeps: int):
        """Hold u for one period; one exact step when nothing changes inside it."""
        u = wire_command(u)  # the drive gets the command as integer uV
        has_profile = bool(self.p["has_profile"]) and not self.released
        step, sub = (self.step_rel, self.sub_rel) if self.released else (self.step, self.sub)
        f0 = fsub[0] if has_profile else 0.0
        q, v = self.q[j], self.v[j]
        if constant or not has_profile:
            mode = int(self.in_contact(q))
            tq, tv = _apply(step[mode], q, v, self._input(mode, u, f0), self.sp["flush_tiny"])
            if int(self.in_contact(tq)) == mode:
                self.q[j], self.v[j] = tq, tv
                return
        for s in range(substeps):
            mode = int(self.in_contact(q))
            f = (f0 if constant else fsub[s]) if has_profile else 0.0
            q, v = _apply(sub[mode], q, v, self._input(mode, u, f), self.sp["flush_tiny"])
        self.q[j], self.v[j] = q, v


def _wire_round(x: float, scale: float, limit: float) -> float:
    """The CAN wire carries integers (protocol.py); round half to even, like C's nearbyint."""
    if math.isnan(x):
        return x
    n = x * scale
    n = float(round(n)) if math.isfinite(n) else n
    return max(-limit, min(limit, n)) / scale


def wire_command(u: float) -> float:
    return _wire_round(u, _rt.WIRE_COMMAND_STEPS_PER_V, _rt.WIRE_COMMAND_MAX_STEPS)


def wire_force(volts: float) -> float:
    return _wire_round(volts, _rt.WIRE_FORCE_STEPS_PER_N, _rt.WIRE_FORCE_MAX_STEPS)


def _zoh_modes(flat: list[float]):
    return [(flat[6 * m: 6 * m + 4], flat[6 * m + 4: 6 * m + 6]) for m in range(2)]


def _apply(z, q: float, v: float, u: float, on) -> tuple[float, float]:
    phi, gam = z
    return (flush(phi[0] * q + phi[1] * v + gam[0] * u, on),
            flush(phi[2] * q + phi[3] * v + gam[1] * u, on))


# ---- controller (rt_ext/controller.c) --------------------------------------------------------

class JointController:
    """Per-joint memory of one side: unwrapping, velocity estimate, last command."""

    def __init__(self):
        self.started = False
        self.reg_prev = 0
        self.count = 0
        self.q_prev = 0.0
        self.v_filt = 0.0
        self.u_prev = 0.0
        # the passivity layer's observer (controller.c, passivity())
        self.observing = False
        self.pq = 0.0
        self.e_in = 0.0
        self.e_out = 0.0

    def position(self, s: dict, m: dict, side: int = 0) -> float:
        if not s["has_encoder"]:
            return m["q_ideal"]
        full = 1 << s["register_bits"]
        half = full >> 1
        if not self.started:
            # the count nearest the home (start) position that matches the register
            home = int(s["enc_home"][side])
            d = (m["enc_reg"] - home) & (full - 1)
            self.count = home + (d - full if d >= half else d)
        else:
            d = (m["enc_reg"] - self.reg_prev) & (full - 1)
            if d >= half:  # the register moves less than half its range per period
                d -= full
            self.count += d
        self.reg_prev = m["enc_reg"]
        return float(self.count) * s["rad_per_count"]

    def velocity(self, s: dict, m: dict, q: float) -> float:
        vd = (q - self.q_prev) * s["inv_period"] if self.started else 0.0
        if s["velocity"] == VEL_EXACT:
            return m["v_true"]
        if s["velocity"] == VEL_FILTERED:
            a = s["filter_a"]
            self.v_filt = flush(a * self.v_filt + (1.0 - a) * vd, s.get("flush_tiny", 1))
            return self.v_filt
        return vd


class DelayLine:
    """What one side sent, the newest ``length`` samples (primed with the first sample):
    position, velocity estimate and measured force (f_meas); read ``age`` samples back."""

    def __init__(self, length: int, n: int):
        self.len = length
        self.q = [[0.0] * n for _ in range(length)]
        self.v = [[0.0] * n for _ in range(length)]
        self.f = [[0.0] * n for _ in range(length)]
        self.e = [[0.0] * n for _ in range(length)]   # the sender's input energy
        self.head = 0
        self.n = n

    def push(self, first: bool, q: list[float], v: list[float], f: list[float]):
        if first:
            for s in range(self.len):
                self.q[s], self.v[s], self.f[s] = list(q), list(v), list(f)
                self.e[s] = [0.0] * self.n
            return
        self.head = (self.head + 1) % self.len
        self.q[self.head], self.v[self.head], self.f[self.head] = list(q), list(v), list(f)

    def delayed(self, j: int, age: int) -> tuple[float, float]:
        slot = (self.head - age) % self.len
        return self.q[slot][j], self.v[slot][j]

    def delayed_force(self, j: int, age: int) -> float:
        return self.f[(self.head - age) % self.len][j]

    def newest_force(self, j: int) -> float:
        return self.f[self.head][j]

    def delayed_energy(self, j: int, age: int) -> float:
        return self.e[(self.head - age) % self.len][j]


def passivity_damping(s: dict, tau: float, v: float, W: float) -> float:
    """The passivity controller's damping (controller.c passivity_damping)."""
    out = tau * v * s["period"]
    vv = v * v * s["period"]
    room = W if W > 0.0 else 0.0
    if out <= room or not vv > 0.0:
        return 0.0
    beta = (out - room) / vv
    return beta if beta < s["max_damping"] else s["max_damping"]


class Channel:
    """One direction of the network (rt_ext/channel.c, which this repeats to the bit): packet
    k gets a delay and may be lost; the receiver holds the newest packet that has arrived,
    and ``age`` is how old it is."""

    def __init__(self, spec: dict, key: str, seed: int, direction: int):
        g = {f: spec[f"chan_{key}_{f}"] for f in ("delay_type", "d_min", "d_max", "loss_type",
                                                   "loss_rate", "p_gb", "p_bg", "loss_good",
                                                   "loss_bad", "max_age", "trace")}
        self.g = g
        self.delay_rng = Rng(seed, _rt.STREAM_CHANNEL + 2 * direction)
        self.loss_rng = Rng(seed, _rt.STREAM_CHANNEL + 2 * direction + 1)
        self.bad = False
        self.held = 0
        self.age = 0
        self.lost = False
        self.window = g["d_max"] + 1
        self.arrival: list[int | None] = [None] * self.window   # None: lost (UINT64_MAX)

    def _uniform01(self) -> float:
        return float(self.loss_rng.next() >> 11) * 2.0**-53

    def _delay(self, k: int) -> int:
        g = self.g
        if g["delay_type"] == CHAN_DELAY_UNIFORM:
            span = g["d_max"] - g["d_min"] + 1
            return g["d_min"] + (((self.delay_rng.next() >> 32) * span) >> 32)
        if g["delay_type"] == CHAN_DELAY_TRACE:
            return g["trace"][k % len(g["trace"])]
        return g["d_min"]

    def _loss(self) -> bool:
        g = self.g
        if g["loss_type"] == CHAN_LOSS_BERNOULLI:
            return self._uniform01() < g["loss_rate"]
        if g["loss_type"] == CHAN_LOSS_GILBERT:
            if self.bad:
                self.bad = not (self._uniform01() < g["p_bg"])
            else:
                self.bad = self._uniform01() < g["p_gb"]
            return self._uniform01() < (g["loss_bad"] if self.bad else g["loss_good"])
        return False

    def step(self, k: int) -> None:
        d = self._delay(k)
        self.lost = self._loss()
        self.arrival[k % self.window] = None if self.lost else k + d
        for i in range(k, max(k + 1 - self.window, 0) - 1, -1):
            if i <= self.held:
                break
            a = self.arrival[i % self.window]
            if a is not None and a <= k:
                self.held = i
                break
        age = k - self.held
        self.age = self.g["max_age"] + 1 if age > self.g["max_age"] else age


def saturate(u: float, u_max: float) -> float:
    if u_max <= 0.0:
        return u
    return u_max if u > u_max else (-u_max if u < -u_max else u)


def eq18(s: dict, qm, vm, qs, vs, qm_d, vm_d, qs_d, vs_d, o: float = 0.0) -> tuple[float, float]:
    """The paper's eq. 18 with position scaling alpha, as forces added to each plant; the
    slave tracks alpha q_m + o, the master (q_s - o) / alpha (o: the engagement offset)."""
    kp, kv, kd, pe, a = s["kp"], s["kv"], s["kd"], s["pe"], s["alpha"]
    inv_a = s["inv_alpha"]  # 1/alpha, as C multiplies rather than divides
    tau_m = -kv * (vm - vs_d * inv_a) - (kd + pe) * vm - kp * (qm - (qs_d - o) * inv_a)
    tau_s = -kv * (vs - a * vm_d) - (kd + pe) * vs - kp * (qs - a * qm_d - o)
    return tau_m, tau_s


ARCH_POSITION_POSITION, ARCH_FORCE_POSITION, ARCH_FOUR_CHANNEL = 0, 1, 2  # bl_architecture
ARCH_IDENTIFY = 3


def control_law(s: dict, qm, vm, qs, vs, qm_d, vm_d, qs_d, vs_d, o: float,
                fm, fs, fm_d, fs_d) -> tuple[float, float]:
    """controller.c's bl_controller_output for the configured architecture: eq. 18, or the
    slave's line of it with the master driven by c2 alpha f_s[k-d2] (force-position), or eq.
    18 plus the force channels c2, c3 and the local force feedback c6, c5 (four-channel).
    fm, fs: this sample's measured forces; fm_d, fs_d: the ones that arrive over the channel."""
    arch = s["architecture"]
    tau_m, tau_s = eq18(s, qm, vm, qs, vs, qm_d, vm_d, qs_d, vs_d, o)
    if arch == ARCH_FORCE_POSITION:
        tau_m = s["c2"] * s["alpha"] * fs_d - (s["kd"] + s["pe"]) * vm
    elif arch == ARCH_FOUR_CHANNEL:
        tau_m = tau_m + s["c2"] * s["alpha"] * fs_d + s["c6"] * fm
        tau_s = tau_s + s["c3"] * fm_d * s["inv_alpha"] + s["c5"] * fs
    return tau_m, tau_s


# ---- the loop --------------------------------------------------------------------------------

class Loop:
    """Same interface as ``bilateral._rt.Loop``: ``Loop(spec)``, ``run(out, n)``, ``reset()``."""

    def __init__(self, spec: dict):
        self.spec = dict(spec)
        # the reciprocals bl_loop_init derives (C multiplies instead of dividing)
        self.spec["inv_period"] = 1.0 / spec["period"]
        self.spec["inv_alpha"] = 1.0 / spec["alpha"]
        self.spec["counts_per_rad"] = 1.0 / spec["rad_per_count"] if spec["has_encoder"] else 0.0
        self.spec["inv_sensitivity"] = 1.0 / spec["sensitivity"]
        self.n = spec["n_joints"]
        self.stride = record.stride(self.n)
        self.reset()

    def reset(self):
        s, n = self.spec, self.n
        self.k = 0
        self.sides = [Side(s["plant"][i], s, i) for i in range(2)]
        self.ctl = [[JointController() for _ in range(n)] for _ in range(2)]
        seed = (s["seed_hi"] << 32) | (s["seed_lo"] & 0xFFFFFFFF)
        if s["has_channel"]:
            self.channels: list[Channel] | None = [Channel(s, "fwd", seed, 0),
                                                   Channel(s, "bwd", seed, 1)]
            self.lines = [DelayLine(s["chan_fwd_max_age"] + 1, n),
                          DelayLine(s["chan_bwd_max_age"] + 1, n)]
        else:
            self.channels = None
            self.lines = [DelayLine(s["d1"] + 1, n), DelayLine(s["d2"] + 1, n)]
        self.age = [s["d1"], s["d2"]]
        self.t = 0.0
        self.jitter_rng = Rng(seed, _rt.STREAM_JITTER)     # plant.c bl_sim_reset
        self.applied = [[0.0] * n for _ in range(2)]   # what the drives applied last period
        self.profile = Profile(s["profile_t"], s["profile_f"])
        # architecture identify: the loop's own reading of the table (the excitation), and
        # the driven joint's first measured position (rt_ext/loop.c)
        self.excite = Profile(s["profile_t"], s["profile_f"])
        self.ident_centre = 0.0
        self.fault_latched = self.fault_active = 0
        self.fault_external = 0  # the runner's causes (Loop.command's e-stop in lock-step)
        self.tracking_count = 0
        self.reset_pending = 0
        self.zero_command = False
        self.state = STATE_RUNNING
        # gentle engagement (rt_ext/bilateral_rt.h, bl_loop.offset)
        self.offset = [0.0] * n
        self.offset_start = [0.0] * n
        self.offset_periods = [0.0] * n
        self.engage_count = 0
        self.engaging = False

    def command(self, estop=None, reset: bool = False) -> None:
        """Between batches, like ``_rt.Loop.command``: e-stop on/off, one reset request."""
        if estop is not None:
            self.fault_external = (self.fault_external | FAULT_ESTOP if estop
                                   else self.fault_external & ~FAULT_ESTOP)
        if reset:
            self.reset_pending = self.spec["reset_periods"]

    def status(self) -> dict:
        return {"periods": self.k, "fault": self.fault_latched, "fault_active": self.fault_active,
                "state": self.state, "reset_pending": self.reset_pending}

    def period(self, rec) -> None:
        """read -> update -> write for one sample, filling one record row."""
        s, n = self.spec, self.n
        T = s["period"]
        # k T exactly unless the periods jitter (rt_ext/loop.c)
        t = self.t if s["jitter_sub"] > 0 else float(self.k) * T
        H = len(record.HEADER)
        J = len(record.JOINT)
        col = {f: i for i, f in enumerate(record.JOINT)}
        for i in range(H):
            rec[i] = 0.0
        rec[0], rec[1] = float(self.k), t

        # read: the drives report
        f_now = self.profile(t)
        for side in self.sides:
            side.released = side.is_released(t)
        meas = [[side.sense(j, f_now if side.p["has_profile"] and not side.released else 0.0)
                 for j in range(n)] for side in self.sides]

        # the engagement offset follows the sides while nothing is commanded, and at start
        held = self.fault_latched != 0 or self.zero_command  # zero command since last period
        capture = s["engage_periods"] > 0.0 and (held or self.k == 0)
        # update: measurements -> channel -> eq. 18 -> saturation
        first = not self.ctl[0][0].started
        q = [[0.0] * n for _ in range(2)]
        v = [[0.0] * n for _ in range(2)]
        f_meas = [[(meas[i][j]["force_v"] * s["sensitivity"] if s["has_force"]
                    else meas[i][j]["force_v"]) for j in range(n)] for i in range(2)]
        for i in range(2):
            for j in range(n):
                c, m = self.ctl[i][j], meas[i][j]
                q[i][j] = c.position(s, m, i)
                v[i][j] = c.velocity(s, m, q[i][j])
                c.q_prev = q[i][j]
                c.started = True
            # the measured force goes over the channel with the position (controller.c)
            self.lines[i].push(first, q[i], v[i], f_meas[i])
        chan, lost = 0, 0
        if self.channels is not None:
            # what each side has of the other's samples (rt_ext/loop.c)
            for i, ch in enumerate(self.channels):
                ch.step(self.k)
                self.age[i] = ch.age
                if ch.age > ch.g["max_age"]:
                    self.age[i] = ch.g["max_age"]
                    chan = FAULT_CHANNEL
            lost = int(self.channels[0].lost) | int(self.channels[1].lost) << 1
            ages = self.age
        else:   # before sample d the primed line stands in: sample 0, k periods old
            ages = [min(self.k, a) for a in self.age]
        rec[record.HEADER.index("delay_forward")] = float(ages[0])
        rec[record.HEADER.index("delay_backward")] = float(ages[1])
        rec[record.HEADER.index("lost")] = float(lost)
        if capture:
            self.offset = [q[1][j] - s["alpha"] * q[0][j] for j in range(n)]
        elif self.engaging:
            # the blend clock advances only if no joint's measured relative speed is over the
            # limit in this period (rt_ext/bilateral_rt.h, bl_loop.offset); over it, o holds
            cap = s["engage_step_max"]
            fast = any(cap > 0.0 and abs(v[1][j] - s["alpha"] * v[0][j]) * T > cap
                       for j in range(n))
            if not fast:
                self.engage_count += 1
                count = float(self.engage_count)
                for j in range(n):
                    x = count / self.offset_periods[j]
                    self.offset[j] = (0.0 if x >= 1.0 else
                                      self.offset_start[j] * (1.0 - engage_profile(x)))
                self.engaging = any(o != 0.0 for o in self.offset)
        command = [[0.0] * n for _ in range(2)]
        tau = [[0.0] * n for _ in range(2)]
        energy = [[0.0] * n for _ in range(2)]
        damping = [[0.0] * n for _ in range(2)]
        identify = s["architecture"] == ARCH_IDENTIFY
        if identify:   # controller.c bl_controller_identify
            e = self.excite(t)
            side, joint = s["ident_side"], s["ident_joint"]
            if self.k == 0:
                self.ident_centre = q[side][joint]
            tau[side][joint] = e - s["ident_kc"] * (q[side][joint] - self.ident_centre)
            for i in range(2):
                for j in range(n):
                    command[i][j] = saturate(tau[i][j], s["u_max"])
        for j in range(n if not identify else 0):
            qm_d, vm_d = self.lines[0].delayed(j, self.age[0])
            qs_d, vs_d = self.lines[1].delayed(j, self.age[1])
            tau[0][j], tau[1][j] = control_law(
                s, q[0][j], v[0][j], q[1][j], v[1][j], qm_d, vm_d, qs_d, vs_d, self.offset[j],
                self.lines[0].newest_force(j), self.lines[1].newest_force(j),
                self.lines[0].delayed_force(j, self.age[0]),
                self.lines[1].delayed_force(j, self.age[1]))
            W, beta = [0.0, 0.0], [0.0, 0.0]
            if s["passivity"]:
                self._observe(j, q, W)
                if s["passivity"] == PASSIVITY_TDPA:
                    for i in range(2):
                        beta[i] = passivity_damping(s, tau[i][j], v[i][j], W[i])
                    for i in range(2):
                        tau[i][j] -= beta[i] * v[i][j]
            energy[0][j], energy[1][j] = W
            damping[0][j], damping[1][j] = beta
            for i in range(2):
                command[i][j] = saturate(tau[i][j], s["u_max"])

        # safety: a latched fault puts zero on every axis in this very period
        active = self.fault_external | chan | self.safety(q, v, tau, f_meas, held)
        if self.reset_pending > 0:  # rt_ext/loop.c: the reset window (no driver to recover)
            if not self.fault_latched or active & ~FAULT_DRIVER:
                self.reset_pending = 0
            elif active == 0:
                self.fault_latched = 0
                self.reset_pending = 0
            else:
                self.reset_pending -= 1
        self.fault_latched |= active
        self.fault_active = active
        hold = self.fault_latched != 0 or self.zero_command
        if capture and not hold:  # the coupling takes over: blend the offset out
            for j in range(n):
                o = self.offset[j] if math.isfinite(self.offset[j]) else 0.0
                m = s["engage_periods"]
                cap = ENGAGE_RATE * s["engage_step_max"]
                if cap > 0.0 and ENGAGE_PEAK * abs(o) / cap > m:
                    m = ENGAGE_PEAK * abs(o) / cap
                self.offset[j] = self.offset_start[j] = o
                self.offset_periods[j] = m
            self.engage_count = 0
            self.engaging = any(o != 0.0 for o in self.offset)
        elif hold:
            self.engaging = False
        self.state = (STATE_FAULT if self.fault_latched else
                      STATE_STOPPING if self.zero_command else
                      STATE_ENGAGING if self.engaging else STATE_RUNNING)
        rec[record.HEADER.index("fault")] = float(self.fault_latched)
        rec[record.HEADER.index("state")] = float(self.state)
        if hold:
            command = [[0.0] * n for _ in range(2)]

        # write: what each drive applies this period
        applied = [[0.0] * n for _ in range(2)]
        for i in range(2):
            for j in range(n):
                c, m = self.ctl[i][j], meas[i][j]
                if hold:
                    c.u_prev = 0.0
                # as the drive takes it: whole uV within int32 (rt_ext/loop.c)
                applied[i][j] = wire_command(c.u_prev if s["actuation"] == ACT_NEXT_SAMPLE
                                             else command[i][j])
                c.u_prev = command[i][j]
                base = H + (i * n + j) * J
                rec[base + col["q"]] = m["q_true"]
                rec[base + col["v"]] = m["v_true"]
                rec[base + col["q_meas"]] = q[i][j]
                rec[base + col["v_est"]] = v[i][j]
                rec[base + col["enc_reg"]] = float(m["enc_reg"])
                rec[base + col["tau"]] = tau[i][j]
                rec[base + col["command"]] = command[i][j]
                rec[base + col["applied"]] = applied[i][j]
                rec[base + col["f_ext"]] = m["f_ext"]
                rec[base + col["f_meas"]] = f_meas[i][j]
                rec[base + col["f_star"]] = m["f_star"]
                rec[base + col["energy"]] = energy[i][j]
                rec[base + col["damping"]] = damping[i][j]
        self.applied = applied

        # the simulated plant integrates over the period
        substeps = s["substeps"]
        if s["jitter_sub"] > 0:     # rt_ext/sim.h bl_sim_jittered
            h = T / float(substeps)
            span = 2 * s["jitter_sub"] + 1
            nsub = substeps - s["jitter_sub"] + (((self.jitter_rng.next() >> 32) * span) >> 32)
            fsub = [self.profile(t + (float(k) + 0.5) * h) for k in range(nsub)]
            for i, side in enumerate(self.sides):
                for j in range(n):
                    side.advance_subs(j, fsub, applied[i][j], nsub)
            self.t = t + float(nsub) * h
            self.k += 1
            return
        constant = self.profile.constant_on(t, t + T, f_now)
        if constant:
            fsub = [f_now]
        else:
            h = T / float(substeps)
            fsub = [self.profile(t + (float(k) + 0.5) * h) for k in range(substeps)]
        for i, side in enumerate(self.sides):
            for j in range(n):
                side.advance(j, constant, fsub, applied[i][j], substeps)
        self.k += 1

    def _observe(self, j: int, q, W: list[float]) -> None:
        """The passivity observers of joint j (controller.c passivity())."""
        s = self.spec
        a2 = s["alpha"] * s["alpha"]
        for i in range(2):
            c = self.ctl[i][j]
            if c.observing:
                e = self.applied[i][j] * (q[i][j] - c.pq)
                if e > 0.0:
                    c.e_out += e
                else:
                    c.e_in -= e
            c.observing = True
            c.pq = q[i][j]
            line = self.lines[i]
            line.e[line.head][j] = c.e_in
        for i in range(2):
            scale = a2 if i == 1 else 1.0 / a2
            W[i] = scale * self.lines[1 - i].delayed_energy(j, self.age[1 - i]) \
                - self.ctl[i][j].e_out

    def safety(self, q, v, tau, f_meas, held: bool) -> int:
        """Fault causes in this period (rt_ext/loop.c bl_safety_check)."""
        s, n = self.spec, self.n

        def over(x, limit):
            return limit > 0.0 and (x > limit or x < -limit)

        a = 0
        for i in range(2):
            for j in range(n):
                if not all(math.isfinite(x) for x in (q[i][j], v[i][j], tau[i][j], f_meas[i][j])):
                    a |= FAULT_NONFINITE
                if over(q[i][j], s["limit_position"]):
                    a |= FAULT_POSITION
                if over(v[i][j], s["limit_velocity"]):
                    a |= FAULT_VELOCITY
                if over(tau[i][j], s["limit_command"]):
                    a |= FAULT_COMMAND
        if held:  # no tracking is attempted at zero command: nothing to count
            self.tracking_count = 0
        elif s["limit_tracking"] > 0.0:
            tracking = False
            for j in range(n):
                qm_d, _ = self.lines[0].delayed(j, self.age[0])  # what the slave has
                e = s["alpha"] * qm_d + self.offset[j] - q[1][j]
                if over(e, s["limit_tracking"]) or e != e:
                    tracking = True
            self.tracking_count = self.tracking_count + 1 if tracking else 0
            if self.tracking_count >= s["tracking_periods"]:
                a |= FAULT_TRACKING
        return a

    def run(self, out, n: int) -> None:
        """n periods into ``out`` (a float64 buffer of n * stride values, e.g. numpy)."""
        import numpy as np

        rows = np.asarray(out).reshape(-1)[: n * self.stride].reshape(n, self.stride)
        row = [0.0] * self.stride
        for i in range(n):
            self.period(row)
            rows[i, :] = row
