/* can_driver.c - the `can` driver of the loop: CANopen frames on a CAN socket's fd.
 *
 * python-can opens the bus (SocketCAN, or the project's virtual bus) and sets its receive
 * filters; this driver then reads and writes Linux `struct can_frame`s on that bus's file
 * descriptor with no Python per frame.  The frame layout is the one of
 * src/bilateral/can/protocol.py (checked by tests/test_protocol.py).
 *
 * Per period (read, then the controller, then write):
 *   read:  drain what arrived since last period (late TPDOs count as stale, EMCY and error
 *          frames act at once), send SYNC, then wait - bounded by wait_ns - for each drive's
 *          TPDO; fill the measurements; fault on a drive missing for K periods, an EMCY, a
 *          drive in fault or out of operation enabled, bus-off or error-passive.
 *   write: one RPDO per drive with the command in uV; the drive applies it at the next SYNC.
 * All of it is RT-safe: non-blocking I/O, the only wait a poll() bounded by wait_ns.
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
#include "rt.h"

#define COB_SYNC 0x080u
#define COB_EMCY 0x080u
#define COB_TPDO1 0x180u
#define COB_RPDO1 0x200u
#define CW_ENABLE_OPERATION 0x000Fu
#define SW_STATE_MASK 0x006Fu
#define SW_OPERATION_ENABLED 0x0027u
#define SW_FAULT 0x0008u

static void fault(bl_can_driver *c, int kind, int node, uint32_t code)
{
    if (!c->fault_kind) { /* keep the first cause: it is the one that explains the rest */
        c->fault_kind = kind;
        c->fault_node = node;
        c->fault_code = code;
    }
    c->fault_now = 1;
}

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

/* One received frame.  fresh: it arrived after this period's SYNC.  RT-safe. */
static void handle(bl_can_driver *c, const struct can_frame *f, int fresh)
{
    uint32_t id;
    int side, joint;
    c->frames_rx++;
    if (f->can_id & CAN_ERR_FLAG) {
        if (f->can_id & CAN_ERR_BUSOFF)
            fault(c, BL_CAN_BUS_OFF, 0, f->can_id);
        if ((f->can_id & CAN_ERR_CRTL) &&
            (f->data[1] & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE)))
            fault(c, BL_CAN_ERROR_PASSIVE, 0, f->data[1]);
        return;
    }
    if (f->can_id & (CAN_EFF_FLAG | CAN_RTR_FLAG)) {
        c->malformed++; /* nothing of ours is extended or remote */
        return;
    }
    id = f->can_id & CAN_SFF_MASK;
    if (id > COB_TPDO1 && id <= COB_TPDO1 + 0x7F && find_drive(c, id - COB_TPDO1, &side, &joint)) {
        uint16_t sw;
        uint32_t reg;
        int16_t force;
        if (f->can_dlc != 8) {
            c->malformed++; /* counted and ignored: never trusted, never a crash */
            return;
        }
        memcpy(&sw, f->data, 2);
        memcpy(&reg, f->data + 2, 4);
        memcpy(&force, f->data + 6, 2);
        if (!fresh) {
            c->stale++;
            return;
        }
        c->fresh[side][joint] = 1;
        c->statusword[side][joint] = sw;
        c->reg[side][joint] = reg;
        c->force_raw[side][joint] = force;
        return;
    }
    if (id > COB_EMCY && id <= COB_EMCY + 0x7F && find_drive(c, id - COB_EMCY, &side, &joint)) {
        uint16_t code = 0;
        if (f->can_dlc >= 2)
            memcpy(&code, f->data, 2);
        c->emcy++;
        if (code != 0) /* 0x0000 is "error reset / no error" */
            fault(c, BL_CAN_EMCY, (int)(id - COB_EMCY), code);
        return;
    }
    /* SYNC echoes, other nodes' RPDOs, heartbeats, SDO: not the loop's business */
    c->other++;
}

static void drain(bl_can_driver *c, int fresh)
{
    struct can_frame f;
    ssize_t n;
    while ((n = recv(c->fd, &f, sizeof f, MSG_DONTWAIT)) > 0) {
        if ((size_t)n != sizeof f) {
            c->malformed++;
            continue;
        }
        handle(c, &f, fresh);
    }
    if (n == 0) /* end of stream: the bus went away (the virtual bus's hub died) */
        fault(c, BL_CAN_BUS_GONE, 0, 0);
}

/* Every drive that is still answering has answered.  A drive already given up on (missing
 * for the limit) is not waited for again: a dead node must not cost the wait every period. */
static int all_fresh(const bl_can_driver *c)
{
    int s, j;
    for (s = 0; s < 2; s++)
        for (j = 0; j < c->n_joints; j++)
            if (!c->fresh[s][j] && c->missing[s][j] < c->missing_limit)
                return 0;
    return 1;
}

static void send_frame(bl_can_driver *c, uint32_t id, const void *data, int dlc)
{
    struct can_frame f;
    memset(&f, 0, sizeof f);
    f.can_id = id;
    f.can_dlc = (uint8_t)dlc;
    memcpy(f.data, data, (size_t)dlc);
    if (send(c->fd, &f, sizeof f, MSG_DONTWAIT) != (ssize_t)sizeof f) {
        c->tx_errors++;
        if (errno != EAGAIN && errno != EWOULDBLOCK && errno != ENOBUFS)
            fault(c, BL_CAN_TX_ERROR, 0, (uint32_t)errno);
    } else {
        c->frames_tx++;
    }
}

/* read: see the file comment.  RT-safe. */
int bl_can_read(bl_driver *d, bl_loop *L, double t)
{
    bl_can_driver *c = (bl_can_driver *)d->ctx;
    int s, j;
    uint8_t counter = (uint8_t)(L->k % 240u + 1u);
    int64_t deadline;
    (void)t;
    c->fault_now = 0;
    drain(c, 0);
    memset(c->fresh, 0, sizeof c->fresh);
    send_frame(c, COB_SYNC, &counter, 1);
    deadline = bl_now_ns() + c->wait_ns;
    while (!all_fresh(c)) {
        struct pollfd pfd = {c->fd, POLLIN, 0};
        int64_t left = deadline - bl_now_ns();
        struct timespec ts;
        if (left <= 0)
            break;
        ts.tv_sec = (time_t)(left / 1000000000LL);
        ts.tv_nsec = (long)(left % 1000000000LL);
        if (ppoll(&pfd, 1, &ts, NULL) > 0)
            drain(c, 1);
    }
    for (s = 0; s < 2; s++) {
        for (j = 0; j < c->n_joints; j++) {
            bl_measurement *m = &L->meas[s][j];
            uint16_t sw = c->statusword[s][j];
            if (c->fresh[s][j]) {
                c->missing[s][j] = 0;
            } else if (++c->missing[s][j] >= c->missing_limit) {
                fault(c, BL_CAN_TPDO_MISSING, c->node[s][j], (uint32_t)c->missing[s][j]);
            }
            if (c->have_seen[s][j] || c->fresh[s][j]) {
                c->have_seen[s][j] = 1;
                if (sw & SW_FAULT)
                    fault(c, BL_CAN_DRIVE_FAULT, c->node[s][j], sw);
                else if ((sw & SW_STATE_MASK) != SW_OPERATION_ENABLED)
                    fault(c, BL_CAN_NOT_ENABLED, c->node[s][j], sw);
            }
            /* the last values a drive sent stand in until it answers again */
            m->enc_reg = c->reg[s][j];
            m->force_v = (double)c->force_raw[s][j] / 1000.0;
            m->q_ideal = NAN;
            m->v_true = NAN; /* velocity `exact` is refused for this driver */
            m->q_true = NAN;
            m->f_ext = NAN;
            m->f_star = NAN;
        }
    }
    c->periods++;
    return c->fault_now;
}

/* write: one RPDO per drive.  RT-safe. */
int bl_can_write(bl_driver *d, bl_loop *L, double t)
{
    bl_can_driver *c = (bl_can_driver *)d->ctx;
    int s, j;
    uint8_t counter = (uint8_t)(L->k % 240u + 1u);
    (void)t;
    c->fault_now = 0;
    for (s = 0; s < 2; s++) {
        for (j = 0; j < c->n_joints; j++) {
            uint8_t data[8] = {0};
            uint16_t cw = CW_ENABLE_OPERATION;
            double uv = nearbyint(bl_wire_command(L->command[s][j]) * 1e6);
            int32_t cmd = (int32_t)(uv > 2147483647.0 ? 2147483647.0 : uv < -2147483647.0 ? -2147483647.0 : uv);
            memcpy(data, &cw, 2);
            memcpy(data + 2, &cmd, 4);
            data[6] = counter;
            send_frame(c, COB_RPDO1 + (uint32_t)c->node[s][j], data, 8);
        }
    }
    return c->fault_now;
}

/* Zero command to every drive.  RT-safe. */
void bl_can_safe_stop(bl_driver *d, bl_loop *L)
{
    bl_can_driver *c = (bl_can_driver *)d->ctx;
    int s, j;
    for (s = 0; s < 2; s++)
        for (j = 0; j < L->p.n_joints; j++) {
            uint8_t data[8] = {0};
            uint16_t cw = CW_ENABLE_OPERATION;
            memcpy(data, &cw, 2);
            send_frame(c, COB_RPDO1 + (uint32_t)c->node[s][j], data, 8);
        }
}

/* Not RT-safe (called once before the loop runs). */
void bl_can_attach(bl_loop *L, bl_can_driver *c)
{
    c->n_joints = L->p.n_joints;
    L->drv.ctx = c;
    L->drv.read = bl_can_read;
    L->drv.write = bl_can_write;
    L->drv.safe_stop = bl_can_safe_stop;
}
