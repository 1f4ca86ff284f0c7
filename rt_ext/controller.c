/* controller.c - the paper's eq. 18 step: PD-like + dissipation across a delayed channel.
 *
 *   tau_m[k] = -Kv (v_m[k] - v_s[k-d2]/a) - (Kd + Pe) v_m[k] - Kp (q_m[k] - q_s[k-d2]/a)
 *   tau_s[k] = -Kv (v_s[k] - a v_m[k-d1]) - (Kd + Pe) v_s[k] - Kp (q_s[k] - a q_m[k-d1])
 *
 * and the other architectures (controller.architecture; f_m, f_s the measured forces, f_meas):
 *   force-position: tau_m[k] = c2 a f_s[k-d2] - (Kd + Pe) v_m[k], tau_s[k] as eq. 18
 *   four-channel:   tau_m[k] = eq. 18 + c2 a f_s[k-d2] + c6 f_m[k]
 *                   tau_s[k] = eq. 18 + c3 f_m[k-d1] / a + c5 f_s[k]
 *
 * (a = position scaling alpha; the slave tracks a q_m, the master q_s / a.)  The torque is
 * the force *added* to each plant; docs/model-and-config.md ("Sign convention") says why that is
 * the stabilising reading of the paper's signs.
 *
 * Every function here is real-time safe: no allocation, no locks, no I/O, fixed work.
 * The passivity layer (controller.passivity) sits between the law and the saturation.
 */
#include <math.h>

#include "bilateral_rt.h"

/* One-pole smoother y <- a y + (1 - a) x.  The pole comes from the Python side (model.py),
 * placed so the -3 dB point sits exactly at the configured cutoff.  RT-safe. */
static inline double filter_update(double a, double y, double x)
{
    return a * y + (1.0 - a) * x;
}

/* Run the smoother over a buffer: the same arithmetic as the controller's, exposed so the
 * filter's frequency response can be measured on the real code.  RT-safe. */
void bl_filter_run(double a, const double *x, double *y, size_t n, double y0)
{
    size_t i;
    for (i = 0; i < n; i++) {
        y0 = filter_update(a, y0, x[i]);
        y[i] = y0;
    }
}

/* Position from the counter register, unwrapping across register overflow: the register
 * moves by less than half its range per period, so the signed difference is the motion.
 * RT-safe. */
static double measured_position(const bl_sensor_params *s, int side, bl_ctl_joint *c,
                                const bl_measurement *m)
{
    if (!s->has_encoder)
        return m->q_ideal;
    {
        int64_t full = (int64_t)1 << s->register_bits;
        int64_t half = full >> 1;
        uint64_t mask = (uint64_t)full - 1ULL;
        if (!c->started) {
            /* the count nearest the home position that matches the register */
            int64_t d = (int64_t)(((uint64_t)m->enc_reg - (uint64_t)s->home[side]) & mask);
            if (d >= half)
                d -= full;
            c->count = s->home[side] + d;
        } else {
            int64_t d = (int64_t)(((uint64_t)m->enc_reg - (uint64_t)c->reg_prev) & mask);
            if (d >= half)
                d -= full;
            c->count += d;
        }
        c->reg_prev = m->enc_reg;
        return (double)c->count * s->rad_per_count;
    }
}

static double velocity_estimate(const bl_params *p, bl_ctl_joint *c, const bl_measurement *m,
                                double q)
{
    double vd = c->started ? (q - c->q_prev) * p->inv_period : 0.0;
    switch (p->ctl.velocity) {
    case BL_VEL_EXACT:
        return m->v_true;
    case BL_VEL_FILTERED:
        c->v_filt = bl_flush(filter_update(p->ctl.filter_a, c->v_filt, vd), p->flush_tiny);
        return c->v_filt;
    default:
        return vd;
    }
}

static void line_push(bl_delay_line *l, int n, int j, int first, double q, double v, double f)
{
    if (first) {
        /* Prime the channel with the first sample, so the far side starts from where this
         * side really is rather than from zero. */
        int s;
        for (s = 0; s < l->len; s++) {
            l->q[s * n + j] = q;
            l->v[s * n + j] = v;
            l->f[s * n + j] = f;
            l->e[s * n + j] = 0.0; /* nothing has flowed yet (the passivity layer's) */
        }
        return;
    }
    l->q[l->head * n + j] = q;
    l->v[l->head * n + j] = v;
    l->f[l->head * n + j] = f;
}

static double saturate(double u, double u_max)
{
    if (u_max <= 0.0)
        return u;
    if (u > u_max)
        return u_max;
    if (u < -u_max)
        return -u_max;
    return u;
}

/* The measuring half of one controller update, for every joint of both sides: read the
 * measurements into q, v (positions and velocity estimates, the record's q_meas, v_est), and
 * send this sample over the channel.  Split from bl_controller_output so the loop can act on
 * this period's v (the engagement's gate, see bl_loop.offset) before eq. 18 uses the offset.
 * RT-safe. */
void bl_controller_measure(const bl_params *p, bl_ctl_joint ctl[2][BL_MAX_JOINTS],
                           bl_delay_line line[2], const bl_measurement meas[2][BL_MAX_JOINTS],
                           double q[2][BL_MAX_JOINTS], double v[2][BL_MAX_JOINTS], double *rec)
{
    const int n = p->n_joints;
    int side, j, first = !ctl[0][0].started;

    for (side = 0; side < 2; side++) {
        bl_delay_line *l = &line[side];
        if (!first && ++l->head == l->len) /* no integer division: it costs ~25 cycles */
            l->head = 0;
        for (j = 0; j < n; j++) {
            bl_ctl_joint *c = &ctl[side][j];
            const bl_measurement *m = &meas[side][j];
            double *r = rec + BL_JCOL(side, j, n, 0);
            q[side][j] = measured_position(&p->sensor, side, c, m);
            v[side][j] = velocity_estimate(p, c, m, q[side][j]);
            c->q_prev = q[side][j];
            c->started = 1;
            r[BL_J_Q_MEAS] = q[side][j];
            r[BL_J_V_EST] = v[side][j];
            r[BL_J_F_MEAS] = p->sensor.has_force ? m->force_v * p->sensor.sensitivity : m->force_v;
            /* the force goes over the channel as measured: the record's f_meas */
            line_push(l, n, j, first, q[side][j], v[side][j], r[BL_J_F_MEAS]);
        }
    }
}

/* The passivity layer (controller.passivity; Ryu and Hannaford's passivity observer and
 * controller in Artigas's two-port form for a delayed channel).
 *
 * Observer.  Over period k-1 the controller did work e = u[k-1] (q[k] - q[k-1]) on each
 * robot: exact for the command held over the period (the applied one: after saturation,
 * the safe state and next-sample actuation), here on the measured positions.  e < 0 is
 * energy the robot put into the network (e_in), e > 0 energy the network put into the robot
 * (e_out).  Each side sends its e_in with its samples; the other side compares it, as it
 * arrives (delayed, or held over losses: e_in only grows, so an old value is conservative),
 * with its own e_out:
 *     W_s = a^2 E_in,m(received) - E_out,s,     W_m = E_in,s(received) / a^2 - E_out,m
 * (a^2 because eq. 18 with position scaling a is energy-neutral in the weights (a^2, 1):
 * its coupling spring and Kv damper store and dissipate a^2 P_m + P_s).  Both W >= 0 makes
 * the controller and the channel together passive, whatever the delays: their sum bounds
 * the energy the network has produced by the delays' energy still in flight.
 *
 * Controller (passivity tdpa).  Where this period's predicted output tau v T exceeds what
 * W still allows, max(W, 0), a damping beta = (tau v T - max(W, 0)) / (v^2 T) > 0, at most
 * max_damping, is subtracted: tau - beta v.  The prediction uses the velocity estimate; with next-sample actuation the
 * command acts a period later, so the layer is a period late there.  RT-safe. */
static void passivity(const bl_params *p, bl_ctl_joint ctl[2][BL_MAX_JOINTS], bl_delay_line line[2],
                      const int age[2], const double q[2][BL_MAX_JOINTS],
                      const double applied[2][BL_MAX_JOINTS], int j, double W[2])
{
    const int n = p->n_joints;
    const double a2 = p->ctl.alpha * p->ctl.alpha;
    int side;
    for (side = 0; side < 2; side++) {
        bl_ctl_joint *c = &ctl[side][j];
        if (c->observing) {
            double e = applied[side][j] * (q[side][j] - c->pq);
            if (e > 0.0)
                c->e_out += e;
            else
                c->e_in -= e;
        }
        c->observing = 1;
        c->pq = q[side][j];
        line[side].e[line[side].head * n + j] = c->e_in;
    }
    for (side = 0; side < 2; side++) {
        const bl_delay_line *far = &line[1 - side];
        int slot = far->head - age[1 - side];
        if (slot < 0)
            slot += far->len;
        double scale = side == BL_SLAVE ? a2 : 1.0 / a2;
        W[side] = scale * far->e[slot * n + j] - ctl[side][j].e_out;
    }
}

/* The passivity controller's damping for a command tau at velocity v with observed energy
 * W (see passivity()): 0 when the predicted output fits.  RT-safe. */
static double passivity_damping(const bl_params *p, double tau, double v, double W)
{
    double out = tau * v * p->period;
    double vv = v * v * p->period;
    double room = W > 0.0 ? W : 0.0; /* what the network may still put out */
    double beta;
    /* nothing to do where the output fits, or where the robot gives energy back (out <= 0):
     * so beta > 0, never a negative damping that would zero a command absorbing energy */
    if (out <= room || !(vv > 0.0))
        return 0.0;
    beta = (out - room) / vv;
    return beta < p->ctl.max_damping ? beta : p->ctl.max_damping;
}

/* The output half: eq. 18 against the delayed far side, shifted by the engagement offset
 * (see bl_loop.offset), the passivity layer, then saturation.  age[side] is how many periods
 * old that side's sample is when the other side uses it (d1, d2 with constant delays; the
 * channel's ages otherwise, each < the line's len).  applied: what each drive applied over
 * the period just ended (the observer's).  Writes the commands and the record's tau,
 * command, energy and damping columns.  RT-safe. */
void bl_controller_output(const bl_params *p, bl_ctl_joint ctl[2][BL_MAX_JOINTS],
                          bl_delay_line line[2], const int age[2], const double q[2][BL_MAX_JOINTS],
                          const double v[2][BL_MAX_JOINTS], const double applied[2][BL_MAX_JOINTS],
                          const double *offset, double command[2][BL_MAX_JOINTS], double *rec)
{
    const bl_controller_params *g = &p->ctl;
    const int n = p->n_joints;
    int j;

    for (j = 0; j < n; j++) {
        /* slot of the sample sent age periods ago: head - age, wrapped (age < len) */
        int sm = line[BL_MASTER].head - age[BL_MASTER];
        int ss = line[BL_SLAVE].head - age[BL_SLAVE];
        if (sm < 0)
            sm += line[BL_MASTER].len;
        if (ss < 0)
            ss += line[BL_SLAVE].len;
        double qm_d = line[BL_MASTER].q[sm * n + j], vm_d = line[BL_MASTER].v[sm * n + j];
        double qs_d = line[BL_SLAVE].q[ss * n + j], vs_d = line[BL_SLAVE].v[ss * n + j];
        double qm = q[BL_MASTER][j], vm = v[BL_MASTER][j];
        double qs = q[BL_SLAVE][j], vs = v[BL_SLAVE][j];
        double o = offset[j]; /* 0 once engaged: then x - o == x, bit for bit */
        double tau_m, tau_s = -g->kv * (vs - g->alpha * vm_d) - (g->kd + g->pe) * vs -
                              g->kp * (qs - g->alpha * qm_d - o);
        if (g->architecture == BL_ARCH_FORCE_POSITION) {
            /* the master feels the slave's measured force, power-scaled by alpha */
            double fs_d = line[BL_SLAVE].f[ss * n + j];
            tau_m = g->c2 * g->alpha * fs_d - (g->kd + g->pe) * vm;
        } else {
            tau_m = -g->kv * (vm - vs_d * p->inv_alpha) - (g->kd + g->pe) * vm -
                    g->kp * (qm - (qs_d - o) * p->inv_alpha);
            if (g->architecture == BL_ARCH_FOUR_CHANNEL) {
                /* Lawrence's force channels: the far side's measured force over the channel,
                 * and each side's own (this sample's, the newest slot) as local feedback */
                double fs_d = line[BL_SLAVE].f[ss * n + j];
                double fm_d = line[BL_MASTER].f[sm * n + j];
                double fm = line[BL_MASTER].f[line[BL_MASTER].head * n + j];
                double fs = line[BL_SLAVE].f[line[BL_SLAVE].head * n + j];
                tau_m = tau_m + g->c2 * g->alpha * fs_d + g->c6 * fm;
                tau_s = tau_s + g->c3 * fm_d * p->inv_alpha + g->c5 * fs;
            }
        }
        {
            double W[2] = {0.0, 0.0}, beta[2] = {0.0, 0.0};
            if (g->passivity) {
                passivity(p, ctl, line, age, q, applied, j, W);
                if (g->passivity == BL_PASSIVITY_TDPA) {
                    beta[BL_MASTER] = passivity_damping(p, tau_m, vm, W[BL_MASTER]);
                    beta[BL_SLAVE] = passivity_damping(p, tau_s, vs, W[BL_SLAVE]);
                    tau_m -= beta[BL_MASTER] * vm;
                    tau_s -= beta[BL_SLAVE] * vs;
                }
            }
            rec[BL_JCOL(BL_MASTER, j, n, BL_J_ENERGY)] = W[BL_MASTER];
            rec[BL_JCOL(BL_SLAVE, j, n, BL_J_ENERGY)] = W[BL_SLAVE];
            rec[BL_JCOL(BL_MASTER, j, n, BL_J_DAMPING)] = beta[BL_MASTER];
            rec[BL_JCOL(BL_SLAVE, j, n, BL_J_DAMPING)] = beta[BL_SLAVE];
        }
        command[BL_MASTER][j] = saturate(tau_m, g->u_max);
        command[BL_SLAVE][j] = saturate(tau_s, g->u_max);
        rec[BL_JCOL(BL_MASTER, j, n, BL_J_TAU)] = tau_m;
        rec[BL_JCOL(BL_SLAVE, j, n, BL_J_TAU)] = tau_s;
        rec[BL_JCOL(BL_MASTER, j, n, BL_J_COMMAND)] = command[BL_MASTER][j];
        rec[BL_JCOL(BL_SLAVE, j, n, BL_J_COMMAND)] = command[BL_SLAVE][j];
    }
}

/* Architecture identify: the excitation e plus the centring loop -kc (q - centre) on the
 * driven joint, saturated; zero on every other.  The centring loop acts on the measured
 * position, so what the fit needs (the applied voltage and the measured position) is all in
 * the record whatever it does.  RT-safe. */
void bl_controller_identify(const bl_params *p, const double q[2][BL_MAX_JOINTS], double excite,
                            double centre, double command[2][BL_MAX_JOINTS], double *rec)
{
    const bl_controller_params *g = &p->ctl;
    const int n = p->n_joints;
    int side, j;
    for (side = 0; side < 2; side++) {
        for (j = 0; j < n; j++) {
            double tau = 0.0;
            if (side == g->ident_side && j == g->ident_joint)
                tau = excite - g->ident_kc * (q[side][j] - centre);
            command[side][j] = saturate(tau, g->u_max);
            rec[BL_JCOL(side, j, n, BL_J_TAU)] = tau;
            rec[BL_JCOL(side, j, n, BL_J_COMMAND)] = command[side][j];
            rec[BL_JCOL(side, j, n, BL_J_ENERGY)] = 0.0;
            rec[BL_JCOL(side, j, n, BL_J_DAMPING)] = 0.0;
        }
    }
}
