/* bilateral_rt.h - plain-data structs shared by the real-time core of `bilateral`.
 *
 * Nothing here includes Python.h: the core compiles and runs without an interpreter, so
 * it can run on a thread that never takes the GIL.  Only module*.c bind it to Python.
 *
 * Ownership of fields (in the spirit of LinuxCNC HAL): every params struct is written by the
 * non-real-time side before the loop starts and is read-only afterwards, except the live
 * gains (ctl.kp, kv, kd, pe), which the thread that runs bl_loop_period() writes from the
 * mailbox at a period boundary (rt.c, apply_command); every state struct is written only by
 * that thread (bl_plant_only, which no loop runs, by its owner, one call at a time).  Other
 * threads read the loop only through rt.h's atomics and the can driver's [pub] fields.
 *
 * The pure-Python twin, src/bilateral/reference.py, mirrors every function here operation
 * for operation (same order of floating-point operations), which is why the conformance
 * suite can demand agreement to 1e-9 and in practice sees bit-identical rows.
 *
 * One header, over 400 lines on purpose: it is the contract between C and Python (every
 * constant `_rt` exports, the record layout, the params and state structs, the driver
 * interface), and tests/test_contract.py checks it as one.
 */
#ifndef BILATERAL_RT_H
#define BILATERAL_RT_H

#include <stddef.h>
#include <stdint.h>

/* ---- the contract with Python: every limit and scale here is exported by _rt (module.c)
 * and used from there by the Python side; tests/test_contract.py compares the two. ---------- */
#define BL_MAX_JOINTS 16
#define BL_MAX_SUBSTEPS 1000
#define BL_MAX_DELAY 1000000   /* samples, each way: what the delay lines can hold */
#define BL_MIN_REGISTER_BITS 2 /* encoder counter register width */
#define BL_MAX_REGISTER_BITS 32
#define BL_MAX_COUNT_PERIODS 1000000000 /* period counts held in a C int (tracking, reset) */
/* the wire: command in whole uV in an int32, force in whole mN in an int16 (plant.c) */
#define BL_WIRE_COMMAND_STEPS_PER_V 1e6
#define BL_WIRE_COMMAND_MAX_STEPS 2147483647.0
#define BL_WIRE_FORCE_STEPS_PER_N 1e3
#define BL_WIRE_FORCE_MAX_STEPS 32767.0
/* CiA 301 SYNC counter: period k carries k mod 240 + 1, so it is never 0 ("no counter") */
#define BL_SYNC_COUNTER_MAX 240u
static inline uint8_t bl_sync_counter(uint64_t k)
{
    return (uint8_t)(k % BL_SYNC_COUNTER_MAX + 1u);
}
#define BL_MASTER 0
#define BL_SLAVE 1

/* ---- sample record layout (must match src/bilateral/record.py) ------------------------- */
enum bl_header_field {
    BL_F_K,
    BL_F_T,
    BL_F_WAKE_LATENCY_NS,
    BL_F_COMPUTE_NS,
    BL_F_OVERRUNS,
    BL_F_FAULT,
    BL_F_STATE,
    BL_F_AGE_FORWARD,  /* samples: age of the master's sample the slave used (the delay
                        * applied); the constant delay without a channel model */
    BL_F_AGE_BACKWARD, /* the same for the slave's sample the master used */
    BL_F_LOST,         /* bits: 1 this period's master packet lost, 2 the slave's */
    BL_F_COUNT
};
enum bl_joint_field {
    BL_J_Q,
    BL_J_V,
    BL_J_Q_MEAS,
    BL_J_V_EST,
    BL_J_ENC_REG,
    BL_J_TAU,
    BL_J_COMMAND,
    BL_J_APPLIED,
    BL_J_F_EXT,
    BL_J_F_MEAS,
    BL_J_F_STAR,
    BL_J_ENERGY,  /* the passivity observer: the far side's input energy as received minus
                   * this side's output energy; 0 with controller.passivity none */
    BL_J_DAMPING, /* the passivity controller's damping this period (0: none) */
    BL_J_COUNT
};
#define BL_STRIDE(n) (BL_F_COUNT + 2 * (n)*BL_J_COUNT)
#define BL_JCOL(side, joint, n, field)                                                             \
    (BL_F_COUNT + ((side) * (n) + (joint)) * BL_J_COUNT + (field))

/* Fault word bits.  A fault latches and puts every axis at zero command. */
enum bl_fault {
    BL_FAULT_OVERRUN = 1u << 0,   /* K consecutive overruns */
    BL_FAULT_NONFINITE = 1u << 1, /* NaN or Inf in a measurement or the command */
    BL_FAULT_POSITION = 1u << 2,  /* |q_meas| over limits.position */
    BL_FAULT_VELOCITY = 1u << 3,  /* |v_est| over limits.velocity */
    BL_FAULT_COMMAND = 1u << 4,   /* |tau| over limits.command */
    BL_FAULT_TRACKING = 1u << 5,  /* tracking error over its threshold for too long */
    BL_FAULT_HEARTBEAT = 1u << 6, /* the supervisor went silent */
    BL_FAULT_ESTOP = 1u << 7,     /* e-stop engaged */
    BL_FAULT_PERIOD = 1u << 8,    /* measured period over the exact T_max, persistently */
    BL_FAULT_DRIVER = 1u << 9,    /* the driver reported an error in this period */
    BL_FAULT_STALL = 1u << 10,    /* a wake later than max_stall: the drives held the last
                                   * command through it */
    BL_FAULT_CHANNEL = 1u << 11   /* the channel silent for longer than channel.timeout: the
                                   * far side's newest sample is older than max_age */
};

/* Lifecycle states as the loop reports them (the supervisor adds CONFIGURED/ARMED). */
enum bl_state {
    BL_STATE_CONFIGURED = 0,
    BL_STATE_ARMED = 1,
    BL_STATE_RUNNING = 2,
    BL_STATE_STOPPING = 3,
    BL_STATE_STOPPED = 4,
    BL_STATE_FAULT = 5,
    BL_STATE_ENGAGING = 6 /* running, with an engagement offset still being removed */
};

enum bl_velocity { BL_VEL_EXACT = 0, BL_VEL_DIFFERENCE = 1, BL_VEL_FILTERED = 2 };
enum bl_actuation { BL_ACT_IMMEDIATE = 0, BL_ACT_NEXT_SAMPLE = 1 };
enum bl_mode { BL_MODE_FREE = 0, BL_MODE_CONTACT = 1 };
/* controller.architecture (controller.c; model.py ARCHITECTURE_CODES names them) */
enum bl_architecture {
    BL_ARCH_POSITION_POSITION = 0, /* eq. 18 */
    BL_ARCH_FORCE_POSITION = 1,    /* the slave tracks the master; the master feels c2 a f_s */
    BL_ARCH_FOUR_CHANNEL = 2,      /* eq. 18 plus Lawrence's force channels c2, c3, c5, c6 */
    /* `bilateral identify`: no coupling; one drive (ident_side, ident_joint) gets the
     * excitation voltage plus a slow centring loop, every other drive zero (controller.c) */
    BL_ARCH_IDENTIFY = 3
};

/* controller.passivity (controller.c; model.py PASSIVITY_CODES names them) */
enum bl_passivity {
    BL_PASSIVITY_NONE = 0,
    BL_PASSIVITY_OBSERVER = 1, /* the observers, recorded; nothing acts */
    BL_PASSIVITY_TDPA = 2      /* the observers and the passivity controller */
};
/* channel.* (channel.c; model.py CHANNEL_DELAY_CODES / CHANNEL_LOSS_CODES name them) */
enum bl_channel_delay {
    BL_CHAN_DELAY_CONSTANT = 0, /* every packet d_min samples */
    BL_CHAN_DELAY_UNIFORM = 1,  /* uniform integer in [d_min, d_max] */
    BL_CHAN_DELAY_TRACE = 2     /* replayed from a recorded per-packet table, cyclically */
};
enum bl_channel_loss {
    BL_CHAN_LOSS_NONE = 0,
    BL_CHAN_LOSS_BERNOULLI = 1, /* each packet lost with loss_rate */
    BL_CHAN_LOSS_GILBERT = 2    /* Gilbert-Elliott: a good and a bad state, each with its rate */
};
#define BL_MAX_CHANNEL_TRACE 1000000 /* entries of a replayed delay table */
/* random streams (bl_rng_seed), apart from the force-sensor noise's side x joint ones:
 * the channel's delays and losses at BL_STREAM_CHANNEL + 2 dir (+ 1), the jitter's */
#define BL_STREAM_CHANNEL 64
#define BL_STREAM_JITTER 96

/* ---- parameters ------------------------------------------------------------------------- */

/* Exact ZOH transition of one side over a time step: x+ = phi x + gam u, x = (q, v). */
typedef struct {
    double phi[4]; /* row-major 2x2 */
    double gam[2];
} bl_zoh;

/* One side's plant and what touches it: m q'' + b q' = u + f_ext with
 * f_ext = f*(t) - ground_k q - ground_b v + wall force.  The grounded spring-damper is the
 * operator's hand on the master (zero on the slave); it is linear, so it lives inside the
 * ZOH matrices.  The wall is one-sided and so is handled by switching matrices. */
typedef struct {
    double mass, damping;
    double ground_k, ground_b;
    int has_wall;
    double wall_q, wall_k, wall_b;
    int has_profile; /* the exogenous force table applies to this side */
    int has_release; /* the hand lets go at release_t: ground and profile vanish */
    double release_t;
    double q0, v0;
    bl_zoh step[2];     /* [mode] over the whole period T */
    bl_zoh sub[2];      /* [mode] over one sub-step h = T / substeps */
    bl_zoh step_rel[2]; /* the same with the grounded spring-damper released */
    bl_zoh sub_rel[2];
} bl_plant_params;

/* Piecewise-linear exogenous table; constant outside [t_0, t_last]: the operator's force
 * F*(t) on the master, or under controller.architecture identify the excitation voltage
 * (the operator is then off the handle: model.py gives no plant the table).
 * Equal consecutive times make a jump.  Storage is owned by the loop. */
typedef struct {
    int n;
    const double *t;
    const double *f;
} bl_profile;

typedef struct {
    int has_encoder;
    double rad_per_count;
    int register_bits; /* 2..32 */
    int64_t home[2];   /* [side] count at the start position: the register is read
                             * relative to it, so a start far from zero is not mistaken for a
                             * wrapped one */
    int has_force;
    double sensitivity; /* plant force units (V on the rig) per N at the handle */
    double arm;         /* m, lever from joint to handle (reporting only) */
    double noise_std;   /* N */
} bl_sensor_params;

typedef struct {
    double kp, kv, kd, pe, alpha;
    int d1, d2;       /* delays in samples: master->slave, slave->master */
    int velocity;     /* enum bl_velocity */
    double filter_a;  /* pole of the one-pole smoother, see controller.c */
    int actuation;    /* enum bl_actuation */
    double u_max;     /* saturation; <= 0 means none */
    int architecture; /* enum bl_architecture */
    /* force-channel gains (docs/model-and-config.md, "Architectures"): c2 the slave's force
     * fed back to the master, c3 the master's force fed forward to the slave, c5 and c6 the
     * local force feedback of slave and master; unused by position-position */
    double c2, c3, c5, c6;
    /* controller.passivity (controller.c, "the passivity layer"): 0 none, 1 the observers
     * only, 2 TDPA (observers and the passivity controller's damping, at most max_damping) */
    int passivity;
    double max_damping;
    /* controller.architecture identify: the driven drive and the centring loop's gain (V/rad
     * of measured position away from where the run started) */
    int ident_side, ident_joint;
    double ident_kc;
} bl_controller_params;

/* The engagement blend: o = o_start (1 - s(x)), x = c / (periods of the blend), c the blend
 * clock (periods in which it was allowed to advance, see bl_loop.offset), s the minimum-jerk
 * (quintic) step 10x^3 - 15x^4 + 6x^5.  A linear ramp starts and stops the relative motion
 * with a jump in velocity, which rings the lightly damped coupled mode (on the paper rig the
 * master-slave speed overshot a 0.5 rad/s ramp by 64%); s has zero velocity and acceleration
 * at both ends.  Its peak slope is BL_ENGAGE_PEAK = 15/8, and the blend is stretched to
 * BL_ENGAGE_PEAK |o| / (BL_ENGAGE_RATE engage_step_max) periods when that is longer than
 * engage_periods: its planned peak rate is BL_ENGAGE_RATE (0.6) times limits.engage_velocity,
 * not all of it.  The rest is the coupled mode's margin: the plants follow the offset with
 * lag and overshoot, and on the paper rig (mode 2.6 Hz, damping ratio ~0.03, hand off) a
 * blend planned at the full limit measured up to 1.54x the limit in relative speed; planned
 * at 0.6 of it, with the gate, the worst of gaps 0.3-3 rad and limits 0.5-5 rad/s was 0.95x
 * (0.90x on tests/test_engage.py's coarser sweep, which asserts 1.05x).
 * A blend as short as rt.engage_time = 0.5 s is barely two periods of that mode, which is
 * where the overshoot is largest (1.6x the planned rate); a longer blend is near 1.05x.
 * The derating is calibrated on that mode: a rig with a slower or less damped coupled mode
 * needs a longer rt.engage_time, and the gate below cannot make up for it (it stops the
 * blend adding motion, but cannot take back momentum the mode already has).
 * Horner form, one order of operations, which the twin repeats.  RT-safe. */
#define BL_ENGAGE_PEAK 1.875
#define BL_ENGAGE_RATE 0.6
static inline double bl_engage_profile(double x)
{
    return x * x * x * (10.0 + x * (-15.0 + 6.0 * x));
}

/* States smaller than this are set to zero.  A decaying filter or velocity state otherwise
 * walks into subnormal numbers, each operation on which costs ~100 cycles on x86 (it made a
 * step 4x slower here).  Flushing in software rather than with the FTZ/DAZ flags keeps the
 * result independent of the CPU and reproducible by the Python twin.  Nothing physical is
 * lost: 1e-200 of anything this loop measures is zero. */
#define BL_TINY 1e-200
static inline double bl_flush(double x, int on)
{
    return (on && x < BL_TINY && x > -BL_TINY) ? 0.0 : x;
}

/* One direction of the channel (channel.c).  Packet k carries the sender's sample k and
 * arrives after its delay unless lost; the receiver uses the newest packet that has
 * arrived and holds it (a late packet never replaces a newer one), so the delay applied is
 * the age of that packet.  Storage (trace) is owned by the loop. */
typedef struct {
    int delay_type;   /* enum bl_channel_delay */
    int d_min, d_max; /* samples; d_max is also the longest delay a trace holds */
    int loss_type;    /* enum bl_channel_loss */
    double loss_rate; /* Bernoulli */
    /* Gilbert-Elliott: per packet, good->bad and bad->good, then the state's loss rate */
    double p_gb, p_bg, loss_good, loss_bad;
    int max_age; /* samples: a newest sample older than this faults (channel.timeout) */
    int trace_len;
    const int32_t *trace;
} bl_channel_params;

/* Fault thresholds; a value <= 0 disables that check. */
typedef struct {
    double position, velocity, command, tracking;
    int tracking_periods; /* consecutive periods over the tracking threshold that fault */
} bl_limits;

typedef struct {
    int n_joints;
    double period;
    bl_limits limits;
    int reset_periods; /* periods a reset request stays pending (>= 1), see bl_loop */
    /* Gentle engagement (see bl_loop.offset): the offset goes to zero over engage_periods
     * periods (rt.engage_time / T; <= 0: no engagement, the coupling is full at once), planned
     * at most BL_ENGAGE_RATE engage_step_max rad per period, and held in periods whose
     * relative speed is over engage_step_max / T (engage_step_max = limits.engage_velocity
     * T; <= 0: neither cap nor gate). */
    double engage_periods, engage_step_max;
    int substeps;
    int flush_tiny; /* apply bl_flush to the states (on except in the benchmark) */
    uint64_t seed;
    bl_controller_params ctl;
    int has_channel; /* 0: the constant delays d1, d2 as they are */
    /* channel.jitter (sim.h): with the simulated plant in lock-step, period k lasts
     * substeps + j[k] sub-steps, j[k] uniform in [-jitter_sub, jitter_sub] (< substeps); the
     * controller still takes it for T.  0: every period is T */
    int jitter_sub;
    bl_channel_params channel[2]; /* [BL_MASTER] carries the master's samples to the slave */
    bl_plant_params plant[2];
    bl_sensor_params sensor;
    bl_profile profile;
    /* Reciprocals, derived by bl_params_derive: a division costs ~15 cycles of latency on the
     * critical path, a multiplication 4.  The twin derives the same values the same way. */
    double inv_period, inv_alpha, counts_per_rad, inv_sensitivity;
} bl_params;

/* ---- state ------------------------------------------------------------------------------ */

typedef struct {
    uint64_t state;
} bl_rng;

/* The normal generator's ziggurat (plant.c): BL_ZIG_LAYERS layers, the base layer's corner
 * at BL_ZIG_R and every layer of area BL_ZIG_V (Marsaglia and Tsang 2000, with Doornik's
 * 2005 constants for 256 layers).  bl_zig_x[i] is layer i's width, decreasing from
 * bl_zig_x[0] = V / f(R) to bl_zig_x[256] = 0; bl_zig_f[i] = exp(-x_i^2 / 2).  Computed once
 * when the code is loaded (a constructor), read-only after; the twin takes the very same
 * tables through _rt (ZIG_X, ZIG_F), so its draws are the C's bit for bit. */
#define BL_ZIG_LAYERS 256
#define BL_ZIG_R 3.6541528853610088
#define BL_ZIG_V 0.00492867323399
#define BL_ZIG_MAX_TRIES 64 /* rejections before a draw gives up (at odds below 1e-100) */
extern double bl_zig_x[BL_ZIG_LAYERS + 1], bl_zig_f[BL_ZIG_LAYERS + 1];

/* One joint of one side: the simulated plant and its sensors (the drive's half). */
typedef struct {
    double q, v;
    bl_rng rng; /* force-sensor noise stream */
} bl_plant_joint;

/* What a driver delivers for one joint each period: the drive's view of the world. */
typedef struct {
    uint32_t enc_reg;     /* raw counter register */
    double q_ideal;       /* used when there is no encoder */
    double v_true;        /* only a simulated plant can give it (velocity `exact`) */
    double force_v;       /* force sensor output, V (or plant units when ideal) */
    double f_ext, f_star; /* truth, for the trace only */
    double q_true;
} bl_measurement;

/* Controller's per-joint, per-side memory. */
typedef struct {
    int started;
    uint32_t reg_prev;
    int64_t count; /* unwrapped encoder count */
    double q_prev; /* previous measured position, for the backward difference */
    double v_filt;
    double u_prev; /* last command, for next-sample actuation */
    /* the passivity layer's observer (controller.c): the work the controller did on this
     * robot, split by sign, from the applied command and the measured positions */
    int observing; /* pq holds the previous sample's position */
    double pq;     /* measured position at the previous sample */
    double e_in;   /* energy this robot has put into the network, cumulative (>= 0) */
    double e_out;  /* energy the network has put into this robot, cumulative (>= 0) */
} bl_ctl_joint;

/* Delay line of (position, velocity, measured force) samples sent across the channel; the
 * force is the record's f_meas (after the sensor chain).  Allocated once by bl_loop_init. */
typedef struct {
    int len;   /* d + 1 */
    int head;  /* slot of the newest sample */
    double *q; /* [len * n_joints] */
    double *v;
    double *f;
    double *e; /* the sender's input energy (bl_ctl_joint.e_in), for the far observer */
} bl_delay_line;

/* One direction of the channel as the receiver sees it (channel.c).  Written by the loop's
 * thread only. */
typedef struct {
    bl_rng delay_rng, loss_rng; /* separate streams: a loss model does not move the delays */
    int bad;                    /* Gilbert-Elliott: in the bad state */
    uint64_t held;              /* index of the newest packet received (0: the primed one) */
    int age;                    /* k - held this period, capped at max_age + 1 */
    int lost;                   /* this period's packet is lost */
    int window;                 /* d_max + 1 */
    uint64_t *arrival;          /* [window] the sample packet s arrives at, at slot s % window;
                                 * UINT64_MAX: lost.  Allocated by bl_loop_init */
} bl_channel_state;

/* The simulated plant's state: its joints (with their sensor noise streams), where the
 * exogenous force table has been read up to, and what the sim driver remembers between
 * periods.  The loop's sim driver (loop.c) and the drive emulators' bl_plant_only (plant_only.c)
 * both hold one and step it with the same code (sim.h), which is why a run against the
 * emulated drives reproduces the in-process one to the bit (lock-step: advancing by whole
 * periods; the wall-clock sub-steps of bl_plant_only_advance are its own code).  Written
 * only by whoever senses and advances it, one call at a time: the loop's thread, or the owner
 * of a bl_plant_only (see there). */
typedef struct {
    int profile_cursor;
    double f_star_now;                           /* exogenous force at the current sample */
    double const_value, const_from, const_until; /* F* = const_value on [from, until) */
    int released[2]; /* the operator has let go of this side (from the sample on) */
    bl_plant_joint joint[2][BL_MAX_JOINTS];
    double fsub[BL_MAX_SUBSTEPS]; /* exogenous force at each sub-step midpoint of a period */
    bl_rng jitter_rng;            /* channel.jitter's stream */
    double dt;                    /* how long the last period bl_sim_period ran lasted */
} bl_sim;

struct bl_loop;

/* A bus driver, the loop's only view of the drives (python-can's BusABC in spirit):
 * read fills loop->meas for the sample at time t, write sends loop->applied, safe_stop
 * commands zero on every axis.  All of them must be real-time safe.  Return 0 on success,
 * a nonzero fault code otherwise; the loop acts on it, nothing is thrown.
 *
 * What read()/write() return counts for the period it is returned in only: the loop ORs
 * BL_FAULT_DRIVER into that period's active causes (a failed write() into the next period's,
 * the one whose command it failed to deliver) and latches it like any other cause.  A driver
 * whose drives are still unusable must therefore keep returning nonzero every period until
 * recover() has brought them back; a driver that returns 0 again lets a reset clear the
 * fault.
 *
 * recover (optional, NULL for the simulated plant): RT-safe, bounded work, no blocking.
 * The loop calls it once per period, after read() and the safety check and before write(),
 * while a reset request is pending (bl_loop.reset_pending > 0), a fault is latched, and no
 * cause other than the driver's own (BL_FAULT_DRIVER) is active in that period.  Each
 * call starts or continues the driver's own recovery; for CAN: the CiA 402 fault reset (a
 * rising edge on controlword bit 7, 0x0080), then the shutdown / switch-on / enable-operation
 * walk, all sent with zero command (the loop holds zero command on every axis while the
 * fault is latched).  It returns 0 once the drives can be driven again (every drive in
 * operation enabled, as read in this period), nonzero while still recovering or when
 * recovery is impossible.  The loop clears the latched fault only in a period in which
 * recover() returned 0 (or is NULL) AND no cause is active (no runner cause, no driver
 * error from read()/write(), no safety check).  The first command after that is the
 * gently engaging one (see BL_STATE_ENGAGING).  If the reset window runs out first, the
 * request is dropped and the loop stays in fault: the driver may then stop its walk (the
 * next reset request starts it again with a fresh rising edge). */
typedef struct bl_driver {
    void *ctx;
    int (*read)(struct bl_driver *d, struct bl_loop *L, double t);
    int (*write)(struct bl_driver *d, struct bl_loop *L, double t);
    void (*safe_stop)(struct bl_driver *d, struct bl_loop *L);
    int (*recover)(struct bl_driver *d, struct bl_loop *L);
} bl_driver;

/* ---- link (link.c) ---- */
/* With bl_loop.link (NULL: both sides in this process) the loop runs one side; link.h has the
 * rest.  bl_link_period replaces the channel step: after bl_controller_measure it sends this
 * side's sample, takes the peer's, sets the ages and puts the far sample in use into the far
 * line and the record; it returns BL_FAULT_CHANNEL when that sample is too old.  RT-safe.
 * The peer's own fault causes (sent in its datagrams) are ORed into this side's: all of them
 * in real time; in lock-step only those this process cannot compute itself, because it runs
 * the peer's safety checks on the peer's sample (BL_LINK_PEER_LOCKSTEP). */
struct bl_link;
#define BL_LINK_PEER_LOCKSTEP                                                                      \
    (BL_FAULT_OVERRUN | BL_FAULT_HEARTBEAT | BL_FAULT_ESTOP | BL_FAULT_PERIOD | BL_FAULT_DRIVER |  \
     BL_FAULT_STALL)
uint32_t bl_link_period(struct bl_loop *L, double q[2][BL_MAX_JOINTS], double v[2][BL_MAX_JOINTS],
                        double *rec);
void bl_link_free(struct bl_link *lk);  /* Not RT-safe */
void bl_link_reset(struct bl_link *lk); /* Not RT-safe */

typedef struct bl_loop {
    bl_params p;
    bl_driver drv;
    uint64_t k; /* periods done */
    double t;   /* the sample time of period k: k T, or the sum of the jittered periods */
    bl_sim sim; /* the simulated plant (the sim driver's world; unused with a bus) */
    /* safety: written by the thread running the loop; fault_external, zero_command and the
     * requests by the real-time runner (rt.c) just before bl_loop_period, or between
     * lock-step batches (module_loop.c Loop.command) */
    uint32_t fault_latched, fault_active;
    uint32_t fault_external; /* the runner's causes (heartbeat, e-stop, overrun, period,
                              * stall), for this period; lock-step keeps them until changed */
    uint32_t fault_write;    /* BL_FAULT_DRIVER if the last write() failed: active in the next
                             * period, the one whose command it did not deliver */
    int tracking_count;      /* consecutive tracking-error periods; counts only while the loop
                             * commands (held at zero it would build a fault no reset could
                             * clear) */
    /* Reset: bl_loop_request_reset() sets reset_pending to p.reset_periods.  In each period
     * with reset_pending > 0:
     *  - no fault latched, or a cause other than BL_FAULT_DRIVER active (e-stop still
     *    engaged, heartbeat lost, a limit still over, ...): the request is dropped
     *    (reset_pending = 0) and the fault stays: releasing that cause later does not clear
     *    it without a new request;
     *  - otherwise drv.recover() is called (if any); when it returned 0 and no cause at all
     *    is active, the latch is cleared and reset_pending = 0 (the fault is gone from this
     *    very period's record);
     *  - otherwise reset_pending counts down by one; at 0 the request has expired and the
     *    loop stays in fault.
     * So reset_pending == 0 after a request means it has been decided: fault_latched says
     * how.  Written by the loop's thread; set by the runner (rt.c) or between lock-step
     * batches (module_loop.c Loop.command). */
    int reset_pending;
    int zero_command; /* stopping: hold zero command without a fault */
    /* Gentle engagement, as dVRK aligns the arms before teleoperation.  Per joint an offset
     * o (slave coordinates) enters eq. 18: the slave tracks alpha q_m[k-d1] + o, the master
     * (q_s[k-d2] - o) / alpha.  While the loop holds zero command (and in period 0), o is
     * captured every period as q_s - alpha q_m (measured), so when the coupling takes over
     * (a reset clears the fault, or the run starts with the sides apart) it starts from
     * zero position error instead of closing the gap at full Kp.  Then o is blended to zero
     * (bl_engage_profile) by a clock that advances one period only in a period in which
     * every joint's measured relative speed |v_s - alpha v_m| (this period's velocity
     * estimates, before eq. 18 uses o) is within limits.engage_velocity; in any other
     * period the clock, and o with it, holds.  So the engagement never adds relative motion
     * on top of a relative motion that is already too fast (the operator's hand pulling the
     * master, or the coupled mode's own overshoot), and the blend's planned rate is derated
     * (BL_ENGAGE_RATE) so that on its own it stays within the limit.  All joints hold
     * together, so a multi-joint blend stays on its planned path.
     *
     * Why the stability analysis (stability.py, T_max) still holds: whatever the gate
     * does, o is the planned curve o_start (1 - s(c/m)) at a clock c that only stops or
     * moves forward by one period, so o stays in [0, o_start] (per joint), moves only
     * towards zero, by at most the planned peak rate per period, and its total variation
     * is |o_start|.  The loop is therefore the analysed linear system driven by a bounded
     * input of bounded variation, not a new feedback law: the gate can delay the blend but
     * never reverse or amplify it.  The blend ends (o exactly 0, state running) once the
     * clock has advanced m periods; it does not end while the operator keeps the sides
     * moving apart faster than the limit, and then the state stays engaging.
     * Written by the loop's thread only. */
    double offset[BL_MAX_JOINTS];
    double offset_start[BL_MAX_JOINTS];   /* o when the coupling took over */
    double offset_periods[BL_MAX_JOINTS]; /* periods the blend takes for this joint */
    uint64_t engage_count;                /* the blend clock: periods it advanced since the coupling
                             * took over */
    int engaging;                         /* an offset is nonzero and being removed */
    int state;                            /* enum bl_state */
    int inject_nan;                       /* fault injection: the next force reading is NaN */
    /* architecture identify: the excitation table's cursor, and the driven joint's measured
     * position at k = 0, which the centring loop holds it near.  Written by the loop's thread
     * only. */
    int excite_cursor;
    double ident_centre;
    bl_ctl_joint ctl[2][BL_MAX_JOINTS];
    bl_delay_line line[2];    /* [BL_MASTER] carries master data to the slave, and vice versa */
    bl_channel_state chan[2]; /* with p.has_channel: what of each line has arrived */
    int age[2];         /* this period's age of each side's sample at the other (d1, d2 without a
                 * channel model); written by the loop's thread */
    void *chan_storage; /* one allocation for the arrival rings and the delay tables */
    double applied[2][BL_MAX_JOINTS];
    bl_measurement meas[2][BL_MAX_JOINTS];
    double command[2][BL_MAX_JOINTS];
    double *storage;      /* one allocation for the delay lines and the profile copy */
    struct bl_link *link; /* NULL: both sides here; else this process runs link->side only */
} bl_loop;

/* The plant alone, without controller, channel or safety: what the drive emulators run
 * behind their emulated drives (_rt.Plant, module_plant.c).  Sensed at each SYNC and
 * advanced between SYNCs with the drives' outputs, as the loop's sim driver does it (the same
 * bl_sim code in lock-step).  Not thread-safe: its owner serialises every bl_plant_only_* call
 * (the CAN emulator calls it from any of its threads under its own lock and the GIL; a C
 * emulator from its one frame thread).  p is read-only after bl_plant_only_init. */
typedef struct {
    bl_params p; /* the loop's params: the plant, sensor, profile, substeps and seed are read */
    bl_sim sim;
    bl_measurement meas[2][BL_MAX_JOINTS]; /* the readings of the last bl_plant_only_sense */
    double applied[2][BL_MAX_JOINTS];      /* the outputs of the last bl_plant_only_advance */
    double *storage;                       /* the profile copy */
} bl_plant_only;

/* ---- functions --------------------------------------------------------------------------
 * Each says whether it is real-time safe: RT-safe ones do bounded work with no allocation, no
 * blocking system call, no logging and no Python, and may run inside a period. */

/* The noise stream (plant.c): splitmix64 and the ziggurat.  RT-safe, all three (a normal
 * draw retries at most BL_ZIG_MAX_TRIES times). */
void bl_rng_seed(bl_rng *r, uint64_t seed, uint64_t stream);
uint64_t bl_rng_next(bl_rng *r);
double bl_rng_gauss(bl_rng *r);

/* plant.c: the wire rounding, the force table, the plant and its sensors.  RT-safe, all
 * (the table lookups walk from a cursor, bounded by the table's length). */
double bl_wire_command(double u);
double bl_wire_force(double volts);
double bl_profile_eval(const bl_profile *pr, int *cursor, double t);
double bl_profile_constant_until(const bl_profile *pr, int cursor, double t0, double v0);
double bl_plant_external_force(const bl_plant_params *pp, const bl_plant_joint *j, double f_star,
                               int released);
void bl_plant_sense(const bl_params *p, int side, bl_plant_joint *j, double f_star, int released,
                    bl_measurement *m);
void bl_plant_advance(const bl_params *p, int side, bl_plant_joint *j, int released,
                      int force_constant, const double *fsub, double u);

/* controller.c: eq. 18.  RT-safe, all (bl_filter_run is arithmetic over the caller's
 * buffer, for the conformance tests). */
void bl_filter_run(double a, const double *x, double *y, size_t n, double y0);
void bl_controller_measure(const bl_params *p, bl_ctl_joint ctl[2][BL_MAX_JOINTS],
                           bl_delay_line line[2], const bl_measurement meas[2][BL_MAX_JOINTS],
                           double q[2][BL_MAX_JOINTS], double v[2][BL_MAX_JOINTS], double *rec);
void bl_controller_output(const bl_params *p, bl_ctl_joint ctl[2][BL_MAX_JOINTS],
                          bl_delay_line line[2], const int age[2], const double q[2][BL_MAX_JOINTS],
                          const double v[2][BL_MAX_JOINTS], const double applied[2][BL_MAX_JOINTS],
                          const double *offset, double command[2][BL_MAX_JOINTS], double *rec);
void bl_controller_identify(const bl_params *p, const double q[2][BL_MAX_JOINTS], double excite,
                            double centre, double command[2][BL_MAX_JOINTS], double *rec);

/* channel.c: the network, one direction.  RT-safe, both (reset is bounded by the window). */
void bl_channel_reset(const bl_channel_params *c, bl_channel_state *s, uint64_t seed, int dir);
void bl_channel_step(const bl_channel_params *c, bl_channel_state *s, uint64_t k);

/* One sub-step h = T/substeps of one joint (plant.c), for an emulator on the wall clock.
 * RT-safe. */
void bl_plant_advance_sub(const bl_params *p, int side, bl_plant_joint *j, int released, double f,
                          double u);
/* The simulated plant at the start of a run (plant.c): joints at q0, v0, noise streams
 * seeded, the force table read from its start.  RT-safe (bounded: 2 x n_joints seeds). */
void bl_sim_reset(bl_sim *s, const bl_params *p);
/* The reciprocals bl_params caches (inv_period, inv_alpha, counts_per_rad,
 * inv_sensitivity), derived from the other fields (plant.c).  RT-safe. */
void bl_params_derive(bl_params *p);

/* The plant alone (plant_only.c), for the drive emulators. */
/* Not RT-safe: copies the params and the force table (allocates).  0, or -1 when out of
 * memory or the params are out of range. */
int bl_plant_only_init(bl_plant_only *P, const bl_params *p, const double *profile_t,
                       const double *profile_f);
void bl_plant_only_reset(bl_plant_only *P); /* RT-safe: back to q0, v0, t = 0 (bl_sim_reset) */
void bl_plant_only_free(bl_plant_only *P);  /* Not RT-safe: frees what bl_plant_only_init took. */
/* RT-safe: sense at time t (fills P->meas), as a drive samples on SYNC. */
void bl_plant_only_sense(bl_plant_only *P, double t);
/* Advance from t with `applied` (2 x n_joints, master joints first) held: n_sub < 0 is one
 * period T (what the loop's sim driver does), otherwise n_sub sub-steps of T/substeps (an
 * emulator on the wall clock advances by the time that really passed).  RT-safe: no
 * allocation, work proportional to n_sub (at most BL_MAX_SUBSTEPS sub-steps for a period). */
void bl_plant_only_advance(bl_plant_only *P, double t, const double *applied, int n_sub);

/* safety (loop.c).  RT-safe. */
uint32_t bl_safety_check(bl_loop *L, const double *rec, int held);

/* loop.c */
void bl_loop_request_reset(bl_loop *L); /* RT-safe: a reset request, see reset_pending */
/* Not RT-safe: allocates the delay lines and the force table (once, before the loop runs). */
int bl_loop_init(bl_loop *L, const bl_params *p, const double *profile_t, const double *profile_f);
/* Not RT-safe: touches every state byte (no allocation); between runs only. */
void bl_loop_reset(bl_loop *L);
void bl_loop_free(bl_loop *L);                /* Not RT-safe: frees what bl_loop_init took. */
void bl_loop_period(bl_loop *L, double *rec); /* RT-safe: the period body. */
/* RT-safe: n periods back to back on the virtual clock (called without the GIL). */
void bl_loop_run_lockstep(bl_loop *L, uint64_t n, double *out);

#endif
