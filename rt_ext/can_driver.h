/* can_driver.h - state of the `can` driver (see can_driver.c).
 * [init] written before the loop runs; everything else only by the loop's thread. */
#ifndef BILATERAL_CAN_DRIVER_H
#define BILATERAL_CAN_DRIVER_H

#include <stdint.h>

#include "bilateral_rt.h"

/* why the driver faulted the loop (first cause kept) */
enum bl_can_fault {
    BL_CAN_OK = 0,
    BL_CAN_TPDO_MISSING = 1,  /* a drive's TPDO missing for missing_limit periods */
    BL_CAN_EMCY = 2,          /* a drive sent an emergency */
    BL_CAN_DRIVE_FAULT = 3,   /* statusword shows fault */
    BL_CAN_NOT_ENABLED = 4,   /* statusword left operation enabled */
    BL_CAN_BUS_OFF = 5,
    BL_CAN_ERROR_PASSIVE = 6,
    BL_CAN_TX_ERROR = 7,
    BL_CAN_BUS_GONE = 8
};

typedef struct {
    int fd;                                /* [init] the python-can bus's fileno() */
    int n_joints;                          /* [init] */
    int node[2][BL_MAX_JOINTS];            /* [init] node ids: [side][joint] */
    int64_t wait_ns;                       /* [init] longest wait for TPDOs after SYNC */
    int missing_limit;                     /* [init] */
    int fresh[2][BL_MAX_JOINTS];
    int have_seen[2][BL_MAX_JOINTS];
    int missing[2][BL_MAX_JOINTS];
    uint16_t statusword[2][BL_MAX_JOINTS];
    uint32_t reg[2][BL_MAX_JOINTS];
    int16_t force_raw[2][BL_MAX_JOINTS];
    int fault_now;
    int fault_kind, fault_node;
    uint32_t fault_code;
    uint64_t periods, frames_rx, frames_tx, malformed, stale, emcy, other, tx_errors;
} bl_can_driver;

void bl_can_attach(bl_loop *L, bl_can_driver *c);
int bl_can_read(bl_driver *d, bl_loop *L, double t);
int bl_can_write(bl_driver *d, bl_loop *L, double t);
void bl_can_safe_stop(bl_driver *d, bl_loop *L);

#endif
