/* Drago, Myszkowski, Annen & Chiba 2003, "Adaptive Logarithmic Mapping For
 * Displaying High Contrast Scenes", eq. (4):
 *   Ld = (Ldmax / 100) / log10(Lwmax + 1) * ln(Lw + 1) / ln(2 + 8 (Lw / Lwmax)^(ln b / ln 0.5))
 * with Lw the world luminance over its log-average (world adaptation) and
 * Lwmax its maximum. Writes k = Ld / Lw(unscaled) for tonemap.cl's encoder.
 */

kernel void drago_scale(global const float *restrict lum, const int npix,
                        const float inv_lwa,     /* 1 / log-average luminance */
                        const float inv_lwmax,   /* 1 / Lwmax (adapted units) */
                        const float norm,        /* (Ldmax / 100) / log10(Lwmax + 1) */
                        const float p,           /* ln(bias) / ln(0.5) */
                        global float *restrict k)
{
    const int i = get_global_id(0);
    if (i >= npix)
        return;
    const float y = lum[i];
    /* branch-free (keeps PoCL's vectorised maths): black pixels get k = 0 */
    const float lw = fmax(y, 1e-30f) * inv_lwa;
    const float ld = norm * log1p(lw) / log(2.0f + 8.0f * exp2(p * log2(lw * inv_lwmax)));
    k[i] = y > 0.0f ? ld / y : 0.0f;
}
