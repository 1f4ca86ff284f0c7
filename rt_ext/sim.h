/* sim.h - the simulated plant as a driver sees it: sense at the sample instant, then hold the
 * outputs over the period and integrate exactly.
 *
 * Inline, always: the loop's period calls these directly (loop.c, the sim driver) so the
 * compiler sees the whole plant there, and the drive emulator's plant (plant_only.c) runs the
 * very same code when it advances by whole periods (lock-step), which is what keeps a run over
 * the bus bit-identical with the in-process one.  RT-safe, both.
 */
#ifndef BILATERAL_SIM_H
#define BILATERAL_SIM_H

#include "bilateral_rt.h"

/* The readings at time t into meas (per side, then joint).  RT-safe. */
static inline __attribute__((always_inline)) void
bl_sim_sense(bl_sim *s, const bl_params *p, double t, bl_measurement meas[2][BL_MAX_JOINTS])
{
    int side, j;
    s->f_star_now = bl_profile_eval(&p->profile, &s->profile_cursor, t);
    for (side = 0; side < 2; side++) {
        const bl_plant_params *pp = &p->plant[side];
        int rel = pp->has_release && t >= pp->release_t;
        double fs = (pp->has_profile && !rel) ? s->f_star_now : 0.0;
        s->released[side] = rel;
        for (j = 0; j < p->n_joints; j++)
            bl_plant_sense(p, side, &s->joint[side][j], fs, rel, &meas[side][j]);
    }
}

/* A jittered period (p->jitter_sub > 0): substeps + j sub-steps of h, j drawn uniform in
 * [-jitter_sub, jitter_sub] (Lemire's multiply-shift, as the channel's delays), the force
 * table read at each sub-step's midpoint.  Sets s->dt.  RT-safe: at most BL_MAX_SUBSTEPS
 * sub-steps (the config keeps substeps + jitter_sub within it). */
static inline void bl_sim_jittered(bl_sim *s, const bl_params *p, double t,
                                   const double applied[2][BL_MAX_JOINTS])
{
    const double h = p->period / (double)p->substeps;
    uint64_t span = 2u * (uint64_t)p->jitter_sub + 1u;
    int n = p->substeps - p->jitter_sub + (int)(((bl_rng_next(&s->jitter_rng) >> 32) * span) >> 32);
    int side, j, k;
    for (k = 0; k < n; k++)
        s->fsub[k] = bl_profile_eval(&p->profile, &s->profile_cursor, t + ((double)k + 0.5) * h);
    for (side = 0; side < 2; side++)
        for (j = 0; j < p->n_joints; j++)
            for (k = 0; k < n; k++)
                bl_plant_advance_sub(p, side, &s->joint[side][j], s->released[side], s->fsub[k],
                                     applied[side][j]);
    s->dt = (double)n * h;
}

/* Hold `applied` over the period from t (sensed last) and integrate the plant exactly.
 * RT-safe. */
static inline __attribute__((always_inline)) void
bl_sim_period(bl_sim *s, const bl_params *p, double t, const double applied[2][BL_MAX_JOINTS])
{
    int side, j, k;
    int constant;
    if (p->jitter_sub > 0) {
        bl_sim_jittered(s, p, t, applied);
        return;
    }
    s->dt = p->period;
    /* F* = v0 on [t, until): remembered, since it usually holds for thousands of periods */
    if (!(s->f_star_now == s->const_value && t >= s->const_from && t < s->const_until)) {
        s->const_value = s->f_star_now;
        s->const_from = t;
        s->const_until =
            bl_profile_constant_until(&p->profile, s->profile_cursor, t, s->f_star_now);
    }
    constant = t + p->period <= s->const_until;
    if (constant) {
        s->fsub[0] = s->f_star_now;
    } else {
        double h = p->period / (double)p->substeps;
        for (k = 0; k < p->substeps; k++)
            s->fsub[k] =
                bl_profile_eval(&p->profile, &s->profile_cursor, t + ((double)k + 0.5) * h);
    }
    for (side = 0; side < 2; side++)
        for (j = 0; j < p->n_joints; j++)
            bl_plant_advance(p, side, &s->joint[side][j], s->released[side], constant, s->fsub,
                             applied[side][j]);
}

#endif
