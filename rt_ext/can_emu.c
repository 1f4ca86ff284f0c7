/* can_emu.c - the CAN drive emulator's per-frame path (see can_emu.h).  The thread and every
 * function it calls are RT-safe (no allocation, no lock but the process lock, no GIL, no
 * log; the one wait is its poll); init/start/stop/close are set-up.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <math.h>
#include <poll.h>
#include <sched.h>
#include <string.h>
#include <sys/eventfd.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include "byte_order.h"
#include "can_emu.h"
#include "can_emu_drive.h"
#include "cia402.h"
#include "rt.h"

/* protocol.py's values */
#define ID_SYNC 0x080u
#define ID_NMT 0x000u
#define SDO_RX_BASE 0x600u
#define CAN_MTU 16
#define CANFD_MTU 72
#define FLAGS_MASK 0xE0000000u /* EFF | RTR | ERR */
#define SFF_MASK 0x7FFu
#define NMT_OPERATIONAL 0x05
#define NMT_PRE_OPERATIONAL 0x7F
#define RPDO_LEN 8
#define ENC_MASK 0xFFFFFFu
#define EMCY_PDO_LENGTH 0x8210
#define EMCY_RPDO_TIMEOUT 0x8250
#define WALL_CHUNK 10000000

double bl_can_emu_now(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

static int64_t now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}

void bl_can_emu_lock(bl_can_emu *E)
{
    while (atomic_exchange_explicit(&E->busy, 1, memory_order_acquire))
        sched_yield();
}

int bl_can_emu_trylock(bl_can_emu *E)
{
    return !atomic_exchange_explicit(&E->busy, 1, memory_order_acquire);
}

void bl_can_emu_unlock(bl_can_emu *E)
{
    atomic_store_explicit(&E->busy, 0, memory_order_release);
}

static void event(int fd)
{
    uint64_t one = 1;
    ssize_t r = write(fd, &one, sizeof one);
    (void)r; /* a full counter is still readable: the reader wakes either way */
}

void bl_can_emu_wake(bl_can_emu *E)
{
    event(E->wake_fd);
}

static void send_frame(bl_can_emu *E, uint32_t id, const uint8_t *data, int len)
{
    uint8_t f[16];
    memset(f, 0, sizeof f);
    memcpy(f, &id, 4); /* little-endian host, as the wire */
    f[4] = (uint8_t)len;
    memcpy(f + 8, data, (size_t)len);
    if (send(E->fd, f, sizeof f, MSG_DONTWAIT | MSG_NOSIGNAL) != (ssize_t)sizeof f)
        E->counts[BL_CANEMU_E_SEND_ERRORS]++; /* a full or closed bus must not stop the others */
}

/* ---- the plant's clock (DrivenPlant) ---------------------------------------------------- */

static void advance_wall(bl_can_emu *E, double now)
{
    /* the remainder is carried, not dropped: the plant's clock cannot drift from the wall's */
    int64_t n = (int64_t)nearbyint((now - E->wall_ref) / E->h);
    while (n > 0) {
        int step = n > WALL_CHUNK ? WALL_CHUNK : (int)n;
        bl_plant_only_advance(E->plant, (double)E->sub * E->h, E->applied, step);
        E->sub += step;
        E->wall_ref += (double)step * E->h;
        n -= step;
    }
}

static void output_changed(bl_can_emu *E, int i, double u, double now)
{
    if (!E->lockstep && E->started) {
        if (E->k)
            advance_wall(E, now);
        E->applied[i] = u;
    }
}

/* ---- one drive (Drive402 + CanDrive) ---------------------------------------------------- */

static void emergency(bl_can_emu *E, bl_can_emu_drive *d, int code)
{
    uint8_t data[8];
    if (d->nmt != NMT_OPERATIONAL && d->nmt != NMT_PRE_OPERATIONAL)
        return; /* never silent here: a silenced drive keeps the Python path */
    memset(data, 0, sizeof data);
    bl_put16(data, (uint32_t)code);
    data[2] = d->error_register;
    send_frame(E, d->emcy_id, data, 8);
    d->counts[BL_CANEMU_C_EMCYS_SENT]++;
}

/* The output (the shared model's); `between`: the change happens between cycles at now, and
 * the plant is told. */
static void update_output(bl_can_emu *E, bl_can_emu_drive *d, int between, double now)
{
    double u = bl_402_update_output(&d->core, E->saturation);
    if (between)
        output_changed(E, d->index, u, now);
}

static void controlword(bl_can_emu *E, bl_can_emu_drive *d, int cw, double now, int at_sync)
{
    if (bl_402_controlword(&d->core, (uint16_t)cw))
        emergency(E, d, 0x0000);
    if (!at_sync)
        update_output(E, d, 1, now);
}

static void disarm(bl_can_emu_drive *d)
{
    d->armed = 0;
    d->wd_due = INFINITY;
}

static void watchdog_trip(bl_can_emu *E, bl_can_emu_drive *d, double now)
{
    disarm(d);
    /* not in operation enabled: its output is zero already, the next process data re-arms */
    if (bl_402_watchdog_trip(&d->core, EMCY_RPDO_TIMEOUT)) {
        update_output(E, d, !E->lockstep, now);
        emergency(E, d, EMCY_RPDO_TIMEOUT);
    }
}

static void drive_cycle(bl_can_emu *E, bl_can_emu_drive *d, int64_t k, double now)
{
    if (d->armed && !d->pending &&
        (E->lockstep ? (double)(k - d->pd_k) > d->wd_periods + 1e-9 : now - d->pd_wall > d->wd_s))
        watchdog_trip(E, d, now);
    if (d->pending) {
        d->command_uv = d->pend_cmd;
        d->answered = d->pend_tag;
        d->pending = 0;
        controlword(E, d, d->pend_cw, now, 1);
    }
    update_output(E, d, 0, now);
    E->applied[d->index] = d->output;
}

static void on_rpdo(bl_can_emu *E, bl_can_emu_drive *d, const uint8_t *f, double now)
{
    int dlc = f[4];
    const uint8_t *data = f + 8;
    int32_t cmd;
    uint32_t u;
    int counter;
    if (d->nmt != NMT_OPERATIONAL) {
        d->counts[BL_CANEMU_C_RPDOS_IGNORED]++;
        return;
    }
    if (dlc != RPDO_LEN) {
        d->counts[BL_CANEMU_C_RPDO_LENGTH_ERRORS]++;
        emergency(E, d, EMCY_PDO_LENGTH);
        return;
    }
    u = (uint32_t)data[2] | (uint32_t)data[3] << 8 | (uint32_t)data[4] << 16 |
        (uint32_t)data[5] << 24;
    memcpy(&cmd, &u, 4);
    counter = data[6];
    d->counts[BL_CANEMU_C_RPDOS_RECEIVED]++;
    if (E->k && counter != bl_sync_counter((uint64_t)(E->k - 1)))
        d->counts[BL_CANEMU_C_RPDO_COUNTER_ERRORS]++;
    d->pending = 1;
    d->pend_cw = data[0] | data[1] << 8;
    d->pend_cmd = cmd;
    d->pend_tag = counter;
    d->armed = d->wd_ms > 0;
    d->pd_k = E->k;
    d->pd_wall = now;
    d->wd_due = d->armed && !E->lockstep ? now + d->wd_s : INFINITY;
}

/* ---- SYNC (DriveEmulator._on_sync) ------------------------------------------------------ */

static int on_sync(bl_can_emu *E, const uint8_t *f, double now)
{
    int64_t t0, k, dt;
    int echo, i, n = E->n_joints;
    double t;
    if (!E->started) {
        E->counts[BL_CANEMU_E_SYNCS_IGNORED]++;
        return 0;
    }
    t0 = now_ns();
    k = E->k;
    /* the TPDOs echo what the SYNC carried */
    echo = f[4] ? f[8] : bl_sync_counter((uint64_t)k);
    if (echo != bl_sync_counter((uint64_t)k))
        E->counts[BL_CANEMU_E_SYNC_COUNTER_ERRORS]++;
    /* the plant to t_k with the outputs that were active (DrivenPlant.cycle) */
    if (k) {
        if (E->lockstep)
            bl_plant_only_advance(E->plant, (double)(k - 1) * E->period, E->applied, -1);
        else
            advance_wall(E, now);
    } else {
        E->wall_ref = now;
    }
    E->k = k + 1;
    t = E->lockstep ? (double)k * E->period : (double)E->sub * E->h;
    E->counts[BL_CANEMU_E_SYNCS]++;
    for (i = 0; i < E->n_drives; i++) {
        E->drive[i].counts[BL_CANEMU_C_SYNCS]++;
        drive_cycle(E, &E->drive[i], k, now);
    }
    bl_plant_only_sense(E->plant, t);
    for (i = 0; i < E->n_drives; i++) {
        bl_can_emu_drive *d = &E->drive[i];
        const bl_measurement *m = &E->plant->meas[d->index / n][d->index % n];
        double mv = nearbyint(m->force_v * BL_WIRE_FORCE_STEPS_PER_N);
        d->last_enc = (int64_t)(m->enc_reg & ENC_MASK);
        if (!isfinite(mv)) {
            /* Python's quantize_force raises here (round() of a NaN or an infinity): this
             * SYNC stops at this drive, as there, and Python raises the same error */
            E->bad_force = m->force_v;
            return -1;
        }
        mv = mv > BL_WIRE_FORCE_MAX_STEPS    ? BL_WIRE_FORCE_MAX_STEPS
             : mv < -BL_WIRE_FORCE_MAX_STEPS ? -BL_WIRE_FORCE_MAX_STEPS
                                             : mv;
        d->last_force_mv = (int64_t)mv;
        if (d->nmt == NMT_OPERATIONAL) {
            uint8_t data[8];
            uint16_t sw = bl_cia402_statusword(d->state);
            d->last_echo = echo;
            d->last_sw = sw;
            bl_put16(data, sw);
            bl_put32(data + 2, (uint32_t)d->last_enc | (uint32_t)echo << 24);
            bl_put16(data + 6, (uint16_t)(int16_t)d->last_force_mv);
            d->counts[BL_CANEMU_C_TPDOS_SENT]++;
            send_frame(E, d->tpdo_id, data, 8);
        }
    }
    dt = now_ns() - t0;
    E->work_ns_total += dt;
    if (dt > E->work_ns_max)
        E->work_ns_max = dt;
    return 0;
}

int bl_can_emu_frame(bl_can_emu *E, const uint8_t *frame, double now)
{
    uint32_t id;
    int i;
    memcpy(&id, frame, 4);
    if (id & FLAGS_MASK) {
        E->counts[BL_CANEMU_E_FRAMES_IGNORED]++;
        return 1;
    }
    id &= SFF_MASK;
    if (id == ID_SYNC)
        return on_sync(E, frame, now) ? -1 : 1;
    for (i = 0; i < E->n_drives; i++)
        if (E->drive[i].rpdo_id == id) {
            on_rpdo(E, &E->drive[i], frame, now);
            return 1;
        }
    if (id == ID_NMT)
        return 0;
    for (i = 0; i < E->n_drives; i++)
        if (SDO_RX_BASE + (uint32_t)E->drive[i].node_id == id)
            return 0;
    return 1; /* DriveEmulator._dispatch does nothing with it, and counts nothing */
}

/* ---- timers (CanDrive.heartbeat_timer, Drive402.watchdog_timer) ------------------------- */

void bl_can_emu_timers(bl_can_emu *E, double now)
{
    int i;
    for (i = 0; i < E->n_drives; i++) {
        bl_can_emu_drive *d = &E->drive[i];
        if (d->hb_due <= now) {
            uint8_t b = (uint8_t)d->nmt;
            double period = d->hb_ms / 1000.0;
            send_frame(E, d->hb_id, &b, 1);
            d->counts[BL_CANEMU_C_HEARTBEATS_SENT]++;
            d->hb_due += period;
            if (d->hb_due <= now) /* stalled for longer than a period: re-phase */
                d->hb_due = now + period;
        }
        if (d->wd_due <= now) {
            d->wd_due = INFINITY;
            if (d->armed && now - d->pd_wall >= d->wd_s)
                watchdog_trip(E, d, now);
            else if (d->armed)
                d->wd_due = d->pd_wall + d->wd_s;
        }
    }
}

double bl_can_emu_next_due(const bl_can_emu *E)
{
    double due = INFINITY;
    int i;
    for (i = 0; i < E->n_drives; i++) {
        if (E->drive[i].hb_due < due)
            due = E->drive[i].hb_due;
        if (E->drive[i].wd_due < due)
            due = E->drive[i].wd_due;
    }
    return due;
}

/* ---- the thread ------------------------------------------------------------------------- */

static void hand_off(bl_can_emu *E, int why)
{
    E->handoff = why;
    event(E->notify_fd);
}

/* Read up to a batch of frames (the lock held, engaged, nothing handed off). */
static void read_batch(bl_can_emu *E, short revents)
{
    int i;
    if (revents & POLLNVAL) { /* the fd is not open: nothing will ever come */
        hand_off(E, BL_CANEMU_H_FAILED);
        return;
    }
    for (i = 0; i < BL_CANEMU_BATCH && (revents & (POLLIN | POLLHUP | POLLERR)); i++) {
        uint8_t f[CANFD_MTU];
        double now;
        int r;
        ssize_t n = recv(E->fd, f, sizeof f, MSG_DONTWAIT);
        if (n == 0 || (n < 0 && errno != EAGAIN && errno != EWOULDBLOCK && errno != EINTR)) {
            /* EOF or a broken bus: Python's own receive reports it */
            hand_off(E, BL_CANEMU_H_FAILED);
            return;
        }
        if (n < 0) {
            /* nothing more; a hang-up or an error with nothing to read is the bus failing */
            if (i == 0 && (revents & (POLLHUP | POLLERR)) && errno != EINTR)
                hand_off(E, BL_CANEMU_H_FAILED);
            return;
        }
        if (n == CANFD_MTU) { /* a CAN FD frame: python-can's to unpack, the Python path's */
            memcpy(E->handoff_frame, f, CANFD_MTU);
            E->handoff_len = CANFD_MTU;
            hand_off(E, BL_CANEMU_H_FRAME);
            return;
        }
        if (n != CAN_MTU) {
            E->counts[BL_CANEMU_E_FRAMES_IGNORED]++;
            continue;
        }
        now = bl_can_emu_now();
        r = bl_can_emu_frame(E, f, now);
        if (r == 0) {
            memcpy(E->handoff_frame, f, CAN_MTU);
            E->handoff_len = CAN_MTU;
            hand_off(E, BL_CANEMU_H_FRAME);
            return;
        }
        if (r < 0) {
            hand_off(E, BL_CANEMU_H_NONFINITE);
            return;
        }
    }
}

static void *thread_main(void *arg)
{
    bl_can_emu *E = (bl_can_emu *)arg;
    int contended = 0;
    while (!atomic_load_explicit(&E->stop, memory_order_acquire)) {
        struct pollfd pfd[2];
        int nfd = 1, timeout = -1, reading = 0;
        double due = INFINITY;
        if (bl_can_emu_trylock(E)) {
            reading = E->engaged && !E->handoff;
            due = reading ? bl_can_emu_next_due(E) : INFINITY;
            bl_can_emu_unlock(E);
            contended = 0;
        }
        pfd[0].fd = E->wake_fd;
        pfd[0].events = POLLIN;
        pfd[0].revents = pfd[1].revents = 0;
        if (reading) {
            pfd[1].fd = E->fd;
            pfd[1].events = POLLIN;
            nfd = 2;
            if (due < INFINITY) {
                double left = (due - bl_can_emu_now()) * 1e3;
                timeout = left <= 0 ? 0 : (left > 1e6 ? 1000000 : (int)ceil(left));
            }
        }
        /* Python holds the lock (for a copy): give it the CPU, do not spin at RT priority */
        if (contended && (timeout < 0 || timeout > BL_CANEMU_CONTEND_MS))
            timeout = BL_CANEMU_CONTEND_MS;
        if (poll(pfd, (nfds_t)nfd, timeout) < 0 && errno != EINTR)
            break;
        if (pfd[0].revents & POLLIN) {
            uint64_t v;
            ssize_t r = read(E->wake_fd, &v, sizeof v);
            (void)r;
        }
        if (!reading)
            continue;
        if (!bl_can_emu_trylock(E)) {
            contended = 1; /* the frames wait in the socket */
            continue;
        }
        if (E->engaged && !E->handoff) {
            bl_can_emu_timers(E, bl_can_emu_now());
            read_batch(E, pfd[1].revents);
        }
        bl_can_emu_unlock(E);
    }
    /* exiting (stopped, or its poll failed): a state it still holds is Python's to take back,
     * and Python is told; engage() refuses from now on */
    while (!bl_can_emu_trylock(E))
        poll(NULL, 0, BL_CANEMU_CONTEND_MS);
    if (E->engaged && !E->handoff)
        E->handoff = BL_CANEMU_H_FAILED;
    atomic_store_explicit(&E->alive, 0, memory_order_release);
    bl_can_emu_unlock(E);
    event(E->notify_fd);
    return NULL;
}

int bl_can_emu_init(bl_can_emu *E)
{
    E->wake_fd = eventfd(0, EFD_CLOEXEC | EFD_NONBLOCK);
    E->notify_fd = eventfd(0, EFD_CLOEXEC | EFD_NONBLOCK);
    if (E->wake_fd < 0 || E->notify_fd < 0) {
        int err = errno;
        bl_can_emu_close(E);
        return -err;
    }
    atomic_store(&E->busy, 0);
    atomic_store(&E->stop, 0);
    atomic_store(&E->alive, 0);
    atomic_store(&E->engaged, 0);
    return 0;
}

void bl_can_emu_close(bl_can_emu *E)
{
    if (E->wake_fd >= 0)
        close(E->wake_fd);
    if (E->notify_fd >= 0)
        close(E->notify_fd);
    if (E->fd >= 0)
        close(E->fd);
    E->wake_fd = E->notify_fd = E->fd = -1;
}

int bl_can_emu_start(bl_can_emu *E)
{
    int rc;
    if (E->thread_started)
        return 0;
    if (E->fd < 0)
        return EBADF;
    atomic_store(&E->stop, 0);
    atomic_store(&E->alive, 1);
    rc = bl_thread_start(&E->thread, E->priority, thread_main, E, &E->priority_ok);
    if (!rc)
        E->thread_started = 1;
    else
        atomic_store(&E->alive, 0);
    return rc;
}

void bl_can_emu_stop(bl_can_emu *E)
{
    if (E->thread_started) {
        atomic_store_explicit(&E->stop, 1, memory_order_release);
        bl_can_emu_wake(E);
        pthread_join(E->thread, NULL);
        E->thread_started = 0;
    }
    if (E->fd >= 0) /* only now: the thread never reads or sends on a closed (reused) fd */
        close(E->fd);
    E->fd = -1;
}
