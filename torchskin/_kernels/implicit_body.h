/* Body of implicit.c, included once per REAL (float, double) with SQRT, POW and SFX defined.
 * Every formula mirrors its PyTorch counterpart named in the comment. */

typedef struct {
    int64_t F, N, n;            /* fields, centres per field, grid points per axis */
    const REAL *params;         /* (F, FIELD_PARAMS) */
    const REAL *posed;          /* (B, F, POSED_PARAMS) */
    const int64_t *grid_index;  /* (F,) grid of each field, -1 for the exact HRBF */
    const REAL *soa;            /* (F, 8, N) hrbf_lanes's tables */
    const REAL *poly;           /* (F, 4) */
    const REAL *grids;          /* (G, n, n, n, 4) [h, dh/dq] per node */
    REAL hrbf_tiny;             /* floor of r^2 in the HRBF (hrbf.py) */
    REAL tiny;                  /* finfo(dtype).tiny (fields.py, projection.py) */
} SFX(Field);

/* The points evaluated together, one per SIMD lane (the field and the HRBF loops). */
#define POINT_BLOCK 16
/* The points of one hrbf_eval block: 32, as 4 8-lane parts with AVX2 (hrbf_lanes). */
#define EVAL_BLOCK 32

/* hrbf.py, _evaluate_chunk_direct: the HRBF sums of one field at `lanes` unit points
 * (qx, qy, qz; a multiple of 16), over the N centres of its table s (8, N): cx, cy, cz, alpha,
 * 3 alpha, 3 beta (x, y, z). With d = q - c_j, r = max(|d|, sqrt(tiny)), b = 3 beta_j . d:
 * h += r (alpha_j r^2 + b), grad += (3 alpha_j r + b / r) d + 3 beta_j r (the polynomial part is
 * the caller's). HRBF_LANES, where defined, replaces the loop 16 points at a time (float with
 * AVX-512, implicit.c), and HRBF_PARTS (float with AVX2) evaluates only the 8-lane parts whose
 * bit is set in `parts` (bit p: lanes 8p .. 8p + 7), leaving the others 0; the AVX-512 and the
 * generic loops evaluate every lane. */
static inline void SFX(hrbf_lanes)(const REAL *s, int64_t N, const REAL *qx, const REAL *qy,
                                   const REAL *qz, REAL tiny, REAL *h, REAL *hx, REAL *hy,
                                   REAL *hz, int parts, int lanes)
{
#if defined(HRBF_PARTS)
    HRBF_PARTS(s, N, qx, qy, qz, tiny, h, hx, hy, hz, parts, lanes);
#elif defined(HRBF_LANES)
    (void)parts;
    for (int at = 0; at < lanes; at += 16)
        HRBF_LANES(s, N, qx + at, qy + at, qz + at, tiny, h + at, hx + at, hy + at, hz + at);
#else
    (void)parts;
    for (int l = 0; l < lanes; ++l) h[l] = hx[l] = hy[l] = hz[l] = 0;
    for (int64_t j = 0; j < N; ++j) {
        const REAL cx = s[j], cy = s[N + j], cz = s[2 * N + j], al = s[3 * N + j];
        const REAL al3 = s[4 * N + j], ex = s[5 * N + j], ey = s[6 * N + j], ez = s[7 * N + j];
#pragma omp simd
        for (int l = 0; l < lanes; ++l) {
            REAL dx = qx[l] - cx, dy = qy[l] - cy, dz = qz[l] - cz;
            REAL r2 = dx * dx + dy * dy + dz * dz;
            r2 = r2 > tiny ? r2 : tiny;
            REAL r = SQRT(r2), bd = ex * dx + ey * dy + ez * dz;
            h[l] += r * (r2 * al + bd);
            REAL w = r * al3 + bd / r;
            hx[l] += w * dx + r * ex; hy[l] += w * dy + r * ey; hz[l] += w * dz + r * ez;
        }
    }
#endif
}

/* HRBF values (F, M) and gradients (F, M, 3) of F fields at their own points (F, M, 3), for
 * torchskin.implicit.hrbf.hrbf_evaluate; centres as hrbf_lanes's tables, (F, 8, N). */
void SFX(hrbf_eval)(int64_t F, int64_t M, int64_t N, const REAL *points, const REAL *soa,
                    const REAL *poly, REAL tiny, REAL *value, REAL *grad, int threads)
{
    enum { L = EVAL_BLOCK };
    const int64_t groups = (M + L - 1) / L;
#pragma omp parallel for schedule(static) num_threads(threads) if (threads > 1)
    for (int64_t fg = 0; fg < F * groups; ++fg) {
        const int64_t f = fg / groups, m0 = (fg % groups) * L;
        const int count = (int)(M - m0 < L ? M - m0 : L);
        const REAL *pts = points + 3 * (f * M + m0), *pl = poly + 4 * f;
        REAL q[3][L] = {{0}}, h[L], hx[L], hy[L], hz[L];
        for (int l = 0; l < count; ++l)
            for (int c = 0; c < 3; ++c) q[c][l] = pts[3 * l + c];
        SFX(hrbf_lanes)(soa + f * 8 * N, N, q[0], q[1], q[2], tiny, h, hx, hy, hz,
                        (1 << (count + 7) / 8) - 1, L);
        for (int l = 0; l < count; ++l) {
            const int64_t at = f * M + m0 + l;
            value[at] = h[l] + pl[0] + pl[1] * q[0][l] + pl[2] * q[1][l] + pl[3] * q[2][l];
            grad[3 * at] = hx[l] + pl[1];
            grad[3 * at + 1] = hy[l] + pl[2];
            grad[3 * at + 2] = hz[l] + pl[3];
        }
    }
}

/* The HRBF centre table soa (F, 8, N) (hrbf_lanes's rows cx, cy, cz, alpha, 3 alpha, 3 beta; the
 * factors of 3 of the r^3 kernel's derivatives multiplied once here instead of per term) of
 * centres (F, N, 3), alpha (F, N), beta (F, N, 3): torchskin._kernels.hrbf_table. */
void SFX(hrbf_pack)(int64_t F, int64_t N, const REAL *centers, const REAL *alpha,
                    const REAL *beta, REAL *soa)
{
    for (int64_t f = 0; f < F; ++f)
        for (int64_t j = 0; j < N; ++j) {
            REAL *s = soa + f * 8 * N + j;
            const int64_t at = f * N + j;
            for (int c = 0; c < 3; ++c) {
                s[c * N] = centers[3 * at + c];
                s[(5 + c) * N] = 3 * beta[3 * at + c];
            }
            s[3 * N] = alpha[at];
            s[4 * N] = 3 * alpha[at];
        }
}

/* hrbf_eval from the coefficients as they are (hrbf_pack's inputs): the table built here saves
 * the tensor operations of a call (a tenth of a 100-centre, 7k-point call). Returns 0, or -1
 * when out of memory. */
int SFX(hrbf_eval_coefficients)(int64_t F, int64_t M, int64_t N, const REAL *points,
                                const REAL *centers, const REAL *alpha, const REAL *beta,
                                const REAL *poly, REAL tiny, REAL *value, REAL *grad,
                                int threads)
{
    REAL *soa = (REAL *)malloc(sizeof(REAL) * (size_t)(8 * F * N + 1));
    if (!soa) return -1;
    SFX(hrbf_pack)(F, N, centers, alpha, beta, soa);
    SFX(hrbf_eval)(F, M, N, points, soa, poly, tiny, value, grad, threads);
    free(soa);
    return 0;
}

static inline SFX(Field) SFX(field_data)(int64_t F, int64_t N, int64_t n, const REAL *params,
                                         const REAL *posed, const int64_t *grid_index,
                                         const REAL *soa, const REAL *poly, const REAL *grids,
                                         REAL hrbf_tiny, REAL tiny)
{
    SFX(Field) fd = {.F = F, .N = N, .n = n, .params = params, .posed = posed,
                     .grid_index = grid_index, .soa = soa, .poly = poly, .grids = grids,
                     .hrbf_tiny = hrbf_tiny, .tiny = tiny};
    return fd;
}

/* Lipschitz bounds of the projection loop (implicit_project), per block of lanes. Between two
 * evaluations at a vertex, field k cannot rise by more than L_k times the distance moved (L_k
 * bounds |grad f_k|: bounds.py, field_lipschitz), so with path_i the distance vertex i has moved
 * in all, bound[i, k] + L_k path_i is an upper bound of f_k at its current point: the value (or
 * window value, or 0 outside the capsule) last seen there, minus L_k times the path then. A
 * field whose bound cannot reach the lane's best value so far is skipped: a vertex converging
 * near one bone evaluates that bone's HRBF and seldom another (on the 20-bone tube of the bench,
 * 8.6 HRBFs per vertex evaluation before, 1.8 now, 2.8 with the lanes that ride along in a
 * block). The result is the max over all fields, as without bounds, as long as each L_k bounds
 * its field's gradient. */
typedef struct {
    const REAL *lipschitz;      /* (F,) L_k of this pose (world units) */
    REAL *bound;                /* (V, F) */
    const int32_t *row;         /* (POINT_BLOCK,) each lane's row of bound, vertex * F (padding
                                 * 0; int32: V F <= MAX_BOUNDS, and one vector gathers them) */
    const REAL *path;           /* (POINT_BLOCK,) path_i (0 for padding) */
    const int32_t *lead;        /* (POINT_BLOCK,) the field that won at the previous evaluation,
                                 * or -1 */
} SFX(Bounds);

/* Whether a block's bounding sphere (centre, spread) misses the bounding sphere of a bone's
 * capsule (its posed row P: middle P[12..14], squared reach P[15]); NaN: it does not. */
ALWAYS_INLINE int SFX(sphere_misses)(const REAL *P, const REAL *centre, REAL spread)
{
    REAL mx = centre[0] - P[12], my = centre[1] - P[13], mz = centre[2] - P[14];
    REAL reach = spread + SQRT(P[15]);
    return mx * mx + my * my + mz * mz > reach * reach;
}

/* One bone k at the lanes where cand_in: the capsule and window, then its HRBF (or grid) where it
 * can still win; merged into best, arg (the winning field) and the gradient b*. With bounds,
 * lanes whose bound cannot reach their best skip the bone, and the bounds are tightened. The
 * callers skip the bones whose capsule sphere misses the block's (sphere_misses) first.
 * Inlined into field_block's two call sites: as a call it cost 5-8% of the loop (21 calls per
 * block on the bench's tube). */
ALWAYS_INLINE void SFX(visit_bone)(const SFX(Field) *fd, const SFX(Bounds) *bd, int64_t b,
                                   int64_t k, int n, const REAL *x, const REAL *y, const REAL *z,
                                   const int32_t *cand_in,
                                   REAL *best, int32_t *arg, REAL *bx, REAL *by, REAL *bz,
                                   int8_t *nan_)
{
    enum { L = POINT_BLOCK };
    const REAL tiny = fd->tiny, htiny = fd->hrbf_tiny;
    const int64_t N = fd->N, nn = fd->n;
    const REAL *P = fd->posed + (b * fd->F + k) * POSED_PARAMS;
    const REAL *p = fd->params + k * FIELD_PARAMS;
    /* the lanes whose bound can reach their best (ties included: the margin covers round-off) */
    REAL ub[L], lk = bd ? bd->lipschitz[k] : 0;
    int32_t cand[L];
    int any = 0;
    if (bd) {
        /* Local copies, and & rather than &&: through bd, or with a branch, GCC kept this
         * loop scalar. */
        const REAL *restrict column = bd->bound + k, *restrict path = bd->path;
        const int32_t *restrict row = bd->row;
        REAL best_[L];
        for (int l = 0; l < L; ++l) best_[l] = best[l];
#pragma omp simd reduction(| : any)
        for (int l = 0; l < L; ++l) {
            REAL moved = lk * path[l];
            REAL u = column[row[l]] + moved;
            int c = (cand_in[l] != 0) & (u + BOUND_MARGIN * (1 + moved) >= best_[l]);  /* NaN: 0 */
            ub[l] = u;
            cand[l] = c;
            any |= c;
        }
    } else {
        for (int l = 0; l < L; ++l) {
            ub[l] = (REAL)INFINITY; cand[l] = cand_in[l];
            any |= cand[l];
        }
    }
    if (!any) return;
    const REAL ax = p[3] - p[0], ay = p[4] - p[1], az = p[5] - p[2];
    /* per-bone reciprocals: the lanes multiply (a division per lane costs 10x a product) */
    const REAL inv_axis2 = 1 / (ax * ax + ay * ay + az * az), inv_span = 1 / (p[8] - p[7]);
    const REAL inv_scale = 1 / p[12], inv_radius = 1 / p[6];
    REAL qx[L], qy[L], qz[L], ux[L], uy[L], uz[L], wv[L], wd[L], dist_[L];
    int32_t need[L], inside[L];
    /* only REAL arrays in this loop: with the int8 masks in it GCC kept it scalar (1.1x) */
#pragma omp simd
    for (int l = 0; l < L; ++l) {
        REAL yx = P[0] * x[l] + P[1] * y[l] + P[2] * z[l] - P[9];
        REAL yy = P[3] * x[l] + P[4] * y[l] + P[5] * z[l] - P[10];
        REAL yz = P[6] * x[l] + P[7] * y[l] + P[8] * z[l] - P[11];
        REAL rel = (yx - p[0]) * ax + (yy - p[1]) * ay + (yz - p[2]) * az;
        REAL t = rel * inv_axis2;
        t = t < 0 ? 0 : (t > 1 ? 1 : t);
        REAL dx = yx - (p[0] + t * ax), dy = yy - (p[1] + t * ay), dz = yz - (p[2] + t * az);
        REAL dist = SQRT(dx * dx + dy * dy + dz * dz);
        REAL inv_dist = 1 / (dist > tiny ? dist : tiny);
        ux[l] = dx * inv_dist; uy[l] = dy * inv_dist; uz[l] = dz * inv_dist;
        REAL u = (dist - p[7]) * inv_span;
        u = u < 0 ? 0 : (u > 1 ? 1 : u);
        wv[l] = 1 - u * u * u * (u * (6 * u - 15) + 10);
        wd[l] = -30 * u * u * (1 - u) * (1 - u) * inv_span;
        dist_[l] = dist;
        qx[l] = (yx - p[9]) * inv_scale; qy[l] = (yy - p[10]) * inv_scale;
        qz[l] = (yz - p[11]) * inv_scale;
    }
    any = 0;
    const REAL outer = p[8];
    const int32_t field = (int32_t)k;
#pragma omp simd reduction(| : any)
    for (int l = 0; l < L; ++l) {
        inside[l] = dist_[l] < outer;
        /* inside, and able to win: a field's value is at most its window value (& rather
         * than &&, which kept the loop scalar) */
        int wins = (wv[l] > best[l]) | ((wv[l] == best[l]) & (field < arg[l]));
        need[l] = cand[l] & inside[l] & wins;
        any |= need[l];
    }
    /* Bounds pass through the exact values: an evaluated one is within p[20] (the rounding of
     * two evaluations, bounds.py) of a later evaluation's, a window value or the 0 outside the
     * capsule (exact) within half that. */
    const REAL rounding = p[20];
    if (bd)  /* what the window says of the lanes that skip the HRBF */
        for (int l = 0; l < n; ++l)
            if (cand[l] && !need[l]) {
                REAL seen = (inside[l] ? wv[l] : 0) + rounding / 2;
                seen = seen < ub[l] ? seen : ub[l];
                bd->bound[bd->row[l] + k] = seen - lk * bd->path[l];
            }
    if (!any) return;
    REAL h[L], hx[L], hy[L], hz[L];
    if (fd->grid_index[k] >= 0) {
        const REAL *table = fd->grids + fd->grid_index[k] * 4 * nn * nn * nn;
#pragma omp simd
        for (int l = 0; l < L; ++l) {
            REAL q[3] = {qx[l], qy[l], qz[l]}, frac[3];
            int64_t cell[3];
            for (int c = 0; c < 3; ++c) {
                REAL u = (q[c] - p[13 + c]) / (p[16 + c] - p[13 + c]);
                u = (u < 0 ? 0 : (u > 1 ? 1 : u)) * (REAL)(nn - 1);
                u = need[l] ? u : 0;              /* lanes not evaluated read node 0 */
                int64_t i = (int64_t)u;
                i = i > nn - 2 ? nn - 2 : i;
                cell[c] = i;
                frac[c] = u - (REAL)i;
            }
            const int64_t base = 4 * ((cell[0] * nn + cell[1]) * nn + cell[2]);
            REAL o0 = 0, o1 = 0, o2 = 0, o3 = 0;
            for (int corner = 0; corner < 8; ++corner) {
                int c0 = (corner >> 2) & 1, c1 = (corner >> 1) & 1, c2 = corner & 1;
                REAL w = (c0 ? frac[0] : 1 - frac[0]) * (c1 ? frac[1] : 1 - frac[1]);
                w = w * (c2 ? frac[2] : 1 - frac[2]);
                const REAL *node = table + base + 4 * ((c0 * nn + c1) * nn + c2);
                o0 = o0 + w * node[0]; o1 = o1 + w * node[1];
                o2 = o2 + w * node[2]; o3 = o3 + w * node[3];
            }
            h[l] = o0; hx[l] = o1; hy[l] = o2; hz[l] = o3;
        }
    } else {
        const REAL *pl = fd->poly + 4 * k;
        int parts = 0;
        for (int l = 0; l < L; ++l) parts |= need[l] ? 1 << (l / 8) : 0;
        SFX(hrbf_lanes)(fd->soa + k * 8 * N, N, qx, qy, qz, htiny, h, hx, hy, hz, parts, L);
#pragma omp simd
        for (int l = 0; l < L; ++l) {
            h[l] += pl[0] + pl[1] * qx[l] + pl[2] * qy[l] + pl[3] * qz[l];
            hx[l] += pl[1]; hy[l] += pl[2]; hz[l] += pl[3];
        }
    }
    REAL val[L];
#pragma omp simd
    for (int l = 0; l < L; ++l) {
        REAL xr = h[l] * p[12] * inv_radius;
        xr = xr < -1 ? -1 : (xr > 1 ? 1 : xr);
        REAL x2 = xr * xr;
        REAL tv = xr * (x2 * (-(REAL)(3.0 / 16.0) * x2 + (REAL)(5.0 / 8.0)) - (REAL)(15.0 / 16.0))
                  + (REAL)0.5;
        REAL td = -(REAL)(15.0 / 16.0) * (1 - x2) * (1 - x2) * inv_radius;
        REAL a = td * wv[l], e = tv * wd[l];
        REAL g0 = a * hx[l] + e * ux[l], g1 = a * hy[l] + e * uy[l], g2 = a * hz[l] + e * uz[l];
        REAL v = tv * wv[l];
        val[l] = v;
        int evaluated = need[l];
        nan_[l] |= evaluated && v != v;
        /* the larger value wins; among equal ones the lower field index, as torch's argmax */
        int take = evaluated && (v > best[l] || (v == best[l] && k < arg[l]));  /* not NaN */
        best[l] = take ? v : best[l];
        arg[l] = take ? (int32_t)k : arg[l];
        bx[l] = take ? P[0] * g0 + P[3] * g1 + P[6] * g2 : bx[l];  /* A^-T grad */
        by[l] = take ? P[1] * g0 + P[4] * g1 + P[7] * g2 : by[l];
        bz[l] = take ? P[2] * g0 + P[5] * g1 + P[8] * g2 : bz[l];
    }
    if (bd)
        for (int l = 0; l < n; ++l)
            if (need[l]) bd->bound[bd->row[l] + k] = val[l] + rounding - lk * bd->path[l];
}

/* The composed field at up to POINT_BLOCK points of pose b at once, the points in SIMD lanes
 * (fields.py _pair_fields, _window, _segment_distance, compact_map; compose.py with every code
 * max). For each bone, the lanes inside its support capsule whose window value can exceed their
 * best value so far evaluate its HRBF or grid (a field's value is at most its window value, so
 * the others cannot win); the larger value wins, and among equal maxima the lowest field index,
 * as torch's argmax, in whatever order the bones are visited. Without bounds the bones are
 * visited in index order; with them (implicit_project), first each lane's previous winner,
 * which usually gives the best value at once, then the others whose bound can reach it. A lane
 * whose point is NaN, or whose evaluated value is NaN, returns NaN. x, y, z (n <= POINT_BLOCK,
 * the rest padding); value, gx, gy, gz out; arg out (the winning field, -1 where every field is
 * 0), or NULL. */
static void SFX(field_block)(const SFX(Field) *fd, const SFX(Bounds) *bd, int64_t b, int n,
                             const REAL *px, const REAL *py, const REAL *pz, REAL *value,
                             REAL *gx, REAL *gy, REAL *gz, int32_t *arg_out)
{
    enum { L = POINT_BLOCK };
    REAL x[L], y[L], z[L], best[L], bx[L], by[L], bz[L];
    int32_t arg[L];
    int8_t nan_[L];
    int32_t cand[L];
    /* the block's bounding sphere (finite points only): bones whose capsule sphere misses it
     * are skipped for the whole block (a 163-joint rig tests each bone once, not per lane) */
    REAL centre[3] = {0, 0, 0}, spread = 0;
    int finite = 0;
    for (int l = 0; l < L; ++l) {
        REAL pad = (REAL)NAN;                       /* padding lanes are never inside */
        x[l] = l < n ? px[l] : pad; y[l] = l < n ? py[l] : pad; z[l] = l < n ? pz[l] : pad;
        nan_[l] = x[l] != x[l] || y[l] != y[l] || z[l] != z[l];
        best[l] = 0; bx[l] = by[l] = bz[l] = 0; arg[l] = -1;
        if (l < n && isfinite(x[l]) && isfinite(y[l]) && isfinite(z[l])) {
            centre[0] += x[l]; centre[1] += y[l]; centre[2] += z[l]; ++finite;
        }
    }
    if (finite) {
        for (int c = 0; c < 3; ++c) centre[c] /= (REAL)finite;
        for (int l = 0; l < n; ++l) {
            if (!(isfinite(x[l]) && isfinite(y[l]) && isfinite(z[l]))) continue;
            REAL ex = x[l] - centre[0], ey = y[l] - centre[1], ez = z[l] - centre[2];
            REAL e2 = ex * ex + ey * ey + ez * ez;
            spread = e2 > spread ? e2 : spread;
        }
        spread = SQRT(spread) * (1 + (REAL)1e-5);   /* round-off of the centroid */
        if (bd) {
            /* the lanes' previous winners first, each once, in index order */
            int32_t leads[L];
            int count = 0;
            for (int l = 0; l < n; ++l) {
                int32_t k = bd->lead[l], j = count;
                if (k < 0) continue;
                while (j > 0 && leads[j - 1] > k) --j;
                if (j > 0 && leads[j - 1] == k) continue;
                memmove(leads + j + 1, leads + j, sizeof(int32_t) * (size_t)(count - j));
                leads[j] = k; ++count;
            }
            for (int j = 0; j < count; ++j) {
                const REAL *P = fd->posed + (b * fd->F + leads[j]) * POSED_PARAMS;
                if (SFX(sphere_misses)(P, centre, spread)) continue;
                for (int l = 0; l < L; ++l) cand[l] = l < n && bd->lead[l] == leads[j];
                SFX(visit_bone)(fd, bd, b, leads[j], n, x, y, z, cand, best, arg, bx, by, bz,
                                nan_);
            }
        }
        const int32_t *lead = bd ? bd->lead : NULL;
        for (int64_t k = 0; k < fd->F; ++k) {
            /* the sphere test before the lanes' candidates are set up (most of a large rig's
             * bones fail it) */
            if (SFX(sphere_misses)(fd->posed + (b * fd->F + k) * POSED_PARAMS, centre, spread))
                continue;
            if (lead)  /* each lane's previous winner was visited above */
                for (int l = 0; l < L; ++l) cand[l] = (l < n) & (lead[l] != (int32_t)k);
            else
                for (int l = 0; l < L; ++l) cand[l] = l < n;
            SFX(visit_bone)(fd, bd, b, k, n, x, y, z, cand, best, arg, bx, by, bz, nan_);
        }
    }
    for (int l = 0; l < n; ++l) {
        value[l] = nan_[l] ? (REAL)NAN : best[l];
        gx[l] = bx[l]; gy[l] = by[l]; gz[l] = bz[l];
        if (arg_out) arg_out[l] = arg[l];
    }
}

/* fields.py, SkinningField._posed_bones, for the kernels: out (B, F, POSED_PARAMS) from the
 * transforms (B, J, 4, 4) of the fields' joints bones (F,): A^-1 (adjugate over determinant, in
 * double), shift = A^-1 t, the posed middle A (s + e) / 2 + t of each bone segment s-e (F, 3
 * each), and the squared reach ((|e - s| / 2 + outer) ||A||, enlarged for round-off) of its
 * capsule's bounding sphere, outer (F,) = b R, with ||A||_2 bounded by the smaller of the
 * Frobenius norm and sqrt of Gershgorin's bound of lambda_max(A^T A). Returns 0, or 1 + the
 * index b F + k of the first singular or non-finite block (the caller raises). */
int64_t SFX(posed_table)(int64_t B, int64_t J, int64_t F, const REAL *transforms,
                         const int64_t *bones, const REAL *start, const REAL *end,
                         const REAL *outer, REAL *out)
{
    for (int64_t b = 0; b < B; ++b)
        for (int64_t k = 0; k < F; ++k) {
            const REAL *T = transforms + 16 * (b * J + bones[k]);
            REAL *o = out + POSED_PARAMS * (b * F + k);
            double a[3][3], t[3], inv[3][3];
            for (int r = 0; r < 3; ++r) {
                for (int c = 0; c < 3; ++c) a[r][c] = T[4 * r + c];
                t[r] = T[4 * r + 3];
            }
            inv[0][0] = a[1][1] * a[2][2] - a[1][2] * a[2][1];
            inv[0][1] = a[0][2] * a[2][1] - a[0][1] * a[2][2];
            inv[0][2] = a[0][1] * a[1][2] - a[0][2] * a[1][1];
            inv[1][0] = a[1][2] * a[2][0] - a[1][0] * a[2][2];
            inv[1][1] = a[0][0] * a[2][2] - a[0][2] * a[2][0];
            inv[1][2] = a[0][2] * a[1][0] - a[0][0] * a[1][2];
            inv[2][0] = a[1][0] * a[2][1] - a[1][1] * a[2][0];
            inv[2][1] = a[0][1] * a[2][0] - a[0][0] * a[2][1];
            inv[2][2] = a[0][0] * a[1][1] - a[0][1] * a[1][0];
            double det = a[0][0] * inv[0][0] + a[0][1] * inv[1][0] + a[0][2] * inv[2][0];
            int bad = !(det != 0) || !isfinite(det);
            double frob = 0, gersh = 0, mid[3], len2 = 0;
            for (int r = 0; r < 3; ++r) {
                double row = 0;
                for (int c = 0; c < 3; ++c) {
                    inv[r][c] /= det;
                    bad |= !isfinite(inv[r][c]);
                    double g = a[0][r] * a[0][c] + a[1][r] * a[1][c] + a[2][r] * a[2][c];
                    row += fabs(g);
                    frob += a[r][c] * a[r][c];
                }
                gersh = row > gersh ? row : gersh;
                mid[r] = 0.5 * ((double)start[3 * k + r] + (double)end[3 * k + r]);
                double e = (double)end[3 * k + r] - (double)start[3 * k + r];
                len2 += e * e;
            }
            if (bad) return 1 + b * F + k;
            for (int r = 0; r < 3; ++r) {
                double shift = 0, middle = t[r];
                for (int c = 0; c < 3; ++c) {
                    o[3 * r + c] = (REAL)inv[r][c];
                    shift += inv[r][c] * t[c];
                    middle += a[r][c] * mid[c];
                }
                o[9 + r] = (REAL)shift;
                o[12 + r] = (REAL)middle;
            }
            double stretch = sqrt(gersh < frob ? gersh : frob);
            double reach = (sqrt(len2) / 2 + (double)outer[k]) * stretch * (1 + 1e-6) + 1e-12;
            o[15] = (REAL)(reach * reach);
        }
    return 0;
}

/* The composed field at points (B, P, 3): value (B, P), grad (B, P, 3). */
void SFX(implicit_field)(int64_t B, int64_t P, int64_t F, int64_t N, int64_t n,
                        const REAL *params, const REAL *posed, const int64_t *grid_index,
                        const REAL *soa, const REAL *poly, const REAL *grids, REAL hrbf_tiny,
                        REAL tiny, const REAL *points, REAL *value, REAL *grad, int threads)
{
    SFX(Field) fd = SFX(field_data)(F, N, n, params, posed, grid_index, soa, poly, grids,
                                    hrbf_tiny, tiny);
    const int64_t groups = (P + POINT_BLOCK - 1) / POINT_BLOCK;
#pragma omp parallel for schedule(dynamic, 4) num_threads(threads) if (threads > 1)
    for (int64_t bg = 0; bg < B * groups; ++bg) {
        const int64_t b = bg / groups, p0 = (bg % groups) * POINT_BLOCK;
        const int count = (int)(P - p0 < POINT_BLOCK ? P - p0 : POINT_BLOCK);
        REAL xs[3][POINT_BLOCK], out[4][POINT_BLOCK];
        const REAL *pts = points + 3 * (b * P + p0);
        for (int l = 0; l < count; ++l)
            for (int c = 0; c < 3; ++c) xs[c][l] = pts[3 * l + c];
        SFX(field_block)(&fd, NULL, b, count, xs[0], xs[1], xs[2], out[0], out[1], out[2],
                          out[3], NULL);
        for (int l = 0; l < count; ++l) {
            value[b * P + p0 + l] = out[0][l];
            for (int c = 0; c < 3; ++c) grad[3 * (b * P + p0 + l) + c] = out[1 + c][l];
        }
    }
}

static inline int SFX(finite3)(const REAL *x)
{
    return isfinite(x[0]) && isfinite(x[1]) && isfinite(x[2]);
}

/* A bound of ||M||_2 for M = A^-1 (row-major, the posed table's first 9 entries): the smaller of
 * the Frobenius norm and sqrt of Gershgorin's bound of lambda_max(M^T M) (exactly 1 for a
 * rotation, where Frobenius gives sqrt 3), enlarged for round-off (fields.py, _posed_bones). */
static inline REAL SFX(inverse_norm_bound)(const REAL *M)
{
    double gram[3][3], frob = 0, gersh = 0;
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
            gram[i][j] = 0;
            for (int r = 0; r < 3; ++r) gram[i][j] += (double)M[3 * r + i] * (double)M[3 * r + j];
        }
    for (int i = 0; i < 3; ++i) {
        double row = fabs(gram[i][0]) + fabs(gram[i][1]) + fabs(gram[i][2]);
        gersh = row > gersh ? row : gersh;
        frob += gram[i][i];
    }
    double bound = frob < gersh ? frob : gersh;
    return (REAL)(sqrt(bound) * (1 + 1e-5));
}

/* The per-pose state of implicit_project's loop that the classification reads and writes. */
typedef struct {
    REAL *vb, *init, *lastb, *previous_direction, *previous_v, *moved, *mu, *direction;
    const REAL *isob, *nb, *limit;
    int8_t *st;
    uint8_t *active;
    REAL divergence, tolerance, min_gradient, tiny, cos_contact, step, exponent;
    int64_t rollback, it;
} SFX(Loop);

/* Classify vertex i after its evaluation (value f, gradient g), roll a contact back, and take
 * the clamped Newton step into moved (projection.py, _loop); 1 while it stays active. */
static inline int SFX(classify)(SFX(Loop) *c, int64_t i, REAL f, const REAL *g)
{
    REAL *x = c->vb + 3 * i;
    REAL residual = c->isob[i] - f, absolute = fabs(residual);
    REAL gsq = g[0] * g[0] + g[1] * g[1] + g[2] * g[2];
    if (c->it == 0) c->init[i] = absolute;
    c->lastb[i] = f;
    int finite = isfinite(f) && SFX(finite3)(g) && SFX(finite3)(x);
    int diverged = !finite || absolute > c->divergence * c->init[i] + c->tolerance;
    int converged = !diverged && absolute < c->tolerance;
    int outside = !diverged && !converged && gsq < c->min_gradient;
    REAL scale = 1 / SQRT(gsq > c->tiny ? gsq : c->tiny), d[3];
    for (int a = 0; a < 3; ++a) d[a] = g[a] * scale;
    const REAL *pd = c->previous_direction + 3 * i;
    int contact = !diverged && !converged && !outside && c->it > 0
                  && d[0] * pd[0] + d[1] * pd[1] + d[2] * pd[2] < c->cos_contact;
    if (converged) c->st[i] = CONVERGED;
    if (contact) c->st[i] = CONTACT;
    if (outside) c->st[i] = OUTSIDE;
    if (diverged) c->st[i] = DIVERGED;
    if (contact && c->rollback == 1) {
        for (int a = 0; a < 3; ++a) x[a] = c->previous_v[3 * i + a];
        c->lastb[i] = (REAL)NAN;
    } else if (contact && c->rollback == 2 && c->nb) {
        const REAL *ni = c->nb + 3 * i;
        REAL before = -(pd[0] * ni[0] + pd[1] * ni[1] + pd[2] * ni[2]);
        REAL after = -(d[0] * ni[0] + d[1] * ni[1] + d[2] * ni[2]);
        if (after < before) {
            for (int a = 0; a < 3; ++a) x[a] = c->previous_v[3 * i + a];
            c->lastb[i] = (REAL)NAN;
        }
    }
    if (converged || contact || outside || diverged) {
        c->active[i] = 0;
        for (int a = 0; a < 3; ++a) c->moved[3 * i + a] = x[a];
        c->mu[i] = 0;
        return 0;
    }
    REAL amount = c->step * residual / (gsq > c->tiny ? gsq : c->tiny), s[3];
    for (int a = 0; a < 3; ++a) s[a] = amount * g[a];
    if (c->limit) {
        REAL length = SQRT(s[0] * s[0] + s[1] * s[1] + s[2] * s[2]);
        if (length > c->limit[i]) {
            REAL shrink = c->limit[i] / (length > c->tiny ? length : c->tiny);
            for (int a = 0; a < 3; ++a) s[a] = s[a] * shrink;
        }
    }
    for (int a = 0; a < 3; ++a) {
        c->moved[3 * i + a] = x[a] + s[a];
        c->direction[3 * i + a] = d[a];
    }
    REAL keep = 1 - absolute;
    keep = keep < 0 ? 0 : (keep > 1 ? 1 : keep);
    REAL k2 = keep * keep;                   /* the default exponent 4: no pow call */
    REAL m = 1 - (c->exponent == 4 ? k2 * k2 : POW(keep, c->exponent));
    c->mu[i] = m < 0 ? 0 : (m > 1 ? 1 : m);
    return 1;
}

/* projection.py, project_to_iso: the iteration loop, in place on v (B, V, 3). iso (B, V);
 * normals (B, V, 3) or NULL; max_step (B, V) or NULL; rings as compressed rows, vertex i's
 * neighbours neighbours[offsets[i] .. offsets[i + 1]) with their ring weights (offsets (V + 1)
 * int64; the padded (V, M) rings stream M entries per vertex: 30k vertices with caps of valence
 * 76 read 28 MB per iteration), relaxable (V,) uint8, or offsets NULL. The field is evaluated
 * POINT_BLOCK active vertices at a time. Writes status (B, V) int8,
 * initial residual (B, V), the field value each vertex had at its last evaluation (B, V), NaN
 * where a rollback moved it since, and the iterations run per pose (B,). Returns 0, or -1 when
 * out of memory. */
int SFX(implicit_project)(int64_t B, int64_t V, int64_t F, int64_t N, int64_t n,
                          const REAL *params, const REAL *posed, const int64_t *grid_index,
                          const REAL *soa, const REAL *poly, const REAL *grids, REAL hrbf_tiny,
                          REAL *v, const REAL *iso, const REAL *normals, const REAL *max_step,
                          const int64_t *offsets, const int64_t *neighbours,
                          const REAL *ring_weights, const uint8_t *relaxable,
                          const double *options,
                          const int64_t *flags, int8_t *status, REAL *initial, REAL *last,
                          int64_t *done, int threads)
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
    const int relax = flags[FLAG_RELAX] && offsets != NULL;
    REAL *work = (REAL *)malloc(sizeof(REAL) * (size_t)(17 * V + F + 1));
    uint8_t *active = (uint8_t *)malloc((size_t)V + 1);
    int64_t *listed = (int64_t *)malloc(sizeof(int64_t) * (size_t)(2 * V + F + 3));
    int32_t *lead = (int32_t *)malloc(sizeof(int32_t) * (size_t)(V + 1));
    /* the Lipschitz bounds (field_block), (V, F); without them (a huge rig, or no memory for
     * them) every evaluation visits every field as before, with the same result */
    REAL *bound = flags[FLAG_BOUNDS] && (size_t)V * (size_t)F <= MAX_BOUNDS
                      ? (REAL *)malloc(sizeof(REAL) * ((size_t)V * (size_t)F + 1)) : NULL;
    if (!work || !active || !listed || !lead) {
        free(work); free(active); free(listed); free(lead); free(bound);
        return -1;
    }
    REAL *moved = work, *direction = work + 3 * V, *previous_direction = work + 6 * V;
    REAL *previous_v = work + 9 * V, *mu = work + 12 * V;
    REAL *path = work + 13 * V, *last_x = work + 14 * V, *lipschitz = work + 17 * V;
    int64_t *order = listed + V, *bucket = listed + 2 * V;  /* bucket: F + 2 counters */
    for (int64_t b = 0; b < B; ++b) {
        REAL *vb = v + 3 * b * V;
        const REAL *isob = iso + b * V, *nb = normals ? normals + 3 * b * V : NULL;
        const REAL *limit = max_step ? max_step + b * V : NULL;
        int8_t *st = status + b * V;
        REAL *init = initial + b * V, *lastb = last + b * V;
        SFX(Loop) loop = {.vb = vb, .init = init, .lastb = lastb,
                          .previous_direction = previous_direction, .previous_v = previous_v,
                          .moved = moved, .mu = mu, .direction = direction, .isob = isob,
                          .nb = nb, .limit = limit, .st = st, .active = active,
                          .divergence = divergence, .tolerance = tolerance,
                          .min_gradient = min_gradient, .tiny = tiny, .cos_contact = cos_contact,
                          .step = step, .exponent = exponent, .rollback = rollback, .it = 0};
        for (int64_t i = 0; i < V; ++i) {
            active[i] = 1; st[i] = MAX_ITERATIONS;
            for (int c = 0; c < 3; ++c) {
                previous_direction[3 * i + c] = 0;
                previous_v[3 * i + c] = vb[3 * i + c];
                last_x[3 * i + c] = vb[3 * i + c];
            }
            path[i] = 0; lead[i] = -1;
        }
        if (bound) {
            for (int64_t e = 0; e < V * F; ++e) bound[e] = (REAL)INFINITY;  /* never seen */
            for (int64_t k = 0; k < F; ++k)
                lipschitz[k] = params[k * FIELD_PARAMS + 19]
                               * SFX(inverse_norm_bound)(posed + (b * F + k) * POSED_PARAMS);
        }
        done[b] = 0;
        /* The active vertices, in order: every pass below visits only them (a frozen vertex's
         * position and `moved` entry stay as it left them), so the late iterations, when a few
         * stragglers are left, cost little (30k vertices: relaxation 33 -> a few ms). */
        int64_t count = V;
        for (int64_t i = 0; i < V; ++i) listed[i] = i;
        for (int64_t it = 0; it <= iterations; ++it) {
            int any = 0;
            loop.it = it;
            /* The field at the active vertices, POINT_BLOCK of them at a time, grouped by the
             * field that won at their previous evaluation (a counting sort, stable: within a
             * group the vertices keep their mesh order), so that a block's lanes mostly share
             * the bones they need. */
            const int64_t *visit = listed;
            if (bound && it > 0) {
                for (int64_t k = 0; k < F + 2; ++k) bucket[k] = 0;
                for (int64_t t = 0; t < count; ++t) ++bucket[lead[listed[t]] + 2];
                for (int64_t k = 1; k < F + 2; ++k) bucket[k] += bucket[k - 1];
                for (int64_t t = 0; t < count; ++t) order[bucket[lead[listed[t]] + 1]++] = listed[t];
                visit = order;
            }
            /* ... then each one classified and stepped (classify) by the thread that evaluated
             * it: one pass and one barrier less per iteration */
            const int64_t groups = (count + POINT_BLOCK - 1) / POINT_BLOCK;
#pragma omp parallel for schedule(dynamic, 4) reduction(|| : any) num_threads(threads) \
    if (threads > 1 && count >= SERIAL_TAIL)
            for (int64_t group = 0; group < groups; ++group) {
                const int64_t first = group * POINT_BLOCK;
                const int m = (int)(count - first < POINT_BLOCK ? count - first : POINT_BLOCK);
                REAL xs[3][POINT_BLOCK], out[4][POINT_BLOCK], lane_path[POINT_BLOCK] = {0};
                int64_t ids[POINT_BLOCK];
                int32_t rows[POINT_BLOCK] = {0};
                int32_t leads[POINT_BLOCK], won[POINT_BLOCK];
                for (int l = 0; l < m; ++l) {
                    const int64_t i = visit[first + l];
                    REAL *seen = last_x + 3 * i, step2 = 0;
                    for (int c = 0; c < 3; ++c) {
                        xs[c][l] = vb[3 * i + c];
                        step2 += (xs[c][l] - seen[c]) * (xs[c][l] - seen[c]);
                        seen[c] = xs[c][l];
                    }
                    path[i] += SQRT(step2);   /* any move: a step, relaxation, a rollback */
                    ids[l] = i; rows[l] = (int32_t)(i * F); lane_path[l] = path[i]; leads[l] = lead[i];
                }
                for (int l = m; l < POINT_BLOCK; ++l) leads[l] = -1;
                SFX(Bounds) bd = {.lipschitz = lipschitz, .bound = bound, .row = rows,
                                  .path = lane_path, .lead = leads};
                SFX(field_block)(&fd, bound ? &bd : NULL, b, m, xs[0], xs[1], xs[2], out[0],
                                 out[1], out[2], out[3], won);
                for (int l = 0; l < m; ++l) {
                    const REAL g[3] = {out[1][l], out[2][l], out[3][l]};
                    lead[ids[l]] = won[l];
                    any |= SFX(classify)(&loop, ids[l], out[0][l], g);
                }
            }
            if (it == iterations || !any) break;
            done[b] = it + 1;
            /* Jacobi tangential relaxation from the stepped mesh (mesh_ops.relax_tangential). */
#pragma omp parallel for schedule(static) num_threads(threads) \
    if (threads > 1 && count >= SERIAL_TAIL)
            for (int64_t t = 0; t < count; ++t) {
                const int64_t i = listed[t];
                if (!active[i]) continue;
                REAL *x = vb + 3 * i;
                const REAL *mi = moved + 3 * i, *d = direction + 3 * i;
                for (int c = 0; c < 3; ++c) previous_v[3 * i + c] = x[c];
                if (relax && relaxable[i]) {
                    REAL sum[3] = {0, 0, 0};
                    for (int64_t e = offsets[i]; e < offsets[i + 1]; ++e) {
                        const REAL *q = moved + 3 * neighbours[e];
                        REAL o[3] = {q[0] - mi[0], q[1] - mi[1], q[2] - mi[2]};
                        REAL along = o[0] * d[0] + o[1] * d[1] + o[2] * d[2];
                        REAL w = ring_weights[e];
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
            int64_t kept = 0;
            for (int64_t t = 0; t < count; ++t)
                if (active[listed[t]]) listed[kept++] = listed[t];
            count = kept;
        }
    }
    free(work);
    free(active);
    free(listed);
    free(lead);
    free(bound);
    return 0;
}

/* mesh_ops.py, smooth_contacts: the contact indicator (B, V) diffused `diffusion` times over the
 * rings (b_i <- (b_i + sum_ring b_j) / (1 + valence_i)), then `passes` moves of each relaxable,
 * unfrozen vertex towards its ring centroid by its band value, in place on v (B, V, 3); the
 * band is written to band (B, V). Rings as compressed rows (implicit_project's: the padded rows
 * of the 30k tube, caps of valence 76, cost 1.5 ms a frame). frozen (B, V) uint8 or NULL.
 * Returns 0, or -1 when out of memory. */
int SFX(smooth_contacts)(int64_t B, int64_t V, REAL *v, const REAL *contact,
                         const int64_t *offsets, const int64_t *neighbours,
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
                for (int64_t e = offsets[i]; e < offsets[i + 1]; ++e) total += bb[neighbours[e]];
                other[i] = (bb[i] + total) / (1 + (REAL)(offsets[i + 1] - offsets[i]));
            }
            memcpy(bb, other, sizeof(REAL) * (size_t)V);
        }
        for (int64_t pass = 0; pass < passes; ++pass) {
#pragma omp parallel for schedule(static) num_threads(threads) if (threads > 1)
            for (int64_t i = 0; i < V; ++i) {
                const int64_t valence = offsets[i + 1] - offsets[i];
                REAL amount = (relaxable[i] && !(fb && fb[i])) ? bb[i] : 0;
                for (int c = 0; c < 3; ++c) {
                    REAL total = 0;
                    for (int64_t e = offsets[i]; e < offsets[i + 1]; ++e)
                        total += vb[3 * neighbours[e] + c];
                    REAL average = valence > 0 ? total / (REAL)valence : vb[3 * i + c];
                    moved[3 * i + c] = vb[3 * i + c] + amount * (average - vb[3 * i + c]);
                }
            }
            memcpy(vb, moved, sizeof(REAL) * (size_t)(3 * V));
        }
    }
    free(work);
    return 0;
}

/* projection.py, project_to_iso after its loop, for the fused path, in place on the loop's
 * result v (B, V, 3): the flagged vertices (status OUTSIDE or DIVERGED) take their fallback
 * position (B, V, 3); with rings (offsets not NULL) and passes > 0 the contact band is smoothed
 * (smooth_contacts, the flagged vertices frozen), a non-finite smoothed coordinate keeping its
 * value; the field is evaluated again only at the vertices that moved since their last
 * evaluation (last (B, V) NaN, flagged, or smoothed), elsewhere last is their value; residual
 * (B, V) = |iso - f|, inf where f is not finite; band (B, V), 0 without smoothing. The dozen
 * tensor operations and two calls this replaces took about 1.3 ms of a 7k-vertex frame.
 * Returns 0, or -1 when out of memory. */
int SFX(implicit_finish)(int64_t B, int64_t V, int64_t F, int64_t N, int64_t n,
                         const REAL *params, const REAL *posed, const int64_t *grid_index,
                         const REAL *soa, const REAL *poly, const REAL *grids, REAL hrbf_tiny,
                         REAL tiny, REAL *v, const REAL *fallback, const int8_t *status,
                         const REAL *iso, const REAL *last, const int64_t *offsets,
                         const int64_t *neighbours, const uint8_t *relaxable, int64_t diffusion,
                         int64_t passes, REAL *band, REAL *residual, int threads)
{
    SFX(Field) fd = SFX(field_data)(F, N, n, params, posed, grid_index, soa, poly, grids,
                                    hrbf_tiny, tiny);
    const int smooth = offsets != NULL && passes > 0;
    REAL *work = (REAL *)malloc(sizeof(REAL) * (size_t)(8 * V + 1));
    uint8_t *frozen = (uint8_t *)malloc((size_t)V + 1);
    int64_t *stale = (int64_t *)malloc(sizeof(int64_t) * (size_t)(V + 1));
    if (!work || !frozen || !stale) {
        free(work); free(frozen); free(stale);
        return -1;
    }
    REAL *evaluated = work, *smoothed = work + 3 * V, *contact = work + 6 * V;
    REAL *fresh = work + 7 * V;  /* the field at the stale vertices, in their order */
    for (int64_t b = 0; b < B; ++b) {
        REAL *vb = v + 3 * b * V, *bb = band + b * V, *rb = residual + b * V;
        const REAL *fb = fallback + 3 * b * V, *lb = last + b * V, *ib = iso + b * V;
        const int8_t *st = status + b * V;
        for (int64_t i = 0; i < V; ++i) {
            frozen[i] = st[i] >= OUTSIDE;
            contact[i] = st[i] == CONTACT;
            for (int c = 0; c < 3; ++c) {
                evaluated[3 * i + c] = vb[3 * i + c];
                if (frozen[i]) vb[3 * i + c] = fb[3 * i + c];
            }
        }
        if (smooth) {
            memcpy(smoothed, vb, sizeof(REAL) * (size_t)(3 * V));
            if (SFX(smooth_contacts)(1, V, smoothed, contact, offsets, neighbours, relaxable,
                                     frozen, diffusion, passes, bb, threads) != 0) {
                free(work); free(frozen); free(stale);
                return -1;
            }
            for (int64_t e = 0; e < 3 * V; ++e)
                if (isfinite(smoothed[e])) vb[e] = smoothed[e];
        } else {
            for (int64_t i = 0; i < V; ++i) bb[i] = 0;
        }
        int64_t count = 0;
        for (int64_t i = 0; i < V; ++i) {
            int moved = vb[3 * i] != evaluated[3 * i] || vb[3 * i + 1] != evaluated[3 * i + 1]
                        || vb[3 * i + 2] != evaluated[3 * i + 2];  /* NaN: moved */
            if (lb[i] != lb[i] || frozen[i] || moved) stale[count++] = i;
        }
        const int64_t groups = (count + POINT_BLOCK - 1) / POINT_BLOCK;
#pragma omp parallel for schedule(dynamic, 4) num_threads(threads) \
    if (threads > 1 && count >= SERIAL_TAIL)
        for (int64_t group = 0; group < groups; ++group) {
            const int64_t first = group * POINT_BLOCK;
            const int m = (int)(count - first < POINT_BLOCK ? count - first : POINT_BLOCK);
            REAL xs[3][POINT_BLOCK], out[4][POINT_BLOCK];
            for (int l = 0; l < m; ++l)
                for (int c = 0; c < 3; ++c) xs[c][l] = vb[3 * stale[first + l] + c];
            SFX(field_block)(&fd, NULL, b, m, xs[0], xs[1], xs[2], out[0], out[1], out[2],
                             out[3], NULL);
            for (int l = 0; l < m; ++l) fresh[first + l] = out[0][l];
        }
        for (int64_t i = 0; i < V; ++i) rb[i] = lb[i];
        for (int64_t t = 0; t < count; ++t) rb[stale[t]] = fresh[t];
        for (int64_t i = 0; i < V; ++i)
            rb[i] = isfinite(rb[i]) ? fabs(ib[i] - rb[i]) : (REAL)INFINITY;
    }
    free(work);
    free(frozen);
    free(stale);
    return 0;
}
