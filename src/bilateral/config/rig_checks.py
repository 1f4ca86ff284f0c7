"""The sections about running on a rig rather than about the model: ``limits`` (the loop's
fault thresholds), ``rt`` (how `bilateral run` schedules the loop), ``can`` (the CAN driver's
bus and drives), ``ethercat`` (the EtherCAT driver's NIC and drives), and what ``driver: can``
and ``driver: ethercat`` need of the rest of the configuration."""

from __future__ import annotations

from typing import Any

from .messages import _got
from .origins import Key
from .schema import (
    BIG,
    CPU_RANGE,
    DRIVE_WATCHDOG_MS_RANGE,
    HEARTBEAT_MS_RANGE,
    LIVE_BACKLOG_RANGE,
    LIVE_RATE_RANGE,
    MAX_ENGAGE_VELOCITY,
    MAX_FRAME_WAIT_US,
    MAX_POSITION,
    MAX_RT_SECONDS,
    MAX_TPDO_WAIT_US,
    MAX_TRACKING_TIME,
    MAX_WAIT_SECONDS,
    MIN_ENGAGE_VELOCITY,
    NODE_RANGE,
    OVERRUN_LIMIT_RANGE,
    OVERRUN_POLICIES,
    PERIOD_LIMIT_PERIODS_RANGE,
    PRIORITY_RANGE,
    RING_CAPACITY_RANGE,
    SM_WATCHDOG_MS_RANGE,
    TPDO_MISSING_LIMIT_RANGE,
    WKC_MISSING_LIMIT_RANGE,
    Can,
    Config,
    Ethercat,
    Limits,
    Live,
    RealTime,
)
from .validators import _Check


def _can(c: _Check, path: Key, v: Any) -> Can:
    m = c.mapping(path, v, ("interface", "channel", "master_node", "slave_node", "tpdo_wait_us",
                            "lockstep_timeout", "tpdo_missing_limit", "drive_watchdog_ms",
                            "heartbeat_ms", "sdo_timeout"))
    d = Can()

    def get(key):
        return m.get(key, getattr(d, key))

    def seconds(key, hi):
        return c.number(path + (key,), get(key), gt=0, hi=hi, unit=" s")

    return Can(
        interface=c.text(path + ("interface",), get("interface")),
        channel=c.text(path + ("channel",), get("channel")),
        master_node=c.integer(path + ("master_node",), get("master_node"), *NODE_RANGE),
        slave_node=c.integer(path + ("slave_node",), get("slave_node"), *NODE_RANGE),
        tpdo_wait_us=c.number(path + ("tpdo_wait_us",), get("tpdo_wait_us"), gt=0,
                              hi=MAX_TPDO_WAIT_US,
                              unit=" us"),
        lockstep_timeout=seconds("lockstep_timeout", MAX_WAIT_SECONDS),
        tpdo_missing_limit=c.integer(path + ("tpdo_missing_limit",), get("tpdo_missing_limit"),
                                     *TPDO_MISSING_LIMIT_RANGE),
        drive_watchdog_ms=c.integer(path + ("drive_watchdog_ms",), get("drive_watchdog_ms"),
                                    *DRIVE_WATCHDOG_MS_RANGE),
        heartbeat_ms=c.integer(path + ("heartbeat_ms",), get("heartbeat_ms"), *HEARTBEAT_MS_RANGE),
        sdo_timeout=seconds("sdo_timeout", MAX_WAIT_SECONDS),
    )


def _check_can(c: _Check, cfg: Config) -> None:
    """What the CAN path cannot do, said before anything opens a bus."""
    ctl = cfg.controller
    if ctl.actuation != "next_sample":
        c.fail(("controller", "actuation"), "driver can: CANopen drives apply a command at the "
               "next SYNC, so set controller.actuation: next_sample")
    if ctl.velocity == "exact":
        c.fail(("controller", "velocity"), "driver can: drives report positions, not true "
               "velocities; use difference or filtered")
    if cfg.sensors.encoder is None or cfg.sensors.force is None:
        c.fail(("sensors",), "driver can: drives report encoder counts and a force reading; "
               "configure sensors.encoder and sensors.force")
    if cfg.rt.max_stall is None and cfg.can.drive_watchdog_ms * 1e-3 < 2 * cfg.period:
        c.fail(("can", "drive_watchdog_ms"), f"must be at least two periods "
               f"({2e3 * cfg.period:g} ms): the drives would trip between two SYNCs, and it is "
               "the loop's stall bound (rt.max_stall)")
    from ..bus.can.protocol import ENCODER_WIRE_BITS

    if cfg.sensors.encoder.register_bits > ENCODER_WIRE_BITS:
        c.fail(("sensors", "encoder", "register_bits"),
               f"driver can: the TPDO carries a {ENCODER_WIRE_BITS}-bit encoder register (its "
               f"top byte echoes the SYNC counter, so a stale TPDO is seen); use at most "
               f"{ENCODER_WIRE_BITS}, got {cfg.sensors.encoder.register_bits}")
    n = cfg.joints
    a = set(range(cfg.can.master_node, cfg.can.master_node + n))
    b = set(range(cfg.can.slave_node, cfg.can.slave_node + n))
    if a & b or max(a | b) > NODE_RANGE[1]:
        c.fail(("can", "slave_node"), f"node ids overlap or pass {NODE_RANGE[1]} with {n} "
               f"joint(s) per side: master {sorted(a)}, slave {sorted(b)}")


def _ethercat(c: _Check, path: Key, v: Any) -> Ethercat:
    m = c.mapping(path, v, ("interface", "esi", "frame_wait_us", "lockstep_timeout",
                            "wkc_missing_limit", "dc", "sm_watchdog_ms", "drive_watchdog_ms",
                            "sdo_timeout", "state_timeout"))
    d = Ethercat()

    def get(key):
        return m.get(key, getattr(d, key))

    def seconds(key):
        return c.number(path + (key,), get(key), gt=0, hi=MAX_WAIT_SECONDS, unit=" s")

    dc = get("dc")
    if not isinstance(dc, bool):
        c.fail(path + ("dc",), f"expected true or false, got {_got(dc)}")
    esi = get("esi")
    return Ethercat(
        interface=c.text(path + ("interface",), get("interface")),
        esi=None if esi is None else c.text(path + ("esi",), esi),
        frame_wait_us=c.number(path + ("frame_wait_us",), get("frame_wait_us"), gt=0,
                               hi=MAX_FRAME_WAIT_US, unit=" us"),
        lockstep_timeout=seconds("lockstep_timeout"),
        wkc_missing_limit=c.integer(path + ("wkc_missing_limit",), get("wkc_missing_limit"),
                                    *WKC_MISSING_LIMIT_RANGE),
        dc=dc,
        sm_watchdog_ms=c.integer(path + ("sm_watchdog_ms",), get("sm_watchdog_ms"),
                                 *SM_WATCHDOG_MS_RANGE),
        drive_watchdog_ms=c.integer(path + ("drive_watchdog_ms",), get("drive_watchdog_ms"),
                                    *DRIVE_WATCHDOG_MS_RANGE),
        sdo_timeout=seconds("sdo_timeout"),
        state_timeout=seconds("state_timeout"),
    )


def _check_ethercat(c: _Check, cfg: Config) -> None:
    """What the EtherCAT path cannot do, said before anything opens the NIC."""
    ctl, e = cfg.controller, cfg.ethercat
    if ctl.actuation != "next_sample":
        c.fail(("controller", "actuation"), "driver ethercat: drives in synchronous mode apply "
               "a command at the next cycle, so set controller.actuation: next_sample")
    if ctl.velocity == "exact":
        c.fail(("controller", "velocity"), "driver ethercat: drives report positions, not true "
               "velocities; use difference or filtered")
    if cfg.sensors.encoder is None or cfg.sensors.force is None:
        c.fail(("sensors",), "driver ethercat: drives report encoder counts and a force "
               "reading; configure sensors.encoder and sensors.force")
    if e.frame_wait_us * 1e-6 >= cfg.period:
        c.fail(("ethercat", "frame_wait_us"), f"must be below the period "
               f"({cfg.period * 1e6:g} us): the loop waits this long for the frame in every "
               "period, and must still compute and sleep")
    if cfg.rt.max_stall is None:
        for key in ("sm_watchdog_ms", "drive_watchdog_ms"):
            if getattr(e, key) * 1e-3 < 2 * cfg.period:
                c.fail(("ethercat", key), f"must be at least two periods "
                       f"({2e3 * cfg.period:g} ms): the drives would trip between two frames, "
                       "and the shorter watchdog is the loop's stall bound (rt.max_stall)")


def _optional_positive(c: _Check, path: Key, v: Any, hi: float = BIG) -> float | None:
    return None if v is None else c.number(path, v, gt=0, hi=hi)


def _limits(c: _Check, path: Key, v: Any, period: float) -> Limits:
    m = c.mapping(path, v, ("position", "velocity", "command", "tracking_error", "tracking_time",
                            "engage_velocity", "engage_gap"))
    return Limits(
        position=_optional_positive(c, path + ("position",), m.get("position")),
        velocity=_optional_positive(c, path + ("velocity",), m.get("velocity")),
        command=_optional_positive(c, path + ("command",), m.get("command")),
        tracking_error=_optional_positive(c, path + ("tracking_error",), m.get("tracking_error")),
        # the loop counts it in periods, in a C int (<= 1e9)
        tracking_time=c.number(path + ("tracking_time",),
                               m.get("tracking_time", Limits.tracking_time), ge=0,
                               hi=MAX_TRACKING_TIME, unit=" s"),
        engage_velocity=c.number(path + ("engage_velocity",),
                                 m.get("engage_velocity", Limits.engage_velocity), gt=0,
                                 lo=MIN_ENGAGE_VELOCITY, hi=MAX_ENGAGE_VELOCITY, unit=" rad/s"),
        engage_gap=c.number(path + ("engage_gap",), m.get("engage_gap", Limits.engage_gap),
                            gt=0, hi=MAX_POSITION, unit=" rad"),
    )


def _realtime(c: _Check, path: Key, v: Any, period: float) -> RealTime:
    m = c.mapping(path, v, ("priority", "cpu", "spin_us", "overrun_policy", "overrun_limit",
                            "period_limit_periods", "ring_capacity", "heartbeat_timeout",
                            "lock_memory", "dma_latency", "engage_time", "max_stall"))
    d = RealTime()
    cpu = m.get("cpu")

    def flag(key):
        x = m.get(key, getattr(d, key))
        if not isinstance(x, bool):
            c.fail(path + (key,), f"expected true or false, got {_got(x)}")
        return x

    spin = c.number(path + ("spin_us",), m.get("spin_us", d.spin_us), ge=0)
    if spin * 1e-6 >= period:
        c.fail(path + ("spin_us",), f"must be below the period ({period * 1e6:g} us), got {spin:g}")
    ring = c.integer(path + ("ring_capacity",), m.get("ring_capacity", d.ring_capacity),
                     *RING_CAPACITY_RANGE)
    if ring & (ring - 1):
        c.fail(path + ("ring_capacity",), f"must be a power of two, got {ring}")
    max_stall = m.get("max_stall")
    return RealTime(
        priority=c.integer(path + ("priority",), m.get("priority", d.priority),
                           *PRIORITY_RANGE),
        cpu=None if cpu is None else c.integer(path + ("cpu",), cpu, *CPU_RANGE),
        spin_us=spin,
        overrun_policy=c.choice(path + ("overrun_policy",),
                                m.get("overrun_policy", d.overrun_policy),
                                OVERRUN_POLICIES),
        overrun_limit=c.integer(path + ("overrun_limit",), m.get("overrun_limit", d.overrun_limit),
                                *OVERRUN_LIMIT_RANGE),
        period_limit_periods=c.integer(path + ("period_limit_periods",),
                                       m.get("period_limit_periods", d.period_limit_periods),
                                       *PERIOD_LIMIT_PERIODS_RANGE),
        ring_capacity=ring,
        heartbeat_timeout=c.number(path + ("heartbeat_timeout",),
                                   m.get("heartbeat_timeout", d.heartbeat_timeout), gt=0,
                                   hi=MAX_RT_SECONDS, unit=" s"),
        lock_memory=flag("lock_memory"),
        dma_latency=flag("dma_latency"),
        engage_time=c.number(path + ("engage_time",), m.get("engage_time", d.engage_time), ge=0,
                             hi=MAX_RT_SECONDS, unit=" s"),
        max_stall=None if max_stall is None else _max_stall(c, path, max_stall, period),
    )


def _max_stall(c: _Check, path: Key, v: Any, period: float) -> float:
    x = c.number(path + ("max_stall",), v, gt=0, hi=MAX_RT_SECONDS, unit=" s")
    if x < 2 * period:
        # the loop compares the gap between wakes, one period when all is well: below two
        # periods ordinary wake jitter would fault it
        c.fail(path + ("max_stall",), f"must be at least two periods ({2 * period:g} s), "
               f"got {x:g}")
    return x




def _live(c: _Check, path: Key, v: Any) -> Live:
    m = c.mapping(path, v, ("rate", "backlog"))
    d = Live()
    lo, hi = LIVE_RATE_RANGE
    return Live(
        rate=c.number(path + ("rate",), m.get("rate", d.rate), lo=lo, hi=hi, unit=" Hz"),
        backlog=c.integer(path + ("backlog",), m.get("backlog", d.backlog), *LIVE_BACKLOG_RANGE),
    )
