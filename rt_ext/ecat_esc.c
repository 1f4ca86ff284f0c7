/* ecat_esc.c - one emulated ESC: the memory with its register semantics, the SyncManagers
 * (mailbox and 3-buffer), the AL state machine, the SII EEPROM interface, the process-data
 * watchdog and the DC registers (see ecat_esc.h).  The frame walk is in ecat_esc_frame.c.
 *
 * Over 400 lines on purpose: the register map is one table of rules (which bytes the master
 * may write, what a write sets off), and splitting it would put one register's read side and
 * write side in different files.  RT-safe except bl_esc_init / bl_esc_free.
 */
#include <stdlib.h>
#include <string.h>

#include "ecat_esc.h"

#define HOP_NS 500 /* cable, PHY and forwarding through one ESC: the DC receive times' model */

/* ---- init ------------------------------------------------------------------------------- */

int bl_esc_init(bl_esc *e, int position, int n_slaves, const uint8_t *eeprom, size_t len,
                uint16_t wd_power_on, int eeprom_8byte, int64_t dc_base_ns)
{
    memset(e, 0, sizeof *e);
    if (len < 128 || len % 2 || len > BL_ESC_EEPROM_MAX)
        return -1;
    e->eeprom = (uint8_t *)malloc(len);
    if (!e->eeprom)
        return -1;
    memcpy(e->eeprom, eeprom, len);
    e->eeprom_len = len;
    e->position = position;
    e->behind = n_slaves - 1 - position;
    e->last = e->behind == 0;
    e->eeprom_8byte = eeprom_8byte;
    e->wd_power_on = wd_power_on;
    e->dc_base_ns = dc_base_ns;
    /* the standard mailbox as the SII states it (ETG.2010: words 0x18-0x1B) */
    e->mbx_out_start = bl_get16(eeprom + 0x30);
    e->mbx_out_len = bl_get16(eeprom + 0x32);
    e->mbx_in_start = bl_get16(eeprom + 0x34);
    e->mbx_in_len = bl_get16(eeprom + 0x36);
    if (e->mbx_out_len > BL_ESC_MBX_MAX || e->mbx_in_len > BL_ESC_MBX_MAX ||
        (e->mbx_out_len &&
         (e->mbx_out_start < BL_ESC_RAM_START || e->mbx_out_start + e->mbx_out_len > BL_ESC_MEM)) ||
        (e->mbx_in_len &&
         (e->mbx_in_start < BL_ESC_RAM_START || e->mbx_in_start + e->mbx_in_len > BL_ESC_MEM))) {
        bl_esc_free(e);
        return -1;
    }
    bl_esc_power_on(e);
    return 0;
}

void bl_esc_free(bl_esc *e)
{
    free(e->eeprom);
    e->eeprom = NULL;
}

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
static int sii_load(bl_esc *e)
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

static void al_publish(bl_esc *e)
{
    bl_put16(e->mem + BL_ESC_REG_ALSTAT, (uint16_t)(e->al_state | (e->al_error ? BL_AL_ERROR : 0)));
    bl_put16(e->mem + BL_ESC_REG_ALCODE, e->al_code);
}

void bl_esc_power_on(bl_esc *e)
{
    uint8_t *m = e->mem;
    uint16_t dl;
    int loaded;
    memset(m, 0, sizeof e->mem);
    memset(e->shadow, 0, sizeof e->shadow);
    m[0x0000] = BL_ESC_TYPE;
    m[0x0001] = BL_ESC_REVISION;
    bl_put16(m + 0x0002, BL_ESC_BUILD);
    m[0x0004] = BL_ESC_N_FMMU;
    m[0x0005] = BL_ESC_N_SM;
    m[0x0006] = (BL_ESC_MEM - BL_ESC_RAM_START) / 1024; /* process RAM, KB */
    m[0x0007] = 0x0F; /* ports 0 and 1: MII; 2 and 3: not implemented */
    /* features: byte-oriented FMMUs (bit 0), DC (bit 2), 64-bit DC (bit 3) */
    bl_put16(m + 0x0008, 0x000D);
    m[BL_ESC_REG_EEPCTL] =
        (uint8_t)((e->eeprom_8byte ? 0x40 : 0) | (e->eeprom_len > 2048 ? 0x80 : 0));
    loaded = sii_load(e);
    /* DL status: PDI operational (the EEPROM loaded), link and communication on port 0;
     * port 1 the same towards the next slave, or closed at the end of the line; ports 2 and
     * 3 (not implemented) closed */
    dl = (uint16_t)((loaded ? 0x0001 : 0) | 0x0010 | 0x0200 | 0x1000 | 0x4000);
    dl |= e->last ? 0x0400 : (0x0020 | 0x0800);
    bl_put16(m + BL_ESC_REG_DLSTAT, dl);
    bl_put16(m + BL_ESC_REG_WD_DIV, 2498); /* (2498 + 2) x 40 ns = 100 us */
    bl_put16(m + 0x0410, 1000);            /* PDI watchdog: 100 ms */
    bl_put16(m + BL_ESC_REG_WD_PD, e->wd_power_on);
    m[BL_ESC_REG_WD_STAT] = 0x01; /* not expired */
    e->al_state = BL_AL_INIT;
    e->al_error = 0;
    e->al_code = 0;
    m[BL_ESC_REG_ALCTL] = BL_AL_INIT;
    al_publish(e);
    e->events = 0;
    e->wd_last_ns = 0;
}

/* ---- SyncManagers ----------------------------------------------------------------------- */

static uint8_t *smreg(bl_esc *e, int n)
{
    return e->mem + BL_ESC_REG_SM + 8 * n;
}

int bl_esc_sm(const bl_esc *e, int n, uint16_t *start, uint16_t *len, uint8_t *ctl)
{
    const uint8_t *r = e->mem + BL_ESC_REG_SM + 8 * n;
    *start = bl_get16(r);
    *len = bl_get16(r + 2);
    *ctl = r[4];
    return (r[6] & 0x01) && *len > 0;
}

/* The enabled SM whose buffer holds addr, or -1. */
static int sm_at(bl_esc *e, uint32_t addr)
{
    int n;
    for (n = 0; n < BL_ESC_N_SM; n++) {
        uint16_t s, l;
        uint8_t c;
        if (bl_esc_sm(e, n, &s, &l, &c) && addr >= s && addr < (uint32_t)s + l)
            return n;
    }
    return -1;
}

static int sm_master_may_read(bl_esc *e, int n)
{
    uint8_t *r = smreg(e, n);
    if ((r[4] & BL_SM_DIR_MASK) != BL_SM_DIR_READ)
        return 0; /* the master's own buffer: the ESC refuses to read it back */
    if ((r[4] & BL_SM_MODE_MASK) == BL_SM_MODE_MAILBOX)
        return (r[5] & BL_SM_STAT_FULL) != 0;
    return 1; /* 3-buffer: the latest complete buffer is always there */
}

static int sm_master_may_write(bl_esc *e, int n)
{
    uint8_t *r = smreg(e, n);
    if ((r[4] & BL_SM_DIR_MASK) != BL_SM_DIR_WRITE)
        return 0;
    if ((r[4] & BL_SM_MODE_MASK) == BL_SM_MODE_MAILBOX)
        return !(r[5] & BL_SM_STAT_FULL);
    return 1;
}

/* The master's write reached the last byte of SM n: the buffer is handed over. */
static void sm_write_done(bl_esc *e, int n)
{
    uint8_t *r = smreg(e, n);
    uint16_t s = bl_get16(r), l = bl_get16(r + 2);
    if ((r[4] & BL_SM_MODE_MASK) == BL_SM_MODE_MAILBOX) {
        r[5] = BL_SM_STAT_FULL | BL_SM_STAT_WRITTEN;
        if (s == e->mbx_out_start)
            e->events |= BL_ESC_EV_MBX_WRITTEN;
    } else {
        uint8_t buf = (uint8_t)((r[5] >> 4) & 3);
        buf = buf >= 2 ? 0 : (uint8_t)(buf + 1); /* the three buffers in turn */
        memcpy(e->mem + s, e->shadow + (s - BL_ESC_RAM_START), l);
        r[5] = (uint8_t)(BL_SM_STAT_WRITTEN | buf << 4);
        if (s == e->pd_out_start)
            e->events |= BL_ESC_EV_PD_WRITTEN;
    }
    if (r[4] & BL_SM_WATCHDOG) {
        e->wd_last_ns = e->now_ns;
        e->mem[BL_ESC_REG_WD_STAT] |= 0x01;
    }
}

/* The master's read reached the last byte of SM n. */
static void sm_read_done(bl_esc *e, int n)
{
    uint8_t *r = smreg(e, n);
    if ((r[4] & BL_SM_MODE_MASK) == BL_SM_MODE_MAILBOX) {
        r[5] = BL_SM_STAT_READ;
        if (bl_get16(r) == e->mbx_in_start)
            e->events |= BL_ESC_EV_MBX_READ;
    } else {
        r[5] |= BL_SM_STAT_READ;
    }
}

/* A write to SM n's activate register (byte 6): enable, disable, repeat request. */
static void sm_activate(bl_esc *e, int n, uint8_t v)
{
    uint8_t *r = smreg(e, n);
    uint8_t old = r[6];
    v &= 0xC3;            /* enable, repeat, latch ECAT, latch PDI */
    if ((v ^ old) & 0x01) /* enabled or disabled: the buffer starts empty */
        r[5] =
            (v & 0x01) && (r[4] & BL_SM_MODE_MASK) != BL_SM_MODE_MAILBOX ? BL_SM_STAT_NO_BUFFER : 0;
    if (((v ^ old) & 0x02) && (r[4] & BL_SM_MODE_MASK) == BL_SM_MODE_MAILBOX &&
        (r[4] & BL_SM_DIR_MASK) == BL_SM_DIR_READ && (v & 0x01)) {
        /* repeat: the last message is still in the buffer, offer it again; acknowledge in
         * the PDI control register */
        r[5] |= BL_SM_STAT_FULL;
        r[7] = (uint8_t)((r[7] & ~0x02) | (v & 0x02));
    }
    r[6] = v;
}

void bl_esc_app_write(bl_esc *e, uint16_t addr, const uint8_t *in, uint16_t n)
{
    if (addr >= BL_ESC_RAM_START && (uint32_t)addr + n <= BL_ESC_MEM)
        memcpy(e->mem + addr, in, n);
}

int bl_esc_mbx_in_put(bl_esc *e, const uint8_t *data, uint16_t n)
{
    int sm = e->mbx_in_len ? sm_at(e, e->mbx_in_start) : -1;
    uint8_t *r;
    uint16_t l;
    if (sm < 0)
        return 0;
    r = smreg(e, sm);
    l = bl_get16(r + 2);
    if ((r[4] & BL_SM_MODE_MASK) != BL_SM_MODE_MAILBOX || (r[5] & BL_SM_STAT_FULL))
        return 0;
    if (n > l)
        n = l;
    memcpy(e->mem + e->mbx_in_start, data, n);
    memset(e->mem + e->mbx_in_start + n, 0, (size_t)(l - n));
    r[5] = BL_SM_STAT_FULL | BL_SM_STAT_WRITTEN;
    return 1;
}

void bl_esc_mbx_out_release(bl_esc *e)
{
    int sm = e->mbx_out_len ? sm_at(e, e->mbx_out_start) : -1;
    if (sm >= 0)
        smreg(e, sm)[5] = BL_SM_STAT_READ;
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
            if ((smreg(e, n)[4] & BL_SM_MODE_MASK) == BL_SM_MODE_MAILBOX)
                smreg(e, n)[5] = 0;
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
        al_publish(e);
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
    al_publish(e);
}

void bl_esc_al_error(bl_esc *e, uint8_t state, uint16_t code)
{
    if (al_rank(state) < al_rank(e->al_state))
        al_set(e, state);
    al_fail(e, code);
    al_publish(e);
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
        armed |= (smreg(e, n)[6] & 1) && (smreg(e, n)[4] & BL_SM_WATCHDOG);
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

static uint64_t dc_system(const bl_esc *e)
{
    return (uint64_t)dc_local(e) + bl_get64(e->mem + BL_ESC_REG_DC_OFFSET);
}

/* A write to 0x0900: every port latches when the frame passes it (port 1 when it comes
 * back from the slaves behind). */
static void dc_latch(bl_esc *e)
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
static void dc_time_control(bl_esc *e)
{
    uint64_t w = 0, sys = dc_system(e);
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

static int eeprom_ecat_owned(const bl_esc *e)
{
    uint8_t c = e->mem[BL_ESC_REG_EEPCFG];
    return !(c & 0x01) || (c & 0x02); /* not offered to the PDI, or forced to ECAT */
}

static void eeprom_command(bl_esc *e)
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
        (void)sii_load(e);
        err = (uint8_t)((err & ~0x08) | (m[BL_ESC_REG_EEPCTL + 1] & 0x08));
    } else {
        err |= 0x20;
    }
    /* the command is done at once: the command bits and busy read 0 again */
    m[BL_ESC_REG_EEPCTL + 1] = err;
    m[BL_ESC_REG_EEPCTL] = (uint8_t)((m[BL_ESC_REG_EEPCTL] & 0x01) | (e->eeprom_8byte ? 0x40 : 0) |
                                     (e->eeprom_len > 2048 ? 0x80 : 0));
}

/* ---- the master's accesses -------------------------------------------------------------- */

/* One register byte written by the master (address < 0x1000). */
static void reg_write(bl_esc *e, uint16_t a, uint8_t v)
{
    uint8_t *m = e->mem;
    if (a < 0x0010 || (a >= 0x0012 && a < 0x0014) || (a >= 0x0110 && a < 0x0120) ||
        (a >= 0x0130 && a < 0x0200) || (a >= 0x0204 && a < 0x0300) || a == 0x0440 || a == 0x0441 ||
        a == 0x0501 || (a >= 0x0904 && a < 0x0910) || (a >= 0x0918 && a < 0x0920) ||
        (a >= 0x092C && a < 0x0930) || a >= 0x0E00)
        return; /* read-only for the master */
    if ((a >= 0x0300 && a < 0x0314) || a == 0x0442 || a == 0x0443) {
        m[a] = 0; /* error and watchdog counters: a write clears */
    } else if (a >= 0x0120 && a < 0x0122) {
        m[a] = v;
        e->al_written = 1;
    } else if (a >= BL_ESC_REG_EEPCTL && a < 0x0510) {
        if (!eeprom_ecat_owned(e))
            return;
        if (a == BL_ESC_REG_EEPCTL) {
            m[a] = (uint8_t)((m[a] & ~0x01) | (v & 0x01));
            e->eep_cmd_written |= 1;
        } else if (a == BL_ESC_REG_EEPCTL + 1) {
            m[a] = (uint8_t)((m[a] & 0x78) | (v & 0x07));
            e->eep_cmd_written |= 2;
        } else {
            m[a] = v;
        }
    } else if (a >= BL_ESC_REG_FMMU && a < BL_ESC_REG_FMMU + 16 * BL_ESC_N_FMMU) {
        m[a] = v;
    } else if (a >= BL_ESC_REG_SM && a < 0x0900) {
        int n = (a - BL_ESC_REG_SM) / 8, o = (a - BL_ESC_REG_SM) % 8;
        if (n >= BL_ESC_N_SM || o == 5 || o == 7)
            return;
        if (o == 6)
            sm_activate(e, n, v);
        else if (!(smreg(e, n)[6] & 0x01)) /* the configuration only while disabled */
            m[a] = v;
    } else if (a >= BL_ESC_REG_DC_RECV && a < BL_ESC_REG_DC_RECV + 4) {
        e->dc_latch = 1;
    } else if (a >= BL_ESC_REG_DC_SYSTIME && a < BL_ESC_REG_DC_SYSTIME + 8) {
        e->systime_w[a - BL_ESC_REG_DC_SYSTIME] = v;
        e->systime_written |= (uint8_t)(1u << (a - BL_ESC_REG_DC_SYSTIME));
    } else if (a >= 0x0600 && a < 0x0800) {
        return; /* FMMUs this ESC does not have */
    } else {
        m[a] = v;
    }
}

int bl_esc_read(bl_esc *e, uint16_t addr, uint8_t *out, uint16_t n)
{
    uint32_t a, end = (uint32_t)addr + n;
    uint8_t done = 0;
    int ok = 0, sm, i;
    if (addr < BL_ESC_REG_DC_SYSTIME + 8 && end > BL_ESC_REG_DC_SYSTIME)
        bl_put64(e->mem + BL_ESC_REG_DC_SYSTIME, dc_system(e));
    for (a = addr; a < end; a++) {
        uint8_t *o = out + (a - addr);
        if (a >= BL_ESC_MEM) { /* nothing there: reads as 0 */
            *o = 0;
            ok = 1;
            continue;
        }
        sm = a >= BL_ESC_RAM_START ? sm_at(e, a) : -1;
        if (sm >= 0) {
            uint8_t *r = smreg(e, sm);
            if (!sm_master_may_read(e, sm))
                continue;
            if (a == (uint32_t)bl_get16(r) + bl_get16(r + 2) - 1)
                done |= (uint8_t)(1u << sm);
        }
        *o = e->mem[a];
        ok = 1;
    }
    for (i = 0; i < BL_ESC_N_SM; i++)
        if (done & (1u << i))
            sm_read_done(e, i);
    return ok;
}

int bl_esc_write(bl_esc *e, uint16_t addr, const uint8_t *in, uint16_t n)
{
    uint32_t a, end = (uint32_t)addr + n;
    uint8_t done = 0;
    int ok = 0, sm, i;
    e->eep_cmd_written = e->systime_written = 0;
    e->dc_latch = e->al_written = 0;
    for (a = addr; a < end; a++) {
        uint8_t v = in[a - addr];
        if (a >= BL_ESC_MEM) {
            ok = 1;
            continue;
        }
        if (a < BL_ESC_RAM_START) {
            reg_write(e, (uint16_t)a, v);
            ok = 1;
            continue;
        }
        sm = sm_at(e, a);
        if (sm < 0) {
            e->mem[a] = v;
        } else {
            uint8_t *r = smreg(e, sm);
            if (!sm_master_may_write(e, sm))
                continue;
            if ((r[4] & BL_SM_MODE_MASK) == BL_SM_MODE_MAILBOX)
                e->mem[a] = v;
            else
                e->shadow[a - BL_ESC_RAM_START] = v;
            if (a == (uint32_t)bl_get16(r) + bl_get16(r + 2) - 1)
                done |= (uint8_t)(1u << sm);
        }
        ok = 1;
    }
    for (i = 0; i < BL_ESC_N_SM; i++)
        if (done & (1u << i))
            sm_write_done(e, i);
    if (e->eep_cmd_written & 2)
        eeprom_command(e);
    if (e->dc_latch)
        dc_latch(e);
    if (e->systime_written)
        dc_time_control(e);
    if (e->al_written)
        bl_esc_al_request(e, bl_get16(e->mem + BL_ESC_REG_ALCTL));
    return ok;
}
