/* ecat_esc.c - one emulated ESC: its power-up registers, the memory as the master reads and
 * writes it (which bytes are read-only, what a write sets off) and the SyncManagers (mailbox
 * and 3-buffer).  What the registers control is in ecat_esc_app.c (AL state machine, SII
 * EEPROM interface, watchdog, DC); the frame walk in ecat_esc_frame.c.  RT-safe except
 * bl_esc_init / bl_esc_free.
 */
#include <stdlib.h>
#include <string.h>

#include "ecat_esc.h"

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
    loaded = bl_esc_sii_load(e);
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
    bl_esc_al_publish(e);
    e->events = 0;
    e->wd_last_ns = 0;
}

/* ---- SyncManagers ----------------------------------------------------------------------- */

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
    uint8_t *r = bl_esc_smreg(e, n);
    if ((r[4] & BL_SM_DIR_MASK) != BL_SM_DIR_READ)
        return 0; /* the master's own buffer: the ESC refuses to read it back */
    if ((r[4] & BL_SM_MODE_MASK) == BL_SM_MODE_MAILBOX)
        return (r[5] & BL_SM_STAT_FULL) != 0;
    return 1; /* 3-buffer: the latest complete buffer is always there */
}

static int sm_master_may_write(bl_esc *e, int n)
{
    uint8_t *r = bl_esc_smreg(e, n);
    if ((r[4] & BL_SM_DIR_MASK) != BL_SM_DIR_WRITE)
        return 0;
    if ((r[4] & BL_SM_MODE_MASK) == BL_SM_MODE_MAILBOX)
        return !(r[5] & BL_SM_STAT_FULL);
    return 1;
}

/* The master's write reached the last byte of SM n: the buffer is handed over. */
static void sm_write_done(bl_esc *e, int n)
{
    uint8_t *r = bl_esc_smreg(e, n);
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
    uint8_t *r = bl_esc_smreg(e, n);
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
    uint8_t *r = bl_esc_smreg(e, n);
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
    r = bl_esc_smreg(e, sm);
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
        bl_esc_smreg(e, sm)[5] = BL_SM_STAT_READ;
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
        if (!bl_esc_eeprom_ecat_owned(e))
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
        else if (!(bl_esc_smreg(e, n)[6] & 0x01)) /* the configuration only while disabled */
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
        bl_put64(e->mem + BL_ESC_REG_DC_SYSTIME, bl_esc_dc_system(e));
    for (a = addr; a < end; a++) {
        uint8_t *o = out + (a - addr);
        if (a >= BL_ESC_MEM) { /* nothing there: reads as 0 */
            *o = 0;
            ok = 1;
            continue;
        }
        sm = a >= BL_ESC_RAM_START ? sm_at(e, a) : -1;
        if (sm >= 0) {
            uint8_t *r = bl_esc_smreg(e, sm);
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
            uint8_t *r = bl_esc_smreg(e, sm);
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
        bl_esc_eeprom_command(e);
    if (e->dc_latch)
        bl_esc_dc_latch(e);
    if (e->systime_written)
        bl_esc_dc_time_control(e);
    if (e->al_written)
        bl_esc_al_request(e, bl_get16(e->mem + BL_ESC_REG_ALCTL));
    return ok;
}
