"""Absolute stability (analysis/two_port.py): the two-port against a second construction
written here from eq. 18, Llewellyn's criterion against its impedance form, and the claim
itself against the exact closed loop - random passive operators and environments never make
an absolutely stable configuration unstable, and where the criterion fails a passive
termination that does is found."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bilateral import config, model
from bilateral.analysis import two_port as tp
from bilateral.analysis.linear_loop import LinearLoop, is_stable, spectral_radius


def loop_of(name, *sets):
    cfg = config.load(name, list(sets))
    return LinearLoop.from_config(cfg), cfg.period


def z_by_hand(loop: LinearLoop, T: float, w: float) -> np.ndarray:
    """eq. 18 in the z-domain, written from the controller's equations, not from the state
    space: positions q = T/(z - 1) vbar (q[k] sums the past intervals), the backward
    difference (q[k] - q[k-1])/T = z^-1 vbar, the first-order filter a, delays z^-d, next-
    sample actuation one more z^-1; the termination feels minus the command, plus b."""
    z = np.exp(1j * w * T)
    q = T / (z - 1)
    est = 1 / z
    if loop.velocity == "filtered":
        a = model.filter_pole(loop.cutoff, T)
        est = est * (1 - a) / (1 - a / z)
    d1, d2, al = z ** -loop.d1, z ** -loop.d2, loop.alpha
    act = 1 / z if loop.actuation == "next_sample" else 1.0
    # tau_m = -kv (v_m - v_s,d/al) - (kd + pe) v_m - kp (q_m - q_s,d/al), per unit vbar
    tm_m = -(loop.kv + loop.kd + loop.pe) * est - loop.kp * q
    tm_s = loop.kv * d2 * est / al + loop.kp * d2 * q / al
    ts_s = -(loop.kv + loop.kd + loop.pe) * est - loop.kp * q
    ts_m = loop.kv * al * d1 * est + loop.kp * al * d1 * q
    Zc = act * np.array([[tm_m, tm_s], [ts_m, ts_s]])
    return -Zc + np.diag([loop.b_m, loop.b_s])


@pytest.mark.parametrize("name,sets", [
    ("paper-experiment", []),
    ("paper-simulation", []),
    ("paper-simulation", ["controller.velocity=filtered", "controller.filter_cutoff=20",
                          "controller.actuation=next_sample", "controller.delay.forward=3",
                          "controller.alpha=2"]),
])
def test_the_two_port_is_eq18_written_by_hand(name, sets):
    loop, T = loop_of(name, *sets)
    w = np.array([0.01, 1.0, 37.0, 0.5 * math.pi / T, 0.99 * math.pi / T])
    Z = tp.impedance(loop, T, w)
    for i, wi in enumerate(w):
        np.testing.assert_allclose(Z[i], z_by_hand(loop, T, wi), rtol=1e-9, atol=1e-12)


def test_llewellyn_in_hybrid_form_is_llewellyn_in_impedance_form():
    """The criterion is a property of the two-port, not of how it is written: Rollett's eta
    is the same on H and on Z, and where it is >= 1 with Re z22 > 0, Re h11 and Re z11 have
    the same sign - the verdict on Z, which evaluate() uses, is the verdict on H."""
    checked = 0
    for name, T in (("paper-experiment", 0.003), ("paper-experiment", 0.008),
                    ("paper-simulation", 0.006), ("paper-simulation", 0.0005)):
        loop, _ = loop_of(name)
        w = np.geomspace(1e-2, math.pi / T, 400)
        Z = tp.impedance(loop, T, w)
        H = tp.hybrid(Z)
        np.testing.assert_allclose(tp.rollett(H), tp.rollett(Z), rtol=1e-7)
        ok = (tp.rollett(Z) >= 1 + 1e-6) & (Z[:, 1, 1].real > 0)
        assert (np.sign(H[ok, 0, 0].real) == np.sign(Z[ok, 0, 0].real)).all(), (name, T)
        checked += int(ok.sum())
    assert checked > 100   # not a vacuous comparison


def test_the_presets_verdicts_and_limits():
    """The experimental rig (no delay, filtered velocity) is absolutely stable at its period
    and up to about its exact T_max; the simulation preset (delays of a sample, Kv = 10)
    is not at any period."""
    loop, T = loop_of("paper-experiment")
    ev = tp.evaluate(loop, T)
    assert ev.holds
    t_abs = tp.absolute_limit(loop, T)
    assert 0.0058 < t_abs < 0.0064, t_abs
    assert not tp.evaluate(loop, 1.02 * t_abs).holds
    loop, T = loop_of("paper-simulation")
    ev = tp.evaluate(loop, T)
    assert not ev.holds and ev.margin < -0.1
    assert tp.absolute_limit(loop, T) is None


def test_a_narrow_failure_between_grid_points_is_found():
    """The verdict on evaluate()'s refined grid equals the verdict on a grid twenty times as
    fine, on both sides of the rig's next-sample limit.  (Its failure there is wide, five
    decades up from w -> 0; the next test isolates a dip narrower than the grid.)"""
    loop, T = loop_of("hil/rig-ecat.yaml")
    for T in (0.00200, 0.00207, 0.00208, 0.0021):
        coarse = tp.evaluate(loop, T)
        w = np.concatenate([np.geomspace(1e-3, math.pi / T, 40_000),
                            np.linspace(1, math.pi / T, 40_000)])
        fine = float(np.min(tp._margins(loop, T, tp.impedance(loop, T, w))))
        assert coarse.holds == (fine >= 0.0), (T, coarse, fine)


def test_a_dip_narrower_than_the_grid_is_found_by_the_refinement(monkeypatch):
    """A synthetic two-port whose master port is passive except in a band a tenth of the
    coarse grid's spacing, between two grid points: the coarse grid sees only a local
    minimum, and the refinement around it must find the failure.  Without the refinement
    (REFINE = 1 evaluates the grid point alone) it is missed - so this can fail."""
    loop, T = loop_of("paper-experiment")
    grid = 200
    w = tp._grid(T, grid)
    i = int(np.searchsorted(w, 0.3 * math.pi / T))
    w0 = 0.5 * (w[i] + w[i + 1])                     # halfway between two grid points
    delta = 0.02 * (w[i + 1] - w[i])                 # negative only within ~0.7 delta of w0

    def synthetic(lp, T_, ww):
        ww = np.asarray(ww, dtype=float)
        Z = np.zeros((len(ww), 2, 2), dtype=complex)
        Z[:, 0, 0] = 1.0 - 1.5 / (1.0 + ((ww - w0) / delta) ** 2)
        Z[:, 1, 1] = 1.0
        return Z

    monkeypatch.setattr(tp, "immittance", synthetic)
    assert (tp._margins(loop, T, synthetic(loop, T, w)) >= 0).all()   # the grid alone: fine
    ev = tp.evaluate(loop, T, grid=grid)
    assert not ev.holds and abs(ev.frequency - w0) < delta, (ev, w0)
    monkeypatch.setattr(tp, "REFINE", 1)
    assert tp.evaluate(loop, T, grid=grid).holds


# ---- the claim against the exact loop ---------------------------------------------------------

terminations = st.builds(
    tp.Termination,
    op_m=st.sampled_from([0.0]) | st.floats(1e-6, 10.0),
    op_k=st.sampled_from([0.0]) | st.floats(1e-3, 1e7),
    op_b=st.sampled_from([0.0]) | st.floats(1e-4, 1e3),
    env_m=st.sampled_from([0.0]) | st.floats(1e-6, 10.0),
    env_k=st.sampled_from([0.0]) | st.floats(1e-3, 1e7),
    env_b=st.sampled_from([0.0]) | st.floats(1e-4, 1e3),
)


@pytest.mark.slow
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(term=terminations, which=st.sampled_from([0, 1, 2]),
       fraction=st.floats(0.2, 0.98))
def test_where_it_is_absolutely_stable_no_passive_termination_destabilises_it(term, which,
                                                                            fraction):
    name = ("paper-experiment", "hil/rig-ecat.yaml", "paper-experiment")[which]
    sets = [[], [], ["controller.kd=0.01", "controller.pe=0.005"]][which]
    loop, T0 = loop_of(name, *sets)
    t_abs = ABS_LIMITS.setdefault((name, tuple(sets)), tp.absolute_limit(loop, T0))
    T = fraction * t_abs
    assert tp.evaluate(loop, T).holds
    rho = tp.rho_with(loop, T, term)
    assert is_stable(rho) or rho <= 1.0 + 1e-9, (T, term, rho)


ABS_LIMITS: dict = {}


@pytest.mark.slow
@pytest.mark.parametrize("name,sets,factor", [
    ("paper-experiment", [], 1.3),
    ("paper-simulation", [], 1.0),
    ("hil/rig-ecat.yaml", [], 1.2),
])
def test_where_it_fails_a_passive_termination_destabilises_the_exact_loop(name, sets, factor):
    """paper-simulation is the real case: stable with its own terminations, unstable with the
    one found.  The rig's two cases lie past its exact T_max, where the configured mode is
    unstable already; between T_max_absolute and the exact T_max the search finds nothing
    (docs/stability.md says so)."""
    loop, T0 = loop_of(name, *sets)
    t_abs = tp.absolute_limit(loop, T0)
    T = factor * (t_abs if t_abs is not None else T0)
    assert not tp.evaluate(loop, T).holds
    found = tp.counterexample(loop, T)
    assert found is not None, (name, T)
    term, rho = found
    for v in dataclasses.astuple(term):
        assert v >= 0.0
    # the exact closed loop with that termination, built again: unstable
    again = spectral_radius(term.apply(loop), T, "held-contact")
    assert again == rho and again > 1.0 + 1e-6


def test_analyze_says_it_with_its_counterexample():
    """`bilateral analyze` reports the criterion, its limit and the counterexample, and the
    counterexample it prints is one: the exact loop with it, rebuilt here, is unstable."""
    import json

    from cli_runner import run_cli

    r = run_cli("analyze", "paper-simulation", "--no-validate", "--json")
    a = json.loads(r.stdout)["absolute"]
    assert a["covered"] and not a["holds"] and a["T_max_absolute"] is None
    ce = a["counterexample"]
    assert ce is not None and ce["spectral_radius"] > 1
    loop, T = loop_of("paper-simulation")
    assert tp.rho_with(loop, T, tp.Termination(**ce["termination"])) == ce["spectral_radius"]
    text = run_cli("analyze", "paper-simulation", "--no-validate").stdout
    assert "absolute stability" in text and "NO at 6 ms" in text and "makes it unstable" in text
    text = run_cli("analyze", "paper-experiment", "--no-validate").stdout
    assert "YES at 3 ms" in text and "T_max_absolute = 6.11" in text


# ---- transparency ------------------------------------------------------------------------------


@pytest.mark.parametrize("name,sets", [
    ("paper-experiment", []),
    ("paper-simulation", []),
    ("paper-simulation", ["controller.velocity=filtered", "controller.filter_cutoff=20",
                          "controller.actuation=next_sample", "controller.delay.forward=2"]),
])
def test_transmitted_impedance_by_the_hybrid_matrix_is_the_closed_loops(name, sets):
    """The paper's composition Z_t = (h11 + dh Z_L)/(1 + h22 Z_L) through the two-port (plus
    the master robot) against the closed loop with the operator's force as its input: two
    constructions, and the hybrid matrix's port conventions with them."""
    from bilateral.analysis import transparency as tr

    loop, T = loop_of(name, *sets)
    w = np.geomspace(0.1, 0.95 * math.pi / T, 50)
    for contact in (False, True):
        np.testing.assert_allclose(tr.transmitted_hybrid(loop, T, w, contact),
                                   tr.transmitted(loop, T, w, contact), rtol=1e-9)


def test_without_coupling_the_operator_feels_the_master_robot_alone():
    """Kp = Kv = Kd = Pe = 0: Z_t is the master's own m jw + b, which the sampled model gives
    at frequencies well below the sampling rate (the ZOH's half-period delay aside)."""
    from bilateral.analysis import transparency as tr

    loop, T = loop_of("paper-experiment", "controller.kp=0", "controller.kd=0")
    w = np.array([0.1, 1.0, 10.0])
    got = tr.transmitted(loop, T, w, contact=True)
    want = loop.m_m * 1j * w + loop.b_m
    np.testing.assert_allclose(np.abs(got), np.abs(want), rtol=2e-2)


def test_analyze_transparency_reports_and_plots(tmp_path):
    import json

    from cli_runner import run_cli

    r = run_cli("analyze", "paper-experiment", "--no-validate", "--no-absolute",
                "--transparency", "--plot", tmp_path / "t.png", "--json")
    t = json.loads(r.stdout)["transparency"]
    assert (tmp_path / "t.png").stat().st_size > 10_000
    wall = t["wall"]
    assert wall is not None and len(wall["ratio_db"]) == len(t["frequency_hz"])
    # the operator feels the wall in series with the coupling spring Kp at low frequency
    loop, _ = loop_of("paper-experiment")
    series = loop.kp / (loop.kp + loop.wall_k)
    assert wall["low_frequency_ratio_db"] == pytest.approx(20 * math.log10(series), abs=0.5)


def estimate_against_analysis(lines, name):
    """inspect's Z_t lines against the analysis's against the wall, both for the held force
    and interval-average velocity once divided by sinc^2(wT/2) (the pairing of instantaneous
    samples the trace has): (f, relative magnitude error, phase error in degrees)."""
    from bilateral.analysis import transparency as tr

    f = np.array([ln["f_hz"] for ln in lines])
    est = np.array([ln["z_mag"] * np.exp(1j * np.radians(ln["z_phase_deg"])) for ln in lines])
    loop, T = loop_of(name)
    w = 2 * np.pi * f
    want = tr.transmitted(loop, T, w, contact=True) * np.sinc(w * T / (2 * np.pi)) ** 2
    return (f, np.abs(np.abs(est) / np.abs(want) - 1),
            np.abs(np.degrees(np.angle(est / want))))


@pytest.mark.slow
def test_the_trace_estimate_of_z_t_is_the_analysis(tmp_path):
    """A multisine pushing the rig's master into the wall, simulated with everything the
    analysis leaves out (quantisation, the sensors, the hand's own spring and damper), and
    inspect's estimate from the trace against transparency.transmitted.  The two pair their
    variables differently: the analysis a force held over the period with the velocity's
    interval average, the trace the force and velocity sampled at the same instant, whose
    ratio for the same motion is sinc^2(wT/2) of the former (the ZOH's and the interval
    average's amplitude responses).  With that factor: within 5 % in magnitude (3.7 % at the
    resonance's dip, 1.3 Hz, where |Z_t| is smallest) and 2 degrees in phase at every line
    from 0.33 to 40 Hz."""
    import json

    from cli_runner import run_cli


    force = ("operator.force={type: multisine, start: 1, end: 31, f_lo: 0.3, f_hi: 40, "
             "spacing: 0.3333333333, rms: 0.3, offset: 3.0}")
    run_cli("simulate", "paper-experiment", "--set", force, "--set", "duration=32", "--out",
            tmp_path / "ms.mcap", "-q")
    r = run_cli("inspect", tmp_path / "ms.mcap", "--json")
    joint = json.loads(r.stdout)["transparency"]["impedance"]["joints"][0]
    assert joint["contact_fraction"] == 1.0 and joint["lines_ok"] == 120
    f, mag, phase = estimate_against_analysis(joint["lines"], "paper-experiment")
    assert mag.max() < 0.05, (f[mag.argmax()], mag.max())
    assert phase.max() < 2.0, (f[phase.argmax()], phase.max())


@pytest.mark.realtime
def test_a_run_says_whether_it_is_absolutely_stable_before_it_starts(tmp_path):
    from cli_runner import run_cli

    for name, word in (("paper-experiment", "YES"), ("paper-simulation", "NO")):
        r = run_cli("run", name, "--duration", "0.2", "--out", tmp_path / f"{name}.mcap",
                    "--set", "rt.lock_memory=false")
        line = [ln for ln in r.stderr.splitlines() if "absolute stability:" in ln]
        assert len(line) == 1 and f"absolute stability: {word}," in line[0], r.stderr
        loop, T = loop_of(name)
        assert tp.evaluate(loop, T).holds == (word == "YES")


@pytest.mark.slow
def test_the_four_channel_transparency_is_the_traces_too(tmp_path):
    """Lawrence's four channels, where the operator's force also enters through the master's
    sensor (closed_loop's operator_input column carries it there too): the analysis against
    inspect's estimate from a simulated multisine into the wall, at every line whose segments
    agree among themselves (spread < 5 %: quantisation recirculating through the force
    channels makes a few lines near 2 Hz uncertain), within 3 % and 3 degrees after the same
    sinc^2(wT/2) as eq. 18's comparison.  Sensor noise is off: the analysis has none.  At low
    frequency the operator feels the wall itself (0 dB), as the four channels promise."""
    import json

    from cli_runner import run_cli

    from bilateral.analysis import transparency as tr

    name = "paper-experiment-four-channel"
    force = ("operator.force={type: multisine, start: 1, end: 31, f_lo: 0.3, f_hi: 40, "
             "spacing: 0.3333333333, rms: 0.3, offset: 3.0}")
    run_cli("simulate", name, "--set", force, "--set", "duration=32", "--set",
            "sensors.force.noise_std=0", "--out", tmp_path / "ms.mcap", "-q")
    joint = json.loads(run_cli("inspect", tmp_path / "ms.mcap", "--json").stdout)[
        "transparency"]["impedance"]["joints"][0]
    assert joint["contact_fraction"] == 1.0
    lines = [ln for ln in joint["lines"] if ln["spread"] < 0.05]
    assert len(lines) >= 100
    f, mag, phase = estimate_against_analysis(lines, name)
    assert mag.max() < 0.03, (f[mag.argmax()], mag.max())
    assert phase.max() < 3.0, (f[phase.argmax()], phase.max())
    report = tr.report(config.load(name))
    assert abs(report["wall"]["low_frequency_ratio_db"]) < 0.5


def test_frequency_responses_in_batches_are_the_one_at_a_time_solve(monkeypatch):
    """The resolvent is solved in batches of frequencies so memory stays bounded at the
    largest delays (n ~ 110 states): batches of one frequency give, bit for bit, what the
    default batches give, and both equal numpy's solve one frequency at a time."""
    from bilateral.analysis import linear_loop

    loop, T = loop_of("paper-experiment", "controller.delay.forward=16",
                      "controller.delay.backward=16")
    w = np.geomspace(0.1, math.pi / T, 37)
    whole = tp.impedance(loop, T, w)
    monkeypatch.setattr(linear_loop, "RESOLVENT_BATCH_ENTRIES", 1)
    np.testing.assert_array_equal(tp.impedance(loop, T, w), whole)
    A, B, C = linear_loop.controller_ports(loop, T)
    for i, wi in enumerate(w[::9]):
        z = np.exp(1j * wi * T)
        one = -C @ np.linalg.solve(z * np.eye(len(A)) - A, B) + np.diag([loop.b_m, loop.b_s])
        np.testing.assert_allclose(whole[9 * i], one, rtol=1e-10, atol=1e-12)
