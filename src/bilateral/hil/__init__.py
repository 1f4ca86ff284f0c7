"""Hardware in the loop without the hardware: emulated drives on a real (or virtual) bus, in
front of the very plant ``bilateral simulate`` integrates (``bilateral hil``).

Bus-independent, shared by every emulator:

- ``cia402``: the CiA 402 drive model: the state machine, controlword and statusword, the
  output, faults and fault resets, the process-data watchdog;
- ``plant_drive``: the plant behind the drives (``_rt.Plant``), its clock (lock-step or wall)
  and the outputs it integrates with;
- ``control``: the control server (JSON lines on a Unix socket, for fault injection) and its
  argument checks.

The CAN emulator:

- ``can_emulator``: ``DriveEmulator``, the bus side: SYNC, NMT, sessions, timers, the frame
  dispatch (and the names the rest of the project imports: ``main``, ``ControlServer``,
  ``EDS_PATH``, ``next_state``);
- ``can_drive``: one drive node: the CiA 402 model behind its CAN ids, NMT state, heartbeat,
  PDOs, counters, injected faults and object dictionary (SDO through canopen);
- ``can_faults``: the fault-injection commands;
- ``can_cli``: the command line, ``bilateral hil`` (``--bus ethercat`` hands over to the
  EtherCAT emulator).

The EtherCAT emulator (its per-frame path, the ESCs and the drive model, is C: ``_rt.EcatSlaves``,
rt_ext/ecat_emu*.c, with the CiA 402 table of rt_ext/cia402.c that ``cia402`` is checked against):

- ``ecat_emulator``: ``EcatEmulator``: the segment on the interface, the mailbox thread, fault
  injection over the control socket, the command line of ``bilateral hil --bus ethercat``;
- ``ecat_coe``: the CoE mailbox server and the drive's object dictionary (SDO, EMCY);
- ``ecat_sii``: the ESI file read, and the SII EEPROM image built from it.
"""
