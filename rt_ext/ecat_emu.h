/* ecat_emu.h - an emulated EtherCAT segment: 2 x joints ESCs (ecat_esc.h) in a line, each
 * with a CiA 402 drive (cia402.h) in front of the one shared plant (bl_plant_only), and the
 * thread that answers frames on an AF_PACKET socket.  _rt.EcatSlaves (module_ecat.c) is its
 * Python face.
 *
 * Files: ecat_emu.c (the segment, the per-frame path, the hand-offs to Python),
 * ecat_emu_drive.c (the drive model and the plant's clock), ecat_emu_thread.c (the socket and
 * the thread).
 *
 * Per cyclic frame (a logical datagram that reaches SM2/SM3 of a slave in SAFE-OP or OP),
 * with a slave in OP, as the CAN emulator does per SYNC (hil/can_emulator.py): the plant is
 * brought to t_k with the outputs that were active (lock-step: one period T per cyclic
 * frame; wall clock: the time that passed), each drive takes over the RxPDO received since
 * the last cycle, the plant is sensed at t_k and each TxPDO written into SM3; then the frame's
 * datagrams run, and an RxPDO they write waits for the next cycle.  A slave entering INIT
 * gives the next run a fresh plant.
 *
 * Ownership: [init] before the first frame; [rt] only by the holder of the segment's process
 * lock (`busy`: the thread while it runs, else the Python caller of process() or of a
 * control call); [sup] only by Python, with the GIL; [pub] written by [rt], read by Python.
 */
#ifndef BILATERAL_ECAT_EMU_H
#define BILATERAL_ECAT_EMU_H

#include <pthread.h>
#include <stdatomic.h>
#include <stdint.h>

#include "bilateral_rt.h"
#include "can_emu_drive.h"
#include "ecat_esc.h"
#include "rt.h"

#define BL_EMU_MAX_SLAVES (2 * BL_MAX_JOINTS)
#define BL_EMU_CMDQ 64  /* control commands queued for the thread */
#define BL_EMU_EMCYQ 16 /* emergencies per drive waiting for Python's CoE server */
#define BL_EMU_FRAME_MAX 1536
/* the error code of a drive's command watchdog trip (CiA 301: RPDO timeout), as on CAN */
#define BL_EMU_WATCHDOG_ERROR 0x8250
#define BL_EMU_OVERCURRENT_ERROR 0x2310

/* control commands ([sup] -> [rt]) */
enum {
    BL_EMU_CMD_AL_ERROR = 1,
    BL_EMU_CMD_DRIVE_SET,
    BL_EMU_CMD_RESET_PLANT,
    BL_EMU_CMD_REG_WRITE,
    BL_EMU_CMD_MBX /* a mailbox was posted or taken: let the thread move the buffers */
};
/* drive_set keys */
enum {
    BL_EMU_KEY_CONTROLWORD = 1, /* as an SDO write of 0x6040: through the state machine now */
    BL_EMU_KEY_ERROR_CODE,      /* a drive fault with this 0x603F code */
    BL_EMU_KEY_OVERCURRENT,     /* 1: an over-current fault, 2: ... whose cause persists,
                                 * 0: the persisting cause is gone */
    BL_EMU_KEY_WATCHDOG_MS      /* the drive's own command watchdog, 0 off */
};

typedef struct {
    int32_t op, slave, key;
    uint16_t n;
    int64_t value;
    uint8_t data[8];
} bl_emu_cmd;

/* One drive's CiA 402 model ([rt]); the C twin of hil/cia402.py's Drive402.  The model
 * proper (state, controlword, command, output, error, the fault counters) is the one the CAN
 * emulator's C drives share (can_emu_drive.h); the rest is EtherCAT's timing. */
typedef struct {
    union {
        struct {
            BL_402_DRIVE_FIELDS
        };
        bl_402_drive core;
    };
    int pending; /* an RxPDO for the next cycle */
    uint16_t pend_cw;
    int32_t pend_cmd;
    int armed;     /* the command watchdog runs from the first process data on */
    uint64_t pd_k; /* the cycle due when the last process data came */
    int64_t pd_ns; /* ... and its time */
    int wd_ms, power_on_wd_ms;
    double wd_periods;
    uint32_t enc; /* the last sensed readings, in the TxPDO */
    int16_t force_mv;
    uint64_t cycles;
} bl_emu_drive;

/* What Python reads of one slave: a seqlock snapshot, as rt.h's mailbox ([pub]). */
typedef struct {
    uint16_t statusword, controlword, error_code, al_status, al_code;
    uint8_t error_register;
    int32_t command_uv;
    int32_t state;
    double output;
    uint32_t position;   /* the encoder counter register of the last TxPDO (0x6064) */
    int16_t force_mv;    /* the force reading of the last TxPDO (0x2013) */
    int32_t watchdog_ms; /* the drive's command watchdog (0x2010) */
    uint64_t watchdog_trips, fault_resets, fault_resets_refused, cycles, wkc, sm_watchdog_expiries;
    uint64_t inits; /* times the slave entered INIT: each is a new session of its mailbox */
} bl_emu_slave_pub;

/* The mailbox and emergency hand-offs of one slave, single producer / single consumer. */
typedef struct {
    /* SM0 -> Python: [rt] fills out[] and sets out_state 1; Python copies and sets 0 */
    _Atomic int out_state;
    uint16_t out_len;
    uint8_t out[BL_ESC_MBX_MAX];
    /* Python -> SM1: 0 free; Python fills in[] and sets 1; [rt] moves it into SM1 (2); the
     * master's read of SM1 frees it (0) */
    _Atomic int in_state;
    uint16_t in_len;
    uint8_t in[BL_ESC_MBX_MAX];
    _Atomic uint32_t emcy_head;  /* [rt] */
    _Atomic uint32_t emcy_tail;  /* [sup] */
    uint32_t emcy[BL_EMU_EMCYQ]; /* code | error register << 16 */
    _Atomic uint32_t pub_seq;
    bl_emu_slave_pub pub;
    uint64_t inits; /* [rt] entries into INIT, published in pub */
} bl_emu_handoff;

typedef struct bl_ecat_emu_s {
    /* [init] */
    int n_slaves, n_joints;
    int lockstep, complete_access, watchdog_off, priority;
    bl_plant_only plant;
    double period_ns, h_ns;
    int64_t t0_ns;
    int fd; /* the AF_PACKET socket (-1: none) */
    int ifindex;
    int wake_fd; /* eventfd: Python -> thread, a command is queued */
    int mbx_fd;  /* eventfd: thread -> Python, a mailbox message or an emergency is waiting */
    /* [rt] */
    bl_esc esc[BL_EMU_MAX_SLAVES];
    bl_emu_drive drive[BL_EMU_MAX_SLAVES];
    double applied[2 * BL_MAX_JOINTS];
    uint64_t k;      /* the next plant cycle */
    int64_t sub;     /* wall clock: sub-steps integrated */
    double wall_ref; /* wall clock: the time (ns) the plant is integrated up to */
    int64_t work_ns_max;
    _Atomic int busy; /* the process lock */
    /* [sup] -> [rt] */
    bl_emu_cmd cmdq[BL_EMU_CMDQ];
    _Atomic uint32_t cmd_head; /* [sup] */
    _Atomic uint32_t cmd_tail; /* [rt] */
    _Atomic int32_t inj_drop, inj_corrupt, inj_delay_n, inj_silent, inj_link_down;
    _Atomic int64_t inj_delay_ns;
    /* [pub] counters (one writer: bumped by relaxed load + store) */
    _Atomic uint64_t frames, malformed, foreign, dropped, silenced, link_down_frames, delayed,
        corrupted, cyclic, sent, send_errors, recv_errors, commands, sessions, work_ns_total;
    _Atomic int64_t pub_work_ns_max;
    _Atomic uint64_t pub_k; /* the plant cycles of this session (k) */
    /* the thread: [sup] starts and joins it */
    pthread_t thread;
    int thread_started;
    _Atomic int stop;
    _Atomic int priority_ok;
    bl_emu_handoff ho[BL_EMU_MAX_SLAVES];
    /* the per-cycle plant samples of `bilateral hil --live` (record layout, bilateral_rt.h):
     * head and records written by [rt], the tail by Python holding the GIL (samples()); set
     * up by [sup] before the thread starts (its own 64-byte aligned allocation: bl_ring's
     * counters sit on cache lines of their own); NULL: off.  A full ring drops (counted). */
    bl_ring *samples;
} bl_ecat_emu;

/* count one on a [pub] counter: one writer, so a relaxed load and store.  RT-safe. */
#define BL_EMU_BUMP(x)                                                                             \
    atomic_store_explicit(&(x), atomic_load_explicit(&(x), memory_order_relaxed) + 1,              \
                          memory_order_relaxed)

/* ---- ecat_emu.c ------------------------------------------------------------------------- */

/* Not RT-safe: allocates the segment (2 x p->n_joints slaves) with the SII images
 * eeprom[i] (len[i] bytes, copied).  NULL on a bad image or out of memory (*why says which). */
bl_ecat_emu *bl_ecat_emu_create(const bl_params *p, const double *profile_t,
                                const double *profile_f, const uint8_t *const *eeprom,
                                const size_t *len, int lockstep, int watchdog_off,
                                int complete_access, int drive_wd_ms, int eeprom_8byte,
                                const char **why);
void bl_ecat_emu_destroy(bl_ecat_emu *E); /* Not RT-safe; the thread must be stopped. */

/* The process lock: RT-safe, spins (its holders hold it for one frame or command). */
void bl_ecat_emu_lock(bl_ecat_emu *E);
void bl_ecat_emu_unlock(bl_ecat_emu *E);
/* One frame in place, at time now (the lock held).  The length to send back, 0 for no answer
 * (an injected drop, silence, link down), -1 malformed, -2 not EtherCAT; *delay_ns the
 * injected delay before the answer.  RT-safe. */
int bl_ecat_emu_frame(bl_ecat_emu *E, uint8_t *frame, size_t len, int64_t now_ns,
                      int64_t *delay_ns);
/* No frame: queued commands, the watchdogs, the hand-offs (the lock held).  RT-safe. */
void bl_ecat_emu_idle(bl_ecat_emu *E, int64_t now_ns);
/* Queue a control command ([sup]); 0, or -1 when the queue is full.  RT-safe. */
int bl_ecat_emu_post(bl_ecat_emu *E, const bl_emu_cmd *c);
/* The slave's snapshot ([sup] side of the seqlock).  RT-safe. */
void bl_ecat_emu_read_pub(bl_ecat_emu *E, int slave, bl_emu_slave_pub *out);
int64_t bl_ecat_now_ns(void); /* CLOCK_MONOTONIC.  RT-safe. */
/* Tell Python a mailbox message or an emergency is waiting (one write to mbx_fd).  RT-safe. */
void bl_ecat_emu_notify(bl_ecat_emu *E);

/* ---- ecat_emu_drive.c: [rt], RT-safe ---------------------------------------------------- */
void bl_emu_drive_power_on(bl_ecat_emu *E, int i);
void bl_emu_session(bl_ecat_emu *E, int power_on); /* fresh plant; drives new session */
/* A cyclic frame at now: the plant cycle and every drive's, the TxPDOs into SM3. */
void bl_emu_cycle(bl_ecat_emu *E, int64_t now_ns);
void bl_emu_drive_receive(bl_ecat_emu *E, int i, uint16_t cw, int32_t cmd, int64_t now_ns);
void bl_emu_drive_leave(bl_ecat_emu *E, int i, int64_t now_ns);
void bl_emu_drive_timers(bl_ecat_emu *E, int64_t now_ns);
void bl_emu_drive_set(bl_ecat_emu *E, int i, int key, int64_t value, int64_t now_ns);
void bl_emu_drive_txpdo(bl_ecat_emu *E, int i);

/* ---- ecat_emu_thread.c: Not RT-safe (set-up), the thread itself is ---------------------- */
int bl_ecat_emu_open(bl_ecat_emu *E, const char *ifname, const char **why); /* 0 or -errno */
int bl_ecat_emu_start(bl_ecat_emu *E);                                      /* 0 or errno */
void bl_ecat_emu_stop(bl_ecat_emu *E);
void bl_ecat_emu_close(bl_ecat_emu *E);
/* Sleep until CLOCK_MONOTONIC reaches t (an injected answer delay): blocks, on purpose. */
void bl_ecat_sleep_until(int64_t t_ns);

#endif
