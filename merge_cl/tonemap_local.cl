/* Reinhard, Stark, Shirley & Ferwerda 2002, "Photographic Tone Reproduction
 * for Digital Images": the local operator (automatic dodging and burning),
 * eq. (5)-(9).
 *
 * Layout: every plane (luminance blurs, the chosen V1, the done flags) has a
 * row stride WS = the width rounded up to 16, so each row starts on a 64-byte
 * boundary and 16 columns are one aligned float16 (PoCL lowers
 * vload16 / vstore16 on a plain pointer element by element, several times
 * slower than a float16 pointer).  Columns w .. WS-1 are
 * computed like the others (from clamped copies of the last pixel) and never
 * read back.
 *
 * pad_luminance: Rec. 709 luminance of max(rgb, 0), each row padded by P
 * clamped copies of its end pixels on both sides (row stride WP = P + WS + P,
 * P a multiple of 16 >= the largest radius + 16, so the row blur needs no
 * bounds logic).
 * blur_rows: separable Gaussian (host-supplied normalised taps, compile-time
 * radius R) along the rows: 16 outputs per work-item from aligned float16
 * loads, tap j taken from the concatenation of two neighbouring vectors
 * shifted by j mod 16 (a compile-time swizzle once the tap loop is unrolled).
 * blur_cols: the same along the columns, edges clamped; one work-item per 16
 * columns x COL_ROWS rows walks down its strip, so the 2R + 1 rows it reads
 * stay in L1 (64-column strips, four sums per item, were no faster).  The taps of every output are summed in order j = -R .. R.
 * blur_cols_step: the column pass of V1(s_{i+1}) fused with the scale choice:
 * V = (V1 - V2) / (2^phi a / s^2 + V1) with V2(s_i) = V1(s_{i+1}); while
 * |V| < epsilon a pixel keeps taking the larger scale's V1; at the first
 * failure it stops (s_m = the last scale that passed).
 * local_scale: Ld = Lm / (1 + V1(s_m)), k = Ld / Lw for tonemap.cl's encoder
 * (chosen holds V1(s_m) of Lw; V1 of Lm is scale times it); k is written
 * with row stride w (the encoder's layout).
 * The blurs run on Lw; Lm = (a / Lavg) Lw is linear so V1(Lm) = scale V1(Lw).
 *
 * R is a build option (-DR=...), so the tap loops have compile-time trip
 * counts and unroll; no builtin calls (clamp, fabs) and no early return in
 * the step, only selects.
 */

#ifndef R
#define R 1
#endif

#define LUM(r, g, b) (0.2126f * (r) + 0.7152f * (g) + 0.0722f * (b))
#define POS(v) ((v) > 0.0f ? (v) : 0.0f)

kernel void pad_luminance(global const float *restrict rgb, const int w, const int h, const int pad,
                          const int wp, global float *restrict lp)
{
    const int xp = get_global_id(0), y = get_global_id(1);
    if (xp >= wp || y >= h)
        return;
    const int x0 = xp - pad;
    const int x = x0 < 0 ? 0 : (x0 >= w ? w - 1 : x0);
    global const float *px = rgb + 3 * ((size_t)y * w + x);
    lp[(size_t)y * wp + xp] = LUM(POS(px[0]), POS(px[1]), POS(px[2]));
}

/* shift16(a, b, s) = elements s .. s+15 of the 32-element concatenation a b */
inline float16 shift16(const float16 a, const float16 b, const int s)
{
    switch (s) {
    case 0: return a;
    case 1: return (float16)(a.s1234, a.s5678, a.s9abc, a.sdef, b.s0);
    case 2: return (float16)(a.s2345, a.s6789, a.sabcd, a.sef, b.s01);
    case 3: return (float16)(a.s3456, a.s789a, a.sbcde, a.sf, b.s012);
    case 4: return (float16)(a.s4567, a.s89ab, a.scdef, b.s0123);
    case 5: return (float16)(a.s5678, a.s9abc, a.sdef, b.s0123, b.s4);
    case 6: return (float16)(a.s6789, a.sabcd, a.sef, b.s0123, b.s45);
    case 7: return (float16)(a.s789a, a.sbcde, a.sf, b.s0123, b.s456);
    case 8: return (float16)(a.s89ab, a.scdef, b.s0123, b.s4567);
    case 9: return (float16)(a.s9abc, a.sdef, b.s0123, b.s4567, b.s8);
    case 10: return (float16)(a.sabcd, a.sef, b.s0123, b.s4567, b.s89);
    case 11: return (float16)(a.sbcde, a.sf, b.s0123, b.s4567, b.s89a);
    case 12: return (float16)(a.scdef, b.s0123, b.s4567, b.s89ab);
    case 13: return (float16)(a.sdef, b.s0123, b.s4567, b.s89ab, b.sc);
    case 14: return (float16)(a.sef, b.s0123, b.s4567, b.s89ab, b.scd);
    case 15: return (float16)(a.sf, b.s0123, b.s4567, b.s89ab, b.scde);
    default: return a;
    }
}

kernel void blur_rows(global const float *restrict lp, const int ws, const int h, const int pad, const int wp,
                      constant float *weights, global float *restrict dst)
{
    const int x0 = 16 * get_global_id(0), y = get_global_id(1);
    if (x0 >= ws || y >= h)
        return;
    global const float16 *row = (global const float16 *)(lp + (size_t)y * wp + pad + x0);
    float16 acc = (float16)(0.0f);
#pragma unroll
    for (int j = -R; j <= R; ++j) {
        const int q = (j + 16 * 64) / 16 - 64;  /* floor(j / 16), R < 1024 */
        acc += weights[j + R] * shift16(row[q], row[q + 1], j - 16 * q);
    }
    ((global float16 *)(dst + (size_t)y * ws))[x0 / 16] = acc;
}

#define COL_ROWS 128

inline float16 col_blur16(global const float16 *restrict src, const int ws16, const int h, const int v,
                          const int y, constant float *weights)
{
    float16 acc = (float16)(0.0f);
#pragma unroll
    for (int j = -R; j <= R; ++j) {
        const int yj = y + j;
        const int yc = yj < 0 ? 0 : (yj >= h ? h - 1 : yj);
        acc += weights[j + R] * src[(size_t)yc * ws16 + v];
    }
    return acc;
}

kernel void blur_cols(global const float16 *restrict src, const int ws, const int h,
                      constant float *weights, global float16 *restrict dst)
{
    const int ws16 = ws / 16;
    const int v = get_global_id(0), ya = COL_ROWS * get_global_id(1);
    const int yb = ya + COL_ROWS < h ? ya + COL_ROWS : h;
    if (v >= ws16)
        return;
    for (int y = ya; y < yb; ++y)
        dst[(size_t)y * ws16 + v] = col_blur16(src, ws16, h, v, y, weights);
}

kernel void blur_cols_step(global const float16 *restrict src, const int ws, const int h,
                           constant float *weights,
                           global const float16 *restrict b_small,  /* V1(s_i), Lw units */
                           global float16 *restrict b_large,        /* out: V1(s_{i+1}) */
                           global float16 *restrict chosen, global uchar16 *restrict done,
                           const float scale,   /* a / Lavg */
                           const float coef,    /* 2^phi a / s^2 */
                           const float epsilon)
{
    const int ws16 = ws / 16;
    const int v = get_global_id(0), ya = COL_ROWS * get_global_id(1);
    const int yb = ya + COL_ROWS < h ? ya + COL_ROWS : h;
    if (v >= ws16)
        return;
    const float eps2 = epsilon * epsilon;
    for (int y = ya; y < yb; ++y) {
        const size_t i = (size_t)y * ws16 + v;
        const float16 large = col_blur16(src, ws16, h, v, y, weights);
        b_large[i] = large;
        const float16 small = b_small[i];
        const float16 v1 = scale * small;
        const float16 vv = (v1 - scale * large) / (coef + v1);
        /* ok: not done before and |V| < epsilon (vector compares give -1 for true) */
        const int16 ok = (convert_int16(done[i]) == (int16)(0)) & (vv * vv < (float16)(eps2));
        chosen[i] = select(chosen[i], small, ok);           /* Lw units */
        done[i] = convert_uchar16(ok + (int16)(1));         /* ok: 0, else 1 */
    }
}

kernel void local_scale(global const float *restrict lp, const int w, const int h, const int pad, const int wp,
                        const int ws, global const float *restrict chosen, const float scale,
                        global float *restrict k)
{
    const int x = get_global_id(0), y = get_global_id(1);
    if (x >= w || y >= h)
        return;
    const float lw = lp[(size_t)y * wp + pad + x];
    k[(size_t)y * w + x] = lw > 0.0f ? scale / (1.0f + scale * chosen[(size_t)y * ws + x]) : 0.0f;  /* (Lm / (1 + V1)) / Lw */
}
