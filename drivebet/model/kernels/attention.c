/* Causal self-attention over short sequences, forward and backward, on CPU threads.
 *
 * drivebet's transformer attends over a handful of tokens (VQ-BeT: 4), so torch spends its
 * time on the ~15 small ops around two batched 4x20 matrix products per head, not on maths.
 * These two functions do the whole attention of one layer in one pass over qkv, in fp32.
 *
 * Layouts (all contiguous, row-major); qkv, y, dy and dqkv are float32, or all bfloat16 when bf16 != 0
 * (the maths is fp32 either way; bf16 results are rounded to nearest even, as torch rounds):
 *   qkv    (B, L, 3D): q, k, v side by side; head h is columns [h*E, (h+1)*E) of each, E = D/H
 *   attend (B, L, L) uint8: query i may read key j (only the last Q query rows are read)
 *   keep   (B, H, Q, L) uint8 dropout keep mask (NULL: no dropout); kept weights are scaled by keep_scale
 *   probs  (B, H, Q, L) float: softmax weights before dropout (written by forward, read by backward)
 *   y      (B, Q, D): output of the last Q positions, heads side by side
 *   dqkv   (B, L, 3D): gradient of qkv (written whole; rows before L-Q get no query gradient)
 *   work   (threads, 2 L 3D) float: scratch, one slice per thread
 * A query that may read no key gets all-zero weights (torch would give NaN). D <= 1024, L <= 64.
 * Samples are split over `threads` OpenMP threads (torch's own pool where the library is built with
 * -fopenmp: the process then has one libgomp); each sample's maths is the same whatever thread runs
 * it, so results do not depend on the thread count.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

#include "bf16.h"

#ifdef _OPENMP
#include <omp.h>
#define THREAD omp_get_thread_num()
#else
#define THREAD 0
#endif

#define MAXL 64
#define MAXD 1024
#define INLINE static inline __attribute__((always_inline))

/* n values of a float32 (bf16 == 0) or bfloat16 buffer, from element at, into fp32 dst */
static inline void load(const void *src, int bf16, int64_t at, int64_t n, float *restrict dst) {
    if (!bf16) {
        memcpy(dst, (const float *)src + at, sizeof(float) * n);
        return;
    }
    const uint16_t *restrict h = (const uint16_t *)src + at;
#pragma omp simd
    for (int64_t e = 0; e < n; e++) dst[e] = from_bf16(h[e]);
}

/* n fp32 values into a float32 or bfloat16 buffer at element at */
static inline void store(void *dst, int bf16, int64_t at, int64_t n, const float *restrict src) {
    if (!bf16) {
        memcpy((float *)dst + at, src, sizeof(float) * n);
        return;
    }
    uint16_t *restrict h = (uint16_t *)dst + at;
#pragma omp simd
    for (int64_t e = 0; e < n; e++) h[e] = to_bf16(src[e]);
}

/* Per-head sums of the elementwise product of a and b (D = H * E wide): out[h] = a_h . b_h.
 * The product runs over all D channels at once (vectorised), then E-wide segments are summed. */
INLINE void head_dots(const float *restrict a, const float *restrict b, float *restrict out,
                             float *restrict tmp, int64_t H, int64_t E) {
    const int64_t D = H * E;
#pragma omp simd
    for (int64_t e = 0; e < D; e++) tmp[e] = a[e] * b[e];
    for (int64_t h = 0; h < H; h++) {
        float acc = 0.0f;
        for (int64_t e = h * E; e < (h + 1) * E; e++) acc += tmp[e];
        out[h] = acc;
    }
}

/* wide[e] = w[head of e] over D = H * E channels */
INLINE void widen(const float *restrict w, float *restrict wide, int64_t H, int64_t E) {
    for (int64_t h = 0; h < H; h++)
        for (int64_t e = h * E; e < (h + 1) * E; e++) wide[e] = w[h];
}

/* out[e] += wide[e] * a[e] */
INLINE void fma_into(float *restrict out, const float *restrict wide, const float *restrict a, int64_t D) {
#pragma omp simd
    for (int64_t e = 0; e < D; e++) out[e] += wide[e] * a[e];
}

INLINE void forward_impl(const void *qkv, const uint8_t *restrict attend, const uint8_t *restrict keep,
                         float keep_scale, float *restrict probs, void *y, int bf16, int64_t B, int64_t L,
                         int64_t Q, int64_t H, const int64_t E, float *work, int threads) {
    const int64_t D = H * E, row = 3 * D;
    const float scale = 1.0f / sqrtf((float)E);
#pragma omp parallel num_threads(threads) if (threads > 1 && B > 1)
    {
        float tmp[MAXD], s[MAXL][MAXL], w[MAXL], out[MAXD];   /* s[j][h]: score of key j in head h */
        float *base = work + (int64_t)THREAD * 2 * L * row;     /* one sample's qkv in fp32 */
#pragma omp for schedule(static)
        for (int64_t b = 0; b < B; b++) {
            load(qkv, bf16, b * L * row, L * row, base);
            for (int64_t qi = 0; qi < Q; qi++) {
                const int64_t i = L - Q + qi;
                const uint8_t *ok = attend + (b * L + i) * L;
                const float *q = base + i * row;
                memset(out, 0, sizeof(float) * D);
                for (int64_t j = 0; j < L; j++)
                    if (ok[j]) head_dots(q, base + j * row + D, s[j], tmp, H, E);
                for (int64_t h = 0; h < H; h++) {
                    float m = -INFINITY, total = 0.0f;
                    for (int64_t j = 0; j < L; j++)
                        if (ok[j] && s[j][h] * scale > m) m = s[j][h] * scale;
                    float *p = probs + ((b * H + h) * Q + qi) * L;
                    for (int64_t j = 0; j < L; j++) {
                        p[j] = ok[j] ? expf(s[j][h] * scale - m) : 0.0f;
                        total += p[j];
                    }
                    const float inv = total > 0.0f ? 1.0f / total : 0.0f;
                    for (int64_t j = 0; j < L; j++) p[j] *= inv;
                }
                for (int64_t j = 0; j < L; j++) {
                    if (!ok[j]) continue;
                    for (int64_t h = 0; h < H; h++) {
                        const int64_t at = ((b * H + h) * Q + qi) * L + j;
                        w[h] = keep ? (keep[at] ? probs[at] * keep_scale : 0.0f) : probs[at];
                    }
                    widen(w, tmp, H, E);
                    fma_into(out, tmp, base + j * row + 2 * D, D);
                }
                store(y, bf16, (b * Q + qi) * D, D, out);
            }
    }
    }
}

INLINE void backward_impl(const void *qkv, const uint8_t *restrict keep, float keep_scale,
                          const float *restrict probs, const void *dy, void *dqkv, int bf16, int64_t B,
                          int64_t L, int64_t Q, int64_t H, const int64_t E, float *work, int threads) {
    const int64_t D = H * E, row = 3 * D;
    const float scale = 1.0f / sqrtf((float)E);
#pragma omp parallel num_threads(threads) if (threads > 1 && B > 1)
    {
        float tmp[MAXD], dp[MAXL][MAXL], w[MAXL], dq[MAXD], g[MAXD];   /* dp[j][h] */
        float *base = work + (int64_t)THREAD * 2 * L * row, *dbase = base + L * row;   /* one sample, fp32 */
#pragma omp for schedule(static)
        for (int64_t b = 0; b < B; b++) {
            load(qkv, bf16, b * L * row, L * row, base);
            memset(dbase, 0, sizeof(float) * L * row);
            for (int64_t qi = 0; qi < Q; qi++) {
                const int64_t i = L - Q + qi;
                load(dy, bf16, (b * Q + qi) * D, D, g);
                float dot_pdp[MAXL] = {0};
                for (int64_t j = 0; j < L; j++) {
                    head_dots(g, base + j * row + 2 * D, dp[j], tmp, H, E);           /* dy . v_j per head */
                    for (int64_t h = 0; h < H; h++) {
                        const int64_t at = ((b * H + h) * Q + qi) * L + j;
                        const float kw = keep ? (keep[at] ? keep_scale : 0.0f) : 1.0f;
                        w[h] = probs[at] * kw;
                        dp[j][h] *= kw;
                        dot_pdp[h] += probs[at] * dp[j][h];
                    }
                    widen(w, tmp, H, E);
                    fma_into(dbase + j * row + 2 * D, tmp, g, D);                     /* dv_j += w dy */
                }
                memset(dq, 0, sizeof(float) * D);
                for (int64_t j = 0; j < L; j++) {
                    for (int64_t h = 0; h < H; h++) {
                        const int64_t at = ((b * H + h) * Q + qi) * L + j;
                        w[h] = probs[at] * (dp[j][h] - dot_pdp[h]) * scale;           /* d score */
                    }
                    widen(w, tmp, H, E);
                    fma_into(dq, tmp, base + j * row + D, D);                         /* dq += ds k_j */
                    fma_into(dbase + j * row + D, tmp, base + i * row, D);            /* dk_j += ds q */
                }
                float *dqi = dbase + i * row;
#pragma omp simd
                for (int64_t e = 0; e < D; e++) dqi[e] += dq[e];
            }
            store(dqkv, bf16, b * L * row, L * row, dbase);
    }
    }
}

/* The public entry points: common head widths get their own copy of the loops (a constant
 * width lets the compiler unroll and vectorise the per-head sums); any other width runs the
 * generic copy. */
#define BY_WIDTH(call, E)                                                              \
    switch (E) {                                                                       \
    case 8: call(8); break;                                                            \
    case 16: call(16); break;                                                          \
    case 20: call(20); break;                                                          \
    case 32: call(32); break;                                                          \
    case 64: call(64); break;                                                          \
    default: call(E);                                                                  \
    }

void attention_forward(const void *qkv, const uint8_t *attend, const uint8_t *keep, float keep_scale,
                       float *probs, void *y, int bf16, int64_t B, int64_t L, int64_t Q, int64_t H, int64_t E,
                       float *work, int threads) {
#define FWD(W) forward_impl(qkv, attend, keep, keep_scale, probs, y, bf16, B, L, Q, H, W, work, threads)
    BY_WIDTH(FWD, E)
#undef FWD
}

void attention_backward(const void *qkv, const uint8_t *keep, float keep_scale, const float *probs,
                        const void *dy, void *dqkv, int bf16, int64_t B, int64_t L, int64_t Q, int64_t H,
                        int64_t E, float *work, int threads) {
#define BWD(W) backward_impl(qkv, keep, keep_scale, probs, dy, dqkv, bf16, B, L, Q, H, W, work, threads)
    BY_WIDTH(BWD, E)
#undef BWD
}
