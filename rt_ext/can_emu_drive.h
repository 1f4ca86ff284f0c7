/* can_emu_drive.h - the CiA 402 drive model both emulators' C drives share: the CAN drive
 * emulator's C path (can_emu.c) and the EtherCAT emulator's drives (ecat_emu_drive.c), the C
 * twin of hil/cia402.py's Drive402 where it does not depend on the bus: the state machine with
 * its fault-reset edge (cia402.c's table), faults latching with zero command, and the output
 * (the saturated command in operation enabled, zero in every other state).  What the buses do
 * differently stays theirs: when process data is taken over (CAN at the next SYNC, EtherCAT
 * with its frame), how a watchdog is timed, and how an emergency reaches the master (an EMCY
 * frame, the CoE server).  Named can_emu_* only because of the files this work could add.
 *
 * A drive embeds the fields with BL_402_DRIVE_FIELDS inside an anonymous union with a
 * bl_402_drive (`core`), so its own code names them directly and the shared functions take
 * &d->core.  Ownership is the embedding drive's.  RT-safe, all of it: pure functions of the
 * drive's fields.
 */
#ifndef BILATERAL_CAN_EMU_DRIVE_H
#define BILATERAL_CAN_EMU_DRIVE_H

#include <stdint.h>

#define BL_402_ERR_REG_GENERIC 0x01
#define BL_402_ERR_REG_CURRENT 0x02
#define BL_402_ERR_REG_COMMUNICATION 0x10

#define BL_402_DRIVE_FIELDS                                                                        \
    int state; /* bl_cia402_state */                                                               \
    uint16_t cw;                                                                                   \
    int32_t command_uv;                                                                            \
    double output;                                                                                 \
    uint16_t error_code;                                                                           \
    uint8_t error_register;                                                                        \
    int cause_active; /* a fault whose cause persists: a fault reset is refused */                 \
    uint64_t watchdog_trips, fault_resets, fault_resets_refused;

typedef struct {
    BL_402_DRIVE_FIELDS
} bl_402_drive;

/* Controlword cw: through the state machine, or out of fault on its fault-reset rising edge
 * (refused, and counted, while the cause persists).  Returns 1 when a fault was reset: the
 * caller then sends the "no error" emergency (code 0).  The output is the caller's to update. */
int bl_402_controlword(bl_402_drive *d, uint16_t cw);
/* The output from the state and the command, into d->output and returned; sat: the output
 * limit, NAN for none. */
double bl_402_update_output(bl_402_drive *d, double sat);
/* Latch a fault: state fault, error code, the register's generic bit and bits, command zero.
 * The caller updates the output, then sends the emergency (code). */
void bl_402_fault(bl_402_drive *d, uint16_t code, uint8_t bits);
/* The command watchdog ran out: 1 when it faults the drive (it was in operation enabled:
 * counted, bl_402_fault with code and the communication bit), 0 when the output is zero
 * already (nothing to do).  Disarming is the caller's. */
int bl_402_watchdog_trip(bl_402_drive *d, uint16_t code);

#endif
