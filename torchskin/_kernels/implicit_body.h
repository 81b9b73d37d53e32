/* Body of implicit.c, included once per REAL (float, double) with SQRT, POW and SFX defined.
 * Every formula mirrors its PyTorch counterpart named in the comment. */

typedef struct {
    int64_t F, N, n;            /* fields, centres per field, grid points per axis */
    const REAL *params;         /* (F, FIELD_PARAMS) */
    const REAL *posed;          /* (B, F, POSED_PARAMS) */
    const int64_t *grid_index;  /* (F,) grid of each field, -1 for the exact HRBF */
    const REAL *soa;            /* (F, 7, N) cx, cy, cz, alpha, bx, by, bz */
    const REAL *poly;           /* (F, 4) */
    const REAL *grids;          /* (G, n, n, n, 4) [h, dh/dq] per node */
    const REAL *bones;          /* (B, BONE_ROWS, Fp) the capsule test's data, bones in lanes */
    int64_t Fp;                 /* F rounded up to BONE_BLOCK */
    REAL hrbf_tiny;             /* floor of r^2 in the HRBF (hrbf.py) */
    REAL tiny;                  /* finfo(dtype).tiny (fields.py, projection.py) */
} SFX(Field);

/* hrbf.py, _evaluate_chunk_direct, one centre j of the table s (7, N) at (X, Y, Z), with
 * d = x - c_j, r = max(|d|, sqrt(tiny)):  h += r (alpha_j r^2 + 3 beta_j . d),
 * grad += 3 (alpha_j r + (beta_j . d) / r) d + 3 r beta_j. Needs `tiny` in scope. */
#ifndef HRBF_TERM
#define HRBF_TERM(s, N, j, X, Y, Z, H, GX, GY, GZ)                                                \
    do {                                                                                          \
        REAL dx_ = (X) - (s)[j], dy_ = (Y) - (s)[(N) + (j)], dz_ = (Z) - (s)[2 * (N) + (j)];     \
        REAL r2_ = dx_ * dx_ + dy_ * dy_ + dz_ * dz_;                                             \
        r2_ = r2_ > tiny ? r2_ : tiny;                                                            \
        REAL r_ = SQRT(r2_), al_ = (s)[3 * (N) + (j)];                                           \
        REAL bx_ = (s)[4 * (N) + (j)], by_ = (s)[5 * (N) + (j)], bz_ = (s)[6 * (N) + (j)];       \
        REAL bd_ = bx_ * dx_ + by_ * dy_ + bz_ * dz_;                                             \
        (H) += r_ * (r2_ * al_ + 3 * bd_);                                                        \
        REAL w_ = 3 * (r_ * al_ + bd_ / r_), r3_ = 3 * r_;                                        \
        (GX) += w_ * dx_ + r3_ * bx_; (GY) += w_ * dy_ + r3_ * by_; (GZ) += w_ * dz_ + r3_ * bz_; \
    } while (0)
#endif

/* hrbf.py, _evaluate_chunk_direct: value and unit-coordinate gradient of field k at q. N is a
 * multiple of CENTRE_PAD (padding centres have zero coefficients and add exactly 0), so the
 * loop runs in full SIMD blocks of CENTRE_BLOCK with per-lane partial sums, then one half block
 * where N leaves one (52 centres: 3 blocks and a half, not 4 blocks). */
#define CENTRE_BLOCK 16
#define CENTRE_PAD 8
static inline REAL SFX(hrbf_point)(const SFX(Field) *fd, int64_t k, const REAL q[3], REAL g[3])
{
    const int64_t N = fd->N;
    const REAL *s = fd->soa + k * 7 * N, *pl = fd->poly + 4 * k;
    const REAL x = q[0], y = q[1], z = q[2], tiny = fd->hrbf_tiny;
    REAL h[CENTRE_BLOCK] = {0}, gx[CENTRE_BLOCK] = {0}, gy[CENTRE_BLOCK] = {0};
    REAL gz[CENTRE_BLOCK] = {0};
    int64_t j0 = 0;
    for (; j0 + CENTRE_BLOCK <= N; j0 += CENTRE_BLOCK) {
#pragma omp simd
        for (int l = 0; l < CENTRE_BLOCK; ++l)
            HRBF_TERM(s, N, j0 + l, x, y, z, h[l], gx[l], gy[l], gz[l]);
    }
    if (j0 < N) {
#pragma omp simd
        for (int l = 0; l < CENTRE_PAD; ++l)
            HRBF_TERM(s, N, j0 + l, x, y, z, h[l], gx[l], gy[l], gz[l]);
    }
    REAL th = 0, tx = 0, ty = 0, tz = 0;
    for (int l = 0; l < CENTRE_BLOCK; ++l) { th += h[l]; tx += gx[l]; ty += gy[l]; tz += gz[l]; }
    g[0] = tx + pl[1]; g[1] = ty + pl[2]; g[2] = tz + pl[3];
    return th + pl[0] + pl[1] * x + pl[2] * y + pl[3] * z;
}

/* hrbf_point for two fields at once (their own unit points), the centre blocks interleaved:
 * two independent chains of square roots and divisions keep the pipelines fuller. */
static inline void SFX(hrbf_point2)(const SFX(Field) *fd, const int64_t k[2], const REAL q[2][3],
                                    REAL value[2], REAL g[2][3])
{
    const int64_t N = fd->N;
    const REAL tiny = fd->hrbf_tiny;
    const REAL *s0 = fd->soa + k[0] * 7 * N, *s1 = fd->soa + k[1] * 7 * N;
    REAL h0[CENTRE_BLOCK] = {0}, x0[CENTRE_BLOCK] = {0}, y0[CENTRE_BLOCK] = {0};
    REAL z0[CENTRE_BLOCK] = {0}, h1[CENTRE_BLOCK] = {0}, x1[CENTRE_BLOCK] = {0};
    REAL y1[CENTRE_BLOCK] = {0}, z1[CENTRE_BLOCK] = {0};
    int64_t j0 = 0;
    for (; j0 + CENTRE_BLOCK <= N; j0 += CENTRE_BLOCK) {
#pragma omp simd
        for (int l = 0; l < CENTRE_BLOCK; ++l) {
            HRBF_TERM(s0, N, j0 + l, q[0][0], q[0][1], q[0][2], h0[l], x0[l], y0[l], z0[l]);
            HRBF_TERM(s1, N, j0 + l, q[1][0], q[1][1], q[1][2], h1[l], x1[l], y1[l], z1[l]);
        }
    }
    if (j0 < N) {
#pragma omp simd
        for (int l = 0; l < CENTRE_PAD; ++l) {
            HRBF_TERM(s0, N, j0 + l, q[0][0], q[0][1], q[0][2], h0[l], x0[l], y0[l], z0[l]);
            HRBF_TERM(s1, N, j0 + l, q[1][0], q[1][1], q[1][2], h1[l], x1[l], y1[l], z1[l]);
        }
    }
    REAL sums[2][4] = {{0, 0, 0, 0}, {0, 0, 0, 0}};
    for (int l = 0; l < CENTRE_BLOCK; ++l) {
        sums[0][0] += h0[l]; sums[0][1] += x0[l]; sums[0][2] += y0[l]; sums[0][3] += z0[l];
        sums[1][0] += h1[l]; sums[1][1] += x1[l]; sums[1][2] += y1[l]; sums[1][3] += z1[l];
    }
    for (int f = 0; f < 2; ++f) {
        const REAL *pl = fd->poly + 4 * k[f];
        g[f][0] = sums[f][1] + pl[1]; g[f][1] = sums[f][2] + pl[2]; g[f][2] = sums[f][3] + pl[3];
        value[f] = sums[f][0] + pl[0] + pl[1] * q[f][0] + pl[2] * q[f][1] + pl[3] * q[f][2];
    }
}

/* HRBF values (F, M) and gradients (F, M, 3) of F fields at their own points (F, M, 3), for
 * torchskin.implicit.hrbf.hrbf_evaluate (centres as soa (F, 7, N), N padded as above). */
void SFX(hrbf_eval)(int64_t F, int64_t M, int64_t N, const REAL *points, const REAL *soa,
                    const REAL *poly, REAL tiny, REAL *value, REAL *grad, int threads)
{
    SFX(Field) fd = {.F = F, .N = N, .n = 1, .soa = soa, .poly = poly, .hrbf_tiny = tiny,
                     .tiny = tiny};
    const int64_t pairs = (M + 1) / 2;  /* two points of a field per call of hrbf_point2 */
#pragma omp parallel for schedule(static) num_threads(threads) if (threads > 1)
    for (int64_t fp = 0; fp < F * pairs; ++fp) {
        int64_t f = fp / pairs, m = 2 * (fp % pairs), fm = f * M + m;
        if (m + 1 == M) {
            value[fm] = SFX(hrbf_point)(&fd, f, points + 3 * fm, grad + 3 * fm);
            continue;
        }
        const int64_t ks[2] = {f, f};
        REAL q[2][3], v[2], g[2][3];
        for (int t = 0; t < 2; ++t)
            for (int c = 0; c < 3; ++c) q[t][c] = points[3 * (fm + t) + c];
        SFX(hrbf_point2)(&fd, ks, q, v, g);
        for (int t = 0; t < 2; ++t) {
            value[fm + t] = v[t];
            for (int c = 0; c < 3; ++c) grad[3 * (fm + t) + c] = g[t][c];
        }
    }
}

/* A grid node's four channels as one vector (GCC/clang vector extension, any target). */
typedef REAL SFX(Vec4) __attribute__((vector_size(4 * sizeof(REAL))));

/* fields.py, SkinningField._grid_pairs: trilinear [h, grad h] on field k's grid. The grids are
 * stored node-major, (G, n, n, n, 4): a node's four channels share one 16- or 32-byte load and
 * the two nodes along the last axis are adjacent, so a lookup touches about four cache lines
 * instead of 32 (channel-major grids were slower than the exact HRBF at 64^3). */
static inline REAL SFX(grid_point)(const SFX(Field) *fd, int64_t k, const REAL q[3], REAL g[3])
{
    const int64_t n = fd->n;
    const REAL *p = fd->params + k * FIELD_PARAMS;
    const REAL *table = fd->grids + fd->grid_index[k] * 4 * n * n * n;
    int64_t cell[3];
    REAL frac[3];
    for (int c = 0; c < 3; ++c) {
        REAL u = (q[c] - p[13 + c]) / (p[16 + c] - p[13 + c]);
        u = (u < 0 ? 0 : (u > 1 ? 1 : u)) * (REAL)(n - 1);
        int64_t i = (int64_t)u;                     /* u >= 0 (never NaN: capsule test) */
        i = i > n - 2 ? n - 2 : i;
        cell[c] = i;
        frac[c] = u - (REAL)i;
    }
    SFX(Vec4) out = {0, 0, 0, 0};
    const REAL *base = table + 4 * ((cell[0] * n + cell[1]) * n + cell[2]);
    for (int corner = 0; corner < 8; ++corner) {
        int o0 = (corner >> 2) & 1, o1 = (corner >> 1) & 1, o2 = corner & 1;
        REAL w = (o0 ? frac[0] : 1 - frac[0]) * (o1 ? frac[1] : 1 - frac[1]);
        w = w * (o2 ? frac[2] : 1 - frac[2]);
        SFX(Vec4) node;
        memcpy(&node, base + 4 * ((o0 * n + o1) * n + o2), sizeof node);
        out = out + w * node;
    }
    g[0] = out[1]; g[1] = out[2]; g[2] = out[3];
    return out[0];
}

/* One (point, field) pair inside the field's support capsule, before its HRBF is evaluated. */
typedef struct {
    int64_t k;
    REAL dist, wv, wd, y[3], unit[3];
} SFX(Candidate);

/* fields.py (_pair_fields, compact_map): value and gradient of the candidate's field. */
static inline void SFX(unit_point)(const SFX(Field) *fd, const SFX(Candidate) *c, REAL q[3])
{
    const REAL *p = fd->params + c->k * FIELD_PARAMS;
    for (int r = 0; r < 3; ++r) q[r] = (c->y[r] - p[9 + r]) / p[12];
}

/* The compact value and posed gradient of the candidate's field from its HRBF value hu and
 * unit-coordinate gradient gu. */
static inline REAL SFX(pair_finish)(const SFX(Field) *fd, int64_t b, const SFX(Candidate) *c,
                                    REAL hu, const REAL gu[3], REAL g[3])
{
    const REAL *P = fd->posed + (b * fd->F + c->k) * POSED_PARAMS;
    const REAL *p = fd->params + c->k * FIELD_PARAMS;
    REAL xr = hu * p[12] / p[6];
    xr = xr < -1 ? -1 : (xr > 1 ? 1 : xr);
    REAL x2 = xr * xr;
    REAL tv = xr * (x2 * (-(REAL)(3.0 / 16.0) * x2 + (REAL)(5.0 / 8.0)) - (REAL)(15.0 / 16.0))
              + (REAL)0.5;
    REAL td = -(REAL)(15.0 / 16.0) * (1 - x2) * (1 - x2) / p[6];
    REAL a = td * c->wv, e = tv * c->wd, gr[3];
    for (int r = 0; r < 3; ++r) gr[r] = a * gu[r] + e * c->unit[r];
    for (int r = 0; r < 3; ++r)                     /* A^-T grad in the rest frame */
        g[r] = P[r] * gr[0] + P[3 + r] * gr[1] + P[6 + r] * gr[2];
    return tv * c->wv;
}

/* fields.py (_pair_fields, compact_map): value and gradient of the candidate's field. */
static inline REAL SFX(pair_value)(const SFX(Field) *fd, int64_t b, const SFX(Candidate) *c,
                                   REAL g[3])
{
    REAL q[3], gu[3];
    SFX(unit_point)(fd, c, q);
    REAL hu = fd->grid_index[c->k] >= 0 ? SFX(grid_point)(fd, c->k, q, gu)
                                         : SFX(hrbf_point)(fd, c->k, q, gu);
    return SFX(pair_finish)(fd, b, c, hu, gu, g);
}

static inline SFX(Field) SFX(field_data)(int64_t F, int64_t N, int64_t n, const REAL *params,
                                         const REAL *posed, const int64_t *grid_index,
                                         const REAL *soa, const REAL *poly, const REAL *grids,
                                         REAL hrbf_tiny, REAL tiny)
{
    SFX(Field) fd = {.F = F, .N = N, .n = n, .params = params, .posed = posed,
                     .grid_index = grid_index, .soa = soa, .poly = poly, .grids = grids,
                     .Fp = (F + BONE_BLOCK - 1) / BONE_BLOCK * BONE_BLOCK,
                     .hrbf_tiny = hrbf_tiny, .tiny = tiny};
    return fd;
}

/* The capsule test's data of every pose, bones in lanes (B, BONE_ROWS, Fp): rows 0-8 A^-1, 9-11
 * shift, 12-14 segment start, 15-17 segment axis, 18 its squared length, 19 the outer radius
 * b R (-1 for padding bones, which no point is inside). NULL when out of memory. */
static REAL *SFX(bone_table)(const SFX(Field) *fd, int64_t B)
{
    const int64_t F = fd->F, Fp = fd->Fp;
    REAL *table = (REAL *)malloc(sizeof(REAL) * (size_t)(B * BONE_ROWS * Fp + 1));
    if (!table) return NULL;
    for (int64_t b = 0; b < B; ++b)
        for (int64_t k = 0; k < Fp; ++k) {
            REAL *T = table + b * BONE_ROWS * Fp + k;
            if (k >= F) {
                for (int r = 0; r < BONE_ROWS; ++r) T[r * Fp] = r == 18 ? 1 : 0;
                T[19 * Fp] = -1;
                continue;
            }
            const REAL *P = fd->posed + (b * F + k) * POSED_PARAMS;
            const REAL *p = fd->params + k * FIELD_PARAMS;
            for (int r = 0; r < 12; ++r) T[r * Fp] = P[r];
            REAL axis[3] = {p[3] - p[0], p[4] - p[1], p[5] - p[2]};
            for (int r = 0; r < 3; ++r) { T[(12 + r) * Fp] = p[r]; T[(15 + r) * Fp] = axis[r]; }
            T[18 * Fp] = axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2];
            T[19 * Fp] = p[8];
        }
    return table;
}

/* Candidates kept per point for the nearest-first order; beyond, fields are taken in order. */
#define MAX_CANDIDATES 32

/* fields.py (_pair_fields, _window, _segment_distance) and compose.py (every code max): the
 * composed value at posed point x of pose b, its gradient in g. A field's value is at most its
 * window value, which falls with the distance to the bone, so candidates are visited nearest
 * first and the rest skipped once their window is below the best value; ties go to the lower
 * field index, as torch's argmax. A NaN distance makes the value NaN (argmax picks a NaN). */
static REAL SFX(field_point)(const SFX(Field) *fd, int64_t b, const REAL x[3], REAL g[3])
{
    SFX(Candidate) list[MAX_CANDIDATES];
    int count = 0, overflow = 0, nan_seen = 0;
    REAL best = 0, gk[3];
    int64_t best_k = -1;
    g[0] = g[1] = g[2] = 0;
    if (x[0] != x[0] || x[1] != x[1] || x[2] != x[2]) return (REAL)NAN;
    const int64_t Fp = fd->Fp;
    for (int64_t k0 = 0; k0 < Fp; k0 += BONE_BLOCK) {
        /* The capsule test of BONE_BLOCK bones at once (bone_table's rows, lane l = bone k0+l):
         * rest-frame point y, its distance to the segment; padding bones have outer -1. */
        const REAL *T = fd->bones + b * BONE_ROWS * Fp + k0;
        REAL ys[3][BONE_BLOCK], diffs[3][BONE_BLOCK], dists[BONE_BLOCK];
#pragma omp simd
        for (int l = 0; l < BONE_BLOCK; ++l) {
            REAL y[3], diff[3];
            for (int r = 0; r < 3; ++r)
                y[r] = T[(3 * r) * Fp + l] * x[0] + T[(3 * r + 1) * Fp + l] * x[1]
                       + T[(3 * r + 2) * Fp + l] * x[2] - T[(9 + r) * Fp + l];
            REAL rel = (y[0] - T[12 * Fp + l]) * T[15 * Fp + l]
                       + (y[1] - T[13 * Fp + l]) * T[16 * Fp + l]
                       + (y[2] - T[14 * Fp + l]) * T[17 * Fp + l];
            REAL t = rel / T[18 * Fp + l];
            t = t < 0 ? 0 : (t > 1 ? 1 : t);
            for (int r = 0; r < 3; ++r) diff[r] = y[r] - (T[(12 + r) * Fp + l] + t * T[(15 + r) * Fp + l]);
            dists[l] = SQRT(diff[0] * diff[0] + diff[1] * diff[1] + diff[2] * diff[2]);
            for (int r = 0; r < 3; ++r) { ys[r][l] = y[r]; diffs[r][l] = diff[r]; }
        }
        for (int l = 0; l < BONE_BLOCK; ++l) {
        if (!(dists[l] < T[19 * Fp + l])) continue;    /* outside the support capsule */
        const int64_t k = k0 + l;
        const REAL *p = fd->params + k * FIELD_PARAMS;
        SFX(Candidate) c;
        c.k = k;
        c.dist = dists[l];
        REAL diff[3] = {diffs[0][l], diffs[1][l], diffs[2][l]};
        for (int r = 0; r < 3; ++r) c.y[r] = ys[r][l];
        REAL clamped = c.dist > fd->tiny ? c.dist : fd->tiny;
        for (int r = 0; r < 3; ++r) c.unit[r] = diff[r] / clamped;
        REAL span = p[8] - p[7];
        REAL u = (c.dist - p[7]) / span;
        u = u < 0 ? 0 : (u > 1 ? 1 : u);
        c.wv = 1 - u * u * u * (u * (6 * u - 15) + 10);
        c.wd = -30 * u * u * (1 - u) * (1 - u) / span;
        if (count < MAX_CANDIDATES) {
            int at = count++;                        /* insertion by window value, stable */
            while (at > 0 && list[at - 1].wv < c.wv) { list[at] = list[at - 1]; --at; }
            list[at] = c;
            continue;
        }
        overflow = 1;                                /* no order: evaluate it now */
        REAL value = SFX(pair_value)(fd, b, &c, gk);
        if (value != value) nan_seen = 1;
        else if (value > best || (value == best && best_k >= 0 && k < best_k)) {
            best = value; best_k = k; g[0] = gk[0]; g[1] = gk[1]; g[2] = gk[2];
        }
        }
    }
    for (int i = 0; i < count;) {
        if (!overflow && list[i].wv < best) break;   /* value <= window < best from here on */
        REAL values[2], grads[2][3];
        int taken = 1;
        if (i + 1 < count && fd->grid_index[list[i].k] < 0 && fd->grid_index[list[i + 1].k] < 0) {
            /* two exact HRBFs together; the second result is dropped where the sequential
             * order would have skipped it (its window below the best after the first) */
            const int64_t ks[2] = {list[i].k, list[i + 1].k};
            REAL q[2][3], hu[2], gu[2][3];
            SFX(unit_point)(fd, &list[i], q[0]);
            SFX(unit_point)(fd, &list[i + 1], q[1]);
            SFX(hrbf_point2)(fd, ks, q, hu, gu);
            values[0] = SFX(pair_finish)(fd, b, &list[i], hu[0], gu[0], grads[0]);
            values[1] = SFX(pair_finish)(fd, b, &list[i + 1], hu[1], gu[1], grads[1]);
            taken = 2;
        } else {
            values[0] = SFX(pair_value)(fd, b, &list[i], grads[0]);
        }
        for (int t = 0; t < taken; ++t) {
            const SFX(Candidate) *c = &list[i + t];
            if (t > 0 && !overflow && c->wv < best) break;
            REAL value = values[t];
            if (value != value) { nan_seen = 1; continue; }
            if (value > best || (value == best && best_k >= 0 && c->k < best_k)) {
                best = value; best_k = c->k;
                g[0] = grads[t][0]; g[1] = grads[t][1]; g[2] = grads[t][2];
            }
        }
        i += taken;
    }
    return nan_seen ? (REAL)NAN : best;
}

/* The composed field at points (B, P, 3): value (B, P), grad (B, P, 3). Returns 0, or -1 when
 * out of memory. */
int SFX(implicit_field)(int64_t B, int64_t P, int64_t F, int64_t N, int64_t n,
                         const REAL *params, const REAL *posed, const int64_t *grid_index,
                         const REAL *soa, const REAL *poly, const REAL *grids, REAL hrbf_tiny,
                         REAL tiny, const REAL *points, REAL *value, REAL *grad, int threads)
{
    SFX(Field) fd = SFX(field_data)(F, N, n, params, posed, grid_index, soa, poly, grids,
                                    hrbf_tiny, tiny);
    REAL *bones = SFX(bone_table)(&fd, B);
    if (!bones) return -1;
    fd.bones = bones;
#pragma omp parallel for schedule(dynamic, 64) num_threads(threads) if (threads > 1)
    for (int64_t bp = 0; bp < B * P; ++bp)
        value[bp] = SFX(field_point)(&fd, bp / P, points + 3 * bp, grad + 3 * bp);
    free(bones);
    return 0;
}

static inline int SFX(finite3)(const REAL *x)
{
    return isfinite(x[0]) && isfinite(x[1]) && isfinite(x[2]);
}

/* projection.py, project_to_iso: the iteration loop, in place on v (B, V, 3). iso (B, V);
 * normals (B, V, 3) or NULL; max_step (B, V) or NULL; rings: neighbours (V, M) int64, ring
 * weights (V, M), relaxable (V,) uint8, or neighbours NULL. Writes status (B, V) int8,
 * initial residual (B, V) and the iterations run per pose (B,). Returns 0, or -1 when out of
 * memory. */
int SFX(implicit_project)(int64_t B, int64_t V, int64_t F, int64_t N, int64_t n, int64_t M,
                          const REAL *params, const REAL *posed, const int64_t *grid_index,
                          const REAL *soa, const REAL *poly, const REAL *grids, REAL hrbf_tiny,
                          REAL *v, const REAL *iso, const REAL *normals, const REAL *max_step,
                          const int64_t *neighbours, const REAL *ring_weights,
                          const uint8_t *relaxable, const double *options,
                          const int64_t *flags, int8_t *status, REAL *initial, int64_t *done,
                          int threads)
{
    const REAL tiny = (REAL)options[OPT_TINY];
    SFX(Field) fd = SFX(field_data)(F, N, n, params, posed, grid_index, soa, poly, grids,
                                    hrbf_tiny, tiny);
    const REAL step = (REAL)options[OPT_STEP], tolerance = (REAL)options[OPT_TOLERANCE];
    const REAL cos_contact = (REAL)options[OPT_COS_CONTACT];
    const REAL exponent = (REAL)options[OPT_RELAX_EXPONENT];
    const REAL min_gradient = (REAL)options[OPT_MIN_GRADIENT];
    const REAL divergence = (REAL)options[OPT_DIVERGENCE];
    const int64_t iterations = flags[FLAG_ITERATIONS], rollback = flags[FLAG_ROLLBACK];
    const int relax = flags[FLAG_RELAX] && neighbours != NULL;
    REAL *work = (REAL *)malloc(sizeof(REAL) * (size_t)(13 * V + 1));
    uint8_t *active = (uint8_t *)malloc((size_t)V + 1);
    REAL *bones = SFX(bone_table)(&fd, B);
    if (!work || !active || !bones) { free(work); free(active); free(bones); return -1; }
    fd.bones = bones;
    REAL *moved = work, *direction = work + 3 * V, *previous_direction = work + 6 * V;
    REAL *previous_v = work + 9 * V, *mu = work + 12 * V;
    for (int64_t b = 0; b < B; ++b) {
        REAL *vb = v + 3 * b * V;
        const REAL *isob = iso + b * V, *nb = normals ? normals + 3 * b * V : NULL;
        const REAL *limit = max_step ? max_step + b * V : NULL;
        int8_t *st = status + b * V;
        REAL *init = initial + b * V;
        for (int64_t i = 0; i < V; ++i) {
            active[i] = 1; st[i] = MAX_ITERATIONS;
            for (int c = 0; c < 3; ++c) {
                previous_direction[3 * i + c] = 0;
                previous_v[3 * i + c] = vb[3 * i + c];
            }
        }
        done[b] = 0;
        for (int64_t it = 0; it <= iterations; ++it) {
            int any = 0;
            /* Evaluate, classify, roll back contacts, take the clamped Newton step. */
#pragma omp parallel for schedule(dynamic, 64) reduction(|| : any) num_threads(threads) if (threads > 1)
            for (int64_t i = 0; i < V; ++i) {
                REAL *x = vb + 3 * i;
                if (!active[i]) {
                    for (int c = 0; c < 3; ++c) moved[3 * i + c] = x[c];
                    mu[i] = 0;
                    continue;
                }
                REAL g[3];
                REAL f = SFX(field_point)(&fd, b, x, g);
                REAL residual = isob[i] - f, absolute = fabs(residual);
                REAL gsq = g[0] * g[0] + g[1] * g[1] + g[2] * g[2];
                if (it == 0) init[i] = absolute;
                int finite = isfinite(f) && SFX(finite3)(g) && SFX(finite3)(x);
                int diverged = !finite || absolute > divergence * init[i] + tolerance;
                int converged = !diverged && absolute < tolerance;
                int outside = !diverged && !converged && gsq < min_gradient;
                REAL scale = 1 / SQRT(gsq > tiny ? gsq : tiny), d[3];
                for (int c = 0; c < 3; ++c) d[c] = g[c] * scale;
                const REAL *pd = previous_direction + 3 * i;
                int contact = !diverged && !converged && !outside && it > 0
                              && d[0] * pd[0] + d[1] * pd[1] + d[2] * pd[2] < cos_contact;
                if (converged) st[i] = CONVERGED;
                if (contact) st[i] = CONTACT;
                if (outside) st[i] = OUTSIDE;
                if (diverged) st[i] = DIVERGED;
                if (contact && rollback == 1) {
                    for (int c = 0; c < 3; ++c) x[c] = previous_v[3 * i + c];
                } else if (contact && rollback == 2 && nb) {
                    const REAL *ni = nb + 3 * i;
                    REAL before = -(pd[0] * ni[0] + pd[1] * ni[1] + pd[2] * ni[2]);
                    REAL after = -(d[0] * ni[0] + d[1] * ni[1] + d[2] * ni[2]);
                    if (after < before)
                        for (int c = 0; c < 3; ++c) x[c] = previous_v[3 * i + c];
                }
                if (converged || contact || outside || diverged) {
                    active[i] = 0;
                    for (int c = 0; c < 3; ++c) moved[3 * i + c] = x[c];
                    mu[i] = 0;
                    continue;
                }
                any = 1;
                REAL amount = step * residual / (gsq > tiny ? gsq : tiny), s[3];
                for (int c = 0; c < 3; ++c) s[c] = amount * g[c];
                if (limit) {
                    REAL length = SQRT(s[0] * s[0] + s[1] * s[1] + s[2] * s[2]);
                    if (length > limit[i]) {
                        REAL shrink = limit[i] / (length > tiny ? length : tiny);
                        for (int c = 0; c < 3; ++c) s[c] = s[c] * shrink;
                    }
                }
                for (int c = 0; c < 3; ++c) {
                    moved[3 * i + c] = x[c] + s[c];
                    direction[3 * i + c] = d[c];
                }
                REAL keep = 1 - absolute;
                keep = keep < 0 ? 0 : (keep > 1 ? 1 : keep);
                REAL m = 1 - POW(keep, exponent);
                mu[i] = m < 0 ? 0 : (m > 1 ? 1 : m);
            }
            if (it == iterations || !any) break;
            done[b] = it + 1;
            /* Jacobi tangential relaxation from the stepped mesh (mesh_ops.relax_tangential). */
#pragma omp parallel for schedule(static) num_threads(threads) if (threads > 1)
            for (int64_t i = 0; i < V; ++i) {
                if (!active[i]) continue;
                REAL *x = vb + 3 * i;
                const REAL *mi = moved + 3 * i, *d = direction + 3 * i;
                for (int c = 0; c < 3; ++c) previous_v[3 * i + c] = x[c];
                if (relax && relaxable[i]) {
                    REAL sum[3] = {0, 0, 0};
                    for (int64_t m = 0; m < M; ++m) {
                        const REAL *q = moved + 3 * neighbours[i * M + m];
                        REAL o[3] = {q[0] - mi[0], q[1] - mi[1], q[2] - mi[2]};
                        REAL along = o[0] * d[0] + o[1] * d[1] + o[2] * d[2];
                        REAL w = ring_weights[i * M + m];
                        for (int c = 0; c < 3; ++c) sum[c] = sum[c] + w * (o[c] - along * d[c]);
                    }
                    for (int c = 0; c < 3; ++c) {
                        REAL target = mi[c] + sum[c];
                        x[c] = mi[c] + mu[i] * (target - mi[c]);
                    }
                } else {
                    for (int c = 0; c < 3; ++c) x[c] = mi[c];
                }
                for (int c = 0; c < 3; ++c) previous_direction[3 * i + c] = d[c];
            }
        }
    }
    free(work);
    free(active);
    free(bones);
    return 0;
}

/* mesh_ops.py, smooth_contacts: the contact indicator (B, V) diffused `diffusion` times over the
 * rings (b_i <- (b_i + sum_ring b_j) / (1 + valence_i)), then `passes` moves of each relaxable,
 * unfrozen vertex towards its ring centroid by its band value, in place on v (B, V, 3); the
 * band is written to band (B, V). Rings: neighbours (V, M) with the valence (V,) real entries
 * first. frozen (B, V) uint8 or NULL. Returns 0, or -1 when out of memory. */
int SFX(smooth_contacts)(int64_t B, int64_t V, int64_t M, REAL *v, const REAL *contact,
                         const int64_t *neighbours, const int64_t *valence,
                         const uint8_t *relaxable, const uint8_t *frozen, int64_t diffusion,
                         int64_t passes, REAL *band, int threads)
{
    REAL *work = (REAL *)malloc(sizeof(REAL) * (size_t)(4 * V + 1));
    if (!work) return -1;
    REAL *other = work, *moved = work + V;
    for (int64_t b = 0; b < B; ++b) {
        REAL *vb = v + 3 * b * V, *bb = band + b * V;
        const uint8_t *fb = frozen ? frozen + b * V : NULL;
        memcpy(bb, contact + b * V, sizeof(REAL) * (size_t)V);
        for (int64_t pass = 0; pass < diffusion; ++pass) {
#pragma omp parallel for schedule(static) num_threads(threads) if (threads > 1)
            for (int64_t i = 0; i < V; ++i) {
                REAL total = 0;
                for (int64_t m = 0; m < valence[i]; ++m) total += bb[neighbours[i * M + m]];
                other[i] = (bb[i] + total) / (1 + (REAL)valence[i]);
            }
            memcpy(bb, other, sizeof(REAL) * (size_t)V);
        }
        for (int64_t pass = 0; pass < passes; ++pass) {
#pragma omp parallel for schedule(static) num_threads(threads) if (threads > 1)
            for (int64_t i = 0; i < V; ++i) {
                REAL amount = (relaxable[i] && !(fb && fb[i])) ? bb[i] : 0;
                for (int c = 0; c < 3; ++c) {
                    REAL total = 0;
                    for (int64_t m = 0; m < valence[i]; ++m) total += vb[3 * neighbours[i * M + m] + c];
                    REAL average = valence[i] > 0 ? total / (REAL)valence[i] : vb[3 * i + c];
                    moved[3 * i + c] = vb[3 * i + c] + amount * (average - vb[3 * i + c]);
                }
            }
            memcpy(vb, moved, sizeof(REAL) * (size_t)(3 * V));
        }
    }
    free(work);
    return 0;
}
