/* vcan_hub.c - the hub's forwarding core (see vcan_hub.h).  RT-safety is stated per function
 * in the header: set-up allocates, the forwarding path does not.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <stdlib.h>
#include <string.h>
#include <sys/epoll.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include "vcan_hub.h"

#define SFF_MASK 0x000007FFu
#define EFF_MASK 0x1FFFFFFFu
#define MAX_DLEN 8
#define RECV_BUF 128 /* > 16, so an oversized message (a canfd_frame, say) shows as such */
#define EVENTS 64

int bl_vcan_hub_init(bl_vcan_hub *H)
{
    int i;
    memset(H, 0, sizeof *H);
    for (i = 0; i < BL_VCAN_MAX_NODES; i++)
        H->node[i].fd = -1;
    H->ep = epoll_create1(EPOLL_CLOEXEC);
    return H->ep < 0 ? -errno : 0;
}

void bl_vcan_hub_close(bl_vcan_hub *H)
{
    int i;
    for (i = 0; i < BL_VCAN_MAX_NODES; i++) {
        free(H->node[i].filters);
        H->node[i].filters = NULL;
        H->node[i].fd = -1;
    }
    H->n_order = H->n_dead = 0;
    if (H->ep >= 0)
        close(H->ep);
    H->ep = -1;
}

int bl_vcan_hub_watch(bl_vcan_hub *H, int fd)
{
    struct epoll_event ev;
    memset(&ev, 0, sizeof ev);
    ev.events = EPOLLIN;
    ev.data.u64 = (uint64_t)(-(int64_t)fd - 1);
    return epoll_ctl(H->ep, EPOLL_CTL_ADD, fd, &ev) ? -errno : 0;
}

int bl_vcan_hub_unwatch(bl_vcan_hub *H, int fd)
{
    return epoll_ctl(H->ep, EPOLL_CTL_DEL, fd, NULL) ? -errno : 0;
}

int bl_vcan_hub_add(bl_vcan_hub *H, int fd, int own)
{
    struct epoll_event ev;
    int slot;
    for (slot = 0; slot < BL_VCAN_MAX_NODES && H->node[slot].fd >= 0; slot++)
        ;
    if (slot == BL_VCAN_MAX_NODES)
        return -EMFILE;
    memset(&ev, 0, sizeof ev);
    ev.events = EPOLLIN;
    ev.data.u64 = (uint64_t)slot + 1;
    if (epoll_ctl(H->ep, EPOLL_CTL_ADD, fd, &ev))
        return -errno;
    free(H->node[slot].filters);
    memset(&H->node[slot], 0, sizeof H->node[slot]);
    H->node[slot].fd = fd;
    H->node[slot].own = own;
    H->node[slot].nfilters = -1;
    H->order[H->n_order++] = slot;
    return slot;
}

static void forget_dead(bl_vcan_hub *H, int slot)
{
    int i, j;
    for (i = j = 0; i < H->n_dead; i++)
        if (H->dead[i] != slot)
            H->dead[j++] = H->dead[i];
    H->n_dead = j;
}

void bl_vcan_hub_remove(bl_vcan_hub *H, int slot)
{
    bl_vcan_node *c;
    int i, j;
    if (slot < 0 || slot >= BL_VCAN_MAX_NODES || H->node[slot].fd < 0)
        return;
    c = &H->node[slot];
    if (!c->dead)
        epoll_ctl(H->ep, EPOLL_CTL_DEL, c->fd, NULL);
    for (i = j = 0; i < H->n_order; i++)
        if (H->order[i] != slot)
            H->order[j++] = H->order[i];
    H->n_order = j;
    forget_dead(H, slot);
    free(c->filters);
    c->filters = NULL;
    c->fd = -1;
}

int bl_vcan_hub_set_filters(bl_vcan_hub *H, int slot, const bl_vcan_filter *f, int n)
{
    bl_vcan_node *c = &H->node[slot];
    bl_vcan_filter *copy = NULL;
    if (n > 0) {
        copy = (bl_vcan_filter *)malloc((size_t)n * sizeof *copy);
        if (!copy)
            return -ENOMEM;
        memcpy(copy, f, (size_t)n * sizeof *copy);
    }
    free(c->filters);
    c->filters = copy;
    c->nfilters = n < 0 ? -1 : n;
    return 0;
}

int bl_vcan_accepts(const bl_vcan_filter *f, int n, uint32_t word)
{
    uint32_t eff, arb;
    int i;
    if (n < 0 || (word & BL_VCAN_ERR_FLAG))
        return 1;
    eff = word & BL_VCAN_EFF_FLAG;
    arb = word & (eff ? EFF_MASK : SFF_MASK);
    for (i = 0; i < n; i++) {
        if (f[i].want == 2 || (f[i].want >= 0 && (f[i].want ? BL_VCAN_EFF_FLAG : 0) != eff))
            continue;
        if ((arb & f[i].mask) == f[i].value)
            return 1;
    }
    return 0;
}

static void mark_dead(bl_vcan_hub *H, int slot)
{
    bl_vcan_node *c = &H->node[slot];
    if (c->dead)
        return;
    c->dead = 1;
    epoll_ctl(H->ep, EPOLL_CTL_DEL, c->fd, NULL);
    H->dead[H->n_dead++] = slot;
}

void bl_vcan_hub_broadcast(bl_vcan_hub *H, const uint8_t *frame, int sender)
{
    uint32_t word;
    int i;
    memcpy(&word, frame, 4); /* little-endian host, as the wire */
    for (i = 0; i < H->n_order; i++) {
        int slot = H->order[i];
        bl_vcan_node *c = &H->node[slot];
        if (c->dead || (slot == sender && !c->own))
            continue;
        if (!bl_vcan_accepts(c->filters, c->nfilters, word))
            continue;
        ssize_t r = send(c->fd, frame, BL_VCAN_FRAME, MSG_DONTWAIT | MSG_NOSIGNAL);
        if (r < 0 && errno == EINTR) /* a signal, not the receiver: once more */
            r = send(c->fd, frame, BL_VCAN_FRAME, MSG_DONTWAIT | MSG_NOSIGNAL);
        if (r < 0) {
            if (errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR)
                c->dropped++; /* its queue is full (or signals keep coming): this frame only */
            else
                mark_dead(H, slot);
            continue;
        }
        c->received++;
    }
}

void bl_vcan_hub_pump(bl_vcan_hub *H, int slot, long limit)
{
    uint8_t buf[RECV_BUF];
    bl_vcan_node *c = &H->node[slot];
    long i;
    for (i = 0; i < limit && !c->dead && c->fd >= 0; i++) {
        ssize_t n = recv(c->fd, buf, sizeof buf, MSG_DONTWAIT);
        if (n < 0) {
            if (errno == EAGAIN || errno == EWOULDBLOCK)
                return;
            if (errno == EINTR)
                continue;
            mark_dead(H, slot);
            return;
        }
        if (n == 0) { /* EOF: the node closed its fd or died */
            mark_dead(H, slot);
            return;
        }
        if (n != BL_VCAN_FRAME || buf[4] > MAX_DLEN) {
            c->invalid++; /* the writer cannot be told (no EINVAL here); count it */
            continue;
        }
        c->sent++;
        bl_vcan_hub_broadcast(H, buf, slot);
    }
}

static int64_t now_ms(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000 + ts.tv_nsec / 1000000;
}

int bl_vcan_hub_run(bl_vcan_hub *H, int timeout_ms, int *ready, int max, int *dead, int *n_dead)
{
    struct epoll_event ev[EVENTS];
    int64_t deadline = timeout_ms >= 0 ? now_ms() + timeout_ms : -1;
    int n_ready = 0, i;
    *n_dead = 0;
    for (;;) {
        int wait = -1, n;
        if (H->n_dead || n_ready)
            break;
        if (deadline >= 0) {
            int64_t left = deadline - now_ms();
            wait = left > 0 ? (int)left : 0;
        }
        n = epoll_wait(H->ep, ev, EVENTS, wait);
        if (n < 0) {
            if (errno == EINTR)
                return 0; /* the caller checks its signals and comes back */
            return -errno;
        }
        if (n == 0)
            break;
        for (i = 0; i < n; i++) {
            int64_t tag = (int64_t)ev[i].data.u64;
            if (tag < 0) {
                if (n_ready < max)
                    ready[n_ready++] = (int)(-tag - 1);
            } else {
                int slot = (int)(tag - 1);
                if (H->node[slot].fd >= 0 && !H->node[slot].dead)
                    bl_vcan_hub_pump(H, slot, BL_VCAN_BATCH);
            }
        }
    }
    for (i = 0; i < H->n_dead && i < max; i++)
        dead[i] = H->dead[i];
    *n_dead = i;
    if (i < H->n_dead)
        memmove(H->dead, H->dead + i, (size_t)(H->n_dead - i) * sizeof H->dead[0]);
    H->n_dead -= i;
    return n_ready;
}
