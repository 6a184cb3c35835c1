/* The average group-wise correlation volume of the inference path on the CPU, in one pass:
 * for every depth plane and reference pixel, each source's features sampled bilinearly at the
 * pixel's projection (grid_sample(align_corners=False, padding_mode='zeros')), their per-group
 * inner products with the reference's features, averaged over the group's channels and over the
 * sources.  cost_volume._cost_volume_lowmem computes the same with grid_sample, a product and a
 * sum per source and a (C, planes, H, W) temporary; here no temporary exists (tests/model/
 * test_agckernel.py: equal to it within float32 rounding).
 *
 * Built by setup.py as an optional extension, loaded with ctypes (which releases the GIL:
 * threads take blocks of planes).  No Python headers needed.
 *
 * Layouts (float32, C-contiguous): ref (H W, C) and each source (Hs Ws, C), channels last;
 * rays (S, 3, H W): K_src R_rel K_ref^-1 [u v 1] per source and pixel; trans (S, 3):
 * K_src t_rel; depths (D); out (D, H W, G) (channels-last-3D (G, D, H, W)), of which this call
 * writes planes d0 to d1 - 1. */
#include <math.h>
#include <stdint.h>

#if defined(_WIN32)
#define CIDER_EXPORT __declspec(dllexport)
#else
#define CIDER_EXPORT __attribute__((visibility("default")))
#endif

#define MAX_C 256
#define MIN_PROJECTED_DEPTH 1e-6f /* model/geometry.py */

CIDER_EXPORT int cider_agc_volume(const float *ref, const float *const *srcs, int64_t S, int64_t Hs,
                                  int64_t Ws, int64_t H, int64_t W, int64_t C, int64_t G,
                                  const float *rays, const float *trans, const float *depths,
                                  int64_t d0, int64_t d1, float *out)
{
    if (C > MAX_C || C % G)
        return -1;
    const int64_t HW = H * W, per = C / G;
    const float scale = 1.0f / (float)(per * S);
    float sample[MAX_C], corr[MAX_C];
    for (int64_t d = d0; d < d1; d++) {
        const float dep = depths[d];
        for (int64_t p = 0; p < HW; p++) {
            const float *f = ref + p * C;
            for (int64_t g = 0; g < G; g++)
                corr[g] = 0.0f;
            for (int64_t s = 0; s < S; s++) {
                const float *ray = rays + s * 3 * HW, *tr = trans + 3 * s;
                const float z = ray[2 * HW + p] * dep + tr[2];
                if (!(z > MIN_PROJECTED_DEPTH))
                    continue;  /* behind the source camera: zeros */
                const float x = (ray[p] * dep + tr[0]) / z - 0.5f;  /* grid_sample's pixel index */
                const float y = (ray[HW + p] * dep + tr[1]) / z - 0.5f;
                if (!(x > -1.0f && x < (float)Ws && y > -1.0f && y < (float)Hs))
                    continue;  /* no corner inside (NaN too): zeros */
                const float fx = floorf(x), fy = floorf(y);
                const int64_t x0 = (int64_t)fx, y0 = (int64_t)fy;
                const float ax = x - fx, ay = y - fy;
                const float w[4] = {(1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay};
                const int64_t cx[4] = {x0, x0 + 1, x0, x0 + 1}, cy[4] = {y0, y0, y0 + 1, y0 + 1};
                const float *src = srcs[s];
                for (int64_t c = 0; c < C; c++)
                    sample[c] = 0.0f;
                for (int k = 0; k < 4; k++) {
                    if (cx[k] < 0 || cx[k] >= Ws || cy[k] < 0 || cy[k] >= Hs)
                        continue;
                    const float *q = src + (cy[k] * Ws + cx[k]) * C, wk = w[k];
                    for (int64_t c = 0; c < C; c++)
                        sample[c] += wk * q[c];
                }
                for (int64_t g = 0; g < G; g++) {
                    float acc = 0.0f;
                    for (int64_t c = g * per; c < (g + 1) * per; c++)
                        acc += f[c] * sample[c];
                    corr[g] += acc;
                }
            }
            float *o = out + (d * HW + p) * G;
            for (int64_t g = 0; g < G; g++)
                o[g] = corr[g] * scale;
        }
    }
    return 0;
}

/* The interface's version: agckernel.py refuses a build of another version. */
CIDER_EXPORT int cider_agckernel_version(void) { return 1; }

/* Never imported as a module (ctypes loads it); the symbol only lets setuptools link it. */
CIDER_EXPORT void *PyInit__agckernel(void) { return 0; }
