"""Steady state in contact, paper-simulation preset, against the statics of the model."""

import numpy as np

from bilateral import config, record, sim


def test_contact_steady_state_matches_the_statics(impl):
    # The preset's 10 s push leaves a slow mode (time constant ~1.3 s) 0.2% from rest; hold
    # the same push for 60 s so the comparison is with the true rest state.
    cfg = config.load("paper-simulation", ["operator.force.end=70", "duration=70"])
    n = round(69.99 / cfg.period)
    rows = sim.run(cfg, impl, n_periods=n)
    last = rows[-1]

    # With every velocity zero, eq. 18 leaves only the springs (alpha = 1):
    #   master: 0 = A - K_h q_m - Kp (q_m - q_s)
    #   slave:  0 = -Kp (q_s - q_m) - K_e (q_s - q_w)
    A = cfg.operator.force.amplitude
    kh, kp = cfg.operator.stiffness, cfg.controller.kp
    w = cfg.environment.wall
    M = np.array([[kh + kp, -kp], [-kp, kp + w.stiffness]])
    qm, qs = np.linalg.solve(M, [A, w.stiffness * w.position])
    f_wall = -w.stiffness * (qs - w.position)

    assert qs > w.position  # in contact
    np.testing.assert_allclose(last[record.index("q", "master")], qm, rtol=1e-7)
    np.testing.assert_allclose(last[record.index("q", "slave")], qs, rtol=1e-8)
    np.testing.assert_allclose(last[record.index("f_ext", "slave")], f_wall, rtol=1e-6)
    # and the controller holds the slave against the wall with the same force
    np.testing.assert_allclose(last[record.index("command", "slave")], -f_wall, rtol=1e-6)
