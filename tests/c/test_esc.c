/* test_esc.c - the EtherCAT slave emulation on its own, without Python: built and run by
 * tests/c/run.sh with -Werror, and again under AddressSanitizer and UndefinedBehaviorSanitizer.
 *
 * Frames are built here from ETG.1000.4's layout and checked against the standard's rules,
 * not against the code under test:
 *   1. addressing and the working counter: BRD counts the slaves, APWR hits the slave whose
 *      position address reaches 0, FPRW is +3, ARMW is one read and n - 1 writes, NOP is 0;
 *   2. the AL state machine refuses INIT -> OP with 0x0011 and the error flag;
 *   3. the SII interface returns the image's words;
 *   4. a mailbox SyncManager refuses a write while full and takes one once emptied;
 *   5. LRW through the FMMUs: +3 per slave, inputs read from SM3, outputs committed to SM2;
 *   6. the segment: malformed and foreign frames refused and counted, an injected drop
 *      unanswered.
 * Exit status 0 when every check holds; each failure prints one line.
 */
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "ecat_emu.h"
#include "ecat_esc.h"
#include "ecat_pdo.h"

static int failures;

#define CHECK(cond, ...)                                                                           \
    do {                                                                                           \
        if (!(cond)) {                                                                             \
            failures++;                                                                            \
            printf("FAIL %s:%d: ", __FILE__, __LINE__);                                            \
            printf(__VA_ARGS__);                                                                   \
            printf("\n");                                                                          \
        }                                                                                          \
    } while (0)

#define N 2

static uint8_t img[256];

/* A minimal SII image: the configuration area with its CRC-8 (x^8 + x^2 + x + 1, preset
 * 0xFF), the identity, the standard mailbox; no categories. */
static void make_eeprom(void)
{
    uint8_t c = 0xFF;
    int i, b;
    memset(img, 0, sizeof img);
    img[0] = 0x08;
    for (i = 0; i < 14; i++) {
        c ^= img[i];
        for (b = 0; b < 8; b++)
            c = (uint8_t)((c & 0x80) ? (c << 1) ^ 0x07 : c << 1);
    }
    img[14] = c;
    bl_put32(img + 0x10, 0x00000B1A);
    bl_put16(img + 0x30, BL_ECAT_MBX_OUT_START);
    bl_put16(img + 0x32, BL_ECAT_MBX_SIZE);
    bl_put16(img + 0x34, BL_ECAT_MBX_IN_START);
    bl_put16(img + 0x36, BL_ECAT_MBX_SIZE);
    memset(img + 0x80, 0xFF, sizeof img - 0x80);
}

/* One datagram in a frame of its own; returns its data pointer, *wkc its counter after. */
static uint8_t fr[BL_EMU_FRAME_MAX];
static size_t fr_len;
static uint8_t *build(uint8_t cmd, uint32_t addr, const void *data, uint16_t n)
{
    uint8_t *d = fr + 16;
    memset(fr, 0, sizeof fr);
    memset(fr, 0xFF, 6);
    fr[12] = 0x88;
    fr[13] = 0xA4;
    bl_put16(fr + 14, (uint16_t)((10 + n + 2) | 0x1000));
    d[0] = cmd;
    d[1] = 0x80;
    bl_put32(d + 2, addr);
    bl_put16(d + 6, n);
    if (data)
        memcpy(d + 10, data, n);
    fr_len = 16 + 10 + n + 2;
    return d + 10;
}

static int through(bl_esc *esc, uint16_t n)
{
    size_t dg, dl;
    bl_esc_frame_info info;
    if (bl_esc_frame_check(fr, fr_len, &dg, &dl))
        return -1;
    bl_esc_frame(esc, N, fr, dg, dl, 0, &info);
    return bl_get16(fr + 16 + 10 + n);
}

static uint32_t ap(int pos, uint16_t ado)
{
    return (uint32_t)(uint16_t)(-pos) | (uint32_t)ado << 16;
}

static uint32_t fp(int pos, uint16_t ado)
{
    return (uint32_t)(0x1001 + pos) | (uint32_t)ado << 16;
}

static void test_esc_chain(void)
{
    static bl_esc esc[N];
    uint8_t b[16], sm[16];
    uint8_t *d;
    int i;
    for (i = 0; i < N; i++) {
        CHECK(bl_esc_init(&esc[i], i, N, img, sizeof img, 1000, 1, 0) == 0, "init %d", i);
        esc[i].pd_out_start = BL_ECAT_SM2_START; /* what the emulator's drive needs */
        esc[i].pd_out_len = BL_ECAT_RX_BYTES;
        esc[i].pd_in_start = BL_ECAT_SM3_START;
        esc[i].pd_in_len = BL_ECAT_TX_BYTES;
    }
    build(7 /* BRD */, 0, NULL, 2);
    CHECK(through(esc, 2) == N, "BRD counts %d slaves", N);
    for (i = 0; i < N; i++) {
        uint16_t st = (uint16_t)(0x1001 + i);
        build(2 /* APWR */, ap(i, 0x0010), &st, 2);
        CHECK(through(esc, 2) == 1, "APWR at position %d", i);
    }
    build(6 /* FPRW */, fp(1, 0x0990), b, 8);
    CHECK(through(esc, 8) == 3, "FPRW: read +1, write +2");
    build(13 /* ARMW */, ap(0, 0x0990), NULL, 8);
    CHECK(through(esc, 8) == N, "ARMW: one read, N - 1 writes");
    build(0 /* NOP */, fp(0, 0x0010), NULL, 2);
    CHECK(through(esc, 2) == 0, "NOP");
    /* AL: INIT -> OP is invalid */
    bl_put16(b, 0x08);
    build(5 /* FPWR */, fp(0, 0x0120), b, 2);
    through(esc, 2);
    CHECK(bl_get16(esc[0].mem + 0x0130) == 0x11 && bl_get16(esc[0].mem + 0x0134) == 0x0011,
          "INIT -> OP refused with 0x0011: 0x%04x 0x%04x", bl_get16(esc[0].mem + 0x0130),
          bl_get16(esc[0].mem + 0x0134));
    /* SII: read word 8 (vendor) */
    bl_put16(b, 0x0100);
    bl_put32(b + 2, 8);
    build(5, fp(1, 0x0502), b, 6);
    through(esc, 6);
    d = build(4 /* FPRD */, fp(1, 0x0508), NULL, 8);
    CHECK(through(esc, 8) == 1 && memcmp(d, img + 0x10, 8) == 0, "SII word 8");
    /* the mailbox SyncManagers */
    bl_put16(sm, BL_ECAT_MBX_OUT_START);
    bl_put16(sm + 2, BL_ECAT_MBX_SIZE);
    sm[4] = 0x26;
    sm[5] = 0;
    sm[6] = 1;
    sm[7] = 0;
    bl_put16(sm + 8, BL_ECAT_MBX_IN_START);
    bl_put16(sm + 10, BL_ECAT_MBX_SIZE);
    sm[12] = 0x22;
    sm[13] = 0;
    sm[14] = 1;
    sm[15] = 0;
    build(5, fp(0, 0x0800), sm, 16);
    through(esc, 16);
    build(5, fp(0, BL_ECAT_MBX_OUT_START), NULL, BL_ECAT_MBX_SIZE);
    CHECK(through(esc, BL_ECAT_MBX_SIZE) == 1, "mailbox written");
    CHECK(esc[0].events & BL_ESC_EV_MBX_WRITTEN, "the application told");
    build(5, fp(0, BL_ECAT_MBX_OUT_START), NULL, BL_ECAT_MBX_SIZE);
    CHECK(through(esc, BL_ECAT_MBX_SIZE) == 0, "a full mailbox refuses the write");
    bl_esc_mbx_out_release(&esc[0]);
    build(5, fp(0, BL_ECAT_MBX_OUT_START), NULL, BL_ECAT_MBX_SIZE);
    CHECK(through(esc, BL_ECAT_MBX_SIZE) == 1, "emptied, it takes one again");
    /* LRW through FMMUs onto SM2 (outputs) and SM3 (inputs) */
    for (i = 0; i < N; i++) {
        uint8_t f[32], tx[BL_ECAT_TX_BYTES];
        memset(f, 0, sizeof f);
        bl_put16(sm, BL_ECAT_SM2_START);
        bl_put16(sm + 2, BL_ECAT_RX_BYTES);
        sm[4] = 0x64;
        bl_put16(sm + 8, BL_ECAT_SM3_START);
        bl_put16(sm + 10, BL_ECAT_TX_BYTES);
        sm[12] = 0x20;
        build(5, fp(i, 0x0810), sm, 16);
        through(esc, 16);
        bl_put32(f, 0x10000u + (uint32_t)(BL_ECAT_RX_BYTES * i));
        bl_put16(f + 4, BL_ECAT_RX_BYTES);
        f[7] = 7;
        bl_put16(f + 8, BL_ECAT_SM2_START);
        f[11] = 2;
        f[12] = 1;
        bl_put32(f + 16, 0x10000u + BL_ECAT_RX_BYTES * N + (uint32_t)(BL_ECAT_TX_BYTES * i));
        bl_put16(f + 20, BL_ECAT_TX_BYTES);
        f[23] = 7;
        bl_put16(f + 24, BL_ECAT_SM3_START);
        f[27] = 1;
        f[28] = 1;
        build(5, fp(i, 0x0600), f, 32);
        through(esc, 32);
        memset(tx, 0x10 + i, sizeof tx);
        bl_esc_app_write(&esc[i], BL_ECAT_SM3_START, tx, sizeof tx);
    }
    {
        uint8_t pd[(BL_ECAT_RX_BYTES + BL_ECAT_TX_BYTES) * N];
        memset(pd, 0xA5, sizeof pd);
        d = build(12 /* LRW */, 0x10000u, pd, sizeof pd);
        CHECK(through(esc, sizeof pd) == 3 * N, "LRW: 3 per slave");
        CHECK(d[BL_ECAT_RX_BYTES * N] == 0x10 && d[BL_ECAT_RX_BYTES * N + BL_ECAT_TX_BYTES] == 0x11,
              "inputs from SM3");
        CHECK(esc[1].mem[BL_ECAT_SM2_START] == 0xA5 && (esc[1].events & BL_ESC_EV_PD_WRITTEN),
              "outputs committed to SM2");
    }
    for (i = 0; i < N; i++)
        bl_esc_free(&esc[i]);
}

/* A free mass-damper's exact ZOH (the plant's numbers do not matter here). */
static void free_plant(bl_plant_params *pp, double T)
{
    double m = 0.06, b = 0.05, a = b / m, e = exp(-a * T);
    int mode;
    memset(pp, 0, sizeof *pp);
    pp->mass = m;
    pp->damping = b;
    for (mode = 0; mode < 2; mode++) {
        bl_zoh *z = &pp->step[mode];
        z->phi[0] = 1.0;
        z->phi[1] = (1.0 - e) / a;
        z->phi[3] = e;
        z->gam[0] = (T - (1.0 - e) / a) / b;
        z->gam[1] = (1.0 - e) / b;
        pp->sub[mode] = pp->step_rel[mode] = pp->sub_rel[mode] = *z;
    }
}

static void test_segment(void)
{
    bl_params p;
    const uint8_t *im[N] = {img, img};
    size_t len[N] = {sizeof img, sizeof img};
    const char *why = "";
    bl_ecat_emu *E;
    int64_t delay;
    memset(&p, 0, sizeof p);
    p.n_joints = 1;
    p.period = 0.001;
    p.substeps = 1;
    p.sensor.sensitivity = 1.0;
    free_plant(&p.plant[0], p.period);
    free_plant(&p.plant[1], p.period);
    E = bl_ecat_emu_create(&p, NULL, NULL, im, len, 1, 0, 1, 50, 1, &why);
    CHECK(E != NULL, "segment: %s", why);
    if (!E)
        return;
    build(7, 0, NULL, 2);
    CHECK(bl_ecat_emu_frame(E, fr, fr_len - 1, 0, &delay) == -1, "malformed");
    fr[13] = 0x00;
    CHECK(bl_ecat_emu_frame(E, fr, fr_len, 0, &delay) == -2, "foreign");
    build(7, 0, NULL, 2);
    atomic_store(&E->inj_drop, 1);
    CHECK(bl_ecat_emu_frame(E, fr, fr_len, 0, &delay) == 0, "dropped");
    CHECK(bl_ecat_emu_frame(E, fr, fr_len, 0, &delay) == (int)fr_len && bl_get16(fr + 16 + 12) == N,
          "answered");
    CHECK(atomic_load(&E->malformed) == 1 && atomic_load(&E->foreign) == 1 &&
              atomic_load(&E->dropped) == 1,
          "counted");
    bl_ecat_emu_destroy(E);
}

int main(void)
{
    make_eeprom();
    test_esc_chain();
    test_segment();
    if (failures) {
        printf("test_esc: %d check(s) failed\n", failures);
        return 1;
    }
    printf("test_esc: all checks passed\n");
    return 0;
}
