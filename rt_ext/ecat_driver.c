/* ecat_driver.c - the `ethercat` driver of the loop: one EtherCAT frame per period on the
 * loop's own AF_PACKET socket.
 *
 * pysoem (src/bilateral/bus/ethercat/master.py) scans the bus, configures the slaves, maps
 * their FMMUs onto the process image of ecat_driver.h and brings them to OP; this driver then
 * sends and receives raw Ethernet frames with no Python per frame.  pysoem keeps its own
 * socket open for acyclic diagnostics: SOEM's frames carry datagram indices 0..15 and this
 * driver's BL_ECAT_CYCLIC_INDEX, so each side ignores the other's (counted here as foreign).
 *
 * The frame, one per period: LRW over the whole image at BL_ECAT_LOGICAL_BASE; FPRD of one
 * slave's AL status and code (0x0130, a different slave each period, so each is read every
 * n_slaves periods); with DC, FRMW of the reference clock's system time (0x0910), which
 * every other clock latches.  Its source MAC carries a 16-bit tag, so a frame that comes back
 * after its period is told from this period's (ESCs change only bit 1 of its first byte).
 *
 * Per period (read, then the controller, then write):
 *   read:  discard what came since the last period (late frames, others' frames), send the
 *          frame (with the outputs write() put in it), wait - bounded by wait_ns - for it to
 *          come back; check the LRW working counter (expected_wkc) and take the inputs; fault
 *          on a WKC short or the frame lost for wkc_missing_limit periods, the link down, a
 *          slave not in OP, a drive in fault or out of operation enabled.
 *   write: controlword and command (uV, the CAN wire's scaling) into the image; the drive
 *          applies the command at the next frame (synchronous mode: actuation next_sample).
 *          The controlword is the can driver's: 0x0F running, 0x06 stopping, the fault-reset
 *          walk while recover() runs.
 *   recover: the CiA 402 fault reset from each drive's statusword, as the can driver's.
 * All of it is RT-safe: non-blocking I/O, the only wait a ppoll() bounded by wait_ns.
 * One file over 400 lines: read, write, recover, the set-up's exchange and attach share the
 * frame's layout and its private helpers, which nothing else may see (as can_driver.c).
 */
#define _GNU_SOURCE
#include <arpa/inet.h>
#include <errno.h>
#include <linux/if_ether.h>
#include <linux/if_packet.h>
#include <math.h>
#include <net/if.h>
#include <poll.h>
#include <string.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <unistd.h>

#include "byte_order.h"
#include "can_driver.h" /* BL_BUMP */
#include "ecat_driver.h"
#include "cia402.h"
#include "rt.h"

#define ETH_HDR 14
#define ECAT_HDR 2
#define DG_HDR 10 /* cmd, idx, address (4), length|flags (2), irq (2) */
#define DG_WKC 2
#define DG_MORE 0x8000u
#define MIN_FRAME 60
#define AL_BYTES 6
#define DC_BYTES 8
#define EMCY_BYTES 10 /* a CoE EMCY's mailbox length: CoE header, code, register, 5 bytes */
#define DRAIN_MAX 64  /* frames discarded per period at most: a flood cannot hold the loop */
/* the source MAC: locally administered, "BLC", then the frame's tag */
static const uint8_t SRC_PREFIX[4] = {0x02, 0x42, 0x4C, 0x43};

/* Record a cause for this period.  The first is kept, except that a slave out of OP replaces
 * a working-counter cause (it is why the counter fell short).  RT-safe. */
static void fault(bl_ecat_driver *c, int kind, int slave, uint32_t code)
{
    int wkc_kind = c->fault_kind == BL_ECAT_WKC_SHORT || c->fault_kind == BL_ECAT_FRAME_LOST;
    if (!c->fault_kind || (kind == BL_ECAT_NOT_OP && wkc_kind)) {
        c->fault_kind = kind;
        c->fault_slave = slave;
        c->fault_code = code;
        atomic_store_explicit(&c->fault_pub, BL_CAN_FAULT_PUB(kind, slave, code),
                              memory_order_relaxed);
    }
    c->fault_now = 1;
}

/* One datagram header at p (the frame's layout, at attach).  RT-safe: plain stores. */
static void put_header(uint8_t *p, uint8_t cmd, uint32_t address, int len)
{
    p[0] = cmd;
    p[1] = BL_ECAT_CYCLIC_INDEX;
    bl_put32(p + 2, address);
    bl_put16(p + 6, (uint32_t)len);
    bl_put16(p + 8, 0);
}

/* Lay out one more datagram at off, flagging the one before it as followed by another.
 * Returns the offset after it.  Not RT-safe (attach). */
static int append(uint8_t *f, int *last, int off, uint8_t cmd, uint32_t address, int len)
{
    if (*last)
        bl_put16(f + *last + 6, bl_get16(f + *last + 6) | DG_MORE);
    put_header(f + off, cmd, address, len);
    *last = off;
    return off + DG_HDR + len + DG_WKC;
}

/* The frame's fixed layout: LRW, the AL status read, the mailbox watch's peek and release
 * (when the set-up gave the mailboxes), the DC time.  Not RT-safe (attach). */
static void build_frame(bl_ecat_driver *c)
{
    uint8_t *f = c->tx;
    int off = ETH_HDR + ECAT_HDR, last = 0, p, watch = 0;
    memset(c->tx, 0, sizeof c->tx);
    memset(f, 0xFF, 6); /* broadcast, as every EtherCAT master sends */
    memcpy(f + 6, SRC_PREFIX, sizeof SRC_PREFIX);
    f[12] = (uint8_t)(BL_ECAT_ETHERTYPE >> 8);
    f[13] = (uint8_t)BL_ECAT_ETHERTYPE;
    c->img_len = c->n_slaves * (BL_ECAT_RX_BYTES + BL_ECAT_TX_BYTES);
    c->off_lrw = off;
    off = append(f, &last, off, BL_ECAT_CMD_LRW, BL_ECAT_LOGICAL_BASE, c->img_len);
    c->off_al = off;
    off = append(f, &last, off, BL_ECAT_CMD_FPRD,
                 (uint32_t)c->station[0] | BL_ECAT_REG_AL_STATUS << 16, AL_BYTES);
    for (p = 0; p < c->n_slaves; p++)
        watch |= c->mbx_len[p] != 0;
    c->off_peek = c->off_release = 0;
    c->release_slave = -1;
    if (watch) {
        /* both start as NOP (passed on untouched): cycle() addresses them each period */
        c->off_peek = off;
        off = append(f, &last, off, BL_ECAT_CMD_NOP, 0, BL_ECAT_MBX_PEEK);
        c->off_release = off;
        off = append(f, &last, off, BL_ECAT_CMD_NOP, 0, 1);
    }
    c->off_dc = 0;
    if (c->dc) {
        c->off_dc = off;
        off = append(f, &last, off, BL_ECAT_CMD_FRMW,
                     (uint32_t)c->ref_station | (uint32_t)BL_ECAT_REG_DC_SYSTIME << 16, DC_BYTES);
    }
    /* EtherCAT header: datagrams' length, type 1 (EtherCAT commands) */
    bl_put16(f + ETH_HDR, (uint32_t)(off - ETH_HDR - ECAT_HDR) | 1u << 12);
    c->tx_len = off < MIN_FRAME ? MIN_FRAME : off;
    c->expected_wkc = (uint16_t)(3 * c->n_slaves);
    /* every drive's RxPDO: enable operation with zero command until write() says otherwise
     * (the set-up hands over drives it has enabled; the first frame must not disable them) */
    for (p = 0; p < c->n_slaves; p++)
        bl_put16(f + c->off_lrw + DG_HDR + p * BL_ECAT_RX_BYTES + BL_ECAT_RX_CONTROLWORD,
                 BL_402_CMD_ENABLE_OPERATION);
}

int bl_ecat_open(bl_ecat_driver *c, const char *ifname)
{
    struct ifreq ifr;
    struct sockaddr_ll sll;
    int fd, one = 1;
    c->fd = -1;
    c->is_open = 0;
    if (strlen(ifname) >= sizeof ifr.ifr_name || strlen(ifname) >= sizeof c->ifname)
        return ENAMETOOLONG;
    if (c->n_slaves < 1 || c->n_slaves > BL_ECAT_MAX_SLAVES)
        return EINVAL;
    fd = socket(AF_PACKET, SOCK_RAW | SOCK_NONBLOCK | SOCK_CLOEXEC, htons(BL_ECAT_ETHERTYPE));
    if (fd < 0)
        return errno;
    memset(&ifr, 0, sizeof ifr);
    strcpy(ifr.ifr_name, ifname);
    if (ioctl(fd, SIOCGIFINDEX, &ifr) < 0) {
        int e = errno;
        close(fd);
        return e;
    }
    memset(&sll, 0, sizeof sll);
    sll.sll_family = AF_PACKET;
    sll.sll_protocol = htons(BL_ECAT_ETHERTYPE);
    sll.sll_ifindex = ifr.ifr_ifindex;
    if (bind(fd, (struct sockaddr *)&sll, sizeof sll) < 0) {
        int e = errno;
        close(fd);
        return e;
    }
#ifdef PACKET_IGNORE_OUTGOING
    /* our own frames would otherwise come back to us as they leave; read() also drops them by
     * their packet type where the kernel has no such option */
    (void)setsockopt(fd, SOL_PACKET, PACKET_IGNORE_OUTGOING, &one, sizeof one);
#else
    (void)one;
#endif
    c->fd = fd;
    c->is_open = 1;
    c->ifindex = ifr.ifr_ifindex;
    strcpy(c->ifname, ifname);
    build_frame(c);
    return 0;
}

void bl_ecat_close(bl_ecat_driver *c)
{
    if (c->is_open)
        close(c->fd);
    c->is_open = 0;
    c->fd = -1;
}

/* The interface is up with a carrier.  RT-safe: one ioctl, no allocation. */
static int link_up(const bl_ecat_driver *c)
{
    struct ifreq ifr;
    memset(&ifr, 0, sizeof ifr);
    memcpy(ifr.ifr_name, c->ifname,
           sizeof c->ifname < sizeof ifr.ifr_name ? sizeof c->ifname : sizeof ifr.ifr_name);
    ifr.ifr_name[sizeof ifr.ifr_name - 1] = 0;
    if (ioctl(c->fd, SIOCGIFFLAGS, &ifr) < 0)
        return 0;
    return (ifr.ifr_flags & IFF_UP) && (ifr.ifr_flags & IFF_RUNNING);
}

enum { RX_NONE, RX_OURS, RX_LATE };

/* What a received frame of n bytes is: this period's (RX_OURS), ours from an earlier period
 * (RX_LATE), or none of ours (RX_NONE, counted foreign or malformed).  RT-safe. */
static int classify(bl_ecat_driver *c, int n)
{
    const uint8_t *f = c->rx;
    int dgs = c->tx_len; /* the datagrams must be all there: at least our frame's length */
    if (n < ETH_HDR + ECAT_HDR + DG_HDR || f[12] != (uint8_t)(BL_ECAT_ETHERTYPE >> 8) ||
        f[13] != (uint8_t)BL_ECAT_ETHERTYPE || (bl_get16(f + ETH_HDR) >> 12) != 1 ||
        f[c->off_lrw + 1] != BL_ECAT_CYCLIC_INDEX ||
        memcmp(f + 7, SRC_PREFIX + 1, sizeof SRC_PREFIX - 1) != 0) {
        BL_BUMP(c->foreign); /* SOEM's acyclic frames, another master's, anything else */
        return RX_NONE;
    }
    if (n < dgs || f[c->off_lrw] != BL_ECAT_CMD_LRW ||
        bl_get32(f + c->off_lrw + 2) != BL_ECAT_LOGICAL_BASE ||
        (bl_get16(f + c->off_lrw + 6) & 0x07FFu) != (uint32_t)c->img_len ||
        f[c->off_al] != BL_ECAT_CMD_FPRD || (bl_get16(f + c->off_al + 6) & 0x07FFu) != AL_BYTES ||
        (c->off_dc && f[c->off_dc] != BL_ECAT_CMD_FRMW) ||
        (c->off_peek && (f[c->off_peek] != c->tx[c->off_peek] ||
                         (bl_get16(f + c->off_peek + 6) & 0x07FFu) != BL_ECAT_MBX_PEEK ||
                         f[c->off_release] != c->tx[c->off_release]))) {
        BL_BUMP(c->malformed); /* counted and ignored: never trusted, never a crash */
        return RX_NONE;
    }
    if (f[10] != c->tx[10] || f[11] != c->tx[11]) {
        BL_BUMP(c->late);
        return RX_LATE;
    }
    return RX_OURS;
}

/* Receive at most max frames without waiting; with want, stop at this period's frame (1: it
 * is in c->rx).  Without, before the send, everything is discarded.  RT-safe. */
static int take(bl_ecat_driver *c, int max, int want)
{
    while (max-- > 0) {
        struct sockaddr_ll from;
        socklen_t fl = sizeof from;
        ssize_t n =
            recvfrom(c->fd, c->rx, sizeof c->rx, MSG_DONTWAIT, (struct sockaddr *)&from, &fl);
        if (n < 0)
            return 0;
        if (from.sll_pkttype == PACKET_OUTGOING)
            continue; /* our own frame leaving */
        BL_BUMP(c->frames_rx);
        if (classify(c, (int)n) == RX_OURS) {
            if (want)
                return 1;
            BL_BUMP(c->late); /* the last period's, back after it gave up waiting */
        }
    }
    return 0;
}

/* This frame's mailbox watch: peek at the al_next slave's mailbox, and take the EMCY the
 * last frame found, if any, by reading its buffer's last byte.  RT-safe. */
static void address_watch(bl_ecat_driver *c)
{
    uint8_t *peek = c->tx + c->off_peek, *rel = c->tx + c->off_release;
    int p = c->al_next, r = c->release_slave;
    peek[0] = c->mbx_len[p] ? BL_ECAT_CMD_FPRD : BL_ECAT_CMD_NOP;
    bl_put16(peek + 2, c->station[p]);
    bl_put16(peek + 4, c->mbx_start[p]);
    rel[0] = r >= 0 ? BL_ECAT_CMD_FPRD : BL_ECAT_CMD_NOP;
    bl_put16(rel + 2, r >= 0 ? c->station[r] : 0);
    bl_put16(rel + 4, r >= 0 ? (uint32_t)(c->mbx_start[r] + c->mbx_len[r] - 1u) : 0);
}

/* What the returned frame's mailbox watch found: an EMCY in the al_next slave's mailbox is
 * counted, published, a cause when in_loop and its code is not 0x0000 (the drive saying its
 * error was reset), and taken by the next frame.  RT-safe. */
static void take_watch(bl_ecat_driver *c, int in_loop)
{
    const uint8_t *peek = c->rx + c->off_peek, *d = peek + DG_HDR;
    if (c->rx[c->off_release] == BL_ECAT_CMD_FPRD)
        c->release_slave = -1; /* taken (or gone already: read once, never twice) */
    if (peek[0] != BL_ECAT_CMD_FPRD || bl_get16(d + BL_ECAT_MBX_PEEK) != 1)
        return; /* not read, or empty */
    if (bl_get16(d) >= EMCY_BYTES && (d[5] & 0x0F) == BL_ECAT_MBX_TYPE_COE &&
        bl_get16(d + 6) >> 12 == BL_ECAT_COE_EMERGENCY) {
        uint16_t code = bl_get16(d + 8);
        BL_BUMP(c->emcy);
        atomic_store_explicit(
            &c->emcy_last, (uint64_t)(c->al_next + 1) | (uint64_t)code << 8 | (uint64_t)d[10] << 24,
            memory_order_relaxed);
        if (code && in_loop)
            fault(c, BL_ECAT_EMCY, c->al_next + 1, (uint32_t)code | (uint32_t)d[10] << 16);
        c->release_slave = c->al_next;
    }
}

/* Send the frame and wait for it.  1: back (in c->rx), 0: not back within wait_ns, -1: not
 * sent (errno in *err).  RT-safe. */
static int cycle(bl_ecat_driver *c, int64_t wait_ns, int *err)
{
    int64_t sent, deadline;
    take(c, DRAIN_MAX, 0);
    c->seq = (uint16_t)(c->seq + 1u);
    c->tx[10] = (uint8_t)(c->seq >> 8);
    c->tx[11] = (uint8_t)c->seq;
    bl_put16(c->tx + c->off_al + 2, c->station[c->al_next]);
    if (c->off_peek)
        address_watch(c);
    sent = bl_now_ns();
    if (send(c->fd, c->tx, (size_t)c->tx_len, MSG_DONTWAIT | MSG_NOSIGNAL) != (ssize_t)c->tx_len) {
        *err = errno;
        BL_BUMP(c->tx_errors);
        return -1;
    }
    BL_BUMP(c->frames_tx);
    deadline = sent + wait_ns;
    for (;;) {
        struct pollfd pfd = {c->fd, POLLIN, 0};
        struct timespec ts;
        int64_t left = deadline - bl_now_ns();
        if (take(c, DRAIN_MAX, 1)) {
            int64_t rtt = bl_now_ns() - sent;
            atomic_store_explicit(&c->rtt_ns_last, rtt, memory_order_relaxed);
            if (rtt > atomic_load_explicit(&c->rtt_ns_max, memory_order_relaxed))
                atomic_store_explicit(&c->rtt_ns_max, rtt, memory_order_relaxed);
            return 1;
        }
        if (left <= 0)
            return 0;
        ts.tv_sec = (time_t)(left / 1000000000LL);
        ts.tv_nsec = (long)(left % 1000000000LL);
        if (ppoll(&pfd, 1, &ts, NULL) < 0 && errno != EINTR)
            return 0;
    }
}

/* The returned frame's working counter, AL status, mailbox watch and DC time; the inputs when
 * the counter is full.  Returns the LRW working counter.  RT-safe. */
static int take_inputs(bl_ecat_driver *c, int in_loop)
{
    const uint8_t *f = c->rx;
    const uint8_t *in = f + c->off_lrw + DG_HDR + c->n_slaves * BL_ECAT_RX_BYTES;
    int wkc = bl_get16(f + c->off_lrw + DG_HDR + c->img_len), s, j;
    c->last_wkc_rt = (uint16_t)wkc;
    atomic_store_explicit(&c->last_wkc, (uint64_t)wkc, memory_order_relaxed);
    if (bl_get16(f + c->off_al + DG_HDR + AL_BYTES) == 1) {
        const uint8_t *a = f + c->off_al + DG_HDR;
        atomic_store_explicit(&c->al[c->al_next],
                              (uint32_t)bl_get16(a) | (uint32_t)bl_get16(a + 4) << 16,
                              memory_order_relaxed);
    }
    if (c->off_peek)
        take_watch(c, in_loop);
    if (c->off_dc) {
        const uint8_t *d = f + c->off_dc + DG_HDR;
        atomic_store_explicit(&c->dc_time, (uint64_t)bl_get32(d) | (uint64_t)bl_get32(d + 4) << 32,
                              memory_order_relaxed);
    }
    if (wkc != c->expected_wkc)
        return wkc;
    for (s = 0; s < 2; s++)
        for (j = 0; j < c->n_joints; j++) {
            const uint8_t *t = in + (s * c->n_joints + j) * BL_ECAT_TX_BYTES;
            c->statusword[s][j] = bl_get16(t + BL_ECAT_TX_STATUSWORD);
            c->reg[s][j] = bl_get32(t + BL_ECAT_TX_POSITION) & c->reg_mask;
            c->force_raw[s][j] = (int16_t)bl_get16(t + BL_ECAT_TX_FORCE);
            c->error_code[s][j] = bl_get16(t + BL_ECAT_TX_ERROR);
            c->have[s][j] = 1;
        }
    return wkc;
}

/* A recovery walk is under way (recover() called in this period or the last).  RT-safe. */
static int recovering(const bl_ecat_driver *c, const bl_loop *L)
{
    return c->recovering && (L->k == c->recover_k || L->k == c->recover_k + 1);
}

/* May a drive not in operation enabled (and not in fault) be so, because the driver told it
 * to leave?  The can driver's rule.  RT-safe. */
static int commanded_state(const bl_ecat_driver *c, const bl_loop *L, uint16_t sw)
{
    uint16_t st = sw & BL_402_SW_STATE_MASK;
    int walk = st == BL_402_SW_READY_TO_SWITCH_ON || st == BL_402_SW_SWITCHED_ON;
    if (L->zero_command || (c->recovering && !recovering(c, L)))
        return walk;
    if (recovering(c, L))
        return walk || (sw & BL_402_SW_SOD_MASK) == BL_402_SW_SWITCH_ON_DISABLED;
    return 0;
}

int bl_ecat_read(bl_driver *d, bl_loop *L, double t)
{
    bl_ecat_driver *c = (bl_ecat_driver *)d->ctx;
    int s, j, err = 0, back, p;
    (void)t;
    c->fault_now = 0;
    c->fresh = 0;
    back = cycle(c, c->wait_ns, &err);
    if (back < 0) {
        if (err == ENETDOWN || err == ENXIO || err == ENODEV || !link_up(c))
            fault(c, BL_ECAT_LINK_DOWN, 0, (uint32_t)err);
        else if (err != EAGAIN && err != EWOULDBLOCK && err != ENOBUFS)
            fault(c, BL_ECAT_SEND_ERROR, 0, (uint32_t)err);
    }
    if (c->starting) {
        int all_op = 1;
        for (p = 0; p < c->n_slaves; p++) {
            uint32_t al = atomic_load_explicit(&c->al[p], memory_order_relaxed);
            all_op &= (al & BL_ECAT_AL_STATE_MASK) == BL_ECAT_AL_OP && !(al & BL_ECAT_AL_ERROR);
        }
        if (all_op ||
            (int64_t)atomic_load_explicit(&c->periods, memory_order_relaxed) >= c->op_grace)
            c->starting = 0; /* from now on a slave out of OP, or a short WKC, faults */
    }
    if (back > 0) {
        int wkc = take_inputs(c, 1);
        /* a slave still in SAFE-OP takes no outputs (its WKC share is 1, not 3): while the
         * slaves are being taken to OP that is expected, and the frame counts as fresh */
        c->fresh = wkc == c->expected_wkc || c->starting;
        c->last_lost = 0;
        if (!c->fresh)
            BL_BUMP(c->wkc_short);
    } else {
        c->last_lost = 1;
        if (back == 0) {
            BL_BUMP(c->lost);
            if (!link_up(c))
                fault(c, BL_ECAT_LINK_DOWN, 0, 0);
        }
    }
    if (c->fresh) {
        c->missing = 0;
    } else if (++c->missing >= c->wkc_missing_limit) {
        if (c->last_lost)
            fault(c, BL_ECAT_FRAME_LOST, 0, (uint32_t)c->missing);
        else
            fault(c, BL_ECAT_WKC_SHORT, 0,
                  (uint32_t)c->last_wkc_rt | (uint32_t)c->expected_wkc << 16);
    }
    /* every slave's AL status as last read (0: not read yet; no ESC reports 0): one out of
     * OP faults every period until it is read back in OP, so a recovery cannot finish in a
     * period that happened to read another slave */
    for (p = 0; p < c->n_slaves; p++) {
        uint32_t al = atomic_load_explicit(&c->al[p], memory_order_relaxed);
        if (c->starting && (al & BL_ECAT_AL_STATE_MASK) == BL_ECAT_AL_SAFEOP &&
            !(al & BL_ECAT_AL_ERROR))
            continue; /* on its way to OP, within op_grace */
        if (al != 0 && ((al & BL_ECAT_AL_STATE_MASK) != BL_ECAT_AL_OP || (al & BL_ECAT_AL_ERROR)))
            fault(c, BL_ECAT_NOT_OP, p + 1, al);
    }
    if (back > 0)
        c->al_next = (c->al_next + 1) % c->n_slaves;
    for (s = 0; s < 2; s++) {
        for (j = 0; j < c->n_joints; j++) {
            bl_measurement *m = &L->meas[s][j];
            uint16_t sw = c->statusword[s][j];
            int pos = s * c->n_joints + j + 1;
            if (c->have[s][j]) {
                if (sw & BL_402_SW_FAULT)
                    fault(c, BL_ECAT_DRIVE_FAULT, pos,
                          (uint32_t)c->error_code[s][j] | (uint32_t)sw << 16);
                else if ((sw & BL_402_SW_STATE_MASK) != BL_402_SW_OPERATION_ENABLED &&
                         !commanded_state(c, L, sw))
                    fault(c, BL_ECAT_NOT_ENABLED, pos, sw);
            }
            /* the last values a drive sent stand in until a full frame comes again */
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

/* One drive's RxPDO in the image.  RT-safe. */
static void put_output(bl_ecat_driver *c, int pos, uint16_t cw, double u)
{
    uint8_t *o = c->tx + c->off_lrw + DG_HDR + pos * BL_ECAT_RX_BYTES;
    double uv = nearbyint(bl_wire_command(u) * BL_WIRE_COMMAND_STEPS_PER_V);
    /* bl_wire_command already clamps; this keeps the cast defined whatever it gets */
    int32_t cmd = (int32_t)(uv > BL_WIRE_COMMAND_MAX_STEPS    ? BL_WIRE_COMMAND_MAX_STEPS
                            : uv < -BL_WIRE_COMMAND_MAX_STEPS ? -BL_WIRE_COMMAND_MAX_STEPS
                                                              : uv);
    bl_put16(o + BL_ECAT_RX_CONTROLWORD, cw);
    bl_put32(o + BL_ECAT_RX_COMMAND, (uint32_t)cmd);
}

int bl_ecat_write(bl_driver *d, bl_loop *L, double t)
{
    bl_ecat_driver *c = (bl_ecat_driver *)d->ctx;
    int s, j, walk = recovering(c, L);
    /* a walk the loop gave up on: every drive held in shutdown until a new reset walks it
     * up again (the can driver's reasoning) */
    int abandoned = c->recovering && !walk;
    (void)t;
    for (s = 0; s < 2; s++)
        for (j = 0; j < c->n_joints; j++) {
            int zero = L->zero_command || walk || abandoned;
            uint16_t cw = (L->zero_command || abandoned) ? BL_402_CMD_SHUTDOWN
                          : walk                         ? c->cw_recover[s][j]
                                                         : BL_402_CMD_ENABLE_OPERATION;
            put_output(c, s * c->n_joints + j, cw, zero ? 0.0 : L->command[s][j]);
        }
    return 0; /* nothing is sent here: the frame goes out at the next read() */
}

/* Zero command with shutdown to every drive, in one last frame (not waited for).  RT-safe. */
void bl_ecat_safe_stop(bl_driver *d, bl_loop *L)
{
    bl_ecat_driver *c = (bl_ecat_driver *)d->ctx;
    int p, err = 0;
    (void)L;
    for (p = 0; p < c->n_slaves; p++)
        put_output(c, p, BL_402_CMD_SHUTDOWN, 0.0);
    (void)cycle(c, 0, &err);
}

/* recover: the can driver's CiA 402 fault reset, per drive, from the statusword of this
 * period's frame (see bl_can_recover); a drive whose frame did not come back full repeats its
 * last controlword.  Returns 0 once every drive is in operation enabled, read in this period,
 * and read() found no cause in it (a slave out of OP is one: no walk of the drive's state
 * brings it back to OP).  RT-safe. */
int bl_ecat_recover(bl_driver *d, bl_loop *L)
{
    bl_ecat_driver *c = (bl_ecat_driver *)d->ctx;
    int s, j, ready = 1;
    if (!(c->recovering && L->k == c->recover_k + 1)) {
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
            if (!c->fresh) {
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
    c->fault_kind = BL_ECAT_OK;
    c->fault_slave = 0;
    c->fault_code = 0;
    atomic_store_explicit(&c->fault_pub, 0, memory_order_relaxed);
    return 0;
}

int bl_ecat_exchange(bl_ecat_driver *c, const uint16_t *controlword, int64_t wait_ns)
{
    int p, err = 0, back;
    for (p = 0; p < c->n_slaves; p++)
        put_output(c, p, controlword[p], 0.0);
    back = cycle(c, wait_ns, &err);
    if (back < 0)
        return -2;
    if (back == 0) {
        BL_BUMP(c->lost);
        return -1;
    }
    p = take_inputs(c, 0);
    c->al_next = (c->al_next + 1) % c->n_slaves;
    return p;
}

void bl_ecat_attach(bl_loop *L, bl_ecat_driver *c)
{
    c->n_joints = L->p.n_joints;
    L->drv.ctx = c;
    L->drv.read = bl_ecat_read;
    L->drv.write = bl_ecat_write;
    L->drv.safe_stop = bl_ecat_safe_stop;
    L->drv.recover = bl_ecat_recover;
}
