/* Reinhard, Stark, Shirley & Ferwerda 2002, "Photographic Tone Reproduction
 * for Digital Images": the local operator (automatic dodging and burning),
 * eq. (5)-(9).
 *
 * pad_luminance: Rec. 709 luminance of max(rgb, 0), each row padded by P
 * clamped copies of its end pixels on both sides (so the row blur needs no
 * bounds logic: P >= the largest radius).
 * blur_rows / blur_cols: separable Gaussian (host-supplied normalised taps,
 * compile-time radius R, edges clamped) of the luminance: V1(s) at each scale.
 * blur_cols_step: the column pass of V1(s_{i+1}) fused with the scale choice:
 * V = (V1 - V2) / (2^phi a / s^2 + V1) with V2(s_i) = V1(s_{i+1}); while
 * |V| < epsilon a pixel keeps taking the larger scale's V1; at the first
 * failure it stops (s_m = the last scale that passed).
 * local_scale: Ld = Lm / (1 + V1(s_m)), k = Ld / Lw for tonemap.cl's encoder
 * (chosen holds V1(s_m) of Lw; V1 of Lm is scale times it).
 * The blurs run on Lw; Lm = (a / Lavg) Lw is linear so V1(Lm) = scale V1(Lw).
 *
 * Speed (bench/NOTES.md, "Tone mapping"): R is a build option (-DR=...), so
 * the tap loops have compile-time trip counts and unroll; no builtin calls
 * (clamp, fabs) and no early return in the step, only selects, so PoCL
 * vectorises across work-items (neighbouring x = neighbouring addresses).
 */

#ifndef R
#define R 1
#endif

#define LUM(r, g, b) (0.2126f * (r) + 0.7152f * (g) + 0.0722f * (b))
#define POS(v) ((v) > 0.0f ? (v) : 0.0f)

kernel void pad_luminance(global const float *restrict rgb, const int w, const int h, const int pad,
                          global float *restrict lp)
{
    const int xp = get_global_id(0), y = get_global_id(1);
    const int wp = w + 2 * pad;
    if (xp >= wp || y >= h)
        return;
    const int x0 = xp - pad;
    const int x = x0 < 0 ? 0 : (x0 >= w ? w - 1 : x0);
    global const float *px = rgb + 3 * ((size_t)y * w + x);
    lp[(size_t)y * wp + xp] = LUM(POS(px[0]), POS(px[1]), POS(px[2]));
}

kernel void blur_rows(global const float *restrict lp, const int w, const int h, const int pad,
                      constant float *weights, global float *restrict dst)
{
    const int x = get_global_id(0), y = get_global_id(1);
    if (x >= w || y >= h)
        return;
    global const float *row = lp + (size_t)y * (w + 2 * pad) + pad + x;
    float acc = 0.0f;
#pragma unroll
    for (int j = -R; j <= R; ++j)
        acc += weights[j + R] * row[j];
    dst[(size_t)y * w + x] = acc;
}

/* Row pass, 64 outputs per work-item as four float16 rows of sums: the padded
 * row needs no bounds logic, so each tap is an unaligned vload16 and a
 * multiply-add per vector, and the four sums are independent chains (one
 * chain of 2R + 1 dependent adds per work-item left the FPU waiting: the
 * per-pixel blur_rows and a one-vector version both ran at ~1 multiply-add
 * per cycle). Each output's taps are summed in the same order as blur_rows.
 * The tail of a row (w not a multiple of 64) goes 16 lanes, then scalar. */
#define ROW_BLOCK 64
kernel void blur_rows16(global const float *restrict lp, const int w, const int h, const int pad,
                        constant float *weights, global float *restrict dst)
{
    const int x0 = ROW_BLOCK * get_global_id(0), y = get_global_id(1);
    if (x0 >= w || y >= h)
        return;
    global const float *row = lp + (size_t)y * (w + 2 * pad) + pad + x0;
    global float *out = dst + (size_t)y * w + x0;
    if (x0 + ROW_BLOCK <= w) {
        float16 a0 = (float16)(0.0f), a1 = a0, a2 = a0, a3 = a0;
#pragma unroll
        for (int j = -R; j <= R; ++j) {
            const float wj = weights[j + R];
            a0 += wj * vload16(0, row + j);
            a1 += wj * vload16(0, row + 16 + j);
            a2 += wj * vload16(0, row + 32 + j);
            a3 += wj * vload16(0, row + 48 + j);
        }
        vstore16(a0, 0, out);
        vstore16(a1, 0, out + 16);
        vstore16(a2, 0, out + 32);
        vstore16(a3, 0, out + 48);
    } else {
        int x = 0;
        for (; x + 16 <= w - x0; x += 16) {
            float16 acc = (float16)(0.0f);
            for (int j = -R; j <= R; ++j)
                acc += weights[j + R] * vload16(0, row + x + j);
            vstore16(acc, 0, out + x);
        }
        for (; x < w - x0; ++x) {
            float acc = 0.0f;
            for (int j = -R; j <= R; ++j)
                acc += weights[j + R] * row[x + j];
            out[x] = acc;
        }
    }
}

/* Column passes: one work-item per 16 columns x COL_ROWS rows, explicit
 * float16 vectors (PoCL's implicit vectoriser ran the one-pixel-per-item
 * column blur 5x slower than the row blur: every output row re-read 2R + 1
 * full image rows). Here a work-item walks down its strip, so the 2R + 1 rows
 * it reads stay in L1; the last strip (w not a multiple of 16) goes scalar. */
#define COL_ROWS 128

inline float16 col_blur16(global const float *restrict src, const int w, const int h, const int x0,
                          const int y, constant float *weights)
{
    float16 acc = (float16)(0.0f);
#pragma unroll
    for (int j = -R; j <= R; ++j) {
        const int yj = y + j;
        const int yc = yj < 0 ? 0 : (yj >= h ? h - 1 : yj);
        acc += weights[j + R] * vload16(0, src + (size_t)yc * w + x0);
    }
    return acc;
}

inline float col_blur1(global const float *restrict src, const int w, const int h, const int x,
                       const int y, constant float *weights)
{
    float acc = 0.0f;
    for (int j = -R; j <= R; ++j) {
        const int yj = y + j;
        const int yc = yj < 0 ? 0 : (yj >= h ? h - 1 : yj);
        acc += weights[j + R] * src[(size_t)yc * w + x];
    }
    return acc;
}

kernel void blur_cols(global const float *restrict src, const int w, const int h,
                      constant float *weights, global float *restrict dst)
{
    const int x0 = 16 * get_global_id(0), ya = COL_ROWS * get_global_id(1);
    const int yb = ya + COL_ROWS < h ? ya + COL_ROWS : h;
    if (x0 >= w)
        return;
    if (x0 + 16 <= w) {
        for (int y = ya; y < yb; ++y)
            vstore16(col_blur16(src, w, h, x0, y, weights), 0, dst + (size_t)y * w + x0);
    } else {
        for (int y = ya; y < yb; ++y)
            for (int x = x0; x < w; ++x)
                dst[(size_t)y * w + x] = col_blur1(src, w, h, x, y, weights);
    }
}

kernel void blur_cols_step(global const float *restrict src, const int w, const int h,
                           constant float *weights,
                           global const float *restrict b_small,  /* V1(s_i), Lw units */
                           global float *restrict b_large,        /* out: V1(s_{i+1}) */
                           global float *restrict chosen, global uchar *restrict done,
                           const float scale,   /* a / Lavg */
                           const float coef,    /* 2^phi a / s^2 */
                           const float epsilon)
{
    const int x0 = 16 * get_global_id(0), ya = COL_ROWS * get_global_id(1);
    const int yb = ya + COL_ROWS < h ? ya + COL_ROWS : h;
    if (x0 >= w)
        return;
    const float eps2 = epsilon * epsilon;
    if (x0 + 16 <= w) {
        for (int y = ya; y < yb; ++y) {
            const size_t i = (size_t)y * w + x0;
            const float16 large = col_blur16(src, w, h, x0, y, weights);
            vstore16(large, 0, b_large + i);
            const float16 small = vload16(0, b_small + i);
            const float16 v1 = scale * small;
            const float16 v = (v1 - scale * large) / (coef + v1);
            /* ok: not done before and |V| < epsilon (vector compares give -1 for true) */
            const int16 ok = (convert_int16(vload16(0, done + i)) == (int16)(0)) & (v * v < (float16)(eps2));
            vstore16(select(vload16(0, chosen + i), small, ok), 0, chosen + i);  /* Lw units */
            vstore16(convert_uchar16(ok + (int16)(1)), 0, done + i);             /* ok: 0, else 1 */
        }
    } else {
        for (int y = ya; y < yb; ++y)
            for (int x = x0; x < w; ++x) {
                const size_t i = (size_t)y * w + x;
                const float large = col_blur1(src, w, h, x, y, weights);
                b_large[i] = large;
                const float small = b_small[i];
                const float v1 = scale * small;
                const float v = (v1 - scale * large) / (coef + v1);
                const int ok = (done[i] == 0) & (v * v < eps2);
                chosen[i] = ok ? small : chosen[i];
                done[i] = (uchar)(ok ? 0 : 1);
            }
    }
}

kernel void local_scale(global const float *restrict lp, const int w, const int h, const int pad,
                        global const float *restrict chosen, const float scale, global float *restrict k)
{
    const int x = get_global_id(0), y = get_global_id(1);
    if (x >= w || y >= h)
        return;
    const size_t i = (size_t)y * w + x;
    const float lw = lp[(size_t)y * (w + 2 * pad) + pad + x];
    k[i] = lw > 0.0f ? scale / (1.0f + scale * chosen[i]) : 0.0f;  /* (Lm / (1 + V1)) / Lw */
}
