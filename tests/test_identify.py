"""`bilateral identify` (issue 17): the excitation reaches the drive as planned, the fit
recovers known motors and its intervals mean what they say, the run is refused or stopped
safely at the limits, and the outputs (JSON, plot, --write-config, the T_max line) are right.

The truths are independent of the fit: the plant the simulation runs (the config's exact ZOH
model), scipy's own state-space discretisation, and a continuous simulation with Coulomb
friction by scipy's ODE solver.
"""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
from cli_runner import one_line, run_cli
from scipy.integrate import solve_ivp
from scipy.signal import cont2discrete, dlsim

from bilateral import config, record, sim
from bilateral.analysis.limits import limits
from bilateral.identify import excitation, fit, plan
from bilateral.identify.fit import NotIdentifiable

PAPER = (19.34, 1.217)
QUANTUM = 2 * math.pi / 4096


def ident_cfg(*extra, gain=PAPER[0], tau=PAPER[1], seed=1, side="master", period=0.001,
              duration=10.0):
    return config.load("paper-experiment", [
        f"identify.side={side}", f"duration={duration}", f"period={period}",
        f"plant.{side}.gain={gain}", f"plant.{side}.time_constant={tau}",
        f"identify.excitation.seed={seed}", f"seed={seed}",
        # a start between counts, different each seed: the quantisation error differs too
        f"plant.{side}.q0={0.37 * QUANTUM * seed}", *extra])


def col(rows, name, side="master"):
    return rows[:, record.index(name, side, 0, 1)]


def fit_run(cfg, side="master", **kw):
    rows = sim.run(cfg)
    assert rows[:, record.index("fault")].max() == 0
    return fit.fit(col(rows, "applied", side), col(rows, "q_meas", side), cfg.period,
                   quantum=QUANTUM, **kw), rows


# ---- the excitation and the loop ---------------------------------------------------------------

@pytest.mark.parametrize("kind", ["prbs", "chirp"])
@pytest.mark.parametrize("side", ["master", "slave"])
def test_the_driven_drive_gets_excitation_plus_centring_and_the_other_zero(kind, side):
    cfg = ident_cfg(f"identify.excitation.type={kind}", "identify.centring=0.05",
                    "environment.wall=null", side=side,
                    duration=6.0)
    rows = sim.run(cfg)
    e = excitation.samples(cfg.identify.excitation, cfg.period, cfg.n_periods, cfg.seed)
    q = col(rows, "q_meas", side)
    np.testing.assert_allclose(col(rows, "tau", side), e - 0.05 * (q - q[0]), rtol=0,
                               atol=1e-12)
    other = "slave" if side == "master" else "master"
    assert not col(rows, "command", other).any() and not col(rows, "applied", other).any()
    # nothing but the drive moves the driven side: no hand on the master, no force at all
    assert not col(rows, "f_ext", side).any()


def test_the_twin_runs_an_identification_bit_for_bit():
    for extra in ((), ("identify.excitation.type=chirp", "controller.actuation=next_sample"),
                  ("joints=2", "identify.side=slave", "identify.joint=1")):
        cfg = ident_cfg("identify.excitation.f_lo=1", *extra, duration=2.0)
        rows = sim.run(cfg, "c")
        np.testing.assert_array_equal(rows, sim.run(cfg, "python"))
        ident = cfg.identify
        driven = rows[:, record.index("applied", ident.side, ident.joint, cfg.joints)]
        assert np.ptp(driven) > 0
        for side in record.SIDES:
            for j in range(cfg.joints):
                if (side, j) != (ident.side, ident.joint):
                    assert not rows[:, record.index("applied", side, j, cfg.joints)].any()


def test_prbs_is_flat_over_its_band_and_its_lines_are_as_fine_as_f_lo():
    cfg = ident_cfg("identify.excitation.f_lo=0.5", "identify.excitation.f_hi=50",
                    duration=60.0)
    ex = cfg.identify.excitation
    hold, bits = excitation.prbs_layout(ex, cfg.period)
    assert 1.0 / ((2 ** bits - 1) * hold * cfg.period) <= ex.f_lo
    u = excitation.samples(ex, cfg.period, cfg.n_periods, 7)
    assert set(np.unique(u)) == {-ex.amplitude, ex.amplitude}
    # one whole period of the sequence: a line at every DFT bin, of equal power but for the
    # hold's sinc^2 (2.4 dB down at f_hi = clock / 2.5)
    one = u[:(2 ** bits - 1) * hold]
    p = np.abs(np.fft.rfft(one)) ** 2
    f = np.fft.rfftfreq(one.size, cfg.period)
    band = p[(f >= ex.f_lo) & (f <= ex.f_hi)]
    assert 10 * np.log10(band.max() / band.min()) < 2.6


# ---- the fit ---------------------------------------------------------------------------------

def test_the_model_matches_scipys_own_discretisation():
    K, tau, T = 3.0, 0.2, 0.002
    sysd = cont2discrete((np.array([[0, 1], [0, -1 / tau]]), np.array([[0], [K / tau]]),
                          np.array([[1, 0]]), np.array([[0]])), T, method="zoh")
    u = np.random.default_rng(3).normal(size=3000)
    _, y, _ = dlsim(sysd[:4] + (T,), u, x0=[0.4, -1.5])
    np.testing.assert_allclose(fit.simulate(K, tau, T, u, 0.4, -1.5), y[:, 0], atol=1e-9)


@pytest.mark.parametrize("K,tau,T", [(3.0, 0.2, 0.002), (19.34, 10.0, 0.001),
                                      (0.5, 1e4, 0.001)])
def test_the_model_matches_scipy_where_the_time_constant_dwarfs_the_period(K, tau, T):
    # T/tau of 1e-4 and 1e-7 take coefficients()' series branch, 0.01 the direct one
    sysd = cont2discrete((np.array([[0, 1], [0, -1 / tau]]), np.array([[0], [K / tau]]),
                          np.array([[1, 0]]), np.array([[0]])), T, method="zoh")
    u = np.random.default_rng(5).normal(size=2000)
    _, y, _ = dlsim(sysd[:4] + (T,), u, x0=[0.1, 0.7])
    got = fit.simulate(K, tau, T, u, 0.1, 0.7)
    np.testing.assert_allclose(got, y[:, 0], rtol=1e-9, atol=1e-12)


def test_a_late_period_starts_a_stretch_of_its_own():
    # the model's own motion, except that twice the drive held its command for 20 periods
    # where the record shows one (a host pause in real time); scipy carries the state over
    K, tau, T = 19.34, 1.217, 0.001
    cfg = ident_cfg()
    u = excitation.samples(cfg.identify.excitation, T, 10_000, 1)
    a = np.array([[0, 1], [0, -1 / tau]])
    b = np.array([[0], [K / tau]])
    c, d = np.array([[1, 0]]), np.array([[0]])
    one = cont2discrete((a, b, c, d), T, method="zoh")
    pause = cont2discrete((a, b, c, d), 20 * T, method="zoh")
    x = np.zeros(2)
    y = np.empty(u.size)
    for k in range(u.size):
        y[k] = x[0]
        step = pause if k in (3000, 7000) else one
        x = step[0] @ x + step[1][:, 0] * u[k]
    y = np.round(y / QUANTUM) * QUANTUM
    f = fit.fit(u, y, T, quantum=QUANTUM, breaks=[3001, 7001])
    assert f.segments == 3
    assert f.gain == pytest.approx(K, rel=1e-3) and f.time_constant == pytest.approx(tau, rel=1e-3)
    # without the breaks the pauses' motion is the model's to explain: it cannot
    try:
        blind = fit.fit(u, y, T, quantum=QUANTUM)
    except NotIdentifiable:
        return
    assert abs(blind.gain / K - 1) > 10 * abs(f.gain / K - 1)


def test_correlated_residuals_widen_the_covariance_window():
    rng = np.random.default_rng(2)
    white = rng.normal(size=20_000)
    red = np.empty_like(white)
    red[0] = white[0]
    for i in range(1, red.size):
        red[i] = 0.995 * red[i - 1] + white[i]
    assert fit.hac_lags(white) <= 30
    assert fit.hac_lags(red) > 200


def test_a_position_the_command_does_not_explain_is_refused():
    rng = np.random.default_rng(4)
    u = np.sign(rng.normal(size=5000))
    y = np.round(np.cumsum(rng.normal(size=5000)) * 0.01 / QUANTUM) * QUANTUM
    with pytest.raises(NotIdentifiable, match=r"too little excitation|did not converge"):
        fit.fit(u, y, 0.001, quantum=QUANTUM)


def test_recovers_the_paper_motor_on_both_sides():
    for side in ("master", "slave"):
        f, _ = fit_run(ident_cfg(side=side, seed=5), side)
        assert f.gain == pytest.approx(PAPER[0], rel=1e-3)
        assert f.time_constant == pytest.approx(PAPER[1], rel=1e-3)
        assert f.ci["gain"][0] <= PAPER[0] <= f.ci["gain"][1]
        # the residual is the encoder's quantisation and nothing else: 1/sqrt(12) count
        assert f.residual_rms / QUANTUM == pytest.approx(1 / math.sqrt(12), rel=0.05)


# masses 1e-3..10 and time constants 0.01..10 s; amplitudes that keep the motor under the
# paper's velocity limit (K A <= 60 rad/s) and within its +-5 V
RANGE = [(1e-3, 0.01), (1e-3, 10.0), (0.0629, 1.217), (0.1, 0.1), (1.0, 1.0), (10.0, 10.0)]


@pytest.mark.parametrize("mass,tau", RANGE)
def test_recovers_motors_over_the_range(mass, tau):
    K = tau / mass
    amp = min(4.0, 60.0 / K)
    f, _ = fit_run(ident_cfg(f"identify.excitation.amplitude={amp}", gain=K, tau=tau, seed=2))
    # the tolerance docs/identify.md states for this range (its table has the measured errors)
    assert f.gain == pytest.approx(K, rel=0.03)
    assert f.time_constant == pytest.approx(tau, rel=0.03)
    assert f.mass == pytest.approx(mass, rel=0.05)


def test_a_saturated_drive_is_fitted_on_what_it_applied():
    # 4.8 V of PRBS plus a stiff centring loop: the command often passes the +-5 V the drive
    # applies; the fit reads the applied voltage, so the clipping costs it nothing
    cfg = ident_cfg("identify.excitation.amplitude=4.8", "identify.centring=2.0", seed=3)
    f, rows = fit_run(cfg)
    tau = col(rows, "tau")
    assert (np.abs(tau) > 5.0).mean() > 0.05
    assert np.abs(col(rows, "applied")).max() == pytest.approx(5.0)
    assert f.gain == pytest.approx(PAPER[0], rel=1e-3)
    assert f.time_constant == pytest.approx(PAPER[1], rel=1e-3)


def test_a_motor_the_encoder_cannot_see_move_is_refused_not_fitted():
    # m = 10, tau = 0.01 s: b = 1000 V s/rad, 4 mrad/s at 4 V, under a count a second
    cfg = ident_cfg("identify.excitation.amplitude=4", gain=1e-3, tau=0.01)
    rows = sim.run(cfg)
    with pytest.raises(NotIdentifiable, match="counts over the run"):
        fit.fit(col(rows, "applied"), col(rows, "q_meas"), cfg.period, quantum=QUANTUM)
    # a 2^24-count encoder does see it, and then the fit recovers it
    fine = ident_cfg("identify.excitation.amplitude=4", "sensors.encoder.counts_per_rev=16777216",
                     "sensors.encoder.register_bits=32", gain=1e-3, tau=0.01)
    rows = sim.run(fine)
    f = fit.fit(col(rows, "applied"), col(rows, "q_meas"), fine.period,
                quantum=2 * math.pi / 16777216)
    assert f.gain == pytest.approx(1e-3, rel=0.03) and f.time_constant == pytest.approx(
        0.01, rel=0.05)


def test_intervals_cover_the_truth_at_their_nominal_rate():
    n = 40
    hits = {0.95: [0, 0], 0.5: [0, 0]}
    for seed in range(1, n + 1):
        cfg = ident_cfg(seed=seed)
        rows = sim.run(cfg)
        for level, h in hits.items():
            f = fit.fit(col(rows, "applied"), col(rows, "q_meas"), cfg.period,
                        quantum=QUANTUM, confidence=level)
            h[0] += f.ci["gain"][0] <= PAPER[0] <= f.ci["gain"][1]
            h[1] += f.ci["time_constant"][0] <= PAPER[1] <= f.ci["time_constant"][1]
    # Bin(40, 0.95) <= 33 and Bin(40, 0.5) outside 10..30 each have odds below 1%: too
    # narrow fails the first, too wide the second
    assert all(k >= 34 for k in hits[0.95]), hits
    assert all(10 <= k <= 30 for k in hits[0.5]), hits


def test_delay_is_found_in_whole_samples():
    # next-sample actuation: the drive applies the command a period late, so against the
    # command column the motor lags one sample (against the applied column, none)
    cfg = ident_cfg("controller.actuation=next_sample")
    rows = sim.run(cfg)
    f = fit.fit(col(rows, "command"), col(rows, "q_meas"), cfg.period, quantum=QUANTUM,
                delay=5)
    assert f.delay == 1 and f.gain == pytest.approx(PAPER[0], rel=1e-3)
    f = fit.fit(col(rows, "applied"), col(rows, "q_meas"), cfg.period, quantum=QUANTUM,
                delay=5)
    assert f.delay == 0


def test_coulomb_friction_against_an_ode_solution():
    K, tau, fc, T = 10.0, 0.5, 0.3, 0.002
    m, b = tau / K, 1 / K
    cfg = ident_cfg(gain=K, tau=tau, period=T, duration=8.0)
    u = excitation.samples(cfg.identify.excitation, T, cfg.n_periods, 4) * 3.0
    n = u.size

    def rhs(t, x):
        k = min(int(t / T), n - 1)
        # a smooth sign (0.5 mrad/s wide): the solver's, not the fit's, construction
        return [x[1], (u[k] - b * x[1] - fc * math.tanh(x[1] / 5e-4)) / m]

    sol = solve_ivp(rhs, (0, n * T), [0.0, 0.0], t_eval=np.arange(n) * T, max_step=T / 4,
                    rtol=1e-8, atol=1e-10)
    y = np.round(sol.y[0] / QUANTUM) * QUANTUM
    f = fit.fit(u, y, T, quantum=QUANTUM, friction=True)
    # stick-slip the sign-of-measured-velocity model does not capture biases it a few percent
    # (docs/identify.md)
    assert f.friction == pytest.approx(fc, rel=0.05)
    assert f.gain == pytest.approx(K, rel=0.05) and f.time_constant == pytest.approx(tau, rel=0.05)
    # without the friction term the fit is visibly worse
    plain = fit.fit(u, y, T, quantum=QUANTUM)
    assert plain.residual_rms > 3 * f.residual_rms


def test_a_constant_command_is_refused_with_the_reason():
    with pytest.raises(NotIdentifiable, match="constant"):
        fit.fit(np.full(1000, 0.5), np.linspace(0, 1, 1000), 0.001, quantum=QUANTUM)


# ---- the command line ------------------------------------------------------------------------

def test_cli_identifies_the_paper_rig_and_says_what_t_max_becomes(tmp_path):
    p = run_cli("identify", "paper-experiment", "--side", "slave", "--json",
                "--out", tmp_path / "id.mcap", "--plot", tmp_path / "id.png", cwd=tmp_path,
                check_rc=0)
    doc = json.loads(p.stdout)
    assert doc["side"] == "slave"
    assert doc["plant"]["gain"] == pytest.approx(19.34, rel=2e-3)
    assert doc["plant"]["time_constant"] == pytest.approx(1.217, rel=2e-3)
    assert (tmp_path / "id.png").stat().st_size > 10_000
    # T_max of the coupled loop, computed here from a config that states the fitted plant
    cfg = config.load("paper-experiment", [f"plant.slave.gain={doc['gain']!r}",
                                           f"plant.slave.time_constant={doc['time_constant']!r}"])
    expect = min(lim.T_max for lim in limits(cfg).values())
    assert doc["gate"]["t_max_identified"] == pytest.approx(expect, rel=1e-9)
    assert doc["gate"]["stable_at_period"] is True
    # and the trace fits again to the same numbers
    again = json.loads(run_cli("identify", tmp_path / "id.mcap", "--json", check_rc=0).stdout)
    assert again["gain"] == doc["gain"] and again["side"] == "slave"


def test_an_amplitude_the_limits_trip_at_once_is_refused_before_anything_runs(tmp_path):
    p = run_cli("identify", "paper-experiment", "--set", "limits.command=0.8", cwd=tmp_path,
                check_rc=2, check_one_line=True)
    assert "limits.command" in p.stderr and "first period" in p.stderr
    p = run_cli("identify", "paper-experiment", "--amplitude", "4", "--centring", "0",
                "--set", "limits.position=3", cwd=tmp_path, check_rc=3, check_one_line=True)
    assert "predicts |position|" in p.stderr
    assert not list(tmp_path.iterdir())     # no trace, no staging file


def test_a_run_that_hits_a_limit_stops_at_zero_command_and_says_why(tmp_path):
    # the noisy difference velocity is over the limit before the true one: the prediction
    # (noise-free) passes, the loop's own check stops the run
    p = run_cli("identify", "paper-experiment", "--set", "period=0.001", "--set",
                "controller.velocity=difference", "--set", "controller.filter_cutoff=null",
                "--set", "limits.velocity=4.5", "--out", tmp_path / "lim.mcap", "-q",
                cwd=tmp_path, check_rc=1)
    assert "stopped safely" in p.stderr and "velocity limit" in p.stderr
    rows = sim.run(config.load("paper-experiment", [
        "identify.side=master", "duration=10", "period=0.001", "controller.velocity=difference",
        "controller.filter_cutoff=null", "limits.velocity=4.5"]))
    k = int(np.flatnonzero(rows[:, record.index("fault")])[0])
    assert f"k {k})" in p.stderr
    for side in record.SIDES:
        assert not col(rows, "command", side)[k:].any()
    # the trace fits, up to the fault
    doc = json.loads(run_cli("identify", tmp_path / "lim.mcap", "--json", check_rc=0).stdout)
    assert doc["samples"] == k and "velocity limit" in doc["stopped"]
    assert doc["gain"] == pytest.approx(PAPER[0], rel=1e-3)


def test_a_trace_without_excitation_is_refused(tmp_path):
    run_cli("simulate", "paper-experiment", "--set", "operator.force.points=[[0.0, 0.0]]",
            "--out",
            tmp_path / "still.mcap", cwd=tmp_path, check_rc=0)
    p = run_cli("identify", tmp_path / "still.mcap", check_rc=2, check_one_line=True)
    assert "constant" in p.stderr


PRESET = config.loading._presets() / "paper-experiment.yaml"


def test_write_config_changes_only_the_plant_values(tmp_path):
    rig = tmp_path / "rig.yaml"
    text = PRESET.read_text().replace("master: {gain: 19.34, time_constant: 1.217}",
                                      "master: {gain: 12.0, time_constant: 0.5}  # a guess")
    rig.write_text(text)
    trace = tmp_path / "id.mcap"
    run_cli("identify", "paper-experiment", "--out", trace, cwd=tmp_path, check_rc=0)
    p = run_cli("identify", trace, "--write-config", rig, "--json", check_rc=0)
    doc = json.loads(p.stdout)
    new = rig.read_text()
    old_lines, new_lines = text.splitlines(), new.splitlines()
    changed = [(a, b) for a, b in zip(old_lines, new_lines, strict=True) if a != b]
    assert len(changed) == 1 and "# a guess" in changed[0][1], changed
    got = config.load(str(rig)).plant.master
    assert got.gain == pytest.approx(doc["gain"], rel=1e-5)
    assert got.time_constant == pytest.approx(doc["time_constant"], rel=1e-5)


def test_write_config_in_mass_and_damping_terms_keeps_them(tmp_path):
    rig = tmp_path / "rig.yaml"
    text = PRESET.read_text().replace(
        "  slave: {gain: 19.34, time_constant: 1.217}",
        "  slave:\n    mass: 0.05      # kg m^2, from the datasheet\n"
        "    damping: 0.04   # a guess\n    q0: 0.0")
    rig.write_text(text)
    trace = tmp_path / "id.mcap"
    run_cli("identify", "paper-experiment", "--side", "slave", "--out", trace, cwd=tmp_path,
            check_rc=0)
    doc = json.loads(run_cli("identify", trace, "--write-config", rig, "--json",
                             check_rc=0).stdout)
    new = rig.read_text()
    assert "# kg m^2, from the datasheet" in new and "# a guess" in new
    assert sum(a != b for a, b in zip(text.splitlines(), new.splitlines(), strict=True)) == 2
    got = config.load(str(rig)).plant.slave
    assert got.gain is None      # still given as mass and damping
    assert got.mass == pytest.approx(doc["mass"], rel=1e-5)
    assert got.damping == pytest.approx(doc["damping"], rel=1e-5)


def test_write_config_that_cannot_be_done_leaves_the_file_as_it_was(tmp_path):
    rig = tmp_path / "rig.yaml"
    shutil.copy(PRESET, rig)
    text = rig.read_text().replace("plant:\n  master: {gain: 19.34, time_constant: 1.217}\n"
                                   "  slave: {gain: 19.34, time_constant: 1.217}",
                                   "plant:\n  master: &m {gain: 19.34, time_constant: 1.217}\n"
                                   "  slave: *m")
    assert text != rig.read_text()
    rig.write_text(text)
    trace = tmp_path / "id.mcap"
    run_cli("identify", "paper-experiment", "--out", trace, cwd=tmp_path, check_rc=0)
    p = run_cli("identify", trace, "--write-config", rig, check_rc=2)
    assert "aliases" in one_line(p.stderr)
    assert rig.read_text() == text
    assert sorted(x.name for x in tmp_path.iterdir()) == ["id.mcap", "rig.yaml"]


def test_write_config_keeps_crlf_and_refuses_what_is_not_utf8(tmp_path):
    rig = tmp_path / "rig.yaml"
    crlf = PRESET.read_bytes().replace(b"\n", b"\r\n")
    rig.write_bytes(crlf)
    trace = tmp_path / "id.mcap"
    run_cli("identify", "paper-experiment", "--out", trace, cwd=tmp_path, check_rc=0)
    run_cli("identify", trace, "--write-config", rig, check_rc=0)
    new = rig.read_bytes()
    assert new.count(b"\r\n") == crlf.count(b"\r\n") and b"\n" not in new.replace(b"\r\n", b"")
    latin = tmp_path / "latin.yaml"
    latin.write_bytes(PRESET.read_bytes().replace(b"# Section V", b"# Secci\xf3n V"))
    before = latin.read_bytes()
    p = run_cli("identify", trace, "--write-config", latin, check_rc=2, check_one_line=True)
    assert "UTF-8" in p.stderr and latin.read_bytes() == before


def test_run_and_simulate_refuse_an_identify_config(tmp_path):
    for cmd in ("simulate", "run"):
        p = run_cli(cmd, "paper-experiment", "--set", "identify.side=master", cwd=tmp_path,
                    check_rc=2, check_one_line=True)
        assert "bilateral identify" in p.stderr
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("args,expected", [
    (["--set", "joints=1", "--joint", "1"], "identify.joint"),
    (["--set", "period=0.001", "--band", "1", "450"], "0.4/period"),
    (["--plot", "f.jpg"], "PNG"),
    (["--set", "driver=can", "--set", "controller.actuation=next_sample", "--set",
      "limits.position=null"], "limits.position"),
    (["--band", "0.2", "600"], "Nyquist"),
    (["--band", "5", "1"], "identify.excitation.f_hi"),
    (["--set", "channel.timeout=0.1"], "channel and link"),
    (["--confidence", "1.5"], "confidence"),
])
def test_bad_identify_input_is_one_line_exit_2(tmp_path, args, expected):
    p = run_cli("identify", "paper-experiment", *args, cwd=tmp_path, check_rc=2,
                check_one_line=True)
    assert expected in p.stderr
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("actuation", ["immediate", "next_sample"])
def test_the_prediction_is_the_loop_on_a_fine_encoder(actuation):
    # the plan's closed loop (a state space by hand) against the loop itself, with an encoder
    # fine enough that its quantisation is out of the comparison
    cfg = ident_cfg(f"controller.actuation={actuation}", "identify.centring=0.3",
                    "sensors.encoder.counts_per_rev=16777216", "sensors.encoder.register_bits=32")
    pr = plan.predict(cfg)
    rows = sim.run(cfg)
    q = col(rows, "q")
    assert np.abs(q - q[0]).max() == pytest.approx(pr.peak_excursion, rel=1e-3)
    assert np.abs(col(rows, "v")).max() == pytest.approx(pr.peak_velocity, rel=1e-3)


def test_samples_end_at_a_gap_and_a_period_that_is_not_the_configs_is_refused():
    from bilateral.errors import BadInput
    from bilateral.identify import data

    cfg = ident_cfg()
    rows = sim.run(cfg)
    holed = np.delete(rows, 4000, axis=0)
    s = data.from_rows(holed, cfg, "master", 0)
    assert s.y.size == 4000 and "contiguous" in s.stopped
    with pytest.raises(BadInput, match="apart"):
        data.from_rows(rows, config.with_overrides(cfg, ["period=0.002",
                                                         "identify.excitation.f_hi=10"]),
                       "master", 0)


def test_a_fault_word_that_is_not_one_still_ends_the_samples():
    from bilateral.identify import data

    cfg = ident_cfg()
    rows = sim.run(cfg)
    rows[5000, record.index("fault")] = np.nan
    s = data.from_rows(rows, cfg, "master", 0)
    assert s.y.size == 5000 and "no fault word" in s.stopped


def test_a_long_trace_is_read_to_the_fits_bound(tmp_path, monkeypatch):
    from bilateral.identify import data

    trace = tmp_path / "id.mcap"
    run_cli("identify", "paper-experiment", "--out", trace, cwd=tmp_path, check_rc=0)
    monkeypatch.setattr(data, "MAX_FIT_PERIODS", 1000)
    s, cfg = data.from_trace(trace, None, None)
    assert s.y.size == 1000 and "1,000 periods" in s.truncated
    assert cfg.identify is not None and s.side == "master"


def test_an_identification_traces_verdict_is_inconclusive_not_unstable(tmp_path):
    trace = tmp_path / "id.mcap"
    run_cli("identify", "paper-experiment", "--out", trace, cwd=tmp_path, check_rc=0)
    doc = json.loads(run_cli("inspect", trace, "--json", check_rc=0).stdout)
    assert doc["verdict"]["verdict"] == "inconclusive"
    assert "identification run" in doc["verdict"]["reason"]
    assert doc["identification"] == {"side": "master", "joint": 0, "excitation": "prbs",
                                     "amplitude": 1.0, "f_lo": 0.2, "f_hi": 20.0}
    from importlib import resources

    import jsonschema
    schema = json.loads(resources.files("bilateral").joinpath(
        "schemas/inspect.schema.json").read_text())
    jsonschema.validate(doc, schema, cls=jsonschema.Draft202012Validator)
    # the text report says what was excited instead of tracking, force and impedance, which
    # mean nothing with one drive excited alone; an ordinary trace keeps them
    text = run_cli("inspect", trace, check_rc=0).stdout
    assert "identify  master joint 0 excited alone: prbs of 1 V over 0.2-20 Hz" in text
    assert not any(w in text for w in ("  tracking", "  force", "  impedance"))
    plain = tmp_path / "plain.mcap"
    run_cli("simulate", "paper-experiment", "--set", "duration=2", "--out", plain, "-q",
            cwd=tmp_path, check_rc=0)
    text = run_cli("inspect", plain, check_rc=0).stdout
    assert "  tracking" in text and "  force" in text and "  identify" not in text
    assert json.loads(run_cli("inspect", plain, "--json", check_rc=0).stdout)[
        "identification"] is None


def test_the_chosen_centring_keeps_the_excursion_in_the_room_it_aims_at():
    cfg = ident_cfg("limits.position=2")
    pr = plan.predict(cfg)
    assert pr.trip is None and pr.peak_excursion <= plan.ROOM_FRACTION * (2 - abs(
        cfg.plant.master.q0))
    rows = sim.run(cfg)
    q = col(rows, "q_meas")
    assert np.abs(q - q[0]).max() <= 1.2 * pr.peak_excursion + 10 * QUANTUM
