/* trace_encode.h - sample records to MCAP message records (trace_encode.c), driven by a
 * program the trace writer builds from trace/format.py.  Not real-time code; no allocation,
 * no lock, no Python: it runs with the GIL released.
 */
#ifndef BILATERAL_TRACE_ENCODE_H
#define BILATERAL_TRACE_ENCODE_H

#include <stddef.h>
#include <stdint.h>

#include "bilateral_rt.h"

/* wire types (the ros1 types the trace's schemas use) */
enum { BL_TRACE_F64 = 1, BL_TRACE_U64, BL_TRACE_I64, BL_TRACE_U32, BL_TRACE_U8 };

#define BL_TRACE_MAX_MESSAGES 3 /* per row: /master, /slave, /loop/timing */
/* a message's fields: k and the joint fields of every joint, or the header fields */
#define BL_TRACE_MAX_FIELDS (1 + BL_J_COUNT * BL_MAX_JOINTS + BL_F_COUNT)
#define BL_TRACE_MSG_HEADER 31 /* opcode, length, channel, sequence, log and publish time */

typedef struct {
    int channel;
    int n_fields;
    int col[BL_TRACE_MAX_FIELDS]; /* record column of each field */
    int type[BL_TRACE_MAX_FIELDS];
} bl_trace_message;

typedef struct {
    int n_messages;
    int k_col, t_col; /* the sequence and the times come from these */
    bl_trace_message msg[BL_TRACE_MAX_MESSAGES];
} bl_trace_program;

typedef struct {
    size_t row;
    int message; /* -1: the row's t or k */
    int field;   /* with message -1: -1 t not finite or < 0, -2 t too large, -3 k */
} bl_trace_error;

int bl_trace_type_size(int type);
/* bytes of one row's messages */
size_t bl_trace_row_bytes(const bl_trace_program *pg);
/* n_rows rows (stride doubles each) into out (n_rows * bl_trace_row_bytes bytes); 0, or -1
 * with err saying where the first value the wire cannot carry exactly is. */
int bl_trace_encode(const bl_trace_program *pg, const double *rows, size_t n_rows, size_t stride,
                    uint8_t *out, bl_trace_error *err);

#endif
