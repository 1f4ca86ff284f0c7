/* ecat_pdo.h - the EtherCAT process data of one bilateral drive, and the frame constants the
 * master's cyclic path and the drive emulator share.  The one definition: the C driver
 * (master side), the C slave emulator, src/bilateral/bus/ethercat/ (through _rt's ECAT_*
 * exports), the ESI file (hil/bilateral-drive.xml) and docs/ethercat.md all take it from here,
 * and tests/test_contract.py checks that they agree.
 *
 * Each drive is one EtherCAT slave: SM2 carries its RxPDO (master -> drive), SM3 its TxPDO
 * (drive -> master).  The scaling is the CAN wire's (bilateral_rt.h): command in uV, force in
 * mV saturating at the int16 range, the encoder counter register raw (it wraps at the
 * configured bits), so a run over EtherCAT quantises exactly as one over CAN and as `sim`.
 * Constants only: RT-safe, nothing to call.
 */
#ifndef ECAT_PDO_H
#define ECAT_PDO_H

/* EtherType of EtherCAT frames (IEEE 802.3, ETG.1000.4) */
#define BL_ECAT_ETHERTYPE 0x88A4
/* The datagram index of the loop's cyclic frame: outside SOEM's 0..15 (EC_MAXBUF), so pysoem
 * can do acyclic SDO reads for diagnostics on the same link while the loop runs, and each
 * side ignores the other's frames. */
#define BL_ECAT_CYCLIC_INDEX 0xC0
/* The logical address the process image starts at (FMMU 0 / 1 of every slave map into it). */
#define BL_ECAT_LOGICAL_BASE 0x00010000u

/* RxPDO 0x1600, mapped into SM2 (0x1C12:01 = 0x1600). */
#define BL_ECAT_RX_CONTROLWORD 0 /* 0x6040:00 u16 controlword */
#define BL_ECAT_RX_COMMAND 2     /* 0x2014:00 i32 voltage command, uV */
#define BL_ECAT_RX_BYTES 6

/* TxPDO 0x1A00, mapped into SM3 (0x1C13:01 = 0x1A00). */
#define BL_ECAT_TX_STATUSWORD 0 /* 0x6041:00 u16 statusword */
#define BL_ECAT_TX_POSITION 2   /* 0x6064:00 i32 encoder counter register, raw */
#define BL_ECAT_TX_FORCE 6      /* 0x2013:00 i16 force sensor, mV */
#define BL_ECAT_TX_ERROR 8      /* 0x603F:00 u16 error code (CiA 402 / EMCY codes) */
#define BL_ECAT_TX_BYTES 10

/* Object indices of the mapped entries (the ESI's and the emulator's object dictionary). */
#define BL_ECAT_OD_CONTROLWORD 0x6040
#define BL_ECAT_OD_STATUSWORD 0x6041
#define BL_ECAT_OD_POSITION 0x6064
#define BL_ECAT_OD_ERROR_CODE 0x603F
#define BL_ECAT_OD_COMMAND 0x2014
#define BL_ECAT_OD_FORCE 0x2013
#define BL_ECAT_OD_RXPDO_MAP 0x1600
#define BL_ECAT_OD_TXPDO_MAP 0x1A00
#define BL_ECAT_OD_RXPDO_ASSIGN 0x1C12
#define BL_ECAT_OD_TXPDO_ASSIGN 0x1C13

/* Where the two process-data SyncManagers sit in each slave's process RAM (ESC 0x1000+). */
#define BL_ECAT_SM2_START 0x1100
#define BL_ECAT_SM3_START 0x1180
/* The mailbox SyncManagers: SM0 master -> slave, SM1 slave -> master. */
#define BL_ECAT_MBX_OUT_START 0x1000
#define BL_ECAT_MBX_IN_START 0x1080
#define BL_ECAT_MBX_SIZE 128

#endif
