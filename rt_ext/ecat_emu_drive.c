/* ecat_emu_drive.c - the drives of an emulated EtherCAT segment and the plant behind them:
 * the C twin of hil/cia402.py (Drive402) and hil/plant_drive.py (DrivenPlant), operation for
 * operation, so a lock-step run over EtherCAT integrates what one over CAN and `bilateral
 * simulate` integrate.  The drive model proper is can_emu_drive.c's and the state machine
 * cia402.c's, the ones the CAN emulator's C path (can_emu.c) uses.
 * [rt], RT-safe, all of it (the plant's wall-clock catch-up is proportional to the time that
 * passed, as DrivenPlant's).
 */
#include <math.h>
#include <string.h>

#include "cia402.h"
#include "ecat_emu.h"
#include "ecat_pdo.h"

#define WALL_CHUNK 10000000 /* sub-steps per C call when the wall clock has run far ahead */

static void update_output(bl_ecat_emu *E, int i, int64_t now_ns, int between);

/* ---- the plant's clock (DrivenPlant) ---------------------------------------------------- */

static void advance_wall(bl_ecat_emu *E, int64_t now_ns)
{
    /* the remainder is carried, not dropped, so the plant's clock cannot drift from the wall's */
    int64_t n = (int64_t)nearbyint(((double)now_ns - E->wall_ref) / E->h_ns);
    while (n > 0) {
        int step = n > WALL_CHUNK ? WALL_CHUNK : (int)n;
        bl_plant_only_advance(&E->plant, (double)E->sub * E->h_ns * 1e-9, E->applied, step);
        E->sub += step;
        E->wall_ref += (double)step * E->h_ns;
        n -= step;
    }
}

/* Drive i changed its output to u between cycles: on the wall clock the plant first runs up
 * to now with the old one; in lock-step the change acts from the next cycle. */
static void output_changed(bl_ecat_emu *E, int i, double u, int64_t now_ns)
{
    if (!E->lockstep && E->k) {
        advance_wall(E, now_ns);
        E->applied[i] = u;
    }
}

void bl_emu_session(bl_ecat_emu *E, int power_on)
{
    int i;
    bl_plant_only_reset(&E->plant);
    E->k = 0;
    E->sub = 0;
    E->wall_ref = 0.0;
    for (i = 0; i < E->n_slaves; i++) {
        bl_emu_drive *d = &E->drive[i];
        if (power_on)
            bl_emu_drive_power_on(E, i);
        d->pending = 0;
        d->armed = 0;
        d->pd_k = 0;
        update_output(E, i, 0, 0);
        E->applied[i] = d->output;
    }
    BL_EMU_BUMP(E->sessions);
}

/* ---- one drive (Drive402) --------------------------------------------------------------- */

static void set_watchdog(bl_ecat_emu *E, bl_emu_drive *d, int ms)
{
    d->wd_ms = ms;
    /* lock-step measures the timeout in cycle periods so runs are deterministic */
    d->wd_periods = (ms / 1000.0) / (E->period_ns * 1e-9);
}

void bl_emu_drive_power_on(bl_ecat_emu *E, int i)
{
    bl_emu_drive *d = &E->drive[i];
    int wd = d->power_on_wd_ms;
    uint64_t trips = d->watchdog_trips, resets = d->fault_resets, refused = d->fault_resets_refused;
    memset(d, 0, sizeof *d);
    d->power_on_wd_ms = wd;
    d->watchdog_trips = trips;
    d->fault_resets = resets;
    d->fault_resets_refused = refused;
    d->state = BL_402_SOD;
    set_watchdog(E, d, wd);
}

static void emergency(bl_ecat_emu *E, int i, uint16_t code)
{
    bl_emu_handoff *h = &E->ho[i];
    uint32_t head = atomic_load_explicit(&h->emcy_head, memory_order_relaxed);
    uint32_t tail = atomic_load_explicit(&h->emcy_tail, memory_order_acquire);
    if (head - tail >= BL_EMU_EMCYQ)
        return; /* Python is not reading them: the oldest are what it needs */
    h->emcy[head % BL_EMU_EMCYQ] = code | (uint32_t)E->drive[i].error_register << 16;
    atomic_store_explicit(&h->emcy_head, head + 1, memory_order_release);
    bl_ecat_emu_notify(E);
}

/* The output from the state and the command (the shared model's); `between`: the change
 * happens between cycles and the plant is told. */
static void update_output(bl_ecat_emu *E, int i, int64_t now_ns, int between)
{
    double s = E->plant.p.ctl.u_max;
    double u = bl_402_update_output(&E->drive[i].core, s > 0 ? s : NAN);
    if (between)
        output_changed(E, i, u, now_ns);
}

static void fault(bl_ecat_emu *E, int i, uint16_t code, uint8_t bits, int64_t now_ns, int between)
{
    bl_402_fault(&E->drive[i].core, code, bits);
    update_output(E, i, now_ns, between);
    emergency(E, i, code);
}

static void controlword(bl_ecat_emu *E, int i, uint16_t cw, int64_t now_ns, int at_sync)
{
    if (bl_402_controlword(&E->drive[i].core, cw))
        emergency(E, i, 0x0000);
    if (!at_sync)
        update_output(E, i, now_ns, 1);
}

static void watchdog_trip(bl_ecat_emu *E, int i, int64_t now_ns)
{
    E->drive[i].armed = 0;
    /* not in operation enabled: its output is zero already, the next process data re-arms */
    if (bl_402_watchdog_trip(&E->drive[i].core, BL_EMU_WATCHDOG_ERROR)) {
        update_output(E, i, now_ns, !E->lockstep);
        emergency(E, i, BL_EMU_WATCHDOG_ERROR);
    }
}

void bl_emu_drive_receive(bl_ecat_emu *E, int i, uint16_t cw, int32_t cmd, int64_t now_ns)
{
    bl_emu_drive *d = &E->drive[i];
    d->pending = 1;
    d->pend_cw = cw;
    d->pend_cmd = cmd;
    d->armed = d->wd_ms > 0;
    d->pd_k = E->k;
    d->pd_ns = now_ns;
}

void bl_emu_drive_leave(bl_ecat_emu *E, int i, int64_t now_ns)
{
    bl_emu_drive *d = &E->drive[i];
    d->command_uv = 0;
    d->pending = 0;
    d->armed = 0;
    update_output(E, i, now_ns, 1);
    if (E->lockstep || !E->k)
        E->applied[i] = d->output;
}

void bl_emu_drive_timers(bl_ecat_emu *E, int64_t now_ns)
{
    int i;
    if (E->lockstep)
        return; /* lock-step counts periods, at the cycles */
    for (i = 0; i < E->n_slaves; i++) {
        bl_emu_drive *d = &E->drive[i];
        if (d->armed && (double)(now_ns - d->pd_ns) >= d->wd_ms * 1e6)
            watchdog_trip(E, i, now_ns);
    }
}

void bl_emu_drive_set(bl_ecat_emu *E, int i, int key, int64_t value, int64_t now_ns)
{
    bl_emu_drive *d = &E->drive[i];
    switch (key) {
    case BL_EMU_KEY_CONTROLWORD:
        controlword(E, i, (uint16_t)value, now_ns, 0);
        break;
    case BL_EMU_KEY_ERROR_CODE:
        if (value)
            fault(E, i, (uint16_t)value, 0, now_ns, 1);
        break;
    case BL_EMU_KEY_OVERCURRENT:
        if (value) {
            d->cause_active = value == 2;
            fault(E, i, BL_EMU_OVERCURRENT_ERROR, BL_402_ERR_REG_CURRENT, now_ns, 1);
        } else {
            d->cause_active = 0;
        }
        break;
    case BL_EMU_KEY_WATCHDOG_MS:
        set_watchdog(E, d, (int)value);
        if (!value)
            d->armed = 0;
        break;
    default:
        break;
    }
}

void bl_emu_drive_txpdo(bl_ecat_emu *E, int i)
{
    bl_emu_drive *d = &E->drive[i];
    bl_esc *e = &E->esc[i];
    uint8_t tx[BL_ECAT_TX_BYTES];
    bl_put16(tx + BL_ECAT_TX_STATUSWORD, bl_cia402_statusword(d->state));
    bl_put32(tx + BL_ECAT_TX_POSITION, d->enc);
    bl_put16(tx + BL_ECAT_TX_FORCE, (uint16_t)d->force_mv);
    bl_put16(tx + BL_ECAT_TX_ERROR, d->error_code);
    bl_esc_app_write(e, e->pd_in_start, tx, BL_ECAT_TX_BYTES);
}

/* ---- the cycle -------------------------------------------------------------------------- */

/* The cycle's plant sample for `bilateral hil --live`, as a record row of the drive's view:
 * the plant's truth, the encoder register, the force sensor in plant units, the output the
 * drive applies; the controller's fields (q_meas, v_est, tau, energy, damping) are NaN, the
 * loop's header fields 0.  RT-safe: a stack record, and a full ring drops it. */
static void push_sample(bl_ecat_emu *E, uint64_t k, double t)
{
    double rec[BL_STRIDE(BL_MAX_JOINTS)];
    const bl_sensor_params *sp = &E->plant.p.sensor;
    int n = E->n_joints, side, j, f;
    for (f = 0; f < BL_STRIDE(n); f++)
        rec[f] = 0.0;
    rec[BL_F_K] = (double)k;
    rec[BL_F_T] = t;
    for (side = 0; side < 2; side++)
        for (j = 0; j < n; j++) {
            const bl_measurement *m = &E->plant.meas[side][j];
            double *r = rec + BL_JCOL(side, j, n, 0);
            double u = E->applied[side * n + j];
            r[BL_J_Q] = m->q_true;
            r[BL_J_V] = m->v_true;
            r[BL_J_Q_MEAS] = r[BL_J_V_EST] = r[BL_J_TAU] = NAN;
            r[BL_J_ENERGY] = r[BL_J_DAMPING] = NAN;
            r[BL_J_ENC_REG] = (double)m->enc_reg;
            r[BL_J_COMMAND] = r[BL_J_APPLIED] = u;
            r[BL_J_F_EXT] = m->f_ext;
            r[BL_J_F_MEAS] = sp->has_force ? m->force_v * sp->sensitivity : m->force_v;
            r[BL_J_F_STAR] = m->f_star;
        }
    bl_ring_push(E->samples, rec);
}

void bl_emu_cycle(bl_ecat_emu *E, int64_t now_ns)
{
    int i, any_op = 0, n = E->n_joints;
    for (i = 0; i < E->n_slaves; i++)
        any_op |= E->esc[i].al_state == BL_AL_OP;
    if (any_op) {
        uint64_t k = E->k;
        double t;
        /* The last frame's outputs first: it came at t[k-1], and a synchronous drive applies
         * them at the SYNC0 that follows it, so they act over [t[k-1], t[k]).  That frame
         * carried the command the master computed in the period before it, which is the
         * loop's next_sample actuation and exactly what the `sim` driver integrates. */
        for (i = 0; i < E->n_slaves; i++) {
            bl_emu_drive *d = &E->drive[i];
            if (d->armed && !d->pending &&
                (E->lockstep ? (double)(k - d->pd_k) > d->wd_periods + 1e-9
                             : (double)(now_ns - d->pd_ns) > d->wd_ms * 1e6))
                watchdog_trip(E, i, now_ns);
            if (d->pending) {
                d->command_uv = d->pend_cmd;
                d->pending = 0;
                controlword(E, i, d->pend_cw, now_ns, 1);
            }
            update_output(E, i, now_ns, 0);
            E->applied[i] = d->output;
            d->cycles++;
        }
        if (k) {
            if (E->lockstep)
                bl_plant_only_advance(&E->plant, (double)(k - 1) * E->plant.p.period, E->applied,
                                      -1);
            else
                advance_wall(E, now_ns);
        } else {
            E->wall_ref = (double)now_ns;
        }
        E->k = k + 1;
        t = E->lockstep ? (double)k * E->plant.p.period : (double)E->sub * E->h_ns * 1e-9;
        bl_plant_only_sense(&E->plant, t);
        if (E->samples)
            push_sample(E, k, t);
        for (i = 0; i < E->n_slaves; i++) {
            const bl_measurement *m = &E->plant.meas[i / n][i % n];
            double mv = nearbyint(m->force_v * BL_WIRE_FORCE_STEPS_PER_N);
            mv = mv > BL_WIRE_FORCE_MAX_STEPS    ? BL_WIRE_FORCE_MAX_STEPS
                 : mv < -BL_WIRE_FORCE_MAX_STEPS ? -BL_WIRE_FORCE_MAX_STEPS
                                                 : mv;
            E->drive[i].enc = m->enc_reg;
            E->drive[i].force_mv = (int16_t)mv;
        }
    }
    for (i = 0; i < E->n_slaves; i++)
        bl_emu_drive_txpdo(E, i);
}
