"""The sensor/actuator chain: encoder quantisation and wrap, saturation, the velocity
filter's corner, and the noise generator."""

import math

import numpy as np
import pytest
from conftest import make_config

from bilateral import _rt, model, record, reference, sim

RES = 2 * math.pi / 4096


def col(rows, f, side="master", j=0):
    return rows[:, record.index(f, side, j)]


def free_motor(*sets, **kw):
    """paper-experiment with the controller off and the operator's spring removed, so the
    master is driven only by the exogenous force table."""
    base = dict(controller__kp=0, controller__kd=0, operator__stiffness=0, operator__damping=0)
    base.update(kw)
    cfg = make_config("paper-experiment", **base)
    from bilateral import config
    return config.with_overrides(cfg, list(sets))


def test_quantisation_step(impl):
    cfg = free_motor("operator.force={type: ramp, start: 0.0, end: 3.0, amplitude: 0.004}")
    rows = sim.run(cfg, impl, n_periods=1000)
    q, qm = col(rows, "q"), col(rows, "q_meas")
    counts = qm / RES
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)  # whole counts only
    assert np.all(qm <= q + 1e-12) and np.all(q < qm + RES)          # floor of the true angle
    steps = np.diff(np.unique(np.round(counts)))
    assert len(steps) > 20 and np.all(steps == 1)                    # one count at a time


@pytest.mark.parametrize("bits", [12, 18])
def test_wrap_in_both_directions_at_full_speed(impl, bits):
    # +5 V then -5 V: the motor's top speed 5 * 19.34 = 96.7 rad/s, ~190 counts a period.
    table = "{type: table, points: [[0, 5.0], [6, 5.0], [6, -5.0], [14, -5.0]]}"
    cfg = free_motor(f"operator.force={table}", f"sensors.encoder.register_bits={bits}",
                     "duration=14")
    rows = sim.run(cfg, impl)
    q, qm, reg = col(rows, "q"), col(rows, "q_meas"), col(rows, "enc_reg")
    v = col(rows, "v")
    assert v.max() > 90 and v.min() < -90
    jumps = np.diff(reg)
    full = 2 ** bits
    wraps_up = int((jumps < -full / 2).sum())
    wraps_down = int((jumps > full / 2).sum())
    expected_turns = (q.max() - q[0]) / (full * RES)
    assert wraps_up >= int(expected_turns) >= 1
    assert wraps_down >= 1
    assert reg.min() >= 0 and reg.max() < full
    # the controller's position never jumps: it stays within one count of the truth
    assert np.all(np.abs(qm - q) < RES)
    assert np.abs(np.diff(qm)).max() < 0.35  # at most one period of top speed


def test_saturation(impl):
    cfg = make_config("paper-experiment", controller__kp=200)
    rows = sim.run(cfg, impl, n_periods=3000)
    for side in record.SIDES:
        tau, cmd = col(rows, "tau", side), col(rows, "command", side)
        app = col(rows, "applied", side)
        assert np.abs(tau).max() > 5.0            # the raw command does exceed the limit
        assert np.abs(cmd).max() == 5.0           # and the drive never sees more than 5 V
        np.testing.assert_array_equal(cmd, np.clip(tau, -5, 5))
        # immediate actuation, as the drive takes it: in whole uV
        np.testing.assert_array_equal(app, np.round(cmd * 1e6) / 1e6)
        assert np.abs(app - cmd).max() <= 0.5e-6


def test_applied_is_what_the_drive_applied(impl):
    # No saturation configured, but the drive takes int32 uV: it clamps at +-2147.483647 V.
    # The trace's `applied` must say so (it used to record the controller's 5000 V), and it
    # must be the input that really moved the plant: one exact ZOH step from the recorded
    # state with the recorded `applied` gives the next recorded state.
    from bilateral import config

    cfg = config.load("paper-experiment", [
        "controller.saturation=null", "controller.kp=10000", "plant.master.q0=0.5",
        "rt.engage_time=0", "limits.position=null", "limits.velocity=null",
        "limits.tracking_error=null", "operator.force={type: none}", "environment.wall=null",
        "sensors.encoder=null", "sensors.force=null"])
    rows = sim.run(cfg, impl, n_periods=2)
    limit = 2147483647 / 1e6
    for side, plant, kh, bh in (("master", cfg.plant.master, cfg.operator.stiffness,
                                 cfg.operator.damping), ("slave", cfg.plant.slave, 0.0, 0.0)):
        cmd, app = col(rows, "command", side), col(rows, "applied", side)
        assert abs(cmd[0]) == pytest.approx(5000.0)         # Kp x 0.5 rad, not saturated
        assert abs(app[0]) == limit and np.sign(app[0]) == np.sign(cmd[0])
        phi, gam = model.zoh(*model.side_matrices(plant.mass, plant.damping, kh, bh), cfg.period)
        x1 = phi @ [col(rows, "q", side)[0], col(rows, "v", side)[0]] + gam * app[0]
        np.testing.assert_allclose(x1, [col(rows, "q", side)[1], col(rows, "v", side)[1]],
                                   rtol=1e-12)


def test_next_sample_actuation_delays_the_command_by_one_period(impl):
    cfg = make_config("paper-experiment", controller__actuation="next_sample")
    rows = sim.run(cfg, impl, n_periods=2000)
    for side in record.SIDES:
        cmd, app = col(rows, "command", side), col(rows, "applied", side)
        assert app[0] == 0.0
        np.testing.assert_array_equal(app[1:], np.round(cmd[:-1] * 1e6) / 1e6)  # in uV


def _gain(run_filter, a, f, period, n=4000):
    t = np.arange(n) * period
    x = np.sin(2 * np.pi * f * t)
    y = run_filter(a, x)
    tail = slice(n // 2, n)  # past the transient (a^2000 is nothing)
    return np.sqrt(2 * np.mean(y[tail] ** 2))


def _c_filter(a, x):
    y = np.empty_like(x)
    _rt.filter_run(a, x, y, 0.0)
    return y


def _twin_filter(a, x):
    # the twin's estimator: one JointController fed an exact position whose backward
    # difference is x, so only the smoother shapes the result
    jc = reference.JointController()
    spec = {"period": 1.0, "inv_period": 1.0, "velocity": reference.VEL_FILTERED, "filter_a": a}
    jc.started = True
    out = []
    q = 0.0
    for xi in x:
        q_new = q + xi
        out.append(jc.velocity(spec, {}, q_new))
        jc.q_prev = q = q_new
    return np.array(out)


@pytest.mark.parametrize("run_filter", [_c_filter, _twin_filter], ids=["c", "python"])
@pytest.mark.parametrize("cutoff,period", [(50.0, 0.003), (50.0, 0.001), (20.0, 0.006),
                                           (120.0, 0.001)])
def test_filter_corner_is_at_the_configured_cutoff(run_filter, cutoff, period):
    a = model.filter_pole(cutoff, period)
    lo, hi = 0.2 * cutoff, min(2.5 * cutoff, 0.49 / period)
    assert _gain(run_filter, a, lo, period) > 0.7072 > _gain(run_filter, a, hi, period)
    for _ in range(30):  # bisect on the measured gain for the -3 dB point
        mid = 0.5 * (lo + hi)
        if _gain(run_filter, a, mid, period) > 1 / math.sqrt(2):
            lo = mid
        else:
            hi = mid
    assert abs(0.5 * (lo + hi) - cutoff) / cutoff < 0.02


def test_noise_streams_match_between_c_and_twin_and_are_standard_normal():
    """The ziggurat against scipy's normal: a KS test on a million draws, the tail beyond the
    base layer's corner R and the wedges' share, and the twin bit for bit over enough draws
    to take the tail and the wedge paths."""
    from scipy import stats

    out = np.empty(1_000_000)
    _rt.gauss(1234, 5, out)
    r = reference.Rng(1234, 5)
    twin = [r.gauss() for _ in range(60_000)]
    np.testing.assert_array_equal(out[:60_000], twin)
    assert (np.abs(out[:60_000]) > _rt.ZIG_R).sum() >= 3          # the tail path ran
    assert stats.kstest(out, "norm").pvalue > 1e-3
    n = len(out)
    for z in (1.0, 2.0, 3.0, _rt.ZIG_R, 4.0):
        p = 2 * stats.norm.sf(z)
        assert abs((np.abs(out) > z).sum() - n * p) < 5 * math.sqrt(n * p * (1 - p)) + 1, z
    assert abs(out.mean()) < 5 / math.sqrt(n) and abs(out.var() - 1) < 5 * math.sqrt(2 / n)
    other = np.empty(100_000)
    _rt.gauss(1234, 6, other)
    assert abs(np.corrcoef(out[:100_000], other)[0, 1]) < 0.02  # streams are independent


def test_force_sensor_scaling_and_noise(impl):
    cfg = make_config("paper-experiment")
    rows = sim.run(cfg, impl, n_periods=10000)
    fs = cfg.sensors.force
    err = col(rows, "f_meas") - col(rows, "f_ext")
    # newtons = f/sens + noise, read back as newtons * sens: noise_std * sens in plant units
    expected = fs.noise_std * fs.sensitivity
    assert abs(err.std() / expected - 1) < 0.05
    assert abs(err.mean()) < 4 * expected / math.sqrt(len(err))


def test_joints_are_independent_channels(impl):
    one = make_config("paper-experiment")
    three = make_config("paper-experiment", joints=3)
    r1 = sim.run(one, impl, n_periods=1500)
    r3 = sim.run(three, impl, n_periods=1500)
    for side in record.SIDES:
        for f in record.JOINT:
            np.testing.assert_array_equal(r3[:, record.index(f, side, 0, 3)],
                                          r1[:, record.index(f, side, 0, 1)])
    # joints 1 and 2 move the same way (same force) but read their own sensor noise
    a = r3[:, record.index("f_meas", "master", 1, 3)]
    b = r3[:, record.index("f_meas", "master", 2, 3)]
    assert not np.array_equal(a, b)
