"""The C core against its pure-Python twin: same spec in, same rows out (to 1e-9 relative),
noise, quantisation, wrap and saturation included."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bilateral import _rt, config, record, sim


def assert_rows_agree(a, b):
    assert a.shape == b.shape
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=0)


@pytest.mark.parametrize("preset", ["paper-simulation", "paper-experiment"])
def test_presets_agree_over_the_whole_run(preset):
    cfg = config.load(preset)
    assert_rows_agree(sim.run(cfg, "c"), sim.run(cfg, "python"))


def _estop_reset_run(cfg, impl, t_estop, t_reset, t_end):
    """A run with an e-stop and a reset between batches: both loops hold, capture the
    engagement offset and blend it out the same way."""
    loop = sim.make_loop(cfg, impl)
    stride = record.stride(cfg.joints)
    parts = []
    for t0, t1, cmd in ((0.0, t_estop, {"estop": True}), (t_estop, t_reset,
                                                          {"estop": False, "reset": True}),
                        (t_reset, t_end, {})):
        n = round(t1 / cfg.period) - round(t0 / cfg.period)
        out = np.empty((n, stride))
        loop.run(out, n)
        parts.append(out)
        loop.command(**cmd)
    return np.concatenate(parts)


@pytest.mark.parametrize("sets", [
    [],
    ["plant.master.q0=0.7", "controller.delay.forward=3", "controller.alpha=1.5",
     "controller.velocity=difference", "controller.filter_cutoff=null",
     "controller.actuation=next_sample", "limits.command=30"],
])
def test_engaging_runs_agree(sets):
    # the e-stop in the first push, released with a reset while the operator still pushes:
    # the loop captures the gap and blends it out (state engaging), and with q0 apart it
    # engages at the start as well
    cfg = config.load("paper-experiment", ["duration=9.0", *sets])
    c = _estop_reset_run(cfg, "c", 2.5, 5.5, 9.0)
    py = _estop_reset_run(cfg, "python", 2.5, 5.5, 9.0)
    state = c[:, record.index("state")]
    assert (state == _rt.STATE_ENGAGING).sum() > 500 and (state == _rt.STATE_FAULT).sum() > 500
    np.testing.assert_array_equal(c, py)


@pytest.mark.parametrize("sets", [
    # the hand's spring pulls the master 3 rad back: the gate holds the blend (175 periods)
    ["plant.master.q0=3.0", "limits.engage_velocity=0.5"],
    # difference velocity, scaled and delayed: the estimate jumps a count at a time
    ["plant.master.q0=-1.5", "controller.velocity=difference", "controller.filter_cutoff=null",
     "controller.alpha=0.8", "controller.delay.backward=2", "limits.engage_velocity=0.3"],
])
def test_engaging_runs_whose_blend_holds_agree(sets):
    # the blend clock's gate reads this period's velocity estimates: both loops must hold in
    # the same periods and end the blend in the same one
    cfg = config.load("paper-experiment", ["operator.force={type: none}", *sets])
    n = round(20.0 / cfg.period)
    c = sim.run(cfg, "c", n_periods=n)
    py = sim.run(cfg, "python", n_periods=n)
    state = c[:, record.index("state")]
    eng = state == _rt.STATE_ENGAGING
    v = c[:, record.index("v_est", "slave")] - cfg.controller.alpha * c[:, record.index(
        "v_est", "master")]
    assert (eng & (np.abs(v) > cfg.limits.engage_velocity)).sum() > 20
    assert eng[0] and state[-1] == _rt.STATE_RUNNING
    np.testing.assert_array_equal(c, py)


def _finite(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


@st.composite
def configs(draw):
    period = draw(_finite(2e-4, 0.02))
    velocity = draw(st.sampled_from(["exact", "difference", "filtered"]))
    ctl = {
        "kp": draw(_finite(0, 30)), "kv": draw(_finite(0, 5)), "kd": draw(_finite(0, 2)),
        "pe": draw(_finite(0, 0.5)), "alpha": draw(_finite(0.2, 5)),
        "delay": {"forward": draw(st.integers(0, 6)), "backward": draw(st.integers(0, 6))},
        "velocity": velocity,
        "actuation": draw(st.sampled_from(["immediate", "next_sample"])),
        "saturation": draw(st.one_of(st.none(), _finite(0.1, 10))),
    }
    if velocity == "filtered":
        ctl["filter_cutoff"] = draw(_finite(0.5, 0.45 / period))

    def plant():
        if draw(st.booleans()):
            return {"gain": draw(_finite(0.5, 50)), "time_constant": draw(_finite(0.05, 3)),
                    "q0": draw(_finite(-3, 3))}
        return {"mass": draw(_finite(0.01, 3)), "damping": draw(_finite(0, 3)),
                "v0": draw(_finite(-5, 5))}

    kind = draw(st.sampled_from(["none", "step", "ramp", "table"]))
    force = {"type": kind}
    if kind == "step":
        force.update(start=draw(_finite(0, 0.5)), amplitude=draw(_finite(-20, 20)),
                     end=draw(st.one_of(st.none(), _finite(0.6, 2))))
    elif kind == "ramp":
        force.update(start=draw(_finite(0, 0.5)), end=draw(_finite(0.6, 2)),
                     amplitude=draw(_finite(-20, 20)))
    elif kind == "table":
        ts = sorted(draw(st.lists(_finite(0, 2), min_size=1, max_size=6)))
        force["points"] = [[t, draw(_finite(-20, 20))] for t in ts]
    wall = draw(st.one_of(st.none(), st.fixed_dictionaries({
        "position": _finite(-0.5, 2), "stiffness": _finite(0, 2000), "damping": _finite(0, 5)})))
    enc = draw(st.one_of(st.none(), st.fixed_dictionaries({
        "counts_per_rev": st.integers(16, 20000), "register_bits": st.integers(8, 32)})))
    fs = draw(st.one_of(st.none(), st.fixed_dictionaries({
        "sensitivity": _finite(0.1, 10), "arm": _finite(0.01, 1), "noise_std": _finite(0, 0.5)})))
    substeps = draw(st.integers(1, 30))
    ctl["passivity"] = draw(st.sampled_from(["none", "observer", "tdpa"]))
    channel = None
    if draw(st.booleans()):
        d_lo = draw(st.integers(0, 3))

        def direction():
            kind = draw(st.sampled_from(["constant", "uniform", "trace"]))
            delay = ({"type": "constant"} if kind == "constant" else
                     {"type": "uniform", "min": d_lo, "max": d_lo + draw(st.integers(0, 4))}
                     if kind == "uniform" else
                     {"type": "trace", "samples": draw(st.lists(st.integers(0, 7),
                                                                min_size=1, max_size=9))})
            loss = draw(st.sampled_from([
                {"type": "none"}, {"type": "bernoulli", "rate": draw(_finite(0, 0.5))},
                {"type": "gilbert-elliott", "p_good_bad": draw(_finite(0, 0.3)),
                 "p_bad_good": draw(_finite(0.05, 1)), "loss_good": draw(_finite(0, 0.1)),
                 "loss_bad": draw(_finite(0.3, 1))}]))
            return {"delay": delay, "loss": loss}

        jitter = draw(st.integers(0, max(0, substeps - 1))) * period / substeps
        channel = {"timeout": 12 * period, "forward": direction(), "backward": direction(),
                   "jitter": jitter}
    return config.load_dict({
        **({"channel": channel} if channel else {}),
        "name": "random", "period": period, "duration": 300 * period,
        "joints": draw(st.integers(1, 3)), "seed": draw(st.integers(0, 2**64 - 1)),
        "controller": ctl, "plant": {"master": plant(), "slave": plant()},
        "operator": {"stiffness": draw(_finite(0, 50)), "damping": draw(_finite(0, 5)),
                     "force": force,
                     "release": draw(st.one_of(st.none(), _finite(0, 300 * period)))},
        "environment": {"wall": wall, "substeps": substeps},
        "sensors": {"encoder": enc, "force": fs},
        # low enough that some runs fault: the safe state must match too
        "limits": {"position": draw(st.one_of(st.none(), _finite(0.05, 5))),
                   "velocity": draw(st.one_of(st.none(), _finite(0.1, 50))),
                   "command": draw(st.one_of(st.none(), _finite(0.1, 50))),
                   "tracking_error": draw(st.one_of(st.none(), _finite(0.01, 1))),
                   "tracking_time": draw(_finite(0, 0.5)),
                   # plants started apart engage gently (or at once, engage_time 0)
                   "engage_velocity": draw(_finite(0.05, 5))},
        "rt": {"engage_time": draw(st.sampled_from([0.0, 0.1 * 300 * period, 0.5]))},
    })


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cfg=configs())
@pytest.mark.slow
def test_random_configs_agree(cfg):
    c = sim.run(cfg, "c")
    py = sim.run(cfg, "python")
    # an unstable random config may overflow to inf/nan: both must do so at the same places
    np.testing.assert_array_equal(np.isfinite(c), np.isfinite(py))
    fin = np.isfinite(c)
    assert_rows_agree(np.where(fin, c, 0.0), np.where(fin, py, 0.0))
