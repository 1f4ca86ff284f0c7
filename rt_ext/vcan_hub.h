/* vcan_hub.h - the forwarding core of a virtual CAN channel's hub (bus/can/hub.py): the data
 * connections' frames fanned out in C, with the GIL released.  _rt.VcanHub (vcan_hub_py.c) is
 * its Python face.
 *
 * One thread: the hub process's only one.  bl_vcan_hub_run waits in one epoll over the data
 * connections and the descriptors Python watches (listener, pending handshakes, control
 * connections); data frames are forwarded here, and run returns as soon as a watched
 * descriptor is ready, a node has gone, or the timeout has run out.  Python then handles the
 * handshake or the control request (with bl_vcan_hub_pump first, so a request is ordered after
 * that node's earlier frames) and calls run again.  Nothing here is shared between threads:
 * every field is written by the one caller, the hub's thread.
 *
 * Delivery is hub.py's (vcan's): a frame reaches every other attached node whose filters accept
 * it (its sender too with own), in attach order; error frames (CAN_ERR_FLAG) bypass the
 * filters; every send is non-blocking, a full queue drops the frame (counted in `dropped`), a
 * failed send or EOF marks the node dead (Python then removes it).  The fds are Python's
 * sockets: this core never closes one.
 */
#ifndef BILATERAL_VCAN_HUB_H
#define BILATERAL_VCAN_HUB_H

#include <stdint.h>

#define BL_VCAN_MAX_NODES 1024 /* attached data connections at a time */
#define BL_VCAN_BATCH 256      /* frames taken from one node before looking at the others */
#define BL_VCAN_FRAME 16       /* struct can_frame */
#define BL_VCAN_MAX_READY 256  /* watched fds / dead nodes reported by one run */
#define BL_VCAN_EFF_FLAG 0x80000000u
#define BL_VCAN_ERR_FLAG 0x20000000u

/* One compiled filter (hub_protocol.compile_filters): the frame's arbitration id & mask must
 * equal value; want: -1 any frame format, 0 standard only, 1 extended only; 2 never matches
 * (a filter no 29-bit id can meet). */
typedef struct {
    uint32_t value, mask;
    int32_t want;
} bl_vcan_filter;

typedef struct {
    int fd;       /* the data connection (-1: slot free) */
    int own;      /* receive_own_messages */
    int dead;     /* EOF or a failed send: out of the epoll, waiting for Python's remove */
    int nfilters; /* -1: accept everything */
    bl_vcan_filter *filters; /* nfilters of them (set-up allocation) */
    uint64_t sent, received, dropped, invalid;
} bl_vcan_node;

typedef struct {
    int ep; /* the epoll: data fds carry their slot + 1, watched fds carry -(fd + 1) */
    bl_vcan_node node[BL_VCAN_MAX_NODES];
    int order[BL_VCAN_MAX_NODES]; /* attached slots, in attach order */
    int n_order;
    int dead[BL_VCAN_MAX_NODES]; /* slots gone dead not yet reported */
    int n_dead;
} bl_vcan_hub;

/* Not RT-safe (set-up): 0 or -errno. */
int bl_vcan_hub_init(bl_vcan_hub *H);
void bl_vcan_hub_close(bl_vcan_hub *H); /* frees the filters, closes the epoll */
/* A watched descriptor (reported by run, never read here): 0 or -errno.  Not RT-safe. */
int bl_vcan_hub_watch(bl_vcan_hub *H, int fd);
int bl_vcan_hub_unwatch(bl_vcan_hub *H, int fd);
/* Attach data connection fd as the last receiver: its slot, or -errno.  Not RT-safe. */
int bl_vcan_hub_add(bl_vcan_hub *H, int fd, int own);
/* Detach a slot (out of the epoll and the receivers; the fd stays open).  Not RT-safe. */
void bl_vcan_hub_remove(bl_vcan_hub *H, int slot);
/* Replace a node's filters (n < 0: accept all; f copied); 0 or -ENOMEM.  Not RT-safe. */
int bl_vcan_hub_set_filters(bl_vcan_hub *H, int slot, const bl_vcan_filter *f, int n);
/* Does filter set (n, f) pass frame word?  RT-safe. */
int bl_vcan_accepts(const bl_vcan_filter *f, int n, uint32_t word);
/* Fan one frame out (sender -1: a bus-level event, every node sees it).  RT-safe. */
void bl_vcan_hub_broadcast(bl_vcan_hub *H, const uint8_t *frame, int sender);
/* Forward up to limit frames slot has written, stopping when none are left.  RT-safe. */
void bl_vcan_hub_pump(bl_vcan_hub *H, int slot, long limit);
/* Forward until a watched fd is ready, a node is dead, or timeout_ms (-1: none) has passed.
 * The ready watched fds go to ready[] (at most max), their count is returned; *n_dead gets the
 * dead slots' count, copied to dead[] (at most max) and forgotten.  -errno on an epoll error.
 * RT-safe but for its one wait. */
int bl_vcan_hub_run(bl_vcan_hub *H, int timeout_ms, int *ready, int max, int *dead, int *n_dead);

#endif
