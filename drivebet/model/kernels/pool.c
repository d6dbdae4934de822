/* Masked max over a set of tokens, forward and backward (the pooled object encoder).
 *
 *   tok  (B, K, D): per-object tokens, float32 or (bf16 != 0) bfloat16
 *   mask (B, K) uint8: object present
 *   out  (B, D) same dtype: channel-wise max over the present objects, 0 where none is present
 *   arg  (B, D) int32: the object that gave it (the first of equal ones), -1 where none
 *   backward: dtok (B, K, D) = g (B, D) at the winning object of each channel, 0 elsewhere
 * A NaN token value is not propagated as torch's max would (it never wins a comparison); the builder
 * refuses non-finite features, so none reaches here from samples.
 */
#include <stdint.h>
#include <string.h>

#include "bf16.h"

void pool_max_forward(const void *tok, const uint8_t *restrict mask, void *out, int32_t *restrict arg, int bf16,
                      int64_t B, int64_t K, int64_t D) {
    for (int64_t b = 0; b < B; b++) {
        int32_t *a = arg + b * D;
        int64_t first = -1;
        for (int64_t k = 0; k < K && first < 0; k++)
            if (mask[b * K + k]) first = k;
        for (int64_t d = 0; d < D; d++) a[d] = (int32_t)first;
        if (first < 0) {
            if (bf16) memset((uint16_t *)out + b * D, 0, 2 * D);
            else memset((float *)out + b * D, 0, 4 * D);
            continue;
        }
        /* the running max in the input's own dtype: bf16 values compare exactly as floats */
        if (bf16) {
            const uint16_t *t = (const uint16_t *)tok + b * K * D;
            uint16_t *o = (uint16_t *)out + b * D;
            memcpy(o, t + first * D, 2 * D);
            for (int64_t k = first + 1; k < K; k++) {
                if (!mask[b * K + k]) continue;
                for (int64_t d = 0; d < D; d++)
                    if (from_bf16(t[k * D + d]) > from_bf16(o[d])) { o[d] = t[k * D + d]; a[d] = (int32_t)k; }
            }
        } else {
            const float *t = (const float *)tok + b * K * D;
            float *restrict o = (float *)out + b * D;
            memcpy(o, t + first * D, 4 * D);
            for (int64_t k = first + 1; k < K; k++) {
                if (!mask[b * K + k]) continue;
                for (int64_t d = 0; d < D; d++)
                    if (t[k * D + d] > o[d]) { o[d] = t[k * D + d]; a[d] = (int32_t)k; }
            }
        }
    }
}

void pool_max_backward(const void *g, const int32_t *restrict arg, void *dtok, int bf16, int64_t B, int64_t K,
                       int64_t D) {
    const int64_t size = bf16 ? 2 : 4;
    memset(dtok, 0, (size_t)(size * B * K * D));
    for (int64_t b = 0; b < B; b++)
        for (int64_t d = 0; d < D; d++) {
            const int32_t k = arg[b * D + d];
            if (k < 0) continue;
            if (bf16) ((uint16_t *)dtok)[(b * K + k) * D + d] = ((const uint16_t *)g)[b * D + d];
            else ((float *)dtok)[(b * K + k) * D + d] = ((const float *)g)[b * D + d];
        }
}
