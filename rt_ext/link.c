/* link.c - the UDP link: one side per process, the far side's samples from the peer.
 *
 * Each period (bl_link_period, called by the loop right after it has measured):
 *  1. our sample k goes to the peer in one datagram (sendto, MSG_DONTWAIT);
 *  2. every pending datagram is taken (recvfrom, MSG_DONTWAIT, at most BL_LINK_MAX_DRAIN):
 *     one with a bad size, magic, checksum, side or sequence is dropped and counted, a good
 *     one goes into the ring at slot seq % window;
 *     lock-step: then, until the peer's sample k is there or lockstep_timeout has passed,
 *     ppoll on the socket and take again (the two processes advance together);
 *  3. the far sample in use is the newest sequence that is usable by period k, and a newer
 *     one is never replaced by an older one.  Usable from:
 *     - lock-step: period s + d[s] unless the channel model loses it, the model's draws for
 *       the far direction (the loop's own bl_channel_step, the same seed and streams as the
 *       in-process run), so the ages are the in-process channel model's;
 *     - real time: the period the datagram was taken in (the network's own delay), plus the
 *       model's delay, or never if it loses it, when link.emulate is on.
 *     The first far sample primes the far line, as the in-process loop primes it with
 *     sample 0.  In real time it also sets the offset between the two processes' counters
 *     (they do not start in the same instant): the peer's period is reckoned as ours plus
 *     that offset, so the first sample's own latency (under a period on a LAN) counts as 0.
 * The far side's age is k - held; past max_age (channel.timeout) it is FAULT_CHANNEL.
 *
 * RT-safe: bl_link_period does no allocation and no logging; in real time its system calls
 * never block (MSG_DONTWAIT), in lock-step it waits at most lockstep_timeout by design.
 * bl_link_open, _reset, _free and _handshake are not RT-safe.
 */
#define _GNU_SOURCE
#include "link.h"

#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#if __BYTE_ORDER__ != __ORDER_LITTLE_ENDIAN__
#error "the link's datagram is little-endian: add the byte swaps for this host"
#endif

#define CNT(lk, c) atomic_fetch_add_explicit(&(lk)->count[c], 1, memory_order_relaxed)

/* ---- CRC-32 (IEEE 802.3, reflected polynomial 0xEDB88320, init and final xor ~0) ---- */

static void crc_table_init(uint32_t t[256])
{
    uint32_t i, c;
    int b;
    for (i = 0; i < 256; i++) {
        c = i;
        for (b = 0; b < 8; b++)
            c = (c & 1u) ? 0xEDB88320u ^ (c >> 1) : c >> 1;
        t[i] = c;
    }
}

uint32_t bl_link_crc32(const bl_link *lk, const unsigned char *p, size_t n)
{
    uint32_t c = 0xFFFFFFFFu;
    size_t i;
    for (i = 0; i < n; i++)
        c = lk->crc_table[(c ^ p[i]) & 0xFFu] ^ (c >> 8);
    return c ^ 0xFFFFFFFFu;
}

static void put32(unsigned char *b, uint32_t x)
{
    memcpy(b, &x, 4);
}
static uint32_t get32(const unsigned char *b)
{
    uint32_t x;
    memcpy(&x, b, 4);
    return x;
}

/* ---- set-up (not RT-safe) ------------------------------------------------------------- */

bl_link *bl_link_open(int fd, int side, int n_joints, int lockstep, double wait_s, int emulate,
                      const struct sockaddr_in *remote, const bl_channel_params *model,
                      uint64_t seed, uint64_t first_wait)
{
    bl_link *lk;
    size_t w, words, trace_words;
    unsigned char *m;
    int fl;
    if (fd < 0 || (side != BL_MASTER && side != BL_SLAVE) || n_joints < 1 ||
        n_joints > BL_MAX_JOINTS || !(wait_s > 0.0) || wait_s > 3600.0 || !model ||
        model->max_age < 0 || model->max_age > BL_MAX_DELAY || model->d_min < 0 ||
        model->d_max < model->d_min || model->d_max > model->max_age ||
        (model->delay_type == BL_CHAN_DELAY_TRACE &&
         (model->trace_len < 1 || model->trace_len > BL_MAX_CHANNEL_TRACE || !model->trace))) {
        errno = EINVAL;
        return NULL;
    }
    lk = (bl_link *)calloc(1, sizeof *lk);
    if (!lk)
        return NULL;
    lk->fd = fcntl(fd, F_DUPFD_CLOEXEC, 0);
    if (lk->fd < 0) {
        free(lk);
        return NULL;
    }
    fl = fcntl(lk->fd, F_GETFL);
    if (fl < 0 || fcntl(lk->fd, F_SETFL, fl | O_NONBLOCK) < 0) {
        close(lk->fd);
        free(lk);
        return NULL;
    }
    lk->side = side;
    lk->n = n_joints;
    lk->lockstep = lockstep;
    lk->emulate = emulate;
    lk->first_wait = first_wait;
    lk->wait_ns = (int64_t)(wait_s * 1e9);
    lk->remote = *remote;
    lk->max_age = model->max_age;
    /* lock-step: the peer is at most one period ahead (it needs our k to finish its k) */
    lk->ahead = lockstep ? 1 : model->max_age + 1;
    lk->window = lk->max_age + lk->ahead + 2;
    lk->model = *model;
    crc_table_init(lk->crc_table);
    w = (size_t)lk->window;
    trace_words = model->delay_type == BL_CHAN_DELAY_TRACE ? (size_t)model->trace_len : 0;
    words = 3 * w + (size_t)model->d_max + 1; /* tags, arrivals, the model's arrival ring */
    m = (unsigned char *)calloc(1, words * sizeof(uint64_t) +
                                       3 * w * (size_t)n_joints * sizeof(double) +
                                       trace_words * sizeof(int32_t) + 8);
    if (!m) {
        close(lk->fd);
        free(lk);
        return NULL;
    }
    lk->storage = m;
    lk->rx_tag = (uint64_t *)m;
    lk->arr_tag = lk->rx_tag + w;
    lk->arr = lk->arr_tag + w;
    lk->model_st.arrival = lk->arr + w;
    lk->q = (double *)(lk->model_st.arrival + model->d_max + 1);
    lk->v = lk->q + w * (size_t)n_joints;
    lk->f = lk->v + w * (size_t)n_joints;
    if (trace_words) {
        int32_t *t = (int32_t *)(lk->f + w * (size_t)n_joints);
        memcpy(t, model->trace, trace_words * sizeof(int32_t));
        lk->model.trace = t;
    }
    bl_channel_reset(&lk->model, &lk->model_st, seed, 1 - side);
    bl_link_reset(lk);
    return lk;
}

void bl_link_reset(bl_link *lk)
{
    size_t w = (size_t)lk->window;
    int c;
    memset(lk->rx_tag, 0, w * sizeof(uint64_t));
    memset(lk->arr_tag, 0, w * sizeof(uint64_t));
    lk->have = lk->dead = lk->have_rx = lk->emu_lost = 0;
    lk->k0 = lk->k = lk->held = lk->newest_rx = 0;
    lk->offset = 0;
    lk->peer_causes = lk->own_causes = 0;
    for (c = 0; c < BL_LC_COUNT; c++)
        atomic_store_explicit(&lk->count[c], 0, memory_order_relaxed);
}

void bl_link_free(bl_link *lk)
{
    if (!lk)
        return;
    close(lk->fd);
    free(lk->storage);
    free(lk);
}

/* ---- the datagrams ------------------------------------------------------------------------ */

static void send_datagram(bl_link *lk, unsigned flags, uint64_t seq, const double *q,
                          const double *v, const double *f)
{
    unsigned char *b = lk->tx;
    uint16_t u16;
    memset(b, 0, sizeof lk->tx);
    put32(b, BL_LINK_MAGIC);
    u16 = BL_LINK_VERSION;
    memcpy(b + 4, &u16, 2);
    b[6] = (unsigned char)lk->side;
    b[7] = (unsigned char)flags;
    memcpy(b + 8, &seq, 8);
    put32(b + 16, lk->own_causes);
    u16 = (uint16_t)lk->n;
    memcpy(b + 20, &u16, 2);
    if (q) {
        memcpy(b + 24, q, (size_t)lk->n * sizeof(double));
        memcpy(b + 24 + 8 * BL_MAX_JOINTS, v, (size_t)lk->n * sizeof(double));
        memcpy(b + 24 + 16 * BL_MAX_JOINTS, f, (size_t)lk->n * sizeof(double));
    }
    put32(b + BL_LINK_OFF_CRC, bl_link_crc32(lk, b, BL_LINK_OFF_CRC));
    if (sendto(lk->fd, b, BL_LINK_DATAGRAM, MSG_DONTWAIT | MSG_NOSIGNAL,
               (const struct sockaddr *)&lk->remote, sizeof lk->remote) != BL_LINK_DATAGRAM)
        CNT(lk, BL_LC_TX_ERRORS);
    else
        CNT(lk, BL_LC_TX);
}

/* One received datagram of len bytes from src: checked, then stored.  RT-safe. */
static void take(bl_link *lk, ssize_t len, const struct sockaddr_in *src, socklen_t srclen)
{
    const unsigned char *b = lk->buf;
    uint64_t seq, slot;
    uint16_t ver, nj;
    unsigned flags;
    size_t o;
    if (srclen < sizeof *src || src->sin_family != AF_INET ||
        src->sin_addr.s_addr != lk->remote.sin_addr.s_addr ||
        src->sin_port != lk->remote.sin_port) {
        CNT(lk, BL_LC_FOREIGN);
        return;
    }
    if (len != BL_LINK_DATAGRAM) {
        CNT(lk, BL_LC_BAD_SIZE);
        return;
    }
    memcpy(&ver, b + 4, 2);
    if (get32(b) != BL_LINK_MAGIC || ver != BL_LINK_VERSION) {
        CNT(lk, BL_LC_BAD_MAGIC);
        return;
    }
    if (get32(b + BL_LINK_OFF_CRC) != bl_link_crc32(lk, b, BL_LINK_OFF_CRC)) {
        CNT(lk, BL_LC_BAD_CRC);
        return;
    }
    memcpy(&nj, b + 20, 2);
    if (b[6] != 1 - lk->side || nj != lk->n) {
        CNT(lk, BL_LC_BAD_ROLE);
        return;
    }
    flags = b[7];
    if (flags & BL_LINK_HELLO) {
        lk->got_hello = 1;
        if (flags & BL_LINK_HELLO_SEEN)
            lk->peer_seen = 1;
        CNT(lk, BL_LC_HELLO);
        return;
    }
    memcpy(&seq, b + 8, 8);
    if (!lk->lockstep && !lk->have) {
        /* real time, before the first period that has a sample: that period sets the counter
         * offset from the newest, so a forged far-future sequence must not get in.  The peer
         * counts from its own start, which the handshake puts within first_wait periods of
         * ours */
        if (seq > lk->first_wait + (uint64_t)lk->ahead) {
            CNT(lk, BL_LC_BAD_SEQ);
            return;
        }
    } else if (seq > lk->k + (uint64_t)lk->ahead) {
        CNT(lk, BL_LC_BAD_SEQ);
        return;
    } else if (seq + (uint64_t)lk->max_age < lk->k || (lk->have && seq <= lk->held)) {
        CNT(lk, BL_LC_STALE);
        return;
    }
    slot = seq % (uint64_t)lk->window;
    if (lk->rx_tag[slot] == seq + 1) {
        CNT(lk, BL_LC_DUPLICATE); /* the first copy stands */
        return;
    }
    o = (size_t)slot * (size_t)lk->n;
    memcpy(lk->q + o, b + 24, (size_t)lk->n * sizeof(double));
    memcpy(lk->v + o, b + 24 + 8 * BL_MAX_JOINTS, (size_t)lk->n * sizeof(double));
    memcpy(lk->f + o, b + 24 + 16 * BL_MAX_JOINTS, (size_t)lk->n * sizeof(double));
    lk->rx_tag[slot] = seq + 1;
    if (!lk->lockstep) {
        /* real time: usable from this period (the network's delay), later with the model */
        uint64_t at = lk->k0; /* our period: arrivals are ours */
        if (lk->emulate) {
            const bl_channel_state *s = &lk->model_st;
            bl_channel_step(&lk->model, &lk->model_st, seq);
            uint64_t a = s->arrival[seq % (uint64_t)s->window];
            if (a == UINT64_MAX) {
                at = UINT64_MAX;
                lk->emu_lost = 1;
                CNT(lk, BL_LC_EMU_LOST);
            } else {
                at += a - seq;
            }
        }
        lk->arr[slot] = at;
        lk->arr_tag[slot] = seq + 1;
    }
    if (!lk->have_rx || seq > lk->newest_rx) {
        lk->newest_rx = seq;
        lk->peer_causes = get32(b + 16);
    }
    lk->have_rx = 1;
    CNT(lk, BL_LC_RX);
}

/* Every pending datagram, at most BL_LINK_MAX_DRAIN.  RT-safe: never blocks. */
static void drain(bl_link *lk)
{
    int i;
    for (i = 0; i < BL_LINK_MAX_DRAIN; i++) {
        struct sockaddr_in src;
        socklen_t sl = sizeof src;
        ssize_t r = recvfrom(lk->fd, lk->buf, sizeof lk->buf, MSG_DONTWAIT | MSG_TRUNC,
                             (struct sockaddr *)&src, &sl);
        if (r < 0) {
            if (errno != EAGAIN && errno != EWOULDBLOCK && errno != EINTR)
                CNT(lk, BL_LC_RX_ERRORS);
            if (errno != EINTR)
                return;
            continue;
        }
        take(lk, r, &src, sl);
    }
}

static int64_t now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}

/* Wait on the socket for at most ns.  Lock-step and the handshake only. */
static void wait_readable(bl_link *lk, int64_t ns)
{
    struct pollfd pfd = {.fd = lk->fd, .events = POLLIN};
    struct timespec ts = {.tv_sec = (time_t)(ns / 1000000000), .tv_nsec = (long)(ns % 1000000000)};
    (void)ppoll(&pfd, 1, &ts, NULL);
}

int bl_link_handshake(bl_link *lk, double timeout_s)
{
    int64_t end = now_ns() + (int64_t)(timeout_s * 1e9);
    int i;
    lk->got_hello = lk->peer_seen = 0;
    for (;;) {
        send_datagram(lk, BL_LINK_HELLO | (lk->got_hello ? BL_LINK_HELLO_SEEN : 0), 0, NULL, NULL,
                      NULL);
        drain(lk);
        if ((lk->got_hello && lk->peer_seen) || lk->have_rx)
            break;
        if (now_ns() >= end)
            return -1;
        wait_readable(lk, 10000000);
        drain(lk);
    }
    for (i = 0; i < 3; i++)
        send_datagram(lk, BL_LINK_HELLO | BL_LINK_HELLO_SEEN, 0, NULL, NULL, NULL);
    return 0;
}

/* ---- the period ---------------------------------------------------------------------------- */

static int usable(const bl_link *lk, uint64_t s, uint64_t k)
{
    uint64_t slot = s % (uint64_t)lk->window;
    return lk->rx_tag[slot] == s + 1 && lk->arr_tag[slot] == s + 1 && lk->arr[slot] <= k;
}

/* sample s (in the ring) into slot `slot` of the far line.  RT-safe. */
static void to_line(const bl_link *lk, bl_delay_line *l, uint64_t s, int slot)
{
    size_t o = (size_t)(s % (uint64_t)lk->window) * (size_t)lk->n;
    memcpy(l->q + (size_t)slot * (size_t)lk->n, lk->q + o, (size_t)lk->n * sizeof(double));
    memcpy(l->v + (size_t)slot * (size_t)lk->n, lk->v + o, (size_t)lk->n * sizeof(double));
    memcpy(l->f + (size_t)slot * (size_t)lk->n, lk->f + o, (size_t)lk->n * sizeof(double));
}

/* Period k with a link, right after bl_controller_measure: send our sample, take the peer's,
 * set both ages (L->age) and the record's age and lost columns, and put the far sample in use
 * into the far line, q, v and the record's far q_meas, v_est, f_meas.  Returns
 * BL_FAULT_CHANNEL when a sample in use is older than max_age.  RT-safe (see the top). */
uint32_t bl_link_period(bl_loop *L, double q[2][BL_MAX_JOINTS], double v[2][BL_MAX_JOINTS],
                        double *rec)
{
    bl_link *lk = L->link;
    const bl_params *p = &L->p;
    const int n = p->n_joints, me = lk->side, far = 1 - me;
    const uint64_t k = L->k, w = (uint64_t)lk->window;
    bl_delay_line *fl = &L->line[far];
    double f_own[BL_MAX_JOINTS];
    uint32_t fault = 0;
    uint64_t age_far, cur = 0;
    int j, side, lost = 0, cur_ok = 0;

    lk->k0 = k;
    lk->k = (uint64_t)((int64_t)k + lk->offset);
    lk->emu_lost = 0;
    for (j = 0; j < n; j++)
        f_own[j] = rec[BL_JCOL(me, j, n, BL_J_F_MEAS)];
    send_datagram(lk, 0, k, q[me], v[me], f_own);
    if (lk->lockstep) {
        /* the in-process channel model, both directions: the far one decides when the
         * peer's packets are usable, ours gives the peer's ages (its safety checks run here
         * too, so the fault word is the in-process one) */
        for (side = 0; side < 2; side++)
            bl_channel_step(&p->channel[side], &L->chan[side], k);
        const bl_channel_state *cs = &L->chan[far];
        lk->arr[k % w] = cs->arrival[k % (uint64_t)cs->window];
        lk->arr_tag[k % w] = k + 1;
    }
    drain(lk);
    if (lk->lockstep && !lk->dead) {
        int64_t end = 0;
        while (lk->rx_tag[k % w] != k + 1) {
            int64_t t = now_ns(), left;
            if (!end)
                end = t + lk->wait_ns;
            left = end - t;
            if (left <= 0) {
                lk->dead = 1;
                CNT(lk, BL_LC_WAIT_TIMEOUTS);
                break;
            }
            wait_readable(lk, left);
            drain(lk);
        }
    }

    if (!lk->lockstep && !lk->have && lk->have_rx) {
        /* real time: the first period with a sample sets how far the peer's counter is
         * from ours, by the newest */
        lk->offset = (int64_t)(lk->newest_rx - k);
        lk->k = lk->newest_rx;
    }
    /* the newest usable sequence; lock-step never looks past k */
    if (lk->have_rx) {
        uint64_t top = lk->lockstep && lk->newest_rx > k ? k : lk->newest_rx, s;
        if (!lk->have) {
            /* the first sample primes the line, whenever it is usable (the in-process loop
             * primes it with sample 0 at k = 0, its packet still in flight) */
            for (s = top + 1; s > 0 && s + w > top + 1; s--) {
                if (lk->rx_tag[(s - 1) % w] == s) {
                    int i;
                    lk->held = s - 1;
                    lk->have = 1;
                    for (i = 0; i < fl->len; i++)
                        to_line(lk, fl, lk->held, i);
                    break;
                }
            }
        } else {
            for (s = top; s > lk->held && s + w > top; s--) {
                if (usable(lk, s, k)) {
                    lk->held = s;
                    break;
                }
            }
        }
    }
    if (lk->have) {
        age_far = lk->held >= lk->k ? 0 : lk->k - lk->held;
        if (lk->lockstep && lk->rx_tag[k % w] == k + 1) {
            /* the far line as the in-process one: every sample in its own slot */
            cur = k;
            cur_ok = 1;
            to_line(lk, fl, k, fl->head);
        }
    } else {
        /* nothing yet: held at zero (ARMED), silent once max_age periods have passed
         * (real time: after the first_wait periods that the start allows) */
        uint64_t allow = lk->lockstep ? 0 : lk->first_wait;
        age_far = k > allow ? k - allow : 0;
    }
    if (age_far > (uint64_t)lk->max_age) {
        fault = BL_FAULT_CHANNEL;
        age_far = (uint64_t)lk->max_age;
    }
    L->age[far] = (int)age_far;
    if (lk->have) {
        int slot = fl->head - L->age[far];
        size_t o;
        if (slot < 0)
            slot += fl->len;
        to_line(lk, fl, lk->held, slot);
        /* what this process has of the far side now: lock-step its sample k (the in-process
         * loop has it), real time the one in use */
        o = (size_t)((cur_ok ? cur : lk->held) % w) * (size_t)n;
        for (j = 0; j < n; j++) {
            double *r = rec + BL_JCOL(far, j, n, 0);
            q[far][j] = lk->q[o + j];
            v[far][j] = lk->v[o + j];
            r[BL_J_Q_MEAS] = q[far][j];
            r[BL_J_V_EST] = v[far][j];
            r[BL_J_F_MEAS] = lk->f[o + j];
        }
    } else {
        for (j = 0; j < n; j++) {
            double *r = rec + BL_JCOL(far, j, n, 0);
            q[far][j] = v[far][j] = 0.0;
            r[BL_J_Q_MEAS] = r[BL_J_V_EST] = r[BL_J_F_MEAS] = 0.0;
        }
    }
    if (lk->lockstep) {
        L->age[me] = L->chan[me].age;
        if (L->age[me] > p->channel[me].max_age) {
            L->age[me] = p->channel[me].max_age;
            fault = BL_FAULT_CHANNEL;
        }
        lost = L->chan[BL_MASTER].lost | L->chan[BL_SLAVE].lost << 1;
    } else {
        L->age[me] = 0; /* the peer knows it (its trace); we do not */
        lost = lk->emu_lost << far;
    }
    rec[BL_F_AGE_FORWARD] = (double)L->age[BL_MASTER];
    rec[BL_F_AGE_BACKWARD] = (double)L->age[BL_SLAVE];
    rec[BL_F_LOST] = (double)lost;
    return fault;
}
