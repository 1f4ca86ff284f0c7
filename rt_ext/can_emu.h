/* can_emu.h - the CAN drive emulator's per-frame path in C (hil/can_emulator.py): SYNC ->
 * plant -> TPDO and RPDO -> command, on a thread that owns the bus fd (the virtual bus's data
 * socket or a SocketCAN socket: both carry struct can_frame).  _rt.CanEmu (can_emu_py.c) is
 * its Python face.
 *
 * The C twin of DriveEmulator._on_sync, CanDrive.on_rpdo, Drive402 (hil/cia402.py: cycle,
 * controlword, the watchdog, faults) and DrivenPlant (hil/plant_drive.py), operation for
 * operation, so a lock-step run integrates to the bit what the Python path and `bilateral
 * simulate` integrate.  The drive model proper is can_emu_drive.c's, the state machine
 * cia402.c's and the plant plant_only.c's: the ones the EtherCAT emulator's drives
 * (ecat_emu_drive.c) use.
 *
 * Hand-off: the state below is owned by one side at a time.  Python *engages* the path (it
 * writes the drives' and the plant's state here, then the thread reads the bus) when no fault
 * injection, history or live feed needs the Python path.  A frame Python has work for (NMT,
 * an SDO request to one of these nodes, a CAN FD frame) stops the thread's reading: the frame
 * waits in `handoff`, Python is told on notify_fd, *disengages* (it takes the state back) and
 * handles the frame, then engages again.  So frames are handled in the bus's order, by one
 * side.  The C path itself counts as frames_ignored, as Python does, the frames Python counts
 * so (EFF, RTR, error frames, a read that is not one struct can_frame nor one canfd_frame),
 * and drops uncounted, as Python does, any other standard id (no node's SDO, not NMT).
 *
 * Sending: the thread never blocks on the bus (MSG_DONTWAIT): a frame the bus cannot take at
 * once (a full socket buffer, a closed hub) is dropped and counted in the send_errors counter
 * (DriveEmulator.totals()), where the Python path's vbus send waits for room first.
 *
 * Ownership: [init] before the thread starts; [own] by the side that owns the state: the thread
 * while `engaged`, always under the process lock `busy`; Python while not.  Python holds the
 * lock only to copy the state in or out (memcpy; no Python object is built under it, so it
 * never gives up the GIL there); the thread only try-locks it and, when Python holds it, goes
 * back to its poll with a short timeout instead of spinning at its SCHED_FIFO priority.  [sup]
 * only by Python; [rt] only by the thread.
 */
#ifndef BILATERAL_CAN_EMU_H
#define BILATERAL_CAN_EMU_H

#include <pthread.h>
#include <stdatomic.h>
#include <stdint.h>

#include "bilateral_rt.h"
#include "can_emu_drive.h"

#define BL_CANEMU_MAX_DRIVES (2 * BL_MAX_JOINTS)
#define BL_CANEMU_BATCH 64     /* frames read per lock hold */
#define BL_CANEMU_CONTEND_MS 1 /* the thread's poll timeout while Python holds the lock */
#define BL_CANEMU_FRAME_MAX 72 /* a struct canfd_frame: the largest frame handed off */

/* `handoff`: why the thread stopped reading */
enum {
    BL_CANEMU_H_NONE = 0,
    BL_CANEMU_H_FRAME,    /* a frame waits in handoff_frame (handoff_len bytes) */
    BL_CANEMU_H_FAILED,   /* the bus failed (EOF, an error, a closed fd) or the thread exited */
    BL_CANEMU_H_NONFINITE /* a force reading was not finite: bad_force, mid-SYNC (as Python) */
};

/* the per-node counters the C path keeps, in the order of can_emu_py.c's names */
enum {
    BL_CANEMU_C_SYNCS = 0,
    BL_CANEMU_C_TPDOS_SENT,
    BL_CANEMU_C_RPDOS_RECEIVED,
    BL_CANEMU_C_RPDOS_IGNORED,
    BL_CANEMU_C_RPDO_LENGTH_ERRORS,
    BL_CANEMU_C_RPDO_COUNTER_ERRORS,
    BL_CANEMU_C_EMCYS_SENT,
    BL_CANEMU_C_HEARTBEATS_SENT,
    BL_CANEMU_NC /* watchdog_trips, fault_resets, fault_resets_refused: the shared model's */
};
/* the emulator's own counters */
enum {
    BL_CANEMU_E_SYNCS = 0,
    BL_CANEMU_E_SYNCS_IGNORED,
    BL_CANEMU_E_SYNC_COUNTER_ERRORS,
    BL_CANEMU_E_FRAMES_IGNORED,
    BL_CANEMU_E_SEND_ERRORS,
    BL_CANEMU_NE
};

/* One drive node: CanDrive's state, Drive402's included ([init] and [own]). */
typedef struct {
    /* [init] */
    int node_id, index;
    uint32_t tpdo_id, rpdo_id, emcy_id, hb_id;
    /* [own] */
    int nmt; /* NMT state (heartbeat byte): only Python changes it */
    union {  /* the drive model the EtherCAT emulator's drives share (can_emu_drive.h) */
        struct {
            BL_402_DRIVE_FIELDS
        };
        bl_402_drive core;
    };
    int answered;
    int pending, pend_cw, pend_tag; /* process data for the next cycle */
    int32_t pend_cmd;
    int armed;
    int64_t pd_k;
    double pd_wall, wd_s, wd_periods, wd_due; /* seconds of CLOCK_MONOTONIC; inf: none */
    int wd_ms, hb_ms;
    double hb_due;
    int64_t last_enc, last_force_mv, last_echo, last_sw; /* last_sw -1: no TPDO yet */
    uint64_t counts[BL_CANEMU_NC];
} bl_can_emu_drive;

typedef struct {
    /* [init] */
    int n_drives, n_joints, lockstep;
    int fd; /* the emulator's own dup of the bus fd: closed by [sup] once the thread is joined */
    int priority;         /* SCHED_FIFO priority of the thread, 0: normal scheduling */
    double period, h;     /* s; h = period / substeps */
    double saturation;    /* NAN: none */
    bl_plant_only *plant; /* the emulator's _rt.Plant: [own] like the rest */
    int wake_fd;          /* eventfd [sup] -> [rt]: engaged, or stop */
    /* eventfd [rt] -> [sup]: handed off, or exiting; CanEmu.notify() writes it too */
    int notify_fd;
    /* [own] */
    bl_can_emu_drive drive[BL_CANEMU_MAX_DRIVES];
    double applied[BL_CANEMU_MAX_DRIVES];
    int started;
    int64_t k, sub;
    double wall_ref;
    uint64_t counts[BL_CANEMU_NE];
    int64_t work_ns_total, work_ns_max;
    /* `engaged`: written by [sup] under the lock, read by anyone without it (atomic) */
    _Atomic int engaged;
    /* under the lock: `handoff` (BL_CANEMU_H_*) and what goes with it set by [rt], cleared by
     * [sup] once it has taken the state back */
    int handoff, handoff_len;
    uint8_t handoff_frame[BL_CANEMU_FRAME_MAX];
    double bad_force;   /* H_NONFINITE: the reading */
    _Atomic int busy;   /* the process lock */
    _Atomic int stop;   /* [sup] */
    _Atomic int alive;  /* set by [sup] as it starts the thread, cleared by [rt] as it exits */
    pthread_t thread;   /* [sup] starts and joins it */
    int thread_started; /* [sup] */
    int priority_ok;    /* [sup]: the thread runs at `priority` */
} bl_can_emu;

/* Not RT-safe: eventfds; 0 or -errno.  The caller fills the [init] fields first. */
int bl_can_emu_init(bl_can_emu *E);
/* Not RT-safe: closes the eventfds and fd; the thread must be stopped. */
void bl_can_emu_close(bl_can_emu *E);
/* Not RT-safe: the thread, at SCHED_FIFO `priority` where permitted (else normal scheduling,
 * priority_ok 0); 0 or errno (EBADF once stopped: fd is closed then). */
int bl_can_emu_start(bl_can_emu *E);
/* Not RT-safe: joins the thread, then closes fd (the thread never outlives it). */
void bl_can_emu_stop(bl_can_emu *E);
/* The process lock, [sup]'s side: spins with sched_yield until the thread's batch is done.
 * Not RT-safe (the thread uses bl_can_emu_trylock). */
void bl_can_emu_lock(bl_can_emu *E);
int bl_can_emu_trylock(bl_can_emu *E); /* 1: taken.  RT-safe, never waits. */
void bl_can_emu_unlock(bl_can_emu *E); /* RT-safe */
void bl_can_emu_wake(bl_can_emu *E);   /* one write to wake_fd.  RT-safe. */
/* One struct can_frame (the lock held, engaged): 1 handled, 0 Python's (hand it off), -1 a
 * force reading was not finite (bad_force; the SYNC stopped where Python's raises).  RT-safe. */
int bl_can_emu_frame(bl_can_emu *E, const uint8_t *frame, double now);
/* The heartbeat and wall-clock watchdog timers due by now (the lock held).  RT-safe. */
void bl_can_emu_timers(bl_can_emu *E, double now);
double bl_can_emu_next_due(const bl_can_emu *E); /* the earliest timer, inf: none.  RT-safe. */
double bl_can_emu_now(void); /* CLOCK_MONOTONIC, s, as Python's time.monotonic().  RT-safe. */

#endif
