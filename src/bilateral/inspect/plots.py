"""Paper-style figures: operator force (Fig. 3), positions (Fig. 4), forces (Fig. 5), and for
a real-time trace the wake-latency histogram, with a marker at every fault onset and clear.

The rows stream through an :class:`Envelope`, which keeps the minimum and maximum of each
signal per time bucket and halves its resolution whenever it fills, so an hour at 1 kHz
plots from a few thousand points with every spike still visible.  The figures are built as
:class:`matplotlib.figure.Figure` objects on an Agg canvas (no pyplot, no display), so this
works on a headless RT PC and tests can read them through matplotlib's object model.

The figure helpers here (:func:`caption`, :func:`legend_outside`) are shared by the analysis
plots (``analysis.maps``, ``analysis.transparency``).
"""

from __future__ import annotations

import numpy as np

from .. import record

# The figure's pixel size is part of the interface (tests and reports rely on it).
DPI = 100
WIDTH_IN = 9.0
PANEL_IN = 2.75
EXTRA_IN = 0.3

# Forces are in the plant's units (trace.format.JOINT_FIELDS: f_ext, f_meas, f_star are "plant
# force units", the commands "plant input units (V on the rig)"; the force sensor's sensitivity
# turns newtons into the same volts)
FORCE_UNIT = "plant units, V on the rig"
FAULT_STYLE = {"color": "tab:purple", "ls": "--", "lw": 1.0}
CLEAR_STYLE = {"color": "tab:cyan", "ls": "-.", "lw": 1.2}

SIGNALS = (  # (key, field, side): what the paper's figures show
    ("f_star", "f_star", "master"),
    ("f_h", "f", "master"),
    ("q_m", "q", "master"),
    ("q_s", "q", "slave"),
    ("u_m", "applied", "master"),
    ("u_s", "applied", "slave"),
    ("f_e", "f", "slave"),
)


def figure_size_px(panels: int) -> tuple[int, int]:
    """(width, height) in pixels of a figure with ``panels`` panels."""
    return round(WIDTH_IN * DPI), round((PANEL_IN * panels + EXTRA_IN) * DPI)


class Envelope:
    """Streaming min/max decimation of the paper's signals to at most ``2 * cap`` buckets.

    ``signals`` maps the generic names in :data:`SIGNALS` to record fields: ``q`` and ``f``
    become the plant's truth or the sensors' readings as the caller chooses.
    """

    def __init__(self, n_joints: int, joint: int = 0, measured: bool = False, cap: int = 2000):
        self.cap = cap
        q, f = ("q_meas", "f_meas") if measured else ("q", "f_ext")
        names = {"q": q, "f": f}
        self.keys = [k for k, _, _ in SIGNALS]
        self.cols = [record.index("t")] + [
            record.index(names.get(fl, fl), side, joint, n_joints) for _, fl, side in SIGNALS]
        self.width = 1                     # rows per bucket
        self.t: list[np.ndarray] = []      # bucket start times
        self.lo: list[np.ndarray] = []
        self.hi: list[np.ndarray] = []
        self.n_buckets = 0
        self.carry: np.ndarray | None = None   # rows not yet filling a bucket

    def update(self, rows: np.ndarray) -> None:
        x = rows[:, self.cols]
        if self.carry is not None:
            x = np.vstack([self.carry, x])
        w = self.width
        full = len(x) // w * w
        if full:
            b = x[:full].reshape(-1, w, x.shape[1])
            # copies: a view would keep the whole batch alive until the next halving
            self.t.append(b[:, 0, 0].copy())
            # fmin/fmax skip NaN unless every value in the bucket is NaN
            self.lo.append(np.fmin.reduce(b[:, :, 1:], axis=1))
            self.hi.append(np.fmax.reduce(b[:, :, 1:], axis=1))
            self.n_buckets += len(b)
        self.carry = x[full:] if full < len(x) else None
        if self.n_buckets > 2 * self.cap:
            self._halve()

    def _halve(self) -> None:
        t, lo, hi = (np.concatenate(a) for a in (self.t, self.lo, self.hi))
        n = len(t) // 2 * 2
        t2, lo2, hi2 = t[:n:2], np.fmin(lo[:n:2], lo[1:n:2]), np.fmax(hi[:n:2], hi[1:n:2])
        if n < len(t):  # an odd last bucket stays as it is
            t2, lo2, hi2 = (np.concatenate([a, b[n:]]) for a, b in ((t2, t), (lo2, lo), (hi2, hi)))
        self.t, self.lo, self.hi = [t2], [lo2], [hi2]
        self.n_buckets = len(t2)
        self.width *= 2

    def series(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """name -> (t, y) drawn as a zig-zag through each bucket's min and max."""
        ts, los, his = (list(a) for a in (self.t, self.lo, self.hi))
        if self.carry is not None and len(self.carry):
            c = self.carry
            ts.append(c[:1, 0])
            los.append(np.fmin.reduce(c[:, 1:], axis=0)[None])
            his.append(np.fmax.reduce(c[:, 1:], axis=0)[None])
        if not ts:
            return {k: (np.empty(0), np.empty(0)) for k in self.keys}
        t, lo, hi = np.concatenate(ts), np.concatenate(los), np.concatenate(his)
        tt = np.repeat(t, 2)
        out = {}
        for i, k in enumerate(self.keys):
            y = np.empty(2 * len(t))
            y[0::2], y[1::2] = lo[:, i], hi[:, i]
            out[k] = (tt, y)
        return out


def caption(cfg, verdict: str | None = None) -> str:
    """T, the gains (as the config names them), the delays and the verdict, for a title."""
    if cfg is None:
        return "config not readable" + (f"; verdict: {verdict}" if verdict else "")
    c = cfg.controller
    delays = f"delays d1 = {c.delay.forward}, d2 = {c.delay.backward} samples"
    ch = getattr(cfg, "channel", None)
    if ch is not None:
        for side, d in (("forward", ch.forward.delay), ("backward", ch.backward.delay)):
            if d.type == "uniform":
                delays += f", {side} uniform {d.min}..{d.max}"
            elif d.type == "trace":
                delays += f", {side} replayed ({len(d.samples)} samples)"
    arch = "" if c.architecture == "position-position" else f"{c.architecture}, "
    text = (f"T = {cfg.period * 1e3:g} ms, {arch}kp = {c.kp:g}, kv = {c.kv:g}, "
            f"kd = {c.kd:g}, pe = {c.pe:g}, {delays}")
    return text + (f"; verdict: {verdict}" if verdict else "")


def legend_outside(ax, **kw):
    """The axes' legend to the right of its data area, never over the curves (the layout
    engine makes room for it)."""
    kw = {"loc": "upper left", "bbox_to_anchor": (1.01, 1.0), "borderaxespad": 0.0,
          "fontsize": 8, **kw}
    return ax.legend(**kw)


def new_figure(width_in: float, height_in: float, dpi: int = DPI):
    """A constrained-layout Figure on its own Agg canvas (pyplot's global state untouched)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _fault_label(faults) -> str:
    names: list[str] = []
    for f in faults:
        if f["names"] not in names:
            names.append(f["names"])
    text = "; ".join(names)
    return "fault onset: " + (text if len(text) <= 40 else text[:37] + "...")


def build_paper_figure(series: dict, *, title: str = "", wall: float | None = None,
                       faults=(), latency_us: dict | None = None, latency_note: str = "",
                       measured: bool = False):
    """The figure as a :class:`matplotlib.figure.Figure`.

    ``faults`` are the run's fault dicts (``t``, ``names``, ``cleared_t``; summary or inspect
    report): a line at each onset and at each clear, in every panel, with their legend
    entries in the first.  ``latency_us`` is a 1 us-bin histogram {bin: count}: the fourth
    panel is drawn when it is not None (a real-time run), with ``latency_note`` when it is
    empty; a lock-step run has no wake latency and passes None.
    """
    panels = 3 if latency_us is None else 4
    w, h = figure_size_px(panels)
    fig = new_figure(w / DPI, h / DPI)
    gs = fig.add_gridspec(panels, 1)
    ax = [fig.add_subplot(gs[0])]
    ax += [fig.add_subplot(gs[i], sharex=ax[0]) for i in (1, 2)]
    suffix = " (measured)" if measured else ""

    def line(a, key, **kw):
        t, y = series[key]
        # a diverged run reaches values the axis transforms cannot handle; beyond 1e100 the
        # picture says the same thing
        y = np.where(np.isfinite(y), np.clip(y, -1e100, 1e100), np.nan)
        if len(t) and np.isfinite(y).any():
            a.plot(t, y, **kw)

    line(ax[0], "f_star", color="k", lw=1.2, label="exogenous F*")
    line(ax[0], "f_h", color="tab:gray", lw=0.8, label="operator on handle f_h" + suffix)
    ax[0].set_ylabel(f"operator force\n({FORCE_UNIT})")
    ax[0].set_title("Fig. 3 - external force generated by the operator", fontsize=10, loc="left")

    line(ax[1], "q_m", label="master q_m" + suffix, color="tab:blue")
    line(ax[1], "q_s", label="slave q_s" + suffix, color="tab:red")
    if wall is not None:
        ax[1].axhline(wall, color="k", ls=":", lw=1, label=f"wall {wall:g} rad")
    ax[1].set_ylabel("position (rad)")
    ax[1].set_title("Fig. 4 - master and slave positions", fontsize=10, loc="left")

    line(ax[2], "u_m", label="master controller F_m", color="tab:blue")
    line(ax[2], "u_s", label="slave controller F_s", color="tab:red")
    line(ax[2], "f_e", label="environment on slave f_e" + suffix, color="tab:green", lw=0.8)
    ax[2].set_ylabel(f"force\n({FORCE_UNIT})")
    ax[2].set_title("Fig. 5 - master and slave forces", fontsize=10, loc="left")

    faults = list(faults)
    for i, a in enumerate(ax):
        # one legend entry each for the onsets and the clears, in the first panel's legend
        for k, f in enumerate(faults):
            a.axvline(f["t"], **FAULT_STYLE,
                      label=_fault_label(faults) if i == 0 and k == 0 else None)
        cleared = [f["cleared_t"] for f in faults if f.get("cleared_t") is not None]
        for k, tc in enumerate(cleared):
            a.axvline(tc, **CLEAR_STYLE,
                      label="fault cleared (reset)" if i == 0 and k == 0 else None)
        a.set_xlabel("time (s)")
        a.grid(alpha=0.3)
        if a.get_legend_handles_labels()[0]:
            legend_outside(a)

    if latency_us is not None:
        a = fig.add_subplot(gs[3])
        if latency_us:
            # log-spaced bins on a log axis: the 20 us bulk and a 30 ms host pause both show
            us = np.array(sorted(int(k) for k in latency_us))
            n = np.array([latency_us[str(u)] for u in us])
            edges = np.unique(np.round(np.geomspace(1, us.max() + 2, 60)))
            edges = np.concatenate([[0.5], edges[edges > 0.5]])
            counts, _ = np.histogram(np.maximum(us, 0.5), bins=edges, weights=n)
            a.stairs(counts, edges, fill=True, color="tab:blue", label="periods per bin")
            a.set_xscale("log")
            a.set_yscale("log")
            a.axvline(500, color="tab:red", ls=":", lw=1, label="500 us (late)")
            legend_outside(a)
        else:
            a.text(0.5, 0.5, latency_note or "no wake-latency samples", ha="center",
                   va="center", transform=a.transAxes)
        a.set_xlabel("wake latency (us)")
        a.set_ylabel("periods (count)")
        a.set_title("wake latency per period (log-spaced bins)", fontsize=10, loc="left")
        a.grid(alpha=0.3)

    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def paper_figure(series: dict, path, **kw) -> tuple[int, int]:
    """Write :func:`build_paper_figure`'s figure to ``path`` (PNG); its size in pixels."""
    fig = build_paper_figure(series, **kw)
    fig.savefig(path, dpi=DPI, format="png")
    w, h = fig.canvas.get_width_height()
    return w, h
