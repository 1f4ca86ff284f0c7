/* can_driver.h - state of the `can` driver (see can_driver.c).
 * [init] written before the loop runs (module_loop.c, bl_can_attach); everything else is written
 * only by the loop's thread.  [pub] fields are atomics the loop's thread publishes for other
 * threads (Loop.can_stats, called by the supervisor's drain and main threads while the loop
 * runs); the rest is read by the loop's thread alone. */
#ifndef BILATERAL_CAN_DRIVER_H
#define BILATERAL_CAN_DRIVER_H

#include <stdatomic.h>
#include <stdint.h>

#include "bilateral_rt.h"

/* why the driver faulted the loop (first cause kept until a reset clears it) */
enum bl_can_fault {
    BL_CAN_OK = 0,
    BL_CAN_TPDO_MISSING = 1, /* a drive's TPDO missing for missing_limit periods */
    BL_CAN_EMCY = 2,         /* a drive sent an emergency */
    BL_CAN_DRIVE_FAULT = 3,  /* statusword shows fault */
    BL_CAN_NOT_ENABLED = 4,  /* statusword left operation enabled */
    BL_CAN_BUS_OFF = 5,
    BL_CAN_ERROR_PASSIVE = 6,
    BL_CAN_TX_ERROR = 7,
    BL_CAN_BUS_GONE = 8,
    BL_CAN_TPDO_STALE = 9 /* missing for the limit, and what came answered older SYNCs */
};

/* The TPDO's encoder word: the register in bits 0-23, the SYNC counter it answers in 24-31
 * (src/bilateral/bus/can/protocol.py, ENCODER_WIRE_BITS). */
#define BL_CAN_ENCODER_BITS 24
#define BL_CAN_ENCODER_MASK 0x00FFFFFFu

typedef struct {
    int fd;                      /* [init] the python-can bus's fileno() */
    int n_joints;                /* [init] */
    int node[2][BL_MAX_JOINTS];  /* [init] node ids: [side][joint] */
    int64_t wait_ns;             /* [init] longest wait for TPDOs after SYNC */
    int missing_limit;           /* [init] */
    uint8_t sync_counter;        /* the counter this period's SYNC carried */
    int fresh[2][BL_MAX_JOINTS]; /* answered this period's SYNC */
    int have_seen[2][BL_MAX_JOINTS];
    int missing[2][BL_MAX_JOINTS];   /* consecutive periods without a fresh TPDO */
    int stale_run[2][BL_MAX_JOINTS]; /* 1: a stale one came since the last fresh one */
    uint16_t statusword[2][BL_MAX_JOINTS];
    uint32_t reg[2][BL_MAX_JOINTS];
    int16_t force_raw[2][BL_MAX_JOINTS];
    /* fault reset (recover): the controlword each drive is sent while it runs */
    uint16_t cw_recover[2][BL_MAX_JOINTS];
    int recovering;     /* a walk is under way (recover() called in it) */
    uint64_t recover_k; /* L->k of the last recover() call */
    int read_fault;     /* the last read() found a cause */
    int fault_now;
    int fault_kind, fault_node; /* the first cause, kept until a recovery */
    uint32_t fault_code;
    /* [pub] the same three packed (kind | node << 8 | code << 16), stored whenever they
     * change, so a reader never sees the kind of one fault with the code of another */
    _Atomic uint64_t fault_pub;
    /* [pub] counters: one writer, so each is bumped by a relaxed load and store (BL_BUMP),
     * with no locked read-modify-write on the real-time path */
    _Atomic uint64_t periods, frames_rx, frames_tx, malformed, stale, emcy, other, tx_errors;
    _Atomic uint64_t recoveries, fault_resets_sent;
} bl_can_driver;

/* count one on a [pub] counter.  RT-safe; the loop's thread only. */
#define BL_BUMP(x)                                                                                 \
    atomic_store_explicit(&(x), atomic_load_explicit(&(x), memory_order_relaxed) + 1,              \
                          memory_order_relaxed)
#define BL_CAN_FAULT_PUB(kind, node, code)                                                         \
    ((uint64_t)(uint8_t)(kind) | (uint64_t)(uint8_t)(node) << 8 | (uint64_t)(uint32_t)(code) << 16)

/* Not RT-safe (once, before the loop runs). */
void bl_can_attach(bl_loop *L, bl_can_driver *c);
/* RT-safe, all four. */
int bl_can_read(bl_driver *d, bl_loop *L, double t);
int bl_can_write(bl_driver *d, bl_loop *L, double t);
void bl_can_safe_stop(bl_driver *d, bl_loop *L);
int bl_can_recover(bl_driver *d, bl_loop *L);

#endif
