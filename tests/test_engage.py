"""Gentle re-engagement (issue 10, item 4) and faults that can clear (item 7).

The slam: an e-stop engaged while the operator pushes, the master runs ~3 rad ahead, and the
e-stop is released and reset given while the operator is still pushing.  Closing that gap at
full Kp drove the slave into the wall at several times a normal run's speed.  With the
engagement blend the coupling starts from the sides where they are and brings them
together: the blend is planned at 0.6 x limits.engage_velocity, and its clock holds in every
period in which a joint's measured relative speed is over the limit (rt_ext/bilateral_rt.h,
bl_loop.offset).  In free space with the hand off the relative speed stays within 1.05 x the
limit (the sweep below); with the hand on, what the operator does is the operator's, and the
blend only never adds to it.  Everything here is lock-step (virtual
clock, bit-identical every run); Loop.command injects the e-stop and the reset between
batches, as the real-time runner's mailbox does at a period boundary.
"""

import math

import numpy as np
import pytest

from bilateral import _rt, config, model, record, sim

# the preset's first push (2.2 V from 3 s), held on so the operator is still pushing after
# the reset and the slave reaches the wall under the re-engaged coupling
PUSH = "operator.force.points=[[0,0],[2,0],[3,2.2],[30,2.2]]"
# the blend of the 2.8 rad gap takes 3.125 x 2.8 / 0.5 = 17.6 s, plus the periods it holds
T_ESTOP, T_RESET, T_END = 2.5, 5.5, 30.0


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


def relative_speed(cfg, rows, field="v"):
    """v_s - alpha v_m per period: the plant's truth ("v") or the loop's estimate ("v_est")."""
    return col(rows, field, "slave") - cfg.controller.alpha * col(rows, field, "master")


def fast(cfg, rows):
    """The periods the loop's gate calls over the limit, by the loop's own arithmetic:
    |v_s - alpha v_m| (its velocity estimates) x T > limits.engage_velocity x T."""
    cap = model.loop_spec(cfg)["engage_step_max"]
    return np.abs(relative_speed(cfg, rows, "v_est")) * cfg.period > cap


def apart(gap, v_e, hand=True, extra=()):
    """paper-experiment in free space, started with the master `gap` rad ahead, no operator
    force; hand off: no grip spring or damper on the master either."""
    sets = [f"plant.master.q0={gap}", "operator.force={type: none}", "environment.wall=null",
            f"limits.engage_velocity={v_e}", *extra]
    if not hand:
        sets += ["operator.stiffness=0", "operator.damping=0"]
    return config.load("paper-experiment", sets)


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
    assert state[eng[-1] + 1] == _rt.STATE_RUNNING and (np.diff(eng) == 1).all()
    v_e = cfg.limits.engage_velocity
    # measured 0.43 rad/s against 0.5 (0.74 before the derating and the gate), the operator
    # pushing all the while
    assert np.abs(relative_speed(cfg, rows)[eng]).max() <= 1.05 * v_e
    # The blend's length, from the loop's own numbers: the first engaging period captures o,
    # then the clock advances in every period that is not over the limit until it reaches
    # m = 1.875 |o| / (0.6 x engage_velocity x T) periods (m > rt.engage_time / T here),
    # and holds in every one that is.
    k0 = eng[0]
    o = col(rows, "q_meas", "slave")[k0] - cfg.controller.alpha * col(rows, "q_meas", "master")[k0]
    m = 1.875 * abs(o) / (0.6 * model.loop_spec(cfg)["engage_step_max"])
    assert m * cfg.period > cfg.rt.engage_time
    held = int(fast(cfg, rows)[eng[1:]].sum())
    assert held > 0        # the operator's push does outrun the limit now and then
    assert len(eng) == math.ceil(m) + held


def test_the_full_coupling_is_back_at_the_end(engaged, normal):
    _cfg, rows, _ = engaged
    assert col(rows, "state")[-1] == _rt.STATE_RUNNING
    # same constant push, same wall: the same equilibrium as the run that was never stopped
    for side in record.SIDES:
        assert col(rows, "q", side)[-1] == pytest.approx(col(normal[1], "q", side)[-1], abs=0.01)


def test_start_with_the_sides_apart_blends_in():
    sets = ["plant.master.q0=1.0", "operator.force={type: none}", "environment.wall=null"]
    cfg = config.load("paper-experiment", sets)
    rows = sim.run(cfg, "c", n_periods=round(9.0 / cfg.period))
    state = col(rows, "state")
    assert state[0] == _rt.STATE_ENGAGING and state[-1] == _rt.STATE_RUNNING
    eng = np.flatnonzero(state == _rt.STATE_ENGAGING)
    assert np.abs(relative_speed(cfg, rows)[eng]).max() <= 1.05 * cfg.limits.engage_velocity
    assert np.abs(col(rows, "command", "slave")).max() < 0.5   # no 8.4 V kick at the start
    assert abs(col(rows, "q", "master")[-1] - col(rows, "q", "slave")[-1]) < 0.01
    # control: without the blend the first command is Kp times the gap, saturated
    c0 = config.with_overrides(cfg, ["rt.engage_time=0"])
    rows0 = sim.run(c0, "c", n_periods=10)
    assert col(rows0, "command", "slave")[0] == cfg.controller.saturation
    assert (col(rows0, "state") == _rt.STATE_RUNNING).all()


@pytest.mark.parametrize("v_e", [0.5, 2.0, 5.0])
@pytest.mark.parametrize("gap", [0.3, 1.0, 3.0])
def test_free_space_relative_speed_is_bounded(gap, v_e):
    # Nothing but the engagement moves anything: the hand is off, no force, no wall.  The
    # review measured 1.2x the limit here at a 1 rad gap and 2 or 5 rad/s (blend planned at
    # the full limit, no gate); the worst of this sweep is now 0.90x (gap 0.3 rad at 2 rad/s:
    # the 0.5 s engage_time blend is barely two periods of the coupled mode).
    cfg = apart(gap, v_e, hand=False)
    plan = max(cfg.rt.engage_time, 3.125 * gap / v_e)   # 1.875 / 0.6: the derated blend
    rows = sim.run(cfg, "c", n_periods=round((plan + 3.0) / cfg.period))
    state = col(rows, "state")
    eng = np.flatnonzero(state == _rt.STATE_ENGAGING)
    assert eng[0] == 0 and state[-1] == _rt.STATE_RUNNING
    # the whole run, the ringing after the blend included: it is the engagement's too
    rel = np.abs(relative_speed(cfg, rows))
    assert rel.max() <= 1.05 * v_e
    # and not a blend slowed to a crawl: at least half the limit is used at the larger gaps
    if plan > cfg.rt.engage_time:
        assert rel.max() >= 0.5 * v_e
    assert len(eng) * cfg.period <= 1.2 * plan
    # coupled at the end: with the hand off the coupled mode still rings (damping ratio
    # ~0.03), but about the sides together
    gap_end = col(rows, "q", "slave") - col(rows, "q", "master")
    assert abs(gap_end[-round(1.0 / cfg.period):].mean()) < 0.01


def test_with_the_hand_on_the_blend_holds_while_the_relative_speed_is_over():
    # The operator's grip spring pulls the master 3 rad back towards the hand from the first
    # period; the relative speed that causes (2.3x the limit) is the operator's, not the
    # engagement's, so the promise is that the blend never adds to it: in every period whose
    # measured relative speed is over the limit, o does not move towards zero.  The twin is
    # stepped one period at a time to read o, and must give the C loop's rows bit for bit.
    cfg = apart(3.0, 0.5, hand=True)
    n = round(21.0 / cfg.period)
    rows = sim.run(cfg, "c", n_periods=n)
    twin = sim.make_loop(cfg, "python")
    row = [0.0] * record.stride(cfg.joints)
    o = np.empty(n)
    py = np.empty_like(rows)
    for k in range(n):
        twin.period(row)
        py[k] = row
        o[k] = twin.offset[0]
    np.testing.assert_array_equal(rows, py)
    state = col(rows, "state")
    eng = np.flatnonzero(state == _rt.STATE_ENGAGING)
    assert eng[0] == 0 and state[-1] == _rt.STATE_RUNNING and o[-1] == 0.0
    over = fast(cfg, rows)
    held = eng[1:][over[eng[1:]]]
    assert len(held) > 100                                    # the gate is exercised
    assert (np.abs(o[held]) >= np.abs(o[held - 1])).all()    # o holds in each of them
    # and in every other engaging period the clock moves it on towards zero
    moved = eng[1:][~over[eng[1:]]]
    assert (np.abs(o[moved]) < np.abs(o[moved - 1])).all()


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
