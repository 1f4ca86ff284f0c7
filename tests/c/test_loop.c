/* test_loop.c - the real-time core on its own, without Python: built and run by .ci/run with
 * -Werror, and again under AddressSanitizer and UndefinedBehaviorSanitizer.
 *
 * Each check compares against something independent of the code under test:
 *   1. a free mass-damper (zero gains) against its closed-form solution;
 *   2. two equal plants coupled by eq. 18 with no dissipation terms: the coupling forces are
 *      equal and opposite, so q_m + q_s moves as one free mass-damper from rest (it stays put),
 *      while the difference decays (the configuration is inside the exact stability limit);
 *   3. the SPSC ring: what goes in comes out in order, and a full ring drops and counts;
 *   4. the seqlock mailbox: a written command reads back whole;
 *   5. the plant alone (bl_plant_only, the drive emulators' plant), sensed and advanced with
 *      the commands the coupled loop applied, reads what the loop's own plant read, bit for
 *      bit (force table, encoder and sensor noise included): the two share one plant step,
 *      and a run against the emulated drives depends on it;
 *   6. the channel model's ages against a brute-force reading of its delay table.
 * Exit status 0 when every check holds; each failure prints one line.
 */
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "bilateral_rt.h"
#include "rt.h"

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

/* Exact ZOH of m q'' + b q' = u over dt, x = (q, v), written out by hand (not by the code
 * under test, which takes its matrices from Python's scipy). */
static void zoh(double m, double b, double dt, bl_zoh *z)
{
    double a = b / m, e = exp(-a * dt);
    z->phi[0] = 1.0;
    z->phi[1] = (1.0 - e) / a;
    z->phi[2] = 0.0;
    z->phi[3] = e;
    z->gam[0] = (dt - (1.0 - e) / a) / b;
    z->gam[1] = (1.0 - e) / b;
}

static void plant(bl_plant_params *pp, double m, double b, double T, double q0, double v0)
{
    int mode;
    memset(pp, 0, sizeof *pp);
    pp->mass = m;
    pp->damping = b;
    pp->q0 = q0;
    pp->v0 = v0;
    for (mode = 0; mode < 2; mode++) {
        zoh(m, b, T, &pp->step[mode]);
        zoh(m, b, T, &pp->sub[mode]);
        pp->step_rel[mode] = pp->step[mode];
        pp->sub_rel[mode] = pp->sub[mode];
    }
}

static void params(bl_params *p, double kp, double q0m, double v0m)
{
    const double T = 0.003, m = 1.217 / 19.34, b = 1.0 / 19.34; /* the paper's rig */
    memset(p, 0, sizeof *p);
    p->n_joints = 1;
    p->period = T;
    p->substeps = 1;
    p->flush_tiny = 1;
    p->reset_periods = 1;
    p->ctl.kp = kp;
    p->ctl.alpha = 1.0;
    p->ctl.velocity = BL_VEL_EXACT;
    p->ctl.actuation = BL_ACT_IMMEDIATE;
    p->sensor.sensitivity = 1.0;
    plant(&p->plant[BL_MASTER], m, b, T, q0m, v0m);
    plant(&p->plant[BL_SLAVE], m, b, T, 0.0, 0.0);
}

static void test_free_plant_is_the_closed_form(void)
{
    bl_params p;
    bl_loop L;
    double rec[BL_STRIDE(1)];
    const double a = (1.0 / 19.34) / (1.217 / 19.34), v0 = 1.0;
    uint64_t k;
    params(&p, 0.0, 0.0, v0);
    CHECK(bl_loop_init(&L, &p, NULL, NULL) == 0, "bl_loop_init refused a valid loop");
    for (k = 0; k < 2000; k++) {
        double t = (double)k * p.period;
        bl_loop_period(&L, rec);
        double q = rec[BL_JCOL(BL_MASTER, 0, 1, BL_J_Q)], v = rec[BL_JCOL(BL_MASTER, 0, 1, BL_J_V)];
        double q_exact = v0 * (1.0 - exp(-a * t)) / a, v_exact = v0 * exp(-a * t);
        if (fabs(q - q_exact) > 1e-9 || fabs(v - v_exact) > 1e-9) {
            CHECK(0, "free plant at k %llu: q %.12g v %.12g, closed form %.12g %.12g",
                  (unsigned long long)k, q, v, q_exact, v_exact);
            break;
        }
        CHECK(rec[BL_JCOL(BL_MASTER, 0, 1, BL_J_COMMAND)] == 0.0, "zero gains, nonzero command");
    }
    CHECK(rec[BL_F_K] == 1999.0, "the record's k is %g, not 1999", rec[BL_F_K]);
    bl_loop_free(&L);
}

static void test_coupling_forces_are_equal_and_opposite(void)
{
    bl_params p;
    bl_loop L;
    double rec[BL_STRIDE(1)], d0 = 0.0, d = 0.0;
    uint64_t k;
    params(&p, 8.4, 0.1, 0.0);
    CHECK(bl_loop_init(&L, &p, NULL, NULL) == 0, "bl_loop_init refused a valid loop");
    for (k = 0; k < 4000; k++) {
        bl_loop_period(&L, rec);
        double qm = rec[BL_JCOL(BL_MASTER, 0, 1, BL_J_Q)],
               qs = rec[BL_JCOL(BL_SLAVE, 0, 1, BL_J_Q)];
        double tm = rec[BL_JCOL(BL_MASTER, 0, 1, BL_J_TAU)];
        double ts = rec[BL_JCOL(BL_SLAVE, 0, 1, BL_J_TAU)];
        if (k == 0)
            d0 = qm - qs;
        d = qm - qs;
        if (fabs(tm + ts) > 1e-12 || fabs(qm + qs - 0.1) > 1e-9) {
            CHECK(0, "k %llu: tau_m + tau_s = %.3g, q_m + q_s = %.12g (want 0.1)",
                  (unsigned long long)k, tm + ts, qm + qs);
            break;
        }
    }
    /* only the motors' own friction damps it (Kv = Kd = Pe = 0): about 3% is left at 12 s */
    CHECK(fabs(d) < 0.1 * fabs(d0), "the master-slave gap did not decay: %g from %g", d, d0);
    CHECK(L.state == BL_STATE_RUNNING && L.fault_latched == 0, "state %d fault 0x%x", L.state,
          L.fault_latched);
    bl_loop_free(&L);
}

static void test_ring_keeps_order_and_counts_drops(void)
{
    bl_ring r;
    double rec[3], out[3 * 64];
    uint64_t i, n;
    CHECK(bl_ring_init(&r, 3, 64) == 0, "bl_ring_init refused capacity 64");
    for (i = 0; i < 100; i++) {
        rec[0] = (double)i;
        rec[1] = -(double)i;
        rec[2] = 0.5;
        bl_ring_push(&r, rec);
    }
    n = bl_ring_pop(&r, out, 64);
    CHECK(n + atomic_load(&r.drops) == 100, "popped %llu + dropped %llu != pushed 100",
          (unsigned long long)n, (unsigned long long)atomic_load(&r.drops));
    for (i = 0; i < n; i++)
        if (out[3 * i] != (double)i || out[3 * i + 1] != -(double)i) {
            CHECK(0, "record %llu out of order: %g", (unsigned long long)i, out[3 * i]);
            break;
        }
    CHECK(bl_ring_pop(&r, out, 64) == 0, "an emptied ring gave more");
    bl_ring_free(&r);
}

static void test_mailbox_round_trip(void)
{
    bl_mailbox mb;
    bl_command c, got;
    memset(&mb, 0, sizeof mb);
    memset(&c, 0, sizeof c);
    c.kp = 8.4;
    c.estop = 1;
    c.reset_count = 7;
    bl_mailbox_write(&mb, &c);
    CHECK(bl_mailbox_read(&mb, &got) == 1, "a written mailbox read as unchanged");
    CHECK(got.kp == 8.4 && got.estop == 1 && got.reset_count == 7, "mailbox lost a field");
}

static void test_plant_alone_reads_what_the_loop_read(void)
{
    static const double pt[3] = {0.0, 0.5, 1.0}, pf[3] = {0.0, 1.0, 0.0};
    bl_params p;
    bl_loop L;
    bl_plant_only P;
    double rec[BL_STRIDE(1)], applied[2], applied1[2];
    uint64_t k;
    int side, bad = 0;
    params(&p, 8.4, 0.1, 0.0);
    p.plant[BL_MASTER].has_profile = 1;
    p.profile.n = 3;
    p.sensor.has_encoder = 1;
    p.sensor.rad_per_count = 1e-4;
    p.sensor.register_bits = 24;
    p.sensor.has_force = 1;
    p.sensor.noise_std = 0.01;
    p.seed = 7;
    CHECK(bl_loop_init(&L, &p, pt, pf) == 0, "bl_loop_init refused a valid loop");
    CHECK(bl_plant_only_init(&P, &p, pt, pf) == 0, "bl_plant_only_init refused a valid plant");
    for (k = 0; k < 600 && !bad; k++) {
        double t = (double)k * p.period;
        bl_loop_period(&L, rec);
        bl_plant_only_sense(&P, t);
        for (side = 0; side < 2; side++) {
            const bl_measurement *a = &L.meas[side][0], *b = &P.meas[side][0];
            if (a->enc_reg != b->enc_reg || a->force_v != b->force_v || a->q_true != b->q_true ||
                a->v_true != b->v_true || a->f_star != b->f_star) {
                CHECK(0,
                      "k %llu side %d: the plant alone read q %.17g force %.17g, the loop "
                      "q %.17g force %.17g",
                      (unsigned long long)k, side, b->q_true, b->force_v, a->q_true, a->force_v);
                bad = 1;
            }
            applied[side] = L.applied[side][0];
        }
        bl_plant_only_advance(&P, t, applied, -1);
    }
    /* one sub-step of T/1 is the whole-period step where nothing changes within it */
    bl_plant_only_reset(&P);
    bl_plant_only_sense(&P, 0.0);
    applied[0] = applied1[0] = 0.25;
    applied[1] = applied1[1] = -0.25;
    bl_plant_only_advance(&P, 0.0, applied, 1);
    bl_plant_only_sense(&P, p.period);
    rec[0] = P.meas[BL_MASTER][0].q_true;
    bl_plant_only_reset(&P);
    bl_plant_only_sense(&P, 0.0);
    bl_plant_only_advance(&P, 0.0, applied1, -1);
    bl_plant_only_sense(&P, p.period);
    CHECK(rec[0] == P.meas[BL_MASTER][0].q_true && rec[0] != p.plant[BL_MASTER].q0,
          "a sub-step took q to %.17g, the period step to %.17g", rec[0],
          P.meas[BL_MASTER][0].q_true);
    bl_plant_only_free(&P);
    bl_loop_free(&L);
}

/* 6. The channel model with a replayed delay table and no loss, in the coupled loop with the
 * passivity layer (TDPA) and jittered periods on: the age the record shows at every period is
 * the newest packet that has arrived, worked out here from the table by brute force; under
 * the sanitizers this also walks the arrival ring, the delay table and the energy line. */
static void test_channel_ages_are_the_newest_arrived_packet(void)
{
    static const int32_t delays[] = {3, 0, 0, 7, 1, 1, 2, 9, 0, 4};
    const int nd = (int)(sizeof delays / sizeof delays[0]);
    bl_params p;
    bl_loop L;
    double rec[BL_STRIDE(1)];
    uint64_t k, newest = 0;
    int side;
    params(&p, 8.4, 0.1, 0.0);
    p.substeps = 4;
    p.jitter_sub = 1;
    p.ctl.passivity = BL_PASSIVITY_TDPA;
    p.ctl.max_damping = 10.0;
    p.has_channel = 1;
    for (side = 0; side < 2; side++) {
        bl_channel_params *c = &p.channel[side];
        c->delay_type = BL_CHAN_DELAY_TRACE;
        c->d_min = 0;
        c->d_max = 9;
        c->max_age = 12;
        c->trace = delays;
        c->trace_len = nd;
        c->loss_type = side == BL_SLAVE ? BL_CHAN_LOSS_BERNOULLI : BL_CHAN_LOSS_NONE;
        c->loss_rate = 0.3;
    }
    CHECK(bl_loop_init(&L, &p, NULL, NULL) == 0, "bl_loop_init refused a valid channel");
    for (k = 0; k < 3000; k++) {
        uint64_t s, want;
        bl_loop_period(&L, rec);
        /* the newest s <= k with s + d[s] <= k (no loss forward), the primed 0 before any */
        for (s = k + 1; s-- > newest;)
            if (s + (uint64_t)delays[s % (uint64_t)nd] <= k) {
                newest = s;
                break;
            }
        want = k - newest;
        if (rec[BL_F_AGE_FORWARD] != (double)want) {
            CHECK(0, "k %llu: forward age %g, the table says %llu", (unsigned long long)k,
                  rec[BL_F_AGE_FORWARD], (unsigned long long)want);
            break;
        }
    }
    CHECK(rec[BL_F_AGE_BACKWARD] <= 13.0, "backward age %g past the line", rec[BL_F_AGE_BACKWARD]);
    bl_loop_free(&L);
}

int main(void)
{
    test_free_plant_is_the_closed_form();
    test_coupling_forces_are_equal_and_opposite();
    test_ring_keeps_order_and_counts_drops();
    test_mailbox_round_trip();
    test_plant_alone_reads_what_the_loop_read();
    test_channel_ages_are_the_newest_arrived_packet();
    printf("%s\n", failures ? "test_loop: FAILED" : "test_loop: 6 checks passed");
    return failures != 0;
}
