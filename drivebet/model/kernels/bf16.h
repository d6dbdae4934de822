/* bfloat16 <-> float32, shared by the kernels: bf16 is the top half of an fp32's bits; rounding to
 * bf16 is to nearest, ties to even, with NaNs kept quiet - as torch rounds. */
#ifndef DRIVEBET_BF16_H
#define DRIVEBET_BF16_H
#include <stdint.h>
#include <string.h>

static inline float from_bf16(uint16_t h) {
    const uint32_t u = (uint32_t)h << 16;
    float f;
    memcpy(&f, &u, sizeof f);
    return f;
}

static inline uint16_t to_bf16(float f) {
    uint32_t u;
    memcpy(&u, &f, sizeof u);
    if ((u & 0x7fffffffu) > 0x7f800000u) return (uint16_t)((u >> 16) | 0x40u);
    return (uint16_t)((u + 0x7fffu + ((u >> 16) & 1u)) >> 16);
}
#endif
