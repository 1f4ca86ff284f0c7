"""CANopen drives: the wire protocol (``protocol``), drive set-up with ``canopen``
(``drives``), python-can's virtual bus (``vbus``), the hub process behind it (``hub``) and
what the two say to each other (``hub_protocol``)."""

from __future__ import annotations


def attach(cfg, loop, lockstep: bool):
    """Open the bus, set the drives up and let the loop take the bus's fd.

    Lock-step waits for each TPDO up to can.lockstep_timeout (the emulator sets the pace);
    real time waits at most can.tpdo_wait_us."""
    from .drives import Drives

    d = Drives(cfg).open()
    try:
        d.setup()
        fd = d.take_over()
        wait = cfg.can.lockstep_timeout if lockstep else cfg.can.tpdo_wait_us * 1e-6
        loop.attach_can(d.bus, fd, d.master_nodes, d.slave_nodes, wait, cfg.can.tpdo_missing_limit)
    except BaseException:
        d.close()
        raise
    return d
