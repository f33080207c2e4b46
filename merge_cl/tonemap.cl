/* Reinhard et al. 2002 global photographic operator, for previews.
 *
 * Pass 1 (log_lum_partial): per work-item sums of log2(delta + Lw) and the
 * maximum of Lw, reduced on the host -> log-average luminance Lavg.
 * Pass 2 (reinhard_global): Lm = a Lw / Lavg,
 *     Ld = Lm (1 + Lm / Lwhite^2) / (1 + Lm),
 * colour scaled by Ld / Lw, then encoded with the sRGB transfer function
 * (IEC 61966-2-1) into 8-bit RGB (srgb8: exact rounding by threshold search).
 * Lw = 0.2126 R + 0.7152 G + 0.0722 B (linear Rec. 709 / sRGB primaries).
 */

#define LUM(r, g, b) (0.2126f * (r) + 0.7152f * (g) + 0.0722f * (b))

/* Work-item i folds the LL_CHUNK pixels i, i + G, i + 2G ... (G the global
 * size, so neighbouring work-items read neighbouring pixels); the unrolled,
 * branch-free loop lets PoCL vectorise across work-items (the earlier
 * grid-stride loop + local-memory tree ran scalar: 1.9 s at 12 MP; see
 * bench/NOTES.md). The host folds the G partials in float64. */
#include "fastmath.cl"

#define LL_CHUNK 16
kernel void log_lum_partial(global const float *restrict rgb, const int npix,
                            const float delta, global float *restrict partial_sum,
                            global float *restrict partial_max)
{
    const int i = get_global_id(0);
    const int gs = get_global_size(0);
    float s = 0.0f, m = 0.0f;
#pragma unroll
    for (int j = 0; j < LL_CHUNK; ++j) {
        const int p0 = i + j * gs;
        const int p = p0 < npix ? p0 : npix - 1;
        const float l = LUM(rgb[3 * p], rgb[3 * p + 1], rgb[3 * p + 2]);
        /* log2 (x ln 2 on the host), call-free tm_log2; selects, not fmax/min calls */
        const float v = tm_log2(delta + (l > 0.0f ? l : 0.0f));
        s += p0 < npix ? v : 0.0f;
        m = l > m ? l : m;
    }
    partial_sum[i] = s;
    partial_max[i] = m;
}

/* 8-bit sRGB code of a linear value: round(255 * srgb(v)) is the number of
 * code boundaries at or below v. thresholds[c] (c = 0..255) is the linear value
 * whose sRGB encoding is (c + 0.5) / 255 (thresholds[255] = +inf), computed on
 * the host in float64. v is clamped to [0, 1] (NaN -> 0) and its float bits
 * >> SRGB_SHIFT index a table (``srgb8_tables`` in tonemap_common.py) holding
 * the code of the bucket's smallest value; the host checks that no bucket
 * holds more than one boundary, so one comparison gives the rounded code
 * exactly. Two table reads per channel and no data-dependent loop, so PoCL
 * vectorises the work-items (an 8-step binary search per channel did not:
 * 2.9 s at 12 MP; see bench/NOTES.md). */
#define SRGB_SHIFT 15
inline uchar srgb8(float v, global const uchar *restrict lut, global const float *restrict thresholds)
{
    /* selects, not fmin/fmax calls (NaN compares false: -> 0) */
    const float u0 = v > 0.0f ? v : 0.0f;
    const float u = u0 < 1.0f ? u0 : 1.0f;
    const uint c = lut[as_uint(u) >> SRGB_SHIFT];
    return (uchar)(c + (u >= thresholds[c] ? 1u : 0u));
}

kernel void reinhard_global(global const float *restrict rgb, const int npix,
                            const float scale,       /* a / Lavg */
                            const float inv_white2,  /* 1 / Lwhite^2 (scaled units) */
                            global const uchar *restrict lut,
                            global const float *restrict thresholds,
                            global uchar *restrict out)
{
    const int i = get_global_id(0);
    if (i >= npix)
        return;
    const float r = rgb[3 * i], g = rgb[3 * i + 1], b = rgb[3 * i + 2];
    const float lw = LUM(r, g, b);
    const float lm = scale * lw;
    const float ld = lm * (1.0f + lm * inv_white2) / (1.0f + lm);
    const float k = lw > 0.0f ? ld / lw : 0.0f;
    out[3 * i] = srgb8(k * r, lut, thresholds);
    out[3 * i + 1] = srgb8(k * g, lut, thresholds);
    out[3 * i + 2] = srgb8(k * b, lut, thresholds);
}

/* ---- shared by the other operators (tonemap_local.cl, tonemap_drago.cl,
 * tonemap_durand.cl): each computes a per-pixel colour scale k = Ld / Lw and
 * this kernel encodes max(k * rgb, 0) with the sRGB transfer function. */
kernel void scale_to_srgb8(global const float *restrict rgb, global const float *restrict k,
                           const int npix, global const uchar *restrict lut,
                           global const float *restrict thresholds, global uchar *restrict out)
{
    const int i = get_global_id(0);
    if (i >= npix)
        return;
    const float s = k[i];
    for (int c = 0; c < 3; ++c)
        out[3 * i + c] = srgb8(s * rgb[3 * i + c], lut, thresholds);
}

/* Rec. 709 luminance of non-negative RGB, one float per pixel. */
kernel void luminance709(global const float *restrict rgb, const int npix, global float *restrict lum)
{
    const int i = get_global_id(0);
    if (i >= npix)
        return;
    lum[i] = LUM(fmax(rgb[3 * i], 0.0f), fmax(rgb[3 * i + 1], 0.0f), fmax(rgb[3 * i + 2], 0.0f));
}

/* Per work-item minimum and maximum of a float image over LL_CHUNK values
 * i, i + G, ... (G the global size), folded on the host: the same unrolled,
 * select-only pattern as log_lum_partial, so PoCL vectorises it (the earlier
 * grid-stride loop with fmin/fmax calls and a local-memory tree: ~150 ms per
 * call at 12 MP). */
kernel void minmax_partial(global const float *restrict x, const int n,
                           global float *restrict partial_min, global float *restrict partial_max)
{
    const int i = get_global_id(0);
    const int gs = get_global_size(0);
    float lo = INFINITY, hi = -INFINITY;
#pragma unroll
    for (int j = 0; j < LL_CHUNK; ++j) {
        const int p0 = i + j * gs;
        const float v = x[p0 < n ? p0 : n - 1];
        lo = v < lo ? v : lo;
        hi = v > hi ? v : hi;
    }
    partial_min[i] = lo;
    partial_max[i] = hi;
}
