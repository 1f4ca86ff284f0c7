"""Config overrides that let a real-time test over the emulated buses ride out this VM's host
pauses, in one place.

The host pauses the whole VM for 1-30 ms about once a second (longer now and then).  The rig's
limits fault the loop on that, as they should on a rig: 10 consecutive overruns, 10 periods
without a TPDO or a full working counter, and the drives' wall-clock watchdogs (50 ms CAN,
50/100 ms EtherCAT), which read a pause of the whole VM as RPDO silence.  A test of the
protocol, a reset or an identification, not of the host, raises them with these.  A test of
the watchdogs' own defaults takes the limits without the watchdogs.
"""

OVERRUNS = "rt.overrun_limit=100000"
CAN_TPDOS = "can.tpdo_missing_limit=100"
CAN_WATCHDOG = "can.drive_watchdog_ms=200"
ECAT_FRAMES = "ethercat.wkc_missing_limit=100"
ECAT_WATCHDOGS = ("ethercat.sm_watchdog_ms=200", "ethercat.drive_watchdog_ms=200")

CAN_LIMITS = (OVERRUNS, CAN_TPDOS)
CAN = (*CAN_LIMITS, CAN_WATCHDOG)
ECAT_LIMITS = (OVERRUNS, ECAT_FRAMES)
ECAT = (*ECAT_LIMITS, *ECAT_WATCHDOGS)


def cli(overrides) -> list[str]:
    """The overrides as a command line's --set options."""
    return [a for o in overrides for a in ("--set", o)]
