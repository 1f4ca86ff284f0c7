"""The comparison of eq. 21 in docs/stability.md with the exact limit, per preset and variant.

    python bench/limits_table.py

Variants: no delay / one sample each way, immediate / next-sample actuation.  For each, the
exact T_max of every mode, T_max_absolute (analysis/two_port.py: every passive operator and
environment; for the architectures that read the force sensors, every one whose force is held
over the period), and the nonlinear simulation (quantisation, saturation, one-sided
wall) in the critical mode at 0.9 and 1.1 T_max.
"""

from __future__ import annotations

import math

from bilateral import config
from bilateral.analysis import stability


def ms(t):
    return "none < scan end" if t is None or math.isinf(t) else f"{t * 1e3:.3f}"


def absolute(r) -> str:
    """T_max_absolute (Llewellyn's criterion on the two-port), or why there is none."""
    a = r["absolute"]
    if not a["covered"]:
        return "not covered"
    held = " (held forces)" if a.get("ports") == "sensors" else ""
    if a["T_max_absolute"] is None:
        return ("fails at every period" if "T_max_absolute_beyond" not in a else (
            f"> {a['T_max_absolute_beyond'] * 1e3:.3g}")) + held
    return ms(a["T_max_absolute"]) + held


def main():
    print("| preset | delay d1 = d2 | actuation | eq. 21 T_max (ms) | held-free | held-contact "
          "| released-free | released-contact | exact T_max (ms) | T_max_absolute (ms) "
          "| sim at 0.9 / 1.1 T_max |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for preset in ("paper-simulation", "paper-experiment", "paper-experiment-force-position",
                   "paper-experiment-four-channel"):
        for d in ((0, 1) if preset.count("-") == 1 else (0,)):
            for act in (("immediate", "next_sample") if preset.count("-") == 1
                        else ("immediate",)):
                cfg = config.load(preset, [f"controller.delay.forward={d}",
                                           f"controller.delay.backward={d}",
                                           f"controller.actuation={act}"])
                r = stability.analyze(cfg)
                cells = [ms(r["modes"].get(m, {}).get("T_max")) if m in r["modes"] else "-"
                         for m in stability.MODES]
                sims = " / ".join(v["outcome"] for v in (r["validation"] or []))
                is_preset = d == cfg_default(preset)[0] and act == cfg_default(preset)[1]
                mark = " (preset)" if is_preset else ""
                print(f"| {preset}{mark} | {d} | {act} | {ms(r['eq21_T_max']['min'])} | "
                      + " | ".join(cells)
                      + f" | {ms(r['T_max'])} ({r['critical_mode']}) | {absolute(r)} | {sims} |")


def cfg_default(preset):
    c = config.load(preset).controller
    return c.delay.forward, c.actuation


if __name__ == "__main__":
    main()
