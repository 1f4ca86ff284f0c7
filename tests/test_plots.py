"""The figures of `simulate --plot`, `inspect --plot` and `analyze --plot`, read through
matplotlib's object model (axes, labels, legends, artists, bounding boxes), never by pixels.

Each test runs the command in-process with the figure builder wrapped, so the figure checked
is the one the command drew and saved, and checks it against what the config, the trace and
the analysis say: the title's T and gains are the config's, the verdict the run's, the fault
lines sit at the trace's fault onsets and clears, the "stable to the end of the scan" markers
are where the exact analysis finds no limit, at its scan's end.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from matplotlib.lines import Line2D

from bilateral import cli, config, record
from bilateral.analysis import maps, stability, transparency
from bilateral.inspect import plots
from bilateral.inspect import report as insp
from bilateral.trace import TraceWriter, read_trace

UNIT = re.compile(r"\([^()]+\)\s*$")     # "... (unit)" at the end of a label


@pytest.fixture
def capture(monkeypatch):
    """capture(module, name): wrap the figure builder ``module.name`` so every Figure it
    returns is kept; returns that list."""

    def wrap(module, name):
        figs = []
        real = getattr(module, name)

        def spy(*a, **kw):
            fig = real(*a, **kw)
            figs.append(fig)
            return fig

        monkeypatch.setattr(module, name, spy)
        return figs

    return wrap


# ---- checks through the object model ---------------------------------------------------------

def drawn(fig):
    fig.canvas.draw()       # runs the layout engine: bounding boxes are final after this
    return fig.canvas.get_renderer()


def data_axes(fig):
    """The plotting axes (not colour bars)."""
    return [a for a in fig.axes if a.get_label() != "<colorbar>"]


def has_unit(label: str) -> bool:
    return bool(UNIT.search(label.replace("\n", " ")))


def inside(bb, outer, tol=1.0) -> bool:
    return (bb.x0 >= outer.x0 - tol and bb.x1 <= outer.x1 + tol
            and bb.y0 >= outer.y0 - tol and bb.y1 <= outer.y1 + tol)


def line_visible_in(line: Line2D, ax) -> bool:
    """Some finite point of the line lies in the axes' data area, and it is drawn with a
    line or a marker."""
    styled = (line.get_linestyle() not in ("None", "", " ") and line.get_linewidth() > 0) or \
        line.get_marker() not in ("None", "", " ", None)
    xy = line.get_transform().transform(np.asarray(line.get_xydata(), dtype=float))
    xy = xy[np.isfinite(xy).all(axis=1)]
    bb = ax.get_window_extent()
    return styled and line.get_visible() and any(
        bb.x0 - 1 <= x <= bb.x1 + 1 and bb.y0 - 1 <= y <= bb.y1 + 1 for x, y in xy)


def assert_legend_outside(fig, renderer, legend, axes):
    lb = legend.get_window_extent(renderer)
    assert inside(lb, fig.bbox), (lb, fig.bbox)          # not cut off
    for a in axes:
        assert not lb.overlaps(a.get_window_extent(renderer)), (legend, a)


def assert_entries_drawn(ax, legend):
    """Every legend entry names an artist of ``ax`` that is visible in its data area."""
    for text in legend.get_texts():
        label = text.get_text()
        artists = [c for c in ax.get_children() if getattr(c, "get_label", None)
                   and c.get_label() == label]
        assert artists, f"legend entry {label!r} names no artist"
        ok = False
        for art in artists:
            if isinstance(art, Line2D):
                ok = ok or line_visible_in(art, ax)
            else:   # a patch (a band, a histogram): visible where it overlaps the data area
                ok = ok or art.get_window_extent().overlaps(ax.get_window_extent())
        assert ok, f"legend entry {label!r}: nothing of it is visible in the axes"


def assert_title(text: str, cfg, verdict: str):
    c = cfg.controller
    assert cfg.name in text
    assert f"T = {cfg.period * 1e3:g} ms" in text
    for k in ("kp", "kv", "kd", "pe"):
        assert f"{k} = {getattr(c, k):g}" in text, k
    assert f"d1 = {c.delay.forward}, d2 = {c.delay.backward} samples" in text
    assert f"verdict: {verdict}" in text


def lines_at(ax, x, color):
    """Vertical lines of ``color`` at data x (a fault marker)."""
    from matplotlib.colors import same_color

    return [ln for ln in ax.get_lines() if same_color(ln.get_color(), color)
            and np.allclose(ln.get_xdata(), x)]


# ---- simulate --plot ---------------------------------------------------------------------------

SIM = ("paper-simulation", "--set", "controller.delay.forward=2")


@pytest.fixture(scope="module")
def sim_trace(tmp_path_factory):
    out = tmp_path_factory.mktemp("plots") / "s.mcap"
    assert cli.main(["simulate", *SIM, "--periods", "1500", "--out", str(out), "-q"]) == 0
    return out


def test_simulate_plot(tmp_path, capture):
    figs = capture(plots, "build_paper_figure")
    png, out = tmp_path / "s.png", tmp_path / "s.mcap"
    assert cli.main(["simulate", *SIM, "--periods", "1500", "--out", str(out), "--plot",
                     str(png), "-q"]) == 0
    assert len(figs) == 1 and png.exists()
    fig = figs[0]
    r = drawn(fig)
    cfg = config.load(SIM[0], [SIM[2]])
    assert cfg.controller.delay.forward != cfg.controller.delay.backward   # d1/d2 told apart
    assert_title(fig._suptitle.get_text(), cfg, read_trace(out).summary["verdict"])
    axes = data_axes(fig)
    # lock-step: the three paper panels and no wake-latency panel
    assert len(axes) == 3
    assert fig.canvas.get_width_height() == plots.figure_size_px(3)
    for a in axes:
        assert a.get_xlabel() == "time (s)"
        assert has_unit(a.get_ylabel()), a.get_ylabel()
        assert "latency" not in a.get_xlabel() + a.get_title()
    # the force axes in the plant's force units (trace.format: "plant force units", V)
    for a in (axes[0], axes[2]):
        assert "plant units" in a.get_ylabel() and "V" in a.get_ylabel()
    assert axes[1].get_ylabel() == "position (rad)"
    for a in axes:
        leg = a.get_legend()
        assert leg is not None
        assert_legend_outside(fig, r, leg, axes)
        assert_entries_drawn(a, leg)
    # no fault in this run: no fault marker
    assert not any("fault" in t.get_text() for a in axes for t in a.get_legend().get_texts())


# ---- inspect --plot ----------------------------------------------------------------------------

def realtime_trace_with_fault(path, sim_path, on_k=600, clear_k=900):
    """The simulated rows dressed as a real-time run (wake latencies), with a fault word
    from ``on_k`` that the loop's reset clears at ``clear_k``."""
    tr = read_trace(sim_path)
    rows = tr.rows.copy()
    rng = np.random.default_rng(1)
    rows[:, record.index("wake_latency_ns")] = np.rint(rng.lognormal(np.log(25e3), 0.5,
                                                                     len(rows)))
    rows[:, record.index("compute_ns")] = 2000.0
    k = rows[:, record.index("k")].astype(int)
    rows[(k >= on_k) & (k < clear_k), record.index("fault")] = 128     # e-stop
    with TraceWriter(path, n_joints=tr.n_joints, config_name=tr.config_name,
                     config_hash=tr.config_hash, config_yaml=tr.config_yaml,
                     metadata={"run": {"mode": "real-time", "driver": "sim"}}) as w:
        w.write(rows)
    t = rows[:, record.index("t")]
    return float(t[k == on_k][0]), float(t[k == clear_k][0])


def test_inspect_plot_realtime_with_fault_and_clear(tmp_path, sim_trace, capture):
    t_on, t_clear = realtime_trace_with_fault(tmp_path / "rt.mcap", sim_trace)
    rep, _, _ = insp.inspect_trace(tmp_path / "rt.mcap")
    assert [(f["t"], f["cleared_t"]) for f in rep["faults"]] == [(t_on, t_clear)]
    figs = capture(plots, "build_paper_figure")
    assert cli.main(["inspect", str(tmp_path / "rt.mcap"), "--plot",
                     str(tmp_path / "rt.png")]) == 0
    fig = figs[0]
    r = drawn(fig)
    axes = data_axes(fig)
    assert len(axes) == 4 and fig.canvas.get_width_height() == plots.figure_size_px(4)
    cfg = config.load(SIM[0], [SIM[2]])
    assert_title(fig._suptitle.get_text(), cfg, rep["verdict"]["verdict"])
    assert "real-time" in fig._suptitle.get_text()
    lat = axes[3]
    assert lat.get_xlabel() == "wake latency (us)" and has_unit(lat.get_ylabel())
    for a in axes[:3]:
        assert a.get_xlabel() == "time (s)" and has_unit(a.get_ylabel())
        # an onset and a clear marker in every paper panel, at the trace's times, inside it
        on = lines_at(a, t_on, plots.FAULT_STYLE["color"])
        off = lines_at(a, t_clear, plots.CLEAR_STYLE["color"])
        assert len(on) == 1 and len(off) == 1, a.get_title()
        assert line_visible_in(on[0], a) and line_visible_in(off[0], a)
        # no label spills out of its panel
        for t in a.texts:
            assert inside(t.get_window_extent(r), a.get_window_extent(r)), t.get_text()
    labels = [t.get_text() for t in axes[0].get_legend().get_texts()]
    assert "fault onset: e-stop" in labels and "fault cleared (reset)" in labels
    for a in axes:
        leg = a.get_legend()
        assert leg is not None, a.get_title()
        assert_legend_outside(fig, r, leg, axes)
        assert_entries_drawn(a, leg)


def test_inspect_plot_of_a_lockstep_trace_has_no_latency_panel(tmp_path, sim_trace, capture):
    figs = capture(plots, "build_paper_figure")
    assert cli.main(["inspect", str(sim_trace), "--plot", str(tmp_path / "i.png")]) == 0
    fig = figs[0]
    drawn(fig)
    axes = data_axes(fig)
    assert len(axes) == 3 and fig.canvas.get_width_height() == plots.figure_size_px(3)
    assert not any("latency" in a.get_xlabel() + a.get_title() for a in axes)
    rep, _, _ = insp.inspect_trace(sim_trace)
    assert rep["timing"]["clock"].startswith("virtual")
    assert_title(fig._suptitle.get_text(), config.load(SIM[0], [SIM[2]]),
                 rep["verdict"]["verdict"])


# ---- analyze --plot ----------------------------------------------------------------------------

def analyze_json(capsys, *args) -> dict:
    capsys.readouterr()
    cli.main(["analyze", "paper-experiment", "--no-validate", "--no-absolute", "--json",
              *args])
    return json.loads(capsys.readouterr().out)


def test_analyze_1d_map_shows_stable_to_the_end_of_the_scan(tmp_path, capsys, capture):
    figs = capture(maps, "build_1d")
    rep = analyze_json(capsys, "--map", "controller.kp=1:15:8", "--plot", str(tmp_path / "m.png"))
    fig = figs[0]
    r = drawn(fig)
    (a,) = data_axes(fig)
    cfg = config.load("paper-experiment")
    assert_title(a.get_title(), cfg, "stable" if rep["stable"] else "unstable")
    assert a.get_xlabel() == "controller.kp (V/rad)" and a.get_ylabel() == "T_max (ms)"
    # where the exact analysis finds no limit in any mode, the marker at its scan's end
    x = np.array(rep["map"]["x"])
    none = np.array([all(v[i] is None for v in rep["map"]["T_max"].values())
                     for i in range(len(x))])
    assert none.any() and not none.all()    # both cases in this map (Kp < 5 has no limit)
    beyond = [ln for ln in a.get_lines() if ln.get_gid() == "beyond-scan"]
    assert len(beyond) == 1
    ln = beyond[0]
    assert "stable to the end of the scan" in ln.get_label()
    assert ln.get_marker() not in ("None", "", None)
    y = np.asarray(ln.get_ydata(), dtype=float)
    np.testing.assert_array_equal(np.isfinite(y), none)
    for xi, yi in zip(x[none], y[none], strict=True):
        c = config.with_overrides(cfg, [f"controller.kp={float(xi)!r}"])
        ends = {lim.scan[1] for lim in stability.limits(c).values()}
        assert len(ends) == 1 and yi == pytest.approx(ends.pop() * 1e3)
    leg = a.get_legend()
    assert ln.get_label() in [t.get_text() for t in leg.get_texts()]
    assert_legend_outside(fig, r, leg, [a])
    assert_entries_drawn(a, leg)


def test_analyze_1d_period_map(tmp_path, capsys, capture):
    figs = capture(maps, "build_1d")
    analyze_json(capsys, "--map", "period=0.001:0.009:6", "--plot", str(tmp_path / "m.png"))
    fig = figs[0]
    r = drawn(fig)
    (a,) = data_axes(fig)
    assert a.get_xlabel() == "T (ms)" and has_unit(a.get_ylabel())
    assert_legend_outside(fig, r, a.get_legend(), [a])
    assert_entries_drawn(a, a.get_legend())


@pytest.mark.parametrize("kp, crossed", [("1:15:5", True), ("1:3:3", False)])
def test_analyze_2d_map(tmp_path, capsys, capture, kp, crossed):
    from matplotlib.colors import same_color

    figs = capture(maps, "build_2d")
    rep = analyze_json(capsys, "--map", "period=0.001:0.009:5", "--map",
                       f"controller.kp={kp}", "--plot", str(tmp_path / "m.png"))
    fig = figs[0]
    r = drawn(fig)
    (a,) = data_axes(fig)
    cfg = config.load("paper-experiment")
    assert_title(a.get_title(), cfg, "stable" if rep["stable"] else "unstable")
    assert a.get_xlabel() == "T (s)" and a.get_ylabel() == "controller.kp (V/rad)"
    (cbar,) = [x for x in fig.axes if x.get_label() == "<colorbar>"]
    assert has_unit(cbar.get_ylabel()) or "dimensionless" in cbar.get_ylabel()
    frac = rep["map"]["stable_fraction"]
    assert (0 < frac < 1) == crossed
    (leg,) = fig.legends
    assert_legend_outside(fig, r, leg, fig.axes)
    labels = [t.get_text() for t in leg.get_texts()]
    exact = "exact boundary, configured terminations (rho = 1)"
    assert (exact in labels) == crossed
    if not crossed:
        assert "exact" in leg.get_title().get_text()      # said, not drawn
    # every boundary entry has its contour drawn in the axes, in its colour
    contours = [c for c in a.collections if hasattr(c, "levels")]
    for h, label in zip(leg.legend_handles, labels, strict=True):
        if "boundary" in label:
            assert any(same_color(c.get_edgecolor()[0], h.get_color()) for c in contours), label
    # the configured point, where the config says
    star = [ln for ln in a.get_lines() if ln.get_marker() == "*"]
    in_map = 1 <= cfg.controller.kp <= float(kp.split(":")[1])
    assert len(star) == in_map
    if star:
        assert (star[0].get_xdata()[0], star[0].get_ydata()[0]) == (cfg.period,
                                                                    cfg.controller.kp)
        assert line_visible_in(star[0], a)


def test_analyze_transparency_plot(tmp_path, capsys, capture):
    figs = capture(transparency, "build_figure")
    rep = analyze_json(capsys, "--transparency", "--plot", str(tmp_path / "t.png"))
    fig = figs[0]
    r = drawn(fig)
    axes = data_axes(fig)
    assert len(axes) == 2
    assert_title(fig._suptitle.get_text(), config.load("paper-experiment"),
                 "stable" if rep["stable"] else "unstable")
    for a in axes:
        assert a.get_xlabel() == "frequency (Hz)" and has_unit(a.get_ylabel())
        assert_legend_outside(fig, r, a.get_legend(), axes)
        assert_entries_drawn(a, a.get_legend())
