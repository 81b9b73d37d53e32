/* Fused CPU kernels of implicit skinning (torchskin.implicit): the composed field of a
 * SkinningField whose joint operators are all `max`, and the whole per-frame projection loop of
 * torchskin.implicit.projection.project_to_iso (damped Newton steps, stopping rules, contact
 * rollback and Jacobi tangential relaxation), one pose after another, vertices in parallel.
 *
 * The formulas are the PyTorch path's, operation for operation, so the two agree to round-off
 * (tests/test_kernels_implicit.py); the PyTorch modules are the documentation:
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
#include <omp.h>

/* Per-field static parameters, (F, FIELD_PARAMS) in the points' dtype:
 *   0-2 segment start, 3-5 segment end, 6 R, 7 inner (a R), 8 outer (b R), 9-11 offset,
 *   12 scale, 13-15 grid box low, 16-18 grid box high (unit coordinates).
 * Per-pose posed data, (B, F, POSED_PARAMS): 0-8 A^-1 (row-major), 9-11 shift (y = A^-1 x -
 *   shift), 12-14 posed middle of the capsule, 15 squared reach of its bounding sphere. */
#define FIELD_PARAMS 19
#define POSED_PARAMS 16
/* The capsule test runs over blocks of BONE_BLOCK bones, BONE_ROWS numbers each (bone_table). */
#define BONE_BLOCK 16
#define BONE_ROWS 20

/* Options of the projection, doubles: step, tolerance, cos(contact angle), relax exponent,
 * min gradient, divergence, tiny. Flags, int64: iterations, relax (0/1), rollback (0 none,
 * 1 always, 2 auto with normals). */
enum { OPT_STEP, OPT_TOLERANCE, OPT_COS_CONTACT, OPT_RELAX_EXPONENT, OPT_MIN_GRADIENT,
       OPT_DIVERGENCE, OPT_TINY, OPT_COUNT };
enum { FLAG_ITERATIONS, FLAG_RELAX, FLAG_ROLLBACK, FLAG_COUNT };
/* Status codes (projection.py). */
enum { CONVERGED = 0, CONTACT = 1, MAX_ITERATIONS = 2, OUTSIDE = 3, DIVERGED = 4 };

#define REAL float
#define SQRT sqrtf
#define POW powf
#define SFX(name) name##_f32
#include "implicit_body.h"
#undef REAL
#undef SQRT
#undef POW
#undef SFX

#define REAL double
#define SQRT sqrt
#define POW pow
#define SFX(name) name##_f64
#include "implicit_body.h"
#undef REAL
#undef SQRT
#undef POW
#undef SFX
