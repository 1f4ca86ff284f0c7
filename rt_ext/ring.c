/* ring.c - what the real-time thread shares with Python: an SPSC ring of sample records and a
 * seqlock mailbox.
 *
 * Who writes what (LinuxCNC HAL style): the ring's head and the records are written only by
 * the real-time thread, its tail only by the drain (Python, holding the GIL); the mailbox is
 * written only by Python and read only by the real-time thread.  Neither side ever waits for
 * the other.
 */
#include <stdlib.h>
#include <string.h>

#include "bilateral_rt.h"
#include "rt.h"

/* Not RT-safe (allocates).  capacity must be a power of two. */
int bl_ring_init(bl_ring *r, size_t stride, uint64_t capacity)
{
    memset(r, 0, sizeof *r);
    if (capacity < 2 || (capacity & (capacity - 1)))
        return -1;
    r->buf = (double *)calloc(capacity * stride, sizeof(double));
    if (!r->buf)
        return -1;
    r->stride = stride;
    r->capacity = capacity;
    atomic_init(&r->head, 0);
    atomic_init(&r->tail, 0);
    atomic_init(&r->drops, 0);
    return 0;
}

/* Not RT-safe. */
void bl_ring_free(bl_ring *r)
{
    free(r->buf);
    r->buf = NULL;
}

/* Producer side.  A full ring drops the record and counts it: the loop never waits for the
 * trace writer.  Returns 1 when the record was dropped.  RT-safe. */
int bl_ring_push(bl_ring *r, const double *rec)
{
    uint64_t head = atomic_load_explicit(&r->head, memory_order_relaxed);
    uint64_t tail = atomic_load_explicit(&r->tail, memory_order_acquire);
    if (head - tail >= r->capacity) {
        atomic_fetch_add_explicit(&r->drops, 1, memory_order_relaxed);
        return 1;
    }
    memcpy(r->buf + (head & (r->capacity - 1)) * r->stride, rec, r->stride * sizeof(double));
    atomic_store_explicit(&r->head, head + 1, memory_order_release);
    return 0;
}

/* Consumer side: copy up to max records into out, oldest first.  Not called from the
 * real-time thread (it runs in the drain), but it does not block either. */
uint64_t bl_ring_pop(bl_ring *r, double *out, uint64_t max)
{
    uint64_t tail = atomic_load_explicit(&r->tail, memory_order_relaxed);
    uint64_t head = atomic_load_explicit(&r->head, memory_order_acquire);
    uint64_t n = head - tail, i;
    if (n > max)
        n = max;
    for (i = 0; i < n; i++)
        memcpy(out + i * r->stride, r->buf + ((tail + i) & (r->capacity - 1)) * r->stride,
               r->stride * sizeof(double));
    atomic_store_explicit(&r->tail, tail + n, memory_order_release);
    return n;
}

/* Seqlock writer (the supervisor, one writer at a time: it holds the GIL).  The sequence is
 * odd while the command is being written, so a reader can tell a torn copy.  Not for the
 * real-time thread. */
void bl_mailbox_write(bl_mailbox *m, const bl_command *c)
{
    uint32_t s = atomic_load_explicit(&m->seq, memory_order_relaxed);
    atomic_store_explicit(&m->seq, s + 1, memory_order_relaxed);
    atomic_thread_fence(memory_order_release);
    memcpy((void *)&m->cmd, c, sizeof *c);
    atomic_store_explicit(&m->seq, s + 2, memory_order_release);
}

/* Seqlock reader: one attempt, never a spin.  Returns 1 with a consistent copy in *out, 0
 * when a write was in progress (the loop then keeps last period's command).  RT-safe. */
int bl_mailbox_read(bl_mailbox *m, bl_command *out)
{
    uint32_t s1 = atomic_load_explicit(&m->seq, memory_order_acquire), s2;
    if (s1 & 1u)
        return 0;
    memcpy(out, (const void *)&m->cmd, sizeof *out);
    atomic_thread_fence(memory_order_acquire);
    s2 = atomic_load_explicit(&m->seq, memory_order_relaxed);
    return s1 == s2;
}
