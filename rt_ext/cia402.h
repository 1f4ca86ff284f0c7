/* cia402.h - the CiA 402 drive state machine, the one transition table every emulated drive
 * uses (the EtherCAT emulator's drives in C, and through _rt.cia402_next / cia402_statusword
 * the Python CAN emulator's).  Pure functions of (state, controlword): RT-safe, all of them.
 */
#ifndef BILATERAL_CIA402_H
#define BILATERAL_CIA402_H

#include <stdint.h>

/* The states, in the order of _rt.CIA402_STATES (their names as hil/cia402.py spells them). */
enum bl_cia402_state {
    BL_402_NOT_READY = 0, /* not ready to switch on (power-on self test) */
    BL_402_SOD = 1,       /* switch on disabled */
    BL_402_RTSO = 2,      /* ready to switch on */
    BL_402_SO = 3,        /* switched on */
    BL_402_OE = 4,        /* operation enabled: the only state that drives the motor */
    BL_402_QSA = 5,       /* quick stop active */
    BL_402_FRA = 6,       /* fault reaction active */
    BL_402_FAULT = 7,
    BL_402_COUNT = 8
};

#define BL_402_CW_SWITCH_ON 0x0001
#define BL_402_CW_ENABLE_VOLTAGE 0x0002
#define BL_402_CW_QUICK_STOP 0x0004 /* active low: 0 requests the quick stop */
#define BL_402_CW_ENABLE_OPERATION 0x0008
#define BL_402_CW_FAULT_RESET 0x0080 /* its rising edge leaves fault (the caller sees edges) */

/* The commands and statusword patterns a master drives the state machine with (CiA 402
 * tables): the CAN and EtherCAT drivers' reset walk and state checks. */
#define BL_402_CMD_DISABLE_VOLTAGE 0x0000u
#define BL_402_CMD_SHUTDOWN 0x0006u
#define BL_402_CMD_SWITCH_ON 0x0007u
#define BL_402_CMD_ENABLE_OPERATION 0x000Fu
#define BL_402_SW_STATE_MASK 0x006Fu
#define BL_402_SW_OPERATION_ENABLED 0x0027u
#define BL_402_SW_SWITCHED_ON 0x0023u
#define BL_402_SW_READY_TO_SWITCH_ON 0x0021u
#define BL_402_SW_SOD_MASK 0x004Fu /* switch on disabled is told by the 0x4F bits only */
#define BL_402_SW_SWITCH_ON_DISABLED 0x0040u
#define BL_402_SW_FAULT 0x0008u

/* What one step of the fault-reset walk did (bl_cia402_walk). */
enum { BL_402_WALK_STEP = 0, BL_402_WALK_ENABLED = 1, BL_402_WALK_RESET_SENT = 2 };

/* One period of a master's walk of a drive back to operation enabled, from the statusword
 * it reported: *cw is the controlword the walk sent last and becomes the next one (a fault
 * gets a fault-reset edge: 0x80, then 0x00, then 0x80 again while it persists).  Returns
 * BL_402_WALK_ENABLED once the drive is there, BL_402_WALK_RESET_SENT when *cw is a new
 * fault-reset edge, else BL_402_WALK_STEP.  RT-safe. */
int bl_cia402_walk(uint16_t sw, uint16_t *cw);

/* The state after controlword cw.  Fault and a controlword with the fault-reset bit leave the
 * state as it is: the reset is an edge, which only the caller (who knows the previous
 * controlword) can see.  Strict: each transition needs its own command, so 0x0F in "ready to
 * switch on" does not take CiA 402's 3+4 shortcut.  RT-safe. */
int bl_cia402_next(int state, uint16_t cw);
/* The statusword of a state (its state bits; CiA 402 table).  RT-safe. */
uint16_t bl_cia402_statusword(int state);
/* The state's name, as hil/cia402.py spells it ("operation enabled"); "?" out of range.
 * RT-safe (static strings). */
const char *bl_cia402_name(int state);

#endif
