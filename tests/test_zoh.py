"""The plant's discretisation against scipy and against closed-form solutions."""

import math

import numpy as np
import pytest
from conftest import make_config
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import cont2discrete

from bilateral import model, record, sim


@settings(max_examples=60, deadline=None)
@given(m=st.floats(1e-3, 10), b=st.floats(0, 10), k=st.floats(0, 1e4), bg=st.floats(0, 10),
       dt=st.floats(1e-5, 0.05))
def test_zoh_matches_scipy_cont2discrete(m, b, k, bg, dt):
    a, bb = model.side_matrices(m, b, k, bg)
    phi, gam = model.zoh(a, bb, dt)
    ad, bd, *_ = cont2discrete((a, bb.reshape(2, 1), np.eye(2), np.zeros((2, 1))), dt, "zoh")
    np.testing.assert_allclose(phi, ad, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(gam, bd.ravel(), rtol=1e-10, atol=1e-15)


@pytest.mark.parametrize("m,b,dt", [(0.5, 1.0, 0.006), (1.217 / 19.34, 1 / 19.34, 0.003),
                                    (2.0, 1e-6, 0.01)])
def test_zoh_matches_first_order_closed_form(m, b, dt):
    # A free mass: v' = (u - b v)/m, so v(dt) = e v0 + (1 - e) u/b with e = exp(-b dt/m),
    # q(dt) = q0 + (m/b)(1 - e) v0 + (u/b)(dt - (m/b)(1 - e)).
    phi, gam = model.zoh(*model.side_matrices(m, b, 0.0, 0.0), dt)
    one_minus_e = -math.expm1(-b * dt / m)  # expm1: no cancellation when b dt/m is tiny
    e = 1.0 - one_minus_e
    tc = m / b
    np.testing.assert_allclose(phi, [[1.0, tc * one_minus_e], [0.0, e]], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(gam[1], one_minus_e / b, rtol=1e-9)
    # q's input gain (dt - tc(1 - e))/b cancels badly for small b; compare with its series
    x = b * dt / m
    series = (dt * dt / (2 * m) * (1 - x / 3 + x * x / 12) if x < 1e-3
              else (dt - tc * one_minus_e) / b)
    np.testing.assert_allclose(gam[0], series, rtol=1e-7)


def test_plant_in_the_loop_follows_the_continuous_solution(impl):
    # Gains zero, no operator spring: the master is a free mass pushed by a constant force
    # from t = 0; the loop's sampled positions must lie on the continuous solution.
    cfg = make_config("paper-experiment", controller__kp=0, controller__kd=0,
                      operator__stiffness=0, operator__damping=0,
                      **{"operator.force": "{type: step, start: 0.0, amplitude: 0.7}"},
                      **{"sensors.encoder": "null", "sensors.force": "null"})
    rows = sim.run(cfg, impl, n_periods=400)
    m, b = cfg.plant.master.mass, cfg.plant.master.damping
    t = rows[:, record.index("t")]
    tc = m / b
    u = 0.7
    q_exact = (u / b) * (t - tc * (1 - np.exp(-t / tc)))
    v_exact = (u / b) * (1 - np.exp(-t / tc))
    np.testing.assert_allclose(rows[:, record.index("q", "master")], q_exact, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(rows[:, record.index("v", "master")], v_exact, rtol=1e-9, atol=1e-12)
