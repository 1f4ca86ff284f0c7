/* ecat_esc_app.c - what an emulated ESC's registers control (see ecat_esc.h): the AL state
 * machine with its status codes, the SM (process-data) watchdog, the DC registers and the
 * SII EEPROM interface with its configuration area.  RT-safe, all of it.
 */
#include <string.h>

#include "ecat_esc.h"

#define HOP_NS 500 /* cable, PHY and forwarding through one ESC: the DC receive times' model */

/* CRC-8 of the SII configuration area (ETG.2010: polynomial x^8 + x^2 + x + 1, preset 0xFF,
 * over words 0-6, in word 7's low byte). */
static uint8_t sii_crc(const uint8_t *p)
{
    uint8_t c = 0xFF;
    int i, b;
    for (i = 0; i < 14; i++) {
        c ^= p[i];
        for (b = 0; b < 8; b++)
            c = (uint8_t)((c & 0x80) ? (c << 1) ^ 0x07 : c << 1);
    }
    return c;
}

/* The ESC loads its configuration area from the EEPROM; 1 if its checksum held. */
int bl_esc_sii_load(bl_esc *e)
{
    const uint8_t *w = e->eeprom;
    if (sii_crc(w) != w[14]) {
        e->mem[BL_ESC_REG_EEPCTL + 1] |= 0x08; /* checksum error in ESC configuration area */
        return 0;
    }
    e->mem[BL_ESC_REG_EEPCTL + 1] &= (uint8_t)~0x08;
    e->mem[BL_ESC_REG_PDICTL] = w[0];     /* PDI control */
    e->mem[BL_ESC_REG_PDICTL + 1] = w[1]; /* ESC configuration */
    e->mem[0x0150] = w[2];                /* PDI configuration */
    e->mem[0x0151] = w[3];
    e->mem[0x0982] = w[4]; /* pulse length of SYNC signals */
    e->mem[0x0983] = w[5];
    e->mem[0x0152] = w[6]; /* extended PDI configuration */
    e->mem[0x0153] = w[7];
    e->mem[BL_ESC_REG_ALIAS] = w[8]; /* configured station alias */
    e->mem[BL_ESC_REG_ALIAS + 1] = w[9];
    return 1;
}

void bl_esc_al_publish(bl_esc *e)
{
    bl_put16(e->mem + BL_ESC_REG_ALSTAT, (uint16_t)(e->al_state | (e->al_error ? BL_AL_ERROR : 0)));
    bl_put16(e->mem + BL_ESC_REG_ALCODE, e->al_code);
}

/* ---- AL state machine ------------------------------------------------------------------- */

static int al_rank(uint8_t s)
{
    return s == BL_AL_INIT     ? 0
           : s == BL_AL_BOOT   ? 1
           : s == BL_AL_PREOP  ? 1
           : s == BL_AL_SAFEOP ? 2
                               : 3;
}

static void al_set(bl_esc *e, uint8_t s)
{
    uint8_t old = e->al_state;
    if (s == old)
        return;
    e->al_state = s;
    e->events |= BL_ESC_EV_AL;
    if (s == BL_AL_INIT) {
        int n;
        e->events |= BL_ESC_EV_ENTER_INIT;
        for (n = 0; n < BL_ESC_N_SM; n++) /* the mailboxes start empty in the next session */
            if ((bl_esc_smreg(e, n)[4] & BL_SM_MODE_MASK) == BL_SM_MODE_MAILBOX)
                bl_esc_smreg(e, n)[5] = 0;
    }
    if (old == BL_AL_OP)
        e->events |= BL_ESC_EV_LEAVE_OP;
    if (s == BL_AL_OP) {
        e->events |= BL_ESC_EV_ENTER_OP;
        e->wd_last_ns = e->now_ns; /* the watchdog runs from OP on */
        e->mem[BL_ESC_REG_WD_STAT] |= 0x01;
    }
}

static void al_fail(bl_esc *e, uint16_t code)
{
    e->al_error = 1;
    e->al_code = code;
}

/* SM n is configured as the application needs it. */
static int sm_is(bl_esc *e, int n, uint16_t start, uint16_t len, uint8_t mode, uint8_t dir)
{
    uint16_t s, l;
    uint8_t c;
    return bl_esc_sm(e, n, &s, &l, &c) && s == start && l == len && (c & BL_SM_MODE_MASK) == mode &&
           (c & BL_SM_DIR_MASK) == dir;
}

/* An active FMMU of this direction (1 read, 2 write) covers [start, start + len). */
static int fmmu_covers(bl_esc *e, uint16_t start, uint16_t len, uint8_t dir)
{
    int f;
    for (f = 0; f < BL_ESC_N_FMMU; f++) {
        const uint8_t *r = e->mem + BL_ESC_REG_FMMU + 16 * f;
        uint16_t ps = bl_get16(r + 8), fl = bl_get16(r + 4);
        if ((r[12] & 1) && (r[11] & dir) && ps <= start &&
            (uint32_t)ps + fl >= (uint32_t)start + len)
            return 1;
    }
    return 0;
}

static int mailbox_ok(bl_esc *e)
{
    return !e->mbx_out_len ||
           (sm_is(e, 0, e->mbx_out_start, e->mbx_out_len, BL_SM_MODE_MAILBOX, BL_SM_DIR_WRITE) &&
            sm_is(e, 1, e->mbx_in_start, e->mbx_in_len, BL_SM_MODE_MAILBOX, BL_SM_DIR_READ));
}

void bl_esc_al_request(bl_esc *e, uint16_t control)
{
    uint8_t req = (uint8_t)(control & 0x0F), cur = e->al_state;
    int ack = (control & BL_AL_ERROR) != 0;
    if (e->al_error && !ack && req != BL_AL_INIT && al_rank(req) >= al_rank(cur))
        return; /* an error not acknowledged: only a step down is taken */
    if (ack) {
        e->al_error = 0;
        e->al_code = 0;
    }
    if (req == cur) {
        bl_esc_al_publish(e);
        return;
    }
    switch (req) {
    case BL_AL_INIT:
        al_set(e, BL_AL_INIT);
        break;
    case BL_AL_PREOP:
        if (cur == BL_AL_INIT && !mailbox_ok(e))
            al_fail(e, BL_AL_CODE_INVALID_MBX);
        else if (cur == BL_AL_INIT || cur == BL_AL_SAFEOP || cur == BL_AL_OP)
            al_set(e, BL_AL_PREOP);
        else
            al_fail(e, BL_AL_CODE_INVALID_CHANGE);
        break;
    case BL_AL_BOOT:
        if (cur != BL_AL_INIT)
            al_fail(e, BL_AL_CODE_INVALID_CHANGE);
        else if (!e->mbx_out_len || !mailbox_ok(e))
            al_fail(e, BL_AL_CODE_INVALID_MBX_BOOT);
        else
            al_set(e, BL_AL_BOOT);
        break;
    case BL_AL_SAFEOP:
        if (cur == BL_AL_OP) {
            al_set(e, BL_AL_SAFEOP);
        } else if (cur != BL_AL_PREOP) {
            al_fail(e, BL_AL_CODE_INVALID_CHANGE);
        } else if (e->pd_out_len && (!sm_is(e, 2, e->pd_out_start, e->pd_out_len,
                                            BL_SM_MODE_BUFFERED, BL_SM_DIR_WRITE) ||
                                     !fmmu_covers(e, e->pd_out_start, e->pd_out_len, 2))) {
            al_fail(e, BL_AL_CODE_INVALID_OUTPUT);
        } else if (e->pd_in_len && (!sm_is(e, 3, e->pd_in_start, e->pd_in_len, BL_SM_MODE_BUFFERED,
                                           BL_SM_DIR_READ) ||
                                    !fmmu_covers(e, e->pd_in_start, e->pd_in_len, 1))) {
            al_fail(e, BL_AL_CODE_INVALID_INPUT);
        } else {
            al_set(e, BL_AL_SAFEOP);
        }
        break;
    case BL_AL_OP:
        if (cur == BL_AL_SAFEOP)
            al_set(e, BL_AL_OP);
        else
            al_fail(e, BL_AL_CODE_INVALID_CHANGE);
        break;
    default:
        al_fail(e, BL_AL_CODE_UNKNOWN_STATE);
    }
    bl_esc_al_publish(e);
}

void bl_esc_al_error(bl_esc *e, uint8_t state, uint16_t code)
{
    if (al_rank(state) < al_rank(e->al_state))
        al_set(e, state);
    al_fail(e, code);
    bl_esc_al_publish(e);
}

/* ---- watchdog --------------------------------------------------------------------------- */

int64_t bl_esc_watchdog_ns(const bl_esc *e)
{
    int64_t div = bl_get16(e->mem + BL_ESC_REG_WD_DIV), t = bl_get16(e->mem + BL_ESC_REG_WD_PD);
    return (div + 2) * 40 * t;
}

int bl_esc_watchdog(bl_esc *e, int64_t now_ns)
{
    int64_t wd = bl_esc_watchdog_ns(e);
    int n, armed = 0;
    if (e->al_state != BL_AL_OP || wd <= 0)
        return 0;
    for (n = 0; n < BL_ESC_N_SM; n++)
        armed |= (bl_esc_smreg(e, n)[6] & 1) && (bl_esc_smreg(e, n)[4] & BL_SM_WATCHDOG);
    if (!armed || now_ns - e->wd_last_ns <= wd)
        return 0;
    e->mem[BL_ESC_REG_WD_STAT] &= (uint8_t)~0x01;
    if (e->mem[BL_ESC_REG_WD_CNT] < 0xFF)
        e->mem[BL_ESC_REG_WD_CNT]++;
    e->wd_expiries++;
    e->now_ns = now_ns;
    bl_esc_al_error(e, BL_AL_SAFEOP, BL_AL_CODE_SM_WATCHDOG);
    return 1;
}

/* ---- DC --------------------------------------------------------------------------------- */

/* This ESC's local time when the frame being processed passes it. */
static int64_t dc_local(const bl_esc *e)
{
    return e->now_ns + (int64_t)e->position * HOP_NS - e->dc_base_ns;
}

uint64_t bl_esc_dc_system(const bl_esc *e)
{
    return (uint64_t)dc_local(e) + bl_get64(e->mem + BL_ESC_REG_DC_OFFSET);
}

/* A write to 0x0900: every port latches when the frame passes it (port 1 when it comes
 * back from the slaves behind). */
void bl_esc_dc_latch(bl_esc *e)
{
    int64_t t0 = dc_local(e);
    bl_put32(e->mem + BL_ESC_REG_DC_RECV, (uint32_t)t0);
    bl_put32(e->mem + BL_ESC_REG_DC_RECV + 4,
             e->last ? 0 : (uint32_t)(t0 + 2 * (int64_t)e->behind * HOP_NS));
    bl_put32(e->mem + BL_ESC_REG_DC_RECV + 8, 0);
    bl_put32(e->mem + BL_ESC_REG_DC_RECV + 12, 0);
    bl_put64(e->mem + BL_ESC_REG_DC_RECV_PU, (uint64_t)t0);
}

/* A write to the system time: the ESC compares it (plus the delay) with its own copy and
 * its time control loop corrects the offset; this one corrects it at once. */
void bl_esc_dc_time_control(bl_esc *e)
{
    uint64_t w = 0, sys = bl_esc_dc_system(e);
    int64_t diff;
    int i, wide = (e->systime_written & 0xF0) != 0;
    for (i = 7; i >= 0; i--)
        w = w << 8 | e->systime_w[i];
    w += bl_get32(e->mem + BL_ESC_REG_DC_DELAY);
    diff = wide ? (int64_t)(w - sys) : (int64_t)(int32_t)(uint32_t)(w - sys);
    bl_put64(e->mem + BL_ESC_REG_DC_OFFSET,
             bl_get64(e->mem + BL_ESC_REG_DC_OFFSET) + (uint64_t)diff);
    {
        /* 0x092C: bit 31 set when the local copy was smaller, bits 0-30 the magnitude */
        uint64_t mag = (uint64_t)(diff < 0 ? -diff : diff);
        uint32_t v = (uint32_t)(mag > 0x7FFFFFFF ? 0x7FFFFFFF : mag);
        bl_put32(e->mem + BL_ESC_REG_DC_DIFF, diff > 0 ? v | 0x80000000u : v);
    }
}

/* ---- SII EEPROM interface --------------------------------------------------------------- */

int bl_esc_eeprom_ecat_owned(const bl_esc *e)
{
    uint8_t c = e->mem[BL_ESC_REG_EEPCFG];
    return !(c & 0x01) || (c & 0x02); /* not offered to the PDI, or forced to ECAT */
}

void bl_esc_eeprom_command(bl_esc *e)
{
    uint8_t *m = e->mem;
    uint8_t cmd = m[BL_ESC_REG_EEPCTL + 1] & 0x07;
    uint32_t addr = bl_get32(m + BL_ESC_REG_EEPADR);
    size_t b = (size_t)addr * 2, i, n = e->eeprom_8byte ? 8 : 4;
    uint8_t err = m[BL_ESC_REG_EEPCTL + 1] & 0x78;
    if (cmd == 0) { /* no command: clears the error bits */
        err &= 0x08;
    } else if (cmd == 1) { /* read: 4 or 8 bytes; an erased EEPROM's 0xFF past the image */
        for (i = 0; i < n; i++)
            m[BL_ESC_REG_EEPDAT + i] = b + i < e->eeprom_len ? e->eeprom[b + i] : 0xFF;
    } else if (cmd == 2) { /* write one word, if ECAT write access is enabled */
        if (!(m[BL_ESC_REG_EEPCTL] & 0x01))
            err |= 0x40;
        else if (b + 2 <= e->eeprom_len)
            memcpy(e->eeprom + b, m + BL_ESC_REG_EEPDAT, 2);
        else
            err |= 0x20;   /* no acknowledge */
    } else if (cmd == 4) { /* reload the configuration area */
        (void)bl_esc_sii_load(e);
        err = (uint8_t)((err & ~0x08) | (m[BL_ESC_REG_EEPCTL + 1] & 0x08));
    } else {
        err |= 0x20;
    }
    /* the command is done at once: the command bits and busy read 0 again */
    m[BL_ESC_REG_EEPCTL + 1] = err;
    m[BL_ESC_REG_EEPCTL] = (uint8_t)((m[BL_ESC_REG_EEPCTL] & 0x01) | (e->eeprom_8byte ? 0x40 : 0) |
                                     (e->eeprom_len > 2048 ? 0x80 : 0));
}
