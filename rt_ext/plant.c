/* plant.c - the simulated rig: exact-ZOH motor, operator hand, one-sided wall, sensor chain.
 *
 * Every function here is real-time safe: no allocation, no locks, no system calls, bounded
 * time (the sub-step count is bounded by BL_MAX_SUBSTEPS).  The ZOH matrices are computed
 * by the non-real-time side with scipy's matrix exponential and handed in with the params.
 * The sim driver's per-period steps over these are in sim.h.
 */
#include <math.h>

#include "bilateral_rt.h"

/* ---- noise ------------------------------------------------------------------------------
 * splitmix64: tiny, passes BigCrush, and trivially reproducible in Python with 64-bit masks,
 * which is what lets the twin reproduce the noise bit for bit.  RT-safe. */
static uint64_t splitmix64_mix(uint64_t z)
{
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
}

void bl_rng_seed(bl_rng *r, uint64_t seed, uint64_t stream)
{
    /* Streams are separated by hashing, so joint i's noise does not shift when joint j's
     * sensor is switched off. */
    r->state = splitmix64_mix(seed ^ splitmix64_mix(stream + 1));
}

uint64_t bl_rng_next(bl_rng *r)
{
    r->state += 0x9E3779B97F4A7C15ULL;
    return splitmix64_mix(r->state);
}

double bl_zig_x[BL_ZIG_LAYERS + 1], bl_zig_f[BL_ZIG_LAYERS + 1];

/* Not RT-safe (libm, once): run when the code is loaded, before any loop can exist. */
__attribute__((constructor)) static void zig_init(void)
{
    int i;
    bl_zig_x[0] = BL_ZIG_V / exp(-0.5 * BL_ZIG_R * BL_ZIG_R);
    bl_zig_x[1] = BL_ZIG_R;
    for (i = 2; i < BL_ZIG_LAYERS; i++)
        bl_zig_x[i] = sqrt(
            -2.0 * log(BL_ZIG_V / bl_zig_x[i - 1] + exp(-0.5 * bl_zig_x[i - 1] * bl_zig_x[i - 1])));
    bl_zig_x[BL_ZIG_LAYERS] = 0.0;
    for (i = 0; i <= BL_ZIG_LAYERS; i++)
        bl_zig_f[i] = exp(-0.5 * bl_zig_x[i] * bl_zig_x[i]);
}

static inline double unit_open(bl_rng *r) /* (0, 1]: its log is finite */
{
    return (double)((bl_rng_next(r) >> 11) + 1) * 0x1.0p-53;
}

/* A standard normal.  One 64-bit draw gives the layer (bits 0-7), the sign (bit 8) and the
 * abscissa (bits 11-63); 98.8% of draws end at the first comparison, with no libm call, where
 * Box-Muller took a log, a sqrt, a sin and a cos for every two.  The rare rest: the tail
 * beyond R (Marsaglia's exponential method) or the wedge under the curve.  RT-safe: at most
 * BL_ZIG_MAX_TRIES draws, then 0 (at odds far below 1e-100). */
double bl_rng_gauss(bl_rng *r)
{
    int tries;
    for (tries = 0; tries < BL_ZIG_MAX_TRIES; tries++) {
        uint64_t b = bl_rng_next(r);
        int i = (int)(b & 0xFFu);
        double sign = (b & 0x100u) ? -1.0 : 1.0;
        double x = (double)(b >> 11) * 0x1.0p-53 * bl_zig_x[i];
        if (x < bl_zig_x[i + 1])
            return sign * x;
        if (i == 0) {
            /* the tail is drawn until accepted (a rejection here must not pick a new
             * layer, which would thin the tail), within the same bound */
            double a, c;
            do {
                a = -log(unit_open(r)) * (1.0 / BL_ZIG_R);
                c = -log(unit_open(r));
            } while (c + c < a * a && ++tries < BL_ZIG_MAX_TRIES);
            return sign * (BL_ZIG_R + a);
        }
        if (bl_zig_f[i] +
                (double)(bl_rng_next(r) >> 11) * 0x1.0p-53 * (bl_zig_f[i + 1] - bl_zig_f[i]) <
            exp(-0.5 * x * x))
            return sign * x;
    }
    return 0.0;
}

/* ---- exogenous force profile ------------------------------------------------------------ */

/* Value of the piecewise-linear table at t.  The cursor only moves forward, so a run costs
 * O(1) per call; callers must ask for non-decreasing t.  RT-safe. */
double bl_profile_eval(const bl_profile *pr, int *cursor, double t)
{
    int c = *cursor;
    if (pr->n == 0)
        return 0.0;
    if (t < pr->t[0])
        return pr->f[0];
    while (c + 1 < pr->n && pr->t[c + 1] <= t)
        c++;
    *cursor = c;
    if (c == pr->n - 1)
        return pr->f[c];
    return pr->f[c] + (pr->f[c + 1] - pr->f[c]) * ((t - pr->t[c]) / (pr->t[c + 1] - pr->t[c]));
}

/* The end of the stretch [t0, until) over which the profile keeps the value v0 (its value
 * at t0).  Over a period inside it, one exact step replaces the sub-steps.  RT-safe. */
double bl_profile_constant_until(const bl_profile *pr, int cursor, double t0, double v0)
{
    int j = (pr->n > 0 && t0 < pr->t[0]) ? 0 : cursor + 1;
    for (; j < pr->n; j++)
        if (pr->f[j] != v0)
            return j > 0 ? pr->t[j - 1] : pr->t[0]; /* the value leaves v0 at breakpoint j-1 */
    return INFINITY;
}

/* ---- the wire's resolution ---------------------------------------------------------------
 * What crosses the CAN bus is integers (protocol.py): the command in uV (int32), the force
 * sensor in mV (int16, saturating like the drive's ADC).  The simulated drive rounds the same
 * way, so a run over the bus and a run in-process see the same numbers.  nearbyint rounds half
 * to even, as Python's round() does.  RT-safe. */
/* Round half to even without a libm call (nearbyint is one without SSE4.1): adding and
 * subtracting 2^52 leaves exactly the nearest-even integer in round-to-nearest mode, and
 * -ffp-contract=off -fno-fast-math keep the compiler from folding it away. */
static inline double round_half_even(double x)
{
    const double two52 = 4503599627370496.0;
    if (!(x < two52 && x > -two52))
        return x; /* already an integer (or NaN/Inf) */
    return x >= 0.0 ? (x + two52) - two52 : (x - two52) + two52;
}

static double wire_round(double x, double scale, double limit)
{
    double n = round_half_even(x * scale);
    if (n > limit)
        n = limit;
    else if (n < -limit)
        n = -limit;
    return n / scale;
}

double bl_wire_command(double u)
{
    return wire_round(u, BL_WIRE_COMMAND_STEPS_PER_V, BL_WIRE_COMMAND_MAX_STEPS);
}

double bl_wire_force(double volts)
{
    return wire_round(volts, BL_WIRE_FORCE_STEPS_PER_N, BL_WIRE_FORCE_MAX_STEPS);
}

/* ---- plant ------------------------------------------------------------------------------ */

static inline int in_contact(const bl_plant_params *pp, double q)
{
    return pp->has_wall && q > pp->wall_q;
}

/* f_ext = f* - K_h q - B_h q' + wall force, the force the world applies to the joint.
 * RT-safe. */
double bl_plant_external_force(const bl_plant_params *pp, const bl_plant_joint *j, double f_star,
                               int released)
{
    double fw = 0.0;
    double gk = released ? 0.0 : pp->ground_k, gb = released ? 0.0 : pp->ground_b;
    if (in_contact(pp, j->q))
        fw = -pp->wall_k * (j->q - pp->wall_q) - pp->wall_b * j->v;
    return f_star - gk * j->q - gb * j->v + fw;
}

/* What the drive reports at the sample instant: encoder register, force sensor voltage, and
 * (sim only) the truth.  RT-safe. */
__attribute__((hot)) void bl_plant_sense(const bl_params *p, int side, bl_plant_joint *j,
                                         double f_star, int released, bl_measurement *m)
{
    const bl_plant_params *pp = &p->plant[side];
    const bl_sensor_params *s = &p->sensor;
    double f_ext = bl_plant_external_force(pp, j, f_star, released);

    m->q_true = j->q;
    m->v_true = j->v;
    m->f_ext = f_ext;
    m->f_star = f_star;
    m->q_ideal = j->q;
    m->enc_reg = 0;
    if (s->has_encoder) {
        /* An incremental encoder counts edges: floor, not round.  The register keeps the
         * count modulo 2^bits; fmod is exact, so this stays defined however far a diverging
         * simulation runs (a cast of a huge double to an integer would not be). */
        double c = floor(j->q * p->counts_per_rad);
        if (c > -4.0e18 && c < 4.0e18) {
            uint64_t mask = ((uint64_t)1 << s->register_bits) - 1u;
            m->enc_reg = (uint32_t)((uint64_t)(int64_t)c & mask);
        } else {
            double full = (double)((uint64_t)1 << s->register_bits);
            double r = fmod(c, full); /* same value as the mask, for any double */
            if (r < 0.0)
                r += full;
            m->enc_reg = isfinite(r) ? (uint32_t)r : 0u;
        }
    }
    if (s->has_force) {
        /* the sensor reads the handle force in N; the paper's 4.054 V/N is how many volts of
         * motor command one newton at the handle is worth */
        double v = f_ext * p->inv_sensitivity;
        if (s->noise_std > 0.0)
            v = v + s->noise_std * bl_rng_gauss(&j->rng);
        m->force_v = bl_wire_force(v);
    } else {
        m->force_v = f_ext;
    }
}

static inline void zoh_apply(const bl_zoh *z, double *q, double *v, double u, int flush)
{
    double qn = z->phi[0] * *q + z->phi[1] * *v + z->gam[0] * u;
    double vn = z->phi[2] * *q + z->phi[3] * *v + z->gam[1] * u;
    *q = bl_flush(qn, flush);
    *v = bl_flush(vn, flush);
}

/* The wall enters as an affine input: -K_e (q - q_w) = -K_e q + K_e q_w, the -K_e q part
 * being inside the contact-mode matrices. */
static inline double total_input(const bl_plant_params *pp, int mode, double u, double f)
{
    return mode == BL_MODE_CONTACT ? u + f + pp->wall_k * pp->wall_q : u + f;
}

/* Advance one joint by one period T with command u held (ZOH).  When force_constant, the
 * exogenous force is fsub[0] for the whole period; otherwise fsub[s] is its value at the
 * midpoint of sub-step s.
 *
 * Exact for a piecewise-constant input: when nothing changes within the period (the force
 * stays constant and the wall contact state is the same at both ends) one whole-period
 * step is taken; otherwise the period is sub-stepped and the contact state re-read at each
 * sub-step start.  RT-safe: at most BL_MAX_SUBSTEPS iterations. */
/* One sub-step h = T/substeps with command u and exogenous force f.  RT-safe. */
void bl_plant_advance_sub(const bl_params *p, int side, bl_plant_joint *j, int released, double f,
                          double u)
{
    const bl_plant_params *pp = &p->plant[side];
    const bl_zoh *sub = released ? pp->sub_rel : pp->sub;
    int mode = in_contact(pp, j->q);
    double fe = (pp->has_profile && !released) ? f : 0.0;
    u = bl_wire_command(u);
    zoh_apply(&sub[mode], &j->q, &j->v, total_input(pp, mode, u, fe), p->flush_tiny);
}

void bl_plant_advance(const bl_params *p, int side, bl_plant_joint *j, int released,
                      int force_constant, const double *fsub, double u)
{
    const bl_plant_params *pp = &p->plant[side];
    const bl_zoh *step = released ? pp->step_rel : pp->step;
    /* the drive receives the command as an integer number of uV (idempotent if it already is) */
    u = bl_wire_command(u);
    const bl_zoh *sub = released ? pp->sub_rel : pp->sub;
    int has_profile = pp->has_profile && !released;
    double f0 = has_profile ? fsub[0] : 0.0;
    int s;

    if (force_constant || !has_profile) {
        double q = j->q, v = j->v;
        int mode = in_contact(pp, q);
        zoh_apply(&step[mode], &q, &v, total_input(pp, mode, u, f0), p->flush_tiny);
        if (in_contact(pp, q) == mode) {
            j->q = q;
            j->v = v;
            return;
        }
    }
    for (s = 0; s < p->substeps; s++) {
        int mode = in_contact(pp, j->q);
        double f = has_profile ? (force_constant ? f0 : fsub[s]) : 0.0;
        zoh_apply(&sub[mode], &j->q, &j->v, total_input(pp, mode, u, f), p->flush_tiny);
    }
}

/* ---- the simulated plant's state (bl_sim) ----------------------------------------------- */

/* Joints at q0, v0, each joint's noise stream seeded, the force table read from its start.
 * f_star_now and released are recomputed by every sense; they are cleared so that a
 * reset state is the same whatever ran before.  RT-safe. */
void bl_sim_reset(bl_sim *s, const bl_params *p)
{
    int side, j;
    s->profile_cursor = 0;
    s->f_star_now = 0.0;
    s->const_value = NAN;
    s->const_from = s->const_until = 0.0;
    for (side = 0; side < 2; side++) {
        s->released[side] = 0;
        for (j = 0; j < p->n_joints; j++) {
            s->joint[side][j].q = bl_flush(p->plant[side].q0, p->flush_tiny);
            s->joint[side][j].v = bl_flush(p->plant[side].v0, p->flush_tiny);
            bl_rng_seed(&s->joint[side][j].rng, p->seed, (uint64_t)(side * BL_MAX_JOINTS + j));
        }
    }
    bl_rng_seed(&s->jitter_rng, p->seed, (uint64_t)BL_STREAM_JITTER);
    s->dt = p->period;
}

/* The twin (reference.py) derives the same values the same way.  RT-safe. */
void bl_params_derive(bl_params *p)
{
    p->inv_period = 1.0 / p->period;
    p->inv_alpha = 1.0 / p->ctl.alpha;
    p->counts_per_rad = p->sensor.has_encoder ? 1.0 / p->sensor.rad_per_count : 0.0;
    p->inv_sensitivity = 1.0 / p->sensor.sensitivity;
}
