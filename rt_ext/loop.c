/* loop.c - one period of the loop (read -> update -> write -> record), and the drivers.
 *
 * bl_loop_period() is the only period body there is: the lock-step runner below calls it
 * back to back on a virtual clock (`bilateral simulate`, bit-identical every run), and the
 * real-time thread calls it at absolute deadlines.
 */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "bilateral_rt.h"
#include "link.h"
#include "sim.h"

/* ---- the simulated-plant driver --------------------------------------------------------- */

/* RT-safe.  Always inlined at the loop's direct call (see bl_loop_period). */
static inline __attribute__((always_inline)) int sim_read(bl_driver *d, bl_loop *L, double t)
{
    (void)d;
    bl_sim_sense(&L->sim, &L->p, t, L->meas);
    return 0;
}

/* Hold the applied command over the period and integrate the plant exactly.  RT-safe. */
static inline __attribute__((always_inline)) int sim_write(bl_driver *d, bl_loop *L, double t)
{
    (void)d;
    bl_sim_period(&L->sim, &L->p, t, (const double(*)[BL_MAX_JOINTS])L->applied);
    return 0;
}

/* RT-safe. */
static void sim_safe_stop(bl_driver *d, bl_loop *L)
{
    int side, j;
    (void)d;
    for (side = 0; side < 2; side++)
        for (j = 0; j < L->p.n_joints; j++)
            L->applied[side][j] = 0.0;
}

/* ---- lifecycle (not real-time: allocates) ---------------------------------------------- */

/* Copy the params, allocate the delay lines and the profile table, reset the state.
 * Returns 0, or -1 when out of memory or the params are out of range.  Not RT-safe. */
int bl_loop_init(bl_loop *L, const bl_params *p, const double *profile_t, const double *profile_f)
{
    size_t n = (size_t)p->n_joints, need;
    double *m;
    memset(L, 0, sizeof *L);
    if (p->n_joints < 1 || p->n_joints > BL_MAX_JOINTS || p->substeps < 1 ||
        p->substeps > BL_MAX_SUBSTEPS || p->ctl.d1 < 0 || p->ctl.d2 < 0 || p->profile.n < 0 ||
        p->jitter_sub < 0 ||
        (p->jitter_sub > 0 &&
         (p->jitter_sub >= p->substeps || p->substeps + p->jitter_sub > BL_MAX_SUBSTEPS)))
        return -1;
    int len[2] = {p->ctl.d1 + 1, p->ctl.d2 + 1}, side;
    if (p->has_channel) {
        for (side = 0; side < 2; side++) {
            const bl_channel_params *c = &p->channel[side];
            if (c->d_min < 0 || c->d_max < c->d_min || c->d_max > BL_MAX_DELAY ||
                c->max_age < c->d_max || c->max_age > BL_MAX_DELAY ||
                (c->delay_type == BL_CHAN_DELAY_TRACE &&
                 (c->trace_len < 1 || c->trace_len > BL_MAX_CHANNEL_TRACE || !c->trace)))
                return -1;
            /* the line holds every age up to max_age */
            len[side] = c->max_age + 1;
        }
    }
    L->p = *p;
    bl_params_derive(&L->p);
    if (p->has_channel) {
        size_t words = 0;
        uint64_t *u;
        for (side = 0; side < 2; side++)
            words += (size_t)p->channel[side].d_max + 1 +
                     (p->channel[side].delay_type == BL_CHAN_DELAY_TRACE
                          ? ((size_t)p->channel[side].trace_len + 1) / 2
                          : 0);
        u = (uint64_t *)calloc(words, sizeof(uint64_t));
        if (!u)
            return -1;
        L->chan_storage = u;
        for (side = 0; side < 2; side++) {
            bl_channel_params *c = &L->p.channel[side];
            L->chan[side].arrival = u;
            u += c->d_max + 1;
            if (c->delay_type == BL_CHAN_DELAY_TRACE) {
                for (int i = 0; i < c->trace_len; i++)
                    if (p->channel[side].trace[i] < c->d_min ||
                        p->channel[side].trace[i] > c->d_max) {
                        free(L->chan_storage);
                        L->chan_storage = NULL;
                        return -1;
                    }
                memcpy(u, p->channel[side].trace, (size_t)c->trace_len * sizeof(int32_t));
                c->trace = (const int32_t *)u;
                u += ((size_t)c->trace_len + 1) / 2;
            }
        }
    }
    need = 4 * n * (size_t)len[0] + 4 * n * (size_t)len[1] + 2 * (size_t)p->profile.n;
    m = (double *)calloc(need ? need : 1, sizeof(double));
    if (!m) {
        free(L->chan_storage);
        L->chan_storage = NULL;
        return -1;
    }
    L->storage = m;
    for (side = 0; side < 2; side++) {
        L->line[side].len = len[side];
        L->line[side].q = m;
        m += n * (size_t)len[side];
        L->line[side].v = m;
        m += n * (size_t)len[side];
        L->line[side].f = m;
        m += n * (size_t)len[side];
        L->line[side].e = m;
        m += n * (size_t)len[side];
    }
    if (p->profile.n > 0) {
        memcpy(m, profile_t, (size_t)p->profile.n * sizeof(double));
        memcpy(m + p->profile.n, profile_f, (size_t)p->profile.n * sizeof(double));
        L->p.profile.t = m;
        L->p.profile.f = m + p->profile.n;
    }
    L->drv.read = sim_read;
    L->drv.write = sim_write;
    L->drv.safe_stop = sim_safe_stop;
    L->drv.recover = NULL; /* the simulated plant has nothing to recover */
    if (L->p.reset_periods < 1)
        L->p.reset_periods = 1;
    bl_loop_reset(L);
    return 0;
}

/* Back to the initial state of a run (plant at q0, v0; empty channel; k = 0).  Not RT-safe
 * only in that it touches every state byte; it does not allocate. */
void bl_loop_reset(bl_loop *L)
{
    const bl_params *p = &L->p;
    int side;
    L->k = 0;
    L->t = 0.0;
    L->fault_latched = L->fault_active = L->fault_external = L->fault_write = 0;
    L->tracking_count = 0;
    L->reset_pending = L->zero_command = L->inject_nan = 0;
    L->engaging = 0;
    memset(L->offset, 0, sizeof L->offset);
    memset(L->offset_start, 0, sizeof L->offset_start);
    memset(L->offset_periods, 0, sizeof L->offset_periods);
    L->engage_count = 0;
    L->excite_cursor = 0;
    L->ident_centre = 0.0;
    L->state = BL_STATE_RUNNING;
    memset(L->ctl, 0, sizeof L->ctl);
    memset(L->applied, 0, sizeof L->applied);
    memset(L->command, 0, sizeof L->command);
    for (side = 0; side < 2; side++) {
        L->line[side].head = 0;
        if (p->has_channel)
            bl_channel_reset(&p->channel[side], &L->chan[side], p->seed, side);
        L->age[side] = side == BL_MASTER ? p->ctl.d1 : p->ctl.d2;
    }
    if (L->link)
        bl_link_reset(L->link);
    bl_sim_reset(&L->sim, p);
}

/* Not RT-safe. */
void bl_loop_free(bl_loop *L)
{
    free(L->storage);
    L->storage = NULL;
    free(L->chan_storage);
    L->chan_storage = NULL;
    bl_link_free(L->link);
    L->link = NULL;
}

/* ---- safety ----------------------------------------------------------------------------- */

/* |x| over a limit that is checked (> 0).  RT-safe. */
static int over(double x, double limit)
{
    return limit > 0.0 && (x > limit || x < -limit);
}

/* A reset request: pending for p.reset_periods periods (see bl_loop.reset_pending).
 * RT-safe. */
void bl_loop_request_reset(bl_loop *L)
{
    L->reset_pending = L->p.reset_periods;
}

/* Fault causes present in this period's measurements and commands (the record's controller
 * columns).  Tracking keeps its counter here, and only while the loop commands: `held` (zero
 * command since the last period) means no tracking is being attempted, so an error then is
 * no fault of the coupling and must not build one up.  RT-safe. */
static inline __attribute__((always_inline)) uint32_t
safety_sides(bl_loop *L, const double *rec, int held, int lo, int hi, int check_tracking)
{
    const bl_params *p = &L->p;
    const bl_limits *lim = &p->limits;
    const int n = p->n_joints;
    uint32_t a = 0;
    int side, j, tracking = 0;
    for (side = lo; side < hi; side++) {
        for (j = 0; j < n; j++) {
            const double *r = rec + BL_JCOL(side, j, n, 0);
            double q = r[BL_J_Q_MEAS], v = r[BL_J_V_EST], tau = r[BL_J_TAU];
            if (!isfinite(q) || !isfinite(v) || !isfinite(tau) || !isfinite(r[BL_J_F_MEAS]))
                a |= BL_FAULT_NONFINITE;
            if (over(q, lim->position))
                a |= BL_FAULT_POSITION;
            if (over(v, lim->velocity))
                a |= BL_FAULT_VELOCITY;
            if (over(tau, lim->command))
                a |= BL_FAULT_COMMAND;
        }
    }
    if (!check_tracking) {
        /* the slave's check: its own process makes it */
    } else if (held) {
        L->tracking_count = 0;
    } else if (lim->tracking > 0.0) {
        /* against what the slave has of the master: alpha q_m[k - age] */
        const bl_delay_line *l = &L->line[BL_MASTER];
        int slot = l->head - L->age[BL_MASTER];
        if (slot < 0)
            slot += l->len;
        for (j = 0; j < n; j++) {
            /* against the reference eq. 18 uses, engagement offset included */
            double e = p->ctl.alpha * l->q[slot * n + j] + L->offset[j] -
                       rec[BL_JCOL(BL_SLAVE, j, n, BL_J_Q_MEAS)];
            if (over(e, lim->tracking) || e != e)
                tracking = 1;
        }
        L->tracking_count = tracking ? L->tracking_count + 1 : 0;
        if (L->tracking_count >= lim->tracking_periods)
            a |= BL_FAULT_TRACKING;
    }
    return a;
}

uint32_t bl_safety_check(bl_loop *L, const double *rec, int held)
{
    return safety_sides(L, rec, held, 0, 2, 1);
}

/* With a link: lock-step checks both sides (it has every input the peer has, and so the
 * in-process fault word); real time only its own (the peer's causes come in its datagrams).
 * RT-safe. */
static uint32_t link_safety(bl_loop *L, const double *rec, int held)
{
    const bl_link *lk = L->link;
    if (lk->lockstep)
        return safety_sides(L, rec, held, 0, 2, 1);
    return safety_sides(L, rec, held, lk->side, lk->side + 1, lk->side == BL_SLAVE);
}

/* ---- the period ------------------------------------------------------------------------- */

/* read -> update -> safety -> write, and the sample record.  rec must hold BL_STRIDE(n)
 * doubles.  A latched fault (or stopping) puts zero on every axis in this very period.
 * RT-safe: fixed work, no allocation, no system call beyond what the driver does. */
__attribute__((flatten)) void bl_loop_period(bl_loop *L, double *rec)
{
    const bl_params *p = &L->p;
    const int n = p->n_joints;
    /* k T exactly unless the periods jitter (a running sum would round differently) */
    double t = p->jitter_sub > 0 ? L->t : (double)L->k * p->period;
    uint32_t active, drv = L->fault_write, chan = 0;
    int side, j, hold, lost = 0, held = L->fault_latched || L->zero_command;
    double q[2][BL_MAX_JOINTS], v[2][BL_MAX_JOINTS]; /* this period's measurements */
    bl_link *lk = L->link;
    /* the offset follows the sides while nothing is commanded, and at the start (with a
     * link: until the far side's first sample has come) */
    int capture = p->engage_periods > 0.0 && (held || L->k == 0 || (lk && !lk->have));

    rec[BL_F_K] = (double)L->k;
    rec[BL_F_T] = t;
    rec[BL_F_WAKE_LATENCY_NS] = 0.0;
    rec[BL_F_COMPUTE_NS] = 0.0;
    rec[BL_F_OVERRUNS] = 0.0;

    /* The sim driver is called directly so the compiler can inline it: an indirect call
     * costs little, but it hides the whole plant from the optimiser. */
    L->fault_write = 0;
    if (L->drv.read == sim_read)
        sim_read(&L->drv, L, t);
    else if (L->drv.read(&L->drv, L, t))
        drv |= BL_FAULT_DRIVER;
    if (L->inject_nan) {
        L->meas[BL_SLAVE][0].force_v = NAN;
        L->inject_nan = 0;
    }
    bl_controller_measure(p, L->ctl, L->line, (const bl_measurement(*)[BL_MAX_JOINTS])L->meas, q, v,
                          rec);
    if (lk) {
        /* one side here, the other's samples from the peer (link.c) */
        chan = bl_link_period(L, q, v, rec);
        if (!lk->have)
            held = 1; /* nothing of the far side yet: zero command, as if held */
    } else if (p->has_channel) {
        /* what each side has of the other's samples this period; an age past max_age is
         * the link gone silent: read the oldest sample the line holds, and fault */
        for (side = 0; side < 2; side++) {
            bl_channel_step(&p->channel[side], &L->chan[side], L->k);
            L->age[side] = L->chan[side].age;
            if (L->age[side] > p->channel[side].max_age) {
                L->age[side] = p->channel[side].max_age;
                chan = BL_FAULT_CHANNEL;
            }
        }
        lost = L->chan[BL_MASTER].lost | L->chan[BL_SLAVE].lost << 1;
        rec[BL_F_AGE_FORWARD] = (double)L->age[BL_MASTER];
        rec[BL_F_AGE_BACKWARD] = (double)L->age[BL_SLAVE];
    } else {
        /* before sample d the primed line stands in: sample 0, k periods old */
        rec[BL_F_AGE_FORWARD] = (double)(L->k < (uint64_t)p->ctl.d1 ? L->k : (uint64_t)p->ctl.d1);
        rec[BL_F_AGE_BACKWARD] = (double)(L->k < (uint64_t)p->ctl.d2 ? L->k : (uint64_t)p->ctl.d2);
    }
    if (!lk)
        rec[BL_F_LOST] = (double)lost;
    if (capture) {
        for (j = 0; j < n; j++)
            L->offset[j] = q[BL_SLAVE][j] - p->ctl.alpha * q[BL_MASTER][j];
    } else if (L->engaging) {
        /* the blend clock advances only if no joint is over the relative speed limit in
         * this period (see bl_loop.offset); over it, o holds */
        int fast = 0;
        for (j = 0; j < n; j++) {
            double dv = v[BL_SLAVE][j] - p->ctl.alpha * v[BL_MASTER][j];
            fast |= p->engage_step_max > 0.0 && fabs(dv) * p->period > p->engage_step_max;
        }
        if (!fast) {
            int left = 0;
            double i = (double)++L->engage_count;
            for (j = 0; j < n; j++) {
                double x = i / L->offset_periods[j];
                L->offset[j] = x >= 1.0 ? 0.0 : L->offset_start[j] * (1.0 - bl_engage_profile(x));
                left |= L->offset[j] != 0.0;
            }
            L->engaging = left;
        }
    }
    if (p->ctl.architecture == BL_ARCH_IDENTIFY) {
        double e = bl_profile_eval(&p->profile, &L->excite_cursor, t);
        if (L->k == 0)
            L->ident_centre = q[p->ctl.ident_side][p->ctl.ident_joint];
        bl_controller_identify(p, (const double(*)[BL_MAX_JOINTS])q, e, L->ident_centre, L->command,
                               rec);
    } else {
        bl_controller_output(p, L->ctl, L->line, L->age, (const double(*)[BL_MAX_JOINTS])q,
                             (const double(*)[BL_MAX_JOINTS])v,
                             (const double(*)[BL_MAX_JOINTS])L->applied, L->offset, L->command,
                             rec);
    }

    active = L->fault_external | drv | chan |
             (lk ? link_safety(L, rec, held) : bl_safety_check(L, rec, held));
    if (lk) {
        /* ours go to the peer with the next datagram; the peer's join ours */
        lk->own_causes = active;
        active |= lk->peer_causes & (lk->lockstep ? (uint32_t)BL_LINK_PEER_LOCKSTEP : ~0u);
    }
    if (L->reset_pending > 0) {
        if (!L->fault_latched || (active & ~(uint32_t)BL_FAULT_DRIVER)) {
            /* nothing to reset, or a cause the drives cannot remove is still there: refused */
            L->reset_pending = 0;
        } else {
            /* only the drives may still be in the way: let them recover, and clear once
             * they are back and every cause has gone */
            int busy = L->drv.recover ? L->drv.recover(&L->drv, L) : 0;
            if (!busy && active == 0) {
                L->fault_latched = 0;
                L->reset_pending = 0;
            } else {
                L->reset_pending--;
            }
        }
    }
    L->fault_latched |= active;
    L->fault_active = active;
    hold = L->fault_latched || L->zero_command || (lk && !lk->have);
    if (capture && !hold) {
        /* the coupling takes over from here: blend the offset out over engage_periods, or
         * longer where its peak rate would exceed BL_ENGAGE_RATE engage_step_max */
        int left = 0;
        for (j = 0; j < n; j++) {
            double o = isfinite(L->offset[j]) ? L->offset[j] : 0.0, m = p->engage_periods;
            double cap = BL_ENGAGE_RATE * p->engage_step_max;
            if (cap > 0.0 && BL_ENGAGE_PEAK * fabs(o) / cap > m)
                m = BL_ENGAGE_PEAK * fabs(o) / cap;
            L->offset[j] = L->offset_start[j] = o;
            L->offset_periods[j] = m;
            left |= o != 0.0;
        }
        L->engage_count = 0;
        L->engaging = left;
    } else if (hold) {
        L->engaging = 0;
    }
    L->state = L->fault_latched    ? BL_STATE_FAULT
               : L->zero_command   ? BL_STATE_STOPPING
               : (lk && !lk->have) ? BL_STATE_ARMED /* waiting for the far side */
               : L->engaging       ? BL_STATE_ENGAGING
                                   : BL_STATE_RUNNING;
    rec[BL_F_FAULT] = (double)L->fault_latched;
    rec[BL_F_STATE] = (double)L->state;

    for (side = 0; side < 2; side++) {
        for (j = 0; j < n; j++) {
            bl_ctl_joint *c = &L->ctl[side][j];
            const bl_measurement *m = &L->meas[side][j];
            double *r = rec + BL_JCOL(side, j, n, 0);
            if (hold) {
                /* safe state: zero now, and nothing queued for next-sample actuation */
                L->command[side][j] = 0.0;
                c->u_prev = 0.0;
                r[BL_J_COMMAND] = 0.0;
            }
            /* next_sample: what a drive in synchronous mode does, applying at the next SYNC
             * the command it received in this period.  Recorded as the drive takes it: in
             * whole uV and within int32 (the wire), which clamps at +-2147.48 V even with no
             * saturation configured; the drivers' rounding of it again changes nothing. */
            L->applied[side][j] = bl_wire_command(
                p->ctl.actuation == BL_ACT_NEXT_SAMPLE ? c->u_prev : L->command[side][j]);
            c->u_prev = L->command[side][j];
            if (lk && side != lk->side) {
                /* not our drive: nothing is applied to it here, and what we know of it is
                 * the sample we hold (link.c put it in q_meas, v_est, f_meas) */
                L->applied[side][j] = 0.0;
                r[BL_J_Q] = r[BL_J_Q_MEAS];
                r[BL_J_V] = r[BL_J_V_EST];
                r[BL_J_ENC_REG] = 0.0;
                r[BL_J_APPLIED] = 0.0;
                r[BL_J_F_EXT] = r[BL_J_F_MEAS];
                r[BL_J_F_STAR] = 0.0;
                continue;
            }
            r[BL_J_Q] = m->q_true;
            r[BL_J_V] = m->v_true;
            r[BL_J_ENC_REG] = (double)m->enc_reg;
            r[BL_J_APPLIED] = L->applied[side][j];
            r[BL_J_F_EXT] = m->f_ext;
            r[BL_J_F_STAR] = m->f_star;
        }
    }
    if (L->drv.write == sim_write)
        sim_write(&L->drv, L, t);
    else if (L->drv.write(&L->drv, L, t))
        L->fault_write = BL_FAULT_DRIVER;
    L->t = t + (L->drv.write == sim_write ? L->sim.dt : p->period);
    L->k++;
}

/* n periods back to back on the virtual clock, records into out[n * stride].  RT-safe
 * (called without the GIL). */
void bl_loop_run_lockstep(bl_loop *L, uint64_t n, double *out)
{
    const size_t stride = (size_t)BL_STRIDE(L->p.n_joints);
    uint64_t i;
    for (i = 0; i < n; i++)
        bl_loop_period(L, out + i * stride);
}
