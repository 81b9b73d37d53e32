/* Fused CPU kernels of torchskin: linear blend skinning (forward and backward) and dual
 * quaternion skinning (forward), over each vertex's K influences, vectorised across poses.
 *
 * Layouts (all contiguous, row-major):
 *   rest    (V, 3)        rest vertices
 *   weights (V, K)        influence weights;  indices (V, K) int64 joint indices (checked by Python)
 *   affine  (ceil(B / pw), J, 12, pw)  the top 3x4 block of each skinning transform, row-major,
 *                         poses in blocks of pw <= PB innermost (a block's table stays in cache)
 *   out     (B, V, 3)     posed vertices
 * A vertex block's results are accumulated as (VB, 3, PB) so the inner loops run over poses
 * (contiguous, SIMD), then written transposed into (B, V, 3).
 * Built by torchskin/_kernels/__init__.py with -O3 -march=native -fopenmp; one function per
 * dtype is generated from the macros below.
 */
#include <stdint.h>
#include <string.h>
#include <math.h>
#include <float.h>
#include <stdlib.h>
#include <omp.h>

#define VB 32
#define PB 32

/* Writing a block's accumulators acc[VB][3][PB] ((vertex, coordinate) rows, pose columns) into
 * out (B, V, 3) is a transpose, and so is reading a gradient the other way. transpose_tiles_*
 * does it for full blocks of float32 in 16x16 AVX-512 (or 8x8 AVX2) register tiles and returns
 * 1; 0 means "use the scalar loop" (double, neither instruction set, partial blocks). */
#if defined(__AVX2__) || defined(__AVX512F__)
#include <immintrin.h>
#endif
#if defined(__AVX512F__)
static inline void transpose16_store(const float *src, int64_t src_stride, float *dst,
                                     int64_t dst_stride)
{
    /* dst[c * dst_stride + r] = src[r * src_stride + c], r, c < 16. */
    __m512 r[16], t[16];
    for (int i = 0; i < 16; ++i) r[i] = _mm512_loadu_ps(src + i * src_stride);
    for (int i = 0; i < 16; i += 2) {
        t[i] = _mm512_unpacklo_ps(r[i], r[i + 1]);
        t[i + 1] = _mm512_unpackhi_ps(r[i], r[i + 1]);
    }
    /* u[g][q] = r[4g + q]: 128-bit lane L holds column 4L + q of rows 4g..4g+3 */
    for (int g = 0; g < 4; ++g) {
        __m512d a = _mm512_castps_pd(t[4 * g]), b = _mm512_castps_pd(t[4 * g + 1]);
        __m512d c = _mm512_castps_pd(t[4 * g + 2]), d = _mm512_castps_pd(t[4 * g + 3]);
        r[4 * g] = _mm512_castpd_ps(_mm512_unpacklo_pd(a, c));
        r[4 * g + 1] = _mm512_castpd_ps(_mm512_unpackhi_pd(a, c));
        r[4 * g + 2] = _mm512_castpd_ps(_mm512_unpacklo_pd(b, d));
        r[4 * g + 3] = _mm512_castpd_ps(_mm512_unpackhi_pd(b, d));
    }
    for (int q = 0; q < 4; ++q) {
        __m512 x0 = _mm512_shuffle_f32x4(r[q], r[4 + q], 0x88);
        __m512 x1 = _mm512_shuffle_f32x4(r[q], r[4 + q], 0xDD);
        __m512 y0 = _mm512_shuffle_f32x4(r[8 + q], r[12 + q], 0x88);
        __m512 y1 = _mm512_shuffle_f32x4(r[8 + q], r[12 + q], 0xDD);
        _mm512_storeu_ps(dst + (0 + q) * dst_stride, _mm512_shuffle_f32x4(x0, y0, 0x88));
        _mm512_storeu_ps(dst + (8 + q) * dst_stride, _mm512_shuffle_f32x4(x0, y0, 0xDD));
        _mm512_storeu_ps(dst + (4 + q) * dst_stride, _mm512_shuffle_f32x4(x1, y1, 0x88));
        _mm512_storeu_ps(dst + (12 + q) * dst_stride, _mm512_shuffle_f32x4(x1, y1, 0xDD));
    }
}

/* dst[c * dst_stride + r] = src[r * src_stride + c] for r < rows, c < cols, both multiples
 * of 16, in 16x16 tiles; returns 0 (the caller's scalar loop) otherwise. */
static inline int transpose_tiles_f32(const float *src, int64_t src_stride, float *dst,
                                      int64_t dst_stride, int64_t rows, int64_t cols)
{
    if (rows % 16 != 0 || cols % 16 != 0) return 0;
    for (int64_t c0 = 0; c0 < cols; c0 += 16)
        for (int64_t r0 = 0; r0 < rows; r0 += 16)
            transpose16_store(src + r0 * src_stride + c0, src_stride,
                              dst + c0 * dst_stride + r0, dst_stride);
    return 1;
}
#elif defined(__AVX2__)
#define TRANSPOSE8_ONLY
#else
#define transpose_tiles_f32(src, src_stride, dst, dst_stride, rows, cols) 0
#endif
#if defined(__AVX2__)
/* r[c] lane t <- r[t] lane c: the 8x8 transpose of eight 8-float rows. */
static inline void transpose8_f32(__m256 r[8])
{
    __m256 t[8], u[8];
    for (int i = 0; i < 4; ++i) {
        t[2 * i] = _mm256_unpacklo_ps(r[2 * i], r[2 * i + 1]);
        t[2 * i + 1] = _mm256_unpackhi_ps(r[2 * i], r[2 * i + 1]);
    }
    for (int i = 0; i < 2; ++i)
        for (int h = 0; h < 2; ++h) {
            u[4 * i + 2 * h] = _mm256_shuffle_ps(t[4 * i + h], t[4 * i + 2 + h], 0x44);
            u[4 * i + 2 * h + 1] = _mm256_shuffle_ps(t[4 * i + h], t[4 * i + 2 + h], 0xEE);
        }
    /* u[0..3]: components 0-3 (low half) / 4-7 (high half) of rows 0-3; u[4..7] of rows 4-7 */
    for (int c = 0; c < 4; ++c) {
        r[c] = _mm256_permute2f128_ps(u[c], u[4 + c], 0x20);
        r[4 + c] = _mm256_permute2f128_ps(u[c], u[4 + c], 0x31);
    }
}

#endif
#if defined(__AVX2__) && defined(__FMA__)
/* Eight poses' antipodality test of an influence with rotation quaternion rows r0..r3: -0.0 in
 * the lanes where its dot with the running blend q0..q3 (or, without the running pivot, with
 * the pivot's rows at p, pose stride pw) is negative, else 0 (NaN and -0: 0), to flip a weight's
 * sign with one xor; DQS_BLOCK's `d < 0 ? -w : w`, the dot in its order. */
static inline __m256 dqs_flip_avx2(int running, const float *p, int64_t pw, __m256 q0, __m256 q1,
                                   __m256 q2, __m256 q3, __m256 r0, __m256 r1, __m256 r2,
                                   __m256 r3)
{
    __m256 d;
    if (running) {
        d = _mm256_fmadd_ps(q1, r1, _mm256_mul_ps(q0, r0));
        d = _mm256_fmadd_ps(q3, r3, _mm256_fmadd_ps(q2, r2, d));
    } else {
        d = _mm256_fmadd_ps(_mm256_loadu_ps(p + pw), r1, _mm256_mul_ps(_mm256_loadu_ps(p), r0));
        d = _mm256_fmadd_ps(_mm256_loadu_ps(p + 2 * pw), r2, d);
        d = _mm256_fmadd_ps(_mm256_loadu_ps(p + 3 * pw), r3, d);
    }
    return _mm256_and_ps(_mm256_cmp_ps(d, _mm256_setzero_ps(), _CMP_LT_OQ),
                         _mm256_set1_ps(-0.0f));
}

typedef float Vec8f __attribute__((vector_size(32)));

/* DQS's closed form at eight poses (DQS_BLOCK's formulas, in its order): from the blended real
 * part a0, d and dual part ae, e at rest point p, n2 = |b0|^2, scale = 2 / max(n2, eps) (eps
 * where n2 is NaN, as DQS_BLOCK's n2 > eps ? n2 : eps), u = d x p + a0 p + e and
 * o = d x u + a0 e - ae d; the skinned point is p + scale o. */
typedef struct { Vec8f n2, scale, ux, uy, uz, ox, oy, oz; } DqsTerms8;
static inline DqsTerms8 dqs_terms_avx2(__m256 q0, __m256 q1, __m256 q2, __m256 q3, __m256 q4,
                                       __m256 q5, __m256 q6, __m256 q7, Vec8f x, Vec8f y,
                                       Vec8f z, Vec8f floor_)
{
    const Vec8f a0 = (Vec8f)q0, dx = (Vec8f)q1, dy = (Vec8f)q2, dz = (Vec8f)q3;
    const Vec8f ae = (Vec8f)q4, ex = (Vec8f)q5, ey = (Vec8f)q6, ez = (Vec8f)q7;
    DqsTerms8 t;
    t.n2 = a0 * a0 + dx * dx + dy * dy + dz * dz;
    t.scale = 2 / (Vec8f)_mm256_max_ps((__m256)t.n2, (__m256)floor_);
    t.ux = dy * z - dz * y + a0 * x + ex;
    t.uy = dz * x - dx * z + a0 * y + ey;
    t.uz = dx * y - dy * x + a0 * z + ez;
    t.ox = dy * t.uz - dz * t.uy + a0 * ex - ae * dx;
    t.oy = dz * t.ux - dx * t.uz + a0 * ey - ae * dy;
    t.oz = dx * t.uy - dy * t.ux + a0 * ez - ae * dz;
    return t;
}

/* The sum of a register's eight lanes. */
static inline float hsum8_avx2(__m256 x)
{
    __m128 half = _mm_add_ps(_mm256_castps256_ps128(x), _mm256_extractf128_ps(x, 1));
    half = _mm_add_ps(half, _mm_movehl_ps(half, half));
    return _mm_cvtss_f32(_mm_add_ss(half, _mm_movehdup_ps(half)));
}

#endif
#ifdef TRANSPOSE8_ONLY
/* The same with 8x8 tiles of AVX2 registers: LBS at 16 and 128 poses 0.90x the time of the
 * scalar loop (Zen 3). */
static inline int transpose_tiles_f32(const float *src, int64_t src_stride, float *dst,
                                      int64_t dst_stride, int64_t rows, int64_t cols)
{
    if (rows % 8 != 0 || cols % 8 != 0) return 0;
    for (int64_t c0 = 0; c0 < cols; c0 += 8)
        for (int64_t r0 = 0; r0 < rows; r0 += 8) {
            __m256 r[8];
            for (int i = 0; i < 8; ++i) r[i] = _mm256_loadu_ps(src + (r0 + i) * src_stride + c0);
            transpose8_f32(r);
            for (int c = 0; c < 8; ++c) _mm256_storeu_ps(dst + (c0 + c) * dst_stride + r0, r[c]);
        }
    return 1;
}
#endif
#define transpose_tiles_f64(src, src_stride, dst, dst_stride, rows, cols) 0

/* One vertex block of LBS for W poses (W a compile-time constant where it can be, so the pose
 * loop is unrolled and each vertex's accumulators stay in registers across its influences). */
#define LBS_BLOCK(REAL, W)                                                                        \
    for (int64_t v = v0; v < v1; ++v) {                                                           \
        REAL a0[PB], a1[PB], a2[PB];                                                              \
        for (int64_t b = 0; b < (W); ++b) { a0[b] = 0; a1[b] = 0; a2[b] = 0; }                   \
        REAL x = rest[3 * v], y = rest[3 * v + 1], z = rest[3 * v + 2];                           \
        for (int64_t k = 0; k < K; ++k) {                                                         \
            REAL w = weights[v * K + k];                                                          \
            if (w == 0) continue;                                                                 \
            const REAL *t = table + indices[v * K + k] * 12 * pw;                                 \
            REAL wx = w * x, wy = w * y, wz = w * z;                                              \
            _Pragma("omp simd")                                                                   \
            for (int64_t b = 0; b < (W); ++b) {                                                   \
                a0[b] += wx * t[b] + wy * t[pw + b] + wz * t[2 * pw + b] + w * t[3 * pw + b];     \
                a1[b] += wx * t[4 * pw + b] + wy * t[5 * pw + b] + wz * t[6 * pw + b]            \
                         + w * t[7 * pw + b];                                                     \
                a2[b] += wx * t[8 * pw + b] + wy * t[9 * pw + b] + wz * t[10 * pw + b]           \
                         + w * t[11 * pw + b];                                                    \
            }                                                                                     \
        }                                                                                         \
        REAL *c0 = acc[v - v0][0], *c1 = acc[v - v0][1], *c2 = acc[v - v0][2];                    \
        for (int64_t b = 0; b < (W); ++b) { c0[b] = a0[b]; c1[b] = a1[b]; c2[b] = a2[b]; }        \
    }

#if defined(__AVX2__) && defined(__FMA__) && !defined(__AVX512F__)
/* LBS_BLOCK for float32 and W = 16 or 32 poses with AVX2 intrinsics: the 3 x W/8 accumulators
 * stay in registers across the influences. GCC's form of LBS_BLOCK zeroed its accumulator
 * arrays with `rep stos` (a fifth of the time) and kept them in memory: 22 cycles per
 * vertex-pose on Zen 3, where the products alone need 3. Same rounding as LBS_BLOCK (each
 * influence's four products summed, then added). */
#define LBS_BLOCK_AVX2(W)                                                                         \
static inline void lbs_block_avx2_##W(int64_t v0, int64_t v1, int64_t K, int64_t pw,            \
                                      const float *rest, const float *weights,                  \
                                      const int64_t *indices, const float *table,               \
                                      float acc[VB][3][PB])                                     \
{                                                                                                 \
    enum { Q = (W) / 8 };                                                                         \
    for (int64_t v = v0; v < v1; ++v) {                                                           \
        __m256 a[3][Q];                                                                           \
        for (int c = 0; c < 3; ++c)                                                               \
            for (int q = 0; q < Q; ++q) a[c][q] = _mm256_setzero_ps();                            \
        const float x = rest[3 * v], y = rest[3 * v + 1], z = rest[3 * v + 2];                    \
        for (int64_t k = 0; k < K; ++k) {                                                         \
            const float w = weights[v * K + k];                                                   \
            if (w == 0) continue;                                                                 \
            const float *t = table + indices[v * K + k] * 12 * pw;                                \
            const __m256 wx = _mm256_set1_ps(w * x), wy = _mm256_set1_ps(w * y);                  \
            const __m256 wz = _mm256_set1_ps(w * z), ww = _mm256_set1_ps(w);                      \
            for (int c = 0; c < 3; ++c)                                                           \
                for (int q = 0; q < Q; ++q) {                                                     \
                    const float *r = t + 4 * c * pw + 8 * q;                                      \
                    __m256 sum = _mm256_mul_ps(wx, _mm256_loadu_ps(r));                           \
                    sum = _mm256_fmadd_ps(wy, _mm256_loadu_ps(r + pw), sum);                      \
                    sum = _mm256_fmadd_ps(wz, _mm256_loadu_ps(r + 2 * pw), sum);                  \
                    sum = _mm256_fmadd_ps(ww, _mm256_loadu_ps(r + 3 * pw), sum);                  \
                    a[c][q] = _mm256_add_ps(a[c][q], sum);                                        \
                }                                                                                 \
        }                                                                                         \
        for (int c = 0; c < 3; ++c)                                                               \
            for (int q = 0; q < Q; ++q) _mm256_storeu_ps(&acc[v - v0][c][8 * q], a[c][q]);       \
    }                                                                                             \
}
LBS_BLOCK_AVX2(16)
LBS_BLOCK_AVX2(32)
#define LBS_FULL_BLOCK_float(W)                                                                   \
    lbs_block_avx2_##W(v0, v1, K, pw, rest, weights, indices, table, acc);
#else
#define LBS_FULL_BLOCK_float(W) LBS_BLOCK(float, W)
#endif
#define LBS_FULL_BLOCK_double(W) LBS_BLOCK(double, W)

#define LBS_FORWARD(NAME, REAL, TILES)                                                            \
void NAME(int64_t V, int64_t K, int64_t J, int64_t B, int64_t pw, const REAL *rest, const REAL *weights,      \
          const int64_t *indices, const REAL *affine, REAL *out, int threads)                      \
{                                                                                                 \
    int64_t blocks = (V + VB - 1) / VB;                                                           \
    for (int64_t b0 = 0; b0 < B; b0 += pw) {                                                      \
        int64_t nb = B - b0 < pw ? B - b0 : pw;                                                   \
        const REAL *table = affine + (b0 / pw) * J * 12 * pw;                                     \
        _Pragma("omp parallel for schedule(static) num_threads(threads) if(threads > 1)")         \
        for (int64_t blk = 0; blk < blocks; ++blk) {                                              \
            REAL acc[VB][3][PB];                                                                  \
            int64_t v0 = blk * VB, v1 = v0 + VB < V ? v0 + VB : V;                                \
            if (pw == 32 && nb == 32) { LBS_FULL_BLOCK_##REAL(32) }                               \
            else if (pw == 16 && nb == 16) { LBS_FULL_BLOCK_##REAL(16) }                          \
            else { LBS_BLOCK(REAL, nb) }                                                          \
            if (v1 - v0 == VB && TILES(&acc[0][0][0], PB, out + (b0 * V + v0) * 3, 3 * V, 3 * VB, nb)) \
                continue;                                                                         \
            for (int64_t b = 0; b < nb; ++b) {                                                    \
                REAL *o = out + ((b0 + b) * V + v0) * 3;                                          \
                for (int64_t v = 0; v < v1 - v0; ++v) {                                           \
                    o[3 * v] = acc[v][0][b]; o[3 * v + 1] = acc[v][1][b];                         \
                    o[3 * v + 2] = acc[v][2][b];                                                  \
                }                                                                                 \
            }                                                                                     \
        }                                                                                         \
    }                                                                                             \
}

/* LBS for few poses: the transforms themselves, (B, J, 4, 4) pose-major (a matrix's first 12
 * entries are its 3x4 affine part); each vertex blends its 3x4 matrix first, in twelve scalar
 * accumulators (an array here is spilled and reloaded through store forwarding). */
#define LBS_FEW_VERTEX(REAL)                                                                      \
    {                                                                                             \
        REAL m0 = 0, m1 = 0, m2 = 0, m3 = 0, m4 = 0, m5 = 0, m6 = 0, m7 = 0, m8 = 0, m9 = 0;      \
        REAL m10 = 0, m11 = 0;                                                                    \
        for (int64_t k = 0; k < K; ++k) {                                                         \
            REAL w = weights[v * K + k];                                                          \
            const REAL *t = pose + indices[v * K + k] * 16;                                       \
            m0 += w * t[0]; m1 += w * t[1]; m2 += w * t[2]; m3 += w * t[3];                       \
            m4 += w * t[4]; m5 += w * t[5]; m6 += w * t[6]; m7 += w * t[7];                       \
            m8 += w * t[8]; m9 += w * t[9]; m10 += w * t[10]; m11 += w * t[11];                   \
        }                                                                                         \
        REAL x = rest[3 * v], y = rest[3 * v + 1], z = rest[3 * v + 2];                           \
        o[3 * v] = m0 * x + m1 * y + m2 * z + m3;                                                 \
        o[3 * v + 1] = m4 * x + m5 * y + m6 * z + m7;                                             \
        o[3 * v + 2] = m8 * x + m9 * y + m10 * z + m11;                                           \
    }

#define LBS_FORWARD_FEW(NAME, REAL, VERTEX)                                                       \
void NAME(int64_t V, int64_t K, int64_t J, int64_t B, const REAL *rest, const REAL *weights,      \
          const int64_t *indices, const REAL *transforms, REAL *out, int threads)                  \
{                                                                                                 \
    for (int64_t b = 0; b < B; ++b) {                                                             \
        const REAL *pose = transforms + b * J * 16;                                               \
        REAL *o = out + b * V * 3;                                                                \
        _Pragma("omp parallel for schedule(static) num_threads(threads) if(threads > 1)")        \
        for (int64_t v = 0; v < V; ++v) VERTEX                                                    \
    }                                                                                             \
}

#if defined(__AVX512F__)
/* float32 with AVX-512: the 3x4 blend in one register (masked 12-float loads), the three row
 * products summed within 128-bit lanes, compressed in a register and stored as x, y, z with a
 * 3-lane masked store (a compress-store to memory is microcoded: 15% slower per vertex). */
#define LBS_FEW_VERTEX_AVX512                                                                     \
    {                                                                                             \
        __m512 m = _mm512_setzero_ps();                                                           \
        for (int64_t k = 0; k < K; ++k) {                                                         \
            __m512 t = _mm512_maskz_loadu_ps(0x0FFF, pose + indices[v * K + k] * 16);             \
            m = _mm512_fmadd_ps(_mm512_set1_ps(weights[v * K + k]), t, m);                        \
        }                                                                                         \
        __m128 p = _mm_set_ps(1.0f, rest[3 * v + 2], rest[3 * v + 1], rest[3 * v]);              \
        __m512 prod = _mm512_mul_ps(m, _mm512_broadcast_f32x4(p));                                \
        prod = _mm512_add_ps(prod, _mm512_permute_ps(prod, _MM_SHUFFLE(2, 3, 0, 1)));             \
        prod = _mm512_add_ps(prod, _mm512_permute_ps(prod, _MM_SHUFFLE(1, 0, 3, 2)));             \
        _mm_mask_storeu_ps(o + 3 * v, 0x7,                                                        \
                           _mm512_castps512_ps128(_mm512_maskz_compress_ps(0x0111, prod)));       \
    }
LBS_FORWARD_FEW(lbs_forward_few_f32, float, LBS_FEW_VERTEX_AVX512)
#elif defined(__AVX2__) && defined(__FMA__)
/* float32 with AVX2: eight vertices at a time. Each blends its 3x4 matrix in one 8-float and one
 * 4-float register (two fused multiply-adds per influence instead of twelve scalar ones, which
 * were bound by their loads), then the eight matrices are transposed so that the products with
 * the rest positions run across lanes (one SMPL pose on one Zen 3 thread: 80 -> 57 us). */
void lbs_forward_few_f32(int64_t V, int64_t K, int64_t J, int64_t B, const float *rest,
                         const float *weights, const int64_t *indices, const float *transforms,
                         float *out, int threads)
{
    typedef float Vec8 __attribute__((vector_size(32)));
    const int64_t groups = (V + 7) / 8;
    for (int64_t b = 0; b < B; ++b) {
        const float *pose = transforms + b * J * 16;
        float *o = out + b * V * 3;
#pragma omp parallel for schedule(static) num_threads(threads) if (threads > 1)
        for (int64_t group = 0; group < groups; ++group) {
            const int64_t v0 = group * 8, nv = V - v0 < 8 ? V - v0 : 8;
            __m256 m[8];          /* rows 0 and 1 of each vertex's matrix */
            __m128 last[8];       /* row 2 */
            /* each matrix accumulated in registers and stored once (zeroing the arrays first
             * became a memset call and a `rep stos` per group: 0.8x the time without) */
            for (int64_t t = 0; t < 8; ++t) {
                __m256 top = _mm256_setzero_ps();
                __m128 bottom = _mm_setzero_ps();
                const int64_t v = v0 + t;
                for (int64_t k = 0; k < (t < nv ? K : 0); ++k) {
                    const float *row = pose + indices[v * K + k] * 16;
                    const float w = weights[v * K + k];
                    top = _mm256_fmadd_ps(_mm256_set1_ps(w), _mm256_loadu_ps(row), top);
                    bottom = _mm_fmadd_ps(_mm_set1_ps(w), _mm_loadu_ps(row + 8), bottom);
                }
                m[t] = top;
                last[t] = bottom;
            }
            transpose8_f32(m);  /* m[c] lane t: entry c of vertex t's matrix */
            __m256 r[4];        /* entries 8-11: a 4x4 transpose in each 128-bit half */
            for (int c = 0; c < 4; ++c) r[c] = _mm256_set_m128(last[c + 4], last[c]);
            __m256 lo01 = _mm256_unpacklo_ps(r[0], r[1]), lo23 = _mm256_unpacklo_ps(r[2], r[3]);
            __m256 hi01 = _mm256_unpackhi_ps(r[0], r[1]), hi23 = _mm256_unpackhi_ps(r[2], r[3]);
            Vec8 m8 = (Vec8)_mm256_shuffle_ps(lo01, lo23, 0x44);
            Vec8 m9 = (Vec8)_mm256_shuffle_ps(lo01, lo23, 0xEE);
            Vec8 m10 = (Vec8)_mm256_shuffle_ps(hi01, hi23, 0x44);
            Vec8 m11 = (Vec8)_mm256_shuffle_ps(hi01, hi23, 0xEE);
            float xs[8] = {0}, ys[8] = {0}, zs[8] = {0};
            for (int64_t t = 0; t < nv; ++t) {
                xs[t] = rest[3 * (v0 + t)]; ys[t] = rest[3 * (v0 + t) + 1];
                zs[t] = rest[3 * (v0 + t) + 2];
            }
            Vec8 x = (Vec8)_mm256_loadu_ps(xs), y = (Vec8)_mm256_loadu_ps(ys);
            Vec8 z = (Vec8)_mm256_loadu_ps(zs);
            Vec8 px = (Vec8)m[0] * x + (Vec8)m[1] * y + (Vec8)m[2] * z + (Vec8)m[3];
            Vec8 py = (Vec8)m[4] * x + (Vec8)m[5] * y + (Vec8)m[6] * z + (Vec8)m[7];
            Vec8 pz = m8 * x + m9 * y + m10 * z + m11;
            for (int64_t t = 0; t < nv; ++t) {
                float *p = o + 3 * (v0 + t);
                p[0] = px[t]; p[1] = py[t]; p[2] = pz[t];
            }
        }
    }
}
#else
LBS_FORWARD_FEW(lbs_forward_few_f32, float, LBS_FEW_VERTEX(float))
#endif
LBS_FORWARD_FEW(lbs_forward_few_f64, double, LBS_FEW_VERTEX(double))

/* Backward of LBS. grad_out (B, V, 3). Outputs (each may be NULL):
 *   grad_affine (J, 12, B): accumulated per thread in scratch (threads, J, 12, B), then summed;
 *   grad_weights (V, K); grad_rest (V, 3). */
/* One vertex block of the LBS backward for W poses (compile-time where it can be). */
#define LBS_BACKWARD_BLOCK(REAL, W)                                                               \
    for (int64_t v = v0; v < v1; ++v) {                                                           \
        const REAL *g0 = g[v - v0][0], *g1 = g[v - v0][1], *g2 = g[v - v0][2];                    \
        REAL x = rest[3 * v], y = rest[3 * v + 1], z = rest[3 * v + 2];                           \
        REAL rx = 0, ry = 0, rz = 0;                                                              \
        for (int64_t k = 0; k < K; ++k) {                                                         \
            REAL w = weights[v * K + k];                                                          \
            int64_t j = indices[v * K + k];                                                       \
            const REAL *t = table + j * 12 * pw;                                                  \
            if (grad_weights) {                                                                   \
                REAL s = 0;                                                                       \
                _Pragma("omp simd reduction(+:s)")                                                \
                for (int64_t b = 0; b < (W); ++b)                                                 \
                    s += g0[b] * (x * t[b] + y * t[pw + b] + z * t[2 * pw + b] + t[3 * pw + b])   \
                       + g1[b] * (x * t[4 * pw + b] + y * t[5 * pw + b] + z * t[6 * pw + b]       \
                                  + t[7 * pw + b])                                                \
                       + g2[b] * (x * t[8 * pw + b] + y * t[9 * pw + b] + z * t[10 * pw + b]      \
                                  + t[11 * pw + b]);                                              \
                grad_weights[v * K + k] += s;                                                     \
            }                                                                                     \
            if (w == 0) continue;                                                                 \
            if (grad_rest) {                                                                      \
                REAL sx = 0, sy = 0, sz = 0;                                                      \
                _Pragma("omp simd reduction(+:sx,sy,sz)")                                         \
                for (int64_t b = 0; b < (W); ++b) {                                               \
                    sx += t[b] * g0[b] + t[4 * pw + b] * g1[b] + t[8 * pw + b] * g2[b];           \
                    sy += t[pw + b] * g0[b] + t[5 * pw + b] * g1[b] + t[9 * pw + b] * g2[b];      \
                    sz += t[2 * pw + b] * g0[b] + t[6 * pw + b] * g1[b] + t[10 * pw + b] * g2[b]; \
                }                                                                                 \
                rx += w * sx; ry += w * sy; rz += w * sz;                                         \
            }                                                                                     \
            if (mine) {                                                                           \
                REAL *m = mine + ((b0 / pw) * J + j) * 12 * pw;                                   \
                REAL wx = w * x, wy = w * y, wz = w * z;                                          \
                _Pragma("omp simd")                                                               \
                for (int64_t b = 0; b < (W); ++b) {                                               \
                    m[b] += wx * g0[b]; m[pw + b] += wy * g0[b];                                  \
                    m[2 * pw + b] += wz * g0[b]; m[3 * pw + b] += w * g0[b];                      \
                    m[4 * pw + b] += wx * g1[b]; m[5 * pw + b] += wy * g1[b];                     \
                    m[6 * pw + b] += wz * g1[b]; m[7 * pw + b] += w * g1[b];                      \
                    m[8 * pw + b] += wx * g2[b]; m[9 * pw + b] += wy * g2[b];                     \
                    m[10 * pw + b] += wz * g2[b]; m[11 * pw + b] += w * g2[b];                    \
                }                                                                                 \
            }                                                                                     \
        }                                                                                         \
        if (grad_rest) { grad_rest[3 * v] += rx; grad_rest[3 * v + 1] += ry;                      \
                         grad_rest[3 * v + 2] += rz; }                                            \
    }

/* out (size) = the sum of the threads' scratch copies (threads, size). */
#define SUM_THREAD_SCRATCH(out, scratch, size, threads)                                           \
    do {                                                                                          \
        memcpy(out, scratch, sizeof(*(out)) * (size));                                            \
        for (int th = 1; th < (threads); ++th)                                                    \
            for (int64_t i = 0; i < (size); ++i) (out)[i] += (scratch)[th * (size) + i];          \
    } while (0)

/* The start of a backward's vertex block [v0, v1) at pose block b0 (nb poses): zero the block's
 * per-vertex gradients at the first pose block and read grad_out (B, V, 3) into g[VB][3][PB]
 * (poses innermost), through register transposes where TILES can. */
#define BACKWARD_BLOCK_START(REAL, TILES)                                                         \
    if (b0 == 0) for (int64_t v = v0; v < v1; ++v) {                                              \
        if (grad_weights) for (int64_t k = 0; k < K; ++k) grad_weights[v * K + k] = 0;            \
        if (grad_rest) { grad_rest[3 * v] = 0; grad_rest[3 * v + 1] = 0; grad_rest[3 * v + 2] = 0; }\
    }                                                                                             \
    const REAL *gin = grad_out + (b0 * V + v0) * 3;                                               \
    /* the next block's rows, one per pose: too many streams for the hardware prefetcher */     \
    if (v1 + VB <= V)                                                                             \
        for (int64_t b = 0; b < nb; ++b)                                                          \
            for (int64_t e = 0; e < 3 * VB; e += 64 / (int64_t)sizeof(REAL))                      \
                __builtin_prefetch(gin + b * V * 3 + 3 * VB + e);                                 \
    if (!(v1 - v0 == VB && TILES(gin, 3 * V, &g[0][0][0], PB, nb, 3 * VB)))                       \
        for (int64_t b = 0; b < nb; ++b) {                                                        \
            const REAL *go = gin + b * V * 3;                                                     \
            for (int64_t v = 0; v < v1 - v0; ++v) {                                               \
                g[v][0][b] = go[3 * v]; g[v][1][b] = go[3 * v + 1]; g[v][2][b] = go[3 * v + 2];   \
            }                                                                                     \
        }

#if defined(__AVX2__) && defined(__FMA__) && !defined(__AVX512F__)
/* LBS_BACKWARD_BLOCK for float32 and W = 16 or 32 poses with AVX2 intrinsics, 8 poses per
 * register: each influence's weight gradient summed in one register (reduced once), the
 * transform gradient added in place, no accumulator arrays (GCC's form: 2.6-3.5x the
 * forward's time at SMPL x 128 on Zen 3). The sums over the poses differ from it by round-off. */
#define LBS_BACKWARD_AVX2(W)                                                                      \
static inline void lbs_backward_avx2_##W(int64_t v0, int64_t v1, int64_t K, int64_t pw,         \
                                         const float *rest, const float *weights,               \
                                         const int64_t *indices, const float *table,            \
                                         float g[VB][3][PB], float *grad_weights,               \
                                         float *grad_rest, float *mine)                         \
{                                                                                                 \
    enum { Q = (W) / 8 };                                                                         \
    for (int64_t v = v0; v < v1; ++v) {                                                           \
        const float x = rest[3 * v], y = rest[3 * v + 1], z = rest[3 * v + 2];                    \
        const __m256 vx = _mm256_set1_ps(x), vy = _mm256_set1_ps(y), vz = _mm256_set1_ps(z);      \
        float rx = 0, ry = 0, rz = 0;                                                             \
        for (int64_t k = 0; k < K; ++k) {                                                         \
            const float w = weights[v * K + k];                                                   \
            const float *t = table + indices[v * K + k] * 12 * pw;                                \
            if (grad_weights) {                                                                   \
                __m256 sum = _mm256_setzero_ps();                                                 \
                for (int q = 0; q < Q; ++q)                                                       \
                    for (int c = 0; c < 3; ++c) {                                                 \
                        const float *r = t + 4 * c * pw + 8 * q;                                  \
                        __m256 row = _mm256_fmadd_ps(vx, _mm256_loadu_ps(r),                      \
                                                     _mm256_loadu_ps(r + 3 * pw));                \
                        row = _mm256_fmadd_ps(vy, _mm256_loadu_ps(r + pw), row);                  \
                        row = _mm256_fmadd_ps(vz, _mm256_loadu_ps(r + 2 * pw), row);              \
                        sum = _mm256_fmadd_ps(_mm256_loadu_ps(&g[v - v0][c][8 * q]), row, sum);   \
                    }                                                                             \
                grad_weights[v * K + k] += hsum8_avx2(sum);                                       \
            }                                                                                     \
            if (w == 0) continue;                                                                 \
            if (grad_rest) {                                                                      \
                __m256 sx = _mm256_setzero_ps(), sy = sx, sz = sx;                                \
                for (int q = 0; q < Q; ++q)                                                       \
                    for (int c = 0; c < 3; ++c) {                                                 \
                        const float *r = t + 4 * c * pw + 8 * q;                                  \
                        const __m256 gc = _mm256_loadu_ps(&g[v - v0][c][8 * q]);                  \
                        sx = _mm256_fmadd_ps(_mm256_loadu_ps(r), gc, sx);                         \
                        sy = _mm256_fmadd_ps(_mm256_loadu_ps(r + pw), gc, sy);                    \
                        sz = _mm256_fmadd_ps(_mm256_loadu_ps(r + 2 * pw), gc, sz);                \
                    }                                                                             \
                rx += w * hsum8_avx2(sx); ry += w * hsum8_avx2(sy); rz += w * hsum8_avx2(sz);   \
            }                                                                                     \
            if (!mine) continue;                                                                  \
            float *m = mine + indices[v * K + k] * 12 * pw;                                       \
            const __m256 coef[4] = {_mm256_set1_ps(w * x), _mm256_set1_ps(w * y),                 \
                                    _mm256_set1_ps(w * z), _mm256_set1_ps(w)};                    \
            for (int q = 0; q < Q; ++q)                                                           \
                for (int c = 0; c < 3; ++c) {                                                     \
                    const __m256 gc = _mm256_loadu_ps(&g[v - v0][c][8 * q]);                      \
                    for (int i = 0; i < 4; ++i) {                                                 \
                        float *o = m + (4 * c + i) * pw + 8 * q;                                  \
                        _mm256_storeu_ps(o, _mm256_fmadd_ps(coef[i], gc, _mm256_loadu_ps(o)));    \
                    }                                                                             \
                }                                                                                 \
        }                                                                                         \
        if (grad_rest) { grad_rest[3 * v] += rx; grad_rest[3 * v + 1] += ry;                      \
                         grad_rest[3 * v + 2] += rz; }                                            \
    }                                                                                             \
}
LBS_BACKWARD_AVX2(16)
LBS_BACKWARD_AVX2(32)
#define LBS_BACKWARD_FULL_float(W)                                                                \
    lbs_backward_avx2_##W(v0, v1, K, pw, rest, weights, indices, table, g, grad_weights,         \
                          grad_rest, mine ? mine + (b0 / pw) * J * 12 * pw : NULL);
#else
#define LBS_BACKWARD_FULL_float(W) LBS_BACKWARD_BLOCK(float, W)
#endif
#define LBS_BACKWARD_FULL_double(W) LBS_BACKWARD_BLOCK(double, W)

#define LBS_BACKWARD(NAME, REAL, TILES)                                                            \
void NAME(int64_t V, int64_t K, int64_t J, int64_t B, int64_t pw, const REAL *rest, const REAL *weights,      \
          const int64_t *indices, const REAL *affine, const REAL *grad_out, REAL *grad_affine,     \
          REAL *grad_weights, REAL *grad_rest, REAL *scratch, int threads)                         \
{                                                                                                 \
    int64_t blocks = (V + VB - 1) / VB, size = ((B + pw - 1) / pw) * J * 12 * pw;                 \
    if (grad_affine) memset(scratch, 0, sizeof(REAL) * size * threads);                           \
    _Pragma("omp parallel num_threads(threads) if(threads > 1)")                                  \
    {                                                                                             \
        REAL *mine = grad_affine ? scratch + size * omp_get_thread_num() : NULL;                  \
        REAL g[VB][3][PB];                                                                        \
        for (int64_t b0 = 0; b0 < B; b0 += pw) {                                                  \
            int64_t nb = B - b0 < pw ? B - b0 : pw;                                               \
            const REAL *table = affine + (b0 / pw) * J * 12 * pw;                                 \
            _Pragma("omp for schedule(static) nowait")                                            \
            for (int64_t blk = 0; blk < blocks; ++blk) {                                          \
                int64_t v0 = blk * VB, v1 = v0 + VB < V ? v0 + VB : V;                            \
                BACKWARD_BLOCK_START(REAL, TILES)                                                 \
                if (pw == 32 && nb == 32) { LBS_BACKWARD_FULL_##REAL(32) }                        \
                else if (pw == 16 && nb == 16) { LBS_BACKWARD_FULL_##REAL(16) }                   \
                else { LBS_BACKWARD_BLOCK(REAL, nb) }                                             \
            }                                                                                     \
        }                                                                                         \
    }                                                                                             \
    if (grad_affine) {                                                                            \
        SUM_THREAD_SCRATCH(grad_affine, scratch, size, threads);                                  \
    }                                                                                             \
}

/* Backward of the few-pose LBS: affine (B, J, 12) pose-major, grad_out (B, V, 3); outputs as
 * lbs_backward (grad_affine (B, J, 12) here), per-thread scratch (threads, B, J, 12). */
#define LBS_BACKWARD_FEW(NAME, REAL)                                                              \
void NAME(int64_t V, int64_t K, int64_t J, int64_t B, const REAL *rest, const REAL *weights,      \
          const int64_t *indices, const REAL *affine, const REAL *grad_out, REAL *grad_affine,     \
          REAL *grad_weights, REAL *grad_rest, REAL *scratch, int threads)                         \
{                                                                                                 \
    int64_t size = B * J * 12;                                                                    \
    if (grad_affine) memset(scratch, 0, sizeof(REAL) * size * threads);                           \
    _Pragma("omp parallel num_threads(threads) if(threads > 1)")                                  \
    {                                                                                             \
        REAL *mine = grad_affine ? scratch + size * omp_get_thread_num() : NULL;                  \
        _Pragma("omp for schedule(static)")                                                       \
        for (int64_t v = 0; v < V; ++v) {                                                         \
            REAL x = rest[3 * v], y = rest[3 * v + 1], z = rest[3 * v + 2];                       \
            REAL rx = 0, ry = 0, rz = 0;                                                          \
            for (int64_t k = 0; k < K; ++k) {                                                     \
                REAL w = weights[v * K + k], s = 0;                                               \
                int64_t j = indices[v * K + k];                                                   \
                for (int64_t b = 0; b < B; ++b) {                                                 \
                    const REAL *t = affine + (b * J + j) * 12, *g = grad_out + (b * V + v) * 3;   \
                    REAL g0 = g[0], g1 = g[1], g2 = g[2];                                         \
                    s += g0 * (t[0] * x + t[1] * y + t[2] * z + t[3])                             \
                       + g1 * (t[4] * x + t[5] * y + t[6] * z + t[7])                             \
                       + g2 * (t[8] * x + t[9] * y + t[10] * z + t[11]);                          \
                    rx += w * (t[0] * g0 + t[4] * g1 + t[8] * g2);                                \
                    ry += w * (t[1] * g0 + t[5] * g1 + t[9] * g2);                                \
                    rz += w * (t[2] * g0 + t[6] * g1 + t[10] * g2);                               \
                    if (mine) {                                                                   \
                        REAL *m = mine + (b * J + j) * 12;                                        \
                        REAL wg[3] = {w * g0, w * g1, w * g2};                                    \
                        for (int r = 0; r < 3; ++r) {                                             \
                            m[4 * r] += wg[r] * x; m[4 * r + 1] += wg[r] * y;                     \
                            m[4 * r + 2] += wg[r] * z; m[4 * r + 3] += wg[r];                     \
                        }                                                                         \
                    }                                                                             \
                }                                                                                 \
                if (grad_weights) grad_weights[v * K + k] = s;                                    \
            }                                                                                     \
            if (grad_rest) { grad_rest[3 * v] = rx; grad_rest[3 * v + 1] = ry;                    \
                             grad_rest[3 * v + 2] = rz; }                                         \
        }                                                                                         \
    }                                                                                             \
    if (grad_affine) {                                                                            \
        SUM_THREAD_SCRATCH(grad_affine, scratch, size, threads);                                  \
    }                                                                                             \
}

/* DQS forward with the per-vertex rigid rule (torchskin.functional.dqs, nonrigid="blender").
 *   real (J, 4, B): each bone's rotation quaternion (w, x, y, z);
 *   dual (J, 16, B): the 4x4 G_j with dual part G_j [v; 1] (row-major 4x4), pose-minor;
 *   pivots (V,) int64: pivot joint of each vertex (pivot modes 0), ignored with running = 1.
 * Signs: +1 where the influence's quaternion has a non-negative dot with the pivot's (mode 0), or
 * with the running blend of the influences before it (running = 1). Then the closed form
 * p + (2/|b0|^2)(d0 x (d0 x p + a0 p + de) + a0 de - ae d0). */
/* One vertex block of DQS for W poses (a compile-time constant where it can be, as LBS_BLOCK). */
#define DQS_BLOCK(REAL, RIGID, W)                                                                 \
    for (int64_t v = v0; v < v1; ++v) {                                                           \
        REAL q[8][PB];                                                                            \
        for (int c = 0; c < 8; ++c) for (int64_t b = 0; b < (W); ++b) q[c][b] = 0;                \
        REAL x = rest[3 * v], y = rest[3 * v + 1], z = rest[3 * v + 2];                           \
        const REAL *p = running ? NULL : rtable + pivots[v] * 4 * pw;                             \
        for (int64_t k = 0; k < K; ++k) {                                                         \
            REAL w = weights[v * K + k];                                                          \
            if (w == 0) continue;                                                                 \
            int64_t j = indices[v * K + k];                                                       \
            const REAL *r = rtable + j * 4 * pw, *g = dtable + j * (RIGID ? 4 : 16) * pw;         \
            _Pragma("omp simd")                                                                   \
            for (int64_t b = 0; b < (W); ++b) {                                                   \
                REAL d = running                                                                  \
                    ? q[0][b] * r[b] + q[1][b] * r[pw + b] + q[2][b] * r[2 * pw + b]                \
                      + q[3][b] * r[3 * pw + b]                                                    \
                    : p[b] * r[b] + p[pw + b] * r[pw + b] + p[2 * pw + b] * r[2 * pw + b]         \
                      + p[3 * pw + b] * r[3 * pw + b];                                            \
                REAL s = d < 0 ? -w : w;                                                          \
                q[0][b] += s * r[b]; q[1][b] += s * r[pw + b];                                     \
                q[2][b] += s * r[2 * pw + b]; q[3][b] += s * r[3 * pw + b];                         \
                if (RIGID) {                                                                      \
                    q[4][b] += s * g[b]; q[5][b] += s * g[pw + b];                                \
                    q[6][b] += s * g[2 * pw + b]; q[7][b] += s * g[3 * pw + b];                   \
                } else {                                                                          \
                    q[4][b] += s * (g[b] * x + g[pw + b] * y + g[2 * pw + b] * z + g[3 * pw + b]);  \
                    q[5][b] += s * (g[4 * pw + b] * x + g[5 * pw + b] * y + g[6 * pw + b] * z      \
                                    + g[7 * pw + b]);                                             \
                    q[6][b] += s * (g[8 * pw + b] * x + g[9 * pw + b] * y + g[10 * pw + b] * z     \
                                    + g[11 * pw + b]);                                            \
                    q[7][b] += s * (g[12 * pw + b] * x + g[13 * pw + b] * y                        \
                                    + g[14 * pw + b] * z + g[15 * pw + b]);                        \
                }                                                                                 \
            }                                                                                     \
        }                                                                                         \
        REAL *o0 = acc[v - v0][0], *o1 = acc[v - v0][1], *o2 = acc[v - v0][2];                    \
        _Pragma("omp simd")                                                                       \
        for (int64_t b = 0; b < (W); ++b) {                                                       \
            REAL a0 = q[0][b], dx = q[1][b], dy = q[2][b], dz = q[3][b];                          \
            REAL ae = q[4][b], ex = q[5][b], ey = q[6][b], ez = q[7][b];                          \
            REAL n2 = a0 * a0 + dx * dx + dy * dy + dz * dz;                                      \
            REAL scale = 2 / (n2 > eps ? n2 : eps);                                               \
            REAL ux = dy * z - dz * y + a0 * x + ex;                                              \
            REAL uy = dz * x - dx * z + a0 * y + ey;                                              \
            REAL uz = dx * y - dy * x + a0 * z + ez;                                              \
            o0[b] = x + scale * (dy * uz - dz * uy + a0 * ex - ae * dx);                          \
            o1[b] = y + scale * (dz * ux - dx * uz + a0 * ey - ae * dy);                          \
            o2[b] = z + scale * (dx * uy - dy * ux + a0 * ez - ae * dz);                          \
        }                                                                                         \
    }

#if defined(__AVX2__) && defined(__FMA__) && !defined(__AVX512F__)
/* DQS_BLOCK for float32, rigid bones and full blocks of 16 poses with AVX2 intrinsics: each
 * vertex's poses in two halves of 8, whose eight accumulators stay in registers across the
 * influences (GCC's form kept them in memory and zeroed them with rep stos: the lesson of
 * lbs_block_avx2). The formulas, and their order, are DQS_BLOCK's. */
static inline void dqs_block_rigid_avx2(int64_t v0, int64_t v1, int64_t K, int64_t pw,
                                        const float *rest, const float *weights,
                                        const int64_t *indices, const int64_t *pivots,
                                        int running, const float *rtable, const float *dtable,
                                        float eps, float acc[VB][3][PB])
{
    typedef float Vec8 __attribute__((vector_size(32)));
    const __m256 zero = _mm256_setzero_ps();
    const Vec8 floor_ = (Vec8)_mm256_set1_ps(eps);
    for (int64_t v = v0; v < v1; ++v) {
        const float *pivot = running ? NULL : rtable + pivots[v] * 4 * pw;
        const Vec8 x = (Vec8)_mm256_set1_ps(rest[3 * v]), y = (Vec8)_mm256_set1_ps(rest[3 * v + 1]);
        const Vec8 z = (Vec8)_mm256_set1_ps(rest[3 * v + 2]);
        for (int64_t h = 0; h < 16; h += 8) {
            __m256 q0 = zero, q1 = zero, q2 = zero, q3 = zero, q4 = zero, q5 = zero, q6 = zero;
            __m256 q7 = zero;
            for (int64_t k = 0; k < K; ++k) {
                const float w = weights[v * K + k];
                if (w == 0) continue;
                const int64_t j = indices[v * K + k];
                const float *r = rtable + j * 4 * pw + h, *g = dtable + j * 4 * pw + h;
                const __m256 r0 = _mm256_loadu_ps(r), r1 = _mm256_loadu_ps(r + pw);
                const __m256 r2 = _mm256_loadu_ps(r + 2 * pw), r3 = _mm256_loadu_ps(r + 3 * pw);
                const __m256 s = _mm256_xor_ps(
                    _mm256_set1_ps(w), dqs_flip_avx2(running, pivot + h, pw, q0, q1, q2, q3, r0,
                                                     r1, r2, r3));
                q0 = _mm256_fmadd_ps(s, r0, q0); q1 = _mm256_fmadd_ps(s, r1, q1);
                q2 = _mm256_fmadd_ps(s, r2, q2); q3 = _mm256_fmadd_ps(s, r3, q3);
                q4 = _mm256_fmadd_ps(s, _mm256_loadu_ps(g), q4);
                q5 = _mm256_fmadd_ps(s, _mm256_loadu_ps(g + pw), q5);
                q6 = _mm256_fmadd_ps(s, _mm256_loadu_ps(g + 2 * pw), q6);
                q7 = _mm256_fmadd_ps(s, _mm256_loadu_ps(g + 3 * pw), q7);
            }
            const DqsTerms8 t = dqs_terms_avx2(q0, q1, q2, q3, q4, q5, q6, q7, x, y, z, floor_);
            _mm256_storeu_ps(&acc[v - v0][0][h], (__m256)(x + t.scale * t.ox));
            _mm256_storeu_ps(&acc[v - v0][1][h], (__m256)(y + t.scale * t.oy));
            _mm256_storeu_ps(&acc[v - v0][2][h], (__m256)(z + t.scale * t.oz));
        }
    }
}
#define DQS_FULL_BLOCK_float_1                                                                    \
    dqs_block_rigid_avx2(v0, v1, K, pw, rest, weights, indices, pivots, running, rtable, dtable, \
                         eps, acc);
#else
#define DQS_FULL_BLOCK_float_1 DQS_BLOCK(float, 1, 16)
#endif
#define DQS_FULL_BLOCK_float_0 DQS_BLOCK(float, 0, 16)
#define DQS_FULL_BLOCK_double_1 DQS_BLOCK(double, 1, 16)
#define DQS_FULL_BLOCK_double_0 DQS_BLOCK(double, 0, 16)
#define DQS_FULL_BLOCK(REAL, RIGID) DQS_FULL_BLOCK_##REAL##_##RIGID

#define DQS_FORWARD(NAME, REAL, RIGID, TILES)                                                     \
void NAME(int64_t V, int64_t K, int64_t J, int64_t B, int64_t pw, const REAL *rest, const REAL *weights,      \
          const int64_t *indices, const int64_t *pivots, int running, const REAL *real,            \
          const REAL *dual, REAL eps, REAL *out, int threads)                                      \
{                                                                                                 \
    int64_t blocks = (V + VB - 1) / VB;                                                           \
    for (int64_t b0 = 0; b0 < B; b0 += pw) {                                                      \
        int64_t nb = B - b0 < pw ? B - b0 : pw;                                                   \
        const REAL *rtable = real + (b0 / pw) * J * 4 * pw;                                       \
        const REAL *dtable = dual + (b0 / pw) * J * (RIGID ? 4 : 16) * pw;                        \
        _Pragma("omp parallel for schedule(static) num_threads(threads) if(threads > 1)")         \
        for (int64_t blk = 0; blk < blocks; ++blk) {                                              \
            REAL acc[VB][3][PB];                                                                  \
            int64_t v0 = blk * VB, v1 = v0 + VB < V ? v0 + VB : V;                                \
            if (pw == 32 && nb == 32) { DQS_BLOCK(REAL, RIGID, 32) }                              \
            else if (pw == 16 && nb == 16) { DQS_FULL_BLOCK(REAL, RIGID) }                        \
            else { DQS_BLOCK(REAL, RIGID, nb) }                                                   \
            if (v1 - v0 == VB && TILES(&acc[0][0][0], PB, out + (b0 * V + v0) * 3, 3 * V, 3 * VB, nb)) \
                continue;                                                                         \
            for (int64_t b = 0; b < nb; ++b) {                                                    \
                REAL *o = out + ((b0 + b) * V + v0) * 3;                                          \
                for (int64_t v = 0; v < v1 - v0; ++v) {                                           \
                    o[3 * v] = acc[v][0][b]; o[3 * v + 1] = acc[v][1][b];                         \
                    o[3 * v + 2] = acc[v][2][b];                                                  \
                }                                                                                 \
            }                                                                                     \
        }                                                                                         \
    }                                                                                             \
}

/* DQS for few poses: real (B, J, 4) and dual (B, J, 16) pose-major; one vertex at a time. */
#define DQS_FORWARD_FEW(NAME, REAL, RIGID)                                                        \
void NAME(int64_t V, int64_t K, int64_t J, int64_t B, const REAL *rest, const REAL *weights,      \
          const int64_t *indices, const int64_t *pivots, int running, const REAL *real,            \
          const REAL *dual, REAL eps, REAL *out, int threads)                                      \
{                                                                                                 \
    for (int64_t b = 0; b < B; ++b) {                                                             \
        const REAL *rb = real + b * J * 4, *gb = dual + b * J * (RIGID ? 4 : 16);                 \
        REAL *ob = out + b * V * 3;                                                               \
        _Pragma("omp parallel for schedule(static) num_threads(threads) if(threads > 1)")        \
        for (int64_t v = 0; v < V; ++v) {                                                         \
            REAL x = rest[3 * v], y = rest[3 * v + 1], z = rest[3 * v + 2];                       \
            /* scalar accumulators: an array aliased by the running pivot stays in memory */      \
            REAL a0 = 0, dx = 0, dy = 0, dz = 0, ae = 0, ex = 0, ey = 0, ez = 0;                  \
            const REAL *p = running ? NULL : rb + pivots[v] * 4;                                  \
            for (int64_t k = 0; k < K; ++k) {                                                     \
                REAL w = weights[v * K + k];                                                      \
                if (w == 0) continue;                                                             \
                int64_t j = indices[v * K + k];                                                   \
                const REAL *r = rb + j * 4, *g = gb + j * (RIGID ? 4 : 16);                       \
                REAL d = running ? a0 * r[0] + dx * r[1] + dy * r[2] + dz * r[3]                  \
                                 : p[0] * r[0] + p[1] * r[1] + p[2] * r[2] + p[3] * r[3];         \
                REAL s = d < 0 ? -w : w;                                                          \
                a0 += s * r[0]; dx += s * r[1]; dy += s * r[2]; dz += s * r[3];                   \
                if (RIGID) { /* G_j is its translation column: the dual quaternion itself */     \
                    ae += s * g[0]; ex += s * g[1]; ey += s * g[2]; ez += s * g[3];               \
                } else {                                                                          \
                    ae += s * (g[0] * x + g[1] * y + g[2] * z + g[3]);                            \
                    ex += s * (g[4] * x + g[5] * y + g[6] * z + g[7]);                            \
                    ey += s * (g[8] * x + g[9] * y + g[10] * z + g[11]);                          \
                    ez += s * (g[12] * x + g[13] * y + g[14] * z + g[15]);                        \
                }                                                                                 \
            }                                                                                     \
            REAL n2 = a0 * a0 + dx * dx + dy * dy + dz * dz;                                      \
            REAL scale = 2 / (n2 > eps ? n2 : eps);                                               \
            REAL ux = dy * z - dz * y + a0 * x + ex;                                              \
            REAL uy = dz * x - dx * z + a0 * y + ey;                                              \
            REAL uz = dx * y - dy * x + a0 * z + ez;                                              \
            ob[3 * v] = x + scale * (dy * uz - dz * uy + a0 * ex - ae * dx);                      \
            ob[3 * v + 1] = y + scale * (dz * ux - dx * uz + a0 * ey - ae * dy);                  \
            ob[3 * v + 2] = z + scale * (dx * uy - dy * ux + a0 * ez - ae * dz);                  \
        }                                                                                         \
    }                                                                                             \
}

LBS_FORWARD(lbs_forward_f32, float, transpose_tiles_f32)
LBS_FORWARD(lbs_forward_f64, double, transpose_tiles_f64)
LBS_BACKWARD(lbs_backward_f32, float, transpose_tiles_f32)
LBS_BACKWARD(lbs_backward_f64, double, transpose_tiles_f64)
LBS_BACKWARD_FEW(lbs_backward_few_f32, float)
LBS_BACKWARD_FEW(lbs_backward_few_f64, double)
DQS_FORWARD(dqs_forward_f32, float, 0, transpose_tiles_f32)
DQS_FORWARD(dqs_forward_f64, double, 0, transpose_tiles_f64)
DQS_FORWARD(dqs_forward_rigid_f32, float, 1, transpose_tiles_f32)
DQS_FORWARD(dqs_forward_rigid_f64, double, 1, transpose_tiles_f64)
DQS_FORWARD_FEW(dqs_forward_few_f32, float, 0)
DQS_FORWARD_FEW(dqs_forward_few_f64, double, 0)
DQS_FORWARD_FEW(dqs_forward_few_rigid_scalar_f32, float, 1)
#if defined(__AVX2__) && defined(__FMA__)
/* float32, rigid bones, few poses: each joint's real part and dual quaternion interleaved in one
 * 8-float row, so an influence is one 256-bit load and one fused multiply-add (the scalar form
 * is bound by its eight loads); eight vertices' blends are then transposed so that the
 * normalisation and the rotation run across lanes (the scalar tail had been half the time). */
void dqs_forward_few_rigid_f32(int64_t V, int64_t K, int64_t J, int64_t B, const float *rest,
                               const float *weights, const int64_t *indices,
                               const int64_t *pivots, int running, const float *real,
                               const float *dual, float eps, float *out, int threads)
{
    /* rows of 8 floats per joint, then (fixed pivots) the J x J signs of p_pivot . r_j: the
     * antipodality test depends only on the pair, so it is made once per pose, not per vertex */
    float *table = (float *)malloc(sizeof(float) * (size_t)(8 * J + J * J + 8));
    if (!table) { /* no memory for the table: the scalar form needs none */
        dqs_forward_few_rigid_scalar_f32(V, K, J, B, rest, weights, indices, pivots, running,
                                         real, dual, eps, out, threads);
        return;
    }
    for (int64_t b = 0; b < B; ++b) {
        for (int64_t j = 0; j < J; ++j)
            for (int c = 0; c < 4; ++c) {
                table[8 * j + c] = real[(b * J + j) * 4 + c];
                table[8 * j + 4 + c] = dual[(b * J + j) * 4 + c];
            }
        float *signs = table + 8 * J;
        if (!running)
            for (int64_t i = 0; i < J; ++i)
                for (int64_t j = 0; j < J; ++j) {
                    const float *pi = table + 8 * i, *rj = table + 8 * j;
                    float d = pi[0] * rj[0] + pi[1] * rj[1] + pi[2] * rj[2] + pi[3] * rj[3];
                    signs[i * J + j] = d < 0 ? -1.0f : 1.0f;
                }
        float *ob = out + b * V * 3;
        const int64_t groups = (V + 7) / 8;
#pragma omp parallel for schedule(static) num_threads(threads) if (threads > 1)
        for (int64_t group = 0; group < groups; ++group) {
            const int64_t v0 = group * 8, nv = V - v0 < 8 ? V - v0 : 8;
            __m256 q[8];
            for (int64_t t = 0; t < 8; ++t) {
                q[t] = _mm256_setzero_ps();
                if (t >= nv) continue;
                const int64_t v = v0 + t;
                if (running) {
                    for (int64_t k = 0; k < K; ++k) {
                        float w = weights[v * K + k];
                        if (w == 0) continue;
                        __m256 rg = _mm256_loadu_ps(table + 8 * indices[v * K + k]);
                        __m128 d = _mm_mul_ps(_mm256_castps256_ps128(q[t]),
                                              _mm256_castps256_ps128(rg));
                        d = _mm_add_ps(d, _mm_movehl_ps(d, d));
                        d = _mm_add_ss(d, _mm_movehdup_ps(d));
                        float sw = _mm_cvtss_f32(d) < 0 ? -w : w;
                        q[t] = _mm256_fmadd_ps(_mm256_set1_ps(sw), rg, q[t]);
                    }
                } else {
                    const float *row = signs + pivots[v] * J;
                    for (int64_t k = 0; k < K; ++k) {
                        int64_t j = indices[v * K + k];
                        __m256 rg = _mm256_loadu_ps(table + 8 * j);
                        q[t] = _mm256_fmadd_ps(_mm256_set1_ps(weights[v * K + k] * row[j]), rg,
                                               q[t]);
                    }
                }
            }
            /* eight vertices' blends as components across lanes: the tail runs vectorised */
            transpose8_f32(q);
            float xs[8] = {0}, ys[8] = {0}, zs[8] = {0};
            for (int64_t t = 0; t < nv; ++t) {
                xs[t] = rest[3 * (v0 + t)]; ys[t] = rest[3 * (v0 + t) + 1];
                zs[t] = rest[3 * (v0 + t) + 2];
            }
            Vec8f x = (Vec8f)_mm256_loadu_ps(xs), y = (Vec8f)_mm256_loadu_ps(ys);
            Vec8f z = (Vec8f)_mm256_loadu_ps(zs);
            Vec8f a0 = (Vec8f)q[0], dx = (Vec8f)q[1], dy = (Vec8f)q[2], dz = (Vec8f)q[3];
            Vec8f ae = (Vec8f)q[4], ex = (Vec8f)q[5], ey = (Vec8f)q[6], ez = (Vec8f)q[7];
            Vec8f n2 = a0 * a0 + dx * dx + dy * dy + dz * dz;
            /* max(n2, eps): eps where n2 is NaN, as the scalar form's n2 > eps ? n2 : eps */
            Vec8f scale = 2 / (Vec8f)_mm256_max_ps((__m256)n2, _mm256_set1_ps(eps));
            Vec8f ux = dy * z - dz * y + a0 * x + ex;
            Vec8f uy = dz * x - dx * z + a0 * y + ey;
            Vec8f uz = dx * y - dy * x + a0 * z + ez;
            Vec8f px = x + scale * (dy * uz - dz * uy + a0 * ex - ae * dx);
            Vec8f py = y + scale * (dz * ux - dx * uz + a0 * ey - ae * dy);
            Vec8f pz = z + scale * (dx * uy - dy * ux + a0 * ez - ae * dz);
            for (int64_t t = 0; t < nv; ++t) {
                float *o = ob + 3 * (v0 + t);
                o[0] = px[t]; o[1] = py[t]; o[2] = pz[t];
            }
        }
    }
    free(table);
}
#else
DQS_FORWARD_FEW(dqs_forward_few_rigid_f32, float, 1)
#endif
DQS_FORWARD_FEW(dqs_forward_few_rigid_f64, double, 1)

/* Per-bone terms of the blender rule (torchskin.functional.dqs._bone_terms without bind frames):
 * R the polar rotation of the 3x3 block A (scaled Newton, as rotation.polar_decomposition; a
 * reflection is negated), q its quaternion, G = (1/2) P(q) [A - R | t]. Computed in double.
 * transforms (B, J, 4, 4); real (J, 4, B); dual (J, 16, B). */
static double bone_terms_one(const double *m, double q[4], double g[16], double tolerance)
{
    double a[9] = {m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]};
    double det = a[0] * (a[4] * a[8] - a[5] * a[7]) - a[1] * (a[3] * a[8] - a[5] * a[6])
               + a[2] * (a[3] * a[7] - a[4] * a[6]);
    double sign = det < 0 ? -1.0 : 1.0, x[9], size = 0;
    for (int i = 0; i < 9; ++i) { x[i] = sign * a[i]; size += a[i] * a[i]; }
    size = sqrt(size);
    if (fabs(det) <= 2.220446049250313e-16 * size * size * size) {
        double d = 1e-3 * size + 1e-30;
        x[0] += d; x[4] += d; x[8] += d;
    }
    /* A rotation to the input's round-off (|A^T A - I| <= tolerance, the common rigid bone) is
     * its own polar factor to that round-off: the Newton loop is skipped */
    double gram_error = 0;
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
            double e = a[i] * a[j] + a[3 + i] * a[3 + j] + a[6 + i] * a[6 + j] - (i == j);
            gram_error = fabs(e) > gram_error ? fabs(e) : gram_error;
        }
    for (int it = 0; it < 12 && !(gram_error <= tolerance); ++it) {
        double c[9];  /* cofactor matrix: inv(x)^T = c / det(x) */
        c[0] = x[4] * x[8] - x[5] * x[7]; c[1] = x[5] * x[6] - x[3] * x[8];
        c[2] = x[3] * x[7] - x[4] * x[6]; c[3] = x[2] * x[7] - x[1] * x[8];
        c[4] = x[0] * x[8] - x[2] * x[6]; c[5] = x[1] * x[6] - x[0] * x[7];
        c[6] = x[1] * x[5] - x[2] * x[4]; c[7] = x[2] * x[3] - x[0] * x[5];
        c[8] = x[0] * x[4] - x[1] * x[3];
        double dx = 1 / (x[0] * c[0] + x[1] * c[1] + x[2] * c[2]), nx = 0, ni = 0, change = 0;
        for (int i = 0; i < 9; ++i) { c[i] *= dx; nx += x[i] * x[i]; ni += c[i] * c[i]; }
        double gamma = sqrt(sqrt(ni / nx));
        for (int i = 0; i < 9; ++i) {
            double next = 0.5 * (gamma * x[i] + c[i] / gamma);
            change += (next - x[i]) * (next - x[i]);
            x[i] = next;
        }
        /* quadratic convergence: after a step of |dX| < 1e-8 the error is about 1e-16, double
         * precision, so the confirming step the 1e-30 test took is skipped */
        if (change < 1e-16) break;
    }
    double tr = x[0] + x[4] + x[8], w, qx, qy, qz, s;
    if (tr > 0) {
        s = 2 * sqrt(tr + 1); w = 0.25 * s;
        qx = (x[7] - x[5]) / s; qy = (x[2] - x[6]) / s; qz = (x[3] - x[1]) / s;
    } else if (x[0] > x[4] && x[0] > x[8]) {
        s = 2 * sqrt(1 + x[0] - x[4] - x[8]); w = (x[7] - x[5]) / s;
        qx = 0.25 * s; qy = (x[1] + x[3]) / s; qz = (x[2] + x[6]) / s;
    } else if (x[4] > x[8]) {
        s = 2 * sqrt(1 + x[4] - x[0] - x[8]); w = (x[2] - x[6]) / s;
        qx = (x[1] + x[3]) / s; qy = 0.25 * s; qz = (x[5] + x[7]) / s;
    } else {
        s = 2 * sqrt(1 + x[8] - x[0] - x[4]); w = (x[3] - x[1]) / s;
        qx = (x[2] + x[6]) / s; qy = (x[5] + x[7]) / s; qz = 0.25 * s;
    }
    double n = sqrt(w * w + qx * qx + qy * qy + qz * qz);
    q[0] = w / n; q[1] = qx / n; q[2] = qy / n; q[3] = qz / n;
    double p[12] = {-q[1], -q[2], -q[3], q[0], q[3], -q[2], -q[3], q[0], q[1], q[2], -q[1], q[0]};
    double r[12], offset = 0;  /* [A - R | t], 3 x 4; offset = max |A - R| */
    for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j) {
            r[4 * i + j] = a[3 * i + j] - x[3 * i + j];
            offset = fabs(r[4 * i + j]) > offset ? fabs(r[4 * i + j]) : offset;
        }
        r[4 * i + 3] = m[4 * i + 3];
    }
    for (int i = 0; i < 4; ++i)
        for (int j = 0; j < 4; ++j)
            g[4 * i + j] = 0.5 * (p[3 * i] * r[j] + p[3 * i + 1] * r[4 + j] + p[3 * i + 2] * r[8 + j]);
    return offset;
}

/* Returns the largest |A - R| entry relative to the largest |A| entry over all bones: below
 * rounding, the G_j reduce to their translation column and the rigid kernel applies. */
#define EPSILON_OF(REAL) (sizeof(REAL) == sizeof(float) ? FLT_EPSILON : DBL_EPSILON)
#define BONE_TERMS(NAME, REAL)                                                                    \
double NAME(int64_t B, int64_t J, int64_t pw, const REAL *transforms, REAL *real, REAL *dual,     \
            int pose_major, int threads)                                                           \
{                                                                                                 \
    double offset = 0, size = 0;                                                                  \
    _Pragma("omp parallel for schedule(static) reduction(max:offset, size) num_threads(threads) if(threads > 1)") \
    for (int64_t bj = 0; bj < B * J; ++bj) {                                                      \
        int64_t b = bj / J, j = bj % J;                                                           \
        {                                                                                         \
            double m[16], q[4], g[16];                                                            \
            for (int i = 0; i < 16; ++i) m[i] = transforms[(b * J + j) * 16 + i];                 \
            for (int i = 0; i < 11; ++i)                                                          \
                if (i % 4 != 3 && fabs(m[i]) > size) size = fabs(m[i]);                           \
            double o = bone_terms_one(m, q, g, 64 * (double)EPSILON_OF(REAL));                    \
            offset = o > offset ? o : offset;                                                     \
            for (int i = 0; i < 4; ++i)                                                           \
                real[pose_major ? (b * J + j) * 4 + i                                             \
                               : (((b / pw) * J + j) * 4 + i) * pw + b % pw] = (REAL)q[i];        \
            for (int i = 0; i < 16; ++i)                                                          \
                dual[pose_major ? (b * J + j) * 16 + i                                            \
                               : (((b / pw) * J + j) * 16 + i) * pw + b % pw] = (REAL)g[i];       \
        }                                                                                         \
    }                                                                                             \
    return size > 0 ? offset / size : offset;                                                     \
}

BONE_TERMS(dqs_bone_terms_f32, float)
BONE_TERMS(dqs_bone_terms_f64, double)

/* DQS of few poses from the transforms (B, J, 4, 4) in one call: the bone terms (dqs_bone_terms,
 * pose-major) into a work buffer, then dqs_forward_few, or dqs_forward_few_rigid when every
 * bone is a rotation to within rigid_rounding epsilons (the Python path's test). One pose of a
 * 24-joint rig spent a third of its time in the two calls, two zeroed buffers and the slice of
 * translation columns that this replaces. Returns 0, or -1 when out of memory (nothing written). */
#define DQS_FORWARD_FEW_AUTO(NAME, REAL, SUFFIX)                                                  \
int NAME(int64_t V, int64_t K, int64_t J, int64_t B, const REAL *rest, const REAL *weights,       \
         const int64_t *indices, const int64_t *pivots, int running, const REAL *transforms,      \
         REAL eps, double rigid_rounding, REAL *out, int threads)                                 \
{                                                                                                 \
    REAL *real = (REAL *)malloc(sizeof(REAL) * (size_t)(20 * B * J + 1));                         \
    if (!real) return -1;                                                                         \
    REAL *dual = real + 4 * B * J;                                                                \
    double offset = dqs_bone_terms_##SUFFIX(B, J, 1, transforms, real, dual, 1, 1);               \
    if (offset <= rigid_rounding * EPSILON_OF(REAL)) {                                            \
        /* G_j is its translation column: entries 3, 7, 11, 15, packed in place */               \
        for (int64_t bj = 0; bj < B * J; ++bj)                                                    \
            for (int c = 0; c < 4; ++c) dual[4 * bj + c] = dual[16 * bj + 4 * c + 3];             \
        dqs_forward_few_rigid_##SUFFIX(V, K, J, B, rest, weights, indices, pivots, running, real, \
                                       dual, eps, out, threads);                                  \
    } else {                                                                                      \
        dqs_forward_few_##SUFFIX(V, K, J, B, rest, weights, indices, pivots, running, real, dual, \
                                 eps, out, threads);                                              \
    }                                                                                             \
    free(real);                                                                                   \
    return 0;                                                                                     \
}

DQS_FORWARD_FEW_AUTO(dqs_forward_few_auto_f32, float, f32)
DQS_FORWARD_FEW_AUTO(dqs_forward_few_auto_f64, double, f64)

/* The backward of bone_terms_one (torchskin.functional.dqs._BoneTerms, whose docstring derives
 * it): transform m (4x4 row-major), its quaternion q, the gradients of q (gq, or NULL) and of
 * G (gg 16, or NULL); writes the gradient of m (16; the bottom row 0). With R = R(q):
 *   G = P(q) N / 2, N = [A - R | t]:  g_P = g_G N^T / 2, g_N = P^T g_G / 2;
 *   g_w = unskew(R^T g_R) + vec(conj(q) g_q) / 2,  g_R = -g_N[:, :3];
 *   g_A = g_N[:, :3] + s R [y]x,  (tr(S) I - S) y = g_w,  S = sym(R^T (s A + shift)). */
static void bone_terms_backward_one(const double *m, const double *q_in, const double *gq_in,
                                    const double *gg, double *out)
{
    double a[9] = {m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]};
    double qn = sqrt(q_in[0] * q_in[0] + q_in[1] * q_in[1] + q_in[2] * q_in[2] + q_in[3] * q_in[3]);
    double w = q_in[0] / qn, x = q_in[1] / qn, y = q_in[2] / qn, z = q_in[3] / qn;
    double R[9] = {1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                   2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                   2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)};
    double gq[4] = {0, 0, 0, 0}, gA[9] = {0}, gR[9] = {0}, gt[3] = {0, 0, 0};
    if (gq_in) for (int i = 0; i < 4; ++i) gq[i] = gq_in[i];
    if (gg) {
        double P[12] = {-x, -y, -z, w, z, -y, -z, w, x, y, -x, w};  /* (4, 3) */
        double N[12];                                                 /* (3, 4) */
        for (int c = 0; c < 3; ++c) {
            for (int j = 0; j < 3; ++j) N[4 * c + j] = a[3 * c + j] - R[3 * c + j];
            N[4 * c + 3] = m[4 * c + 3];
        }
        double gP[12];
        for (int i = 0; i < 4; ++i)
            for (int c = 0; c < 3; ++c) {
                double sum = 0;
                for (int j = 0; j < 4; ++j) sum += gg[4 * i + j] * N[4 * c + j];
                gP[3 * i + c] = 0.5 * sum;
            }
        for (int c = 0; c < 3; ++c)
            for (int j = 0; j < 4; ++j) {
                double sum = 0;
                for (int i = 0; i < 4; ++i) sum += P[3 * i + c] * gg[4 * i + j];
                sum *= 0.5;
                if (j < 3) { gA[3 * c + j] = sum; gR[3 * c + j] = -sum; } else gt[c] = sum;
            }
        gq[0] += gP[3] + gP[7] + gP[11];
        gq[1] += -gP[0] + gP[8] - gP[10];
        gq[2] += -gP[1] - gP[5] + gP[9];
        gq[3] += -gP[2] + gP[4] - gP[6];
    }
    double RtG[9];  /* R^T g_R */
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            RtG[3 * i + j] = R[i] * gR[j] + R[3 + i] * gR[3 + j] + R[6 + i] * gR[6 + j];
    double gv0 = gq[1], gv1 = gq[2], gv2 = gq[3], gw = gq[0];
    double turn[3] = {
        RtG[7] - RtG[5] + 0.5 * (w * gv0 - gw * x - (y * gv2 - z * gv1)),
        RtG[2] - RtG[6] + 0.5 * (w * gv1 - gw * y - (z * gv0 - x * gv2)),
        RtG[3] - RtG[1] + 0.5 * (w * gv2 - gw * z - (x * gv1 - y * gv0)),
    };
    /* the reflection sign and the singular shift of bone_terms_one */
    double det = a[0] * (a[4] * a[8] - a[5] * a[7]) - a[1] * (a[3] * a[8] - a[5] * a[6])
               + a[2] * (a[3] * a[7] - a[4] * a[6]);
    double sign = det < 0 ? -1.0 : 1.0, xm[9], size = 0;
    for (int i = 0; i < 9; ++i) { xm[i] = sign * a[i]; size += a[i] * a[i]; }
    size = sqrt(size);
    if (fabs(det) <= 2.220446049250313e-16 * size * size * size) {
        double d = 1e-3 * size + 1e-30;
        xm[0] += d; xm[4] += d; xm[8] += d;
    }
    double S[9], M[9];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            S[3 * i + j] = R[i] * xm[j] + R[3 + i] * xm[3 + j] + R[6 + i] * xm[6 + j];
    double trace = S[0] + S[4] + S[8];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            M[3 * i + j] = (i == j ? trace : 0) - 0.5 * (S[3 * i + j] + S[3 * j + i]);
    /* y = M^-1 turn by cofactors (M is symmetric positive definite for S's) */
    double c0 = M[4] * M[8] - M[5] * M[7], c1 = M[5] * M[6] - M[3] * M[8];
    double c2 = M[3] * M[7] - M[4] * M[6];
    double dm = M[0] * c0 + M[1] * c1 + M[2] * c2;
    double inv[9] = {c0, M[2] * M[7] - M[1] * M[8], M[1] * M[5] - M[2] * M[4],
                     c1, M[0] * M[8] - M[2] * M[6], M[2] * M[3] - M[0] * M[5],
                     c2, M[1] * M[6] - M[0] * M[7], M[0] * M[4] - M[1] * M[3]};
    double yv[3];
    for (int i = 0; i < 3; ++i)
        yv[i] = (inv[3 * i] * turn[0] + inv[3 * i + 1] * turn[1] + inv[3 * i + 2] * turn[2]) / dm;
    double Y[9] = {0, -yv[2], yv[1], yv[2], 0, -yv[0], -yv[1], yv[0], 0};
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            gA[3 * i + j] += sign * (R[3 * i] * Y[j] + R[3 * i + 1] * Y[3 + j] + R[3 * i + 2] * Y[6 + j]);
    for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j) out[4 * i + j] = gA[3 * i + j];
        out[4 * i + 3] = gt[i];
    }
    for (int j = 0; j < 4; ++j) out[12 + j] = 0;
}

/* transforms (B, J, 4, 4), real (B, J, 4) from dqs_bone_terms, grad_real (B, J, 4) and grad_dual
 * (B, J, 16) or NULL; writes grad (B, J, 4, 4). */
#define BONE_TERMS_BACKWARD(NAME, REAL)                                                           \
void NAME(int64_t B, int64_t J, const REAL *transforms, const REAL *real, const REAL *grad_real, \
          const REAL *grad_dual, REAL *grad, int threads)                                         \
{                                                                                                 \
    _Pragma("omp parallel for schedule(static) num_threads(threads) if(threads > 1)")            \
    for (int64_t bj = 0; bj < B * J; ++bj) {                                                      \
        double m[16], q[4], gq[4], gg[16], out[16];                                               \
        for (int i = 0; i < 16; ++i) m[i] = transforms[bj * 16 + i];                              \
        for (int i = 0; i < 4; ++i) q[i] = real[bj * 4 + i];                                      \
        if (grad_real) for (int i = 0; i < 4; ++i) gq[i] = grad_real[bj * 4 + i];                 \
        if (grad_dual) for (int i = 0; i < 16; ++i) gg[i] = grad_dual[bj * 16 + i];               \
        bone_terms_backward_one(m, q, grad_real ? gq : NULL, grad_dual ? gg : NULL, out);         \
        for (int i = 0; i < 16; ++i) grad[bj * 16 + i] = (REAL)out[i];                            \
    }                                                                                             \
}

BONE_TERMS_BACKWARD(dqs_bone_terms_backward_f32, float)
BONE_TERMS_BACKWARD(dqs_bone_terms_backward_f64, double)

/* Forward kinematics: world_j = world_parent(j) local_j (world_j = local_j for roots), joints in
 * topological order (parents[j] < j), full 4x4 products; local, world (B, J, 4, 4). */
#define FK_FORWARD(NAME, REAL)                                                                    \
void NAME(int64_t B, int64_t J, const int64_t *parents, const REAL *local, REAL *world,          \
          int threads)                                                                             \
{                                                                                                 \
    _Pragma("omp parallel for schedule(static) num_threads(threads) if(threads > 1)")            \
    for (int64_t b = 0; b < B; ++b) {                                                             \
        const REAL *l = local + b * J * 16;                                                       \
        REAL *w = world + b * J * 16;                                                             \
        for (int64_t j = 0; j < J; ++j) {                                                         \
            const REAL *lj = l + j * 16;                                                          \
            REAL *wj = w + j * 16;                                                                \
            if (parents[j] < 0) { for (int i = 0; i < 16; ++i) wj[i] = lj[i]; continue; }         \
            const REAL *p = w + parents[j] * 16;                                                  \
            for (int r = 0; r < 4; ++r)                                                           \
                for (int c = 0; c < 4; ++c)                                                       \
                    wj[4 * r + c] = p[4 * r] * lj[c] + p[4 * r + 1] * lj[4 + c]                   \
                                    + p[4 * r + 2] * lj[8 + c] + p[4 * r + 3] * lj[12 + c];       \
        }                                                                                         \
    }                                                                                             \
}

FK_FORWARD(fk_forward_f32, float)
FK_FORWARD(fk_forward_f64, double)

/* Ask for transparent huge pages on the 2 MiB-aligned interior of a large, fresh output buffer:
 * first-touch page faults of a 100 MB output otherwise cost as much as the skinning itself. A
 * no-op where the kernel refuses (THP off) or the platform has no madvise. */
#if defined(__linux__)
#include <sys/mman.h>
#endif
void advise_huge_pages(void *pointer, int64_t bytes)
{
#if defined(__linux__) && defined(MADV_HUGEPAGE)
    const uintptr_t huge = (uintptr_t)1 << 21;
    uintptr_t start = ((uintptr_t)pointer + huge - 1) & ~(huge - 1);
    uintptr_t end = ((uintptr_t)pointer + (uintptr_t)bytes) & ~(huge - 1);
    if (end > start) madvise((void *)start, end - start, MADV_HUGEPAGE);
#else
    (void)pointer; (void)bytes;
#endif
}

/* Backward of DQS with the blender rule (torchskin.functional.dqs: _blend_sparse / _blend_gather
 * and _positions), for given bone terms: real (blocks, J, 4, pw) and dual G_j (blocks, J, 16,
 * pw), pose-minor as DQS_FORWARD reads them, grad_out (B, V, 3). Writes the gradients of the
 * terms summed over the vertices, grad_terms (blocks, J, 20, pw) (4 real then 16 dual rows; per
 * thread in scratch (threads, blocks, J, 20, pw) first), grad_weights (V, K) and grad_rest
 * (V, 3); a NULL output is skipped. rigid: the forward blended only the translation columns of
 * the G_j (rotations to round-off), so the first pass does too. The signs are the forward's (constant: no gradient), and a
 * zero weight gets the gradient of its signed term, as in PyTorch.
 * Per (vertex, pose), with p the rest point, q = (a0, d) and (ae, e) the blended parts:
 *   u = d x p + a0 p + e,  o = d x u + a0 e - ae d,  out = p + s o,  s = 2 / max(|q|^2, eps);
 * backward with go = s g:  g_u = go x d;  g_d = u x go - ae go + p x g_u;  g_a0 = go.e + g_u.p;
 *   g_ae = -go.d;  g_e = a0 go + g_u;  |q|^2 > eps adds -(g.o) s^2 q to g_q;
 *   g_p = g + g_u x d + a0 g_u + sum_k s_k w_k G_k[:, :3]^T g_E. */
/* Row c of G_j applied to [x, y, z, 1]; column c of its 3x3 part against the dual gradient;
 * the dual gradient e times [x, y, z, 1] added to the term gradients' row c (lane b). */
#define DQS_ROW(G, c, b)                                                                          \
    (G[(4 * (c)) * pw + b] * x + G[(4 * (c) + 1) * pw + b] * y + G[(4 * (c) + 2) * pw + b] * z    \
     + G[(4 * (c) + 3) * pw + b])
#define DQS_COLUMN(G, c, b)                                                                       \
    (G[(c) * pw + b] * gq[4][b] + G[(4 + (c)) * pw + b] * gq[5][b]                               \
     + G[(8 + (c)) * pw + b] * gq[6][b] + G[(12 + (c)) * pw + b] * gq[7][b])
#define DQS_OUTER(REAL, m, c, e, b)                                                               \
    do {                                                                                          \
        REAL e_ = (e);                                                                            \
        m[(4 + 4 * (c)) * pw + b] += e_ * x; m[(5 + 4 * (c)) * pw + b] += e_ * y;                 \
        m[(6 + 4 * (c)) * pw + b] += e_ * z; m[(7 + 4 * (c)) * pw + b] += e_;                     \
    } while (0)
/* STORED (K <= DQS_STORED_K): the first pass keeps each influence's sign and G_j [p; 1] per
 * pose for the second (16 fewer multiply-adds per influence and pose); else it recomputes them. */
#define DQS_STORED_K 8
#define DQS_BACKWARD_BLOCK(REAL, W, STORED, RIGID)                                                \
    for (int64_t v = v0; v < v1; ++v) {                                                           \
        const REAL *g0 = g[v - v0][0], *g1 = g[v - v0][1], *g2 = g[v - v0][2];                    \
        REAL x = rest[3 * v], y = rest[3 * v + 1], z = rest[3 * v + 2];                           \
        REAL q[8][PB], gq[8][PB], run[4][PB], sk[PB];                                             \
        REAL sg[STORED ? DQS_STORED_K : 1][PB], gx[STORED ? DQS_STORED_K : 1][4][PB];             \
        for (int c = 0; c < 8; ++c) for (int64_t b = 0; b < (W); ++b) q[c][b] = 0;                \
        const REAL *p = rtable + pivots[v] * 4 * pw; /* read only without the running pivot */    \
        for (int64_t k = 0; k < K; ++k) { /* the forward's blend */                               \
            REAL w = weights[v * K + k];                                                          \
            if (w == 0 && !STORED) continue; /* (stored: a zero weight's sign is needed) */       \
            int64_t j = indices[v * K + k];                                                       \
            const REAL *r = rtable + j * 4 * pw, *G = dtable + j * 16 * pw;                       \
            _Pragma("omp simd")                                                                   \
            for (int64_t b = 0; b < (W); ++b) {                                                   \
                REAL d = running                                                                  \
                    ? q[0][b] * r[b] + q[1][b] * r[pw + b] + q[2][b] * r[2 * pw + b]                \
                      + q[3][b] * r[3 * pw + b]                                                    \
                    : p[b] * r[b] + p[pw + b] * r[pw + b] + p[2 * pw + b] * r[2 * pw + b]         \
                      + p[3 * pw + b] * r[3 * pw + b];                                            \
                REAL s = d < 0 ? -w : w;                                                          \
                /* RIGID: every G_j is its translation column to round-off (the forward's rule) */ \
                REAL e0 = RIGID ? G[3 * pw + b] : DQS_ROW(G, 0, b);                               \
                REAL e1 = RIGID ? G[7 * pw + b] : DQS_ROW(G, 1, b);                               \
                REAL e2 = RIGID ? G[11 * pw + b] : DQS_ROW(G, 2, b);                              \
                REAL e3 = RIGID ? G[15 * pw + b] : DQS_ROW(G, 3, b);                              \
                q[0][b] += s * r[b]; q[1][b] += s * r[pw + b];                                     \
                q[2][b] += s * r[2 * pw + b]; q[3][b] += s * r[3 * pw + b];                         \
                q[4][b] += s * e0; q[5][b] += s * e1; q[6][b] += s * e2; q[7][b] += s * e3;       \
                if (STORED) {                                                                     \
                    sg[STORED ? k : 0][b] = d < 0 ? -1 : 1;                                       \
                    gx[STORED ? k : 0][0][b] = e0; gx[STORED ? k : 0][1][b] = e1;                 \
                    gx[STORED ? k : 0][2][b] = e2; gx[STORED ? k : 0][3][b] = e3;                 \
                }                                                                                 \
            }                                                                                     \
        }                                                                                         \
        REAL pl[3][PB]; /* the rest point's gradient per pose, summed at the end */              \
        _Pragma("omp simd")                                                                       \
        for (int64_t b = 0; b < (W); ++b) { /* the closed form, backwards */                      \
            REAL a0 = q[0][b], dx = q[1][b], dy = q[2][b], dz = q[3][b];                          \
            REAL ae = q[4][b], ex = q[5][b], ey = q[6][b], ez = q[7][b];                          \
            REAL n2 = a0 * a0 + dx * dx + dy * dy + dz * dz;                                      \
            REAL s = 2 / (n2 > eps ? n2 : eps);                                                   \
            REAL ux = dy * z - dz * y + a0 * x + ex;                                              \
            REAL uy = dz * x - dx * z + a0 * y + ey;                                              \
            REAL uz = dx * y - dy * x + a0 * z + ez;                                              \
            REAL ox = dy * uz - dz * uy + a0 * ex - ae * dx;                                      \
            REAL oy = dz * ux - dx * uz + a0 * ey - ae * dy;                                      \
            REAL oz = dx * uy - dy * ux + a0 * ez - ae * dz;                                      \
            REAL hx = g0[b], hy = g1[b], hz = g2[b];                                              \
            REAL c = n2 > eps ? -(hx * ox + hy * oy + hz * oz) * s * s : 0;                       \
            REAL gx = s * hx, gy = s * hy, gz = s * hz;                                           \
            REAL vx = gy * dz - gz * dy, vy = gz * dx - gx * dz, vz = gx * dy - gy * dx;          \
            gq[0][b] = gx * ex + gy * ey + gz * ez + vx * x + vy * y + vz * z + c * a0;           \
            gq[1][b] = uy * gz - uz * gy - ae * gx + y * vz - z * vy + c * dx;                    \
            gq[2][b] = uz * gx - ux * gz - ae * gy + z * vx - x * vz + c * dy;                    \
            gq[3][b] = ux * gy - uy * gx - ae * gz + x * vy - y * vx + c * dz;                    \
            gq[4][b] = -(gx * dx + gy * dy + gz * dz);                                            \
            gq[5][b] = a0 * gx + vx; gq[6][b] = a0 * gy + vy; gq[7][b] = a0 * gz + vz;            \
            pl[0][b] = hx + vy * dz - vz * dy + a0 * vx;                                          \
            pl[1][b] = hy + vz * dx - vx * dz + a0 * vy;                                          \
            pl[2][b] = hz + vx * dy - vy * dx + a0 * vz;                                          \
        }                                                                                         \
        if (running && !STORED)                                                                   \
            for (int c = 0; c < 4; ++c) for (int64_t b = 0; b < (W); ++b) run[c][b] = 0;          \
        for (int64_t k = 0; k < K; ++k) { /* the blend, backwards */                              \
            REAL w = weights[v * K + k], gw = 0;                                                  \
            int64_t j = indices[v * K + k];                                                       \
            const REAL *r = rtable + j * 4 * pw, *G = dtable + j * 16 * pw;                       \
            if (STORED) {                                                                         \
                const int64_t kk = STORED ? k : 0;                                                \
                _Pragma("omp simd reduction(+:gw)")                                               \
                for (int64_t b = 0; b < (W); ++b) {                                               \
                    REAL term = r[b] * gq[0][b] + r[pw + b] * gq[1][b] + r[2 * pw + b] * gq[2][b] \
                                + r[3 * pw + b] * gq[3][b] + gq[4][b] * gx[kk][0][b]              \
                                + gq[5][b] * gx[kk][1][b] + gq[6][b] * gx[kk][2][b]               \
                                + gq[7][b] * gx[kk][3][b];                                        \
                    gw += sg[kk][b] * term;                                                       \
                    sk[b] = sg[kk][b] * w;                                                        \
                }                                                                                 \
            } else                                                                                \
            _Pragma("omp simd reduction(+:gw)")                                                   \
            for (int64_t b = 0; b < (W); ++b) {                                                   \
                REAL d = running                                                                  \
                    ? run[0][b] * r[b] + run[1][b] * r[pw + b] + run[2][b] * r[2 * pw + b]          \
                      + run[3][b] * r[3 * pw + b]                                                  \
                    : p[b] * r[b] + p[pw + b] * r[pw + b] + p[2 * pw + b] * r[2 * pw + b]         \
                      + p[3 * pw + b] * r[3 * pw + b];                                            \
                REAL sign = d < 0 ? -1 : 1, s = sign * w;                                         \
                if (running) {                                                                    \
                    run[0][b] += s * r[b]; run[1][b] += s * r[pw + b];                             \
                    run[2][b] += s * r[2 * pw + b]; run[3][b] += s * r[3 * pw + b];                 \
                }                                                                                 \
                REAL term = r[b] * gq[0][b] + r[pw + b] * gq[1][b] + r[2 * pw + b] * gq[2][b]     \
                            + r[3 * pw + b] * gq[3][b] + gq[4][b] * DQS_ROW(G, 0, b)              \
                            + gq[5][b] * DQS_ROW(G, 1, b) + gq[6][b] * DQS_ROW(G, 2, b)           \
                            + gq[7][b] * DQS_ROW(G, 3, b);                                        \
                gw += sign * term;                                                                \
                sk[b] = s;                                                                        \
            }                                                                                     \
            if (grad_weights) grad_weights[v * K + k] += gw;                                      \
            if (w == 0) continue; /* its terms and the rest point get nothing */                  \
            if (grad_rest) {                                                                      \
                _Pragma("omp simd")                                                               \
                for (int64_t b = 0; b < (W); ++b) {                                               \
                    pl[0][b] += sk[b] * DQS_COLUMN(G, 0, b);                                      \
                    pl[1][b] += sk[b] * DQS_COLUMN(G, 1, b);                                      \
                    pl[2][b] += sk[b] * DQS_COLUMN(G, 2, b);                                      \
                }                                                                                 \
            }                                                                                     \
            if (!mine) continue;                                                                  \
            REAL *m = mine + ((b0 / pw) * J + j) * 20 * pw;                                       \
            _Pragma("omp simd")                                                                   \
            for (int64_t b = 0; b < (W); ++b) {                                                   \
                REAL s = sk[b];                                                                   \
                m[b] += s * gq[0][b]; m[pw + b] += s * gq[1][b];                                  \
                m[2 * pw + b] += s * gq[2][b]; m[3 * pw + b] += s * gq[3][b];                     \
                DQS_OUTER(REAL, m, 0, s * gq[4][b], b); DQS_OUTER(REAL, m, 1, s * gq[5][b], b);               \
                DQS_OUTER(REAL, m, 2, s * gq[6][b], b); DQS_OUTER(REAL, m, 3, s * gq[7][b], b);               \
            }                                                                                     \
        }                                                                                         \
        if (grad_rest) {                                                                          \
            REAL px = 0, py = 0, pz = 0;                                                          \
            for (int64_t b = 0; b < (W); ++b) { px += pl[0][b]; py += pl[1][b]; pz += pl[2][b]; } \
            grad_rest[3 * v] += px; grad_rest[3 * v + 1] += py; grad_rest[3 * v + 2] += pz;       \
        }                                                                                         \
    }

#if defined(__AVX2__) && defined(__FMA__) && !defined(__AVX512F__)
/* DQS_BACKWARD_BLOCK(float, 16, 1, 1) with AVX2 intrinsics: rigid bones, at most DQS_STORED_K
 * influences, full blocks of 16 poses, as two halves of 8 whose blend, closed-form gradient
 * and per-influence sums stay in registers (the lesson of dqs_block_rigid_avx2). The formulas,
 * and their order, are DQS_BACKWARD_BLOCK's; sums over the poses (the weight and rest-point
 * gradients) are taken per half, so they differ from it by round-off. */
static inline void dqs_backward_rigid_avx2(int64_t v0, int64_t v1, int64_t K, int64_t pw,
                                           const float *rest, const float *weights,
                                           const int64_t *indices, const int64_t *pivots,
                                           int running, const float *rtable, const float *dtable,
                                           float eps, float g[VB][3][PB], float *grad_weights,
                                           float *grad_rest, float *terms)
{
    typedef float Vec8 __attribute__((vector_size(32)));
    typedef int32_t Int8 __attribute__((vector_size(32)));
    const __m256 zero = _mm256_setzero_ps();
    const Vec8 floor_ = (Vec8)_mm256_set1_ps(eps);
    for (int64_t v = v0; v < v1; ++v) {
        const float *pivot = rtable + pivots[v] * 4 * pw; /* read only without the running pivot */
        const float xs = rest[3 * v], ys = rest[3 * v + 1], zs = rest[3 * v + 2];
        const Vec8 x = (Vec8)_mm256_set1_ps(xs), y = (Vec8)_mm256_set1_ps(ys);
        const Vec8 z = (Vec8)_mm256_set1_ps(zs);
        float rest_grad[3] = {0, 0, 0};
        __m256 weight_grad[DQS_STORED_K];  /* per influence, summed over the lanes at the end */
        for (int64_t k = 0; k < K; ++k) weight_grad[k] = zero;
        for (int64_t h = 0; h < 16; h += 8) {
            __m256 sg[DQS_STORED_K], gx[DQS_STORED_K][4];
            __m256 q0 = zero, q1 = zero, q2 = zero, q3 = zero, q4 = zero, q5 = zero, q6 = zero;
            __m256 q7 = zero;
            for (int64_t k = 0; k < K; ++k) { /* the forward's blend (zero weights too: signs) */
                const float w = weights[v * K + k];
                const int64_t j = indices[v * K + k];
                const float *r = rtable + j * 4 * pw + h, *G = dtable + j * 16 * pw + h;
                const __m256 r0 = _mm256_loadu_ps(r), r1 = _mm256_loadu_ps(r + pw);
                const __m256 r2 = _mm256_loadu_ps(r + 2 * pw), r3 = _mm256_loadu_ps(r + 3 * pw);
                const __m256 flip = dqs_flip_avx2(running, pivot + h, pw, q0, q1, q2, q3, r0, r1,
                                                  r2, r3);
                const __m256 s = _mm256_xor_ps(_mm256_set1_ps(w), flip);
                sg[k] = _mm256_xor_ps(_mm256_set1_ps(1.0f), flip);
                for (int c = 0; c < 4; ++c) gx[k][c] = _mm256_loadu_ps(G + (4 * c + 3) * pw);
                q0 = _mm256_fmadd_ps(s, r0, q0); q1 = _mm256_fmadd_ps(s, r1, q1);
                q2 = _mm256_fmadd_ps(s, r2, q2); q3 = _mm256_fmadd_ps(s, r3, q3);
                q4 = _mm256_fmadd_ps(s, gx[k][0], q4); q5 = _mm256_fmadd_ps(s, gx[k][1], q5);
                q6 = _mm256_fmadd_ps(s, gx[k][2], q6); q7 = _mm256_fmadd_ps(s, gx[k][3], q7);
            }
            /* the closed form, backwards */
            const DqsTerms8 t = dqs_terms_avx2(q0, q1, q2, q3, q4, q5, q6, q7, x, y, z, floor_);
            const Vec8 a0 = (Vec8)q0, dx = (Vec8)q1, dy = (Vec8)q2, dz = (Vec8)q3;
            const Vec8 ae = (Vec8)q4, ex = (Vec8)q5, ey = (Vec8)q6, ez = (Vec8)q7;
            const Vec8 n2 = t.n2, sc = t.scale, ux = t.ux, uy = t.uy, uz = t.uz;
            const Vec8 ox = t.ox, oy = t.oy, oz = t.oz;
            const Vec8 hx = (Vec8)_mm256_loadu_ps(&g[v - v0][0][h]);
            const Vec8 hy = (Vec8)_mm256_loadu_ps(&g[v - v0][1][h]);
            const Vec8 hz = (Vec8)_mm256_loadu_ps(&g[v - v0][2][h]);
            const Vec8 cc = -(hx * ox + hy * oy + hz * oz) * sc * sc;
            const Vec8 c = (Vec8)((Int8)cc & (Int8)(n2 > floor_));  /* n2 > eps ? cc : 0 */
            const Vec8 gxv = sc * hx, gyv = sc * hy, gzv = sc * hz;
            const Vec8 vx = gyv * dz - gzv * dy, vy = gzv * dx - gxv * dz, vz = gxv * dy - gyv * dx;
            Vec8 gq[8];
            gq[0] = gxv * ex + gyv * ey + gzv * ez + vx * x + vy * y + vz * z + c * a0;
            gq[1] = uy * gzv - uz * gyv - ae * gxv + y * vz - z * vy + c * dx;
            gq[2] = uz * gxv - ux * gzv - ae * gyv + z * vx - x * vz + c * dy;
            gq[3] = ux * gyv - uy * gxv - ae * gzv + x * vy - y * vx + c * dz;
            gq[4] = -(gxv * dx + gyv * dy + gzv * dz);
            gq[5] = a0 * gxv + vx; gq[6] = a0 * gyv + vy; gq[7] = a0 * gzv + vz;
            Vec8 pl0 = hx + vy * dz - vz * dy + a0 * vx;
            Vec8 pl1 = hy + vz * dx - vx * dz + a0 * vy;
            Vec8 pl2 = hz + vx * dy - vy * dx + a0 * vz;
            for (int64_t k = 0; k < K; ++k) { /* the blend, backwards */
                const float w = weights[v * K + k];
                const int64_t j = indices[v * K + k];
                const float *r = rtable + j * 4 * pw + h, *G = dtable + j * 16 * pw + h;
                const Vec8 term = (Vec8)_mm256_loadu_ps(r) * gq[0]
                                  + (Vec8)_mm256_loadu_ps(r + pw) * gq[1]
                                  + (Vec8)_mm256_loadu_ps(r + 2 * pw) * gq[2]
                                  + (Vec8)_mm256_loadu_ps(r + 3 * pw) * gq[3]
                                  + gq[4] * (Vec8)gx[k][0] + gq[5] * (Vec8)gx[k][1]
                                  + gq[6] * (Vec8)gx[k][2] + gq[7] * (Vec8)gx[k][3];
                weight_grad[k] = (__m256)((Vec8)weight_grad[k] + (Vec8)sg[k] * term);
                if (w == 0) continue; /* its terms and the rest point get nothing */
                const Vec8 sk = (Vec8)sg[k] * w;
                if (grad_rest) {
#define DQS_AVX2_COLUMN(c)                                                                        \
    ((Vec8)_mm256_loadu_ps(G + (c) * pw) * gq[4] + (Vec8)_mm256_loadu_ps(G + (4 + (c)) * pw) * gq[5] \
     + (Vec8)_mm256_loadu_ps(G + (8 + (c)) * pw) * gq[6]                                          \
     + (Vec8)_mm256_loadu_ps(G + (12 + (c)) * pw) * gq[7])
                    pl0 += sk * DQS_AVX2_COLUMN(0);
                    pl1 += sk * DQS_AVX2_COLUMN(1);
                    pl2 += sk * DQS_AVX2_COLUMN(2);
#undef DQS_AVX2_COLUMN
                }
                if (!terms) continue;
                float *m = terms + j * 20 * pw + h;
                for (int c = 0; c < 4; ++c) {
                    __m256 row = _mm256_loadu_ps(m + c * pw);
                    _mm256_storeu_ps(m + c * pw, (__m256)((Vec8)row + sk * gq[c]));
                }
                for (int c = 0; c < 4; ++c) {
                    const Vec8 e = sk * gq[4 + c];
                    float *o = m + (4 + 4 * c) * pw;
                    _mm256_storeu_ps(o, (__m256)((Vec8)_mm256_loadu_ps(o) + e * x));
                    _mm256_storeu_ps(o + pw, (__m256)((Vec8)_mm256_loadu_ps(o + pw) + e * y));
                    _mm256_storeu_ps(o + 2 * pw, (__m256)((Vec8)_mm256_loadu_ps(o + 2 * pw) + e * z));
                    _mm256_storeu_ps(o + 3 * pw, (__m256)((Vec8)_mm256_loadu_ps(o + 3 * pw) + e));
                }
            }
            if (grad_rest) {
                rest_grad[0] += hsum8_avx2((__m256)pl0);
                rest_grad[1] += hsum8_avx2((__m256)pl1);
                rest_grad[2] += hsum8_avx2((__m256)pl2);
            }
        }
        if (grad_rest) {
            grad_rest[3 * v] += rest_grad[0]; grad_rest[3 * v + 1] += rest_grad[1];
            grad_rest[3 * v + 2] += rest_grad[2];
        }
        if (grad_weights)
            for (int64_t k = 0; k < K; ++k) grad_weights[v * K + k] += hsum8_avx2(weight_grad[k]);
    }
}
#define DQS_BACKWARD_FULL_RIGID_float                                                             \
    dqs_backward_rigid_avx2(v0, v1, K, pw, rest, weights, indices, pivots, running, rtable,      \
                            dtable, eps, g, grad_weights, grad_rest,                              \
                            mine ? mine + (b0 / pw) * J * 20 * pw : NULL);
#else
#define DQS_BACKWARD_FULL_RIGID_float DQS_BACKWARD_BLOCK(float, 16, 1, 1)
#endif
#define DQS_BACKWARD_FULL_RIGID_double DQS_BACKWARD_BLOCK(double, 16, 1, 1)

#define DQS_BACKWARD(NAME, REAL, TILES)                                                           \
void NAME(int64_t V, int64_t K, int64_t J, int64_t B, int64_t pw, const REAL *rest,              \
          const REAL *weights, const int64_t *indices, const int64_t *pivots, int running,        \
          const REAL *real, const REAL *dual, int rigid, REAL eps, const REAL *grad_out,          \
          REAL *grad_terms, REAL *grad_weights, REAL *grad_rest, REAL *scratch, int threads)      \
{                                                                                                 \
    int64_t blocks = (V + VB - 1) / VB, size = ((B + pw - 1) / pw) * J * 20 * pw;                 \
    if (grad_terms) memset(scratch, 0, sizeof(REAL) * size * threads);                            \
    _Pragma("omp parallel num_threads(threads) if(threads > 1)")                                  \
    {                                                                                             \
        REAL *mine = grad_terms ? scratch + size * omp_get_thread_num() : NULL;                   \
        REAL g[VB][3][PB];                                                                        \
        for (int64_t b0 = 0; b0 < B; b0 += pw) {                                                  \
            int64_t nb = B - b0 < pw ? B - b0 : pw;                                               \
            const REAL *rtable = real + (b0 / pw) * J * 4 * pw;                                   \
            const REAL *dtable = dual + (b0 / pw) * J * 16 * pw;                                  \
            _Pragma("omp for schedule(static) nowait")                                            \
            for (int64_t blk = 0; blk < blocks; ++blk) {                                          \
                int64_t v0 = blk * VB, v1 = v0 + VB < V ? v0 + VB : V;                            \
                BACKWARD_BLOCK_START(REAL, TILES)                                                 \
                const int full = pw == 16 && nb == 16;                                            \
                if (K > DQS_STORED_K) { DQS_BACKWARD_BLOCK(REAL, nb, 0, 0) }                      \
                else if (rigid && full) { DQS_BACKWARD_FULL_RIGID_##REAL }                        \
                /* one pose: W a constant 1, so the pose loops vanish (3x at 100k x 1, Zen 3) */  \
                else if (rigid && nb == 1) { DQS_BACKWARD_BLOCK(REAL, 1, 1, 1) }                  \
                else if (nb == 1) { DQS_BACKWARD_BLOCK(REAL, 1, 1, 0) }                           \
                else if (rigid) { DQS_BACKWARD_BLOCK(REAL, nb, 1, 1) }                            \
                else if (full) { DQS_BACKWARD_BLOCK(REAL, 16, 1, 0) }                             \
                else { DQS_BACKWARD_BLOCK(REAL, nb, 1, 0) }                                       \
            }                                                                                     \
        }                                                                                         \
    }                                                                                             \
    if (grad_terms) {                                                                             \
        SUM_THREAD_SCRATCH(grad_terms, scratch, size, threads);                                   \
    }                                                                                             \
}

DQS_BACKWARD(dqs_backward_f32, float, transpose_tiles_f32)
DQS_BACKWARD(dqs_backward_f64, double, transpose_tiles_f64)
