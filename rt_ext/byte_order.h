/* byte_order.h - little-endian reads and writes of wire fields (EtherCAT frames and
 * registers, CANopen PDOs): byte by byte, so neither the host's order nor alignment
 * matters.  RT-safe, all of them.
 */
#ifndef BILATERAL_BYTE_ORDER_H
#define BILATERAL_BYTE_ORDER_H

#include <stdint.h>

static inline uint16_t bl_get16(const uint8_t *p)
{
    return (uint16_t)(p[0] | p[1] << 8);
}
static inline uint32_t bl_get32(const uint8_t *p)
{
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}
static inline void bl_put16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}
static inline void bl_put32(uint8_t *p, uint32_t v)
{
    bl_put16(p, (uint16_t)v);
    bl_put16(p + 2, (uint16_t)(v >> 16));
}
static inline uint64_t bl_get64(const uint8_t *p)
{
    return (uint64_t)bl_get32(p) | (uint64_t)bl_get32(p + 4) << 32;
}
static inline void bl_put64(uint8_t *p, uint64_t v)
{
    bl_put32(p, (uint32_t)v);
    bl_put32(p + 4, (uint32_t)(v >> 32));
}

#endif
