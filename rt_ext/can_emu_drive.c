/* can_emu_drive.c - the CiA 402 drive model the emulators share (see can_emu_drive.h).
 * RT-safe, all of it.
 */
#include <math.h>

#include "can_emu_drive.h"
#include "bilateral_rt.h"
#include "cia402.h"

int bl_402_controlword(bl_402_drive *d, uint16_t cw)
{
    int rising = (cw & BL_402_CW_FAULT_RESET) && !(d->cw & BL_402_CW_FAULT_RESET);
    d->cw = cw;
    if (d->state != BL_402_FAULT) {
        d->state = bl_cia402_next(d->state, cw);
        return 0;
    }
    if (rising && d->cause_active) {
        d->fault_resets_refused++;
        return 0;
    }
    if (!rising)
        return 0;
    d->fault_resets++;
    d->state = BL_402_SOD;
    d->error_code = 0;
    d->error_register = 0;
    return 1;
}

double bl_402_update_output(bl_402_drive *d, double sat)
{
    double u = 0.0;
    if (d->state == BL_402_OE) {
        u = (double)d->command_uv / BL_WIRE_COMMAND_STEPS_PER_V;
        if (!isnan(sat))
            u = u > sat ? sat : (u < -sat ? -sat : u);
    }
    d->output = u;
    return u;
}

void bl_402_fault(bl_402_drive *d, uint16_t code, uint8_t bits)
{
    d->state = BL_402_FAULT;
    d->error_code = code;
    d->error_register |= (uint8_t)(BL_402_ERR_REG_GENERIC | bits);
    d->command_uv = 0;
}

int bl_402_watchdog_trip(bl_402_drive *d, uint16_t code)
{
    if (d->state != BL_402_OE)
        return 0;
    d->watchdog_trips++;
    bl_402_fault(d, code, BL_402_ERR_REG_COMMUNICATION);
    return 1;
}
