"""The figure of docs/network.md: one run the exact analysis calls unstable, without and with
TDPA, and the numbers quoted beside it.

    python bench/plot_tdpa.py [docs/img/tdpa-held.png]

The rig (paper-experiment) with 8 samples of delay each way and Kp = 30, the hand off, the
slave started 0.1 rad from the master: unstable in every mode at 3 ms (released-free
spectral radius 1.0147 at 4.6 Hz).  Panels: the slave's velocity, the position error, and the
passivity observers (the far side's input energy as received minus this side's output).
"""

from __future__ import annotations

import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from bilateral import config, record, sim

SETS = ["controller.delay.forward=8", "controller.delay.backward=8", "controller.kp=30",
        "operator.force.points=[[0.0,0.0]]", "operator.release=0.0", "plant.slave.q0=0.1",
        "rt.engage_time=0.0", "duration=6", "limits.position=null", "limits.velocity=null",
        "limits.command=null", "limits.tracking_error=null"]


def main(out: str) -> None:
    runs = {}
    for mode in ("observer", "tdpa"):
        cfg = config.load("paper-experiment", [*SETS, f"controller.passivity={mode}"])
        runs[mode] = sim.run(cfg)
    t = runs["observer"][:, record.index("t")]
    fig, ax = plt.subplots(3, 1, figsize=(8, 7.5), sharex=True, constrained_layout=True)
    for mode, label, style in (("observer", "without TDPA (observers only)", "C3"),
                               ("tdpa", "with TDPA", "C0")):
        r = runs[mode]

        def c(f, side=None, r=r):
            return r[:, record.index(f, side)]

        ax[0].plot(t, c("v", "slave"), style, lw=0.8, label=label)
        ax[1].plot(t, c("q", "slave") - c("q", "master"), style, lw=0.8, label=label)
        w = np.minimum(c("energy", "master"), c("energy", "slave"))
        ax[2].plot(t, w, style, lw=0.8, label=label)
        n = len(r)
        print(f"{label}: max |v_s| last second {np.abs(c('v', 'slave')[-n // 6:]).max():.3g} "
              f"rad/s, final position error {c('q', 'slave')[-1] - c('q', 'master')[-1]:+.3g} "
              f"rad, lowest observed energy {w.min():+.3g} V rad, peak damping "
              f"{c('damping', 'slave').max():.3g} V s/rad")
    ax[0].set_ylabel("slave velocity (rad/s)")
    ax[1].set_ylabel("q_s - q_m (rad)")
    ax[2].set_ylabel("observed energy,\nlower side (V rad)")
    ax[2].set_yscale("symlog", linthresh=1e-2)
    ax[2].set_xlabel("time (s)")
    for a in ax:
        a.grid(alpha=0.3)
    ax[0].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.suptitle("paper-experiment, d1 = d2 = 8, Kp = 30, T = 3 ms: unstable in every mode")
    fig.savefig(out, dpi=110)
    print(f"-> {out}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "docs/img/tdpa-held.png")
