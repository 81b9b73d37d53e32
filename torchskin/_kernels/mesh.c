/* Fused CPU kernels of mesh quantities (torchskin.functional.normals): area-weighted vertex
 * normals. The PyTorch function is the documentation; the sums run in another order, so the two
 * agree to round-off (tests/test_kernels.py). */
#include <stdint.h>
#include <string.h>
#include <math.h>
#include <omp.h>

/* normals.py vertex_normals, weighting "area": per pose, each face's (p1 - p0) x (p2 - p0) is
 * added to the slots targets[f][0..2] (the faces' corners, or their welded vertices) and each
 * slot's sum divided by max(|sum|, eps). verts (B, V, 3), faces and targets (F, 3) int64 (checked
 * by Python), out (B, S, 3). Poses run in parallel; one pose is one thread (14k faces take about
 * 0.1 ms, a fork/join and split accumulators would cost as much). */
#define VERTEX_NORMALS(REAL, SFX, SQRT)                                                          \
    void vertex_normals_##SFX(int64_t B, int64_t V, int64_t F, int64_t S, const REAL *verts,    \
                              const int64_t *faces, const int64_t *targets, REAL eps, REAL *out, \
                              int threads)                                                      \
    {                                                                                           \
        _Pragma("omp parallel for schedule(static) num_threads(threads) if (threads > 1)")      \
        for (int64_t b = 0; b < B; ++b) {                                                       \
            const REAL *v = verts + 3 * V * b;                                                  \
            REAL *o = out + 3 * S * b;                                                          \
            memset(o, 0, sizeof(REAL) * (size_t)(3 * S));                                       \
            for (int64_t f = 0; f < F; ++f) {                                                   \
                const REAL *p0 = v + 3 * faces[3 * f], *p1 = v + 3 * faces[3 * f + 1];          \
                const REAL *p2 = v + 3 * faces[3 * f + 2];                                      \
                REAL a0 = p1[0] - p0[0], a1 = p1[1] - p0[1], a2 = p1[2] - p0[2];                \
                REAL c0 = p2[0] - p0[0], c1 = p2[1] - p0[1], c2 = p2[2] - p0[2];                \
                REAL n0 = a1 * c2 - a2 * c1, n1 = a2 * c0 - a0 * c2, n2 = a0 * c1 - a1 * c0;    \
                for (int c = 0; c < 3; ++c) {                                                   \
                    REAL *t = o + 3 * targets[3 * f + c];                                       \
                    t[0] += n0; t[1] += n1; t[2] += n2;                                         \
                }                                                                               \
            }                                                                                   \
            for (int64_t s = 0; s < S; ++s) {                                                   \
                REAL *t = o + 3 * s;                                                            \
                REAL length = SQRT(t[0] * t[0] + t[1] * t[1] + t[2] * t[2]);                    \
                REAL scale = 1 / (length > eps ? length : eps);                                 \
                t[0] *= scale; t[1] *= scale; t[2] *= scale;                                    \
            }                                                                                   \
        }                                                                                       \
    }

VERTEX_NORMALS(float, f32, sqrtf)
VERTEX_NORMALS(double, f64, sqrt)
