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
