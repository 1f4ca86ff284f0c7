"""The passivity layer (controller.passivity: observer | tdpa; rt_ext/controller.c): the C
core and the twin to the bit; the observer against its definition rebuilt from the
recorded commands, positions and delays, and against inspect's energy balance; TDPA holding
a loop the exact analysis calls unstable, which diverges without it; what it costs a stable
loop's transparency; what the gate says; and the damper bound the gate refuses."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from cli_runner import run_cli

from bilateral import config, model, record, sim
from bilateral.analysis import gate, stability

NO_LIMITS = ["limits.position=null", "limits.velocity=null", "limits.command=null",
             "limits.tracking_error=null"]
# the rig with 8 samples of delay each way and Kp = 30: unstable in every mode at 3 ms
# (released-free spectral radius 1.0147, 4.6 Hz), released and started 0.1 rad apart
UNSTABLE = ["controller.delay.forward=8", "controller.delay.backward=8", "controller.kp=30",
            "operator.force.points=[[0.0,0.0]]", "operator.release=0.0", "plant.slave.q0=0.1",
            "rt.engage_time=0.0", "duration=10", *NO_LIMITS]


def col(rows, field, side=None):
    return rows[:, record.index(field, side)]


def assert_damping_bounded(rows, cfg):
    """The passivity controller's damping is a damping: in [0, max_damping] every period."""
    bound = model.max_damping(cfg)
    for side in record.SIDES:
        d = col(rows, "damping", side)
        assert d.min() >= 0.0 and d.max() <= bound, (side, d.min(), d.max(), bound)


def run(sets, passivity):
    return sim.run(config.load("paper-experiment", [*sets, f"controller.passivity={passivity}"]))


@pytest.mark.parametrize("passivity", ["observer", "tdpa"])
@pytest.mark.parametrize("sets", [UNSTABLE, ["duration=3"],
                                  ["duration=5", "channel.timeout=0.05",
                                   "channel.forward.delay.type=uniform",
                                   "channel.forward.delay.max=4",
                                   "channel.backward.loss.type=bernoulli",
                                   "channel.backward.loss.rate=0.2", "controller.alpha=1.7"]],
                         ids=["unstable", "rig", "channel"])
def test_the_c_core_and_the_twin_agree_to_the_bit(sets, passivity):
    cfg = config.load("paper-experiment", [*sets, f"controller.passivity={passivity}"])
    c, py = sim.run(cfg, "c"), sim.run(cfg, "python")
    np.testing.assert_array_equal(c, py)
    assert np.abs(col(c, "energy", "slave")).max() > 0
    assert_damping_bounded(c, cfg)


def observer_by_hand(rows, alpha):
    """W from its definition: e = applied[k-1] (q_meas[k] - q_meas[k-1]) split by sign into
    each robot's e_in and e_out, the far side's e_in as it was at k - delay, weights
    (alpha^2, 1)."""
    out = {}
    e_in, e_out = {}, {}
    for side in record.SIDES:
        u, q = col(rows, "applied", side), col(rows, "q_meas", side)
        e = np.concatenate([[0.0], u[:-1] * np.diff(q)])
        e_in[side] = np.cumsum(np.where(e < 0, -e, 0.0))
        e_out[side] = np.cumsum(np.where(e > 0, e, 0.0))
    k = np.arange(len(rows))
    fwd = k - col(rows, "delay_forward").astype(int)
    bwd = k - col(rows, "delay_backward").astype(int)
    out["slave"] = alpha**2 * e_in["master"][fwd] - e_out["slave"]
    out["master"] = e_in["slave"][bwd] / alpha**2 - e_out["master"]
    return out, e_in, e_out


def test_the_observer_is_its_definition_and_inspects_energy_balance(tmp_path):
    """The recorded W against the definition rebuilt from the recorded columns (to rounding),
    and the controller's net work (sum of e_out - e_in over both robots) against inspect's
    controller_net, which integrates the same held commands over the plants' true positions:
    equal to within the encoder's quantisation, sum |u| x 2 counts."""
    sets = ["duration=20", "controller.passivity=observer", "controller.delay.forward=1",
            "controller.delay.backward=0", "controller.alpha=1.3"]
    cfg = config.load("paper-experiment", sets)
    rows = sim.run(cfg)
    want, e_in, e_out = observer_by_hand(rows, cfg.controller.alpha)
    for side in record.SIDES:
        got = col(rows, "energy", side)
        np.testing.assert_allclose(got, want[side], rtol=1e-9, atol=1e-12)
    d = cfg.to_dict()
    d["name"] = "obs"
    p = tmp_path / "obs.yaml"
    p.write_text(yaml.safe_dump(d))
    run_cli("simulate", str(p), cwd=tmp_path, check_rc=0)
    r = json.loads(run_cli("inspect", str(tmp_path / "obs.mcap"), "--json", check_rc=0).stdout)
    net = sum(e_out[s][-1] - e_in[s][-1] for s in record.SIDES)
    # inspect's energy runs over every period with its successor (the last has none)
    u_abs = sum(np.abs(col(rows, "applied", s)).sum() for s in record.SIDES)
    quantum = 2 * np.pi / cfg.sensors.encoder.counts_per_rev
    assert abs(r["energy"]["controller_net"] - net) <= u_abs * 2 * quantum
    assert e_out["master"][-1] > 100 * u_abs * 2 * quantum / len(rows)   # it did work


def test_tdpa_holds_a_loop_the_analysis_calls_unstable():
    """Without it the rig diverges into a saturated limit cycle while its observers see the
    network produce energy; with it the motion stays small and the sides together (a residual
    oscillation of under 1 % of the free run's speed), and the observed energy stays within
    half the energy stored at the start; the damping is never negative nor above its bound."""
    cfg = config.load("paper-experiment", UNSTABLE)
    assert not gate.gate(cfg).ok
    assert all(not stability.is_stable(m["spectral_radius"])
               for m in stability.analyze(cfg, validate=False, absolute=False)["modes"].values())
    stored = 0.5 * cfg.controller.kp * 0.1**2          # the coupling spring's at the start
    free = run(UNSTABLE, "observer")
    held = run(UNSTABLE, "tdpa")
    n = len(free)
    v_free, v_held = np.abs(col(free, "v", "slave")), np.abs(col(held, "v", "slave"))
    first, last = slice(0, 30), slice(n - n // 10, n)       # the first 0.09 s, the last 1 s
    assert v_free[last].max() > 5 * v_free[first].max()             # it grew
    assert (np.abs(col(free, "command", "slave")[last]) >= 4.999).mean() > 0.3   # saturated
    w_free = np.minimum(col(free, "energy", "master"), col(free, "energy", "slave"))
    assert w_free.min() < -100 * stored                             # the network is active
    assert v_held[last].max() < 0.01 * v_free[last].max()           # held
    e = col(held, "q", "slave") - col(held, "q", "master")
    assert np.abs(e[last]).max() < 0.02
    w_held = np.minimum(col(held, "energy", "master"), col(held, "energy", "slave"))
    assert w_held.min() > -0.5 * stored, w_held.min() / stored
    assert_damping_bounded(held, cfg)
    assert col(held, "damping", "slave").max() > 0


def test_tdpa_costs_a_stable_loop_little_transparency():
    """The rig preset (stable, passive network: the observers stay >= 0), its three pushes
    and a wall: tracking error RMS and the force error change by at most 10 % (measured:
    tracking +5.6 %)."""
    base = ["duration=16"]
    a, b = run(base, "none"), run(base, "tdpa")
    assert_damping_bounded(b, config.load("paper-experiment", [*base,
                                                               "controller.passivity=tdpa"]))

    def rms(x):
        return float(np.sqrt(np.mean(x**2)))

    track_a = rms(col(a, "q", "slave") - col(a, "q", "master"))
    track_b = rms(col(b, "q", "slave") - col(b, "q", "master"))
    assert abs(track_b - track_a) <= 0.10 * track_a, (track_a, track_b)
    force_a = rms(col(a, "f_meas", "master") + col(a, "f_meas", "slave"))
    force_b = rms(col(b, "f_meas", "master") + col(b, "f_meas", "slave"))
    assert abs(force_b - force_a) <= 0.10 * force_a + 1e-9, (force_a, force_b)


def test_the_gate_says_what_tdpa_does_and_still_asks_for_allow_unstable(tmp_path):
    d = config.load("paper-experiment", [*UNSTABLE, "controller.passivity=tdpa",
                                         "duration=0.5"]).to_dict()
    p = tmp_path / "tdpa.yaml"
    d["name"] = "tdpa"
    p.write_text(yaml.safe_dump(d))
    r = run_cli("simulate", str(p), cwd=tmp_path)
    assert r.returncode == 3 and "held only by TDPA" in r.stderr
    assert not (tmp_path / "tdpa.mcap").exists()
    r = run_cli("simulate", str(p), "--allow-unstable", cwd=tmp_path, check_rc=0)
    assert "held only by TDPA" in r.stdout
    ok = gate.gate(config.load("paper-experiment", ["controller.passivity=tdpa"]))
    assert ok.ok and "the verdict above is of the loop without it" in ok.message


def test_a_damping_bound_a_sampled_damper_cannot_apply_is_refused():
    """The default, half of ~2 m / T, passes; 100 V s/rad on the rig's 0.063 robot at 3 ms
    does not (the exact model of the robot with that damper alone grows)."""
    cfg = config.load("paper-experiment", ["controller.passivity=tdpa"])
    assert model.max_damping(cfg) == pytest.approx(cfg.plant.master.mass / cfg.period)
    assert gate.damper_stable(cfg, model.max_damping(cfg))
    assert not gate.damper_stable(cfg, 100.0)
    bad = gate.gate(config.load("paper-experiment", ["controller.passivity=tdpa",
                                                     "controller.max_damping=100"]))
    assert not bad.ok and "more than a sampled damper" in bad.message


@pytest.mark.parametrize("sets,needle", [
    (["controller.passivity=full"], "controller.passivity"),
    (["controller.passivity=tdpa", "controller.max_damping=-1"], "controller.max_damping"),
    (["controller.max_damping=5"], "controller.max_damping"),
])
def test_bad_passivity_settings_are_one_line_exit_2(sets, needle):
    r = run_cli("analyze", "paper-experiment", "--no-validate",
                *[x for s in sets for x in ("--set", s)])
    assert r.returncode == 2 and needle in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


def test_tdpa_does_not_stop_a_stable_loop_from_settling():
    """The rig with Kv = 0.5 (stable), the hand off and the slave started 0.3 rad away: eq. 18
    sampled with a ZOH is not passive even without delay, so the observers dip below zero
    and TDPA acts; it must only slow the settling, not freeze the sides apart (an independent
    review found a negative damping that zeroed every command absorbing energy)."""
    sets = ["controller.kv=0.5", "operator.force.points=[[0.0,0.0]]", "operator.release=0.0",
            "plant.slave.q0=0.3", "rt.engage_time=0.0", "sensors.encoder=null", "duration=20",
            *NO_LIMITS]
    for md in ("5", None):
        extra = [f"controller.max_damping={md}"] if md else []
        cfg = config.load("paper-experiment", [*sets, "controller.passivity=tdpa", *extra])
        assert gate.gate(cfg).ok
        rows = sim.run(cfg)
        assert_damping_bounded(rows, cfg)
        e = col(rows, "q", "slave") - col(rows, "q", "master")
        assert abs(e[-1]) < 0.01, (md, e[-1])
