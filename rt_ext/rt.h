/* rt.h - the hard-period real-time runner: thread, clocks, overrun policy, and what it shares
 * with the supervisor (ring, mailbox, status).  Plain C11, no Python.
 *
 * Field ownership: [rt] written only by the real-time thread; [sup] written only by the
 * supervisor (Python, under the GIL); [init] written before the thread starts, then read-only.
 */
#ifndef BILATERAL_RT_RUNNER_H
#define BILATERAL_RT_RUNNER_H

#include <pthread.h>
#include <stdatomic.h>
#include <stdint.h>

#include "bilateral_rt.h"

#define BL_HIST_BINS 2048 /* wake-latency histogram: 1 us bins, the last one is "or more" */

typedef struct {
    size_t stride;                       /* [init] doubles per record */
    uint64_t capacity;                   /* [init] power of two */
    double *buf;                         /* [init] storage; records written by [rt] */
    _Alignas(64) _Atomic uint64_t head;  /* [rt] */
    _Alignas(64) _Atomic uint64_t tail;  /* [sup] */
    _Alignas(64) _Atomic uint64_t drops; /* [rt] */
} bl_ring;

/* What the supervisor can ask of the loop, applied at a period boundary. */
typedef struct {
    double kp, kv, kd, pe;
    int32_t estop;             /* engaged while nonzero */
    int32_t stop;              /* stop: zero command, then end the thread */
    int32_t force_stop;        /* end now (after zero command) */
    uint32_t reset_count;      /* each increment is one reset request */
    int64_t inject_busy_ns;    /* fault injection: busy-wait this long in every period */
    uint32_t inject_nan_count; /* fault injection: each increment makes one NaN reading */
    int64_t tmax_ns;           /* exact T_max for these gains; <= 0: not checked */
} bl_command;

typedef struct {
    _Atomic uint32_t seq; /* [sup] even: stable, odd: being written */
    bl_command cmd;       /* [sup] */
} bl_mailbox;

typedef struct {
    _Atomic uint64_t periods;            /* [rt] */
    _Atomic uint64_t overruns;           /* [rt] periods whose work ended past the next deadline */
    _Atomic uint64_t missed;             /* [rt] deadlines skipped by the skip policy */
    _Atomic int64_t last_latency_ns;     /* [rt] */
    _Atomic int64_t max_latency_ns;      /* [rt] */
    _Atomic int64_t last_compute_ns;     /* [rt] */
    _Atomic int64_t max_compute_ns;      /* [rt] */
    _Atomic int64_t last_period_ns;      /* [rt] wake to wake */
    _Atomic uint32_t fault_latched;      /* [rt] */
    _Atomic uint32_t fault_active;       /* [rt] */
    _Atomic int32_t state;               /* [rt] enum bl_state */
    _Atomic int32_t reset_pending;       /* [rt] periods a reset request has left; 0: decided
                                        * (or none), see bl_loop.reset_pending */
    _Atomic uint32_t reset_seen;         /* [rt] the mailbox's reset_count the loop has taken:
                                        * once it equals the count written, reset_pending
                                        * speaks of that request */
    _Atomic int32_t running;             /* [rt] 1 while the thread is in its loop */
    _Atomic uint64_t sup_heartbeat;      /* [sup] incremented while the supervisor is alive */
    _Atomic uint64_t hist[BL_HIST_BINS]; /* [rt] wake latency histogram */
} bl_status;

typedef struct {
    int64_t period_ns;
    int priority;                 /* SCHED_FIFO priority; <= 0: do not ask for it */
    int cpu;                      /* < 0: no affinity */
    int64_t spin_ns;              /* > 0: sleep until this long before the deadline, then spin */
    int catch_up;                 /* overrun policy: 1 catch up, 0 skip and re-phase */
    int overrun_limit;            /* consecutive overruns that fault */
    int period_limit_periods;     /* consecutive measured periods over tmax_ns that fault */
    int64_t tmax_ns;              /* exact T_max at start (the mailbox carries later values) */
    int64_t heartbeat_timeout_ns; /* <= 0: not checked */
    int64_t max_stall_ns;         /* a wake this late, or this much longer than a period after
                              * the last one, faults (BL_FAULT_STALL); <= 0: not checked */
    uint64_t max_periods;         /* 0: until told to stop */
    int stop_periods;             /* zero-command periods before the thread ends on a stop */
    int lock_memory;
} bl_rt_params;

typedef struct {
    bl_loop *L;      /* [init] the loop; the thread owns its state while running */
    bl_rt_params rp; /* [init] */
    bl_ring ring;
    bl_mailbox mbox;
    bl_status st;
    double *rec; /* [init] scratch record */
    pthread_t thread;
    int started;
    /* what start() obtained, for the start-up report [init, written by start] */
    int sched_policy, sched_priority, rt_fallback, sched_errno;
    int mlock_ok, mlock_errno, affinity_ok, affinity_errno;
    _Atomic int64_t t_start_ns; /* [rt] monotonic time of period 0's deadline */
} bl_rt;

/* ring.c */
int bl_ring_init(bl_ring *r, size_t stride, uint64_t capacity); /* Not RT-safe: allocates. */
void bl_ring_free(bl_ring *r);                                  /* Not RT-safe. */
int bl_ring_push(bl_ring *r, const double *rec); /* RT-safe [rt]: a full ring drops, counts */
uint64_t bl_ring_pop(bl_ring *r, double *out, uint64_t max); /* wait-free [sup], the drain */
void bl_mailbox_write(bl_mailbox *m, const bl_command *c);   /* wait-free [sup] */
int bl_mailbox_read(bl_mailbox *m, bl_command *out);         /* RT-safe [rt]: one try, 0 if torn */

/* rt.c */
/* Not RT-safe: allocates the ring and the scratch record. */
int bl_rt_init(bl_rt *R, bl_loop *L, const bl_rt_params *rp, uint64_t ring_capacity);
/* Not RT-safe: mlockall, pthread_create, the scheduler and affinity calls. */
int bl_rt_start(bl_rt *R);
int bl_rt_join(bl_rt *R, int64_t timeout_ns); /* Not RT-safe: waits for the thread. */
void bl_rt_free(bl_rt *R);                    /* Not RT-safe. */
int64_t bl_now_ns(void);                      /* RT-safe: clock_gettime(CLOCK_MONOTONIC). */
/* fn(arg) on a new thread at SCHED_FIFO `priority` (> 0), or on the normal scheduler when
 * priority is 0 or FIFO is refused (EPERM: no CAP_SYS_NICE or RLIMIT_RTPRIO); *fifo says
 * which it got.  0 or an errno.  The drive emulators' threads.  Not RT-safe. */
int bl_thread_start(pthread_t *t, int priority, void *(*fn)(void *), void *arg, int *fifo);

#endif
