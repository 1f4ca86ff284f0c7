/* cia402.c - the CiA 402 state machine (see cia402.h).  RT-safe, all of it. */
#include "cia402.h"

int bl_cia402_next(int state, uint16_t cw)
{
    if (state == BL_402_FAULT || state == BL_402_FRA || state == BL_402_NOT_READY ||
        (cw & BL_402_CW_FAULT_RESET))
        return state;
    if (!(cw & BL_402_CW_ENABLE_VOLTAGE)) /* disable voltage */
        return BL_402_SOD;
    if (!(cw & BL_402_CW_QUICK_STOP)) /* quick stop */
        return (state == BL_402_OE || state == BL_402_QSA) ? BL_402_QSA : BL_402_SOD;
    if (state == BL_402_QSA) /* left only by disable voltage */
        return state;
    if (!(cw & BL_402_CW_SWITCH_ON)) /* shutdown */
        return BL_402_RTSO;
    if (!(cw & BL_402_CW_ENABLE_OPERATION)) /* switch on, or disable operation */
        return (state == BL_402_RTSO || state == BL_402_SO || state == BL_402_OE) ? BL_402_SO
                                                                                  : state;
    /* enable operation */
    return (state == BL_402_SO || state == BL_402_OE) ? BL_402_OE : state;
}

uint16_t bl_cia402_statusword(int state)
{
    static const uint16_t sw[BL_402_COUNT] = {0x0000, 0x0040, 0x0021, 0x0023,
                                              0x0027, 0x0007, 0x000F, 0x0008};
    return (state >= 0 && state < BL_402_COUNT) ? sw[state] : 0;
}

const char *bl_cia402_name(int state)
{
    static const char *const names[BL_402_COUNT] = {
        "not ready to switch on", "switch on disabled", "ready to switch on",    "switched on",
        "operation enabled",      "quick stop active",  "fault reaction active", "fault"};
    return (state >= 0 && state < BL_402_COUNT) ? names[state] : "?";
}

int bl_cia402_walk(uint16_t sw, uint16_t *cw)
{
    uint16_t st = sw & BL_402_SW_STATE_MASK;
    if (sw & BL_402_SW_FAULT) {
        *cw = (*cw & BL_402_CW_FAULT_RESET) ? BL_402_CMD_DISABLE_VOLTAGE : BL_402_CW_FAULT_RESET;
        return *cw == BL_402_CW_FAULT_RESET ? BL_402_WALK_RESET_SENT : BL_402_WALK_STEP;
    }
    if (st == BL_402_SW_OPERATION_ENABLED) {
        *cw = BL_402_CMD_ENABLE_OPERATION;
        return BL_402_WALK_ENABLED;
    }
    if ((sw & BL_402_SW_SOD_MASK) == BL_402_SW_SWITCH_ON_DISABLED)
        *cw = BL_402_CMD_SHUTDOWN;
    else if (st == BL_402_SW_READY_TO_SWITCH_ON)
        *cw = BL_402_CMD_SWITCH_ON;
    else if (st == BL_402_SW_SWITCHED_ON)
        *cw = BL_402_CMD_ENABLE_OPERATION;
    else
        *cw = BL_402_CMD_DISABLE_VOLTAGE;
    return BL_402_WALK_STEP;
}
