/* Debevec & Malik 1997 radiance merge, one work-item per output pixel.
 *
 *   ln E(x) = sum_k w_k(Z_k) (ln g(Z_k) - ln dt_k) / sum_k w_k(Z_k)
 *
 * with Z_k the code of frame k at x - offset_k (offsets from alignment are
 * applied here: no shifted copies of the frames exist).  The host folds
 * ln dt_k and the weighting (hat, or hat x dt) into per-frame tables:
 *
 *   lnE_tab[k][c][z] = ln g_c(z) - ln dt_k       (float, NFRAMES x 3 x 256)
 *   w_tab[k][z]      = w(z) * s_k                (float, NFRAMES x 256)
 *
 * A channel whose weights are all zero (clipped in every frame, or covered by
 * no frame) takes its value from the shortest exposure when that one is
 * clipped high, otherwise from the longest: never 0, NaN or Inf. The pixel's
 * flag records which (bit 0: high, bit 1: low).
 *
 * 16-bit input (IS16): the code is v / 257 on the same 0..255 scale and the
 * tables are interpolated linearly between codes (in the linear domain of g).
 */

#ifndef MAX_FRAMES
#define MAX_FRAMES 32
#endif

#ifdef IS16
typedef ushort pix_t;
#else
typedef uchar pix_t;
#endif

#define FRAME_PARAM(i) global const pix_t *restrict f##i

kernel void merge_debevec(
    FRAME_PARAM(0), FRAME_PARAM(1), FRAME_PARAM(2), FRAME_PARAM(3),
    FRAME_PARAM(4), FRAME_PARAM(5), FRAME_PARAM(6), FRAME_PARAM(7),
    FRAME_PARAM(8), FRAME_PARAM(9), FRAME_PARAM(10), FRAME_PARAM(11),
    FRAME_PARAM(12), FRAME_PARAM(13), FRAME_PARAM(14), FRAME_PARAM(15),
    FRAME_PARAM(16), FRAME_PARAM(17), FRAME_PARAM(18), FRAME_PARAM(19),
    FRAME_PARAM(20), FRAME_PARAM(21), FRAME_PARAM(22), FRAME_PARAM(23),
    FRAME_PARAM(24), FRAME_PARAM(25), FRAME_PARAM(26), FRAME_PARAM(27),
    FRAME_PARAM(28), FRAME_PARAM(29), FRAME_PARAM(30), FRAME_PARAM(31),
    const int nframes,
    const int width,
    const int height,
    global const int *restrict offsets,   /* nframes x (dx, dy) */
    global const float *restrict tab,     /* 8-bit: ln E table; 16-bit: g(z)/dt table */
    global const float *restrict w_tab,
    const int shortest,
    const int longest,
    global float *restrict out,           /* H x W x 3 */
    global uchar *restrict flags)         /* H x W */
{
    const int x = get_global_id(0);
    const int y = get_global_id(1);
    if (x >= width || y >= height)
        return;

    global const pix_t *frames[MAX_FRAMES] = {
        f0, f1, f2, f3, f4, f5, f6, f7, f8, f9, f10, f11, f12, f13, f14, f15,
        f16, f17, f18, f19, f20, f21, f22, f23, f24, f25, f26, f27, f28, f29, f30, f31};

    float sw0 = 0.0f, sw1 = 0.0f, sw2 = 0.0f;
    float sl0 = 0.0f, sl1 = 0.0f, sl2 = 0.0f;

    for (int k = 0; k < nframes; ++k) {
        const int sx = x - offsets[2 * k];
        const int sy = y - offsets[2 * k + 1];
        if (sx < 0 || sy < 0 || sx >= width || sy >= height)
            continue;
        global const pix_t *p = frames[k] + 3 * ((size_t)sy * width + sx);
        global const float *lt = tab + k * 768;
        global const float *wt = w_tab + k * 256;
#ifdef IS16
        for (int c = 0; c < 3; ++c) {
            /* exact integer index and fraction: v = 257 i + r */
            const int v = p[c];
            const int i = min(v / 257, 254);
            const float fr = (float)(v - 257 * i) / 257.0f;
            const float w = mix(wt[i], wt[i + 1], fr);
            const float l = log(mix(lt[c * 256 + i], lt[c * 256 + i + 1], fr));
            if (c == 0) { sw0 += w; sl0 += w * l; }
            else if (c == 1) { sw1 += w; sl1 += w * l; }
            else { sw2 += w; sl2 += w * l; }
        }
#else
        const int z0 = p[0], z1 = p[1], z2 = p[2];
        const float w0 = wt[z0], w1 = wt[z1], w2 = wt[z2];
        sw0 += w0; sl0 += w0 * lt[z0];
        sw1 += w1; sl1 += w1 * lt[256 + z1];
        sw2 += w2; sl2 += w2 * lt[512 + z2];
#endif
    }

    float sw[3] = {sw0, sw1, sw2};
    float sl[3] = {sl0, sl1, sl2};
    uchar flag = 0;
    const size_t o = 3 * ((size_t)y * width + x);
    for (int c = 0; c < 3; ++c) {
        float v;
        if (sw[c] > 0.0f) {
            v = exp(sl[c] / sw[c]);
        } else {
            /* Clipped in every frame (or covered by none): take the shortest
             * exposure if it is clipped high, else the longest. Coordinates are
             * clamped so that a pixel no frame covers still gets a value. */
            const int ks = shortest;
            int sx = clamp(x - offsets[2 * ks], 0, width - 1);
            int sy = clamp(y - offsets[2 * ks + 1], 0, height - 1);
            const float zs = (float)frames[ks][3 * ((size_t)sy * width + sx) + c];
#ifdef IS16
            const int high = zs >= 127.5f * 257.0f;
#else
            const int high = zs >= 127.5f;
#endif
            const int kk = high ? shortest : longest;
            sx = clamp(x - offsets[2 * kk], 0, width - 1);
            sy = clamp(y - offsets[2 * kk + 1], 0, height - 1);
            const pix_t z = frames[kk][3 * ((size_t)sy * width + sx) + c];
#ifdef IS16
            const int i = min((int)z / 257, 254);
            const float fr = (float)((int)z - 257 * i) / 257.0f;
            v = mix(tab[kk * 768 + c * 256 + i], tab[kk * 768 + c * 256 + i + 1], fr);
#else
            v = exp(tab[kk * 768 + c * 256 + z]);
#endif
            flag |= high ? 1 : 2;
        }
        out[o + c] = v;
    }
    flags[(size_t)y * width + x] = flag;
}
