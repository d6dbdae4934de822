/* Inverted dropout for CPU tensors with a counter-based mask: no mask is stored.
 *
 * Element i of a call with seed s is kept when its 16-bit uniform u(s, i) >= threshold
 * (threshold = p * 2^16, rounded): u(s, i) is field i % 4 of splitmix64's output for the
 * counter s + (i / 4 + 1) * golden gamma. Forward and backward regenerate the same mask from
 * (seed, i), so the backward pass needs only the seed. Kept values are scaled by `scale`
 * (1 / (1 - p)); x, y, dy, dx are float32 or, when bf16 != 0, bfloat16 (the product is taken
 * in fp32 and rounded to nearest even, as torch rounds). The words are split over `threads` OpenMP
 * threads on large buffers; an element's mask depends only on (seed, i), never on the split.
 */
#include <stdint.h>
#include <string.h>

#include "bf16.h"

static inline uint64_t mix(uint64_t z) {
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
}

static inline uint64_t word(uint64_t seed, int64_t w) {
    return mix(seed + (uint64_t)(w + 1) * 0x9E3779B97F4A7C15ull);
}

/* split the words of a call over threads only where there are enough of them */
#define PARALLEL_WORDS 8192

/* keep[i] = 1 where element i of a call with this seed is kept (for masks used elsewhere) */
void dropout_mask(uint8_t *restrict keep, int64_t n, uint64_t seed, uint32_t threshold, int threads) {
    const int64_t full = n / 4;
#pragma omp parallel for simd num_threads(threads) if (threads > 1 && full >= PARALLEL_WORDS) schedule(static)
    for (int64_t w = 0; w < full; w++) {
        const uint64_t r = word(seed, w);
        for (int f = 0; f < 4; f++) keep[w * 4 + f] = ((r >> (16 * f)) & 0xffffu) >= threshold;
    }
    const uint64_t r = word(seed, full);
    for (int64_t i = full * 4; i < n; i++) keep[i] = ((r >> (16 * (i % 4))) & 0xffffu) >= threshold;
}

/* The factor of element f of a word r: scale where kept, else 0 */
#define FACTOR(r, f) ((((r) >> (16 * (f))) & 0xffffu) >= threshold ? scale : 0.0f)

/* b[i] = a[i] * factor over the whole buffer, for one element type: LOAD(v) to float, STORE(f) back */
#define APPLY(T, LOAD, STORE)                                                          \
    do {                                                                               \
        const T *restrict a = x;                                                       \
        T *restrict b = y;                                                             \
        _Pragma("omp parallel for simd num_threads(threads) if (threads > 1 && full >= PARALLEL_WORDS) schedule(static)") \
        for (int64_t w = 0; w < full; w++) {                                           \
            const uint64_t r = word(seed, w);                                          \
            for (int f = 0; f < 4; f++) b[w * 4 + f] = STORE(LOAD(a[w * 4 + f]) * FACTOR(r, f)); \
        }                                                                              \
        const uint64_t r = word(seed, full);                                           \
        for (int64_t i = full * 4; i < n; i++) b[i] = STORE(LOAD(a[i]) * FACTOR(r, i % 4)); \
    } while (0)

#define AS_IS(v) (v)

/* y = keep ? x * scale : 0 (the backward pass is the same map applied to dy) */
void dropout_apply(const void *x, void *y, int64_t n, uint64_t seed, uint32_t threshold, float scale, int bf16,
                   int threads) {
    const int64_t full = n / 4;
    if (bf16) APPLY(uint16_t, from_bf16, to_bf16);
    else APPLY(float, AS_IS, AS_IS);
}
