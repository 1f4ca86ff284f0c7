"""Paper-style figures: operator force (Fig. 3), positions (Fig. 4), forces (Fig. 5), and for
an inspected trace the wake-latency histogram, with a marker at every fault.

The rows stream through an :class:`Envelope`, which keeps the minimum and maximum of each
signal per time bucket and halves its resolution whenever it fills, so an hour at 1 kHz
plots from a few thousand points with every spike still visible.  matplotlib runs on the
Agg backend, so this works on a headless RT PC.
"""

from __future__ import annotations

import numpy as np

from .. import record

# The figure's pixel size is part of the interface (tests and reports rely on it).
DPI = 100
WIDTH_IN = 9.0
PANEL_IN = 2.75
EXTRA_IN = 0.3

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


def paper_figure(series: dict, path, *, title: str = "", wall: float | None = None,
                 faults=(), latency_us: dict | None = None, latency_note: str = "",
                 measured: bool = False) -> tuple[int, int]:
    """Write the figure to ``path`` (PNG) and return its size in pixels.

    ``faults`` are (t, label) markers; ``latency_us`` a 1 us-bin histogram {bin: count}
    (a fourth panel is drawn when it is not None, with ``latency_note`` when it is empty).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = 3 if latency_us is None else 4
    w, h = figure_size_px(panels)
    fig = plt.figure(figsize=(w / DPI, h / DPI), dpi=DPI, layout="constrained")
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
    ax[0].set_ylabel("operator force")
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
    ax[2].set_ylabel("force")
    ax[2].set_xlabel("time (s)")
    ax[2].set_title("Fig. 5 - master and slave forces", fontsize=10, loc="left")

    for a in ax:
        for te, _ in faults:
            a.axvline(te, color="tab:purple", ls="--", lw=0.9,
                      label="fault" if te == faults[0][0] else None)
        a.grid(alpha=0.3)
        if a.has_data() or a.get_legend_handles_labels()[0]:
            a.legend(loc="upper right", fontsize=8)
    for te, label in faults:
        ax[0].annotate(label, (te, 1.0), xycoords=("data", "axes fraction"), fontsize=7,
                       color="tab:purple", rotation=90, va="top", ha="right")

    if latency_us is not None:
        a = fig.add_subplot(gs[3])
        if latency_us:
            # log-spaced bins on a log axis: the 20 us bulk and a 30 ms host pause both show
            us = np.array(sorted(int(k) for k in latency_us))
            n = np.array([latency_us[str(u)] for u in us])
            edges = np.unique(np.round(np.geomspace(1, us.max() + 2, 60)))
            edges = np.concatenate([[0.5], edges[edges > 0.5]])
            counts, _ = np.histogram(np.maximum(us, 0.5), bins=edges, weights=n)
            a.stairs(counts, edges, fill=True, color="tab:blue")
            a.set_xscale("log")
            a.set_yscale("log")
            a.axvline(500, color="tab:red", ls=":", lw=1, label="500 us")
            a.legend(loc="upper right", fontsize=8)
        else:
            a.text(0.5, 0.5, latency_note or "no wake-latency samples", ha="center",
                   va="center", transform=a.transAxes)
        a.set_xlabel("wake latency (us)")
        a.set_ylabel("periods")
        a.set_title("wake latency per period (log-spaced bins)", fontsize=10, loc="left")
        a.grid(alpha=0.3)

    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=DPI, format="png")
    plt.close(fig)
    return w, h
