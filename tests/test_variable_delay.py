"""Stability over a variable-delay channel (analysis/variable_delay.py) against independent
constructions: the fixed-length-line matrices against the constant-delay closed loop, the LMI
certificate checked by numpy in a basis of its own, long random-age runs of the switched
model, and the switching counterexample run sample by sample."""

import itertools
import json
from dataclasses import replace

import numpy as np
import pytest
import scipy.linalg

from bilateral import config
from bilateral.analysis import linear_loop, variable_delay
from bilateral.analysis.linear_loop import LinearLoop

PRESETS = ("paper-experiment", "paper-simulation", "paper-experiment-force-position",
           "paper-experiment-four-channel")


def loop_of(preset, *sets):
    cfg = config.load(preset, list(sets))
    return LinearLoop.from_config(cfg), cfg.period


# ---- the fixed-length lines ----------------------------------------------------------------

@pytest.mark.parametrize("preset", PRESETS)
@pytest.mark.parametrize("actuation", ["immediate", "next_sample"])
def test_full_age_lines_are_the_constant_delay_loop(preset, actuation):
    """Ages equal to the lines' lengths: exactly closed_loop with those delays."""
    loop, T = loop_of(preset, f"controller.actuation={actuation}")
    for d1, d2 in [(0, 0), (1, 0), (0, 2), (3, 1)]:
        lp = replace(loop, d1=d1, d2=d2)
        for mode in lp.modes():
            A, e = linear_loop.closed_loop(lp, T, mode)
            B, f = linear_loop.closed_loop_ages(loop, T, mode, (d1, d2), (d1, d2))
            assert np.array_equal(A, B)
            assert (e is None) == (f is None)
            if e is not None:
                assert np.array_equal(e, f)


@pytest.mark.parametrize("preset", PRESETS)
def test_shorter_ages_have_the_constant_delay_spectrum_plus_zeros(preset):
    """Lines of length (3, 2) read at ages (a1, a2): det(zI - B) = z^k det(zI - A) with A the
    closed loop of constant delays (a1, a2) and k the unused line entries (the characteristic
    polynomial at points off the spectrum, where it is well conditioned; eigenvalues of a
    nilpotent tail would scatter by eps^(1/k)); same spectral radius."""
    loop, T = loop_of(preset)
    zs = 1.07 * np.exp(1j * np.array([0.2, 1.3, 2.9]))
    for a1, a2 in itertools.product(range(4), range(3)):
        lp = replace(loop, d1=a1, d2=a2)
        for mode in lp.modes():
            A, e = linear_loop.closed_loop(lp, T, mode)
            B, f = linear_loop.closed_loop_ages(loop, T, mode, (3, 2), (a1, a2))
            k = B.shape[0] - A.shape[0]
            per_fwd = 2 + (loop.architecture == "four-channel")
            per_bwd = 2 + loop.reads_forces()
            assert k == (3 - a1) * per_fwd + (2 - a2) * per_bwd
            for z in zs:
                ratio = (np.linalg.det(z * np.eye(len(B)) - B)
                         / (z ** k * np.linalg.det(z * np.eye(len(A)) - A)))
                assert abs(ratio - 1) < 1e-9
            ra = max(abs(linear_loop.spectrum(A, e)))
            rb = max(abs(linear_loop.spectrum(B, f)))
            assert abs(ra - rb) < 1e-9


def test_every_age_pair_shares_the_rigid_body():
    """Released-free: every age pair of one line length moves the same e to itself."""
    loop, T = loop_of("paper-experiment")
    pairs = variable_delay.age_pairs((0, 3), (0, 3), (3, 3))
    mats, e = variable_delay.mode_matrices(loop, T, "released-free", pairs, (3, 3))
    assert e is not None
    for A in mats:
        assert np.allclose(A @ e, e, atol=1e-12)
    # and the reduction keeps the rest of the spectrum: Q' A Q against spectrum(A, e)
    for A, R in zip(mats, variable_delay.reduce(mats, e), strict=True):
        assert abs(max(abs(np.linalg.eigvals(R))) - max(abs(linear_loop.spectrum(A, e)))) < 1e-9


def test_ages_outside_the_lines_are_refused():
    loop, T = loop_of("paper-experiment")
    with pytest.raises(ValueError):
        linear_loop.closed_loop_ages(loop, T, "held-free", (2, 2), (3, 0))


# ---- the channel's semantics: ages and delays ----------------------------------------------

def test_delays_replay_the_ages():
    """delays_for_ages, then the channel's rule applied directly: the same ages."""
    rng = np.random.default_rng(3)
    ages = [0]
    for _ in range(3000):
        ages.append(int(rng.integers(0, min(ages[-1] + 1, 5) + 1)))
    d = variable_delay.delays_for_ages(ages)
    assert min(d) >= 0 and max(d) <= 5
    got = variable_delay.ages_from_delays(d)
    assert got == ages[:len(got)]
    assert len(got) >= len(ages) - 6
    with pytest.raises(ValueError):
        variable_delay.delays_for_ages([0, 2])


def test_a_late_packet_never_replaces_a_newer_one():
    # packet 0 delayed 3, packet 1 delayed 0, packet 2 lost, packet 3 delayed 0
    ages = variable_delay.ages_from_delays([3, 0, 0, 0, 0], [False, False, True, False, False])
    assert ages == [None, 0, 1, 0, 0]


# ---- the certificate, checked independently ------------------------------------------------

CERTIFIED = ("paper-experiment", ["period=0.001"])


def independent_check(cert, mode_has_rigid_body):
    """P_full in the loop's own coordinates, projected on an orthonormal complement of e from
    scipy's null_space (another basis than the analysis's QR): P > 0 there and every
    A_i' P A_i - P < 0 there."""
    P = cert["P_full"]
    P = 0.5 * (P + P.T)
    n = P.shape[0]
    e = cert["e"]
    assert (e is not None) == mode_has_rigid_body
    N = np.eye(n) if e is None else scipy.linalg.null_space(e[None, :])
    if e is not None:
        assert np.abs(P @ e).max() < 1e-9 * np.abs(P).max()
    Pn = N.T @ P @ N
    lam = np.linalg.eigvalsh(Pn)
    eps = n * np.finfo(float).eps
    assert lam[0] > eps * lam[-1]
    scale = lam[-1]
    worst = -np.inf
    for A in cert["mats"]:
        D = N.T @ (A.T @ P @ A - P) @ N
        # what rounding can do to the product and to the eigenvalues, componentwise
        err = eps * (np.linalg.norm(N.T @ (abs(A).T @ abs(P) @ abs(A) + abs(P)) @ N, 2)
                     + np.linalg.norm(D, 2))
        top = np.linalg.eigvalsh(0.5 * (D + D.T))[-1]
        assert top + err < 0
        worst = max(worst, top)
    return P, worst / scale


@pytest.mark.parametrize("mode", ["released-free", "held-contact"])
def test_certificate_verified_by_numpy(mode):
    loop, T = loop_of(CERTIFIED[0], *CERTIFIED[1])
    cert = variable_delay.certificate(loop, T, mode, (0, 3), (0, 3), (3, 3))
    assert cert["solution"]["status"] == "solved" and cert["check"]["ok"]
    independent_check(cert, mode == "released-free")


def random_ages(rng, n, lo, hi):
    """Ages a channel can produce: a(j+1) <= a(j) + 1, within [lo, hi]; often holding."""
    a = np.empty(n, dtype=int)
    a[0] = lo
    for j in range(1, n):
        top = min(a[j - 1] + 1, hi)
        # mostly one more (a held value ageing) or a fresh packet
        a[j] = top if rng.random() < 0.5 else rng.integers(lo, top + 1)
    return a


def test_certified_configuration_stays_bounded_under_random_ages():
    """10^5 samples of the linear switched model with random channel ages: the certificate's
    V never increases, and the motion off the rigid body decays."""
    loop, T = loop_of(CERTIFIED[0], *CERTIFIED[1])
    mode = "released-free"
    cert = variable_delay.certificate(loop, T, mode, (0, 3), (0, 3), (3, 3))
    P, _ = independent_check(cert, True)
    mats = dict(zip(cert["pairs"], cert["mats"], strict=True))
    e = cert["e"] / np.linalg.norm(cert["e"])
    rng = np.random.default_rng(14)
    n = 100_000
    a1, a2 = random_ages(rng, n, 0, 3), random_ages(rng, n, 0, 3)
    assert np.all(np.diff(a1) <= 1) and np.all(np.diff(a2) <= 1)
    x = rng.normal(size=len(e))
    off0 = np.linalg.norm(x - (x @ e) * e)
    def lyap(x):     # V of the motion off the rigid body (P e = 0 up to rounding)
        z = x - (x @ e) * e
        return z @ P @ z

    V0 = V = lyap(x)
    peak = off0
    for j in range(n):
        x = mats[(int(a1[j]), int(a2[j]))] @ x
        if j % 97 == 0:
            V_new = lyap(x)
            assert V_new <= V * (1 + 1e-9) + 1e-14 * V0
            V = V_new
            peak = max(peak, np.linalg.norm(x - (x @ e) * e))
    off = np.linalg.norm(x - (x @ e) * e)
    assert np.isfinite(x).all()
    assert off < 1e-2 * off0
    assert peak < 1e4 * off0


# ---- the counterexample ---------------------------------------------------------------------

def counterexample():
    c = variable_delay.COUNTEREXAMPLE
    cfg = config.load(c["preset"], c["overrides"])
    return c, LinearLoop.from_config(cfg), cfg.period


def test_counterexample_is_stable_for_every_constant_delay():
    """Every constant pair in the range, every mode, from closed_loop of that pair (the
    constant-delay construction, no fixed-length lines)."""
    c, loop, T = counterexample()
    for d1, d2 in itertools.product(range(c["forward"][0], c["forward"][1] + 1),
                                    range(c["backward"][0], c["backward"][1] + 1)):
        lp = replace(loop, d1=d1, d2=d2)
        for mode in lp.modes():
            rho = linear_loop.spectral_radius(lp, T, mode)
            assert rho < 0.999, (d1, d2, mode, rho)


def test_counterexample_diverges_under_its_switching():
    """The pattern run sample by sample on the switched model, the ages the delay trace's
    channel applies: the master-slave error grows by orders of magnitude, as the product's
    spectral radius says."""
    c, loop, T = counterexample()
    pattern = c["ages"]
    trace = variable_delay.delay_trace(pattern, 400)
    ages = [variable_delay.ages_from_delays(trace[k]) for k in ("forward", "backward")]
    assert all(a is not None for a in ages[0] + ages[1])
    seq = list(zip(ages[0], ages[1], strict=True))
    assert seq[:len(pattern) * 3] == pattern * 3
    assert max(max(trace["forward"]), max(trace["backward"])) <= 1    # no losses, d <= 1
    L = c["max_age"]
    mats = {p: linear_loop.closed_loop_ages(loop, T, c["mode"], L, p)[0] for p in set(seq)}
    layout = linear_loop._Layout(replace(loop, d1=L[0], d2=L[1]))
    rng = np.random.default_rng(1)
    x = rng.normal(size=layout.n) * 1e-3
    err = []
    for p in seq:
        x = mats[p] @ x
        err.append(abs(loop.alpha * x[layout.qm] - x[layout.qs]))
    err = np.array(err)
    assert err[-30:].max() > 1e4 * err[:30].max()
    # the product over one period, in the same coordinates, and its growth per sample
    M = np.eye(layout.n)
    for p in pattern:
        M = mats[p] @ M
    growth = max(abs(np.linalg.eigvals(M))) ** (1 / len(pattern))
    assert growth > 1.02
    # the same pattern held constant at each of its ages decays
    for p in set(pattern):
        A, e = linear_loop.closed_loop_ages(loop, T, c["mode"], L, p)
        assert max(abs(linear_loop.spectrum(A, e))) < 1


def test_counterexample_report():
    c, loop, T = counterexample()
    rep = variable_delay.report(loop, T, c["forward"], c["backward"], c["max_age"])
    json.dumps(rep)
    assert rep["necessary_holds"] and not rep["certified"]
    assert rep["verdict"].startswith("NOT STABLE")
    sw = rep["switched"][c["mode"]]
    assert sw["status"] == variable_delay.NOT_FOUND
    assert sw["worst_cycle"]["diverges"] and sw["worst_cycle"]["without_losses"]
    assert variable_delay.realisable([tuple(p) for p in sw["worst_cycle"]["ages"]])
    lines = variable_delay.format_lines(rep)
    assert any("DIVERGES" in ln for ln in lines)


# ---- the report -----------------------------------------------------------------------------

def test_report_certifies_a_short_period():
    loop, T = loop_of(CERTIFIED[0], *CERTIFIED[1])
    rep = variable_delay.report(loop, T, (0, 1), (0, 1), (2, 1))
    json.dumps(rep)
    assert rep["necessary_holds"] and rep["certified"], rep["verdict"]
    assert len(rep["constant_pairs"]) == 4
    assert {m["status"] for m in rep["switched"].values()} == {variable_delay.CERTIFIED}
    assert rep["verdict"].startswith("STABLE")


def test_report_at_the_rig_period_fails_the_necessary_condition():
    """The rig at 3 ms: one sample each way is stable (T_max 3.11 ms), two are not."""
    loop, T = loop_of("paper-experiment")
    rep = variable_delay.report(loop, T, (0, 1), (1, 2), (1, 2))
    row = {(r["forward"], r["backward"]): r for r in rep["constant_pairs"]}
    assert row[(1, 1)]["stable"] and not row[(1, 2)]["stable"]
    assert rep["verdict"].startswith("NOT STABLE")
    assert rep["switched"]["released-free"]["status"] == variable_delay.MODE_UNSTABLE


def test_too_large_is_refused():
    loop, T = loop_of("paper-experiment")
    out = variable_delay.switched_mode(loop, T, "held-free", (0, 30), (0, 30), (30, 30))
    assert out["status"] == variable_delay.REFUSED and "narrow" in out["note"]
    with pytest.raises(ValueError):
        variable_delay.report(loop, T, (0, 3), (0, 3), (2, 3))


# ---- the same in the full simulation (the channel model, quantisation, saturation) --------


def _full_sim(cfg, channel):
    from bilateral import config as config_mod
    from bilateral import record, sim

    d = cfg.to_dict()
    if channel is not None:
        d["channel"] = channel
    rows = sim.run(config_mod.load_dict(d))
    e = rows[:, record.index("q", "slave")] - cfg.controller.alpha * rows[:, record.index(
        "q", "master")]
    sat = np.mean(np.abs(rows[:, record.index("command", "slave")]) >= 0.999 * 5.0)
    return rows, e, sat


def test_the_counterexample_diverges_in_the_full_simulation_too():
    """Its delay trace replayed by the loop's own channel model: the ages the record shows
    are the pattern's, and the loop grows into saturation; the same loop with either
    constant pair of the range decays."""
    from bilateral import config as config_mod
    from bilateral import record
    from bilateral.analysis import stability

    c = variable_delay.COUNTEREXAMPLE
    base = config_mod.load(c["preset"], [*c["overrides"], "duration=20",
                                         "limits.position=null", "limits.velocity=null",
                                         "limits.command=null", "limits.tracking_error=null"])
    cfg, _ = stability.mode_config(base, c["mode"])
    tr = variable_delay.delay_trace(c["ages"], 300)
    switching = {"timeout": 0.05,
                 "forward": {"delay": {"type": "trace", "samples": tr["forward"]}},
                 "backward": {"delay": {"type": "trace", "samples": tr["backward"]}}}
    rows, e, sat = _full_sim(cfg, switching)
    ages = list(zip(rows[:30, record.index("delay_forward")].astype(int).tolist(),
                    rows[:30, record.index("delay_backward")].astype(int).tolist(),
                    strict=True))
    assert ages == list(c["ages"]) * 10
    assert sat > 0.2
    first, last = np.std(e[:50]), np.std(e[-50:])
    assert last > 0.5 * first
    for d in (0, 1):
        const = {"timeout": 0.05, "forward": {"delay": {"type": "trace", "samples": [d]}},
                 "backward": {"delay": {"type": "trace", "samples": [d]}}}
        _, e, sat = _full_sim(cfg, const)
        assert sat < 0.01 and np.std(e[-50:]) < 0.2 * np.std(e[:50]), d


@pytest.mark.slow
def test_a_certified_channel_stays_bounded_in_a_long_random_delay_simulation():
    """The rig at 3 ms with uniform delays in [0, 1] each way (certified in every mode):
    120 s of the full simulation with its three pushes, random delays drawn by the channel
    model: no fault, and after the pushes the motion dies out."""
    from bilateral import config as config_mod
    from bilateral import record

    cfg = config_mod.load("paper-experiment", ["duration=120"])
    rep = variable_delay.report(cfg, cfg.period, (0, 1), (0, 1), (1, 1))
    assert rep["certified"]
    ch = {"timeout": 0.01,
          "forward": {"delay": {"type": "uniform", "min": 0, "max": 1}},
          "backward": {"delay": {"type": "uniform", "min": 0, "max": 1}}}
    rows, _, _ = _full_sim(cfg, ch)
    assert (rows[:, record.index("fault")] == 0).all()
    a = rows[:, record.index("delay_forward")]
    assert 0.3 < a.mean() < 0.7                 # the delays did switch, about evenly
    v = np.abs(rows[:, record.index("v", "slave")])
    t = rows[:, record.index("t")]
    assert v[t > 110].max() < 0.01 * v.max()
