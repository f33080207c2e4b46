/* Radiance merge (Debevec & Malik 1997, eq. 6), one work-item per output pixel
 * (merge_debevec: the rules stated plainly; the production paths are the vector
 * kernels merge8 (8-bit) and merge16 (16-bit) further down, which follow it).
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

#include "frames.cl"
#include "fastmath.cl"

/* ln, exp and mix from operators only: PoCL's log, exp, mix, min and fmin
 * are out-of-line calls (a 16-bit merge spent most of its time in SLEEF's
 * logf); fastmath.cl's log2 is within 1e-7 relative, its exp 1.7e-7. */
#define LOG_F(x) (tm_log2(x) * 0.693147181f)
#define EXP_F(x) tm_exp(x)
#define MIX_F(a, b, t) ((a) + ((b) - (a)) * (t))

#define GUARD_FACTOR 1e-4f

/* 16-bit weight parameters, per frame and channel */
#define W16_S 0      /* linear radiance -> signal s (fraction of white): dt_k / g(white) */
#define W16_GAIN 1   /* shot-noise variance per unit s */
#define W16_VAR0 2   /* read + quantisation variance of s */
#define W16_HAT 3    /* hat scale (1, or dt_k / dt_max) */
#define W16_U 4      /* v -> hat abscissa on 0..255: 255 / white */
#define W16_CUT 5    /* first value not trusted (white less margin) */
#define W16_NPAR 8


kernel void merge_debevec(
    FRAME_PARAMS,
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

    global const pix_t *frames[MAX_FRAMES] = FRAME_POINTERS;

    float sw[3] = {0.0f, 0.0f, 0.0f};
    float sl[3] = {0.0f, 0.0f, 0.0f};
    float est[3] = {0.0f, 0.0f, 0.0f};
    uint guarded = 0;  /* bit k: frame k guarded at this pixel (decided in the first pass) */

    for (int pass = 0; pass < npass; ++pass) {
    if (pass > 0) {
        for (int c = 0; c < 3; ++c) {
            est[c] = sw[c] > 0.0f ? EXP_F(sl[c] / sw[c]) : 0.0f;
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
            const int ii = v / 257 < 254 ? v / 257 : 254;
            const float fr = (float)(v - 257 * ii) / 257.0f;
            const float lin = MIX_F(lt[c * 256 + ii], lt[c * 256 + ii + 1], fr);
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
                wc = wp[W16_HAT] * (u < 255.0f - u ? u : 255.0f - u);
#endif
            }
            w[c] = wc;
            l[c] = LOG_F(lin);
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
            v[c] = EXP_F(sl[c] / sw[c]);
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
            const int i = (int)z / 257 < 254 ? (int)z / 257 : 254;
            const float fr = (float)((int)z - 257 * i) / 257.0f;
            v[c] = MIX_F(tab[kk * 768 + c * 256 + i], tab[kk * 768 + c * 256 + i + 1], fr);
#else
            v[c] = EXP_F(tab[kk * 768 + c * 256 + z]);
#endif
            flag |= high ? 1 : 2;
            nhigh += high;
        }
    }
    if (nhigh == 3) {
        const float m01 = v[0] > v[1] ? v[0] : v[1];
        const float m = m01 > v[2] ? m01 : v[2];
        v[0] = v[1] = v[2] = m;
    }
    out[o] = v[0];
    out[o + 1] = v[1];
    out[o + 2] = v[2];
    flags[(size_t)y * width + x] = flag;
}

/* ---- 8-bit fast path (merge8): same result as merge_debevec for 8-bit
 * frames, written as explicit vector code for PoCL's CPU device: each work-item merges VW (8 or 16) consecutive pixels of
 * one row, one vector lane per pixel, so nothing depends on PoCL's implicit
 * work-item-loop vectoriser (which refused the scalar form: LLVM's SLP pass
 * packed the three channels first).
 *
 *  - NFRAMES is a compile-time constant and the host passes the frames, their
 *    offsets and their table rows already sorted by exposure time, so the frame
 *    loop unrolls completely with constant frame pointers.
 *  - One table load per sample: tab4[k][c][z] = {w, ln E, var0, bits}. Interior
 *    work-items (every frame covers all VW lanes unclamped) read the codes at
 *    constant offsets from one row pointer and build each group of four lanes'
 *    entries as one 64-byte vector of four 16-byte loads, then de-interleave the
 *    four vectors into {w}, {ln E}, {var0}, {bits} with eight two-source
 *    shuffles (LLVM had built the same vectors lane by lane: ~4 permutes per
 *    sample); the other work-items gather lane by lane. The bits field is an
 *    integer: bit 1 is z >= 128 (the clipped-everywhere rule's "high"), bit 0
 *    the guard flag, host-precomputed from frame k's
 *    code alone: code > 0 and either cut off (w = 0) or ln E >= guard[k+1][c]
 *    (the darker frame predicts that frame k+1 reaches the cut-off) --
 *    exactly merge_debevec's test on the previous frame, evaluated in float32
 *    on the same float32 values.
 *  - No per-lane branches: a frame that does not cover a lane's pixel is read
 *    at clamped coordinates and its weight selected to 0; the clipped-everywhere
 *    fallback reuses those clamped samples (exactly as merge_debevec).
 *  - Each input byte is read once: for the second (predicted-signal) noise
 *    pass the samples stay in private memory.
 *
 * Arguments in time order; LONGEST (compile-time) is the position in that
 * order of argmax(times); the shortest is position 0. */
#ifdef NFRAMES
#ifndef VW
#define VW 16
#endif
#if VW == 16
typedef float16 vf;
typedef int16 vi;
#define convert_vi convert_int16
#define convert_vf convert_float16
#define as_vf as_float16
#define as_vi as_int16
#define as_vu as_uint16
#define VLANE ((vi)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15))
#define FOR_LANES(M) M(0, 0) M(1, 1) M(2, 2) M(3, 3) M(4, 4) M(5, 5) M(6, 6) M(7, 7) \
    M(8, 8) M(9, 9) M(a, 10) M(b, 11) M(c, 12) M(d, 13) M(e, 14) M(f, 15)
#elif VW == 8
typedef float8 vf;
typedef int8 vi;
#define convert_vi convert_int8
#define convert_vf convert_float8
#define as_vf as_float8
#define as_vi as_int8
#define as_vu as_uint8
#define VLANE ((vi)(0, 1, 2, 3, 4, 5, 6, 7))
#define FOR_LANES(M) M(0, 0) M(1, 1) M(2, 2) M(3, 3) M(4, 4) M(5, 5) M(6, 6) M(7, 7)
#else
#error "VW must be 8 or 16"
#endif

/* element-aligned vector types: whole-vector stores at any float / byte address */
typedef float float16u __attribute__((ext_vector_type(16), aligned(4)));
typedef uchar uchar16u __attribute__((ext_vector_type(16), aligned(1)));

/* exp on vectors: fastmath.cl's tm_exp lane by lane (Cody-Waite reduction, degree-7
 * Taylor polynomial in Estrin's scheme; max relative error 1.7e-7; tests/test_merge.py
 * checks the kernel against the float64 reference at <= 1e-5 relative) */
#if VW == 16
#define exp_v(x) tm_exp_16(x)
#else
#define exp_v(x) tm_exp_8(x)
#endif

/* Whether work-item (x0, y) is interior: every frame covers all VW lanes without
 * clamping (merge8 and merge16 then read the codes at constant offsets / as vectors). */
inline int interior_item(const int x0, const int y, const int width, const int height,
                         global const int *restrict offsets)
{
    int interior = x0 + VW <= width;
#pragma unroll
    for (int k = 0; k < NFRAMES; ++k) {
        const int sx0 = x0 - offsets[2 * k];
        const int sy = y - offsets[2 * k + 1];
        interior &= (sx0 >= 0) & (sx0 + VW <= width) & (sy >= 0) & (sy < height);
    }
    return interior;
}

/* The further noise passes (Granados et al. 2010) of merge8 and merge16: each
 * counting sample's weight from the signal the previous estimate predicts,
 * s = E * NS(k, c), w = s^2 / (GAIN(k, c) s + var0) times its guard factor
 * (var0 = vk[k][c], +inf for samples that do not count). */
#define LATER_NOISE_PASSES(NS, GAIN) \
    _Pragma("unroll") \
    for (int pass = 1; pass < NOISE_PASSES_CL; ++pass) { \
        vf est[3]; \
        _Pragma("unroll") \
        for (int c = 0; c < 3; ++c) { \
            est[c] = sw[c] > 0.0f ? exp_v(sl[c] / sw[c]) : (vf)(0.0f); \
            sw[c] = (vf)(0.0f); \
            sl[c] = (vf)(0.0f); \
        } \
        _Pragma("unroll") \
        for (int k = 0; k < NFRAMES; ++k) { \
            _Pragma("unroll") \
            for (int c = 0; c < 3; ++c) { \
                const vf s = est[c] * (NS(k, c)); \
                const vf wn = s * s / ((GAIN(k, c)) * s + vk[k][c]); \
                const vf wc = wn * gk[k]; \
                sw[c] += wc; \
                sl[c] += wc * lk[k][c]; \
            } \
        } \
    }

/* The end of merge8 and merge16: a pixel clipped high in all three channels
 * (nhigh == 3) is made neutral (each channel the largest of the three), then
 * the VW pixels and their flags are stored -- as three interleaved float16 and
 * one uchar16 when the row holds all of them (VW 16), else lane by lane up to
 * the row's end (n = width - x0 lanes). */
inline void store_merged(vf r, vf g, vf b, const vi flag, const vi nhigh,
                         global float *restrict o, global uchar *restrict fo, const int n)
{
    const vf m01 = r > g ? r : g;
    const vf m = m01 > b ? m01 : b;
    const vi neutral = nhigh == 3;
    r = neutral ? m : r;
    g = neutral ? m : g;
    b = neutral ? m : b;
#if VW == 16
    if (n >= VW) {
        /* interleave the three channel vectors into 48 consecutive floats:
         * two shuffles per 16-float store (instead of 48 scalar extracts) */
        const float16 i0 = __builtin_shufflevector(r, g, 0, 16, -1, 1, 17, -1, 2, 18, -1, 3, 19, -1, 4, 20, -1, 5);
        ((global float16u *)o)[0] = __builtin_shufflevector(i0, b, 0, 1, 16, 3, 4, 17, 6, 7, 18, 9, 10, 19, 12, 13, 20, 15);
        const float16 i1 = __builtin_shufflevector(r, g, 21, -1, 6, 22, -1, 7, 23, -1, 8, 24, -1, 9, 25, -1, 10, 26);
        ((global float16u *)o)[1] = __builtin_shufflevector(i1, b, 0, 21, 2, 3, 22, 5, 6, 23, 8, 9, 24, 11, 12, 25, 14, 15);
        const float16 i2 = __builtin_shufflevector(r, g, -1, 11, 27, -1, 12, 28, -1, 13, 29, -1, 14, 30, -1, 15, 31, -1);
        ((global float16u *)o)[2] = __builtin_shufflevector(i2, b, 26, 1, 2, 27, 4, 5, 28, 7, 8, 29, 10, 11, 30, 13, 14, 31);
        *(global uchar16u *)fo = convert_uchar16(flag);
        return;
    }
#endif
#define STORE_LANE(L, I) if (I < n) { o[3 * I] = r.s##L; o[3 * I + 1] = g.s##L; o[3 * I + 2] = b.s##L; \
                    fo[I] = (uchar)flag.s##L; }
    FOR_LANES(STORE_LANE)
#undef STORE_LANE
}

/* Eight table entries {w, l, v, bits} (lanes 0..7) into the four 8-lane fields: pairs of
 * entries concatenated (lanes i, i + 4: one 256-bit register), then a 4x4 transpose within each
 * 128-bit half -- two unpack steps, as _MM_TRANSPOSE4_PS does -- instead of 32 lane inserts. */
#define TRANSPOSE8(E0, E1, E2, E3, E4, E5, E6, E7) { \
    const float8 A_ = __builtin_shufflevector((float4)(E0), (float4)(E4), 0, 1, 2, 3, 4, 5, 6, 7); \
    const float8 B_ = __builtin_shufflevector((float4)(E1), (float4)(E5), 0, 1, 2, 3, 4, 5, 6, 7); \
    const float8 C_ = __builtin_shufflevector((float4)(E2), (float4)(E6), 0, 1, 2, 3, 4, 5, 6, 7); \
    const float8 D_ = __builtin_shufflevector((float4)(E3), (float4)(E7), 0, 1, 2, 3, 4, 5, 6, 7); \
    const float8 T0_ = __builtin_shufflevector(A_, B_, 0, 8, 1, 9, 4, 12, 5, 13); \
    const float8 T1_ = __builtin_shufflevector(A_, B_, 2, 10, 3, 11, 6, 14, 7, 15); \
    const float8 T2_ = __builtin_shufflevector(C_, D_, 0, 8, 1, 9, 4, 12, 5, 13); \
    const float8 T3_ = __builtin_shufflevector(C_, D_, 2, 10, 3, 11, 6, 14, 7, 15); \
    w = __builtin_shufflevector(T0_, T2_, 0, 1, 8, 9, 4, 5, 12, 13); \
    l = __builtin_shufflevector(T0_, T2_, 2, 3, 10, 11, 6, 7, 14, 15); \
    SET_V8(__builtin_shufflevector(T1_, T3_, 0, 1, 8, 9, 4, 5, 12, 13)); \
    bits = __builtin_shufflevector(T1_, T3_, 2, 3, 10, 11, 6, 7, 14, 15); }
#ifdef NOISE_W
#define SET_V8(x) v = (x)
#else
#define SET_V8(x) (void)0
#endif

#ifndef IS16
kernel void merge8(
    FRAME_PARAMS,
    const int width,
    const int height,
    global const int *restrict offsets,   /* NFRAMES x (dx, dy), time order */
    global const float4 *restrict tab4,   /* NFRAMES x 3 x 256: {w, ln g - ln dt, var0, guard flag} */
    global const float *restrict ntab,    /* NOISE_W: NFRAMES x 3 x 2: dt_k / g_c(white), gain_k */
    const int use_guard,
    global float *restrict out,           /* H x W x 3 */
    global uchar *restrict flags)         /* H x W */
{
    const int x0 = get_global_id(0) * VW;
    const int y = get_global_id(1);
    if (x0 >= width || y >= height)
        return;                            /* padding work-items */

    global const pix_t *frames[MAX_FRAMES] = FRAME_POINTERS;

    const vi xs = x0 + VLANE;
    const vi xc = xs < width ? xs : (vi)(width - 1);  /* lanes past the row compute, then do not store */
    vf sw[3], sl[3];
    vf lf[3];                              /* fallback log radiance (longest frame) */
    vf l0[3];                              /* shortest frame's log radiance at clamped coords */
    vi high[3];
#ifdef NOISE_W
    /* kept for the second pass: ln E, and var0 -- +inf where the sample does
     * not count (zero first-pass weight or not covered), which makes its
     * second-pass weight s^2 / (gain s + inf) exactly 0 */
    vf lk[NFRAMES][3], vk[NFRAMES][3], gk[NFRAMES];
#endif
    vi prev_valid = (vi)(0);
    vi prev_flag = (vi)(0);                /* OR over channels of the previous frame's guard flags */
    /* Interior work-item: every frame covers all VW lanes without clamping, so
     * lane L of frame k reads byte 3 * (x0 - dx_k + L) + c of its row -- constant
     * offsets from one row pointer, no per-lane address extraction. */
    const int interior = interior_item(x0, y, width, height, offsets);

#pragma unroll
    for (int k = 0; k < NFRAMES; ++k) {
        const vi sx = xc - offsets[2 * k];
        const int sy = y - offsets[2 * k + 1];
        const int row_ok = (sy >= 0) & (sy < height);
        const vi valid = (sx >= 0) & (sx < width) & (row_ok ? (vi)(-1) : (vi)(0));
        vi cx = sx < 0 ? (vi)(0) : sx;
        cx = cx > width - 1 ? (vi)(width - 1) : cx;
        const int cy = sy < 0 ? 0 : (sy > height - 1 ? height - 1 : sy);
        global const pix_t *row = frames[k] + (size_t)3 * cy * width;
        const vi px = 3 * cx;
        const vi gmask = (use_guard != 0) ? (prev_valid & prev_flag) : (vi)(0);
        const vf gf = gmask ? (vf)(GUARD_FACTOR) : (vf)(1.0f);
        vi flag_or = (vi)(0);
#pragma unroll
        for (int c = 0; c < 3; ++c) {
            global const float4 *t = tab4 + (k * 3 + c) * 256;
            vf w, l, bits;
#ifdef NOISE_W
            vf v;
#define GATHER(L, I) { const float4 e = t[row[px.s##L + c]]; \
                w.s##L = e.x; l.s##L = e.y; v.s##L = e.z; bits.s##L = e.w; }
#else
#define GATHER(L, I) { const float4 e = t[row[px.s##L + c]]; \
                w.s##L = e.x; l.s##L = e.y; bits.s##L = e.w; }
#endif
            if (interior) {
                global const pix_t *rowi = row + 3 * (x0 - offsets[2 * k]);
#if VW == 16
#define TE(I) t[rowi[3 * I + c]]
                /* a_j = entries of lanes 4j..4j+3: {w, l, v, bits} x 4 */
                const float16 a0 = (float16)(TE(0), TE(1), TE(2), TE(3));
                const float16 a1 = (float16)(TE(4), TE(5), TE(6), TE(7));
                const float16 a2 = (float16)(TE(8), TE(9), TE(10), TE(11));
                const float16 a3 = (float16)(TE(12), TE(13), TE(14), TE(15));
#undef TE
                /* b0 = {w, l} of lanes 0..7, b1 = {v, bits} of lanes 0..7; b2, b3: lanes 8..15 */
                const float16 b0 = __builtin_shufflevector(a0, a1, 0, 4, 8, 12, 16, 20, 24, 28, 1, 5, 9, 13, 17, 21, 25, 29);
                const float16 b1 = __builtin_shufflevector(a0, a1, 2, 6, 10, 14, 18, 22, 26, 30, 3, 7, 11, 15, 19, 23, 27, 31);
                const float16 b2 = __builtin_shufflevector(a2, a3, 0, 4, 8, 12, 16, 20, 24, 28, 1, 5, 9, 13, 17, 21, 25, 29);
                const float16 b3 = __builtin_shufflevector(a2, a3, 2, 6, 10, 14, 18, 22, 26, 30, 3, 7, 11, 15, 19, 23, 27, 31);
                w = __builtin_shufflevector(b0, b2, 0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23);
                l = __builtin_shufflevector(b0, b2, 8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31);
#ifdef NOISE_W
                v = __builtin_shufflevector(b1, b3, 0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23);
#endif
                bits = __builtin_shufflevector(b1, b3, 8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31);
#else
#define TE(I) t[rowi[3 * I + c]]
                TRANSPOSE8(TE(0), TE(1), TE(2), TE(3), TE(4), TE(5), TE(6), TE(7));
#undef TE
#endif
            } else {
#if VW == 8
#define TE(L) t[row[px.s##L + c]]
                TRANSPOSE8(TE(0), TE(1), TE(2), TE(3), TE(4), TE(5), TE(6), TE(7));
#undef TE
#else
                FOR_LANES(GATHER)
#endif
            }
#undef GATHER
            const vi b = as_vi(bits);
            flag_or |= (b & 1) != 0;
            const vf wc = valid ? w * gf : (vf)(0.0f);
            if (k == 0) {
                sw[c] = wc;
                sl[c] = wc * l;
                high[c] = (b & 2) != 0;    /* z >= 127.5 */
                l0[c] = l;
            } else {
                sw[c] += wc;
                sl[c] += wc * l;
            }
            if (k == LONGEST)              /* compile-time */
                lf[c] = l;
#ifdef NOISE_W
            lk[k][c] = l;
            vk[k][c] = (valid & (w > 0.0f)) ? v : (vf)(INFINITY);
#endif
        }
#ifdef NOISE_W
        gk[k] = gf;                         /* the guard decision carries over to later passes */
#endif
        prev_valid = valid;
        prev_flag = flag_or;
    }

#ifdef NOISE_W
#define NS8(k, c) ntab[((k) * 3 + (c)) * 2]
#define GAIN8(k, c) ntab[((k) * 3 + (c)) * 2 + 1]
    LATER_NOISE_PASSES(NS8, GAIN8)
#undef NS8
#undef GAIN8
#endif

    vi flag = (vi)(0);
    vi nhigh = (vi)(0);
    vf v[3];
#pragma unroll
    for (int c = 0; c < 3; ++c) {
        const vi ok = sw[c] > 0.0f;
        /* clipped in every frame (or covered by none): the shortest exposure
         * if it is clipped high, else the longest (merge_debevec's rule) */
        const vf lfb = high[c] ? l0[c] : lf[c];
        v[c] = exp_v(ok ? sl[c] / sw[c] : lfb);
        flag |= ok ? (vi)(0) : (high[c] ? (vi)(1) : (vi)(2));  /* 1: high, 2: low */
        nhigh += (ok ? (vi)(0) : high[c]) & 1;
    }
    store_merged(v[0], v[1], v[2], flag, nhigh, out + (size_t)3 * ((size_t)y * width + x0),
                 flags + (size_t)y * width + x0, width - x0);
}

#else /* IS16 */

/* ---- 16-bit fast path (merge16): merge_debevec's 16-bit rules in explicit
 * vector code, VW pixels of one row per work-item, frames in time order (as
 * merge8). Per sample: the code v on the 0..255 scale, i = min(v / 257, 254)
 * (as (v * 65281) >> 24, exact for every 16-bit v), the radiance interpolated
 * linearly between g(i)/dt and g(i+1)/dt (one 8-byte table entry per sample),
 * the weight from the W16_* parameters, ln E by the operator-only log. The
 * guard compares the previous frame's radiance with this frame's guard level
 * at run time (a 16-bit value has no per-code table). For the second noise
 * pass each sample keeps ln E and var0, +inf where it does not count.
 * Built with -DLINEAR16 (the host's is_linear_curve: g proportional to the
 * code from code 1 up, a linear sensor's curve) the interpolation is taken in
 * closed form, two multiply-adds instead of the table gather. */
/* ln on vectors: fastmath.cl's tm_log2 lane by lane, times ln 2 */
#if VW == 16
#define log_v(x) (tm_log2_16(x) * 0.693147181f)
#else
#define log_v(x) (tm_log2_8(x) * 0.693147181f)
#endif

/* Interior work-items of merge16 (VW 16): each frame's 16 pixels x 3 channels
 * are 48 consecutive ushorts, read as three 16-element vectors and split into
 * channels by two shuffles each (channel c of pixel i is element 3i + c: the
 * first shuffle takes those below 32 from the first two vectors, the second the
 * rest from the third), instead of 48 lane-by-lane loads and inserts. */
#if VW == 16
typedef ushort ushort16u __attribute__((ext_vector_type(16), aligned(2)));
#define U16_LOAD(p) __builtin_convertvector(*(global const ushort16u *)(p), ushort16)
#define U16_CHANNEL(A, B, C, S1, S2) __builtin_convertvector(__builtin_shufflevector( \
    __builtin_convertvector(__builtin_shufflevector(A, B, S1), ushort16), C, S2), int16)
#define U16_R1 0, 3, 6, 9, 12, 15, 18, 21, 24, 27, 30, 0, 0, 0, 0, 0
#define U16_R2 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 17, 20, 23, 26, 29
#define U16_G1 1, 4, 7, 10, 13, 16, 19, 22, 25, 28, 31, 0, 0, 0, 0, 0
#define U16_G2 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 18, 21, 24, 27, 30
#define U16_B1 2, 5, 8, 11, 14, 17, 20, 23, 26, 29, 0, 0, 0, 0, 0, 0
#define U16_B2 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 16, 19, 22, 25, 28, 31
#endif

kernel void merge16(
    FRAME_PARAMS,
    const int width,
    const int height,
    global const int *restrict offsets,   /* NFRAMES x (dx, dy), time order */
    global const float2 *restrict tab2,   /* NFRAMES x 3 x 256: {g(i)/dt, g(i+1)/dt} */
    global const float *restrict par,     /* NFRAMES x 3 x W16_NPAR */
    global const float *restrict guard,   /* NFRAMES x 3: radiance at which frame k reaches the cut-off */
    const int use_guard,
    global float *restrict out,           /* H x W x 3 */
    global uchar *restrict flags)         /* H x W */
{
    const int x0 = get_global_id(0) * VW;
    const int y = get_global_id(1);
    if (x0 >= width || y >= height)
        return;

    global const pix_t *frames[MAX_FRAMES] = FRAME_POINTERS;

    const vi xs = x0 + VLANE;
    const vi xc = xs < width ? xs : (vi)(width - 1);
    vf sw[3], sl[3];
    vf linf[3], lin0[3];                   /* longest and shortest frame's radiance (fallback) */
    vi high[3];
#ifdef NOISE_W
    vf lk[NFRAMES][3], vk[NFRAMES][3], gk[NFRAMES];
#endif
    vi prev_valid = (vi)(0);
    vf pe[3];                              /* previous frame's radiance */
    vi pz[3];                              /* previous frame: 1 usable, 2 cut off, 0 code 0 */
#if VW == 16
    /* every frame covers all 16 lanes without clamping: vector loads of the codes */
    const int interior = interior_item(x0, y, width, height, offsets);
#endif

#pragma unroll
    for (int k = 0; k < NFRAMES; ++k) {
        const vi sx = xc - offsets[2 * k];
        const int sy = y - offsets[2 * k + 1];
        const int row_ok = (sy >= 0) & (sy < height);
        const vi valid = (sx >= 0) & (sx < width) & (row_ok ? (vi)(-1) : (vi)(0));
        vi cx = sx < 0 ? (vi)(0) : sx;
        cx = cx > width - 1 ? (vi)(width - 1) : cx;
        const int cy = sy < 0 ? 0 : (sy > height - 1 ? height - 1 : sy);
        global const pix_t *row = frames[k] + (size_t)3 * cy * width;
        const vi px = 3 * cx;
        /* guard: the darker frame predicts that this one reaches the cut-off in any channel */
        vi gmask = (vi)(0);
        if (k > 0 && use_guard) {
#pragma unroll
            for (int c = 0; c < 3; ++c)
                gmask |= (pz[c] == 2) | ((pz[c] == 1) & (pe[c] >= guard[3 * k + c]));
            gmask &= prev_valid;
        }
        const vf gf = gmask ? (vf)(GUARD_FACTOR) : (vf)(1.0f);
#if VW == 16
        vi vin[3];
        if (interior) {
            global const pix_t *rowi = row + 3 * (x0 - offsets[2 * k]);
            const ushort16 A = U16_LOAD(rowi), B = U16_LOAD(rowi + 16), C = U16_LOAD(rowi + 32);
            vin[0] = U16_CHANNEL(A, B, C, U16_R1, U16_R2);
            vin[1] = U16_CHANNEL(A, B, C, U16_G1, U16_G2);
            vin[2] = U16_CHANNEL(A, B, C, U16_B1, U16_B2);
        }
#endif
#pragma unroll
        for (int c = 0; c < 3; ++c) {
            global const float2 *t = tab2 + (k * 3 + c) * 256;
            global const float *wp = par + (k * 3 + c) * W16_NPAR;
            vi v;
#if VW == 16
            if (interior) {
                v = vin[c];
            } else
#endif
            {
#define LOADV(L, I) v.s##L = row[px.s##L + c];
                FOR_LANES(LOADV)
#undef LOADV
            }
            const vf fv = convert_vf(v);
#ifdef LINEAR16
            /* g(z) = g(1) z from code 1 up (a linear sensor; node 0 free): the interpolation is
             * g(1)/dt * v/257 from v = 257 up, and the line from g(0) to g(1) below -- no table */
            const float g0 = t[0].x, g1 = t[0].y;
            const vf lin = v >= 257 ? fv * (g1 / 257.0f) : g0 + fv * ((g1 - g0) / 257.0f);
#else
            const vi ii0 = as_vi((as_vu(v) * 65281u) >> 24);
            const vi ii = ii0 < 254 ? ii0 : (vi)(254);
            const vf fr = convert_vf(v - 257 * ii) / 257.0f;
            vf lo, hi;
#define LOADT(L, I) { const float2 e = t[ii.s##L]; lo.s##L = e.x; hi.s##L = e.y; }
            FOR_LANES(LOADT)
#undef LOADT
            const vf lin = lo + (hi - lo) * fr;
#endif
            const vi cut = fv >= wp[W16_CUT];
            const vi usable = (v != 0) & ~cut;
#ifdef NOISE_W
            const vf sg = lin * wp[W16_S];
            const vf w0 = sg * sg / (wp[W16_GAIN] * sg + wp[W16_VAR0]);
#else
            const vf u = fv * wp[W16_U];
            const vf w0 = wp[W16_HAT] * (u < 255.0f - u ? u : 255.0f - u);
#endif
            const vf l = log_v(lin);
            const vf wc = (valid & usable) ? w0 * gf : (vf)(0.0f);
            if (k == 0) {
                sw[c] = wc;
                sl[c] = wc * l;
                high[c] = v >= 32768;          /* v >= 127.5 * 257 */
                lin0[c] = lin;
            } else {
                sw[c] += wc;
                sl[c] += wc * l;
            }
            if (k == LONGEST)
                linf[c] = lin;
#ifdef NOISE_W
            lk[k][c] = l;
            vk[k][c] = (valid & usable) ? (vf)(wp[W16_VAR0]) : (vf)(INFINITY);
#endif
            pe[c] = lin;
            pz[c] = cut ? (vi)(2) : (v > 0 ? (vi)(1) : (vi)(0));
        }
#ifdef NOISE_W
        gk[k] = gf;
#endif
        prev_valid = valid;
    }

#ifdef NOISE_W
#define NS16(k, c) par[((k) * 3 + (c)) * W16_NPAR + W16_S]
#define GAIN16(k, c) par[((k) * 3 + (c)) * W16_NPAR + W16_GAIN]
    LATER_NOISE_PASSES(NS16, GAIN16)
#undef NS16
#undef GAIN16
#endif

    vi flag = (vi)(0);
    vi nhigh = (vi)(0);
    vf res[3];
#pragma unroll
    for (int c = 0; c < 3; ++c) {
        const vi ok = sw[c] > 0.0f;
        const vf fb = high[c] ? lin0[c] : linf[c];
        res[c] = ok ? exp_v(sl[c] / sw[c]) : fb;
        flag |= ok ? (vi)(0) : (high[c] ? (vi)(1) : (vi)(2));
        nhigh += (ok ? (vi)(0) : high[c]) & 1;
    }
    store_merged(res[0], res[1], res[2], flag, nhigh, out + (size_t)3 * ((size_t)y * width + x0),
                 flags + (size_t)y * width + x0, width - x0);
}
#endif /* IS16 */
#endif
