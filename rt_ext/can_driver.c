/* can_driver.c - the `can` driver of the loop: CANopen frames on a CAN socket's fd.
 *
 * python-can opens the bus (SocketCAN, or the project's virtual bus) and sets its receive
 * filters; this driver then reads and writes Linux `struct can_frame`s on that bus's file
 * descriptor with no Python per frame.  The frame layout is the one of
 * src/bilateral/bus/can/protocol.py (checked by tests/test_can.py and tests/test_abuse_can.py).
 *
 * Per period (read, then the controller, then write):
 *   read:  drain what arrived since last period (all of it stale now: EMCY and error frames
 *          act at once), send SYNC, then wait - bounded by wait_ns - for each drive's TPDO
 *          that echoes this SYNC's counter (one echoing an older SYNC is stale: it counts as
 *          missing); fill the measurements; fault on a drive missing for K periods, an EMCY,
 *          a drive in fault or out of operation enabled, bus-off or error-passive.
 *   write: one RPDO per drive with the command in uV; the drive applies it at the next SYNC.
 *          Its controlword: enable operation (0x0F) while running; shutdown (0x06) while the
 *          loop stops, so the drives leave operation enabled in-band while SYNC still runs
 *          and no watchdog can trip on the silence after the last RPDO; the fault-reset walk
 *          while recover() runs.
 *   recover: the CiA 402 fault reset, driven by each drive's statusword (see bl_can_recover).
 * read() does not fault on the states it commanded itself: ready to switch on / switched on
 * while stopping, and the walk's states while recovering.  It still faults on a missing or
 * stale TPDO, an EMCY, a drive in fault, bus-off and the rest.
 * All of it is RT-safe: non-blocking I/O, the only wait a poll() bounded by wait_ns.
 * One file over 400 lines: read, write, recover and attach share the driver's private state
 * and frame helpers, which nothing else may see.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <linux/can.h>
#include <linux/can/error.h>
#include <math.h>
#include <poll.h>
#include <string.h>
#include <sys/socket.h>
#include <unistd.h>

#include "can_driver.h"
#include "cia402.h"
#include "rt.h"

#define COB_SYNC 0x080u
#define COB_EMCY 0x080u
#define COB_TPDO1 0x180u
#define COB_RPDO1 0x200u

/* Record a cause for this period (the first cause is kept).  RT-safe. */
static void fault(bl_can_driver *c, int kind, int node, uint32_t code)
{
    if (!c->fault_kind) { /* keep the first cause: it is the one that explains the rest */
        c->fault_kind = kind;
        c->fault_node = node;
        c->fault_code = code;
        atomic_store_explicit(&c->fault_pub, BL_CAN_FAULT_PUB(kind, node, code),
                              memory_order_relaxed);
    }
    c->fault_now = 1;
}

/* Which side and joint a node id is.  RT-safe: at most 2 x 16 compares. */
static int find_drive(const bl_can_driver *c, uint32_t node, int *side, int *joint)
{
    int s, j;
    for (s = 0; s < 2; s++)
        for (j = 0; j < c->n_joints; j++)
            if ((uint32_t)c->node[s][j] == node) {
                *side = s;
                *joint = j;
                return 1;
            }
    return 0;
}

/* One received frame.  after_sync: it arrived after this period's SYNC (a TPDO must also
 * echo this SYNC's counter to be fresh).  RT-safe. */
static void handle(bl_can_driver *c, const struct can_frame *f, int after_sync)
{
    uint32_t id;
    int side, joint;
    BL_BUMP(c->frames_rx);
    if (f->can_id & CAN_ERR_FLAG) {
        if (f->can_id & CAN_ERR_BUSOFF)
            fault(c, BL_CAN_BUS_OFF, 0, f->can_id);
        if ((f->can_id & CAN_ERR_CRTL) &&
            (f->data[1] & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE)))
            fault(c, BL_CAN_ERROR_PASSIVE, 0, f->data[1]);
        return;
    }
    if (f->can_id & (CAN_EFF_FLAG | CAN_RTR_FLAG)) {
        BL_BUMP(c->malformed); /* nothing of ours is extended or remote */
        return;
    }
    id = f->can_id & CAN_SFF_MASK;
    if (id > COB_TPDO1 && id <= COB_TPDO1 + 0x7F && find_drive(c, id - COB_TPDO1, &side, &joint)) {
        uint16_t sw;
        uint32_t word;
        int16_t force;
        if (f->can_dlc != 8) {
            BL_BUMP(c->malformed); /* counted and ignored: never trusted, never a crash */
            return;
        }
        memcpy(&sw, f->data, 2);
        memcpy(&word, f->data + 2, 4);
        memcpy(&force, f->data + 6, 2);
        if (!after_sync || (uint8_t)(word >> BL_CAN_ENCODER_BITS) != c->sync_counter) {
            /* an answer to an older SYNC: a sample from the past, whenever it arrived */
            BL_BUMP(c->stale);
            c->stale_run[side][joint] = 1;
            return;
        }
        c->fresh[side][joint] = 1;
        c->statusword[side][joint] = sw;
        c->reg[side][joint] = word & BL_CAN_ENCODER_MASK;
        c->force_raw[side][joint] = force;
        return;
    }
    if (id > COB_EMCY && id <= COB_EMCY + 0x7F && find_drive(c, id - COB_EMCY, &side, &joint)) {
        uint16_t code = 0;
        if (f->can_dlc >= 2)
            memcpy(&code, f->data, 2);
        BL_BUMP(c->emcy);
        if (code != 0) /* 0x0000 is "error reset / no error" */
            fault(c, BL_CAN_EMCY, (int)(id - COB_EMCY), code);
        return;
    }
    /* SYNC echoes, other nodes' RPDOs, heartbeats, SDO: not the loop's business */
    BL_BUMP(c->other);
}

/* At most this many frames per drain: the virtual bus has no bit rate, so a flooding peer
 * could otherwise hold the loop's thread here past its period.  What is left waits in the
 * socket for the next drain (a TPDO among it is told stale by its SYNC-counter echo). */
#define BL_CAN_DRAIN_MAX 256

/* What has arrived, up to BL_CAN_DRAIN_MAX frames.  Returns 0, or -1 when the bus is gone
 * (end of stream: the virtual bus's hub died; or a receive error such as ENETDOWN on
 * SocketCAN).  RT-safe. */
static int drain(bl_can_driver *c, int after_sync)
{
    struct can_frame f;
    ssize_t n;
    int left = BL_CAN_DRAIN_MAX;
    while (left-- > 0 && (n = recv(c->fd, &f, sizeof f, MSG_DONTWAIT)) > 0) {
        if ((size_t)n != sizeof f) {
            BL_BUMP(c->malformed);
            continue;
        }
        handle(c, &f, after_sync);
    }
    if (left < 0)
        return 0; /* the cap, not the end of what is queued */
    if (n == 0) {
        fault(c, BL_CAN_BUS_GONE, 0, 0);
        return -1;
    }
    if (errno != EAGAIN && errno != EWOULDBLOCK && errno != EINTR) {
        fault(c, BL_CAN_BUS_GONE, 0, (uint32_t)errno);
        return -1;
    }
    return 0;
}

/* A drive given up on (missing for the limit) is waited for too, but only this long: its
 * late answers would otherwise always be drained as stale at the next period, it could never
 * be seen fresh again, and no reset could clear its fault; yet in lock-step, where the wait
 * for a live drive is can.lockstep_timeout (seconds), a dead node must not cost that every
 * period.  A drive that answers at all answers well within it. */
#define BL_CAN_GIVEN_UP_WAIT_NS 2000000LL

/* Every drive has answered this period's SYNC; with given_up 0, every drive not given up
 * on.  RT-safe. */
static int all_fresh(const bl_can_driver *c, int given_up)
{
    int s, j;
    for (s = 0; s < 2; s++)
        for (j = 0; j < c->n_joints; j++)
            if (!c->fresh[s][j] && (given_up || c->missing[s][j] < c->missing_limit))
                return 0;
    return 1;
}

/* One frame out, non-blocking: a full socket buffer counts a tx error, never waits.
 * RT-safe. */
static void send_frame(bl_can_driver *c, uint32_t id, const void *data, int dlc)
{
    struct can_frame f;
    memset(&f, 0, sizeof f);
    f.can_id = id;
    f.can_dlc = (uint8_t)dlc;
    memcpy(f.data, data, (size_t)dlc);
    /* MSG_NOSIGNAL: a dead peer (the hub) is an EPIPE to count, never a SIGPIPE */
    if (send(c->fd, &f, sizeof f, MSG_DONTWAIT | MSG_NOSIGNAL) != (ssize_t)sizeof f) {
        BL_BUMP(c->tx_errors);
        if (errno != EAGAIN && errno != EWOULDBLOCK && errno != ENOBUFS)
            fault(c, BL_CAN_TX_ERROR, 0, (uint32_t)errno);
    } else {
        BL_BUMP(c->frames_tx);
    }
}

/* A recovery walk is under way: recover() was called in this period or the last one (the
 * loop calls it after read(), so read() sees the previous period's call).  RT-safe. */
static int recovering(const bl_can_driver *c, const bl_loop *L)
{
    return c->recovering && (L->k == c->recover_k || L->k == c->recover_k + 1);
}

/* May a drive that is not in operation enabled (and not in fault) be so in this period,
 * because the driver itself told it to leave?  RT-safe. */
static int commanded_state(const bl_can_driver *c, const bl_loop *L, uint16_t sw)
{
    uint16_t st = sw & BL_402_SW_STATE_MASK;
    int walk = st == BL_402_SW_READY_TO_SWITCH_ON || st == BL_402_SW_SWITCHED_ON;
    if (L->zero_command || (c->recovering && !recovering(c, L))) /* shutdown was sent */
        return walk;
    if (recovering(c, L))
        return walk || (sw & BL_402_SW_SOD_MASK) == BL_402_SW_SWITCH_ON_DISABLED;
    return 0;
}

/* read: see the file comment.  RT-safe. */
int bl_can_read(bl_driver *d, bl_loop *L, double t)
{
    bl_can_driver *c = (bl_can_driver *)d->ctx;
    int s, j;
    uint8_t counter = bl_sync_counter(L->k);
    int64_t deadline, given_up_deadline;
    int gone;
    (void)t;
    c->fault_now = 0;
    gone = drain(c, 0);
    memset(c->fresh, 0, sizeof c->fresh);
    c->sync_counter = counter;
    send_frame(c, COB_SYNC, &counter, 1);
    {
        int64_t now = bl_now_ns();
        deadline = now + c->wait_ns;
        given_up_deadline =
            now + (c->wait_ns < BL_CAN_GIVEN_UP_WAIT_NS ? c->wait_ns : BL_CAN_GIVEN_UP_WAIT_NS);
    }
    while (!gone && !all_fresh(c, 1)) { /* a dead bus answers poll() at once: no spinning on it */
        struct pollfd pfd = {c->fd, POLLIN, 0};
        int64_t now = bl_now_ns();
        int64_t left = (all_fresh(c, 0) ? given_up_deadline : deadline) - now;
        struct timespec ts;
        if (left <= 0)
            break;
        ts.tv_sec = (time_t)(left / 1000000000LL);
        ts.tv_nsec = (long)(left % 1000000000LL);
        if (ppoll(&pfd, 1, &ts, NULL) > 0)
            gone = drain(c, 1);
    }
    for (s = 0; s < 2; s++) {
        for (j = 0; j < c->n_joints; j++) {
            bl_measurement *m = &L->meas[s][j];
            uint16_t sw = c->statusword[s][j];
            if (c->fresh[s][j]) {
                c->missing[s][j] = 0;
                c->stale_run[s][j] = 0;
            } else if (++c->missing[s][j] >= c->missing_limit) {
                fault(c, c->stale_run[s][j] ? BL_CAN_TPDO_STALE : BL_CAN_TPDO_MISSING,
                      c->node[s][j], (uint32_t)c->missing[s][j]);
            }
            if (c->have_seen[s][j] || c->fresh[s][j]) {
                c->have_seen[s][j] = 1;
                if (sw & BL_402_SW_FAULT)
                    fault(c, BL_CAN_DRIVE_FAULT, c->node[s][j], sw);
                else if ((sw & BL_402_SW_STATE_MASK) != BL_402_SW_OPERATION_ENABLED &&
                         !commanded_state(c, L, sw))
                    fault(c, BL_CAN_NOT_ENABLED, c->node[s][j], sw);
            }
            /* the last values a drive sent stand in until it answers again */
            m->enc_reg = c->reg[s][j];
            m->force_v = (double)c->force_raw[s][j] / BL_WIRE_FORCE_STEPS_PER_N;
            m->q_ideal = NAN;
            m->v_true = NAN; /* velocity `exact` is refused for this driver */
            m->q_true = NAN;
            m->f_ext = NAN;
            m->f_star = NAN;
        }
    }
    BL_BUMP(c->periods);
    c->read_fault = c->fault_now;
    return c->fault_now;
}

/* write: one RPDO per drive.  RT-safe. */
int bl_can_write(bl_driver *d, bl_loop *L, double t)
{
    bl_can_driver *c = (bl_can_driver *)d->ctx;
    int s, j, walk = recovering(c, L);
    /* a walk the loop gave up on (its reset window ran out, or an e-stop came during it):
     * enable operation would take a drive the walk left in switched on straight to operation
     * enabled without the walk, so every drive is held in shutdown until a new reset walks
     * them up again */
    int abandoned = c->recovering && !walk;
    uint8_t counter = bl_sync_counter(L->k);
    (void)t;
    c->fault_now = 0;
    for (s = 0; s < 2; s++) {
        for (j = 0; j < c->n_joints; j++) {
            uint8_t data[8] = {0};
            uint16_t cw = (L->zero_command || abandoned) ? BL_402_CMD_SHUTDOWN
                          : walk                         ? c->cw_recover[s][j]
                                                         : BL_402_CMD_ENABLE_OPERATION;
            /* zero while stopping or walking, whatever the loop holds (it holds zero too) */
            double uv =
                (L->zero_command || walk || abandoned)
                    ? 0.0
                    : nearbyint(bl_wire_command(L->command[s][j]) * BL_WIRE_COMMAND_STEPS_PER_V);
            /* bl_wire_command already clamps; this keeps the cast defined whatever it gets */
            int32_t cmd = (int32_t)(uv > BL_WIRE_COMMAND_MAX_STEPS    ? BL_WIRE_COMMAND_MAX_STEPS
                                    : uv < -BL_WIRE_COMMAND_MAX_STEPS ? -BL_WIRE_COMMAND_MAX_STEPS
                                                                      : uv);
            memcpy(data, &cw, 2);
            memcpy(data + 2, &cmd, 4);
            data[6] = counter;
            send_frame(c, COB_RPDO1 + (uint32_t)c->node[s][j], data, 8);
        }
    }
    return c->fault_now;
}

/* Zero command to every drive, with shutdown: after the loop there is no SYNC to act on it,
 * but a drive that takes it over anyway (or the 3+4 shortcut of CiA 402 some drives allow
 * from 0x0F) must not be re-enabled by the loop's last frame.  RT-safe. */
void bl_can_safe_stop(bl_driver *d, bl_loop *L)
{
    bl_can_driver *c = (bl_can_driver *)d->ctx;
    int s, j;
    uint8_t counter = L->k ? bl_sync_counter(L->k - 1u) : 0u;
    for (s = 0; s < 2; s++)
        for (j = 0; j < L->p.n_joints; j++) {
            uint8_t data[8] = {0};
            uint16_t cw = BL_402_CMD_SHUTDOWN;
            memcpy(data, &cw, 2);
            data[6] = counter;
            send_frame(c, COB_RPDO1 + (uint32_t)c->node[s][j], data, 8);
        }
}

/* recover: one step of the CiA 402 fault reset, per drive, from its statusword as read in
 * this period (the loop calls it after read(), see bilateral_rt.h):
 *   fault                -> 0x0080, a rising edge (0x0000 first when bit 7 was just high, so
 *                           a drive whose cause persisted sees a new edge two periods on);
 *   switch on disabled   -> shutdown 0x06;  ready to switch on -> switch on 0x07;
 *   switched on          -> enable operation 0x0F;  operation enabled -> 0x0F, done;
 *   quick stop active and anything else -> disable voltage 0x00 (to switch on disabled);
 *   no fresh TPDO        -> repeat the last controlword.
 * Each command goes out in this period's RPDO (write()), acts at the next SYNC, and the TPDO
 * that answers that SYNC says where the drive is, so no state is ever skipped.  The loop
 * bounds the walk (reset_periods).  Returns 0 once every drive is in operation enabled, as
 * read fresh in this period, and read() found no cause in it: then the driver's latched cause
 * is forgotten, so a later fault is reported as its own.  Nonzero otherwise.  RT-safe. */
int bl_can_recover(bl_driver *d, bl_loop *L)
{
    bl_can_driver *c = (bl_can_driver *)d->ctx;
    int s, j, ready = 1;
    if (!(c->recovering && L->k == c->recover_k + 1)) {
        /* a new request: start from what the drives were last sent */
        for (s = 0; s < 2; s++)
            for (j = 0; j < c->n_joints; j++)
                c->cw_recover[s][j] = BL_402_CMD_ENABLE_OPERATION;
    }
    c->recovering = 1;
    c->recover_k = L->k;
    for (s = 0; s < 2; s++) {
        for (j = 0; j < c->n_joints; j++) {
            uint16_t sw = c->statusword[s][j];
            uint16_t *cw = &c->cw_recover[s][j];
            if (!c->fresh[s][j]) {
                ready = 0;
            } else {
                int r = bl_cia402_walk(sw, cw);
                if (r == BL_402_WALK_RESET_SENT)
                    BL_BUMP(c->fault_resets_sent);
                ready &= r == BL_402_WALK_ENABLED;
            }
        }
    }
    if (!ready || c->read_fault)
        return 1;
    c->recovering = 0;
    BL_BUMP(c->recoveries);
    c->fault_kind = BL_CAN_OK;
    c->fault_node = 0;
    c->fault_code = 0;
    atomic_store_explicit(&c->fault_pub, 0, memory_order_relaxed);
    return 0;
}

/* Not RT-safe (called once before the loop runs). */
void bl_can_attach(bl_loop *L, bl_can_driver *c)
{
    c->n_joints = L->p.n_joints;
    L->drv.ctx = c;
    L->drv.read = bl_can_read;
    L->drv.write = bl_can_write;
    L->drv.safe_stop = bl_can_safe_stop;
    L->drv.recover = bl_can_recover;
}
