/* Ghost detection statistic, one work-item per pixel (Reinhard et al., "High
 * Dynamic Range Imaging", 2nd ed., sec. 5.4: variance-based ghost detection;
 * here the variance is weighted by, and compared with, the noise model).
 *
 * Per channel, over the frames that cover the pixel with a usable code,
 * l_k = ln E from frame k (exposure-normalised), v_k its variance from the
 * noise model (1 / w_k, w_k the inverse-variance table) plus a floor for
 * curve error, and the weighted mean m = sum(l_k / v_k) / sum(1 / v_k):
 *
 *     chi2 = sum_k (l_k - m)^2 / v_k,   stat = max_c chi2_c / (n_c - 1)
 *
 * over the channels with n_c >= 2 usable frames; -1 where there is none
 * (frames that agree exactly score 0, which is a statistic).
 *
 * A static pixel has stat ~ 1; a moving object makes the frames disagree.
 *
 * Tables: tab as in merge.cl (8-bit ln E; 16-bit g/dt, interpolated at v/257);
 * w_tab[k][c][u] the inverse variance of ln E, 0 where unusable; 8-bit u = z,
 * 16-bit u = v * uscale[c] (the table spans 0..white) interpolated.
 */

#include "frames.cl"

kernel void ghost_stat(
    FRAME_PARAMS,
    const int nframes,
    const int width,
    const int height,
    global const int *restrict offsets,
    global const float *restrict tab,
    global const float *restrict w_tab,
    const float us0, const float us1, const float us2,
    const float floor2,
    global float *restrict stat)
{
    const int x = get_global_id(0);
    const int y = get_global_id(1);
    if (x >= width || y >= height)
        return;
    global const pix_t *frames[MAX_FRAMES] = FRAME_POINTERS;
    const float us[3] = {us0, us1, us2};
    float best = -1.0f;  /* no channel with two usable frames: no statistic */
    for (int c = 0; c < 3; ++c) {
        float s0 = 0.0f, s1 = 0.0f, s2 = 0.0f, lref = 0.0f;
        int cnt = 0;
        for (int k = 0; k < nframes; ++k) {
            const int sx = x - offsets[2 * k];
            const int sy = y - offsets[2 * k + 1];
            if (sx < 0 || sy < 0 || sx >= width || sy >= height)
                continue;
            const int v = frames[k][3 * ((size_t)sy * width + sx) + c];
            global const float *wt = w_tab + (k * 3 + c) * 256;
#ifdef IS16
            const float u = fmin((float)v * us[c], 255.0f);
            const int iu = min((int)u, 254);
            const float w = mix(wt[iu], wt[iu + 1], u - (float)iu);
            const int ii = min(v / 257, 254);
            const float fr = (float)(v - 257 * ii) / 257.0f;
            const float l = log(mix(tab[k * 768 + c * 256 + ii], tab[k * 768 + c * 256 + ii + 1], fr));
            if (v == 0 || wt[min((int)u + 1, 255)] <= 0.0f || wt[iu] <= 0.0f)
                continue;
#else
            const float w = wt[v];
            const float l = tab[k * 768 + c * 256 + v];
            if (w <= 0.0f)
                continue;
#endif
            const float iv = 1.0f / (1.0f / w + floor2);
            if (cnt == 0)
                lref = l;  /* sums about the first sample: no float cancellation */
            const float d = l - lref;
            s0 += iv;
            s1 += iv * d;
            s2 += iv * d * d;
            cnt += 1;
        }
        if (cnt >= 2) {
            const float m = s1 / s0;
            const float chi2 = fmax(s2 - m * s1, 0.0f);
            best = fmax(best, chi2 / (float)(cnt - 1));
        }
    }
    stat[(size_t)y * width + x] = best;
}
