"""Absolute stability of the architectures that read the force sensors (force-position,
four-channel): the two-port with its ports at the sensors (linear_loop.sensor_ports,
two_port.admittance) against a construction written here from the controller's equations
and scipy's ZOH of the robot, against the command two-port for eq. 18, and the claim against
an interconnection python-control builds: where the criterion holds, no passive termination
whose force is held over the period destabilises the loop.  And what it does not cover, said
as behaviour: a continuous hand on a sampled force sensor."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import signal

from bilateral import config, model
from bilateral.analysis import two_port as tp
from bilateral.analysis.linear_loop import LinearLoop, sensor_ports
from bilateral.analysis.transparency import robot_admittance


def loop_of(name, *sets):
    cfg = config.load(name, list(sets))
    return LinearLoop.from_config(cfg), cfg.period


def robot_position(m: float, b: float, T: float, z: complex) -> complex:
    """q / f for the robot m q'' + b q' = f with f held over the period: scipy's ZOH."""
    num, den, _ = signal.cont2discrete(([1.0], [m, b, 0.0]), T, method="zoh")
    return np.polyval(np.ravel(num), z) / np.polyval(den, z)


def y_by_hand(loop: LinearLoop, T: float, w: float) -> np.ndarray:
    """The architecture's equations in the z-domain, per unit of the sampled positions Q:
    tau = K Q + L F, the robots Q = G (tau + F), so Q = (I - G K)^-1 G (L + I) F and
    vbar = (z - 1)/T Q."""
    z = np.exp(1j * w * T)
    est = (1 - 1 / z) / T
    if loop.velocity == "filtered":
        a = model.filter_pole(loop.cutoff, T)
        est = est * (1 - a) / (1 - a / z)
    d1, d2, al = z ** -loop.d1, z ** -loop.d2, loop.alpha
    act = 1 / z if loop.actuation == "next_sample" else 1.0
    damp = loop.kd + loop.pe
    # eq. 18's position and velocity coupling, the slave's side
    ks_s = -(loop.kv + damp) * est - loop.kp
    ks_m = al * d1 * (loop.kv * est + loop.kp)
    if loop.architecture == "force-position":
        K = np.array([[-damp * est, 0.0], [ks_m, ks_s]])
        L = np.array([[0.0, loop.c2 * al * d2], [0.0, 0.0]])
    else:   # four-channel: eq. 18 both ways, the forces across, and each side's own
        km_m = -(loop.kv + damp) * est - loop.kp
        km_s = d2 * (loop.kv * est + loop.kp) / al
        K = np.array([[km_m, km_s], [ks_m, ks_s]])
        L = np.array([[loop.c6, loop.c2 * al * d2], [loop.c3 * d1 / al, loop.c5]])
    G = np.diag([robot_position(loop.m_m, loop.b_m, T, z),
                 robot_position(loop.m_s, loop.b_s, T, z)])
    Q = np.linalg.solve(np.eye(2) - G @ (act * K), G @ (act * L + np.eye(2)))
    return (z - 1) / T * Q


@pytest.mark.parametrize("name,sets", [
    ("paper-experiment-force-position", []),
    ("paper-experiment-force-position", ["controller.delay.forward=2",
                                         "controller.delay.backward=3", "controller.alpha=2",
                                         "controller.actuation=next_sample"]),
    ("paper-experiment-four-channel", []),
    ("paper-experiment-four-channel", ["controller.delay.forward=1",
                                       "controller.delay.backward=2", "controller.kv=0.01",
                                       "controller.force.local_master=0.3",
                                       "controller.force.local_slave=-0.2",
                                       "controller.force.feedback=0.6", "controller.alpha=0.5",
                                       "controller.actuation=next_sample"]),
])
def test_the_sensor_two_port_is_the_architecture_written_by_hand(name, sets):
    loop, T = loop_of(name, *sets)
    w = np.array([0.01, 1.0, 37.0, 0.5 * math.pi / T, 0.99 * math.pi / T])
    Y = tp.admittance(loop, T, w)
    for i, wi in enumerate(w):
        ref = y_by_hand(loop, T, wi)
        np.testing.assert_allclose(Y[i], ref, rtol=1e-7, atol=1e-9 * np.abs(ref).max())


@pytest.mark.parametrize("name", ["paper-experiment", "paper-simulation"])
def test_for_eq18_the_sensor_two_port_is_the_command_two_port_plus_the_robots(name):
    """Z at the sensors = Z at the commands (controller, channel, discrete damper b) + each
    robot's held-force impedance less its damper: the same two-port, the masses moved."""
    loop, T = loop_of(name)
    w = np.geomspace(1e-2, math.pi / T, 50)
    Z = tp.impedance(loop, T, w)
    Z[:, 0, 0] += 1 / robot_admittance(loop.m_m, loop.b_m, 0, 0, T, w) - loop.b_m
    Z[:, 1, 1] += 1 / robot_admittance(loop.m_s, loop.b_s, 0, 0, T, w) - loop.b_s
    Y = tp.admittance(loop, T, w)
    scale = np.abs(Z).max(axis=(1, 2))[:, None, None]
    np.testing.assert_allclose(np.linalg.inv(Y) / scale, Z / scale, atol=1e-7)


def test_the_presets_at_the_sensors():
    """Force-position fails Llewellyn at the rig's period (the slave's position loop and the
    master's force feedback couple at a few Hz); the ideal four-channel (c2 = c3 = 1, no
    delay) meets it with equality at every frequency - both robots are driven by the sum of
    the two terminations' forces, so Y has rank one and 2 Re y11 Re y22 = Re(y12 y21) +
    |y12 y21| - and a delay of one sample breaks it."""
    loop, T = loop_of("paper-experiment-force-position")
    ev = tp.evaluate(loop, T)
    assert not ev.holds and 0.5 < ev.frequency / (2 * math.pi) < 20
    loop, T = loop_of("paper-experiment-four-channel")
    w = np.geomspace(1e-2, math.pi / T, 200)
    Y = tp.admittance(loop, T, w)
    np.testing.assert_allclose(Y[:, 0, 0], Y[:, 0, 1], rtol=1e-9)
    ev = tp.evaluate(loop, T)
    assert ev.holds and abs(ev.margin) < 1e-9
    loop, T = loop_of("paper-experiment-four-channel", "controller.delay.forward=1",
                      "controller.delay.backward=1")
    assert not tp.evaluate(loop, T).holds


# ---- the claim: held-force terminations, interconnected by python-control ------------------


def held_termination(m: float, k: float, b: float, T: float):
    """A passive discrete termination whose force is held over the period: the bilinear
    image of m s + b + k/s, positive real on the unit circle (mass and spring lossless,
    the damper real), as the impedance from vbar to the force it takes back."""
    c = 2.0 / T
    # m c (z - 1)/(z + 1) + b + k/c (z + 1)/(z - 1), over (z + 1)(z - 1)
    num = (m * c * np.polymul([1, -1], [1, -1]) + b * np.array([1, 0, -1])
           + (k / c) * np.polymul([1, 1], [1, 1]))
    return control.tf(num, [1, 0, -1], T)


SENSOR_CASES = [
    ("paper-experiment-four-channel", ()),
    ("paper-experiment-four-channel", ("controller.force.feedback=0.7",
                                       "controller.force.feedforward=0.7")),
]
LIMITS: dict = {}


@pytest.mark.slow
@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(which=st.sampled_from(range(len(SENSOR_CASES))), fraction=st.floats(0.2, 0.98),
       op=st.tuples(*[st.sampled_from([0.0]) | st.floats(1e-4, 1e4)] * 3),
       env=st.tuples(*[st.sampled_from([0.0]) | st.floats(1e-4, 1e4)] * 3))
def test_where_it_holds_no_held_force_termination_destabilises_it(which, fraction, op, env):
    """Masses, springs and dampers over decades (scaled by the robots' own), closed around
    the two-port by python-control's feedback: the eigenvalues stay in the unit disc.  The
    ideal four-channel is on the criterion's boundary, so marginal modes are allowed (1e-6:
    repeated eigenvalues at z = 1, a spring's and the free position's, split by rounding)."""
    name, sets = SENSOR_CASES[which]
    loop, T0 = loop_of(name, *sets)
    t_abs = LIMITS.setdefault(which, tp.absolute_limit(loop, T0))
    T = fraction * min(t_abs or math.inf, 10 * T0, loop.max_period())
    assert tp.evaluate(loop, T).holds
    m0, b0 = loop.m_m, loop.b_m
    A, B, C, D = sensor_ports(loop, T)
    Y = control.ss(A, B, C, D, T)
    sides = [held_termination(m0 * m, b0 / T * k, b0 * b, T) for m, k, b in (op, env)]
    Zt = control.append(control.ss(sides[0]), control.ss(sides[1]))
    closed = control.feedback(Y, Zt, sign=-1)
    rho = max(abs(p) for p in control.poles(closed))
    assert rho <= 1.0 + 1e-6, (T, op, env, rho)


@pytest.mark.parametrize("name,sets", [
    ("paper-experiment-force-position", ()),
    ("paper-experiment-four-channel", ("controller.delay.forward=1",
                                       "controller.delay.backward=1")),
])
def test_where_it_fails_a_held_force_termination_destabilises_it(name, sets):
    """The other way round, with the same interconnection: a seeded random search over the
    same terminations finds one that makes the loop unstable."""
    loop, T = loop_of(name, *sets)
    assert not tp.evaluate(loop, T).holds
    A, B, C, D = sensor_ports(loop, T)
    Y = control.ss(A, B, C, D, T)
    rng = np.random.default_rng(0)
    for _ in range(2000):
        e = 10.0 ** rng.uniform(-4, 4, 6) * (rng.random(6) > 0.3)
        sides = [held_termination(loop.m_m * e[0], loop.b_m / T * e[1], loop.b_m * e[2], T),
                 held_termination(loop.m_s * e[3], loop.b_s / T * e[4], loop.b_s * e[5], T)]
        closed = control.feedback(Y, control.append(*map(control.ss, sides)), sign=-1)
        if max(abs(p) for p in control.poles(closed)) > 1.0 + 1e-6:
            return
    pytest.fail(f"no destabilising held-force termination found for {name} {sets}")


# ---- what it does not cover ----------------------------------------------------------------


@pytest.mark.slow
def test_a_continuous_stiff_hand_destabilises_the_four_channel_rig_the_criterion_passes():
    """The ideal four-channel passes at the sensors, for held forces; a continuous hand is
    not a held force - its sensor samples a spring force that moves within the period - and
    the search finds one that makes the exact loop unstable.  analyze says both."""
    cfg = config.load("paper-experiment-four-channel")
    rep = tp.report(cfg)
    assert rep["covered"] and rep["ports"] == "sensors" and rep["holds"]
    ce = rep["counterexample"]
    assert ce is not None and ce["spectral_radius"] > 1.0 + 1e-6
    term = tp.Termination(**ce["termination"])
    assert tp.rho_with(LinearLoop.from_config(cfg), cfg.period, term) > 1.0 + 1e-6
    from cli_runner import run_cli

    text = run_cli("analyze", "paper-experiment-four-channel", "--no-validate").stdout
    assert "ports at the force sensors" in text and "YES, marginal, at 3 ms" in text
    assert "a continuous contact: " in text and "makes it unstable" in text


def test_past_its_own_limit_the_sensor_two_port_fails_on_its_own_stability():
    """The ideal four-channel meets the coupling condition with equality at every period;
    past 8.71 ms the loop with nothing attached grows, and only the own-stability check says
    so (without it the criterion would pass there)."""
    loop, _ = loop_of("paper-experiment-four-channel")
    ev = tp.evaluate(loop, 0.009)
    assert not ev.holds and ev.which == tp.CONDITION_OWN and ev.margin < 0
    assert tp.evaluate(loop, 0.008).holds


def test_at_the_sensors_the_search_runs_whatever_the_criterion_says(monkeypatch):
    called = []

    def fake(loop, T, **kw):
        called.append(T)
        return None

    monkeypatch.setattr(tp, "counterexample", fake)
    rep = tp.report(config.load("paper-experiment-four-channel"))
    assert rep["holds"] and called == [0.003]
    called.clear()
    rep = tp.report(config.load("paper-experiment"))     # at the commands: only on failure
    assert rep["holds"] and called == []


def test_equality_everywhere_is_the_rank_one_case_only():
    """The ideal four-channel (rank-one Y) is marginal at every frequency; a detuned one that
    passes is not, though its margin on the physical scale is tiny too (Re y ~ 1e-5)."""
    loop, T = loop_of("paper-experiment-four-channel")
    assert tp.equality_everywhere(loop, T)
    sets = ["controller.force.feedback=0.687", "controller.force.feedforward=0.379",
            "controller.alpha=0.807", "controller.kp=0.124", "period=0.0044786"]
    loop, T = loop_of("paper-experiment-four-channel", *sets)
    ev = tp.evaluate(loop, T)
    assert ev.holds and abs(ev.margin) < 1e-9
    assert not tp.equality_everywhere(loop, T)
    eta = tp.rollett(tp.admittance(loop, T, np.array([ev.frequency or math.pi / T])))
    assert eta[0] > 2


def test_a_causal_rendered_spring_is_not_covered():
    """A rendered spring f[k] = -K q[k] (Z_d = K T / (z - 1): strictly proper, Re Z_d = -K T / 2
    on the circle) on the slave of the ideal four-channel, which the criterion passes: stiffer
    than about 2 b / T it makes the loop grow; the implicit spring of the same stiffness (the
    bilinear image, positive real) does not."""
    loop, T = loop_of("paper-experiment-four-channel")
    assert tp.evaluate(loop, T).holds
    A, B, C, D = sensor_ports(loop, T)
    Y = control.ss(A, B, C, D, T)

    def rho(env):
        Zt = control.append(control.ss(control.tf([0.0], [1.0], T)), control.ss(env))
        return max(abs(p) for p in control.poles(control.feedback(Y, Zt, sign=-1)))

    K = 100.0
    assert K > 2 * loop.b_s / T
    assert rho(control.tf([K * T], [1.0, -1.0], T)) > 1.0 + 1e-4
    assert rho(held_termination(0.0, K, 0.0, T)) <= 1.0 + 1e-6
