"""The exact stability analysis against independent constructions, closed forms, the paper's
own figure, and the nonlinear simulation."""

import json
import math

import control
import numpy as np
import pytest
from cli_runner import run_cli
from hypothesis import given, settings
from hypothesis import strategies as st

from bilateral import config, model, record, sim
from bilateral.analysis import linear_loop, stability
from bilateral.analysis.stability import LinearLoop

# ---- a second construction: python-control blocks --------------------------------------------

def control_poles(loop: LinearLoop, T: float, mode: str) -> np.ndarray:
    """Closed-loop poles from python-control blocks: c2d of each plant, the estimator and
    delays as discrete transfer functions, eq. 18 as a static gain, interconnected by name."""
    held, contact = mode.startswith("held"), mode.endswith("contact")

    def plant(m, b, k, bg, u, q, v):
        A = [[0.0, 1.0], [-k / m, -(b + bg) / m]]
        c = control.ss(A, [[0.0], [1.0 / m]], np.eye(2), np.zeros((2, 1)))
        return control.c2d(c, T, "zoh", inputs=u, outputs=[q, v], name=f"plant_{u}")

    def static(D, inputs, outputs, name):
        D = np.atleast_2d(np.asarray(D, float))
        return control.ss(np.zeros((0, 0)), np.zeros((0, D.shape[1])), np.zeros((D.shape[0], 0)),
                          D, dt=T, inputs=inputs, outputs=outputs, name=name)

    pm = plant(loop.m_m, loop.b_m, loop.op_k if held else 0, loop.op_b if held else 0,
               "um", "qm", "vm")
    ps = plant(loop.m_s, loop.b_s, loop.wall_k if contact else 0, loop.wall_b if contact else 0,
               "us", "qs", "vs")

    def estimator(q, v, out):
        if loop.velocity == "exact":
            return static([[1.0]], v, out, f"est_{out}")
        if loop.velocity == "difference":
            g = control.tf([1.0, -1.0], [T, 0.0], dt=T)          # (1 - z^-1)/T
        else:
            a = pole_from_corner(loop.cutoff, T)
            g = control.tf([1 - a, -(1 - a)], [T, -T * a], dt=T)  # (1-a)/(1 - a z^-1) (1 - z^-1)/T
        return control.tf2ss(g, inputs=q, outputs=out, name=f"est_{out}")

    def delay(d, inp, out):
        if d == 0:
            return static([[1.0]], inp, out, f"d_{out}")
        return control.tf2ss(control.tf([1.0], [1.0] + [0.0] * d, dt=T), inputs=inp, outputs=out,
                             name=f"d_{out}")

    a, kp, kv, kdp = loop.alpha, loop.kp, loop.kv, loop.kd + loop.pe
    # tau_m = -Kv(e_m - e_s,d/a) - (Kd+Pe) e_m - Kp(q_m - q_s,d/a), and the mirror for the slave
    ctl_m = static([[-kp, -(kv + kdp), kp / a, kv / a]], ["qm", "em", "qsd", "esd"], "taum",
                   "ctl_m")
    ctl_s = static([[-kp, -(kv + kdp), kp * a, kv * a]], ["qs", "es", "qmd", "emd"], "taus",
                   "ctl_s")
    act_d = 1 if loop.actuation == "next_sample" else 0
    blocks = [pm, ps, estimator("qm", "vm", "em"), estimator("qs", "vs", "es"),
              delay(loop.d1, "qm", "qmd"), delay(loop.d1, "em", "emd"),
              delay(loop.d2, "qs", "qsd"), delay(loop.d2, "es", "esd"), ctl_m, ctl_s,
              delay(act_d, "taum", "um"), delay(act_d, "taus", "us")]
    # one external input (a force on the master) only because interconnect needs one
    closed = control.interconnect(blocks, inplist=["plant_um.um"], outlist=["qm"],
                                  check_unused=False)
    return np.linalg.eigvals(closed.A)


def pole_from_corner(cutoff, T):
    """The smoother's pole found numerically from its definition (gain 1/sqrt 2 at the
    cutoff), not from the closed form the code uses."""
    from scipy.optimize import brentq

    w = 2 * np.pi * cutoff * T
    gain = lambda a: abs((1 - a) / (1 - a * np.exp(-1j * w)))  # noqa: E731
    return brentq(lambda a: gain(a) - 2 ** -0.5, 0.0, 1.0 - 1e-15, xtol=1e-15)


def radius_from_control(loop, T, mode):
    lam = control_poles(loop, T, mode)
    # where nothing grounds the two sides, moving both together is an equilibrium: an
    # eigenvalue 1 to machine precision, which the analysis factors out; take it out here
    # too, found numerically rather than by the analysis' rule
    near = np.abs(lam - 1.0)
    if near.min() < 1e-9:
        lam = np.delete(lam, np.argmin(near))
    return float(np.max(np.abs(lam)))


@pytest.mark.parametrize("preset", ["paper-simulation", "paper-experiment"])
@pytest.mark.parametrize("factor", [0.5, 1.0, 1.7])
def test_independent_construction_on_presets(preset, factor):
    cfg = config.load(preset)
    loop = LinearLoop.from_config(cfg)
    T = cfg.period * factor
    for mode in loop.modes():
        ours = stability.spectral_radius(loop, T, mode)
        theirs = radius_from_control(loop, T, mode)
        assert abs(ours - theirs) <= 1e-9 * max(1.0, theirs), (mode, ours, theirs)


def _f(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


@st.composite
def loops(draw):
    velocity = draw(st.sampled_from(["exact", "difference", "filtered"]))
    T = draw(_f(1e-4, 0.02))
    return LinearLoop(
        m_m=draw(_f(0.02, 2)), b_m=draw(_f(0.01, 2)), m_s=draw(_f(0.02, 2)), b_s=draw(_f(0.01, 2)),
        kp=draw(_f(0.1, 30)), kv=draw(_f(0, 3)), kd=draw(_f(0, 1)), pe=draw(_f(0, 0.2)),
        alpha=draw(_f(0.3, 3)), d1=draw(st.integers(0, 4)), d2=draw(st.integers(0, 4)),
        velocity=velocity, cutoff=draw(_f(1, 0.45 / T)) if velocity == "filtered" else None,
        actuation=draw(st.sampled_from(["immediate", "next_sample"])),
        # kp >= 0.1 and a grounding spring of 0 or >= 0.01 keep away from marginal cases,
        # where the two constructions may legitimately disagree about a rounding of 1
        op_k=draw(st.one_of(st.just(0.0), _f(0.01, 20))), op_b=draw(_f(0, 2)),
        wall_k=draw(st.one_of(st.just(0.0), _f(0.01, 500))), wall_b=draw(_f(0, 2)),
        has_wall=True), T


@settings(max_examples=80, deadline=None)
@given(lt=loops(), mode=st.sampled_from(stability.MODES))
@pytest.mark.slow
def test_independent_construction_on_random_loops(lt, mode):
    loop, T = lt
    ours = stability.spectral_radius(loop, T, mode)
    theirs = radius_from_control(loop, T, mode)
    assert abs(ours - theirs) <= 1e-9 * max(1.0, theirs)


# ---- the paper's figure -------------------------------------------------------------------------

def test_eq21_gives_the_papers_6_ms_for_the_rig():
    cfg = config.load("paper-experiment")
    c = cfg.controller
    assert c.kv == 0 and c.pe == 0
    # b > Kp T + 2 Kd  <=>  T < (b - 2 Kd)/Kp, with b = 1/K from M(s) = K/(tau s + 1)
    b = 1.0 / cfg.plant.master.gain
    expected = (b - 2 * c.kd) / c.kp
    got = stability.eq21(cfg)
    assert got["master"] == pytest.approx(expected, rel=1e-12)
    assert f"{got['min'] * 1e3:.4g}" == f"{expected * 1e3:.4g}"
    assert round(got["min"] * 1e3) == 6  # the paper's "T = 0.006 s"


# ---- closed forms ------------------------------------------------------------------------------

def jury_t_max(m, b, kp, kv, kdp):
    """Released, free, symmetric sides, exact velocity, no delay, immediate actuation.

    The relative coordinate e = q_m - q_s sees a sampled spring K = 2 Kp and damper
    B = 2 Kv + Kd + Pe on m e'' + b e' = u; the common one c = q_m + q_s only the damper
    Kd + Pe.  With p = exp(-b T/m), tau = m/b, g1 = (T - tau(1-p))/b, g2 = (1-p)/b the
    relative mode's matrix Phi - Gamma [K B] has
        det = p - g2 B - g1 K p + g2 K tau (1 - p),   tr = 1 + p - g1 K - g2 B,
    and Jury's test (1 - tr + det = K (1-p) T/b > 0 always) leaves det < 1 and
    1 + tr + det > 0; the common mode needs |p - g2 (Kd+Pe)| < 1.  First T that fails."""
    K, B = 2 * kp, 2 * kv + kdp

    def ok(T):
        p = math.exp(-b * T / m)
        tau = m / b
        g1, g2 = (T - tau * (1 - p)) / b, (1 - p) / b
        det = p - g2 * B - g1 * K * p + g2 * K * tau * (1 - p)
        tr = 1 + p - g1 * K - g2 * B
        return det < 1 and 1 + tr + det > 0 and abs(p - g2 * kdp) < 1

    lo, hi = 1e-7, 1e-7
    while ok(hi):
        lo, hi = hi, hi * 1.01
    while hi - lo > 1e-12 * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return hi


@pytest.mark.parametrize("m,b,kp,kv,kdp", [
    (1.217 / 19.34, 1 / 19.34, 8.4, 0.0, 0.0005),   # the rig
    (0.5, 1.0, 1.0, 10.0, 2.002),                  # the paper's simulation gains
    (0.2, 0.05, 30.0, 0.5, 0.1),
])
def test_exact_limit_matches_the_jury_closed_form(m, b, kp, kv, kdp):
    loop = LinearLoop(m_m=m, b_m=b, m_s=m, b_s=b, kp=kp, kv=kv, kd=kdp, pe=0.0, alpha=1.0,
                      d1=0, d2=0, velocity="exact", cutoff=None, actuation="immediate",
                      op_k=0, op_b=0, wall_k=0, wall_b=0, has_wall=False)
    expected = jury_t_max(m, b, kp, kv, kdp)
    lim = stability.find_limit(loop, "released-free", expected / 2,
                               scan=(expected / 50, expected * 20))
    assert lim.T_max == pytest.approx(expected, rel=2e-6)


def test_small_period_limit_is_the_teleoperation_colgate_analogue():
    # Expanding det < 1 for T << m/b gives b + B > K T/2: with K = 2 Kp, B = 2Kv + Kd + Pe,
    #   b > Kp T - 2 Kv - Kd - Pe
    # the stability counterpart of Colgate and Schenkel's passivity condition b > KT/2 + B,
    # and unlike eq. 21 (+2Kd - 2Pe) every damping term helps.  For the rig: T ~ (b + Kd)/Kp.
    m, b, kp, kd = 1.217 / 19.34, 1 / 19.34, 8.4, 0.0005
    loop = LinearLoop(m_m=m, b_m=b, m_s=m, b_s=b, kp=kp, kv=0, kd=kd, pe=0, alpha=1.0,
                      d1=0, d2=0, velocity="exact", cutoff=None, actuation="immediate",
                      op_k=0, op_b=0, wall_k=0, wall_b=0, has_wall=False)
    lim = stability.find_limit(loop, "released-free", 0.003)
    approx = (b + kd) / kp
    assert lim.T_max == pytest.approx(approx, rel=0.03)
    assert lim.T_max > (b - 2 * kd) / kp  # eq. 21 is the more pessimistic here


# ---- the analysis against the nonlinear simulation ------------------------------------------

def _offset_run(cfg, T, mode, n):
    """Full nonlinear C simulation (quantisation, saturation, noise) in `mode` from a 0.1 rad
    master-slave offset, set up here by overrides rather than by the code under test."""
    sets = ["operator.force={type: none}", f"period={float(T)!r}", "plant.slave.q0=0.0",
            "plant.master.q0=0.1", "environment.wall=null", "rt.engage_time=0"]
    if mode.startswith("released"):
        sets += ["operator.stiffness=0", "operator.damping=0"]
    c = config.with_overrides(cfg, sets)
    rows = sim.run(c, "c", n_periods=n)
    e = rows[:, record.index("q", "master")] - rows[:, record.index("q", "slave")]
    w = n // 10
    first = np.sqrt(np.mean(e[:w] ** 2))
    last = np.sqrt(np.mean(e[-w:] ** 2)) if np.isfinite(e).all() else math.inf
    return last / first


@pytest.mark.parametrize("preset,sets", [
    ("paper-experiment", []),                                              # delay-free
    ("paper-experiment", ["controller.delay.forward=2", "controller.delay.backward=2",
                          "controller.kd=0.03"]),                          # delayed
    ("paper-simulation", []),                                              # delayed, Kv large
])
def test_simulation_decays_below_t_max_and_grows_above(preset, sets):
    cfg = config.load(preset, sets)
    loop = LinearLoop.from_config(cfg)
    mode = "released-free"
    lim = stability.find_limit(loop, mode, cfg.period)
    assert math.isfinite(lim.T_max)
    for factor, should_grow in ((0.9, False), (1.1, True)):
        T = factor * lim.T_max
        rho = stability.spectral_radius(loop, T, mode)
        assert (rho > 1) == should_grow
        n = int(min(150_000, max(3000, 10 / abs(math.log(rho)))))
        growth = _offset_run(cfg, T, mode, n)
        assert (growth > 1) == should_grow, (factor, rho, growth)


def test_linear_simulation_decays_at_the_predicted_rate():
    # ideal sensors, no saturation: the C loop is then exactly the analysed linear system
    cfg = config.load("paper-simulation", ["sensors.encoder=null", "sensors.force=null",
                                           "operator.force={type: none}", "environment.wall=null",
                                           "plant.master.q0=0.1", "rt.engage_time=0"])
    loop = LinearLoop.from_config(cfg)
    rho = stability.spectral_radius(loop, cfg.period, "held-free")
    rows = sim.run(cfg, "c", n_periods=6000)
    q = rows[:, record.index("q", "master")]
    k0, k1 = 2000, 6000
    measured = (abs(q[k1 - 1]) / abs(q[k0])) ** (1 / (k1 - 1 - k0))
    assert measured == pytest.approx(rho, abs=2e-5)


# ---- windows, JSON, gate ----------------------------------------------------------------------

def test_non_monotone_windows_are_reported_and_real():
    cfg = config.load("paper-simulation")
    lim = stability.limits(cfg)["held-contact"]
    assert lim.non_monotone
    loop = LinearLoop.from_config(cfg)
    lo, hi = lim.windows[0]
    assert lo > lim.T_max
    mid = 0.5 * (lo + hi)
    # stable inside the window, unstable between T_max and it, by the second construction
    assert radius_from_control(loop, mid, "held-contact") < 1
    assert radius_from_control(loop, 0.5 * (lim.T_max + lo), "held-contact") > 1


@pytest.mark.slow
def test_analyze_json_has_the_promised_keys():
    r = run_cli("analyze", "paper-experiment", "--json", "--suggest")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    for k in ("period", "eq21_T_max", "kd_rule_ok", "modes", "stable", "validation", "suggest"):
        assert k in d
    assert set(d["eq21_T_max"]) >= {"master", "slave", "min"}
    assert set(d["modes"]) == set(stability.MODES)
    for m in d["modes"].values():
        assert {"spectral_radius", "T_max", "non_monotone"} <= set(m)
    assert d["stable"] is True
    assert [v["factor"] for v in d["validation"]] == [0.9, 1.1]
    assert all(v["agrees_with_linear"] for v in d["validation"])
    assert d["suggest"]["period"] == pytest.approx(0.8 * d["T_max"])


@pytest.mark.slow
def test_suggested_kp_keeps_the_margin():
    from bilateral.analysis import maps as stability_map

    cfg = config.load("paper-experiment")
    s = stability_map.suggest(cfg, 0.8)
    from dataclasses import replace

    def t_max(kp):
        c = replace(cfg, controller=replace(cfg.controller, kp=kp))
        return min(lim.T_max for lim in stability.limits(c).values())

    assert cfg.period <= 0.8 * t_max(s["kp"]) * (1 + 1e-4)
    assert cfg.period > 0.8 * t_max(s["kp"] * 1.01)


@pytest.mark.slow
def test_gate_refuses_and_allow_unstable_shows_the_divergence(tmp_path):
    out = tmp_path / "u.mcap"
    # 9 ms: spectral radius 1.0017 once the operator lets go at 23.5 s (released-free)
    args = ["simulate", "paper-experiment", "--set", "period=0.009", "--set",
            "operator.release=23.5", "--out", str(out), "-q"]
    r = run_cli(*args)
    assert r.returncode == 3
    line = r.stderr.strip()
    assert "released-free" in line and "T_max = 6.22" in line and "margin" in line
    assert len(line.splitlines()) == 1 and not out.exists()

    r = run_cli(*args, "--allow-unstable")
    assert r.returncode == 0, r.stderr
    from bilateral.trace import read_trace

    t = read_trace(out)
    assert t.summary["verdict"] == "unstable"
    assert "grows" in t.summary["reason"]
    assert any("overridden" in e["message"] for e in t.events)


@pytest.mark.slow
def test_map_2d_png(tmp_path):
    png = tmp_path / "m.png"
    r = run_cli("analyze", "paper-experiment", "--no-validate", "--map", "period=0.001:0.009:8",
                "--map", "controller.kp=1:15:8", "--plot", str(png))
    assert r.returncode == 0, r.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    r = run_cli("analyze", "paper-experiment", "--no-validate", "--map", "controller.kp=1:x:8")
    assert r.returncode == 2 and r.stderr.startswith("--map:1: controller.kp:")


# ---- the analysed matrix is the C loop's own dynamics -----------------------------------------

def _states(cfg, rows, loop):
    """The analysis' state vector rebuilt from the C loop's records, column by column."""
    L = linear_loop._Layout(loop)
    c = lambda f, side: rows[:, record.index(f, side)]  # noqa: E731

    def ago(a, d):
        return np.concatenate([np.full(d, np.nan), a[:-d]]) if d else a

    X = np.full((len(rows), L.n), np.nan)
    X[:, L.qm], X[:, L.vm] = c("q", "master"), c("v", "master")
    X[:, L.qs], X[:, L.vs] = c("q", "slave"), c("v", "slave")
    qm, qs = c("q_meas", "master"), c("q_meas", "slave")
    em, es = c("v_est", "master"), c("v_est", "slave")
    if L.pm is not None:
        X[:, L.pm], X[:, L.ps] = ago(qm, 1), ago(qs, 1)
    if L.fm is not None:
        X[:, L.fm], X[:, L.fs] = ago(em, 1), ago(es, 1)
    for lines, sig in ((L.line_qm, qm), (L.line_vm, em), (L.line_qs, qs), (L.line_vs, es)):
        for i, idx in enumerate(lines):
            X[:, idx] = ago(sig, i + 1)
    if L.um is not None:
        X[:, L.um], X[:, L.us] = ago(c("command", "master"), 1), ago(c("command", "slave"), 1)
    return X


@pytest.mark.parametrize("sets", [
    [],
    ["controller.velocity=filtered", "controller.filter_cutoff=20"],
    ["controller.actuation=next_sample", "controller.alpha=2.0"],
    ["controller.delay.forward=3", "controller.delay.backward=0", "controller.velocity=exact"],
    ["controller.velocity=filtered", "controller.filter_cutoff=30",
     "controller.actuation=next_sample", "controller.delay.forward=2", "controller.alpha=1.5"],
])
@pytest.mark.parametrize("mode", stability.MODES)
def test_c_loop_evolves_by_the_analysed_matrix(sets, mode):
    # ideal sensors, no saturation, no exogenous force: the C loop is then linear, and its
    # state increments must obey dx[k+1] = A dx[k] (increments cancel the constant inputs:
    # the wall's K_e q_w, the equilibrium offsets)
    base = ["sensors.encoder=null", "sensors.force=null", "controller.saturation=null",
            "operator.force={type: none}", "plant.master.q0=0.3", "plant.slave.q0=-0.2",
            # the raw response to the start offset, which the start-up blend would absorb
            "rt.engage_time=0"]
    base += (["environment.wall={position: -100.0, stiffness: 30.0, damping: 0.5}"]
             if mode.endswith("contact") else ["environment.wall=null"])
    if mode.startswith("released"):
        base += ["operator.stiffness=0", "operator.damping=0"]
    cfg = config.load("paper-simulation", base + sets)
    loop = LinearLoop.from_config(cfg)
    X = _states(cfg, sim.run(cfg, "c", n_periods=60), loop)
    A, _ = stability.closed_loop(loop, cfg.period, mode)
    D = np.diff(X, axis=0)[12:]  # past the start, where the channel is primed
    err = D[1:] - D[:-1] @ A.T
    # the one thing the linear model leaves out here: the drive receives the command in
    # whole microvolts, a rounding of at most 0.5 uV per period, through each plant's Gamma
    gam = max(np.abs(model.zoh(*model.side_matrices(p.mass, p.damping, 10.0, 1.0),
                               cfg.period)[1]).max()
              for p in (cfg.plant.master, cfg.plant.slave))
    assert np.abs(err).max() <= 1e-9 * np.abs(D).max() + 4 * 0.5e-6 * gam


# ---- edges: marginal loops, narrow bands, far periods ----------------------------------------

def test_kp_zero_is_marginal_and_refused():
    cfg = config.load("paper-experiment", ["controller.kp=0"])
    g = stability.gate(cfg)
    assert not g.ok and "marginally stable" in g.message


@pytest.mark.slow
def test_narrow_aliasing_band_is_found():
    # a stiff wall on the slave: unstable only in a band about 2 ms wide near T = pi/omega_wall,
    # which a plain geometric scan (4% steps) stepped over (the review's counter-example)
    loop = LinearLoop(m_m=0.7696, b_m=0.0655, m_s=1.7032, b_s=0.0683, kp=2.4077, kv=1.4705,
                      kd=0.2387, pe=0.0554, alpha=2.5377, d1=0, d2=4, velocity="exact",
                      cutoff=None, actuation="immediate", op_k=0.3055, op_b=0.4945,
                      wall_k=1616.25, wall_b=0.8364, has_wall=True)
    dense = np.linspace(0.09, 0.11, 4001)
    band = [T for T in dense if stability.spectral_radius(loop, T, "held-contact") >= 1]
    assert band and max(band) - min(band) < 0.005          # the band is real and narrow
    lim = stability.find_limit(loop, "held-contact", 0.0183)
    assert lim.T_max <= min(band) * (1 + 1e-5)
    assert lim.windows and lim.windows[0][0] >= max(band) * (1 - 1e-5)  # and stable above it


@pytest.mark.parametrize("preset,period",
                         [("paper-simulation", 0.0003), ("paper-experiment", 3e-5)])
def test_t_max_does_not_depend_on_how_small_the_period_is(preset, period):
    ref = min(lim.T_max for lim in stability.limits(config.load(preset)).values())
    small = min(lim.T_max
                for lim in stability.limits(config.load(preset, [f"period={period}"])).values())
    assert small == pytest.approx(ref, rel=1e-5)


def test_allow_unstable_shows_the_divergence_without_help(tmp_path):
    out = tmp_path / "u.mcap"
    r = run_cli("simulate", "paper-experiment", "--set", "period=0.009", "--allow-unstable",
                "--out", str(out), "-q")
    assert r.returncode == 0, r.stderr
    assert "lets go" in r.stderr
    from bilateral.trace import read_trace

    assert read_trace(out).summary["verdict"] == "unstable"


@pytest.mark.parametrize("args,prefix", [
    (["simulate", "--out", "/nonexistent/dir/x.mcap"], "--out:1: out:"),
    (["simulate", "--plot", "/nonexistent/dir/x.png", "--no-trace"], "--plot:1: plot:"),
    (["analyze", "--map", "period=0:0.01:5"], "--map:1: period:"),
    (["analyze", "--map", "controller.kpp=1:2:3"], "--map:1: controller.kpp:"),
    # once refused only by the model, with no file:line; now by the schema's range
    (["simulate", "--set", "environment.wall.stiffness=1e300", "--no-trace"],
     "--set:1: environment.wall.stiffness: must be at most"),
])
def test_bad_outputs_and_axes_are_one_line_exit_2(args, prefix):
    r = run_cli(*args)
    assert r.returncode == 2
    assert r.stderr.strip().startswith(prefix) and len(r.stderr.strip().splitlines()) == 1, r.stderr
