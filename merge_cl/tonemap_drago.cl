/* Drago, Myszkowski, Annen & Chiba 2003, "Adaptive Logarithmic Mapping For
 * Displaying High Contrast Scenes", eq. (4):
 *   Ld = (Ldmax / 100) / log10(Lwmax + 1) * ln(Lw + 1) / ln(2 + 8 (Lw / Lwmax)^(ln b / ln 0.5))
 * with Lw the world luminance over its log-average (world adaptation) and
 * Lwmax its maximum. Writes k = Ld / Lw(unscaled) for tonemap.cl's encoder.
 *
 * Speed: the luminance is computed here from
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

#include "fastmath.cl"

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
