/* Reinhard et al. 2002 global photographic operator, for previews.
 *
 * Pass 1 (log_lum_partial): per work-group sums of ln(delta + Lw) and the
 * maximum of Lw, reduced on the host -> log-average luminance Lavg.
 * Pass 2 (reinhard_global): Lm = a Lw / Lavg,
 *     Ld = Lm (1 + Lm / Lwhite^2) / (1 + Lm),
 * colour scaled by Ld / Lw, then encoded with the sRGB transfer function
 * (IEC 61966-2-1) into 8-bit RGB.
 * Lw = 0.2126 R + 0.7152 G + 0.0722 B (linear Rec. 709 / sRGB primaries).
 */

#define LUM(r, g, b) (0.2126f * (r) + 0.7152f * (g) + 0.0722f * (b))

kernel void log_lum_partial(global const float *restrict rgb, const int npix,
                            const float delta, global float *restrict partial_sum,
                            global float *restrict partial_max,
                            local float *scratch_sum, local float *scratch_max)
{
    const int lid = get_local_id(0);
    const int lsz = get_local_size(0);
    float s = 0.0f, m = 0.0f;
    for (int i = get_global_id(0); i < npix; i += get_global_size(0)) {
        const float l = LUM(rgb[3 * i], rgb[3 * i + 1], rgb[3 * i + 2]);
        s += log(delta + fmax(l, 0.0f));
        m = fmax(m, l);
    }
    scratch_sum[lid] = s;
    scratch_max[lid] = m;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int off = lsz / 2; off > 0; off >>= 1) {
        if (lid < off) {
            scratch_sum[lid] += scratch_sum[lid + off];
            scratch_max[lid] = fmax(scratch_max[lid], scratch_max[lid + off]);
        }
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid == 0) {
        partial_sum[get_group_id(0)] = scratch_sum[0];
        partial_max[get_group_id(0)] = scratch_max[0];
    }
}

inline float srgb_encode(float v)
{
    v = clamp(v, 0.0f, 1.0f);
    return v <= 0.0031308f ? 12.92f * v : 1.055f * pow(v, 1.0f / 2.4f) - 0.055f;
}

kernel void reinhard_global(global const float *restrict rgb, const int npix,
                            const float scale,       /* a / Lavg */
                            const float inv_white2,  /* 1 / Lwhite^2 (scaled units) */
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
    out[3 * i] = (uchar)(255.0f * srgb_encode(k * r) + 0.5f);
    out[3 * i + 1] = (uchar)(255.0f * srgb_encode(k * g) + 0.5f);
    out[3 * i + 2] = (uchar)(255.0f * srgb_encode(k * b) + 0.5f);
}
