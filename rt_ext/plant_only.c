/* plant_only.c - the plant alone, for the drive emulators (bl_plant_only, _rt.Plant).
 *
 * The emulated drives sense it at each SYNC and advance it between SYNCs with their outputs.
 * A period is the loop's own sim-driver step (sim.h), so a lock-step run against the emulated
 * drives integrates exactly what `bilateral simulate` integrates; the sub-step advance is for
 * an emulator on the wall clock.  RT-safety is stated per function.
 */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "bilateral_rt.h"
#include "sim.h"

/* Not RT-safe: allocates the profile copy. */
int bl_plant_only_init(bl_plant_only *P, const bl_params *p, const double *profile_t,
                       const double *profile_f)
{
    memset(P, 0, sizeof *P);
    if (p->n_joints < 1 || p->n_joints > BL_MAX_JOINTS || p->substeps < 1 ||
        p->substeps > BL_MAX_SUBSTEPS || p->profile.n < 0)
        return -1;
    P->p = *p;
    P->p.jitter_sub = 0; /* a drive's plant runs on its own clock (the config keeps jitter to
                          * driver sim) */
    bl_params_derive(&P->p);
    P->p.profile.t = P->p.profile.f = NULL;
    if (p->profile.n > 0) {
        double *m = (double *)calloc(2 * (size_t)p->profile.n, sizeof(double));
        if (!m)
            return -1;
        memcpy(m, profile_t, (size_t)p->profile.n * sizeof(double));
        memcpy(m + p->profile.n, profile_f, (size_t)p->profile.n * sizeof(double));
        P->storage = m;
        P->p.profile.t = m;
        P->p.profile.f = m + p->profile.n;
    }
    bl_plant_only_reset(P);
    return 0;
}

/* RT-safe. */
void bl_plant_only_reset(bl_plant_only *P)
{
    bl_sim_reset(&P->sim, &P->p);
    memset(P->applied, 0, sizeof P->applied);
}

/* Not RT-safe. */
void bl_plant_only_free(bl_plant_only *P)
{
    free(P->storage);
    P->storage = NULL;
}

/* RT-safe. */
void bl_plant_only_sense(bl_plant_only *P, double t)
{
    bl_sim_sense(&P->sim, &P->p, t, P->meas);
}

/* RT-safe: no allocation; work proportional to n_sub. */
void bl_plant_only_advance(bl_plant_only *P, double t, const double *applied, int n_sub)
{
    const bl_params *p = &P->p;
    bl_sim *s = &P->sim;
    int side, j, k;
    for (side = 0; side < 2; side++)
        for (j = 0; j < p->n_joints; j++)
            P->applied[side][j] = applied[side * p->n_joints + j];
    if (n_sub < 0) {
        bl_sim_period(s, p, t, (const double(*)[BL_MAX_JOINTS])P->applied);
        return;
    }
    {
        double h = p->period / (double)p->substeps;
        for (k = 0; k < n_sub; k++) {
            double ts = t + (double)k * h;
            s->fsub[0] = bl_profile_eval(&p->profile, &s->profile_cursor, ts + 0.5 * h);
            for (side = 0; side < 2; side++)
                for (j = 0; j < p->n_joints; j++)
                    bl_plant_advance_sub(p, side, &s->joint[side][j], s->released[side], s->fsub[0],
                                         P->applied[side][j]);
        }
    }
}
