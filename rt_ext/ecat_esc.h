/* ecat_esc.h - one emulated EtherCAT slave controller (ESC): its register and memory space and
 * what a datagram does to it, written from the register map of ETG.1000.4 / the Beckhoff ESC
 * datasheet section II (no ESC code copied).  ecat_esc.c holds the memory and the
 * SyncManagers; ecat_esc_app.c the AL state machine, the SII EEPROM interface, the SM
 * watchdog and the DC registers; ecat_esc_frame.c walks a frame's datagrams through a chain of ESCs (addressing, FMMUs,
 * working counter).
 *
 * The ESC knows nothing of the drive behind it: what its application must see (a committed
 * process-data write, a mailbox written, a state change) it records in `events`, which the
 * emulator (ecat_emu.c) reads and clears after each frame.
 *
 * Ownership: everything here is written by the one thread that processes frames for the
 * segment (ecat_emu.c's process lock), [init] fields before the first frame.
 */
#ifndef BILATERAL_ECAT_ESC_H
#define BILATERAL_ECAT_ESC_H

#include <stddef.h>
#include <stdint.h>

#include "byte_order.h"

#define BL_ESC_MEM 0x2000 /* registers 0x0000-0x0FFF, process RAM 0x1000-0x1FFF */
#define BL_ESC_RAM_START 0x1000
#define BL_ESC_N_FMMU 8
#define BL_ESC_N_SM 8
#define BL_ESC_EEPROM_MAX 0x10000 /* bytes of SII image at most (32 kword) */
#define BL_ESC_MBX_MAX 1024       /* mailbox SyncManager length at most */
#define BL_ESC_TYPE 0xB1          /* 0x0000: an emulated ESC of this project, not a Beckhoff one */
#define BL_ESC_REVISION 0x01
#define BL_ESC_BUILD 0x0001

/* registers (ETG.1000.4 / ESC datasheet section II) */
enum {
    BL_ESC_REG_TYPE = 0x0000,
    BL_ESC_REG_STADR = 0x0010,
    BL_ESC_REG_ALIAS = 0x0012,
    BL_ESC_REG_DLCTL = 0x0100,
    BL_ESC_REG_DLSTAT = 0x0110,
    BL_ESC_REG_ALCTL = 0x0120,
    BL_ESC_REG_ALSTAT = 0x0130,
    BL_ESC_REG_ALCODE = 0x0134,
    BL_ESC_REG_PDICTL = 0x0140,
    BL_ESC_REG_WD_DIV = 0x0400,
    BL_ESC_REG_WD_PD = 0x0420,
    BL_ESC_REG_WD_STAT = 0x0440,
    BL_ESC_REG_WD_CNT = 0x0442,
    BL_ESC_REG_EEPCFG = 0x0500,
    BL_ESC_REG_EEPCTL = 0x0502,
    BL_ESC_REG_EEPADR = 0x0504,
    BL_ESC_REG_EEPDAT = 0x0508,
    BL_ESC_REG_FMMU = 0x0600,
    BL_ESC_REG_SM = 0x0800,
    BL_ESC_REG_DC_RECV = 0x0900,
    BL_ESC_REG_DC_SYSTIME = 0x0910,
    BL_ESC_REG_DC_RECV_PU = 0x0918,
    BL_ESC_REG_DC_OFFSET = 0x0920,
    BL_ESC_REG_DC_DELAY = 0x0928,
    BL_ESC_REG_DC_DIFF = 0x092C,
    BL_ESC_REG_DC_CUC = 0x0980,
    BL_ESC_REG_DC_ACT = 0x0981,
    BL_ESC_REG_DC_START0 = 0x0990,
    BL_ESC_REG_DC_CYCLE0 = 0x09A0
};

/* AL states (0x0120/0x0130 bits 0-3) and the error indication / acknowledge (bit 4) */
enum { BL_AL_INIT = 1, BL_AL_PREOP = 2, BL_AL_BOOT = 3, BL_AL_SAFEOP = 4, BL_AL_OP = 8 };
#define BL_AL_ERROR 0x10
/* AL status codes (ETG.1000.6 table 11) this ESC reports */
enum {
    BL_AL_CODE_NONE = 0x0000,
    BL_AL_CODE_INVALID_CHANGE = 0x0011, /* invalid requested state change */
    BL_AL_CODE_UNKNOWN_STATE = 0x0012,  /* unknown requested state */
    BL_AL_CODE_BOOT_NOT_SUPPORTED = 0x0013,
    BL_AL_CODE_INVALID_MBX_BOOT = 0x0015,
    BL_AL_CODE_INVALID_MBX = 0x0016, /* invalid mailbox configuration (PREOP) */
    BL_AL_CODE_SM_WATCHDOG = 0x001B,
    BL_AL_CODE_INVALID_OUTPUT = 0x001D, /* invalid output configuration (SM2) */
    BL_AL_CODE_INVALID_INPUT = 0x001E   /* invalid input configuration (SM3) */
};

/* SyncManager control register (byte 4) and status register (byte 5) bits */
#define BL_SM_MODE_MASK 0x03
#define BL_SM_MODE_BUFFERED 0x00
#define BL_SM_MODE_MAILBOX 0x02
#define BL_SM_DIR_MASK 0x0C
#define BL_SM_DIR_READ 0x00  /* the master reads, the slave's application writes */
#define BL_SM_DIR_WRITE 0x04 /* the master writes */
#define BL_SM_WATCHDOG 0x40  /* a write to this SM triggers the process-data watchdog */
#define BL_SM_STAT_WRITTEN 0x01
#define BL_SM_STAT_READ 0x02
#define BL_SM_STAT_FULL 0x08      /* mailbox full */
#define BL_SM_STAT_NO_BUFFER 0x30 /* buffered: no buffer completed yet */

/* what the application must look at after a frame (bl_esc.events) */
#define BL_ESC_EV_PD_WRITTEN 0x01  /* SM2's buffer was completed by the master */
#define BL_ESC_EV_MBX_WRITTEN 0x02 /* SM0 (master -> slave mailbox) is full */
#define BL_ESC_EV_MBX_READ 0x04    /* SM1 (slave -> master mailbox) was read, it is empty */
#define BL_ESC_EV_AL 0x08          /* the AL state changed */
#define BL_ESC_EV_ENTER_INIT 0x10  /* ... to INIT, from another state */
#define BL_ESC_EV_LEAVE_OP 0x20    /* ... out of OP */
#define BL_ESC_EV_ENTER_OP 0x40

typedef struct {
    /* [init] */
    int position;      /* in the segment, 0 the one next to the master */
    int last;          /* no slave behind it: port 1 is closed */
    int eeprom_8byte;  /* the EEPROM interface returns 8 bytes per read (else 4) */
    uint8_t *eeprom;   /* the SII image (a copy; it can be written) */
    size_t eeprom_len; /* bytes, even */
    uint16_t mbx_out_start, mbx_out_len; /* SM0 as the SII says (words 0x18/0x19) */
    uint16_t mbx_in_start, mbx_in_len;   /* SM1 (words 0x1A/0x1B) */
    uint16_t pd_out_start, pd_out_len;   /* SM2 as this drive needs it */
    uint16_t pd_in_start, pd_in_len;     /* SM3 */
    uint16_t wd_power_on;                /* 0x0420 at power-up (0: watchdog off) */
    int behind;                          /* slaves after it in the segment */
    /* the rest: the frame thread's */
    uint8_t mem[BL_ESC_MEM];
    uint8_t shadow[BL_ESC_MEM - BL_ESC_RAM_START]; /* buffered SMs: the master's writes
                                                    * land here and are committed when the
                                                    * buffer's last byte is written */
    uint8_t al_state;
    uint16_t al_code;
    int al_error;
    uint32_t events;         /* BL_ESC_EV_*, cleared by the emulator */
    int64_t wd_last_ns;      /* the last trigger of the process-data watchdog */
    int64_t dc_base_ns;      /* [init] the emulator's clock when this ESC's local time was 0 */
    int64_t now_ns;          /* the frame being processed reached the segment at this time */
    uint8_t eep_cmd_written; /* bytes of 0x0502/0x0503 this datagram wrote (bits 0, 1) */
    uint8_t systime_written; /* bytes of 0x0910.. this datagram wrote (bit per byte) */
    uint8_t systime_w[8];
    int dc_latch;       /* this datagram wrote 0x0900 */
    int al_written;     /* this datagram wrote 0x0120 */
    uint64_t wkc_total; /* its contributions to working counters */
    uint64_t wd_expiries;
} bl_esc;

/* Not RT-safe (once, before frames): ESC `position` of `n_slaves`, in its power-up state, with the SII image copied from eeprom
 * (caller keeps ownership of its buffer; bl_esc_free frees the copy).  0, or -1 when the image
 * is unusable (odd or < 128 bytes, too long) or out of memory. */
int bl_esc_init(bl_esc *e, int position, int n_slaves, const uint8_t *eeprom, size_t len,
                uint16_t wd_power_on, int eeprom_8byte, int64_t dc_base_ns);
void bl_esc_free(bl_esc *e); /* Not RT-safe. */

/* RT-safe from here on: no allocation, bounded work. */

/* Power-up registers and state, the SII image kept (bl_esc_init calls it). */
void bl_esc_power_on(bl_esc *e);
/* The master reads n bytes at physical address addr into out (only the bytes it may read are
 * written).  1 if the access counted (working counter), else 0. */
int bl_esc_read(bl_esc *e, uint16_t addr, uint8_t *out, uint16_t n);
/* The master writes n bytes at addr.  1 if the access counted. */
int bl_esc_write(bl_esc *e, uint16_t addr, const uint8_t *in, uint16_t n);
/* The slave's application writes / reads its side of process RAM (SM3 buffer, SM1 mailbox,
 * SM0 consumed): no SyncManager rules, addr in 0x1000-0x1FFF. */
void bl_esc_app_write(bl_esc *e, uint16_t addr, const uint8_t *in, uint16_t n);
/* The application's mailbox: SM1 filled and marked full (0 when it is not configured or
 * still full), SM0 released after the application took its message. */
int bl_esc_mbx_in_put(bl_esc *e, const uint8_t *data, uint16_t n);
void bl_esc_mbx_out_release(bl_esc *e);
/* SyncManager n: enabled, start, length, control; status byte. */
int bl_esc_sm(const bl_esc *e, int n, uint16_t *start, uint16_t *len, uint8_t *ctl);
/* The application's state machine: an AL control request as the master writes it, and a
 * local error (fault injection, watchdog) that puts the ESC in `state` + error with `code`. */
void bl_esc_al_request(bl_esc *e, uint16_t control);
void bl_esc_al_error(bl_esc *e, uint8_t state, uint16_t code);
/* The SM watchdog at time now: 1 if it expired now (the ESC is in SAFE-OP + error 0x001B). */
int bl_esc_watchdog(bl_esc *e, int64_t now_ns);
/* Watchdog time in ns from 0x0400/0x0420 (0: off). */
int64_t bl_esc_watchdog_ns(const bl_esc *e);

/* ---- shared by ecat_esc.c and ecat_esc_app.c (RT-safe) ------------------------------------ */
static inline uint8_t *bl_esc_smreg(bl_esc *e, int n)
{
    return e->mem + BL_ESC_REG_SM + 8 * n;
}
int bl_esc_sii_load(bl_esc *e);    /* the config area into the registers; 1 if its CRC held */
void bl_esc_al_publish(bl_esc *e); /* AL state, error and code into 0x0130 / 0x0134 */
uint64_t bl_esc_dc_system(const bl_esc *e); /* the system time as the frame passes */
void bl_esc_dc_latch(bl_esc *e);            /* a write to 0x0900: the receive times */
void bl_esc_dc_time_control(bl_esc *e);     /* a write to 0x0910 */
int bl_esc_eeprom_ecat_owned(const bl_esc *e);
void bl_esc_eeprom_command(bl_esc *e); /* a command written to 0x0502/0x0503 */

/* ---- a frame through a chain of ESCs (ecat_esc_frame.c) ---------------------------------- */

#define BL_ECAT_ETH_HDR 14
#define BL_ECAT_DG_HDR 10

/* What one frame did, filled by bl_esc_frame. */
typedef struct {
    int datagrams;
    int logical; /* datagrams with a logical command */
} bl_esc_frame_info;

/* 0 when frame[0..len) is a well-formed EtherCAT frame of type 1 (commands): every datagram
 * inside the header's length.  1 for a frame that is not EtherCAT (another EtherType, or an
 * EtherCAT type other than commands), -1 for a malformed one.  *dg (offset of the first
 * datagram) and *dg_len (bytes of datagrams) on 0. */
int bl_esc_frame_check(const uint8_t *frame, size_t len, size_t *dg, size_t *dg_len);
/* Every datagram of a checked frame through esc[0..n) in order (each slave sees the whole
 * frame before the next), in place, at time now.  The working counters are the standard's. */
void bl_esc_frame(bl_esc *esc, int n, uint8_t *frame, size_t dg, size_t dg_len, int64_t now_ns,
                  bl_esc_frame_info *info);
/* 1 if a logical datagram of the checked frame reaches SM2 or SM3 of a slave in SAFE-OP or OP
 * through its FMMUs (the cyclic process-data frame). */
int bl_esc_frame_cyclic(const bl_esc *esc, int n, const uint8_t *frame, size_t dg, size_t dg_len);

#endif
