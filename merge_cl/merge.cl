/* Radiance merge (Debevec & Malik 1997, eq. 6), one work-item per output pixel.
 *
 *   ln E(x) = sum_k w_k(Z_k) (ln g(Z_k) - ln dt_k) / sum_k w_k(Z_k)
 *
 * with Z_k the code of frame k at x - offset_k (offsets from alignment are
 * applied here: no shifted copies of the frames exist).  Everything that
 * depends on the frame, channel and code is folded by the host into tables:
 *
 *   tab[k][c][z]   8-bit: ln g_c(z) - ln dt_k;  16-bit: g_c(z) / dt_k
 *   w_tab          8-bit: w_k,c(z) (NFRAMES x 3 x 256): hat, hat x dt or the
 *                  inverse variance of ln E from the noise model, already zero
 *                  at code 0 and from the white-level cut-off up;
 *                  16-bit: 8 parameters per frame and channel (see W16_*),
 *                  the weight is evaluated here from the code.
 *   guard[k][c]    the radiance (8-bit: its log) at which frame k reaches the
 *                  channel's cut-off: g_c(cut_c) / dt_k.
 *   order[i]       frame indices by increasing exposure time.
 *
 * Saturation guard (after Luminance HDR's anti-saturation, PR #263): walking
 * the frames from short to long, when the next darker frame's radiance
 * predicts that this frame reaches the cut-off in ANY channel (or the darker
 * frame is itself cut off in a channel), this frame's weights at the pixel
 * are multiplied by GUARD_FACTOR in all three channels, so a pixel's channels
 * come from the same frames and a clipping channel cannot tint a highlight.
 * (Lowered, not zeroed: where a lone guarded sample is all there is, it still
 * beats the clipped fallback.)
 *
 * Noise-optimal weights (NOISE_W) follow Granados et al. 2010: a weight
 * computed from the measured code is correlated with that sample's noise
 * (a sample that read high gets more weight), which biases dark pixels up.
 * So after the first pass (weights from the measured codes) each further pass
 * recomputes the weight of every valid sample from the signal predicted by
 * the previous estimate, s = E * dt_k / g(white):
 *     w = s^2 / (gain_k * s + var0_k,c(z))
 * var0 = read^2 + quantisation variance of the measured code (8-bit: the
 * table ntab[k][c][0..255], with ntab[k][c][256] = dt_k / g_c(white) and
 * ntab[k][c][257] = gain_k; 16-bit: the W16_* parameters).
 *
 * A channel whose weights are all zero (clipped in every frame, or covered by
 * no frame) takes its value from the shortest exposure when that one is
 * clipped high, otherwise from the longest: never 0, NaN or Inf. The pixel's
 * flag records which (bit 0: high, bit 1: low). A pixel clipped high in all
 * three channels is neutral: every channel gets the largest of the three.
 *
 * 16-bit input (IS16): the code is v / 257 on the same 0..255 scale and the
 * radiance table is interpolated linearly between codes (in the linear domain of g).
 */

#ifndef MAX_FRAMES
#define MAX_FRAMES 32
#endif

#define GUARD_FACTOR 1e-4f

/* 16-bit weight parameters, per frame and channel */
#define W16_S 0      /* linear radiance -> signal s (fraction of white): dt_k / g(white) */
#define W16_GAIN 1   /* shot-noise variance per unit s */
#define W16_VAR0 2   /* read + quantisation variance of s */
#define W16_HAT 3    /* hat scale (1, or dt_k / dt_max) */
#define W16_U 4      /* v -> hat abscissa on 0..255: 255 / white */
#define W16_CUT 5    /* first value not trusted (white less margin) */
#define W16_NPAR 8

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
    global const float *restrict w_tab,   /* 8-bit: weights; 16-bit: parameters */
    global const float *restrict guard,   /* nframes x 3 */
    global const int *restrict order,     /* frames by increasing dt */
    global const float *restrict ntab,    /* 8-bit NOISE_W: nframes x 3 x 258 */
    const int npass,
    const int shortest,
    const int longest,
    const int use_guard,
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

    float sw[3] = {0.0f, 0.0f, 0.0f};
    float sl[3] = {0.0f, 0.0f, 0.0f};
    float est[3] = {0.0f, 0.0f, 0.0f};
    uint guarded = 0;  /* bit k: frame k guarded at this pixel (decided in the first pass) */

    for (int pass = 0; pass < npass; ++pass) {
    if (pass > 0) {
        for (int c = 0; c < 3; ++c) {
            est[c] = sw[c] > 0.0f ? exp(sl[c] / sw[c]) : 0.0f;
            sw[c] = 0.0f;
            sl[c] = 0.0f;
        }
    }
    /* previous (darker) frame at this pixel: radiance (log for 8-bit) and cut-off state */
    float pe[3] = {0.0f, 0.0f, 0.0f};
    int pz[3] = {0, 0, 0};     /* 1: usable (code > 0), 2: cut off */
    int have_prev = 0;

    for (int i = 0; i < nframes; ++i) {
        const int k = order[i];
        const int sx = x - offsets[2 * k];
        const int sy = y - offsets[2 * k + 1];
        if (sx < 0 || sy < 0 || sx >= width || sy >= height) {
            have_prev = 0;
            continue;
        }
        global const pix_t *p = frames[k] + 3 * ((size_t)sy * width + sx);
        global const float *lt = tab + k * 768;
        global const float *gk = guard + 3 * k;
        float w[3], l[3], e[3];
        int st[3];
        for (int c = 0; c < 3; ++c) {
#ifdef IS16
            global const float *wp = w_tab + (k * 3 + c) * W16_NPAR;
            const int v = p[c];
            const int ii = min(v / 257, 254);
            const float fr = (float)(v - 257 * ii) / 257.0f;
            const float lin = mix(lt[c * 256 + ii], lt[c * 256 + ii + 1], fr);
            float wc;
            const int cut = (float)v >= wp[W16_CUT];
            if (v == 0 || cut) {
                wc = 0.0f;
            } else {
#ifdef NOISE_W
                const float s = (pass > 0 ? est[c] : lin) * wp[W16_S];
                wc = s * s / (wp[W16_GAIN] * s + wp[W16_VAR0]);
#else
                const float u = (float)v * wp[W16_U];
                wc = wp[W16_HAT] * fmin(u, 255.0f - u);
#endif
            }
            w[c] = wc;
            l[c] = log(lin);
            e[c] = lin;
            st[c] = cut ? 2 : (v > 0 ? 1 : 0);
#else
            const int z = p[c];
            const float w0 = w_tab[(k * 3 + c) * 256 + z];
            float wc = w0;
#ifdef NOISE_W
            if (pass > 0 && w0 > 0.0f) {
                global const float *nt = ntab + (k * 3 + c) * 258;
                const float s = est[c] * nt[256];
                wc = s * s / (nt[257] * s + nt[z]);
            }
#endif
            w[c] = wc;
            l[c] = lt[c * 256 + z];
            e[c] = l[c];
            /* cut off: zero weight at a non-zero code */
            st[c] = (z > 0) ? (w0 > 0.0f ? 1 : 2) : 0;
#endif
        }
        float gf = 1.0f;
        if (pass == 0) {
            if (use_guard && have_prev) {
                for (int c = 0; c < 3; ++c) {
                    if (pz[c] == 2 || (pz[c] == 1 && pe[c] >= gk[c]))
                        gf = GUARD_FACTOR;
                }
            }
            if (gf != 1.0f)
                guarded |= 1u << k;
        } else if (guarded & (1u << k)) {
            gf = GUARD_FACTOR;  /* same decision as in the first pass */
        }
        for (int c = 0; c < 3; ++c) {
            const float wc = w[c] * gf;
            sw[c] += wc;
            sl[c] += wc * l[c];
            pe[c] = e[c];
            pz[c] = st[c];
        }
        have_prev = 1;
    }
    }

    uchar flag = 0;
    int nhigh = 0;
    float v[3];
    const size_t o = 3 * ((size_t)y * width + x);
    for (int c = 0; c < 3; ++c) {
        if (sw[c] > 0.0f) {
            v[c] = exp(sl[c] / sw[c]);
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
            v[c] = mix(tab[kk * 768 + c * 256 + i], tab[kk * 768 + c * 256 + i + 1], fr);
#else
            v[c] = exp(tab[kk * 768 + c * 256 + z]);
#endif
            flag |= high ? 1 : 2;
            nhigh += high;
        }
    }
    if (nhigh == 3) {
        const float m = fmax(v[0], fmax(v[1], v[2]));
        v[0] = v[1] = v[2] = m;
    }
    out[o] = v[0];
    out[o + 1] = v[1];
    out[o + 2] = v[2];
    flags[(size_t)y * width + x] = flag;
}
