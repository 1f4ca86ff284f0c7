"""controller.architecture: position-position (eq. 18), force-position and four-channel.

The C core against its twin (bit for bit, with the operator pushing the slave into the wall so
the force channels carry something), the control law against the record's own columns, the
exact analysis against a python-control construction built here, and against the full
nonlinear simulation; the config's keys, defaults and errors."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

from bilateral import config, record, sim
from bilateral.analysis import linear_loop, stability, transparency, two_port
from bilateral.analysis.linear_loop import LinearLoop
from bilateral.errors import ConfigError

FOUR = "controller.force={feedback: 0.8, feedforward: 1.2, local_master: 0.3, local_slave: -0.2}"
ARCHS = {
    "force-position": ["controller.architecture=force-position",
                       "controller.force={feedback: 0.7}"],
    "four-channel": ["controller.architecture=four-channel", FOUR],
}
# the rig with a channel delay each way, so the delayed force slots are exercised
DELAYED = ["controller.delay.forward=2", "controller.delay.backward=3"]


def _load(arch, *sets):
    return config.load("paper-experiment", [*ARCHS.get(arch, []), *sets])


# ---- the config -----------------------------------------------------------------------------

def test_the_default_is_eq18_and_reads_as_before():
    cfg = config.load("paper-experiment")
    assert cfg.controller.architecture == "position-position"
    f = cfg.controller.force
    assert (f.feedback, f.feedforward, f.local_master, f.local_slave) == (1.0, 1.0, 0.0, 0.0)
    # left out of to_dict at its default: the hash and the trace's embedded config unchanged
    assert "architecture" not in cfg.to_dict()["controller"]
    assert "force" not in cfg.to_dict()["controller"]
    assert cfg.hash() == "ffb7feec0273d201"


@pytest.mark.parametrize("arch", sorted(ARCHS))
def test_architectures_round_trip(arch):
    cfg = _load(arch)
    assert config.load_dict(cfg.to_dict()) == cfg
    assert cfg.hash() != config.load("paper-experiment").hash()


@pytest.mark.parametrize("sets,key,words", [
    (["controller.architecture=force-force"], "controller.architecture", "expected one of"),
    (["controller.architecture=four-channel", "controller.force={feedback: 11}"],
     "controller.force.feedback", "between 0 and 10"),
    (["controller.architecture=four-channel", "controller.force={local_slave: -1}"],
     "controller.force.local_slave", "between -0.99 and 10"),
    (["controller.architecture=four-channel", "controller.force={feedback: yes}"],
     "controller.force.feedback", "expected a number"),
    (["controller.force={feedback: 1}"], "controller.force", "only used by"),
    (["controller.architecture=force-position", "controller.force={feedforward: 1}"],
     "controller.force.feedforward", "unknown key for architecture 'force-position'"),
])
def test_bad_force_settings_name_their_key(sets, key, words):
    with pytest.raises(ConfigError) as e:
        config.load("paper-experiment", sets)
    msg = str(e.value)
    assert key in msg and words in msg and "\n" not in msg.strip(), msg


# ---- C against the twin, and the law against the record ---------------------------------------

def _contact_run(arch, impl, extra=()):
    # 9 s of the rig: the first push takes the slave 3 rad into contact with the wall
    cfg = _load(arch, "duration=9.0", *DELAYED, *extra)
    return cfg, sim.run(cfg, impl)


@pytest.mark.parametrize("arch", sorted(ARCHS))
def test_c_and_twin_agree_bit_for_bit_in_contact(arch):
    cfg, c = _contact_run(arch, "c")
    _, py = _contact_run(arch, "python")
    np.testing.assert_array_equal(c, py)
    # the force channels carried something: the slave pressed the wall, the operator pushed
    fs = c[:, record.index("f_meas", "slave")]
    fm = c[:, record.index("f_meas", "master")]
    assert np.abs(fs).max() > 1.0 and np.abs(fm).max() > 0.3
    assert (c[:, record.index("q", "slave")] > cfg.environment.wall.position).sum() > 300
    # and changed the commands: not the eq. 18 run
    pp = sim.run(config.load("paper-experiment", ["duration=9.0", *DELAYED]), "c")
    tau = record.index("tau", "master")
    assert np.abs(c[:, tau] - pp[:, tau]).max() > 0.1


@pytest.mark.parametrize("arch", sorted(ARCHS))
def test_engaging_and_next_sample_runs_agree(arch):
    # a start apart (the engagement offset), next-sample actuation, scaled positions, and the
    # difference estimator: every branch the force channels sit beside
    extra = ["plant.master.q0=0.7", "controller.alpha=1.5", "controller.actuation=next_sample",
             "controller.velocity=difference", "controller.filter_cutoff=null"]
    _, c = _contact_run(arch, "c", extra)
    _, py = _contact_run(arch, "python", extra)
    np.testing.assert_array_equal(c, py)


def _delayed(x, d):
    """x[k - d], the first sample for k < d (the channel is primed with it)."""
    return np.concatenate([np.full(d, x[0]), x[:-d]]) if d else x


@pytest.mark.parametrize("arch", sorted(ARCHS))
def test_the_law_from_the_records_columns(arch):
    # the commands recomputed from what the record says was measured, with the formulas of
    # the docs (not the code's): tau from q_meas, v_est and f_meas, delayed by d1, d2
    cfg, r = _contact_run(arch, "c", ["rt.engage_time=0"])
    c, f = cfg.controller, cfg.controller.force
    d1, d2, a = c.delay.forward, c.delay.backward, c.alpha

    def col(name, side):
        return r[:, record.index(name, side)]

    qm, vm, fm = col("q_meas", "master"), col("v_est", "master"), col("f_meas", "master")
    qs, vs, fs = col("q_meas", "slave"), col("v_est", "slave"), col("f_meas", "slave")
    # the sensor chain: f_meas is the wall's and the hand's force within the ADC step and noise
    err = col("f_meas", "slave") - col("f_ext", "slave")
    assert np.abs(err).max() < 0.5 and np.abs(err).max() > 0
    eq18_s = (-c.kv * (vs - a * _delayed(vm, d1)) - (c.kd + c.pe) * vs
              - c.kp * (qs - a * _delayed(qm, d1)))
    eq18_m = (-c.kv * (vm - _delayed(vs, d2) / a) - (c.kd + c.pe) * vm
              - c.kp * (qm - _delayed(qs, d2) / a))
    if arch == "force-position":
        tau_m = f.feedback * a * _delayed(fs, d2) - (c.kd + c.pe) * vm
        tau_s = eq18_s
    else:
        tau_m = eq18_m + f.feedback * a * _delayed(fs, d2) + f.local_master * fm
        tau_s = eq18_s + f.feedforward * _delayed(fm, d1) / a + f.local_slave * fs
    np.testing.assert_allclose(col("tau", "master"), tau_m, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(col("tau", "slave"), tau_s, rtol=1e-9, atol=1e-9)


# ---- the exact analysis against a second construction ----------------------------------------

def control_poles(loop: LinearLoop, T: float, mode: str) -> np.ndarray:
    """Closed-loop poles from python-control blocks: each plant's c2d, its termination's force
    as what the sensor reads, estimators and delays as transfer functions, the law as static
    gains, interconnected by name."""
    held, contact = mode.startswith("held"), mode.endswith("contact")
    kh, bh = (loop.op_k, loop.op_b) if held else (0.0, 0.0)
    ke, be = (loop.wall_k, loop.wall_b) if contact else (0.0, 0.0)

    def static(D, inputs, outputs, name):
        D = np.atleast_2d(np.asarray(D, float))
        return control.ss(np.zeros((0, 0)), np.zeros((0, D.shape[1])), np.zeros((D.shape[0], 0)),
                          D, dt=T, inputs=inputs, outputs=outputs, name=name)

    def plant(m, b, k, bg, u, q, v):
        A = [[0.0, 1.0], [-k / m, -(b + bg) / m]]
        c = control.ss(A, [[0.0], [1.0 / m]], np.eye(2), np.zeros((2, 1)))
        return control.c2d(c, T, "zoh", inputs=u, outputs=[q, v], name=f"plant_{u}")

    def estimator(q, v, out):
        if loop.velocity == "exact":
            return static([[1.0]], v, out, f"est_{out}")
        if loop.velocity == "difference":
            g = control.tf([1.0, -1.0], [T, 0.0], dt=T)
        else:
            w = 2 * np.pi * loop.cutoff * T
            c = 2 - np.cos(w)
            a = c - np.sqrt(c * c - 1)
            g = control.tf([1 - a, -(1 - a)], [T, -T * a], dt=T)
        return control.tf2ss(g, inputs=q, outputs=out, name=f"est_{out}")

    def delay(d, inp, out):
        if d == 0:
            return static([[1.0]], inp, out, f"d_{out}")
        return control.tf2ss(control.tf([1.0], [1.0] + [0.0] * d, dt=T), inputs=inp, outputs=out,
                             name=f"d_{out}")

    a, kp, kv, kdp = loop.alpha, loop.kp, loop.kv, loop.kd + loop.pe
    c2, c3, c5, c6 = loop.c2, loop.c3, loop.c5, loop.c6
    if loop.architecture == "position-position":
        c2 = c3 = c5 = c6 = 0.0
    m_in = ["qm", "em", "qsd", "esd", "fsd", "fm"]
    s_in = ["qs", "es", "qmd", "emd", "fmd", "fs"]
    if loop.architecture == "force-position":
        ctl_m = static([[0.0, -kdp, 0.0, 0.0, c2 * a, 0.0]], m_in, "taum", "ctl_m")
        c3 = c5 = 0.0
    else:
        ctl_m = static([[-kp, -(kv + kdp), kp / a, kv / a, c2 * a, c6]], m_in, "taum", "ctl_m")
    ctl_s = static([[-kp, -(kv + kdp), kp * a, kv * a, c3 / a, c5]], s_in, "taus", "ctl_s")
    act_d = 1 if loop.actuation == "next_sample" else 0
    blocks = [plant(loop.m_m, loop.b_m, kh, bh, "um", "qm", "vm"),
              plant(loop.m_s, loop.b_s, ke, be, "us", "qs", "vs"),
              # what the force sensors read: the termination's force on each robot
              static([[-kh, -bh]], ["qm", "vm"], "fm", "sensor_m"),
              static([[-ke, -be]], ["qs", "vs"], "fs", "sensor_s"),
              estimator("qm", "vm", "em"), estimator("qs", "vs", "es"),
              delay(loop.d1, "qm", "qmd"), delay(loop.d1, "em", "emd"),
              delay(loop.d1, "fm", "fmd"),
              delay(loop.d2, "qs", "qsd"), delay(loop.d2, "es", "esd"),
              delay(loop.d2, "fs", "fsd"), ctl_m, ctl_s,
              delay(act_d, "taum", "um"), delay(act_d, "taus", "us")]
    closed = control.interconnect(blocks, inplist=["plant_um.um"], outlist=["qm"],
                                  check_unused=False)
    return np.linalg.eigvals(closed.A)


def radius_from_control(loop, T, mode):
    lam = control_poles(loop, T, mode)
    near = np.abs(lam - 1.0)
    if near.min() < 1e-9:       # the rigid-body drift where nothing grounds the sides
        lam = np.delete(lam, np.argmin(near))
    return float(np.max(np.abs(lam)))


@pytest.mark.parametrize("arch", sorted(ARCHS))
@pytest.mark.parametrize("sets", [[], DELAYED + ["controller.velocity=difference",
                                                 "controller.filter_cutoff=null",
                                                 "controller.actuation=next_sample",
                                                 "controller.alpha=1.3"]])
@pytest.mark.parametrize("factor", [0.5, 1.0, 1.7])
def test_exact_analysis_matches_an_independent_construction(arch, sets, factor):
    loop = LinearLoop.from_config(_load(arch, *sets))
    assert loop.architecture == arch
    T = 0.003 * factor
    for mode in loop.modes():
        ours = stability.spectral_radius(loop, T, mode)
        theirs = radius_from_control(loop, T, mode)
        assert abs(ours - theirs) <= 1e-9 * max(1.0, theirs), (mode, ours, theirs)


def test_the_force_channels_change_the_analysis():
    # the same gains under three laws: three different spectra in contact
    base = LinearLoop.from_config(config.load("paper-experiment"))
    radii = {a: stability.spectral_radius(LinearLoop.from_config(_load(a)) if a in ARCHS
                                          else base, 0.003, "held-contact")
             for a in ("position-position", *ARCHS)}
    assert len({round(r, 12) for r in radii.values()}) == 3, radii


# ---- the exact analysis against the nonlinear simulation -------------------------------------

def _equilibrium(cfg, mode, depth=0.15):
    """Rest positions and the constant operator force that hold the slave `depth` inside the
    wall, solved here from the law at rest (every velocity 0, delays irrelevant):
    master 0 = tau_m + f_m, slave 0 = tau_s + f_s, f_s = -K_e depth, f_m = F - K_h q_m."""
    c, f, w = cfg.controller, cfg.controller.force, cfg.environment.wall
    a, kp = c.alpha, c.kp
    kh = 0.0 if mode.startswith("released") else cfg.operator.stiffness
    qs, fs = w.position + depth, -w.stiffness * depth
    # unknowns (q_m, F); f_m = F - kh q_m
    if c.architecture == "force-position":
        # slave: 0 = -kp (qs - a qm) + fs;  master: 0 = c2 a fs + F - kh qm
        qm = (kp * qs - fs) / (kp * a)
        F = kh * qm - f.feedback * a * fs
    else:
        c2, c3, c5, c6 = (f.feedback, f.feedforward, f.local_slave, f.local_master)
        if c.architecture == "position-position":
            c2 = c3 = c5 = c6 = 0.0
        # slave:  0 = -kp qs + kp a qm + c3 (F - kh qm)/a + (1 + c5) fs
        # master: 0 = -kp qm + kp qs/a + c2 a fs + (1 + c6)(F - kh qm)
        M = np.array([[kp * a - c3 * kh / a, c3 / a],
                      [-kp - (1 + c6) * kh, 1 + c6]])
        rhs = np.array([kp * qs - (1 + c5) * fs, -kp * qs / a - c2 * a * fs])
        qm, F = np.linalg.solve(M, rhs)
    return float(qm), float(qs), float(F)


def _growth(cfg, mode, T, n):
    """Full nonlinear C simulation (quantisation, saturation, one-sided wall) in `mode` from
    5 mrad off the mode's equilibrium: RMS distance over the last tenth / first.  In contact
    the slave must stay on the wall (the linear contact mode) throughout: the growing run is
    short enough (e^3) for that."""
    sets = [f"period={float(T)!r}", "rt.engage_time=0", "operator.release=null"]
    if mode.startswith("released"):
        sets += ["operator.stiffness=0", "operator.damping=0"]
    if mode.endswith("contact"):
        qm, qs, F = _equilibrium(cfg, mode)
    else:
        qm = qs = F = 0.0
        sets += ["environment.wall=null"]
    sets += [f"operator.force={{type: step, start: 0.0, amplitude: {F!r}}}",
             f"plant.master.q0={qm + 0.005!r}", f"plant.slave.q0={qs!r}"]
    c = config.with_overrides(cfg, sets)
    rows = sim.run(c, "c", n_periods=n)
    dm = rows[:, record.index("q", "master")] - qm
    ds = rows[:, record.index("q", "slave")] - qs
    dev = np.hypot(dm, ds)
    if mode.endswith("contact") and np.isfinite(dev).all():
        # in the linear contact mode throughout: the slave never left the wall
        assert (rows[:, record.index("q", "slave")] > c.environment.wall.position).all()
    w = n // 10
    first = np.sqrt(np.mean(dev[:w] ** 2))
    last = np.sqrt(np.mean(dev[-w:] ** 2)) if np.isfinite(dev).all() else math.inf
    return last / first


@pytest.mark.parametrize("arch,sets,mode", [
    # full feedback: the limit is the contact's (4.69 ms); at 0.7 there is none below 10 ms
    ("force-position", ["controller.force={feedback: 1.0}"], "released-contact"),
    ("four-channel", [], "released-contact"),    # 3.57 ms
    ("four-channel", [], "held-free"),           # 7.67 ms
])
def test_simulation_decays_below_t_max_and_grows_above(arch, sets, mode):
    cfg = _load(arch, "sensors.force.noise_std=0.0", *sets)
    loop = LinearLoop.from_config(cfg)
    lim = stability.find_limit(loop, mode, cfg.period)
    assert math.isfinite(lim.T_max) and lim.T_max < loop.max_period()
    for factor, should_grow in ((0.9, False), (1.1, True)):
        T = factor * lim.T_max
        rho = stability.spectral_radius(loop, T, mode)
        assert (rho > 1) == should_grow
        n = int(min(150_000, max(300, (3 if should_grow else 10) / abs(math.log(rho)))))
        growth = _growth(cfg, mode, T, n)
        assert (growth > 1) == should_grow, (factor, rho, growth)


# ---- the two-port: at the sensors ---------------------------------------------------------

@pytest.mark.parametrize("arch", sorted(ARCHS))
def test_the_two_port_moves_to_the_sensors_and_transparency_is_covered(arch):
    """The command two-port has no place for a force sensor (ValueError); the report decides
    the criterion with the ports at the sensors instead, and says so
    (tests/test_sensor_ports.py holds that two-port against a second construction)."""
    cfg = _load(arch)
    loop = LinearLoop.from_config(cfg)
    with pytest.raises(ValueError, match="force sensors"):
        linear_loop.controller_ports(loop, cfg.period)
    rep = two_port.report(cfg, search=False)
    assert rep["covered"] is True and rep["ports"] == "sensors"
    assert any("held-force termination" in a for a in rep["assumptions"])
    # transparency is: the operator's force enters by the master's sensor too
    tr = transparency.report(cfg)
    assert tr.get("covered") is not False and tr["wall"] is not None
    # eq. 18 keeps its ports at the commands
    assert two_port.report(config.load("paper-experiment"), search=False)["ports"] == "commands"


# ---- the presets ---------------------------------------------------------------------------

PRESETS = {"paper-experiment-force-position": "force-position",
           "paper-experiment-four-channel": "four-channel"}


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_presets_agree_over_the_whole_run(preset):
    cfg = config.load(preset)
    assert cfg.controller.architecture == PRESETS[preset]
    np.testing.assert_array_equal(sim.run(cfg, "c"), sim.run(cfg, "python"))


@pytest.mark.parametrize("preset,t_max,mode", [
    ("paper-experiment-force-position", 4.689e-3, "released-contact"),
    ("paper-experiment-four-channel", 4.169e-3, "released-contact"),
])
def test_the_gate_accepts_the_presets_at_the_rigs_period(preset, t_max, mode):
    cfg = config.load(preset)
    g = stability.gate(cfg)
    assert g.ok and g.mode == mode and g.T_max == pytest.approx(t_max, abs=1e-6)
    # and keeps the --suggest margin the presets were chosen for: T <= 0.8 T_max
    assert cfg.period <= 0.8 * g.T_max


def test_the_gate_refuses_four_channel_at_the_papers_kp():
    # the force channels add the wall's stiffness to the contact loop: at Kp = 8.4 the limit
    # (2.589 ms) is below the rig's 3 ms, where eq. 18 with the same gains has 6.22 ms
    g = stability.gate(config.load("paper-experiment-four-channel", ["controller.kp=8.4"]))
    assert not g.ok and g.mode == "released-contact"
    assert g.T_max == pytest.approx(2.589e-3, abs=1e-6)
    assert stability.gate(config.load("paper-experiment")).ok
