/* link.h - the UDP link between a master process and a slave process (link.c).
 *
 * With a link, a process runs one side: it measures and commands only its own drives, sends
 * its processed sample (q_meas, v_est, f_meas per joint) to the peer in one fixed-size
 * datagram per period, and fills the far side's samples from the peer's datagrams.  Private to
 * link.c, loop.c and module_link.c; the loop sees only bl_loop.link and the functions of
 * bilateral_rt.h's link block.
 *
 * The datagram (little-endian, BL_LINK_DATAGRAM bytes whatever n_joints):
 *   0  uint32 magic BL_LINK_MAGIC          4  uint16 version      6  uint8 sender's side
 *   7  uint8  flags (BL_LINK_HELLO, BL_LINK_HELLO_SEEN)           8  uint64 seq (the sender's k)
 *   16 uint32 the sender's own fault causes of its previous period
 *   20 uint16 n_joints                     22 uint16 0
 *   24 float64 q[BL_MAX_JOINTS], v[BL_MAX_JOINTS], f[BL_MAX_JOINTS]
 *   408 uint32 CRC-32 (IEEE 802.3, zlib's crc32) of bytes 0..407
 */
#ifndef BILATERAL_LINK_H
#define BILATERAL_LINK_H

#include <netinet/in.h>
#include <stdatomic.h>
#include <stdint.h>

#include "bilateral_rt.h"

#define BL_LINK_MAGIC 0x4B4E4C42u /* "BLNK" */
#define BL_LINK_VERSION 1u
#define BL_LINK_HELLO 1u      /* a handshake datagram, no sample */
#define BL_LINK_HELLO_SEEN 2u /* ... and its sender has heard the receiver */
#define BL_LINK_OFF_CRC (24 + 3 * 8 * BL_MAX_JOINTS)
#define BL_LINK_DATAGRAM (BL_LINK_OFF_CRC + 4)
#define BL_LINK_MAX_DRAIN 256 /* datagrams taken per drain: a flood cannot hold a period */

/* Counters, published with relaxed atomics: Python reads them while the loop runs. */
enum bl_link_counter {
    BL_LC_TX,            /* datagrams sent */
    BL_LC_TX_ERRORS,     /* sendto failed (the datagram is gone: the peer sees a loss) */
    BL_LC_RX,            /* valid samples stored */
    BL_LC_HELLO,         /* handshake datagrams */
    BL_LC_FOREIGN,       /* from an address other than link.remote */
    BL_LC_BAD_SIZE,      /* not BL_LINK_DATAGRAM bytes */
    BL_LC_BAD_MAGIC,     /* magic or version */
    BL_LC_BAD_CRC,       /* checksum */
    BL_LC_BAD_ROLE,      /* the sender's side is ours, or n_joints differs */
    BL_LC_BAD_SEQ,       /* too far ahead of our period */
    BL_LC_STALE,         /* older than the oldest sample a receiver may use */
    BL_LC_DUPLICATE,     /* a sequence already held */
    BL_LC_EMU_LOST,      /* dropped by the emulated channel model (real time, link.emulate) */
    BL_LC_WAIT_TIMEOUTS, /* lock-step: the peer's sample did not come within lockstep_timeout */
    BL_LC_RX_ERRORS,     /* recvfrom failed other than EAGAIN */
    BL_LC_COUNT
};

typedef struct bl_link {
    int fd;          /* a UDP socket of our own (dup'ed), bound to link.local, non-blocking */
    int side;        /* our side: BL_MASTER or BL_SLAVE; the far side is 1 - side */
    int n;           /* joints */
    int lockstep;    /* 1: wait each period for the peer's sample k (simulate) */
    int emulate;     /* real time: the channel model's delay and loss on top of the network */
    int64_t wait_ns; /* lockstep_timeout */
    struct sockaddr_in remote;
    int max_age; /* the far direction's (channel.timeout / T) */
    int ahead;   /* the furthest ahead of our k a sequence may be */
    int window;  /* ring slots: every sequence in [k - max_age, k + ahead] has its own */
    /* the ring (the jitter buffer): slot s % window holds sequence s */
    uint64_t *rx_tag;          /* s + 1 of the sample held, 0: none */
    uint64_t *arr_tag;         /* s + 1 whose usable period is known, 0: none */
    uint64_t *arr;             /* the first period sequence s may be used in; UINT64_MAX: never */
    double *q, *v, *f;         /* [window * n] */
    bl_channel_params model;   /* the far direction's channel model (real-time emulation) */
    bl_channel_state model_st; /* its draws, one per datagram in order of arrival */
    /* state: written by the loop's thread (and by the handshake before the loop runs) */
    int have;            /* a far sample has been received and primed the far line */
    int dead;            /* lock-step: a wait timed out; no more waits (the peer is gone) */
    int peer_seen;       /* handshake: the peer has heard us */
    int got_hello;       /* handshake: we have heard the peer */
    uint64_t k0;         /* our period */
    uint64_t k;          /* the peer's period as we reckon it: ours + offset */
    int64_t offset;      /* real time: the peer's counter minus ours, set by the first sample
                         * (the two processes do not start in the same instant) */
    uint64_t first_wait; /* real time: periods the first sample may take (connect_timeout) */
    uint64_t held;       /* the newest far sequence in use (valid with have) */
    uint64_t newest_rx;  /* the newest far sequence received (valid with have_rx) */
    int have_rx;
    int emu_lost;         /* this period, a datagram was dropped by the emulated model */
    uint32_t peer_causes; /* the peer's own fault causes, from its newest datagram */
    uint32_t own_causes;  /* ours of the last period, sent with the next datagram */
    uint32_t crc_table[256];
    unsigned char buf[BL_LINK_DATAGRAM + 64]; /* receive: room to see an over-long one */
    unsigned char tx[BL_LINK_DATAGRAM];
    _Atomic uint64_t count[BL_LC_COUNT];
    void *storage;
} bl_link;

/* Not RT-safe (allocates): a link on fd (the caller keeps its own fd; the link dup's it).
 * far_max_age: the far direction's max_age; model: the far direction's channel model (copied,
 * its trace included), seed for its streams.  NULL with errno set on failure. */
bl_link *bl_link_open(int fd, int side, int n_joints, int lockstep, double wait_s, int emulate,
                      const struct sockaddr_in *remote, const bl_channel_params *model,
                      uint64_t seed, uint64_t first_wait);
void bl_link_free(bl_link *lk);  /* Not RT-safe: closes the fd, frees. */
void bl_link_reset(bl_link *lk); /* Not RT-safe (touches the ring): empty, k = 0 */
/* The handshake before the loop runs (blocking, up to timeout_s): 0 once both sides have
 * heard each other, -1 on timeout.  Not RT-safe. */
int bl_link_handshake(bl_link *lk, double timeout_s);
/* CRC-32 (IEEE 802.3, reflected, as zlib's crc32).  RT-safe. */
uint32_t bl_link_crc32(const bl_link *lk, const unsigned char *p, size_t n);

#endif
