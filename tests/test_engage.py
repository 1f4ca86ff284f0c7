"""Gentle re-engagement (issue 10, item 4) and faults that can clear (item 7).

The slam: an e-stop engaged while the operator pushes, the master runs ~3 rad ahead, and the
e-stop is released and reset given while the operator is still pushing.  Closing that gap at
full Kp drove the slave into the wall at several times a normal run's speed.  With the
engagement blend the coupling starts from the sides where they are and brings them
together no faster than limits.engage_velocity.  Everything here is lock-step (virtual
clock, bit-identical every run); Loop.command injects the e-stop and the reset between
batches, as the real-time runner's mailbox does at a period boundary.
"""

import numpy as np
import pytest

from bilateral import _rt, config, record, sim

# the preset's first push (2.2 V from 3 s), held on so the operator is still pushing after
# the reset and the slave reaches the wall under the re-engaged coupling
PUSH = "operator.force.points=[[0,0],[2,0],[3,2.2],[30,2.2]]"
T_ESTOP, T_RESET, T_END = 2.5, 5.5, 20.0


def col(rows, f, side=None):
    return rows[:, record.index(f, side)]


def scenario(sets=(), t_estop=T_ESTOP, t_reset=T_RESET, t_end=T_END, impl="c", estop=True):
    """The run: e-stop on at t_estop, released with a reset at t_reset.  Returns (cfg, rows,
    status right after the reset period)."""
    cfg = config.load("paper-experiment", [PUSH, *sets])
    loop = sim.make_loop(cfg, impl)
    stride = record.stride(cfg.joints)
    parts = []

    def run(n):
        out = np.empty((n, stride))
        loop.run(out, n)
        parts.append(out)

    T = cfg.period
    run(round(t_estop / T))
    if estop:
        loop.command(estop=True)
    run(round((t_reset - t_estop) / T))
    if estop:
        loop.command(estop=False, reset=True)
    run(1)
    after_reset = loop.status()
    run(round((t_end - t_reset) / T) - 1)
    return cfg, np.concatenate(parts), after_reset


def impacts(cfg, rows, k0):
    """(speed of the slave's first wall entry at or after k0, peak wall force after k0,
    periods at the saturation limit after k0), from the plant's own truth columns."""
    qs, vs = col(rows, "q", "slave"), col(rows, "v", "slave")
    wall = cfg.environment.wall.position
    inside = qs > wall
    entries = [k for k in range(max(k0, 1), len(rows)) if inside[k] and not inside[k - 1]]
    speed = abs(vs[entries[0] - 1]) if entries else 0.0
    f = np.abs(col(rows, "f_ext", "slave")[k0:][inside[k0:]])
    sat = int((np.abs(col(rows, "command", "slave")[k0:]) >= cfg.controller.saturation).sum())
    return speed, (f.max() if len(f) else 0.0), sat, len(entries)


@pytest.fixture(scope="module")
def normal():
    cfg, rows, _ = scenario(estop=False)
    return cfg, rows


@pytest.fixture(scope="module")
def engaged():
    return scenario()


def test_the_setup_reproduces_the_issue(engaged):
    cfg, rows, after = engaged
    k = round(T_RESET / cfg.period)
    gap = col(rows, "q_meas", "master")[k - 1] - col(rows, "q_meas", "slave")[k - 1]
    assert 2.5 < gap < 3.5                                     # the issue saw 3.15 rad
    assert col(rows, "f_star", "master")[k] == pytest.approx(2.2)  # the operator still pushes
    assert after["fault"] == 0 and after["state"] == _rt.STATE_ENGAGING


def test_reset_after_estop_does_not_slam_the_slave(engaged, normal):
    cfg, rows, _ = engaged
    k = round(T_RESET / cfg.period)
    speed, peak, sat, n_entries = impacts(cfg, rows, k)
    n_speed, n_peak, n_sat, _ = impacts(*normal, 0)
    assert n_entries >= 1                       # the slave does reach the wall after the reset
    assert speed <= n_speed and peak <= n_peak  # no harder than a normal run's impact
    assert sat == 0 and n_sat == 0


def test_without_the_blend_the_slave_slams(normal):
    # the control case: engage_time 0 is the coupling at full Kp at once, the issue's slam
    cfg, rows, after = scenario(["rt.engage_time=0"])
    assert after["fault"] == 0 and after["state"] == _rt.STATE_RUNNING
    k = round(T_RESET / cfg.period)
    speed, peak, sat, _ = impacts(cfg, rows, k)
    n_speed, n_peak, _, _ = impacts(*normal, 0)
    assert speed > 3 * n_speed and peak > 2 * n_peak and sat > 20


def test_relative_speed_stays_within_engage_velocity_while_engaging(engaged):
    cfg, rows, _ = engaged
    state = col(rows, "state")
    eng = np.flatnonzero(state == _rt.STATE_ENGAGING)
    assert len(eng) > 0 and eng[0] == round(T_RESET / cfg.period)
    rel = col(rows, "v", "slave") - cfg.controller.alpha * col(rows, "v", "master")
    # in free space: the wall stops the slave whatever the coupling asks, so contact is
    # the environment's doing, not the blend's
    free = eng[col(rows, "q", "slave")[eng] <= cfg.environment.wall.position]
    # The blend bounds the reference's rate; the plants follow it with the coupled mode's
    # lag (here 0.51 rad/s against 0.5; 0.54 from a standing start below), the "plus the
    # dynamics' transient" of the issue, so 10% is allowed, plus the relative speed the
    # sides already had when the coupling took over, which no controller undoes at once.
    v_e = cfg.limits.engage_velocity
    assert np.abs(rel[free]).max() <= 1.1 * v_e + abs(rel[eng[0]])
    # the blend is longer than engage_time because of the cap: 2.8 rad at 0.5 rad/s
    assert len(eng) * cfg.period > cfg.rt.engage_time
    assert len(eng) * cfg.period == pytest.approx(
        1.875 * abs(col(rows, "q_meas", "slave")[eng[0]] - col(rows, "q_meas", "master")[eng[0]])
        / v_e, rel=0.01)


def test_the_full_coupling_is_back_at_the_end(engaged, normal):
    cfg, rows, _ = engaged
    assert col(rows, "state")[-1] == _rt.STATE_RUNNING
    # same constant push, same wall: the same equilibrium as the run that was never stopped
    for side in record.SIDES:
        assert col(rows, "q", side)[-1] == pytest.approx(col(normal[1], "q", side)[-1], abs=0.01)


def test_start_with_the_sides_apart_blends_in():
    sets = ["plant.master.q0=1.0", "operator.force={type: none}", "environment.wall=null"]
    cfg = config.load("paper-experiment", sets)
    rows = sim.run(cfg, "c", n_periods=round(6.0 / cfg.period))
    state = col(rows, "state")
    assert state[0] == _rt.STATE_ENGAGING and state[-1] == _rt.STATE_RUNNING
    eng = np.flatnonzero(state == _rt.STATE_ENGAGING)
    rel = col(rows, "v", "slave") - col(rows, "v", "master")
    assert np.abs(rel[eng]).max() <= 1.1 * cfg.limits.engage_velocity
    assert np.abs(col(rows, "command", "slave")).max() < 0.5   # no 8.4 V kick at the start
    assert abs(col(rows, "q", "master")[-1] - col(rows, "q", "slave")[-1]) < 0.01
    # control: without the blend the first command is Kp times the gap, saturated
    c0 = config.with_overrides(cfg, ["rt.engage_time=0"])
    rows0 = sim.run(c0, "c", n_periods=10)
    assert col(rows0, "command", "slave")[0] == cfg.controller.saturation
    assert (col(rows0, "state") == _rt.STATE_RUNNING).all()


def test_equal_start_positions_do_not_engage():
    cfg = config.load("paper-experiment")
    rows = sim.run(cfg, "c", n_periods=500)
    assert (col(rows, "state") == _rt.STATE_RUNNING).all()


# ---- faults that cannot clear ----------------------------------------------------------------

def test_tracking_fault_does_not_build_up_while_estopped():
    # the e-stop holds zero command while the master runs 2.7 rad ahead for 3 s, far over the
    # preset's tracking limit (2 rad for 0.5 s): that is no tracking failure of the coupling
    cfg = config.load("paper-experiment")
    assert cfg.limits.tracking_error == 2.0
    loop = sim.make_loop(cfg, "c")
    stride = record.stride(1)
    T = cfg.period
    loop.run(np.empty((round(T_ESTOP / T), stride)), round(T_ESTOP / T))
    loop.command(estop=True)
    held = np.empty((round(3.0 / T), stride))
    loop.run(held, len(held))
    assert col(held, "q_meas", "master")[-1] - col(held, "q_meas", "slave")[-1] > 2.5
    assert loop.status()["fault"] == _rt.FAULT_ESTOP            # and nothing else latched
    loop.command(estop=False, reset=True)
    loop.run(np.empty((1, stride)), 1)
    assert loop.status()["fault"] == 0


def test_reset_is_refused_while_a_cause_is_active_and_releasing_does_not_clear():
    cfg = config.load("paper-experiment")
    for impl in ("c", "python"):
        loop = sim.make_loop(cfg, impl)
        out = np.empty((10, record.stride(1)))
        loop.run(out, 10)
        loop.command(estop=True)
        loop.run(out, 10)
        loop.command(reset=True)
        loop.run(out, 1)
        st = loop.status()
        # decided at once: the e-stop is not the drives' to recover, so no window is held
        assert st["fault"] == _rt.FAULT_ESTOP and st["reset_pending"] == 0
        loop.command(estop=False)
        loop.run(out, 10)
        assert loop.status()["fault"] == _rt.FAULT_ESTOP
        assert (col(out, "command", "slave") == 0).all()
        loop.command(reset=True)
        loop.run(out, 1)
        st = loop.status()
        assert st["fault"] == 0 and st["reset_pending"] == 0, impl
