/* channel.c - the network between master and slave, one direction at a time.
 *
 * Packet k carries the sender's sample k (the delay line's newest slot).  It is given a
 * delay d[k] in whole samples (constant, uniform, or replayed from a recorded table) and may
 * be lost (Bernoulli, or Gilbert-Elliott bursts).  At sample j the receiver uses the newest
 * packet that has arrived, s(j) = max{k <= j : k + d[k] <= j, k not lost}, and holds it until
 * a newer one arrives: a late packet never replaces a newer one.  The delay applied at j is
 * the age j - s(j), and the controller reads the far side's sample that many periods back.
 * With the constant delay d every age is d (after the start, where the primed line stands
 * in for the packets not yet sent), so eq. 18 with d1, d2 is the special case.  An age past
 * max_age (channel.timeout) faults the loop.
 *
 * Everything here is seeded and runs in lock-step, so the Python twin (reference.py,
 * Channel) repeats it to the bit.  RT-safe: no allocation, O(d_max) work per period. */
#include "bilateral_rt.h"

#include <string.h>

/* uniform on [0, 1) from the top 53 bits, as the force noise draws its uniforms */
static double uniform01(bl_rng *r)
{
    return (double)(bl_rng_next(r) >> 11) * 0x1.0p-53;
}

static int draw_delay(const bl_channel_params *c, bl_channel_state *s, uint64_t k)
{
    switch (c->delay_type) {
    case BL_CHAN_DELAY_UNIFORM: {
        /* Lemire's multiply-shift on the top 32 bits: no division, and the twin's integer
         * arithmetic gives the same value */
        uint64_t span = (uint64_t)(c->d_max - c->d_min) + 1u;
        return c->d_min + (int)(((bl_rng_next(&s->delay_rng) >> 32) * span) >> 32);
    }
    case BL_CHAN_DELAY_TRACE:
        return c->trace[k % (uint64_t)c->trace_len];
    default:
        return c->d_min;
    }
}

static int draw_loss(const bl_channel_params *c, bl_channel_state *s)
{
    switch (c->loss_type) {
    case BL_CHAN_LOSS_BERNOULLI:
        return uniform01(&s->loss_rng) < c->loss_rate;
    case BL_CHAN_LOSS_GILBERT:
        /* the state moves first, then this packet is lost with the new state's rate */
        if (s->bad)
            s->bad = !(uniform01(&s->loss_rng) < c->p_bg);
        else
            s->bad = uniform01(&s->loss_rng) < c->p_gb;
        return uniform01(&s->loss_rng) < (s->bad ? c->loss_bad : c->loss_good);
    default:
        return 0;
    }
}

/* Streams BL_STREAM_CHANNEL + 2 dir and + 1: apart from the force-noise streams.
 * RT-safe: bounded by the window. */
void bl_channel_reset(const bl_channel_params *c, bl_channel_state *s, uint64_t seed, int dir)
{
    bl_rng_seed(&s->delay_rng, seed, (uint64_t)(BL_STREAM_CHANNEL + 2 * dir));
    bl_rng_seed(&s->loss_rng, seed, (uint64_t)(BL_STREAM_CHANNEL + 2 * dir + 1));
    s->bad = 0;
    s->held = 0;
    s->age = 0;
    s->lost = 0;
    s->window = c->d_max + 1;
    if (s->arrival) {
        int i;
        for (i = 0; i < s->window; i++)
            s->arrival[i] = UINT64_MAX;
    }
}

/* Period k: send packet k (its delay and loss drawn now), then take the newest packet that
 * has arrived by k.  Packets older than the window (d_max) have arrived or never will, and
 * the held one is newer than any of them.  RT-safe. */
void bl_channel_step(const bl_channel_params *c, bl_channel_state *s, uint64_t k)
{
    const uint64_t w = (uint64_t)s->window;
    int d = draw_delay(c, s, k);
    uint64_t i, lo;
    s->lost = draw_loss(c, s);
    s->arrival[k % w] = s->lost ? UINT64_MAX : k + (uint64_t)d;
    lo = k + 1 >= w ? k + 1 - w : 0;
    for (i = k + 1; i > lo && i - 1 > s->held; i--) {
        if (s->arrival[(i - 1) % w] <= k) {
            s->held = i - 1;
            break;
        }
    }
    /* k == 0 with packet 0 still in flight: the primed line is what the receiver has */
    {
        uint64_t age = k - s->held;
        s->age = age > (uint64_t)c->max_age ? c->max_age + 1 : (int)age;
    }
}
