/* ecat_emu.c - the emulated segment (see ecat_emu.h): its creation, the per-frame path, the
 * control commands and the mailbox hand-offs to Python.  RT-safe except create / destroy.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <sched.h>
#include <stdlib.h>
#include <string.h>
#include <sys/eventfd.h>
#include <time.h>
#include <unistd.h>

#include "cia402.h"
#include "ecat_emu.h"
#include "ecat_pdo.h"

int64_t bl_ecat_now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}

bl_ecat_emu *bl_ecat_emu_create(const bl_params *p, const double *profile_t,
                                const double *profile_f, const uint8_t *const *eeprom,
                                const size_t *len, int lockstep, int watchdog_off,
                                int complete_access, int drive_wd_ms, int eeprom_8byte,
                                const char **why)
{
    bl_ecat_emu *E = (bl_ecat_emu *)calloc(1, sizeof *E);
    int i, n;
    if (!E) {
        *why = "out of memory";
        return NULL;
    }
    E->fd = E->wake_fd = E->mbx_fd = -1;
    if (bl_plant_only_init(&E->plant, p, profile_t, profile_f)) {
        free(E);
        *why = "the plant spec was refused (out of range, or out of memory)";
        return NULL;
    }
    n = E->n_slaves = 2 * p->n_joints;
    E->n_joints = p->n_joints;
    E->lockstep = lockstep;
    E->watchdog_off = watchdog_off;
    E->complete_access = complete_access;
    E->period_ns = p->period * 1e9;
    E->h_ns = E->period_ns / p->substeps;
    E->t0_ns = bl_ecat_now_ns();
    for (i = 0; i < n; i++) {
        bl_esc *e = &E->esc[i];
        /* each ESC's local clock started at its own power-up, 1 ms apart */
        if (bl_esc_init(e, i, n, eeprom[i], len[i], watchdog_off ? 0 : 1000, eeprom_8byte,
                        E->t0_ns - 1000000 * (int64_t)(i + 1))) {
            *why = "an EEPROM image is unusable (odd length, under 128 bytes, over 64 KiB, or "
                   "a mailbox outside process RAM / over 1024 bytes)";
            E->n_slaves = i;
            bl_ecat_emu_destroy(E);
            return NULL;
        }
        e->pd_out_start = BL_ECAT_SM2_START;
        e->pd_out_len = BL_ECAT_RX_BYTES;
        e->pd_in_start = BL_ECAT_SM3_START;
        e->pd_in_len = BL_ECAT_TX_BYTES;
        E->drive[i].power_on_wd_ms = drive_wd_ms;
    }
    E->wake_fd = eventfd(0, EFD_NONBLOCK | EFD_CLOEXEC);
    E->mbx_fd = eventfd(0, EFD_NONBLOCK | EFD_CLOEXEC);
    if (E->wake_fd < 0 || E->mbx_fd < 0) {
        *why = "eventfd failed";
        bl_ecat_emu_destroy(E);
        return NULL;
    }
    bl_emu_session(E, 1);
    atomic_store(&E->sessions, 0);
    for (i = 0; i < n; i++)
        bl_emu_drive_txpdo(E, i);
    bl_ecat_emu_idle(E, E->t0_ns);
    return E;
}

void bl_ecat_emu_destroy(bl_ecat_emu *E)
{
    int i;
    if (!E)
        return;
    bl_ecat_emu_close(E);
    for (i = 0; i < E->n_slaves; i++)
        bl_esc_free(&E->esc[i]);
    if (E->wake_fd >= 0)
        close(E->wake_fd);
    if (E->mbx_fd >= 0)
        close(E->mbx_fd);
    bl_plant_only_free(&E->plant);
    if (E->samples) {
        bl_ring_free(E->samples);
        free(E->samples);
    }
    free(E);
}

void bl_ecat_emu_lock(bl_ecat_emu *E)
{
    while (atomic_exchange_explicit(&E->busy, 1, memory_order_acquire))
        sched_yield();
}

void bl_ecat_emu_unlock(bl_ecat_emu *E)
{
    atomic_store_explicit(&E->busy, 0, memory_order_release);
}

void bl_ecat_emu_notify(bl_ecat_emu *E)
{
    uint64_t one = 1;
    if (E->mbx_fd >= 0)
        (void)!write(E->mbx_fd, &one, sizeof one);
}

int bl_ecat_emu_post(bl_ecat_emu *E, const bl_emu_cmd *c)
{
    uint32_t head = atomic_load_explicit(&E->cmd_head, memory_order_relaxed);
    uint32_t tail = atomic_load_explicit(&E->cmd_tail, memory_order_acquire);
    if (head - tail >= BL_EMU_CMDQ)
        return -1;
    E->cmdq[head % BL_EMU_CMDQ] = *c;
    atomic_store_explicit(&E->cmd_head, head + 1, memory_order_release);
    return 0;
}

/* ---- after a frame or a command: what the ESCs tell their drives and Python ------------- */

static void publish(bl_ecat_emu *E, int i)
{
    bl_emu_handoff *h = &E->ho[i];
    const bl_emu_drive *d = &E->drive[i];
    const bl_esc *e = &E->esc[i];
    uint32_t s = atomic_load_explicit(&h->pub_seq, memory_order_relaxed);
    bl_emu_slave_pub *p = &h->pub;
    atomic_store_explicit(&h->pub_seq, s + 1, memory_order_relaxed);
    atomic_thread_fence(memory_order_release);
    p->statusword = bl_cia402_statusword(d->state);
    p->controlword = d->cw;
    p->error_code = d->error_code;
    p->error_register = d->error_register;
    p->command_uv = d->command_uv;
    p->state = d->state;
    p->output = d->output;
    p->position = d->enc;
    p->force_mv = d->force_mv;
    p->watchdog_ms = d->wd_ms;
    p->watchdog_trips = d->watchdog_trips;
    p->fault_resets = d->fault_resets;
    p->fault_resets_refused = d->fault_resets_refused;
    p->cycles = d->cycles;
    p->al_status = bl_get16(e->mem + BL_ESC_REG_ALSTAT);
    p->al_code = bl_get16(e->mem + BL_ESC_REG_ALCODE);
    p->wkc = e->wkc_total;
    p->sm_watchdog_expiries = e->wd_expiries;
    p->inits = h->inits;
    atomic_store_explicit(&h->pub_seq, s + 2, memory_order_release);
}

void bl_ecat_emu_read_pub(bl_ecat_emu *E, int slave, bl_emu_slave_pub *out)
{
    bl_emu_handoff *h = &E->ho[slave];
    uint32_t s0, s1;
    do {
        s0 = atomic_load_explicit(&h->pub_seq, memory_order_acquire);
        memcpy(out, &h->pub, sizeof *out);
        atomic_thread_fence(memory_order_acquire);
        s1 = atomic_load_explicit(&h->pub_seq, memory_order_relaxed);
    } while (s0 != s1 || (s0 & 1));
}

/* The mailboxes of slave i: SM0's message to Python, Python's into SM1. */
static void mailboxes(bl_ecat_emu *E, int i)
{
    bl_esc *e = &E->esc[i];
    bl_emu_handoff *h = &E->ho[i];
    uint16_t s, l;
    uint8_t c;
    if (!e->mbx_out_len)
        return;
    if (e->events & BL_ESC_EV_MBX_READ) {
        int two = 2;
        atomic_compare_exchange_strong_explicit(&h->in_state, &two, 0, memory_order_release,
                                                memory_order_relaxed);
    }
    if (bl_esc_sm(e, 0, &s, &l, &c) && s == e->mbx_out_start &&
        (e->mem[BL_ESC_REG_SM + 5] & BL_SM_STAT_FULL) &&
        atomic_load_explicit(&h->out_state, memory_order_acquire) == 0) {
        h->out_len = l > BL_ESC_MBX_MAX ? BL_ESC_MBX_MAX : l;
        memcpy(h->out, e->mem + s, h->out_len);
        atomic_store_explicit(&h->out_state, 1, memory_order_release);
        bl_esc_mbx_out_release(e);
        bl_ecat_emu_notify(E);
    }
    if (atomic_load_explicit(&h->in_state, memory_order_acquire) == 1 &&
        bl_esc_mbx_in_put(e, h->in, h->in_len))
        atomic_store_explicit(&h->in_state, 2, memory_order_release);
}

static void after(bl_ecat_emu *E, int64_t now_ns)
{
    int i, fresh = 0;
    for (i = 0; i < E->n_slaves; i++) {
        bl_esc *e = &E->esc[i];
        uint32_t ev = e->events;
        if ((ev & BL_ESC_EV_PD_WRITTEN) && e->al_state == BL_AL_OP) {
            const uint8_t *rx = e->mem + e->pd_out_start;
            bl_emu_drive_receive(E, i, bl_get16(rx + BL_ECAT_RX_CONTROLWORD),
                                 (int32_t)bl_get32(rx + BL_ECAT_RX_COMMAND), now_ns);
        }
        if (ev & BL_ESC_EV_LEAVE_OP)
            bl_emu_drive_leave(E, i, now_ns);
        if (ev & BL_ESC_EV_ENTER_INIT) {
            bl_emu_handoff *h = &E->ho[i];
            fresh = 1;
            h->inits++;
            /* the mailboxes start empty: a message in flight belonged to the last session */
            atomic_store_explicit(&h->in_state, 0, memory_order_release);
        }
        mailboxes(E, i);
        e->events = 0;
    }
    if (fresh)
        bl_emu_session(E, 0);
    for (i = 0; i < E->n_slaves; i++)
        publish(E, i);
    atomic_store_explicit(&E->pub_k, E->k, memory_order_relaxed);
}

static void apply(bl_ecat_emu *E, const bl_emu_cmd *c, int64_t now_ns)
{
    bl_esc *e;
    if (c->op != BL_EMU_CMD_RESET_PLANT && c->op != BL_EMU_CMD_MBX &&
        (c->slave < 0 || c->slave >= E->n_slaves))
        return;
    e = &E->esc[c->slave < 0 ? 0 : c->slave];
    e->now_ns = now_ns;
    switch (c->op) {
    case BL_EMU_CMD_AL_ERROR:
        bl_esc_al_error(e, e->al_state == BL_AL_OP ? BL_AL_SAFEOP : e->al_state,
                        (uint16_t)c->value);
        break;
    case BL_EMU_CMD_DRIVE_SET:
        bl_emu_drive_set(E, c->slave, c->key, c->value, now_ns);
        break;
    case BL_EMU_CMD_RESET_PLANT:
        bl_emu_session(E, 1);
        break;
    case BL_EMU_CMD_REG_WRITE:
        (void)bl_esc_write(e, (uint16_t)c->key, c->data, c->n > 8 ? 8 : c->n);
        break;
    default:
        break;
    }
    BL_EMU_BUMP(E->commands);
}

static void commands_and_timers(bl_ecat_emu *E, int64_t now_ns)
{
    uint32_t tail = atomic_load_explicit(&E->cmd_tail, memory_order_relaxed);
    uint32_t head = atomic_load_explicit(&E->cmd_head, memory_order_acquire);
    int i;
    while (tail != head) {
        apply(E, &E->cmdq[tail % BL_EMU_CMDQ], now_ns);
        tail++;
    }
    atomic_store_explicit(&E->cmd_tail, tail, memory_order_release);
    for (i = 0; i < E->n_slaves; i++)
        bl_esc_watchdog(&E->esc[i], now_ns);
    bl_emu_drive_timers(E, now_ns);
}

void bl_ecat_emu_idle(bl_ecat_emu *E, int64_t now_ns)
{
    commands_and_timers(E, now_ns);
    after(E, now_ns);
}

/* take one from an injection count; 1 if there was one */
static int take(_Atomic int32_t *n)
{
    int32_t v = atomic_load_explicit(n, memory_order_relaxed);
    while (v > 0)
        if (atomic_compare_exchange_weak_explicit(n, &v, v - 1, memory_order_relaxed,
                                                  memory_order_relaxed))
            return 1;
    return 0;
}

int bl_ecat_emu_frame(bl_ecat_emu *E, uint8_t *frame, size_t len, int64_t now_ns, int64_t *delay_ns)
{
    size_t dg, dg_len;
    bl_esc_frame_info info;
    int rc, i;
    int64_t t1;
    *delay_ns = 0;
    BL_EMU_BUMP(E->frames);
    commands_and_timers(E, now_ns);
    if (atomic_load_explicit(&E->inj_link_down, memory_order_relaxed)) {
        BL_EMU_BUMP(E->link_down_frames);
        after(E, now_ns);
        return 0;
    }
    rc = bl_esc_frame_check(frame, len, &dg, &dg_len);
    if (rc) {
        if (rc < 0)
            BL_EMU_BUMP(E->malformed);
        else
            BL_EMU_BUMP(E->foreign);
        after(E, now_ns);
        return rc < 0 ? -1 : -2;
    }
    if (atomic_load_explicit(&E->inj_silent, memory_order_relaxed)) {
        BL_EMU_BUMP(E->silenced);
        after(E, now_ns);
        return 0;
    }
    if (take(&E->inj_drop)) {
        BL_EMU_BUMP(E->dropped);
        after(E, now_ns);
        return 0;
    }
    if (bl_esc_frame_cyclic(E->esc, E->n_slaves, frame, dg, dg_len)) {
        BL_EMU_BUMP(E->cyclic);
        bl_emu_cycle(E, now_ns);
    }
    bl_esc_frame(E->esc, E->n_slaves, frame, dg, dg_len, now_ns, &info);
    after(E, now_ns);
    frame[6] |= 0x02; /* the ESC marks the source MAC address: locally administered */
    if (take(&E->inj_corrupt)) {
        size_t p = dg;
        BL_EMU_BUMP(E->corrupted);
        for (i = 0; i < info.datagrams; i++) {
            uint16_t l = bl_get16(frame + p + 6) & 0x07FF;
            uint8_t *w = frame + p + BL_ECAT_DG_HDR + l;
            uint16_t v = bl_get16(w);
            bl_put16(w, v ? (uint16_t)(v - 1) : (uint16_t)1);
            p += BL_ECAT_DG_HDR + l + 2;
        }
    }
    if (take(&E->inj_delay_n)) {
        BL_EMU_BUMP(E->delayed);
        *delay_ns = atomic_load_explicit(&E->inj_delay_ns, memory_order_relaxed);
    }
    t1 = bl_ecat_now_ns() - now_ns;
    atomic_store_explicit(&E->work_ns_total,
                          atomic_load_explicit(&E->work_ns_total, memory_order_relaxed) +
                              (uint64_t)(t1 > 0 ? t1 : 0),
                          memory_order_relaxed);
    if (t1 > E->work_ns_max) {
        E->work_ns_max = t1;
        atomic_store_explicit(&E->pub_work_ns_max, t1, memory_order_relaxed);
    }
    return (int)len;
}
