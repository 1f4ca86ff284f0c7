/* rt.c - the hard-period runner: one pthread that runs bl_loop_period() at absolute deadlines.
 *
 * The thread never takes the GIL, allocates, logs or touches the disk once it is in its loop.
 * It talks to the supervisor only through the ring, the mailbox and the status atomics
 * (rt.h).  Everything before the loop (thread creation, scheduling, memory locking) is the
 * non-real-time start-up and is reported back for the start-up report.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <math.h>
#include <sched.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/prctl.h>
#include <time.h>

#include "rt.h"

/* RT-safe (vDSO clock read). */
int64_t bl_now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

/* Absolute sleep: a relative sleep would add each period's wake-up error to the next.
 * RT-safe (the only blocking call the loop makes is this intended one). */
static void sleep_until(int64_t t)
{
    struct timespec ts;
    ts.tv_sec = (time_t)(t / 1000000000LL);
    ts.tv_nsec = (long)(t % 1000000000LL);
    while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR)
        ;
}

/* Sleep until spin_ns before the deadline, then spin on the clock: trades a core for a
 * wake-up error of a few microseconds.  RT-safe. */
static int64_t wait_for(int64_t deadline, int64_t spin_ns)
{
    int64_t now;
    if (spin_ns <= 0) {
        sleep_until(deadline);
        return bl_now_ns();
    }
    if (deadline - spin_ns > bl_now_ns())
        sleep_until(deadline - spin_ns);
    do
        now = bl_now_ns();
    while (now < deadline);
    return now;
}

/* Touch the stack the loop will use, so its pages are resident (and locked) before the
 * first period rather than faulted in during one.  Not called in the loop. */
static void prefault_stack(void)
{
    volatile unsigned char buf[64 * 1024];
    size_t i;
    for (i = 0; i < sizeof buf; i += 4096)
        buf[i] = 0;
}

/* Fault injection (inject_busy_ns): burn the time a slow period would take.  RT-safe: it
 * spins on the clock, no system call but clock_gettime. */
static void busy_wait(int64_t ns)
{
    int64_t end = bl_now_ns() + ns;
    while (bl_now_ns() < end)
        ;
}

/* Take a mailbox command into the loop at a period boundary.  RT-safe. */
static void apply_command(bl_rt *R, const bl_command *c, bl_command *prev)
{
    bl_loop *L = R->L;
    /* gains change at this period boundary, never in the middle of a step */
    L->p.ctl.kp = c->kp;
    L->p.ctl.kv = c->kv;
    L->p.ctl.kd = c->kd;
    L->p.ctl.pe = c->pe;
    if (c->reset_count != prev->reset_count)
        bl_loop_request_reset(L);
    if (c->inject_nan_count != prev->inject_nan_count)
        L->inject_nan = 1;
    *prev = *c;
}

/* Latency into the status atomics and the histogram.  RT-safe. */
static void record_latency(bl_status *st, int64_t lat)
{
    int64_t us = lat / 1000;
    if (us < 0)
        us = 0;
    if (us >= BL_HIST_BINS)
        us = BL_HIST_BINS - 1;
    atomic_fetch_add_explicit(&st->hist[us], 1, memory_order_relaxed);
    atomic_store_explicit(&st->last_latency_ns, lat, memory_order_relaxed);
    if (lat > atomic_load_explicit(&st->max_latency_ns, memory_order_relaxed))
        atomic_store_explicit(&st->max_latency_ns, lat, memory_order_relaxed);
}

/* The thread.  Everything inside the while loop is RT-safe. */
static void *rt_main(void *arg)
{
    bl_rt *R = (bl_rt *)arg;
    bl_loop *L = R->L;
    const bl_rt_params *rp = &R->rp;
    bl_status *st = &R->st;
    bl_command cmd, prev;
    int64_t next, wake, prev_wake = 0, end, t0;
    uint64_t hb_seen;
    int64_t hb_time;
    int consecutive_overruns = 0, consecutive_long = 0, stopping = 0;
    uint64_t overruns = 0;

    prctl(PR_SET_TIMERSLACK, 1UL, 0, 0, 0); /* wake-ups are not to be coalesced */
    prefault_stack();
    memset(&prev, 0, sizeof prev);
    while (!bl_mailbox_read(&R->mbox, &prev))
        ;
    cmd = prev;

    /* period 0 starts on the next whole period boundary from now */
    t0 = bl_now_ns() + rp->period_ns;
    atomic_store(&R->t_start_ns, t0);
    next = t0;
    hb_seen = atomic_load(&st->sup_heartbeat);
    hb_time = t0;
    atomic_store(&st->running, 1);

    for (;;) {
        uint32_t ext = 0;
        int64_t lat, compute;

        wake = wait_for(next, rp->spin_ns);
        lat = wake - next;

        if (bl_mailbox_read(&R->mbox, &cmd))
            apply_command(R, &cmd, &prev);
        else
            cmd = prev;

        /* causes the runner sees; each clears by itself when its condition goes away */
        {
            uint64_t hb = atomic_load_explicit(&st->sup_heartbeat, memory_order_relaxed);
            if (hb != hb_seen) {
                hb_seen = hb;
                hb_time = wake;
            } else if (rp->heartbeat_timeout_ns > 0 && wake - hb_time > rp->heartbeat_timeout_ns) {
                ext |= BL_FAULT_HEARTBEAT;
            }
        }
        if (cmd.estop)
            ext |= BL_FAULT_ESTOP;
        /* A stall (the whole process stopped, a host pause, a blocked page fault): the
         * drives held the last command all through it.  Seen as a wake far past its
         * deadline, or, when the stall hit the previous period's work and the skip policy
         * re-phased past it, as a gap since the previous wake.  The gap is compared whole,
         * as a drive's watchdog compares the time since its last command. */
        if (rp->max_stall_ns > 0 &&
            (lat > rp->max_stall_ns || (prev_wake && wake - prev_wake > rp->max_stall_ns)))
            ext |= BL_FAULT_STALL;
        if (consecutive_overruns >= rp->overrun_limit)
            ext |= BL_FAULT_OVERRUN;
        if (prev_wake && cmd.tmax_ns > 0 && wake - prev_wake > cmd.tmax_ns)
            consecutive_long++;
        else if (prev_wake)
            consecutive_long = 0;
        if (consecutive_long >= rp->period_limit_periods)
            ext |= BL_FAULT_PERIOD;
        if (prev_wake)
            atomic_store_explicit(&st->last_period_ns, wake - prev_wake, memory_order_relaxed);
        prev_wake = wake;

        if ((cmd.stop || cmd.force_stop || (rp->max_periods && L->k >= rp->max_periods)) &&
            !stopping)
            /* even a forced stop runs two zero-command periods: a synchronous drive applies
             * a command at the next SYNC, so the zero (and CAN's in-band shutdown) sent in
             * the first takes effect only at the SYNC of the second */
            stopping = cmd.force_stop ? 2 : (rp->stop_periods > 1 ? rp->stop_periods : 2);
        L->zero_command = stopping > 0;
        L->fault_external = ext;

        if (cmd.inject_busy_ns > 0)
            busy_wait(cmd.inject_busy_ns);
        bl_loop_period(L, R->rec);
        end = bl_now_ns();
        compute = end - wake;

        /* the deadline of this period's work is the next period's start */
        if (end > next + rp->period_ns) {
            overruns++;
            consecutive_overruns++;
            atomic_store_explicit(&st->overruns, overruns, memory_order_relaxed);
        } else {
            consecutive_overruns = 0;
        }
        R->rec[BL_F_T] = (double)(next - t0) * 1e-9;
        R->rec[BL_F_WAKE_LATENCY_NS] = (double)lat;
        R->rec[BL_F_COMPUTE_NS] = (double)compute;
        R->rec[BL_F_OVERRUNS] = (double)overruns;
        bl_ring_push(&R->ring, R->rec);

        record_latency(st, lat);
        atomic_store_explicit(&st->last_compute_ns, compute, memory_order_relaxed);
        if (compute > atomic_load_explicit(&st->max_compute_ns, memory_order_relaxed))
            atomic_store_explicit(&st->max_compute_ns, compute, memory_order_relaxed);
        atomic_store_explicit(&st->fault_latched, L->fault_latched, memory_order_relaxed);
        atomic_store_explicit(&st->fault_active, L->fault_active, memory_order_relaxed);
        atomic_store_explicit(&st->state, L->state, memory_order_relaxed);
        atomic_store_explicit(&st->reset_pending, L->reset_pending, memory_order_relaxed);
        /* last, with release: a reader that acquires reset_seen first sees the fault word and
         * reset_pending of the period that took that request (RealTime_status) */
        atomic_store_explicit(&st->reset_seen, prev.reset_count, memory_order_release);
        atomic_store_explicit(&st->periods, L->k, memory_order_release);

        if (stopping && --stopping == 0)
            break;

        next += rp->period_ns;
        if (!rp->catch_up && end > next) {
            /* skip: re-phase on the grid, counting the deadlines that went by */
            int64_t behind = (end - next) / rp->period_ns + 1;
            next += behind * rp->period_ns;
            atomic_fetch_add_explicit(&st->missed, (uint64_t)behind, memory_order_relaxed);
        }
    }
    /* safe state on the way out, whatever the driver */
    L->drv.safe_stop(&L->drv, L);
    atomic_store(&st->state, L->fault_latched ? BL_STATE_FAULT : BL_STATE_STOPPED);
    atomic_store(&st->running, 0);
    return NULL;
}

/* Allocate the ring and the scratch record.  Not RT-safe. */
int bl_rt_init(bl_rt *R, bl_loop *L, const bl_rt_params *rp, uint64_t ring_capacity)
{
    bl_command c;
    memset(R, 0, sizeof *R);
    R->L = L;
    R->rp = *rp;
    if (bl_ring_init(&R->ring, (size_t)BL_STRIDE(L->p.n_joints), ring_capacity))
        return -1;
    R->rec = (double *)calloc((size_t)BL_STRIDE(L->p.n_joints), sizeof(double));
    if (!R->rec) {
        bl_ring_free(&R->ring);
        return -1;
    }
    memset(&c, 0, sizeof c);
    c.kp = L->p.ctl.kp;
    c.kv = L->p.ctl.kv;
    c.kd = L->p.ctl.kd;
    c.pe = L->p.ctl.pe;
    c.tmax_ns = rp->tmax_ns;
    atomic_init(&R->mbox.seq, 0);
    bl_mailbox_write(&R->mbox, &c);
    atomic_init(&R->st.state, BL_STATE_ARMED);
    return 0;
}

/* Lock memory, create the thread with SCHED_FIFO (falling back to the normal scheduler
 * when that is refused, and saying so), pin it.  Not RT-safe. */
int bl_rt_start(bl_rt *R)
{
    pthread_attr_t attr;
    struct sched_param sp;
    int rc;

    if (R->rp.lock_memory) {
        R->mlock_ok = mlockall(MCL_CURRENT | MCL_FUTURE) == 0;
        R->mlock_errno = R->mlock_ok ? 0 : errno;
    }
    pthread_attr_init(&attr);
    pthread_attr_setstacksize(&attr, 1 << 20);
    if (R->rp.cpu >= 0) {
        cpu_set_t set;
        CPU_ZERO(&set);
        CPU_SET(R->rp.cpu, &set);
        R->affinity_errno = pthread_attr_setaffinity_np(&attr, sizeof set, &set);
        R->affinity_ok = R->affinity_errno == 0;
    }
    rc = EPERM;
    if (R->rp.priority > 0) {
        pthread_attr_setinheritsched(&attr, PTHREAD_EXPLICIT_SCHED);
        pthread_attr_setschedpolicy(&attr, SCHED_FIFO);
        memset(&sp, 0, sizeof sp);
        sp.sched_priority = R->rp.priority;
        pthread_attr_setschedparam(&attr, &sp);
        rc = pthread_create(&R->thread, &attr, rt_main, R);
        R->sched_errno = rc;
    }
    if (rc) {
        /* refused (no CAP_SYS_NICE or RLIMIT_RTPRIO): run, but on the normal scheduler */
        pthread_attr_setinheritsched(&attr, PTHREAD_INHERIT_SCHED);
        R->rt_fallback = R->rp.priority > 0;
        rc = pthread_create(&R->thread, &attr, rt_main, R);
    }
    pthread_attr_destroy(&attr);
    if (rc)
        return rc;
    R->started = 1;
    {
        int policy;
        if (pthread_getschedparam(R->thread, &policy, &sp) == 0) {
            R->sched_policy = policy;
            R->sched_priority = sp.sched_priority;
        }
    }
    return 0;
}

/* Wait for the thread to end, at most timeout_ns (< 0: forever).  Returns 0 when it has
 * ended, ETIMEDOUT otherwise.  Not RT-safe (called without the GIL). */
int bl_rt_join(bl_rt *R, int64_t timeout_ns)
{
    int rc;
    if (!R->started)
        return 0;
    if (timeout_ns < 0) {
        rc = pthread_join(R->thread, NULL);
    } else {
        struct timespec ts;
        int64_t t;
        clock_gettime(CLOCK_REALTIME, &ts);
        t = (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec + timeout_ns;
        ts.tv_sec = (time_t)(t / 1000000000LL);
        ts.tv_nsec = (long)(t % 1000000000LL);
        rc = pthread_timedjoin_np(R->thread, NULL, &ts);
    }
    if (rc == 0) {
        R->started = 0;
        if (R->rp.lock_memory && R->mlock_ok)
            munlockall();
    }
    return rc;
}

/* Not RT-safe. */
void bl_rt_free(bl_rt *R)
{
    bl_ring_free(&R->ring);
    free(R->rec);
    R->rec = NULL;
}

int bl_thread_start(pthread_t *t, int priority, void *(*fn)(void *), void *arg, int *fifo)
{
    *fifo = 0;
    if (priority > 0) {
        pthread_attr_t attr;
        struct sched_param sp;
        int rc;
        pthread_attr_init(&attr);
        memset(&sp, 0, sizeof sp);
        sp.sched_priority = priority;
        pthread_attr_setinheritsched(&attr, PTHREAD_EXPLICIT_SCHED);
        pthread_attr_setschedpolicy(&attr, SCHED_FIFO);
        pthread_attr_setschedparam(&attr, &sp);
        rc = pthread_create(t, &attr, fn, arg);
        pthread_attr_destroy(&attr);
        if (rc != EPERM) {
            *fifo = rc == 0;
            return rc;
        }
    }
    return pthread_create(t, NULL, fn, arg);
}
