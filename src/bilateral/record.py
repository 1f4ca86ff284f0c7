"""Layout of one sample record: the fixed-size row the loop produces every period.

The C core (rt_ext/bilateral_rt.h, ``BL_F_*`` and ``BL_J_*``) and the pure-Python twin both
write rows of ``stride(n_joints)`` float64 values in this order.  This module is the Python
side's single statement of that layout; ``tests/test_record_layout.py`` checks it against the
names the C module exports, so the two cannot drift apart silently.

Row = HEADER fields, then for side in (master, slave), for joint in range(n): JOINT fields.
float64 holds every integer here exactly (all stay below 2**53).
"""

from __future__ import annotations

HEADER = (
    "k",              # period index
    "t",              # sample time, s (virtual in lock-step, monotonic in real time)
    "wake_latency_ns",  # how late the loop woke for this period (0 in lock-step)
    "compute_ns",     # read+update+write time (0 in lock-step, keeps traces bit-identical)
    "overruns",       # cumulative overrun count
    "fault",          # fault word (0 = none)
    "state",          # loop lifecycle state code
    "delay_forward",  # samples: age of the master's sample the slave used (the delay applied)
    "delay_backward", # samples: age of the slave's sample the master used
    "lost",           # bits: 1 this period's master packet was lost, 2 the slave's
)

JOINT = (
    "q",              # true plant position, rad (sim only; NaN on real hardware)
    "v",              # true plant velocity, rad/s (sim only)
    "q_meas",         # unwrapped measured position, rad
    "v_est",          # velocity the controller used, rad/s
    "enc_reg",        # raw encoder counter register (after wrap)
    "tau",            # eq. 18 controller output before saturation
    "command",        # command after saturation (V on the rig)
    "applied",        # command acting on the plant during this period
    "f_ext",          # true external force at the sample (operator / wall)
    "f_meas",         # force sensor reading converted back to plant units
    "f_star",         # exogenous force F*(t) (operator profile on the master)
    "energy",         # passivity observer: far side's input energy received - own output
    "damping",        # passivity controller's damping this period (0: none)
)

SIDES = ("master", "slave")


def stride(n_joints: int) -> int:
    """Number of float64 values in one record."""
    return len(HEADER) + 2 * n_joints * len(JOINT)


def index(field: str, side: str | None = None, joint: int = 0, n_joints: int = 1) -> int:
    """Column of ``field`` (header field when side is None) in a record row."""
    if side is None:
        return HEADER.index(field)
    s = SIDES.index(side)
    return len(HEADER) + (s * n_joints + joint) * len(JOINT) + JOINT.index(field)


def column_names(n_joints: int) -> list[str]:
    """Flat column names, e.g. ``master.q[0]``, in record order."""
    names = list(HEADER)
    for side in SIDES:
        for j in range(n_joints):
            names.extend(f"{side}.{f}[{j}]" for f in JOINT)
    return names
