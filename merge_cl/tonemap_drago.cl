/* Drago, Myszkowski, Annen & Chiba 2003, "Adaptive Logarithmic Mapping For
 * Displaying High Contrast Scenes", eq. (4):
 *   Ld = (Ldmax / 100) / log10(Lwmax + 1) * ln(Lw + 1) / ln(2 + 8 (Lw / Lwmax)^(ln b / ln 0.5))
 * with Lw the world luminance over its log-average (world adaptation) and
 * Lwmax its maximum. Writes k = Ld / Lw(unscaled) for tonemap.cl's encoder.
 *
 * Speed (bench/NOTES.md, "Tone mapping"): the luminance is computed here from
 * the RGB map (no separate luminance pass and buffer); every logarithm is a
 * log2 (the ln 2 factors cancel in the ratio of the two logarithms); the
 * power is exp2(p log2 x); log2/exp2 are the call-free tm_log2/tm_exp2 below
 * and min/max are selects, so the work-item loop vectorises.
 * ln(1 + x) uses Goldberg's identity log1p(x) = x ln(u) / (u - 1), u = 1 + x
 * (exact to a few ulp where 1 + x rounds; Goldberg 1991, "What every computer
 * scientist should know about floating-point arithmetic", Theorem 4).
 */

#define LUM(r, g, b) (0.2126f * (r) + 0.7152f * (g) + 0.0722f * (b))
#define POS(v) ((v) > 0.0f ? (v) : 0.0f)

/* log2 and exp2 from arithmetic and bit operations only. PoCL's log2/exp2
 * are out-of-line library calls, and a call in the body stops the work-item
 * loop from being vectorised (bench/NOTES.md). x > 0 finite (normal or not):
 *   log2 x = e + log2 m, m in [sqrt(1/2), sqrt 2), ln m = 2 atanh t,
 *   t = (m - 1) / (m + 1), |t| < 0.1716, series to t^9 (truncation < 4e-10);
 *   2^x = 2^n 2^f, n = round(x), |f| <= 1/2, Taylor of e^(f ln 2) to degree 7
 *   (truncation < 6e-9 relative), 2^n assembled in the exponent bits
 *   (x clamped to [-126, 127]).  Abramowitz & Stegun 4.1.28 (atanh series)
 *   and 4.2.1 (exponential series). */
inline float tm_log2(float x)
{
    const float xs = x < 1.17549435e-38f ? x * 16777216.0f : x;   /* subnormal: scale by 2^24 */
    const int bits = as_int(xs);
    int e = ((bits >> 23) & 0xff) - 127 - (x < 1.17549435e-38f ? 24 : 0);
    float m = as_float((bits & 0x007fffff) | 0x3f800000);          /* [1, 2) */
    const int big = m > 1.41421356f;
    m = big ? 0.5f * m : m;
    e += big;
    const float t = (m - 1.0f) / (m + 1.0f), t2 = t * t;
    const float s = t * (2.0f + t2 * (0.666666667f + t2 * (0.4f + t2 * (0.285714286f + t2 * 0.222222222f))));
    return (float)e + s * 1.44269504f;
}

inline float tm_exp2(float x)
{
    const float xc = x < -126.0f ? -126.0f : (x > 127.0f ? 127.0f : x);
    const int n = (int)(xc + (xc >= 0.0f ? 0.5f : -0.5f));
    const float f = (xc - (float)n) * 0.693147181f;
    const float p = 1.0f + f * (1.0f + f * (0.5f + f * (0.166666667f + f * (0.0416666667f
                    + f * (0.00833333333f + f * (0.00138888889f + f * 0.000198412698f))))));
    return p * as_float((n + 127) << 23);
}

kernel void drago_scale(global const float *restrict rgb, const int npix,
                        const float inv_lwa,     /* 1 / log-average luminance */
                        const float inv_lwmax,   /* 1 / Lwmax (adapted units) */
                        const float norm,        /* (Ldmax / 100) / log10(Lwmax + 1) */
                        const float p,           /* ln(bias) / ln(0.5) */
                        global float *restrict k)
{
    const int i = get_global_id(0);
    if (i >= npix)
        return;
    const float y = LUM(POS(rgb[3 * i]), POS(rgb[3 * i + 1]), POS(rgb[3 * i + 2]));
    /* branch-free: black pixels get k = 0 */
    const float lw = (y > 1e-30f ? y : 1e-30f) * inv_lwa;
    const float u = 1.0f + lw;
    /* log2(1 + lw), Goldberg's form (u == 1: log2(1 + x) ~ x / ln 2) */
    const float l1 = u == 1.0f ? lw * 1.4426950408889634f : tm_log2(u) * (lw / (u - 1.0f));
    const float den = tm_log2(2.0f + 8.0f * tm_exp2(p * tm_log2(lw * inv_lwmax)));
    k[i] = y > 0.0f ? norm * l1 / (den * y) : 0.0f;
}
