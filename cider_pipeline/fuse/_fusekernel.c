/* Compiled kernels of fusion (cider_pipeline/fuse/consistency.py): its per-pixel work without
 * numpy's temporaries.  Built by setup.py as an optional extension and loaded with ctypes
 * (cider_pipeline/fuse/kernel.py); ctypes releases the GIL, so views and blocks run in threads.
 * No Python headers are needed.
 *
 * Each function is the numpy code it replaces, operation by operation and in the same order
 * (sums left to right, no fused multiply-adds: built with -ffp-contract=off), so its results
 * are the same as the numpy path's, bit for bit (tests/fuse/test_fuse_kernel.py):
 *   cider_backproject       consistency._Views._fill (consistency._backproject)
 *   cider_normals           geometry.normals_from_depth(..., fallback_to_ray=True, pixels=...)
 *                           rotated to the world frame as in consistency._Views.normals_at
 *   cider_consistent_pairs  consistency._consistent_pairs
 *   cider_collect           a reference's counts, kept points and contributions in consistency.fuse_views
 *   cider_point_sums        the per-point sums at the end of consistency.fuse_views
 *   cider_finish            the points, normals and colours from those sums
 *   cider_free_space        the points a view sees through, in consistency._in_free_space
 *
 * The table (consistency._Views): XN is (total, 6) float64, a pixel's world point x, y, z and world
 * normal nx, ny, nz side by side, so that a gathered pixel is one cache line (the check alone
 * measured no faster for it than with six separate rows, docs/BENCHMARKS.md); valid is (total)
 * bool; pixel `total - 1` is the sentinel (never valid, XN = 0). */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#ifndef PREFETCH
#define PREFETCH 16 /* pairs ahead */
#endif

#if defined(_WIN32)
#define CIDER_EXPORT __declspec(dllexport)
#else
#define CIDER_EXPORT __attribute__((visibility("default")))
#endif

/* World points of the valid pixels of one view (H x W, starting at `a` in the tables):
 * c_i = (Ki[i][0] u + Ki[i][1] v + Ki[i][2]) d - t_i, X_j = sum_i c_i R[i][j], at pixel centres
 * (u, v) = (col + 0.5, row + 0.5).  Ki = K^-1 (3x3), R (3x3), t (3), row-major. */
CIDER_EXPORT void cider_backproject(const float *depth, const uint8_t *valid, int64_t h, int64_t w,
                                    const double *Ki, const double *R, const double *t,
                                    double *XN, int64_t a)
{
    for (int64_t r = 0; r < h; r++) {
        const double v = (double)r + 0.5;
        for (int64_t col = 0; col < w; col++) {
            const int64_t f = r * w + col;
            if (!valid[f])
                continue;
            const double u = (double)col + 0.5, d = (double)depth[f];
            double c[3];
            for (int i = 0; i < 3; i++)
                c[i] = (Ki[3 * i] * u + Ki[3 * i + 1] * v + Ki[3 * i + 2]) * d - t[i];
            for (int j = 0; j < 3; j++)
                XN[6 * (a + f) + j] = c[0] * R[j] + c[1] * R[3 + j] + c[2] * R[6 + j];
        }
    }
}

/* The camera-frame point of pixel (r, c) as geometry.depth_to_camera_points computes it, and
 * whether it has a depth; outside the map: 0 and no depth (the padding of normals_from_depth). */
static inline int point_at(const float *depth, int64_t h, int64_t w, const double *kin,
                           int64_t r, int64_t c, double p[3])
{
    if (r < 0 || r >= h || c < 0 || c >= w) {
        p[0] = p[1] = p[2] = 0.0;
        return 0;
    }
    const double d = (double)depth[r * w + c], u = (double)c + 0.5, v = (double)r + 0.5;
    p[0] = (kin[0] * u + kin[1] * v + kin[2]) * d;
    p[1] = (kin[3] * v + kin[4]) * d;
    p[2] = d;
    return isfinite(d) && d > 0;
}

/* One direction of normals_from_depth's diff(): the difference to the neighbours at (dr, dc)
 * and (-dr, -dc), central where both are usable, else one-sided; returns whether either is. */
static inline int diff_at(const float *depth, int64_t h, int64_t w, const double *kin, double edge,
                          int64_t r, int64_t c, int64_t dr, int64_t dc, const double p[3], int valid,
                          double out[3])
{
    double qf[3], qb[3];
    int ok_f = point_at(depth, h, w, kin, r + dr, c + dc, qf) & valid;
    int ok_b = point_at(depth, h, w, kin, r - dr, c - dc, qb) & valid;
    ok_f = ok_f && fabs(qf[2] - p[2]) <= edge * p[2];
    ok_b = ok_b && fabs(qb[2] - p[2]) <= edge * p[2];
    for (int i = 0; i < 3; i++) {
        const double f = (qf[i] - p[i]) * 1.0, b = (qb[i] - p[i]) * -1.0;
        out[i] = (ok_f && ok_b) ? f + b : (ok_f ? f : b);
    }
    return ok_f || ok_b;
}

/* Normals of the pixels `flat` (n flat indices) of one view, written to XN at a + flat in the
 * world frame: normals_from_depth(depth, K, edge, fallback_to_ray=True) (central differences,
 * one-sided at holes and across depth edges, facing the camera, else the ray toward it),
 * rounded to float32 as it returns them, then n_w[j] = sum_i n[i] R[i][j].  kin = (Ki00, Ki01,
 * Ki02, Ki11, Ki12) of K^-1. */
CIDER_EXPORT void cider_normals(const float *depth, int64_t h, int64_t w, const double *kin, double edge,
                                const int64_t *flat, int64_t n, const double *R,
                                double *XN, int64_t a)
{
    for (int64_t k = 0; k < n; k++) {
        const int64_t f = flat[k], r = f / w, c = f % w;
        double p[3], ax[3], bx[3], nn[3];
        const int valid = point_at(depth, h, w, kin, r, c, p);
        const int okx = diff_at(depth, h, w, kin, edge, r, c, 0, 1, p, valid, ax);
        const int oky = diff_at(depth, h, w, kin, edge, r, c, 1, 0, p, valid, bx);
        nn[0] = ax[1] * bx[2] - ax[2] * bx[1];
        nn[1] = ax[2] * bx[0] - ax[0] * bx[2];
        nn[2] = ax[0] * bx[1] - ax[1] * bx[0];
        const double norm = sqrt(nn[0] * nn[0] + nn[1] * nn[1] + nn[2] * nn[2]);
        const int ok = okx && oky && valid && norm > 1e-300;
        const double div = norm > 1e-300 ? norm : 1e-300;
        for (int i = 0; i < 3; i++)
            nn[i] = ok ? nn[i] / div : 0.0;
        if (nn[0] * p[0] + nn[1] * p[1] + nn[2] * p[2] > 0)
            for (int i = 0; i < 3; i++)
                nn[i] = -nn[i];
        if (valid && !ok) {
            double dist = sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2]);
            dist = dist > 1e-300 ? dist : 1e-300;
            for (int i = 0; i < 3; i++)
                nn[i] = -p[i] / dist;
        }
        float n32[3];
        for (int i = 0; i < 3; i++)
            n32[i] = valid ? (float)nn[i] : 0.0f;
        for (int j = 0; j < 3; j++)
            XN[6 * (a + f) + 3 + j] = (double)n32[0] * R[j] + (double)n32[1] * R[3 + j] + (double)n32[2] * R[6 + j];
    }
}

/* The consistent (candidate, global source pixel) pairs of the reference candidates `flat_r`
 * (n flat pixels of the reference, which starts at `a` and is W wide; depth_r its depth map),
 * against m sources: P (m, 3, 4) row-major [K R | K t], Ws, Hs, offs (m).  Pr: the reference's
 * [K R | K t].  With use_normal, the normals' cosine must also reach min_cos_normal.
 *
 * Ordered by source, then candidate, as the numpy path orders them.  The caller gives room for m * n of each; returns the number of pairs. */
CIDER_EXPORT int64_t cider_consistent_pairs(
    const double *XN, const uint8_t *valid, int64_t total, int64_t m, const double *P, const double *Ws, const double *Hs, const double *offs,
    const double *Pr, const int64_t *flat_r, int64_t n, int64_t a, int64_t W,
    const float *depth_r, double max_reproj_error_sq, double max_rel_depth_diff,
    int use_normal, double min_cos_normal, int64_t *cand_out, int64_t *gs_out)
{
    const int64_t sentinel = total - 1;
    /* per candidate, once (not per source): its point, normal, pixel centre and depth, in
     * contiguous arrays, so that the projection loop below has no indirect loads */
    const int64_t nn = n > 0 ? n : 1;
    double *buf = malloc(10 * (size_t)nn * sizeof(double));
    int64_t *idx = malloc(2 * (size_t)nn * sizeof(int64_t));
    if (!buf || !idx) {
        free(buf);
        free(idx);
        return -1;
    }
    double *cx = buf, *cy = buf + nn, *cz = buf + 2 * nn, *ur = buf + 3 * nn, *vr = buf + 4 * nn,
           *dr = buf + 5 * nn, *gd = buf + 6 * nn, *cn = buf + 7 * nn;  /* cn: 3 per candidate */
    int64_t *gi = idx + nn;
    for (int64_t c = 0; c < n; c++) {
        const int64_t f = flat_r[c];
        const double *q = XN + 6 * (a + f);
        cx[c] = q[0], cy[c] = q[1], cz[c] = q[2];
        cn[3 * c] = q[3], cn[3 * c + 1] = q[4], cn[3 * c + 2] = q[5];
        ur[c] = (double)(f % W) + 0.5;
        vr[c] = (double)(f / W) + 0.5;
        dr[c] = (double)depth_r[f];
    }
    int64_t k = 0;
    /* By source, then candidate: one source's pixels at a time stay in the cache.  Three passes
     * per source: the projections (no indirect loads, so that the compiler can vectorise them),
     * the pairs whose source pixel is valid, and the checks of those, whose loads of the source
     * pixels (the cost of this function: random reads) are prefetched ahead.  Branch-free: the
     * pairs are compacted by advancing a count by the outcome. */
    for (int64_t s = 0; s < m; s++) {
        const double *p = P + 12 * s, w = Ws[s], h = Hs[s], off = offs[s], sen = (double)sentinel;
        for (int64_t c = 0; c < n; c++) {
            const double x = cx[c], y = cy[c], z = cz[c];
            const double zs = p[8] * x + p[9] * y + p[10] * z + p[11], izs = 1.0 / zs;
            const double us = (p[0] * x + p[1] * y + p[2] * z + p[3]) * izs;
            const double vs = (p[4] * x + p[5] * y + p[6] * z + p[7]) * izs;
            /* floor(us) in [0, W) is us in [0, W) (W whole), and there floor is the truncation;
             * clamped first, so that the conversion to int32 is defined everywhere (NaN: -1) */
            const int inside = (zs > 0) & (us >= 0) & (us < w) & (vs >= 0) & (vs < h);
            double uc = us > -1.0 ? us : -1.0, vc = vs > -1.0 ? vs : -1.0;
            uc = uc < w ? uc : w;
            vc = vc < h ? vc : h;
            const double flat_s = (double)(int32_t)vc * w + (double)(int32_t)uc + off;
            gd[c] = inside ? flat_s : sen;
        }
        int64_t k1 = 0;
        for (int64_t c = 0; c < n; c++) {
            const int64_t g = (int64_t)gd[c];
            idx[k1] = c;
            gi[k1] = g;
            k1 += valid[g];
        }
        for (int64_t i = 0; i < k1; i++) {
#if defined(__GNUC__)
            if (i + PREFETCH < k1)
                __builtin_prefetch(XN + 6 * gi[i + PREFETCH]);
#endif
            const int64_t c = idx[i], g = gi[i];
            const double *o = XN + 6 * g, xs = o[0], ys = o[1], zt = o[2];
            const double zb = Pr[8] * xs + Pr[9] * ys + Pr[10] * zt + Pr[11], izb = 1.0 / zb;
            const double du = (Pr[0] * xs + Pr[1] * ys + Pr[2] * zt + Pr[3]) * izb - ur[c];
            const double dv = (Pr[4] * xs + Pr[5] * ys + Pr[6] * zt + Pr[7]) * izb - vr[c];
            const double d = dr[c];
            int ok = (du * du + dv * dv < max_reproj_error_sq) & (fabs(zb - d) < max_rel_depth_diff * d);
            if (use_normal)
                ok &= cn[3 * c] * o[3] + cn[3 * c + 1] * o[4] + cn[3 * c + 2] * o[5] >= min_cos_normal;
            cand_out[k] = c;
            gs_out[k] = g;
            k += ok;
        }
    }
    free(buf);
    free(idx);
    return k;
}

/* Per point, the sums of its contributions' positions, normals and colours, in the order of
 * the contributions (numpy's bincount with weights adds in that order too, so the sums are
 * the same): contribution i adds pixel pix[i] to point pt[i].  colors: uint8, channel ch of
 * pixel g at g * px_stride + ch * ch_stride.  sums: (P, 9) float64, zeroed by the caller:
 * x, y, z, nx, ny, nz, r, g, b. */
CIDER_EXPORT void cider_point_sums(const int64_t *pt, const int64_t *pix, int64_t n, const double *XN,
                                   const uint8_t *colors, int64_t px_stride, int64_t ch_stride,
                                   double *sums)
{
    for (int64_t i = 0; i < n; i++) {
        const double *o = XN + 6 * pix[i];
        const uint8_t *c = colors + pix[i] * px_stride;
        double *out = sums + 9 * pt[i];
        for (int j = 0; j < 6; j++)
            out[j] += o[j];
        for (int j = 0; j < 3; j++)
            out[6 + j] += (double)c[j * ch_stride];
    }
}

/* One reference's bookkeeping after the check (the numpy code of consistency.fuse_views): its N
 * candidates' counts (1 + their consistent pairs), the kept ones (count >= min_views) ranked
 * in order, and their contributions: the kept candidates' pixels g_r first, then the kept pairs'
 * source pixels in the pairs' order, each with its point (pt_base + rank).  With dedup, every
 * contributing pixel is marked used.  counts_out: the kept candidates' counts (room for N);
 * pix_out, pt_out: room for N + npairs each; rank: scratch for N.  Returns the number of
 * contributions; *nk the number of kept candidates. */
CIDER_EXPORT int64_t cider_collect(const int64_t *cand, const int64_t *g_s, int64_t npairs, int64_t N,
                                   const int64_t *g_r, int64_t min_views, int64_t pt_base, int dedup,
                                   uint8_t *used, int64_t *rank, int32_t *counts_out,
                                   int64_t *pix_out, int64_t *pt_out, int64_t *nk)
{
    for (int64_t c = 0; c < N; c++)
        rank[c] = 1;
    for (int64_t i = 0; i < npairs; i++)
        rank[cand[i]]++;
    int64_t kept = 0, j = 0;
    for (int64_t c = 0; c < N; c++) {
        const int64_t count = rank[c];
        if (count >= min_views) {
            counts_out[kept] = (int32_t)count;
            pix_out[j] = g_r[c];
            pt_out[j++] = pt_base + kept;
            rank[c] = kept++;
        } else {
            rank[c] = -1;
        }
    }
    for (int64_t i = 0; i < npairs; i++) {
        const int64_t r = rank[cand[i]];
        if (r >= 0) {
            pix_out[j] = g_s[i];
            pt_out[j++] = pt_base + r;
        }
    }
    if (dedup)
        for (int64_t i = 0; i < j; i++)
            used[pix_out[i]] = 1;
    *nk = kept;
    return j;
}

/* The fused points from their sums (cider_point_sums) and counts, as consistency.fuse_views computes
 * them: the mean position and colour (rounded half to even, clipped to 0-255) and the
 * normalised normal sum, in float32 / uint8. */
CIDER_EXPORT void cider_finish(const double *sums, const int32_t *counts, int64_t P,
                               float *points, float *normals, uint8_t *colors)
{
    for (int64_t i = 0; i < P; i++) {
        const double *s = sums + 9 * i, k = (double)counts[i];
        for (int j = 0; j < 3; j++)
            points[3 * i + j] = (float)(s[j] / k);
        double norm = sqrt(s[3] * s[3] + s[4] * s[4] + s[5] * s[5]);
        norm = norm > 0 ? norm : 1.0;
        for (int j = 0; j < 3; j++)
            normals[3 * i + j] = (float)(s[3 + j] / norm);
        for (int j = 0; j < 3; j++) {
            double c = rint(s[6 + j] / k);
            c = c < 0 ? 0 : (c > 255 ? 255 : c);
            colors[3 * i + j] = (uint8_t)c;
        }
    }
}

/* The free-space check of one view (consistency._in_free_space): of the n points X (n x 3, row-major),
 * those that project (P: the view's 3x4 [K R | K t], row-major) onto a pixel of the w x h image
 * whose `limit` (the depth a point must be below to be seen through; 0 where the pixel is not
 * valid) they are below.  Their indices, ascending, into out (room for n); returns how many. */
CIDER_EXPORT int64_t cider_free_space(const double *X, int64_t n, const double *P, const double *limit,
                                      int64_t w, int64_t h, int64_t *out)
{
    const double W = (double)w, H = (double)h;
    int64_t k = 0;
    for (int64_t i = 0; i < n; i++) {
        const double x = X[3 * i], y = X[3 * i + 1], z = X[3 * i + 2];
        const double zs = P[8] * x + P[9] * y + P[10] * z + P[11], izs = 1.0 / zs;
        const double us = floor((P[0] * x + P[1] * y + P[2] * z + P[3]) * izs);
        const double vs = floor((P[4] * x + P[5] * y + P[6] * z + P[7]) * izs);
        if (!((zs > 0) & (us >= 0) & (us < W) & (vs >= 0) & (vs < H)))
            continue;
        const int64_t f = (int64_t)vs * w + (int64_t)us;
        out[k] = i;
        k += zs < limit[f];
    }
    return k;
}

/* The interface's version: kernel.py refuses a build of another version (a stale build
 * beside a changed source); raise it with any change of the functions' arguments or results. */
CIDER_EXPORT int cider_fusekernel_version(void) { return 3; }

/* Never imported as a module (ctypes loads it); the symbol only lets setuptools link it. */
CIDER_EXPORT void *PyInit__fusekernel(void) { return 0; }
