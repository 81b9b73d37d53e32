/* Fused CPU kernels of implicit skinning (torchskin.implicit): the composed field of a
 * SkinningField whose joint operators are all `max`, and the whole per-frame projection loop of
 * torchskin.implicit.projection.project_to_iso (damped Newton steps, stopping rules, contact
 * rollback and Jacobi tangential relaxation), one pose after another, the active vertices 16 at
 * a time in SIMD lanes, blocks of them in parallel.
 *
 * The formulas are the PyTorch path's, so the two agree to round-off (float64 to 1e-11,
 * tests/test_kernels_implicit.py): divisions by per-bone constants are products with their
 * reciprocal, and float32 with AVX-512 takes 1/r from a refined reciprocal square root. The
 * PyTorch modules are the documentation:
 *   per bone k at a posed point x:  y = A_k^-1 x - shift_k (rest frame), d = distance from y to
 *   the bone segment; outside the capsule d < b R the field is exactly 0 with a zero gradient;
 *   inside, h = scale * HRBF((y - offset) / scale) (exact differences, or the trilinear grid of
 *   [h, grad h]), f_k = tf(h, R) * window(d), grad f_k = A_k^-T (tf' window grad h + tf window'
 *   grad d) (fields.py); the composed field is the max over k, gradient of the first maximum
 *   (compose.py with every code `max`).
 *
 * The body is written once in implicit_body.h and instantiated for float and double here.
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <math.h>
#include <float.h>
#include <omp.h>

/* Per-field static parameters, (F, FIELD_PARAMS) in the points' dtype:
 *   0-2 segment start, 3-5 segment end, 6 R, 7 inner (a R), 8 outer (b R), 9-11 offset,
 *   12 scale, 13-15 grid box low, 16-18 grid box high (unit coordinates), 19 a bound of
 *   |grad f| in the rest frame, 20 one of the rounding error of two evaluations (bounds.py).
 * Per-pose posed data, (B, F, POSED_PARAMS): 0-8 A^-1 (row-major), 9-11 shift (y = A^-1 x -
 *   shift), 12-14 posed middle of the capsule, 15 squared reach of its bounding sphere (the
 *   PyTorch path's pre-filter; the lanes here run the exact capsule test on every bone). */
#define FIELD_PARAMS 21
#define POSED_PARAMS 16
#if defined(__GNUC__)
#define ALWAYS_INLINE static inline __attribute__((always_inline))
#else
#define ALWAYS_INLINE static inline
#endif
/* Below this many active vertices an iteration of implicit_project runs on one thread: the last
 * iterations hold a few stragglers, whose blocks cost less than a fork and join. */
#define SERIAL_TAIL 128
/* The most (vertex, field) bounds implicit_project keeps (256 MB of float32); beyond, none. */
#define MAX_BOUNDS ((size_t)1 << 26)

/* Options of the projection, doubles: step, tolerance, cos(contact angle), relax exponent,
 * min gradient, divergence, tiny. Flags, int64: iterations, relax (0/1), rollback (0 none,
 * 1 always, 2 auto with normals), bounds (0/1: the Lipschitz bounds of implicit_body.h; the
 * result is the same without, tests/test_kernels_implicit.py). */
enum { OPT_STEP, OPT_TOLERANCE, OPT_COS_CONTACT, OPT_RELAX_EXPONENT, OPT_MIN_GRADIENT,
       OPT_DIVERGENCE, OPT_TINY, OPT_COUNT };
enum { FLAG_ITERATIONS, FLAG_RELAX, FLAG_ROLLBACK, FLAG_BOUNDS, FLAG_COUNT };
/* Status codes (projection.py). */
enum { CONVERGED = 0, CONTACT = 1, MAX_ITERATIONS = 2, OUTSIDE = 3, DIVERGED = 4 };

#if defined(__AVX512F__)
#include <immintrin.h>
/* implicit_body.h's hrbf_lanes for float with AVX-512: the 16 points in one register's lanes, and
 * 1/r from the approximate reciprocal square root and one Newton step (within about an ulp of
 * 1/sqrtf: float32 round-off) instead of a square root and a division, which share one slow
 * unit and bounded the loop (1.4x measured). */
static inline void hrbf_lanes_avx512_f32(const float *s, int64_t N, const float *qx, const float *qy,
                                  const float *qz, float tiny, float *h, float *hx, float *hy,
                                  float *hz)
{
    const __m512 x = _mm512_loadu_ps(qx), y = _mm512_loadu_ps(qy), z = _mm512_loadu_ps(qz);
    const __m512 floor_ = _mm512_set1_ps(tiny), three = _mm512_set1_ps(3.0f);
    const __m512 half = _mm512_set1_ps(0.5f);
    __m512 H = _mm512_setzero_ps(), GX = H, GY = H, GZ = H;
    for (int64_t j = 0; j < N; ++j) {
        __m512 dx = _mm512_sub_ps(x, _mm512_set1_ps(s[j]));
        __m512 dy = _mm512_sub_ps(y, _mm512_set1_ps(s[N + j]));
        __m512 dz = _mm512_sub_ps(z, _mm512_set1_ps(s[2 * N + j]));
        __m512 al = _mm512_set1_ps(s[3 * N + j]), al3 = _mm512_set1_ps(s[4 * N + j]);
        __m512 ex = _mm512_set1_ps(s[5 * N + j]), ey = _mm512_set1_ps(s[6 * N + j]);
        __m512 ez = _mm512_set1_ps(s[7 * N + j]);
        __m512 r2 = _mm512_fmadd_ps(dz, dz, _mm512_fmadd_ps(dy, dy, _mm512_mul_ps(dx, dx)));
        r2 = _mm512_max_ps(r2, floor_);     /* tiny for a NaN r2, as r2 > tiny ? r2 : tiny */
        __m512 e = _mm512_rsqrt14_ps(r2);    /* 14 bits; 28 after the Newton step below */
        __m512 y0 = _mm512_mul_ps(r2, e);    /* r to 14 bits */
        __m512 t = _mm512_mul_ps(half, _mm512_fnmadd_ps(y0, e, three));
        e = _mm512_mul_ps(e, t);             /* 1/r */
        __m512 r = _mm512_mul_ps(y0, t);     /* r */
        __m512 bd = _mm512_fmadd_ps(ez, dz, _mm512_fmadd_ps(ey, dy, _mm512_mul_ps(ex, dx)));
        H = _mm512_fmadd_ps(r, _mm512_fmadd_ps(r2, al, bd), H);
        __m512 w = _mm512_fmadd_ps(r, al3, _mm512_mul_ps(bd, e));
        GX = _mm512_fmadd_ps(r, ex, _mm512_fmadd_ps(w, dx, GX));
        GY = _mm512_fmadd_ps(r, ey, _mm512_fmadd_ps(w, dy, GY));
        GZ = _mm512_fmadd_ps(r, ez, _mm512_fmadd_ps(w, dz, GZ));
    }
    _mm512_storeu_ps(h, H); _mm512_storeu_ps(hx, GX);
    _mm512_storeu_ps(hy, GY); _mm512_storeu_ps(hz, GZ);
}
#define HRBF_LANES hrbf_lanes_avx512_f32
#elif defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
/* One centre's terms at 8 points (X, Y, Z) with AVX2, accumulated into H, GX, GY, GZ; cx .. ez
 * are the centre's broadcast table entries (the generic loop's formulas, sqrt and division). */
#define HRBF_AVX2_TERMS(X, Y, Z, H, GX, GY, GZ)                                                   \
    {                                                                                             \
        __m256 dx = _mm256_sub_ps(X, cx), dy = _mm256_sub_ps(Y, cy), dz = _mm256_sub_ps(Z, cz);  \
        __m256 r2 = _mm256_fmadd_ps(dz, dz, _mm256_fmadd_ps(dy, dy, _mm256_mul_ps(dx, dx)));     \
        r2 = _mm256_max_ps(r2, floor_);  /* tiny for a NaN r2, as r2 > tiny ? r2 : tiny */      \
        __m256 r = _mm256_sqrt_ps(r2);                                                          \
        __m256 bd = _mm256_fmadd_ps(ez, dz, _mm256_fmadd_ps(ey, dy, _mm256_mul_ps(ex, dx)));     \
        H = _mm256_fmadd_ps(r, _mm256_fmadd_ps(r2, al, bd), H);                                 \
        __m256 w = _mm256_fmadd_ps(r, al3, _mm256_div_ps(bd, r));                               \
        GX = _mm256_add_ps(GX, _mm256_fmadd_ps(w, dx, _mm256_mul_ps(r, ex)));                   \
        GY = _mm256_add_ps(GY, _mm256_fmadd_ps(w, dy, _mm256_mul_ps(r, ey)));                   \
        GZ = _mm256_add_ps(GZ, _mm256_fmadd_ps(w, dz, _mm256_mul_ps(r, ez)));                   \
    }
#define HRBF_AVX2_CENTRE                                                                          \
    const __m256 cx = _mm256_set1_ps(s[j]), cy = _mm256_set1_ps(s[N + j]);                       \
    const __m256 cz = _mm256_set1_ps(s[2 * N + j]), al = _mm256_set1_ps(s[3 * N + j]);            \
    const __m256 al3 = _mm256_set1_ps(s[4 * N + j]), ex = _mm256_set1_ps(s[5 * N + j]);           \
    const __m256 ey = _mm256_set1_ps(s[6 * N + j]), ez = _mm256_set1_ps(s[7 * N + j]);
/* P 8-lane parts of points at once, the parts named by at[0 .. P), each centre's broadcasts
 * shared by the P parts (hrbf_eval's blocks of 32 points as 4 parts: 0.93-0.95x the time of
 * 16-point blocks as 2, Zen 3). */
#define HRBF_AVX2_PARTS(P)                                                                        \
    ALWAYS_INLINE void hrbf_parts##P##_avx2_f32(const float *s, int64_t N, const float *qx,        \
                                                const float *qy, const float *qz, __m256 floor_, \
                                                float *h, float *hx, float *hy, float *hz,       \
                                                const int *at)                                   \
    {                                                                                             \
        __m256 X[P], Y[P], Z[P], H[P], GX[P], GY[P], GZ[P];                                       \
        _Pragma("GCC unroll 4") for (int p = 0; p < P; ++p) {                                    \
            X[p] = _mm256_loadu_ps(qx + 8 * at[p]); Y[p] = _mm256_loadu_ps(qy + 8 * at[p]);      \
            Z[p] = _mm256_loadu_ps(qz + 8 * at[p]);                                              \
            H[p] = GX[p] = GY[p] = GZ[p] = _mm256_setzero_ps();                                   \
        }                                                                                         \
        for (int64_t j = 0; j < N; ++j) {                                                         \
            HRBF_AVX2_CENTRE                                                                      \
            _Pragma("GCC unroll 4") for (int p = 0; p < P; ++p)                                   \
                HRBF_AVX2_TERMS(X[p], Y[p], Z[p], H[p], GX[p], GY[p], GZ[p])                     \
        }                                                                                         \
        _Pragma("GCC unroll 4") for (int p = 0; p < P; ++p) {                                    \
            _mm256_storeu_ps(h + 8 * at[p], H[p]); _mm256_storeu_ps(hx + 8 * at[p], GX[p]);      \
            _mm256_storeu_ps(hy + 8 * at[p], GY[p]); _mm256_storeu_ps(hz + 8 * at[p], GZ[p]);    \
        }                                                                                         \
    }
HRBF_AVX2_PARTS(1)
HRBF_AVX2_PARTS(2)
HRBF_AVX2_PARTS(3)
HRBF_AVX2_PARTS(4)
/* implicit_body.h's hrbf_lanes for float with AVX2: the points (lanes <= 64) as 8-lane parts,
 * only the parts whose bit is set in `parts` (the others are left 0), up to 4 at a time. A bone
 * that only some lanes of a block need often needs one part (30% of the HRBF visits on the
 * bench's tube with 16-lane blocks), which then costs half: a frame 0.94x the time of the
 * 16-lane loop. */
static inline void hrbf_parts_avx2_f32(const float *s, int64_t N, const float *qx,
                                       const float *qy, const float *qz, float tiny, float *h,
                                       float *hx, float *hy, float *hz, int parts, int lanes)
{
    const __m256 floor_ = _mm256_set1_ps(tiny), zero = _mm256_setzero_ps();
    int at[8], count = 0;
    for (int p = 0; p < lanes / 8; ++p) {
        if (parts >> p & 1) {
            at[count++] = p;
        } else {
            _mm256_storeu_ps(h + 8 * p, zero); _mm256_storeu_ps(hx + 8 * p, zero);
            _mm256_storeu_ps(hy + 8 * p, zero); _mm256_storeu_ps(hz + 8 * p, zero);
        }
    }
    for (int first = 0; first < count; first += 4) {
        const int *next = at + first;
        switch (count - first) {
        case 1: hrbf_parts1_avx2_f32(s, N, qx, qy, qz, floor_, h, hx, hy, hz, next); break;
        case 2: hrbf_parts2_avx2_f32(s, N, qx, qy, qz, floor_, h, hx, hy, hz, next); break;
        case 3: hrbf_parts3_avx2_f32(s, N, qx, qy, qz, floor_, h, hx, hy, hz, next); break;
        default: hrbf_parts4_avx2_f32(s, N, qx, qy, qz, floor_, h, hx, hy, hz, next);
        }
    }
}
#undef HRBF_AVX2_TERMS
#undef HRBF_AVX2_CENTRE
#undef HRBF_AVX2_PARTS
#define HRBF_PARTS hrbf_parts_avx2_f32
#endif

#define REAL float
#define BOUND_MARGIN (64 * FLT_EPSILON)
#define SQRT sqrtf
#define POW powf
#define SFX(name) name##_f32
#include "implicit_body.h"
#undef REAL
#undef BOUND_MARGIN
#undef SQRT
#undef POW
#undef SFX
#undef HRBF_LANES
#undef HRBF_PARTS

#define REAL double
#define BOUND_MARGIN (64 * DBL_EPSILON)
#define SQRT sqrt
#define POW pow
#define SFX(name) name##_f64
#include "implicit_body.h"
#undef REAL
#undef BOUND_MARGIN
#undef SQRT
#undef POW
#undef SFX
