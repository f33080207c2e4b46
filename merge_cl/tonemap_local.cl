/* Reinhard, Stark, Shirley & Ferwerda 2002, "Photographic Tone Reproduction
 * for Digital Images": the local operator (automatic dodging and burning),
 * eq. (5)-(9).
 *
 * blur_rows / blur_cols: separable Gaussian (host-supplied normalised taps,
 * radius r, edges clamped) of the luminance: V1(s) at each scale s.
 * activity_step: centre-surround V = (V1 - V2) / (2^phi a / s^2 + V1) with
 * V2(s_i) = V1(s_{i+1}); while |V| < epsilon a pixel keeps taking the larger
 * scale's V1; at the first failure it stops (s_m = the last scale that passed).
 * local_scale: Ld = Lm / (1 + V1(s_m)), k = Ld / Lw for tonemap.cl's encoder
 * (chosen holds V1(s_m) of Lw; V1 of Lm is scale times it).
 * The blurs run on Lw; Lm = (a / Lavg) Lw is linear so V1(Lm) = scale V1(Lw).
 */

kernel void blur_rows(global const float *restrict src, global float *restrict dst,
                      const int w, const int h, constant float *weights, const int r)
{
    const int x = get_global_id(0), y = get_global_id(1);
    if (x >= w || y >= h)
        return;
    global const float *row = src + (size_t)y * w;
    float acc = 0.0f;
    for (int j = -r; j <= r; ++j)
        acc += weights[j + r] * row[clamp(x + j, 0, w - 1)];
    dst[(size_t)y * w + x] = acc;
}

kernel void blur_cols(global const float *restrict src, global float *restrict dst,
                      const int w, const int h, constant float *weights, const int r)
{
    const int x = get_global_id(0), y = get_global_id(1);
    if (x >= w || y >= h)
        return;
    float acc = 0.0f;
    for (int j = -r; j <= r; ++j)
        acc += weights[j + r] * src[(size_t)clamp(y + j, 0, h - 1) * w + x];
    dst[(size_t)y * w + x] = acc;
}

kernel void activity_step(global const float *restrict b_small, global const float *restrict b_large,
                          global float *restrict chosen, global uchar *restrict done, const int npix,
                          const float scale,   /* a / Lavg */
                          const float coef,    /* 2^phi a / s^2 */
                          const float epsilon)
{
    const int i = get_global_id(0);
    if (i >= npix || done[i])
        return;
    const float v1 = scale * b_small[i], v2 = scale * b_large[i];
    const float v = (v1 - v2) / (coef + v1);
    if (fabs(v) < epsilon)
        chosen[i] = b_small[i];  /* kept in Lw units */
    else
        done[i] = 1;
}

kernel void local_scale(global const float *restrict lum, global const float *restrict chosen,
                        const int npix, const float scale, global float *restrict k)
{
    const int i = get_global_id(0);
    if (i >= npix)
        return;
    const float lw = lum[i];
    k[i] = lw > 0.0f ? scale / (1.0f + scale * chosen[i]) : 0.0f;  /* (Lm / (1 + V1)) / Lw */
}
