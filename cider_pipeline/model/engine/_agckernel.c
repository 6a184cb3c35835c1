/* The average group-wise correlation volume of the inference path on the CPU, in one pass:
 * for every depth plane and reference pixel, each source's features sampled bilinearly at the
 * pixel's projection (grid_sample(align_corners=False, padding_mode='zeros')), their per-group
 * inner products with the reference's features, averaged over the group's channels and over the
 * sources.  The torch path of engine/volume.py computes the same with grid_sample, a product and
 * a sum per source and a (C, planes, H, W) temporary; here no temporary exists (tests/model/
 * engine/test_engine_agckernel.py: equal to it within float32 rounding).
 *
 * Also the U-Nets' fused skip sum and ReLU (cider_add_relu_rows), the output heads
 * (cider_head_conv), the residual block's convolutions (cider_conv3) and the U-Nets' transposed
 * convolutions (cider_deconv3), at the end.
 *
 * Built by setup.py as an optional extension, loaded with ctypes (which releases the GIL:
 * threads take blocks of planes).  No Python headers needed.
 *
 * Layouts (float32, C-contiguous): ref (H W, C) and each source (Hs Ws, C), channels last and
 * group-minor (channel j of group g at j G + g, j < C / G);
 * rays (S, 3, H W): K_src R_rel K_ref^-1 [u v 1] per source and pixel; trans (S, 3):
 * K_src t_rel; depths (D); out (D, H W, G) (channels-last-3D (G, D, H, W)), of which this call
 * writes planes d0 to d1 - 1. */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#if defined(__GNUC__) && defined(__x86_64__) && !defined(_WIN32)
#include <immintrin.h>
#endif

#if defined(_WIN32)
#define CIDER_EXPORT __declspec(dllexport)
#else
#define CIDER_EXPORT __attribute__((visibility("default")))
#endif

#define MAX_C 256
#if defined(__GNUC__)
#define INLINE inline __attribute__((always_inline))
#else
#define INLINE inline
#endif
#define MIN_PROJECTED_DEPTH 1e-6f /* model/geometry.py */

static int cider_agc_isa = -1; /* -1: the best the CPU has (cider_agc_set_isa) */
#if defined(__GNUC__) && defined(__x86_64__) && !defined(_WIN32)
#define CIDER_X86_VERSIONS 1 /* gcc / clang on x86-64: versions for AVX2 / AVX-512 as well */
#endif

/* The volume's planes d0 to d1 - 1; inlined with constant G and per for the paper's G = 8 groups
 * of 4 channels, so that the channel loops unroll and vectorise. */
static INLINE int agc_planes(const float *ref, const float *const *srcs, int64_t S, int64_t Hs, int64_t Ws,
                             int64_t H, int64_t W, const int64_t G, const int64_t per, const float *rays,
                             const float *trans, const float *depths, int64_t d0, int64_t d1, float *out)
{
    const int64_t C = G * per, HW = H * W, nd = d1 - d0;
    const float scale = 1.0f / (float)(per * S);
    float acc[MAX_C] = {0};  /* G <= C <= MAX_C */
    float *corr = malloc((size_t)(nd > 0 ? nd : 1) * (size_t)G * sizeof(float));
    if (!corr)
        return -2;
    /* pixel by pixel, and for each the planes in order: along a plane sweep the samples walk the
     * epipolar line in small steps, so each source's features stay in the cache */
    for (int64_t p = 0; p < HW; p++) {
        const float *f = ref + p * C;
        for (int64_t i = 0; i < nd * G; i++)
            corr[i] = 0.0f;
        for (int64_t s = 0; s < S; s++) {
            const float *ray = rays + s * 3 * HW, *tr = trans + 3 * s, *src = srcs[s];
            const float rx = ray[p], ry = ray[HW + p], rz = ray[2 * HW + p];
            for (int64_t i = 0; i < nd; i++) {
                const float dep = depths[d0 + i];
                const float z = rz * dep + tr[2];
                if (!(z > MIN_PROJECTED_DEPTH))
                    continue;  /* behind the source camera: zeros */
                const float x = (rx * dep + tr[0]) / z - 0.5f;  /* grid_sample's pixel index */
                const float y = (ry * dep + tr[1]) / z - 0.5f;
                if (!(x > -1.0f && x < (float)Ws && y > -1.0f && y < (float)Hs))
                    continue;  /* no corner inside (NaN too): zeros */
                const float fx = floorf(x), fy = floorf(y);
                const int64_t x0 = (int64_t)fx, y0 = (int64_t)fy;
                const float ax = x - fx, ay = y - fy;
                /* corners outside the source weigh 0 (zero padding), read at a clamped address */
                const int in_x0 = x0 >= 0, in_x1 = x0 + 1 < Ws, in_y0 = y0 >= 0, in_y1 = y0 + 1 < Hs;
                const float w0 = in_x0 & in_y0 ? (1 - ax) * (1 - ay) : 0.0f, w1 = in_x1 & in_y0 ? ax * (1 - ay) : 0.0f;
                const float w2 = in_x0 & in_y1 ? (1 - ax) * ay : 0.0f, w3 = in_x1 & in_y1 ? ax * ay : 0.0f;
                const int64_t xa = in_x0 ? x0 : 0, xb = in_x1 ? x0 + 1 : Ws - 1;
                const int64_t ya = in_y0 ? y0 : 0, yb = in_y1 ? y0 + 1 : Hs - 1;
                const float *q0 = src + (ya * Ws + xa) * C, *q1 = src + (ya * Ws + xb) * C;
                const float *q2 = src + (yb * Ws + xa) * C, *q3 = src + (yb * Ws + xb) * C;
                /* channels come group-minor (c = j G + g, see agckernel.py): each group's sum over
                 * its channels j is a sum of whole rows of G, in order */
                float *cg = corr + i * G;
                for (int64_t j = 0; j < per; j++) {
                    const int64_t o = j * G;
                    for (int64_t g = 0; g < G; g++) {
                        const float v = w0 * q0[o + g] + w1 * q1[o + g] + w2 * q2[o + g] + w3 * q3[o + g];
                        acc[g] += f[o + g] * v;
                    }
                }
                for (int64_t g = 0; g < G; g++) {
                    cg[g] += acc[g];
                    acc[g] = 0.0f;
                }
            }
        }
        for (int64_t i = 0; i < nd; i++) {
            float *o = out + ((d0 + i) * HW + p) * G;
            for (int64_t g = 0; g < G; g++)
                o[g] = corr[i * G + g] * scale;
        }
    }
    free(corr);
    return 0;
}

/* The paper's G = 8 groups of 4 channels with constants; any other grouping in general code. */
#define AGC_VOLUME_BODY                                                                              \
    if (G == 8 && C == 32)                                                                           \
        return agc_planes(ref, srcs, S, Hs, Ws, H, W, 8, 4, rays, trans, depths, d0, d1, out);      \
    return agc_planes(ref, srcs, S, Hs, Ws, H, W, G, C / G, rays, trans, depths, d0, d1, out);

static int agc_volume_base(const float *ref, const float *const *srcs, int64_t S, int64_t Hs, int64_t Ws,
                           int64_t H, int64_t W, int64_t C, int64_t G, const float *rays, const float *trans,
                           const float *depths, int64_t d0, int64_t d1, float *out)
{
    AGC_VOLUME_BODY
}

/* On x86-64 with gcc or clang, the same code compiled for AVX2 as well, chosen at run time where
 * the CPU has it: a group of 8 channels is one 8-lane register (the gain: docs/BENCHMARKS.md).
 * No fused multiply-adds (-ffp-contract=off, and no "fma" target): both versions give the same
 * bits. */
#ifdef CIDER_X86_VERSIONS
__attribute__((target("avx2"))) static int agc_volume_avx2(
    const float *ref, const float *const *srcs, int64_t S, int64_t Hs, int64_t Ws, int64_t H, int64_t W,
    int64_t C, int64_t G, const float *rays, const float *trans, const float *depths, int64_t d0, int64_t d1,
    float *out)
{
    AGC_VOLUME_BODY
}
#endif

CIDER_EXPORT int cider_agc_volume(const float *ref, const float *const *srcs, int64_t S, int64_t Hs,
                                  int64_t Ws, int64_t H, int64_t W, int64_t C, int64_t G,
                                  const float *rays, const float *trans, const float *depths,
                                  int64_t d0, int64_t d1, float *out)
{
    if (C > MAX_C || G < 1 || C % G)
        return -1;
#ifdef CIDER_X86_VERSIONS
    if (cider_agc_isa >= 0 ? cider_agc_isa : __builtin_cpu_supports("avx2"))
        return agc_volume_avx2(ref, srcs, S, Hs, Ws, H, W, C, G, rays, trans, depths, d0, d1, out);
#endif
    return agc_volume_base(ref, srcs, S, Hs, Ws, H, W, C, G, rays, trans, depths, d0, d1, out);
}

/* Which version cider_agc_volume runs: 1 the AVX2 one where built and the CPU has it, 0 the
 * baseline (set_isa(0): the tests compare both); returns what runs now. */
CIDER_EXPORT int cider_agc_set_isa(int isa)
{
#ifdef CIDER_X86_VERSIONS
    cider_agc_isa = isa ? -1 : 0;
    return isa && __builtin_cpu_supports("avx2");
#else
    (void)isa;
    return 0;
#endif
}

/* The U-Nets' skip sums of the inference path (engine/streamed.py, deconv_add_relu): for each of
 * n0 x n1 rows of len floats, dst = max(dst + src, 0) in one pass (torch's add_ and relu_ take
 * two).  Row (i, j) starts at dst + i ds0 + j ds1 and src + i ss0 + j ss1 (in floats); rows may
 * not overlap. */
CIDER_EXPORT void cider_add_relu_rows(float *dst, const float *src, int64_t n0, int64_t n1, int64_t len,
                                      int64_t ds0, int64_t ds1, int64_t ss0, int64_t ss1)
{
    for (int64_t i = 0; i < n0; i++)
        for (int64_t j = 0; j < n1; j++) {
            float *restrict d = dst + i * ds0 + j * ds1;
            const float *restrict s = src + i * ss0 + j * ss1;
            for (int64_t k = 0; k < len; k++) {
                const float v = d[k] + s[k];
                d[k] = v > 0.0f ? v : 0.0f;
            }
        }
}

/* The output heads of the inference path (engine/ops.py, head_by_planes): a 3x3x3 convolution
 * with zero padding 1 from C channels to one, no bias.  x (D, H, W, C) channels-last, w (27, C) in the
 * order (depth tap, row tap, column tap, channel), out (D, H, W); this call writes planes d0 to
 * d1 - 1.  oneDNN runs a convolution to one (or three) channels at a fraction of its rate; here,
 * with AVX-512 and C = 16, the 27 taps' weights stay in registers and 8 voxels of a row
 * accumulate at once.  Voxels at the volume's faces take the plain loop. */
static float head_voxel(const float *x, int64_t D, int64_t H, int64_t W, int64_t C, const float *w,
                        int64_t d, int64_t h, int64_t c0)
{
    float acc = 0.0f;
    for (int64_t t = 0; t < 3; t++) {
        const int64_t dd = d + t - 1;
        if (dd < 0 || dd >= D)
            continue;
        for (int64_t kh = 0; kh < 3; kh++) {
            const int64_t hh = h + kh - 1;
            if (hh < 0 || hh >= H)
                continue;
            for (int64_t kw = 0; kw < 3; kw++) {
                const int64_t ww = c0 + kw - 1;
                if (ww < 0 || ww >= W)
                    continue;
                const float *xp = x + ((dd * H + hh) * W + ww) * C, *wp = w + ((t * 3 + kh) * 3 + kw) * C;
                for (int64_t c = 0; c < C; c++)
                    acc += xp[c] * wp[c];
            }
        }
    }
    return acc;
}

#ifdef CIDER_X86_VERSIONS
__attribute__((target("avx512f"))) static void head_rows_avx512(const float *x, int64_t D, int64_t H, int64_t W,
                                                                 const float *w, float *out, int64_t d0, int64_t d1)
{
    __m512 wv[27];
    int64_t off[27];
    for (int k = 0; k < 27; k++) {
        const int64_t t = k / 9, kh = (k / 3) % 3, kw = k % 3;
        wv[k] = _mm512_loadu_ps(w + 16 * k);
        off[k] = (((t - 1) * H + (kh - 1)) * W + (kw - 1)) * 16;
    }
    for (int64_t d = d0; d < d1; d++)
        for (int64_t h = 0; h < H; h++) {
            float *o = out + (d * H + h) * W;
            if (d == 0 || d == D - 1 || h == 0 || h == H - 1 || W < 3) {
                for (int64_t c = 0; c < W; c++)
                    o[c] = head_voxel(x, D, H, W, 16, w, d, h, c);
                continue;
            }
            o[0] = head_voxel(x, D, H, W, 16, w, d, h, 0);
            int64_t c = 1;
            for (; c + 8 <= W - 1; c += 8) {
                const float *xp = x + ((d * H + h) * W + c) * 16;
                __m512 a0 = _mm512_setzero_ps(), a1 = a0, a2 = a0, a3 = a0, a4 = a0, a5 = a0, a6 = a0, a7 = a0;
                for (int k = 0; k < 27; k++) {
                    const float *q = xp + off[k];
                    a0 = _mm512_fmadd_ps(_mm512_loadu_ps(q), wv[k], a0);
                    a1 = _mm512_fmadd_ps(_mm512_loadu_ps(q + 16), wv[k], a1);
                    a2 = _mm512_fmadd_ps(_mm512_loadu_ps(q + 32), wv[k], a2);
                    a3 = _mm512_fmadd_ps(_mm512_loadu_ps(q + 48), wv[k], a3);
                    a4 = _mm512_fmadd_ps(_mm512_loadu_ps(q + 64), wv[k], a4);
                    a5 = _mm512_fmadd_ps(_mm512_loadu_ps(q + 80), wv[k], a5);
                    a6 = _mm512_fmadd_ps(_mm512_loadu_ps(q + 96), wv[k], a6);
                    a7 = _mm512_fmadd_ps(_mm512_loadu_ps(q + 112), wv[k], a7);
                }
                o[c] = _mm512_reduce_add_ps(a0);
                o[c + 1] = _mm512_reduce_add_ps(a1);
                o[c + 2] = _mm512_reduce_add_ps(a2);
                o[c + 3] = _mm512_reduce_add_ps(a3);
                o[c + 4] = _mm512_reduce_add_ps(a4);
                o[c + 5] = _mm512_reduce_add_ps(a5);
                o[c + 6] = _mm512_reduce_add_ps(a6);
                o[c + 7] = _mm512_reduce_add_ps(a7);
            }
            for (; c < W; c++)
                o[c] = head_voxel(x, D, H, W, 16, w, d, h, c);
        }
}
#endif

/* Whether cider_head_conv has its fast version here (AVX-512, C = 16); the caller keeps its own
 * path otherwise (the plain loop above is for the faces, not a whole volume). */
CIDER_EXPORT int cider_head_fast(int64_t C)
{
#ifdef CIDER_X86_VERSIONS
    return C == 16 && __builtin_cpu_supports("avx512f");
#else
    (void)C;
    return 0;
#endif
}

CIDER_EXPORT int cider_head_conv(const float *x, int64_t D, int64_t H, int64_t W, int64_t C, const float *w,
                                 float *out, int64_t d0, int64_t d1)
{
    if (!cider_head_fast(C))
        return -1;
#ifdef CIDER_X86_VERSIONS
    head_rows_avx512(x, D, H, W, w, out, d0, d1);
#endif
    return 0;
}

/* The stride-1 3x3x3 convolutions of the inference path's residual block (engine/streamed.py,
 * residual_block): zero padding 1, Cin channels in, Cout = 16 or 32 out, plus a bias, optionally added
 * into the output (out += conv + bias) and / or followed by a ReLU.  Input and output are given
 * plane by plane: in[p] / out[p] point to plane p (H, W, C channels-last) of a D-plane volume, so
 * that the planes may lie in separate chunks or in a ring of a few planes (in[p] of a plane no
 * output plane reads may be anything).  Weights wt (27, Cin, Cout): (depth, row, column tap),
 * input channel, output channel.  This call writes output planes d0 .. d1-1, rows h0 .. h1-1.
 *
 * AVX-512 only (cider_conv_fast).  The output channels are one or two 16-lane registers per
 * voxel; 12 voxels of a row accumulate at once, and each input value, broadcast once, serves the
 * three column taps.  The rows run outermost and the planes inside them, so that the few input
 * rows that a row of every plane of the call reads stay in the L2 cache (the rates against
 * oneDNN's: `benchmarks/speed.py conv`, docs/BENCHMARKS.md). */
#define CONV_NB 12
#define CONV_FLAG_RELU 1
#define CONV_FLAG_ADD 2

#ifdef CIDER_X86_VERSIONS
#define CONV_TARGET __attribute__((target("avx512f")))

/* the accumulators of n voxels (n a constant): the bias, plus the output where CONV_FLAG_ADD for
 * the first nvalid voxels (those that exist) */
static INLINE CONV_TARGET void conv_init(__m512 *acc, const float *bias, const float *o, int64_t os, int flags,
                                         const int n, int nvalid, const int NV)
{
#pragma GCC unroll 24
    for (int j = 0; j < n; j++)
#pragma GCC unroll 2
        for (int v = 0; v < NV; v++) {
            const __m512 b = bias ? _mm512_loadu_ps(bias + 16 * v) : _mm512_setzero_ps();
            acc[j * NV + v] = (flags & CONV_FLAG_ADD) && j < nvalid ? _mm512_add_ps(_mm512_loadu_ps(o + j * os + 16 * v), b) : b;
        }
}

/* the first nvalid of n voxels stored, rectified where CONV_FLAG_RELU */
static INLINE CONV_TARGET void conv_store(const __m512 *acc, float *o, int64_t os, int flags, const int n,
                                          int nvalid, const int NV)
{
#pragma GCC unroll 24
    for (int j = 0; j < n; j++)
        if (j < nvalid)
#pragma GCC unroll 2
            for (int v = 0; v < NV; v++) {
                __m512 a = acc[j * NV + v];
                if (flags & CONV_FLAG_RELU)
                    a = _mm512_max_ps(a, _mm512_setzero_ps());
                _mm512_storeu_ps(o + j * os + 16 * v, a);
            }
}

/* the three column taps' weights for input channel ci of one (depth, row) tap: wk[kw][v] */
static INLINE CONV_TARGET void conv_column_taps(__m512 wk[3][2], const float *wp, int64_t Cin, int64_t ci,
                                                int64_t Co, const int NV)
{
#pragma GCC unroll 3
    for (int kw = 0; kw < 3; kw++)
#pragma GCC unroll 2
        for (int v = 0; v < NV; v++)
            wk[kw][v] = _mm512_loadu_ps(wp + (kw * Cin + ci) * Co + 16 * v);
}

/* nb voxels, voxel j reading its planes pl[kd] at offset off + j js (in floats) and writing
 * o + j os; the taps kh0 .. kh1-1 and kw0 .. kw1-1 only (the others fall outside) */
static INLINE CONV_TARGET void conv_block(const float *const pl[3], int64_t off, int64_t js, int64_t W, int64_t Cin,
                                          int kh0, int kh1, int kw0, int kw1, const float *wt, const float *bias,
                                          float *o, int64_t os, int flags, const int nb, const int NV)
{
    __m512 acc[2 * CONV_NB];
    const int64_t Co = 16 * NV;
    conv_init(acc, bias, o, os, flags, nb, nb, NV);
    for (int kd = 0; kd < 3; kd++) {
        if (!pl[kd])
            continue;
        for (int kh = kh0; kh < kh1; kh++)
            for (int kw = kw0; kw < kw1; kw++) {
                const float *p = pl[kd] + off + ((kh - 1) * W + (kw - 1)) * Cin;
                const float *wp = wt + ((kd * 3 + kh) * 3 + kw) * Cin * Co;
                for (int64_t ci = 0; ci < Cin; ci++) {
                    const __m512 w0 = _mm512_loadu_ps(wp + ci * Co);
                    const __m512 w1 = NV == 2 ? _mm512_loadu_ps(wp + ci * Co + 16) : w0;
#pragma GCC unroll 24
                    for (int j = 0; j < nb; j++) {
                        const __m512 x = _mm512_set1_ps(p[j * js + ci]);
                        acc[j * NV] = _mm512_fmadd_ps(x, w0, acc[j * NV]);
                        if (NV == 2)
                            acc[j * NV + 1] = _mm512_fmadd_ps(x, w1, acc[j * NV + 1]);
                    }
                }
            }
    }
    conv_store(acc, o, os, flags, nb, nb, NV);
}

/* nb consecutive voxels of a row, all three column taps inside: input column i of the block
 * serves output voxels i, i - 1, i - 2 through the column taps 0, 1, 2 */
static INLINE CONV_TARGET void conv_row(const float *const pl[3], int64_t off, int64_t W, int64_t Cin, int kh0,
                                        int kh1, const float *wt, const float *bias, float *o, int flags,
                                        const int nb, const int NV)
{
    __m512 acc[2 * CONV_NB];
    const int64_t Co = 16 * NV;
    conv_init(acc, bias, o, Co, flags, nb, nb, NV);
    for (int kd = 0; kd < 3; kd++) {
        if (!pl[kd])
            continue;
        for (int kh = kh0; kh < kh1; kh++) {
            const float *p = pl[kd] + off + ((kh - 1) * W - 1) * Cin;
            const float *wp = wt + (kd * 3 + kh) * 3 * Cin * Co;
            for (int64_t ci = 0; ci < Cin; ci++) {
                __m512 wk[3][2];
                conv_column_taps(wk, wp, Cin, ci, Co, NV);
#pragma GCC unroll 26
                for (int i = 0; i < nb + 2; i++) {
                    const __m512 x = _mm512_set1_ps(p[i * Cin + ci]);
#pragma GCC unroll 3
                    for (int kw = 0; kw < 3; kw++)
                        if (i - kw >= 0 && i - kw < nb)
#pragma GCC unroll 2
                            for (int v = 0; v < NV; v++)
                                acc[(i - kw) * NV + v] = _mm512_fmadd_ps(x, wk[kw][v], acc[(i - kw) * NV + v]);
                }
            }
        }
    }
    conv_store(acc, o, Co, flags, nb, nb, NV);
}

/* nb as a constant, so that the accumulators stay in registers */
#define CONV_NB_CASES(call)                                                                          \
    switch (nb) {                                                                                    \
    case 1: call(1); break;   case 2: call(2); break;   case 3: call(3); break;                      \
    case 4: call(4); break;   case 5: call(5); break;   case 6: call(6); break;                      \
    case 7: call(7); break;   case 8: call(8); break;   case 9: call(9); break;                      \
    case 10: call(10); break; case 11: call(11); break; default: call(12); break;                    \
    }
#define CONV_BLOCK(n) conv_block(pl, off, js, W, Cin, kh0, kh1, kw0, kw1, wt, bias, o, os, flags, n, NV)
#define CONV_ROW(n) conv_row(pl, off, W, Cin, kh0, kh1, wt, bias, o, flags, n, NV)
#define CONV_VERSIONS(NVAL)                                                                          \
    static CONV_TARGET void conv_block##NVAL(const float *const pl[3], int64_t off, int64_t js, int64_t W,  \
                                           int64_t Cin, int kh0, int kh1, int kw0, int kw1,          \
                                           const float *wt, const float *bias, float *o, int64_t os, \
                                           int flags, int nb) { const int NV = NVAL; CONV_NB_CASES(CONV_BLOCK) } \
    static CONV_TARGET void conv_row##NVAL(const float *const pl[3], int64_t off, int64_t W, int64_t Cin, \
                                         int kh0, int kh1, const float *wt, const float *bias, float *o, \
                                         int flags, int nb) { const int NV = NVAL; CONV_NB_CASES(CONV_ROW) }
CONV_VERSIONS(1)
CONV_VERSIONS(2)
typedef void (*conv_block_fn)(const float *const *, int64_t, int64_t, int64_t, int64_t, int, int, int, int,
                              const float *, const float *, float *, int64_t, int, int);
typedef void (*conv_row_fn)(const float *const *, int64_t, int64_t, int64_t, int, int, const float *,
                            const float *, float *, int, int);

static void conv_planes_of(const float *const *in, int64_t D, int64_t d, const float *pl[3])
{
    for (int k = 0; k < 3; k++)
        pl[k] = d + k - 1 >= 0 && d + k - 1 < D ? in[d + k - 1] : NULL;
}

static void conv3_avx512(const float *const *in, int64_t D, int64_t H, int64_t W, int64_t Cin, int64_t Cout,
                         const float *wt, const float *bias, float *const *out, int64_t d0, int64_t d1, int64_t h0,
                         int64_t h1, int flags)
{
    const int two = Cout == 32;
    conv_block_fn block = two ? conv_block2 : conv_block1;
    conv_row_fn row = two ? conv_row2 : conv_row1;
    const float *pl[3];
    for (int64_t hs = h0; hs < h1; hs += CONV_NB) {
        const int64_t he = hs + CONV_NB < h1 ? hs + CONV_NB : h1;
        for (int64_t h = hs; h < he; h++) {
            const int kh0 = h == 0, kh1 = h == H - 1 ? 2 : 3;
            for (int64_t d = d0; d < d1; d++) {
                conv_planes_of(in, D, d, pl);
                float *o = out[d] + h * W * Cout;
                for (int64_t c = 1; c < W - 1; c += CONV_NB)
                    row(pl, (h * W + c) * Cin, W, Cin, kh0, kh1, wt, bias, o + c * Cout, flags,
                        (int)(W - 1 - c < CONV_NB ? W - 1 - c : CONV_NB));
                if (h == 0 || h == H - 1) {  /* the first and last voxel of the first and last rows */
                    block(pl, h * W * Cin, Cin, W, Cin, kh0, kh1, 1, W > 1 ? 3 : 2, wt, bias, o, Cout, flags, 1);
                    if (W > 1)
                        block(pl, (h * W + W - 1) * Cin, Cin, W, Cin, kh0, kh1, 0, 2, wt, bias, o + (W - 1) * Cout,
                              Cout, flags, 1);
                }
            }
        }
        /* the first and last voxel of the other rows, a block of rows at a time */
        const int64_t r0 = hs > 1 ? hs : 1, r1 = he < H - 1 ? he : H - 1;
        for (int64_t d = d0; d < d1 && r1 > r0; d++) {
            conv_planes_of(in, D, d, pl);
            float *o = out[d] + r0 * W * Cout;
            block(pl, r0 * W * Cin, W * Cin, W, Cin, 0, 3, 1, W > 1 ? 3 : 2, wt, bias, o, W * Cout, flags,
                  (int)(r1 - r0));
            if (W > 1)
                block(pl, (r0 * W + W - 1) * Cin, W * Cin, W, Cin, 0, 3, 0, 2, wt, bias, o + (W - 1) * Cout,
                      W * Cout, flags, (int)(r1 - r0));
        }
    }
}
#endif

/* Whether cider_conv3 runs here for Cout output channels (AVX-512, Cout 16 or 32). */
CIDER_EXPORT int cider_conv_fast(int64_t Cout)
{
#ifdef CIDER_X86_VERSIONS
    return (Cout == 16 || Cout == 32) && __builtin_cpu_supports("avx512f");
#else
    (void)Cout;
    return 0;
#endif
}

CIDER_EXPORT int cider_conv3(const float *const *in, int64_t D, int64_t H, int64_t W, int64_t Cin, int64_t Cout,
                             const float *wt, const float *bias, float *const *out, int64_t d0, int64_t d1,
                             int64_t h0, int64_t h1, int flags)
{
    if (!cider_conv_fast(Cout) || Cin < 1 || d0 < 0 || d1 > D || h0 < 0 || h1 > H)
        return -1;
#ifdef CIDER_X86_VERSIONS
    conv3_avx512(in, D, H, W, Cin, Cout, wt, bias, out, d0, d1, h0, h1, flags);
#else
    (void)in; (void)W; (void)wt; (void)bias; (void)out; (void)flags;
#endif
    return 0;
}

/* The U-Nets' stride-2 transposed convolutions (3x3x3, padding 1) of the inference path, added
 * into the skip tensor and rectified (engine/streamed.py, deconv_add_relu): out = relu(out +
 * deconv(x) + bias) with CONV_FLAG_ADD | CONV_FLAG_RELU.  Output plane o of a dimension sums
 * input i = o / 2 through tap 1 where o is even, inputs (o - 1) / 2 and (o + 1) / 2 through taps
 * 2 and 0 where it is odd (the latter only inside the input); any output size up to twice the
 * input's.  Planes as for cider_conv3: in[p] (Hin, Win, Cin), out[p] (Hout, Wout, Cout); wt (27,
 * Cin, Cout) from the (Cin, Cout, 3, 3, 3) weight.  This call writes output planes od0 .. od1-1,
 * rows oh0 .. oh1-1.
 *
 * AVX-512 only (cider_conv_fast).  A block takes nb input columns m0 .. m0+nb-1 and makes the
 * 2 nb output voxels 2 m0 .. 2 (m0+nb) - 1 of a row: input column m0+i, broadcast once, serves
 * the even voxel i (tap 1) and the odd voxels i (tap 2) and i - 1 (tap 0).  oneDNN runs this
 * operation at a third of its convolutions' rate. */
#define DECONV_NB1 12 /* input columns per block: 2 nb x NV accumulators */
#define DECONV_NB2 6

#ifdef CIDER_X86_VERSIONS
static INLINE CONV_TARGET void deconv_row(const float *const *rows, int nrows, const int *taps, int64_t m0,
                                          int64_t Win, int64_t Cin, const float *wt, const float *bias,
                                          float *o, int nout, int flags, const int nb, const int NV)
{
    __m512 acc[2 * CONV_NB];  /* 2 nb x NV <= 24 */
    const int64_t Co = 16 * NV;
    const int has_next = m0 + nb < Win;  /* input column m0 + nb exists (the last odd voxel's tap 0) */
    conv_init(acc, bias, o, Co, flags, 2 * nb, nout, NV);
    for (int r = 0; r < nrows; r++) {
        const float *p = rows[r] + m0 * Cin;
        const float *wp = wt + taps[r] * 3 * Cin * Co;  /* taps[r] = kd * 3 + kh */
        for (int64_t ci = 0; ci < Cin; ci++) {
            __m512 wk[3][2];
            conv_column_taps(wk, wp, Cin, ci, Co, NV);
#pragma GCC unroll 13
            for (int i = 0; i <= nb; i++) {
                if (i == nb && !has_next)
                    break;
                const __m512 x = _mm512_set1_ps(p[i * Cin + ci]);
#pragma GCC unroll 2
                for (int v = 0; v < NV; v++) {
                    if (i < nb) {
                        acc[(2 * i) * NV + v] = _mm512_fmadd_ps(x, wk[1][v], acc[(2 * i) * NV + v]);
                        acc[(2 * i + 1) * NV + v] = _mm512_fmadd_ps(x, wk[2][v], acc[(2 * i + 1) * NV + v]);
                    }
                    if (i > 0)
                        acc[(2 * i - 1) * NV + v] = _mm512_fmadd_ps(x, wk[0][v], acc[(2 * i - 1) * NV + v]);
                }
            }
        }
    }
    conv_store(acc, o, Co, flags, 2 * nb, nout, NV);
}

#define DECONV_ROW(n) deconv_row(rows, nrows, taps, m0, Win, Cin, wt, bias, o, nout, flags, n, NV)
#define DECONV_NB6_CASES(call)                                                                       \
    switch (nb) {                                                                                    \
    case 1: call(1); break; case 2: call(2); break; case 3: call(3); break;                          \
    case 4: call(4); break; case 5: call(5); break; default: call(6); break;                         \
    }
#define DECONV_VERSION(NVAL, CASES)                                                                  \
    static CONV_TARGET void deconv_row##NVAL(const float *const *rows, int nrows, const int *taps,      \
                                             int64_t m0, int64_t Win, int64_t Cin, const float *wt,   \
                                             const float *bias, float *o, int nout, int flags, int nb) \
    { const int NV = NVAL; CASES(DECONV_ROW) }
DECONV_VERSION(1, CONV_NB_CASES)
DECONV_VERSION(2, DECONV_NB6_CASES)

/* the input planes / rows and taps an output plane / row o sums (one where o is even, else two
 * or one at the input's end); returns how many */
static int deconv_taps(int64_t o, int64_t n_in, int64_t idx[2], int tap[2])
{
    if (!(o & 1)) {
        idx[0] = o / 2, tap[0] = 1;
        return 1;
    }
    idx[0] = (o - 1) / 2, tap[0] = 2;
    if ((o + 1) / 2 < n_in) {
        idx[1] = (o + 1) / 2, tap[1] = 0;
        return 2;
    }
    return 1;
}

static void deconv3_avx512(const float *const *in, int64_t Din, int64_t Hin, int64_t Win, int64_t Cin,
                           int64_t Cout, const float *wt, const float *bias, float *const *out, int64_t Dout,
                           int64_t Hout, int64_t Wout, int64_t od0, int64_t od1, int64_t oh0, int64_t oh1,
                           int flags)
{
    const int two = Cout == 32, NB = two ? DECONV_NB2 : DECONV_NB1;
    void (*row)(const float *const *, int, const int *, int64_t, int64_t, int64_t, const float *, const float *,
                float *, int, int, int) = two ? deconv_row2 : deconv_row1;
    (void)Dout, (void)Hout;
    for (int64_t oh = oh0; oh < oh1; oh++) {
        int64_t hi[2], di[2];
        int ht[2], dt[2];
        const int nh = deconv_taps(oh, Hin, hi, ht);
        for (int64_t od = od0; od < od1; od++) {
            const int nd = deconv_taps(od, Din, di, dt);
            const float *rows[4];
            int taps[4], nrows = 0;
            for (int a = 0; a < nd; a++)
                for (int c = 0; c < nh; c++) {
                    rows[nrows] = in[di[a]] + hi[c] * Win * Cin;
                    taps[nrows++] = dt[a] * 3 + ht[c];
                }
            float *o = out[od] + oh * Wout * Cout;
            for (int64_t m0 = 0; 2 * m0 < Wout; m0 += NB) {
                const int nb = (int)(Win - m0 < NB ? Win - m0 : NB);
                const int64_t left = Wout - 2 * m0;
                row(rows, nrows, taps, m0, Win, Cin, wt, bias, o + 2 * m0 * Cout, (int)(left < 2 * nb ? left : 2 * nb),
                    flags, nb);
            }
        }
    }
}
#endif

CIDER_EXPORT int cider_deconv3(const float *const *in, int64_t Din, int64_t Hin, int64_t Win, int64_t Cin,
                               int64_t Cout, const float *wt, const float *bias, float *const *out, int64_t Dout,
                               int64_t Hout, int64_t Wout, int64_t od0, int64_t od1, int64_t oh0, int64_t oh1,
                               int flags)
{
    if (!cider_conv_fast(Cout) || Cin < 1 || Din < 1 || Hin < 1 || Win < 1 || od0 < 0 || od1 > Dout
        || oh0 < 0 || oh1 > Hout || Dout > 2 * Din || Hout > 2 * Hin || Wout > 2 * Win
        || Dout < 2 * Din - 1 || Hout < 2 * Hin - 1 || Wout < 2 * Win - 1)
        return -1;
#ifdef CIDER_X86_VERSIONS
    deconv3_avx512(in, Din, Hin, Win, Cin, Cout, wt, bias, out, Dout, Hout, Wout, od0, od1, oh0, oh1, flags);
#else
    (void)in; (void)wt; (void)bias; (void)out; (void)flags;
#endif
    return 0;
}

/* The interface's version: agckernel.py refuses a build of another version. */
CIDER_EXPORT int cider_agckernel_version(void) { return 3; }

/* Never imported as a module (ctypes loads it); the symbol only lets setuptools link it. */
CIDER_EXPORT void *PyInit__agckernel(void) { return 0; }
