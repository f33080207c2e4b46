/* Reinhard et al. 2002 global photographic operator, for previews.
 *
 * Pass 1 (log_lum_partial): per work-group sums of ln(delta + Lw) and the
 * maximum of Lw, reduced on the host -> log-average luminance Lavg.
 * Pass 2 (reinhard_global): Lm = a Lw / Lavg,
 *     Ld = Lm (1 + Lm / Lwhite^2) / (1 + Lm),
 * colour scaled by Ld / Lw, then encoded with the sRGB transfer function
 * (IEC 61966-2-1) into 8-bit RGB (srgb8: exact rounding by threshold search).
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

/* 8-bit sRGB code of a linear value: round(255 * srgb(v)) is the number of
 * code boundaries at or below v. thresholds[c] (c = 0..255) is the linear value
 * whose sRGB encoding is (c + 0.5) / 255 (thresholds[255] = +inf), computed on
 * the host in float64, so an 8-step binary search gives the rounded code
 * exactly, without a pow per channel (slow on PoCL). */
inline uchar srgb8(float v, constant float *thresholds)
{
    int lo = 0;
    for (int step = 128; step > 0; step >>= 1)
        if (v >= thresholds[lo + step - 1])
            lo += step;
    return (uchar)lo;
}

kernel void reinhard_global(global const float *restrict rgb, const int npix,
                            const float scale,       /* a / Lavg */
                            const float inv_white2,  /* 1 / Lwhite^2 (scaled units) */
                            constant float *thresholds,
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
    out[3 * i] = srgb8(k * r, thresholds);
    out[3 * i + 1] = srgb8(k * g, thresholds);
    out[3 * i + 2] = srgb8(k * b, thresholds);
}

/* ---- shared by the other operators (tonemap_local.cl, tonemap_drago.cl,
 * tonemap_durand.cl): each computes a per-pixel colour scale k = Ld / Lw and
 * this kernel encodes max(k * rgb, 0) with the sRGB transfer function. */
kernel void scale_to_srgb8(global const float *restrict rgb, global const float *restrict k,
                           const int npix, constant float *thresholds, global uchar *restrict out)
{
    const int i = get_global_id(0);
    if (i >= npix)
        return;
    const float s = k[i];
    for (int c = 0; c < 3; ++c)
        out[3 * i + c] = srgb8(s * rgb[3 * i + c], thresholds);
}

/* Rec. 709 luminance of non-negative RGB, one float per pixel. */
kernel void luminance709(global const float *restrict rgb, const int npix, global float *restrict lum)
{
    const int i = get_global_id(0);
    if (i >= npix)
        return;
    lum[i] = LUM(fmax(rgb[3 * i], 0.0f), fmax(rgb[3 * i + 1], 0.0f), fmax(rgb[3 * i + 2], 0.0f));
}

/* Per work-group minimum and maximum of a float image (reduced on the host). */
kernel void minmax_partial(global const float *restrict x, const int n,
                           global float *restrict partial_min, global float *restrict partial_max,
                           local float *scratch_min, local float *scratch_max)
{
    const int lid = get_local_id(0);
    const int lsz = get_local_size(0);
    float lo = INFINITY, hi = -INFINITY;
    for (int i = get_global_id(0); i < n; i += get_global_size(0)) {
        lo = fmin(lo, x[i]);
        hi = fmax(hi, x[i]);
    }
    scratch_min[lid] = lo;
    scratch_max[lid] = hi;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int off = lsz / 2; off > 0; off >>= 1) {
        if (lid < off) {
            scratch_min[lid] = fmin(scratch_min[lid], scratch_min[lid + off]);
            scratch_max[lid] = fmax(scratch_max[lid], scratch_max[lid + off]);
        }
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid == 0) {
        partial_min[get_group_id(0)] = scratch_min[0];
        partial_max[get_group_id(0)] = scratch_max[0];
    }
}
