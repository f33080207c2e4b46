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
/* negative values count as 0 (as luminance709 and the other operators take them) */
#define POS16(x) ((x) > 0.0f ? (x) : (float16)(0.0f))
#define POS1(x) ((x) > 0.0f ? (x) : 0.0f)

#include "fastmath.cl"

/* float16 at any 4-byte boundary (clang extended vector; vload16 is lowered element by element) */
typedef float float16u __attribute__((ext_vector_type(16), aligned(4)));

/* a value is not finite when its exponent bits are all ones (inf, NaN) */
#define NONFINITE(x) ((as_uint(x) & 0x7f800000u) == 0x7f800000u)

/* Work-item i folds pixels LL_PIX * i .. LL_PIX * (i + 1) - 1 as 16-pixel vectors:
 * three float16 loads of the interleaved RGB, de-interleaved by shuffles, the
 * luminance, log2(delta + max(Lw, 0)) summed, Lw's maximum, and the count of
 * non-finite values (the map is checked here, in the same read, instead of by
 * numpy). The last partial vector of the map goes pixel by pixel. The host
 * folds the partials in float64. (The one-pixel-per-item form was several
 * times slower.) */
#define LL_PIX 1024
kernel void log_lum_partial(global const float *restrict rgb, const int npix,
                            const float delta, global float *restrict partial_sum,
                            global float *restrict partial_max,
                            global uint *restrict partial_bad)
{
    const int i = get_global_id(0);
    const int p0 = i * LL_PIX;
    const int p1 = p0 + LL_PIX < npix ? p0 + LL_PIX : npix;
    float16 s = (float16)(0.0f), m = (float16)(0.0f);
    int16 bad = (int16)(0);
    int q = p0;
    for (; q + 16 <= p1; q += 16) {
        global const float16u *v = (global const float16u *)(rgb + 3 * (size_t)q);
        const float16 a = v[0], b = v[1], c = v[2];
        const float16 rt = __builtin_shufflevector(a, b, 0, 3, 6, 9, 12, 15, 18, 21, 24, 27, 30, -1, -1, -1, -1, -1);
        const float16 rr = __builtin_shufflevector(rt, c, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 17, 20, 23, 26, 29);
        const float16 gt = __builtin_shufflevector(a, b, 1, 4, 7, 10, 13, 16, 19, 22, 25, 28, 31, -1, -1, -1, -1, -1);
        const float16 gg = __builtin_shufflevector(gt, c, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 18, 21, 24, 27, 30);
        const float16 bt = __builtin_shufflevector(a, b, 2, 5, 8, 11, 14, 17, 20, 23, 26, 29, -1, -1, -1, -1, -1, -1);
        const float16 bb = __builtin_shufflevector(bt, c, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 16, 19, 22, 25, 28, 31);
        bad -= (as_uint16(rr) & 0x7f800000u) == 0x7f800000u;   /* -1 per non-finite value */
        bad -= (as_uint16(gg) & 0x7f800000u) == 0x7f800000u;
        bad -= (as_uint16(bb) & 0x7f800000u) == 0x7f800000u;
        const float16 l = LUM(POS16(rr), POS16(gg), POS16(bb));  /* negative channels count as 0 */
        s += tm_log2_16(delta + l);
        m = l > m ? l : m;
    }
    float st = 0.0f, mt = 0.0f;
    uint badt = 0u;
    for (; q < p1; ++q) {
        const float r = rgb[3 * q], g = rgb[3 * q + 1], b = rgb[3 * q + 2];
        const float l = LUM(POS1(r), POS1(g), POS1(b));
        st += tm_log2(delta + l);
        mt = l > mt ? l : mt;
        badt += (NONFINITE(r) ? 1u : 0u) + (NONFINITE(g) ? 1u : 0u) + (NONFINITE(b) ? 1u : 0u);
    }
    const float8 s8 = s.lo + s.hi;
    const float4 s4 = s8.lo + s8.hi;
    const float2 s2 = s4.lo + s4.hi;
    const float8 m8 = m.lo > m.hi ? m.lo : m.hi;
    const float4 m4 = m8.lo > m8.hi ? m8.lo : m8.hi;
    const float2 m2 = m4.lo > m4.hi ? m4.lo : m4.hi;
    const float mv = m2.x > m2.y ? m2.x : m2.y;
    const int8 b8 = bad.lo + bad.hi;
    const int4 b4 = b8.lo + b8.hi;
    const int2 b2 = b4.lo + b4.hi;
    partial_sum[i] = s2.x + s2.y + st;
    partial_max[i] = mv > mt ? mv : mt;
    partial_bad[i] = (uint)(b2.x + b2.y) + badt;
}

#define LL_CHUNK 16
/* 8-bit sRGB code of a linear value: round(255 * srgb(v)) is the number of
 * code boundaries at or below v. thresholds[c] (c = 0..255) is the linear value
 * whose sRGB encoding is (c + 0.5) / 255 (thresholds[255] = +inf), computed on
 * the host in float64. v is clamped to [0, 1] (NaN -> 0) and its float bits
 * >> SRGB_SHIFT index a table (``srgb8_tables`` in tonemap_common.py) holding
 * the code of the bucket's smallest value; the host checks that no bucket
 * holds more than one boundary, so one comparison gives the rounded code
 * exactly. Two table reads per channel and no data-dependent loop, so PoCL
 * vectorises the work-items (an 8-step binary search per channel did not). */
#define SRGB_SHIFT 15
inline uchar srgb8(float v, global const uchar *restrict lut, global const float *restrict thresholds)
{
    /* selects, not fmin/fmax calls (NaN compares false: -> 0) */
    const float u0 = v > 0.0f ? v : 0.0f;
    const float u = u0 < 1.0f ? u0 : 1.0f;
    const uint c = lut[as_uint(u) >> SRGB_SHIFT];
    return (uchar)(c + (u >= thresholds[c] ? 1u : 0u));
}

typedef uchar uchar16u __attribute__((ext_vector_type(16), aligned(1)));

/* Reinhard et al. 2002 eq. 4: display luminance of the scaled luminance lm (scalar or vector) */
#define REINHARD_LD(lm, inv_white2) ((lm) * (1.0f + (lm) * (inv_white2)) / (1.0f + (lm)))

/* 16 pixels per work-item: the interleaved RGB read as three float16 and
 * de-interleaved by shuffles, the tone curve on vectors, srgb8 lane by lane,
 * the 48 output bytes interleaved back and stored as three uchar16. A last
 * partial vector goes pixel by pixel. Global size ceil(npix / 16). */
kernel void reinhard_global(global const float *restrict rgb, const int npix,
                            const float scale,       /* a / Lavg */
                            const float inv_white2,  /* 1 / Lwhite^2 (scaled units) */
                            global const uchar *restrict lut,
                            global const float *restrict thresholds,
                            global uchar *restrict out)
{
    const int p0 = 16 * get_global_id(0);
    if (p0 >= npix)
        return;
    if (p0 + 16 <= npix) {
        global const float16u *v = (global const float16u *)(rgb + 3 * (size_t)p0);
        const float16 a = v[0], b = v[1], c = v[2];
        const float16 rt = __builtin_shufflevector(a, b, 0, 3, 6, 9, 12, 15, 18, 21, 24, 27, 30, -1, -1, -1, -1, -1);
        const float16 rr = POS16(__builtin_shufflevector(rt, c, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 17, 20, 23, 26, 29));
        const float16 gt = __builtin_shufflevector(a, b, 1, 4, 7, 10, 13, 16, 19, 22, 25, 28, 31, -1, -1, -1, -1, -1);
        const float16 gg = POS16(__builtin_shufflevector(gt, c, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 18, 21, 24, 27, 30));
        const float16 bt = __builtin_shufflevector(a, b, 2, 5, 8, 11, 14, 17, 20, 23, 26, 29, -1, -1, -1, -1, -1, -1);
        const float16 bb = POS16(__builtin_shufflevector(bt, c, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 16, 19, 22, 25, 28, 31));
        const float16 lw = LUM(rr, gg, bb), lm = scale * lw;
        const float16 k = lw > 0.0f ? REINHARD_LD(lm, inv_white2) / lw : (float16)(0.0f);
        const float16 r2 = k * rr, g2 = k * gg, b2 = k * bb;
        uchar16 cr, cg, cb;
#define ENC(L) cr.s##L = srgb8(r2.s##L, lut, thresholds); cg.s##L = srgb8(g2.s##L, lut, thresholds); \
               cb.s##L = srgb8(b2.s##L, lut, thresholds);
        ENC(0) ENC(1) ENC(2) ENC(3) ENC(4) ENC(5) ENC(6) ENC(7)
        ENC(8) ENC(9) ENC(a) ENC(b) ENC(c) ENC(d) ENC(e) ENC(f)
#undef ENC
        global uchar16u *o = (global uchar16u *)(out + 3 * (size_t)p0);
        const uchar16 i0 = __builtin_shufflevector(cr, cg, 0, 16, -1, 1, 17, -1, 2, 18, -1, 3, 19, -1, 4, 20, -1, 5);
        o[0] = __builtin_shufflevector(i0, cb, 0, 1, 16, 3, 4, 17, 6, 7, 18, 9, 10, 19, 12, 13, 20, 15);
        const uchar16 i1 = __builtin_shufflevector(cr, cg, 21, -1, 6, 22, -1, 7, 23, -1, 8, 24, -1, 9, 25, -1, 10, 26);
        o[1] = __builtin_shufflevector(i1, cb, 0, 21, 2, 3, 22, 5, 6, 23, 8, 9, 24, 11, 12, 25, 14, 15);
        const uchar16 i2 = __builtin_shufflevector(cr, cg, -1, 11, 27, -1, 12, 28, -1, 13, 29, -1, 14, 30, -1, 15, 31, -1);
        o[2] = __builtin_shufflevector(i2, cb, 26, 1, 2, 27, 4, 5, 28, 7, 8, 29, 10, 11, 30, 13, 14, 31);
        return;
    }
    for (int i = p0; i < npix; ++i) {
        const float r = POS1(rgb[3 * i]), g = POS1(rgb[3 * i + 1]), b = POS1(rgb[3 * i + 2]);
        const float lw = LUM(r, g, b), lm = scale * lw;
        const float k = lw > 0.0f ? REINHARD_LD(lm, inv_white2) / lw : 0.0f;
        out[3 * i] = srgb8(k * r, lut, thresholds);
        out[3 * i + 1] = srgb8(k * g, lut, thresholds);
        out[3 * i + 2] = srgb8(k * b, lut, thresholds);
    }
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
 * select-only pattern as log_lum_partial, so PoCL vectorises it (a
 * grid-stride loop with fmin/fmax calls and a local-memory tree does not). */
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
