/* trace_encode.c - sample records to MCAP message records: the trace writer's per-row work
 * (src/bilateral/trace/writer.py), as _rt.trace_messages.
 *
 * What a message holds is not decided here: the writer hands over a program built from
 * trace/format.py's tables (the one statement of the trace's layout), per message a channel
 * id and a list of (record column, wire type).  This file only runs it: for every row, each
 * message's record header (opcode 0x05, record length, channel, sequence = k's low 32 bits,
 * log and publish time = t in ns) and its fields, little-endian, one after the other.
 *
 * Values are checked as the Python writer checks them: t finite, >= 0 and below 2^63 ns;
 * an integer field only if the cast keeps it exactly (no NaN, no fraction, in range).  The
 * first bad value stops the call and says which row and field.
 *
 * Not real-time code (the drain and `simulate` call it), but it takes no lock and allocates
 * nothing: the caller gives the output buffer.  It runs with the GIL released.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

#include "trace_encode.h"

static inline uint8_t *put_u64(uint8_t *p, uint64_t v)
{
    int i;
    for (i = 0; i < 8; i++)
        p[i] = (uint8_t)(v >> (8 * i));
    return p + 8;
}

static inline uint8_t *put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
    return p + 4;
}

static inline uint8_t *put_f64(uint8_t *p, double v)
{
    uint64_t u;
    memcpy(&u, &v, sizeof u);
    return put_u64(p, u);
}

/* Whether v is an integer in [lo, hi] (NaN is not). */
static inline int exact(double v, double lo, double hi)
{
    return v >= lo && v <= hi && v == floor(v);
}

size_t bl_trace_row_bytes(const bl_trace_program *pg)
{
    size_t n = 0;
    int m, f;
    for (m = 0; m < pg->n_messages; m++) {
        n += BL_TRACE_MSG_HEADER;
        for (f = 0; f < pg->msg[m].n_fields; f++)
            n += bl_trace_type_size(pg->msg[m].type[f]);
    }
    return n;
}

int bl_trace_type_size(int type)
{
    switch (type) {
    case BL_TRACE_U8:
        return 1;
    case BL_TRACE_U32:
        return 4;
    default:
        return 8;
    }
}

int bl_trace_encode(const bl_trace_program *pg, const double *rows, size_t n_rows, size_t stride,
                    uint8_t *out, bl_trace_error *err)
{
    size_t r;
    for (r = 0; r < n_rows; r++) {
        const double *row = rows + r * stride;
        double t = row[pg->t_col], k = row[pg->k_col];
        double t_ns;
        uint64_t tn, seq;
        int m, f;
        if (!(isfinite(t) && t >= 0.0)) {
            err->row = r, err->message = -1, err->field = -1;
            return -1;
        }
        t_ns = nearbyint(t * 1e9);
        if (!(t_ns < 9223372036854775808.0)) {
            err->row = r, err->message = -1, err->field = -2;
            return -1;
        }
        if (!exact(k, 0.0, 18446744073709549568.0)) {
            err->row = r, err->message = -1, err->field = -3;
            return -1;
        }
        tn = (uint64_t)t_ns;
        seq = (uint64_t)k & 0xFFFFFFFFu;
        for (m = 0; m < pg->n_messages; m++) {
            const bl_trace_message *msg = &pg->msg[m];
            uint8_t *head = out;
            out += BL_TRACE_MSG_HEADER;
            for (f = 0; f < msg->n_fields; f++) {
                double v = row[msg->col[f]];
                switch (msg->type[f]) {
                case BL_TRACE_F64:
                    out = put_f64(out, v);
                    break;
                case BL_TRACE_U64:
                    if (!exact(v, 0.0, 18446744073709549568.0))
                        goto bad;
                    out = put_u64(out, (uint64_t)v);
                    break;
                case BL_TRACE_I64:
                    if (!exact(v, -9223372036854775808.0, 9223372036854774784.0))
                        goto bad;
                    out = put_u64(out, (uint64_t)(int64_t)v);
                    break;
                case BL_TRACE_U32:
                    if (!exact(v, 0.0, 4294967295.0))
                        goto bad;
                    out = put_u32(out, (uint32_t)v);
                    break;
                default: /* BL_TRACE_U8 */
                    if (!exact(v, 0.0, 255.0))
                        goto bad;
                    *out++ = (uint8_t)v;
                    break;
                }
            }
            /* opcode, record length (what follows the length), channel, sequence, times */
            head[0] = 0x05;
            put_u64(head + 1, (uint64_t)(out - head) - 9u);
            head[9] = (uint8_t)msg->channel;
            head[10] = (uint8_t)(msg->channel >> 8);
            put_u32(head + 11, (uint32_t)seq);
            put_u64(head + 15, tn);
            put_u64(head + 23, tn);
            continue;
        bad:
            err->row = r, err->message = m, err->field = f;
            return -1;
        }
    }
    return 0;
}
