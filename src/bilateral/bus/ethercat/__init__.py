"""EtherCAT drives (CoE, CiA 402): the process data and the names of what the bus says
(``protocol``), the set-up with pysoem and the hand-over to the C loop (``master``), and the
drives' ESI file (``bilateral-drive.xml``).  The cycle itself is rt_ext/ecat_driver.c.

With ``driver: ethercat`` the config must say ``controller.actuation: next_sample``: a drive in
synchronous mode applies the command a frame brings at the next cycle (docs/ethercat.md)."""

from __future__ import annotations


def attach(cfg, loop, lockstep: bool):
    """Scan the bus, check and configure the drives, bring them to OP and operation enabled,
    and let the loop take the cycle on its own socket.

    Lock-step waits for each frame up to ethercat.lockstep_timeout (the emulator sets the
    pace); real time waits at most ethercat.frame_wait_us."""
    from .master import DriveError, Master

    m = Master(cfg).open()
    try:
        try:
            m.scan()
            m.configure()
            m.map_image()
            m.safe_op()
            m.enable()
            m.hand_over(loop, lockstep)
        except Exception as e:
            # whatever pysoem raises that the steps did not name (an EMCY during an SDO, a
            # config_map error list) is still one line, never a traceback
            if type(e).__module__.split(".")[0] != "pysoem":
                raise
            detail = " ".join(str(e).split())
            raise DriveError(f"ethercat: set-up: {type(e).__name__}: {detail[:300]}") from None
    except BaseException:
        m.release()
        m.close()
        raise
    return m
