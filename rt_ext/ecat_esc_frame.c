/* ecat_esc_frame.c - an EtherCAT frame through a chain of emulated ESCs: the frame and
 * datagram layout (ETG.1000.4), the addressing of each command, the FMMUs' logical to
 * physical mapping and the working counter as the standard increments it.  RT-safe, all of
 * it: the datagrams are processed in place, the only buffers are on the stack.
 */
#include <string.h>

#include "ecat_esc.h"
#include "ecat_pdo.h"

enum {
    CMD_NOP = 0,
    CMD_APRD = 1,
    CMD_APWR = 2,
    CMD_APRW = 3,
    CMD_FPRD = 4,
    CMD_FPWR = 5,
    CMD_FPRW = 6,
    CMD_BRD = 7,
    CMD_BWR = 8,
    CMD_BRW = 9,
    CMD_LRD = 10,
    CMD_LWR = 11,
    CMD_LRW = 12,
    CMD_ARMW = 13,
    CMD_FRMW = 14
};

#define DG_MORE 0x8000
#define DG_LEN_MASK 0x07FF
#define DG_MAX 1500

int bl_esc_frame_check(const uint8_t *frame, size_t len, size_t *dg, size_t *dg_len)
{
    size_t off = 12, p, end;
    uint16_t h;
    if (len < BL_ECAT_ETH_HDR)
        return -1;
    if (frame[off] == 0x81 && frame[off + 1] == 0x00) /* a VLAN tag: ESCs ignore it */
        off += 4;
    if (len < off + 2 || ((uint16_t)(frame[off] << 8 | frame[off + 1])) != BL_ECAT_ETHERTYPE)
        return 1;
    off += 2;
    if (len < off + 2)
        return -1;
    h = bl_get16(frame + off);
    if (h >> 12 != 1) /* not a frame of EtherCAT commands */
        return 1;
    p = off + 2;
    end = p + (h & DG_LEN_MASK);
    if (end > len || end - p < BL_ECAT_DG_HDR + 2)
        return -1;
    for (;;) {
        uint16_t l;
        if (p + BL_ECAT_DG_HDR + 2 > end)
            return -1;
        l = bl_get16(frame + p + 6);
        if (p + BL_ECAT_DG_HDR + (l & DG_LEN_MASK) + 2 > end)
            return -1;
        p += BL_ECAT_DG_HDR + (l & DG_LEN_MASK) + 2;
        if (!(l & DG_MORE))
            break;
    }
    *dg = off + 2;
    *dg_len = end - (off + 2);
    return 0;
}

/* The logical range [la, la + n) through the ESC's FMMUs: reads (dir 1) from memory into
 * data, or writes (dir 2) from src into memory.  1 if any byte was read / written. */
static int fmmu_pass(bl_esc *e, uint32_t la, uint8_t *data, const uint8_t *src, uint16_t n,
                     uint8_t dir)
{
    int f, any = 0;
    for (f = 0; f < BL_ESC_N_FMMU; f++) {
        const uint8_t *r = e->mem + BL_ESC_REG_FMMU + 16 * f;
        uint32_t ls = bl_get32(r), le = ls + bl_get16(r + 4), lo, hi;
        if (!(r[12] & 1) || !(r[11] & dir))
            continue;
        lo = la > ls ? la : ls;
        hi = la + n < le ? la + n : le;
        if (lo >= hi)
            continue;
        {
            uint16_t phys = (uint16_t)(bl_get16(r + 8) + (lo - ls)), cnt = (uint16_t)(hi - lo);
            if (dir == 1)
                any |= bl_esc_read(e, phys, data + (lo - la), cnt);
            else
                any |= bl_esc_write(e, phys, src + (lo - la), cnt);
        }
    }
    return any;
}

/* One datagram through one ESC; returns its working-counter increment. */
static int datagram(bl_esc *e, uint8_t *d)
{
    uint8_t cmd = d[0];
    uint16_t adp = bl_get16(d + 2), ado = bl_get16(d + 4);
    uint16_t n = bl_get16(d + 6) & DG_LEN_MASK;
    uint8_t *data = d + BL_ECAT_DG_HDR;
    uint8_t tmp[DG_MAX], old[DG_MAX];
    int addressed, inc = 0;

    switch (cmd) {
    case CMD_APRD:
    case CMD_APWR:
    case CMD_APRW:
    case CMD_ARMW:
    case CMD_BRD:
    case CMD_BWR:
    case CMD_BRW:
        /* position addressing: each slave increments the address, the one that sees 0 is
         * addressed; broadcasts address all and increment it too */
        addressed = adp == 0;
        bl_put16(d + 2, (uint16_t)(adp + 1));
        break;
    case CMD_FPRD:
    case CMD_FPWR:
    case CMD_FPRW:
    case CMD_FRMW:
        addressed =
            adp == bl_get16(e->mem + BL_ESC_REG_STADR) ||
            ((e->mem[BL_ESC_REG_DLCTL + 3] & 0x01) && adp == bl_get16(e->mem + BL_ESC_REG_ALIAS));
        break;
    default:
        addressed = 0;
    }
    switch (cmd) {
    case CMD_APRD:
    case CMD_FPRD:
        if (addressed)
            inc = bl_esc_read(e, ado, data, n);
        break;
    case CMD_APWR:
    case CMD_FPWR:
    case CMD_BWR:
        if (addressed || cmd == CMD_BWR)
            inc = bl_esc_write(e, ado, data, n);
        break;
    case CMD_APRW:
    case CMD_FPRW:
        if (addressed) {
            memcpy(tmp, data, n);
            inc = bl_esc_read(e, ado, data, n);
            inc += 2 * bl_esc_write(e, ado, tmp, n);
        }
        break;
    case CMD_BRD: /* every slave ORs its data in */
        memset(tmp, 0, n);
        inc = bl_esc_read(e, ado, tmp, n);
        for (int i = 0; i < n; i++)
            data[i] |= tmp[i];
        break;
    case CMD_BRW: /* every slave writes the data as it arrives and ORs its old data in */
        memset(old, 0, n);
        memcpy(tmp, data, n);
        inc = bl_esc_read(e, ado, old, n);
        inc += 2 * bl_esc_write(e, ado, tmp, n);
        for (int i = 0; i < n; i++)
            data[i] |= old[i];
        break;
    case CMD_ARMW:
    case CMD_FRMW: /* the addressed slave reads, every other one writes what it read */
        inc = addressed ? bl_esc_read(e, ado, data, n) : bl_esc_write(e, ado, data, n);
        break;
    case CMD_LRD:
        inc = fmmu_pass(e, bl_get32(d + 2), data, data, n, 1);
        break;
    case CMD_LWR:
        inc = fmmu_pass(e, bl_get32(d + 2), data, data, n, 2);
        break;
    case CMD_LRW: /* the write takes the data as it arrived, the read replaces it */
        memcpy(tmp, data, n);
        inc = fmmu_pass(e, bl_get32(d + 2), data, data, n, 1);
        inc += 2 * fmmu_pass(e, bl_get32(d + 2), data, tmp, n, 2);
        break;
    default: /* NOP, and commands this ESC does not know: passed on untouched */
        break;
    }
    return inc;
}

void bl_esc_frame(bl_esc *esc, int n, uint8_t *frame, size_t dg, size_t dg_len, int64_t now_ns,
                  bl_esc_frame_info *info)
{
    int s;
    info->datagrams = info->logical = 0;
    for (s = 0; s < n; s++) {
        bl_esc *e = &esc[s];
        size_t p = dg, end = dg + dg_len;
        e->now_ns = now_ns;
        for (;;) {
            uint8_t *d = frame + p;
            uint16_t l = bl_get16(d + 6), len = l & DG_LEN_MASK;
            uint8_t *wkc = d + BL_ECAT_DG_HDR + len;
            int inc = datagram(e, d);
            if (inc) {
                bl_put16(wkc, (uint16_t)(bl_get16(wkc) + inc));
                e->wkc_total += (uint64_t)inc;
            }
            if (s == 0) {
                info->datagrams++;
                info->logical += d[0] >= CMD_LRD && d[0] <= CMD_LRW;
            }
            p += BL_ECAT_DG_HDR + len + 2;
            if (!(l & DG_MORE) || p >= end)
                break;
        }
    }
}

/* The FMMU window [lo, hi) of a logical range, mapped to physical memory, meets SM n. */
static int reaches_sm(const bl_esc *e, int sm, uint32_t phys, uint32_t cnt)
{
    uint16_t s, l;
    uint8_t c;
    return bl_esc_sm(e, sm, &s, &l, &c) && phys < (uint32_t)s + l && phys + cnt > s;
}

int bl_esc_frame_cyclic(const bl_esc *esc, int n, const uint8_t *frame, size_t dg, size_t dg_len)
{
    size_t p = dg, end = dg + dg_len;
    for (;;) {
        const uint8_t *d = frame + p;
        uint16_t l = bl_get16(d + 6), len = l & DG_LEN_MASK;
        if (d[0] >= CMD_LRD && d[0] <= CMD_LRW) {
            uint32_t la = bl_get32(d + 2);
            int s, f;
            for (s = 0; s < n; s++) {
                const bl_esc *e = &esc[s];
                if (e->al_state != BL_AL_SAFEOP && e->al_state != BL_AL_OP)
                    continue;
                for (f = 0; f < BL_ESC_N_FMMU; f++) {
                    const uint8_t *r = e->mem + BL_ESC_REG_FMMU + 16 * f;
                    uint32_t ls = bl_get32(r), le = ls + bl_get16(r + 4), lo, hi, ph;
                    if (!(r[12] & 1))
                        continue;
                    lo = la > ls ? la : ls;
                    hi = la + len < le ? la + len : le;
                    if (lo >= hi)
                        continue;
                    ph = bl_get16(r + 8) + (lo - ls);
                    if (reaches_sm(e, 2, ph, hi - lo) || reaches_sm(e, 3, ph, hi - lo))
                        return 1;
                }
            }
        }
        p += BL_ECAT_DG_HDR + len + 2;
        if (!(l & DG_MORE) || p >= end)
            return 0;
    }
}
