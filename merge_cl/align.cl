/* Median-threshold-bitmap (MTB) alignment kernels.
 *
 * After G. Ward, "Fast, Robust Image Registration for Compositing High Dynamic
 * Range Photographs from Hand-Held Exposures", J. Graphics Tools 8(2), 2003,
 * with the two fixes documented in merge_cl/align.py (shared percentile per
 * pair, score = disagreeing / valid bits).
 *
 * Layouts
 *   grey images : uchar, row-major, row stride = width (no padding).
 *   bitmaps     : uint words, row stride = wpr = ceil(width / 32) words; bit k
 *                 of word w of row y is pixel x = 32*w + k (LSB first).  Bits
 *                 past the right edge are 0 in both the threshold and the
 *                 valid bitmap, so they never count.
 */

/* Vector loads and stores.  PoCL lowers vload16 / vstore16 on an arbitrary
 * pointer to element-wise accesses (three uchar16 vloads per 16 RGB pixels are
 * several times slower than the same loads through a uchar16 pointer).
 * Built with -DALIGNED16 (the host does so only when every row these kernels
 * touch starts on a 16-byte boundary: width a multiple of 16 and an aligned
 * frame) the accesses go through vector pointers. */
#ifdef ALIGNED16
#define LD16(k, p) (((__global const uchar16 *)(p))[k])
#define ST8(v, k, p) (((__global uchar8 *)(p))[k] = (v))
#else
#define LD16(k, p) vload16(k, p)
#define ST8(v, k, p) vstore8(v, k, p)
#endif

/* a 64-byte vector at any byte address (clang extended vector; OpenCL C stops at 16) */
typedef uchar uchar64u __attribute__((ext_vector_type(64), aligned(1)));

/* grey = (54 R + 183 G + 19 B) >> 8 */
inline uint grey_of(__global const uchar *p)
{
    return (54u * (uint)p[0] + 183u * (uint)p[1] + 19u * (uint)p[2]) >> 8;
}

/* Threshold and valid bits of grey pixels against t and the band bounds
 * hi = min(t + excl, 255), lo = max(t - excl, 0) (|g - t| > excl  <=>  g > hi or
 * g < lo: nothing is > 255 or < 0; operators only, abs_diff is an out-of-line
 * call): the 0/0xFF bytes of a compare weighted with bit k of byte k and summed
 * by one multiply per 8 bytes.  bits32: 32 pixels as two uchar16 -> (threshold
 * word, valid word); BITS64: 64 pixels as one 64-byte vector -> two words each
 * (t64, h64, l64 the splatted bounds in scope). */
#define BIT_WT 0x8040201008040201UL
#define BIT_MUL 0x0101010101010101UL

inline uint2 bits32(const uchar16 g0, const uchar16 g1, const uchar16 tt, const uchar16 hh, const uchar16 ll)
{
    const ulong2 b0 = ((as_ulong2(g0 > tt) & BIT_WT) * BIT_MUL) >> 56;
    const ulong2 b1 = ((as_ulong2(g1 > tt) & BIT_WT) * BIT_MUL) >> 56;
    const ulong2 v0 = ((as_ulong2((g0 > hh) | (g0 < ll)) & BIT_WT) * BIT_MUL) >> 56;
    const ulong2 v1 = ((as_ulong2((g1 > hh) | (g1 < ll)) & BIT_WT) * BIT_MUL) >> 56;
    return (uint2)((uint)(b0.x | (b0.y << 8) | (b1.x << 16) | (b1.y << 24)),
                   (uint)(v0.x | (v0.y << 8) | (v1.x << 16) | (v1.y << 24)));
}

#define BITS64(g, x, v) do { \
    x = as_uint2(convert_uchar8(((__builtin_astype((g) > t64, ulong8) & BIT_WT) * BIT_MUL) >> 56)); \
    v = as_uint2(convert_uchar8(((__builtin_astype(((g) > h64) | ((g) < l64), ulong8) & BIT_WT) * BIT_MUL) >> 56)); \
    } while (0)

/* Threshold word (bit g > t) and valid word (bit |g - t| > excl, i.e. outside
 * the exclusion band) of every 32-pixel segment of one row, into bo[] and vo[]:
 * 64 pixels per step, then one 32-pixel word, then the partial last word. */
inline void pack_row(__global const uchar *row, __global uint *bo, __global uint *vo,
                     const int W, const int wpr, const int t, const int excl)
{
    const int full = W / 32;
    const uchar hi = (uchar)min(t + excl, 255), lo = (uchar)max(t - excl, 0);
    const uchar16 tt = (uchar16)((uchar)t), hh = (uchar16)hi, ll = (uchar16)lo;
    const uchar64u t64 = (uchar64u)((uchar)t), h64 = (uchar64u)hi, l64 = (uchar64u)lo;
    int w = 0;
    for (; w + 2 <= full; w += 2) {
        const uchar64u g = *(__global const uchar64u *)(row + 32 * w);
        uint2 x, v;
        BITS64(g, x, v);
        bo[w] = x.x;
        bo[w + 1] = x.y;
        vo[w] = v.x;
        vo[w + 1] = v.y;
    }
    for (; w < full; ++w) {
        __global const uchar *p = row + 32 * w;
        const uint2 r = bits32(LD16(0, p), LD16(1, p), tt, hh, ll);
        bo[w] = r.x;
        vo[w] = r.y;
    }
    if (full < wpr) { /* partial last word; bits past the edge stay 0 */
        __global const uchar *p = row + 32 * full;
        const int n = W - 32 * full;
        uint b = 0u, v = 0u;
        for (int k = 0; k < n; ++k) {
            const int g = (int)p[k];
            b |= (uint)(g > t) << k;
            v |= (uint)(abs(g - t) > excl) << k;
        }
        bo[full] = b;
        vo[full] = v;
    }
}

/* ---- the statistics rows and the fused level 0/1 pass (issue 7) ----------
 * The statistics that choose every pair's thresholds (clip fractions, the
 * level-0 and level-1 thresholds, the mean grey; merge_cl/align.py) come from
 * every k-th row of level 1 (level 0 for a one-level pyramid): stat_hist reads
 * only those rows of the RGB frame, so that the full pass after it, which
 * knows the level-0 thresholds, packs the level-0 bitmaps straight from RGB
 * and never writes (or reads back) a level-0 grey image.
 *
 * 16 pixels per step: three uchar16 loads of interleaved RGB deinterleaved
 * with swizzles, grey computed on even/odd bytes as ushort8 (54+183+19 = 256,
 * so 54 R + 183 G + 19 B <= 65280 fits), even + odd grey of a row is the
 * horizontal half of the 2x2 sum.  Operators only besides vload/vstore
 * (PoCL's builtins are out-of-line calls).  Exact: the integer
 * formulas of grey_of and downsample (tests/test_align.py compares levels,
 * histograms and bitmaps with numpy). */
#define RP 8

#define R16(A, B, C) ((uchar16)(A.s0369, A.scf, B.s258b, B.se, C.s147a, C.sd))
#define G16(A, B, C) ((uchar16)(A.s147a, A.sd, B.s0369, B.scf, C.s258b, C.se))
#define B16(A, B, C) ((uchar16)(A.s258b, A.se, B.s147a, B.sd, C.s0369, C.scf))

inline uchar16 grey16(__global const uchar *p, ushort8 *pair)
{
    const uchar16 A = LD16(0, p), B = LD16(1, p), C = LD16(2, p);
    const ushort8 r = as_ushort8(R16(A, B, C)), g = as_ushort8(G16(A, B, C)), b = as_ushort8(B16(A, B, C));
    const ushort8 m = (ushort8)0xffu;
    const ushort8 ge = ((ushort8)54u * (r & m) + (ushort8)183u * (g & m) + (ushort8)19u * (b & m)) >> (ushort8)8u;
    const ushort8 go = ((ushort8)54u * (r >> (ushort8)8u) + (ushort8)183u * (g >> (ushort8)8u)
                        + (ushort8)19u * (b >> (ushort8)8u)) >> (ushort8)8u;
    *pair = ge + go;
    return as_uchar16(ge | (go << (ushort8)8u));
}

#define H4(h, v) do { \
    h[0][v.s0]++; h[1][v.s1]++; h[2][v.s2]++; h[3][v.s3]++; \
    h[0][v.s4]++; h[1][v.s5]++; h[2][v.s6]++; h[3][v.s7]++; \
    h[0][v.s8]++; h[1][v.s9]++; h[2][v.sa]++; h[3][v.sb]++; \
    h[0][v.sc]++; h[1][v.sd]++; h[2][v.se]++; h[3][v.sf]++; } while (0)
#define H2(h, v) do { \
    h[0][v.s0]++; h[1][v.s1]++; h[2][v.s2]++; h[3][v.s3]++; \
    h[0][v.s4]++; h[1][v.s5]++; h[2][v.s6]++; h[3][v.s7]++; } while (0)

/* 256-bin histogram of the statistics rows r = 0, k, 2k, ... (< Hs) of level 1
 * (Hs = H / 2; built with -DSTAT0: of level 0, Hs = H): item i takes RP of
 * those rows, counts them into four interleaved private sub-histograms (hiding
 * the store->load dependency of equal bins) and writes partial[i * 256 ...];
 * the host sums the rows.  Global size ceil(ceil(Hs / k) / RP), local size 1. */
__kernel void stat_hist(__global const uchar *rgb,
                        __global uint *partial,
                        const int W, const int H, const int k)
{
    const int item = get_global_id(0);
#ifdef STAT0
    const int Hs = H;
#else
    const int Hs = H / 2;
#endif
    uint h[4][256];
    for (int b = 0; b < 256; ++b) {
        h[0][b] = 0u; h[1][b] = 0u; h[2][b] = 0u; h[3][b] = 0u;
    }
    const int nv = W / 16;
    for (int j = item * RP; j < (item + 1) * RP; ++j) {
        const int r = j * k;
        if (r >= Hs)
            break;
#ifdef STAT0
        __global const uchar *s0 = rgb + (size_t)r * W * 3;
        for (int v = 0; v < nv; ++v) {
            ushort8 pa;
            const uchar16 a = grey16(s0 + 48 * v, &pa);
            H4(h, a);
        }
        for (int x = 16 * nv; x < W; ++x)
            h[0][grey_of(s0 + 3 * x)]++;
#else
        __global const uchar *s0 = rgb + (size_t)(2 * r) * W * 3;
        __global const uchar *s1 = s0 + (size_t)W * 3;
        for (int v = 0; v < nv; ++v) {
            ushort8 pa, pb;
            grey16(s0 + 48 * v, &pa);
            grey16(s1 + 48 * v, &pb);
            const uchar8 m = as_uchar16((pa + pb + (ushort8)2u) >> (ushort8)2u).even;
            H2(h, m);
        }
        for (int bx = 8 * nv; bx < W / 2; ++bx) {
            const uint m = (grey_of(s0 + 6 * bx) + grey_of(s0 + 6 * bx + 3) + grey_of(s1 + 6 * bx)
                            + grey_of(s1 + 6 * bx + 3) + 2u) >> 2;
            h[0][m]++;
        }
#endif
    }
    __global uint *out = partial + (size_t)item * 256u;
    for (int b = 0; b < 256; ++b)
        out[b] = h[0][b] + h[1][b] + h[2][b] + h[3][b];
}

/* 64 RGB pixels (192 bytes) to grey: each channel gathered from the three
 * 64-byte loads by two byte shuffles (vpermi2b on AVX-512 VBMI), the grey
 * formula on even and odd bytes as ushort32; *pair = even + odd grey of each
 * horizontal pixel pair (the horizontal half of the 2x2 sum of level 1).
 * Channel c of pixel i is byte 3i + c: the first shuffle takes those below 128
 * from the first two loads, the second the rest from the third. */
typedef ushort ushort32u __attribute__((ext_vector_type(32)));
typedef uchar uchar32u __attribute__((ext_vector_type(32), aligned(1)));
#define RSEL1 0, 3, 6, 9, 12, 15, 18, 21, 24, 27, 30, 33, 36, 39, 42, 45, 48, 51, 54, 57, 60, 63, 66, 69, 72, 75, 78, 81, 84, 87, 90, 93, 96, 99, 102, 105, 108, 111, 114, 117, 120, 123, 126, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
#define RSEL2 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 65, 68, 71, 74, 77, 80, 83, 86, 89, 92, 95, 98, 101, 104, 107, 110, 113, 116, 119, 122, 125
#define GSEL1 1, 4, 7, 10, 13, 16, 19, 22, 25, 28, 31, 34, 37, 40, 43, 46, 49, 52, 55, 58, 61, 64, 67, 70, 73, 76, 79, 82, 85, 88, 91, 94, 97, 100, 103, 106, 109, 112, 115, 118, 121, 124, 127, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
#define GSEL2 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 66, 69, 72, 75, 78, 81, 84, 87, 90, 93, 96, 99, 102, 105, 108, 111, 114, 117, 120, 123, 126
#define BSEL1 2, 5, 8, 11, 14, 17, 20, 23, 26, 29, 32, 35, 38, 41, 44, 47, 50, 53, 56, 59, 62, 65, 68, 71, 74, 77, 80, 83, 86, 89, 92, 95, 98, 101, 104, 107, 110, 113, 116, 119, 122, 125, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
#define BSEL2 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 64, 67, 70, 73, 76, 79, 82, 85, 88, 91, 94, 97, 100, 103, 106, 109, 112, 115, 118, 121, 124, 127
#define SEL3(A, B, C, S1, S2) \
    __builtin_convertvector(__builtin_shufflevector( \
        __builtin_convertvector(__builtin_shufflevector(A, B, S1), uchar64u), C, S2), uchar64u)

inline uchar64u grey64(__global const uchar *p, ushort32u *pair)
{
    const uchar64u A = *(__global const uchar64u *)p, B = *(__global const uchar64u *)(p + 64),
                   C = *(__global const uchar64u *)(p + 128);
    const ushort32u r = __builtin_astype(SEL3(A, B, C, RSEL1, RSEL2), ushort32u);
    const ushort32u g = __builtin_astype(SEL3(A, B, C, GSEL1, GSEL2), ushort32u);
    const ushort32u b = __builtin_astype(SEL3(A, B, C, BSEL1, BSEL2), ushort32u);
    const ushort32u m = (ushort32u)((ushort)0xffu);
    const ushort32u s8 = (ushort32u)((ushort)8u);
    const ushort32u ge = ((ushort32u)((ushort)54u) * (r & m) + (ushort32u)((ushort)183u) * (g & m)
                          + (ushort32u)((ushort)19u) * (b & m)) >> s8;
    const ushort32u go = ((ushort32u)((ushort)54u) * (r >> s8) + (ushort32u)((ushort)183u) * (g >> s8)
                          + (ushort32u)((ushort)19u) * (b >> s8)) >> s8;
    *pair = ge + go;
    return __builtin_astype(ge | (go << s8), uchar64u);
}

/* One work-item per RP row pairs: RGB -> grey, the 2x2 level 1 (g1) and the
 * level-0 bitmaps of this frame at its T thresholds thr[b], b = b0 .. b0+T-1
 * (bitmap b: threshold words at bits + b * bstride, valid words H * wpr words
 * after them, as pack writes them; bits past the right edge 0), in one read of
 * the frame.  Level 0 itself is not stored.  A one-level pyramid passes a
 * scratch g1.  Global size ceil(ceil(H/2) / RP), local size 1.  (Packing level
 * 1's row here too, from cache right after it is written, cost the pass as much
 * as the separate pack launch it saved.) */
__kernel void grey_pyr_pack(__global const uchar *rgb,
                            __global uchar *g1,
                            __global uint *bits, const ulong bstride,
                            __global const int *thr, const int b0, const int T,
                            const int W, const int H, const int wpr, const int excl)
{
    const int item = get_global_id(0);
    const int ylo = item * 2 * RP;
    if (ylo >= H)
        return;
    const int W1 = W / 2;
    const int full = W / 32;
    for (int rp = 0; rp < RP; ++rp) {
        const int y = ylo + 2 * rp;
        if (y >= H)
            break;
        const int two = (y + 1 < H);
        __global const uchar *s0 = rgb + (size_t)y * W * 3;
        __global const uchar *s1 = two ? s0 + (size_t)W * 3 : s0;
        __global uchar *e = g1 + (size_t)(y / 2) * W1;
        __global uint *o0 = bits + (size_t)y * wpr;       /* + b * bstride: bitmap b's row y */
        const size_t vo = (size_t)H * wpr;                 /* valid words after the threshold words */
        int w = 0;
        /* 64 pixels (two words) at a time: the four 16-pixel grey vectors of a row
         * joined into one 64-byte vector, packed as pack does (one multiply per
         * 64 compare bytes) */
        for (; w + 2 <= full; w += 2) {
            ushort32u pa, pb;
            const uchar64u ga = grey64(s0 + 96 * w, &pa), gc = grey64(s1 + 96 * w, &pb);
            if (two)
                *(__global uchar32u *)(e + 16 * w) =
                    __builtin_convertvector((pa + pb + (ushort32u)((ushort)2u)) >> (ushort32u)((ushort)2u), uchar32u);
            for (int b = b0; b < b0 + T; ++b) {
                const int t = thr[b];
                const uchar64u t64 = (uchar64u)((uchar)t), h64 = (uchar64u)((uchar)min(t + excl, 255)),
                               l64 = (uchar64u)((uchar)max(t - excl, 0));
                __global uint *ob = o0 + (size_t)b * bstride;
                uint2 x, v;
                BITS64(ga, x, v);
                ob[w] = x.x; ob[w + 1] = x.y;
                ob[vo + w] = v.x; ob[vo + w + 1] = v.y;
                if (two) {
                    BITS64(gc, x, v);
                    ob[wpr + w] = x.x; ob[wpr + w + 1] = x.y;
                    ob[wpr + vo + w] = v.x; ob[wpr + vo + w + 1] = v.y;
                }
            }
        }
        for (; w < full; ++w) {
            ushort8 pa0, pb0, pa1, pb1;
            const uchar16 a0 = grey16(s0 + 96 * w, &pa0), a1 = grey16(s0 + 96 * w + 48, &pa1);
            const uchar16 c0 = grey16(s1 + 96 * w, &pb0), c1 = grey16(s1 + 96 * w + 48, &pb1);
            if (two) {
                ST8(as_uchar16((pa0 + pb0 + (ushort8)2u) >> (ushort8)2u).even, 2 * w, e);
                ST8(as_uchar16((pa1 + pb1 + (ushort8)2u) >> (ushort8)2u).even, 2 * w + 1, e);
            }
            for (int b = b0; b < b0 + T; ++b) {
                const int t = thr[b];
                const uchar16 tt = (uchar16)((uchar)t), hh = (uchar16)((uchar)min(t + excl, 255)),
                              ll = (uchar16)((uchar)max(t - excl, 0));
                __global uint *ob = o0 + (size_t)b * bstride;
                const uint2 x = bits32(a0, a1, tt, hh, ll);
                ob[w] = x.x;
                ob[vo + w] = x.y;
                if (two) {
                    const uint2 z = bits32(c0, c1, tt, hh, ll);
                    ob[wpr + w] = z.x;
                    ob[wpr + vo + w] = z.y;
                }
            }
        }
        if (full < wpr) { /* the last partial word (< 32 pixels), pixel by pixel */
            uchar ga[32], gc[32];
            const int n = W - 32 * full;
            for (int k = 0; k < n; ++k) {
                ga[k] = (uchar)grey_of(s0 + 3 * (32 * full + k));
                gc[k] = (uchar)grey_of(s1 + 3 * (32 * full + k));
            }
            if (two)
                for (int bx = 16 * full; bx < W1; ++bx) {
                    const int k = 2 * bx - 32 * full;
                    e[bx] = (uchar)(((uint)ga[k] + (uint)ga[k + 1] + (uint)gc[k] + (uint)gc[k + 1] + 2u) >> 2);
                }
            for (int b = b0; b < b0 + T; ++b) {
                const int t = thr[b];
                uint xb = 0u, xv = 0u, zb = 0u, zv = 0u;
                for (int k = 0; k < n; ++k) {
                    xb |= (uint)((int)ga[k] > t) << k;
                    xv |= (uint)(abs((int)ga[k] - t) > excl) << k;
                    zb |= (uint)((int)gc[k] > t) << k;
                    zv |= (uint)(abs((int)gc[k] - t) > excl) << k;
                }
                __global uint *ob = o0 + (size_t)b * bstride;
                ob[full] = xb;
                ob[vo + full] = xv;
                if (two) {
                    ob[wpr + full] = zb;
                    ob[wpr + vo + full] = zv;
                }
            }
        }
    }
}

/* 2x2 box average (rounded) of a grey level into the next, 16 outputs per item:
 * item (i, y) writes dst[y][16i .. 16i+15] from two 32-byte source row pieces,
 * even and odd bytes separated by shuffles; the row's last partial chunk, and a
 * chunk whose 32 source bytes would run past the source row, go pixel by pixel.
 * Global size (ceil(Wd / 16), Hd, frames): frame f reads src + f * sstride and
 * writes dst + f * dstride (one launch per level for the whole bracket). */
typedef uchar uchar16u __attribute__((ext_vector_type(16), aligned(1)));

__kernel void downsample(__global const uchar *src, const ulong sstride,
                         __global uchar *dst, const ulong dstride,
                         const int Ws, const int Wd, const int Hd)
{
    const int x0 = 16 * get_global_id(0);
    const int y = get_global_id(1);
    const size_t f = get_global_id(2);
    if (x0 >= Wd || y >= Hd)
        return;
    __global const uchar *s0 = src + f * sstride + (size_t)(2 * y) * Ws + 2 * x0;
    __global const uchar *s1 = s0 + Ws;
    __global uchar *d = dst + f * dstride + (size_t)y * Wd + x0;
    if (x0 + 16 <= Wd && 2 * x0 + 32 <= Ws) {
        const uchar16 a0 = *(__global const uchar16u *)s0, a1 = *(__global const uchar16u *)(s0 + 16);
        const uchar16 b0 = *(__global const uchar16u *)s1, b1 = *(__global const uchar16u *)(s1 + 16);
        const ushort16 v =
            convert_ushort16(__builtin_shufflevector(a0, a1, 0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30)) +
            convert_ushort16(__builtin_shufflevector(a0, a1, 1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31)) +
            convert_ushort16(__builtin_shufflevector(b0, b1, 0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30)) +
            convert_ushort16(__builtin_shufflevector(b0, b1, 1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31));
        *(__global uchar16u *)d = convert_uchar16((v + (ushort16)2) >> (ushort16)2);
        return;
    }
    const int n = min(16, Wd - x0);
    for (int k = 0; k < n; ++k) {
        const uint v = (uint)s0[2 * k] + (uint)s0[2 * k + 1] + (uint)s1[2 * k] + (uint)s1[2 * k + 1];
        d[k] = (uchar)((v + 2u) >> 2);
    }
}

/* 256-bin histogram of n pixels: item i counts pixels [i*chunk, min(n,(i+1)*chunk))
 * of frame f = get_global_id(1) (at img + f * stride) into a private histogram
 * and writes it to partial[(f * get_global_size(0) + i) * 256 ...]; the host
 * sums the rows.  Launch with local size 1 (no cross-item vectorisation, no
 * atomics). */
__kernel void histogram(__global const uchar *img, const ulong stride,
                        __global uint *partial,
                        const uint n, const uint chunk)
{
    const uint i = get_global_id(0);
    const size_t f = get_global_id(1);
    img += f * stride;
    partial += (f * get_global_size(0)) * 256u;
    uint h0[256], h1[256];
    for (int k = 0; k < 256; ++k) {
        h0[k] = 0u;
        h1[k] = 0u;
    }
    const uint start = i * chunk;
    uint end = start + chunk;
    if (end > n)
        end = n;
    uint p = start;
    /* two interleaved sub-histograms hide the store->load dependency of equal bins */
    for (; p + 2u <= end; p += 2u) {
        h0[img[p]]++;
        h1[img[p + 1u]]++;
    }
    if (p < end)
        h0[img[p]]++;
    __global uint *out = partial + (size_t)i * 256u;
    for (int k = 0; k < 256; ++k)
        out[k] = h0[k] + h1[k];
}

/* The bitmaps of one pyramid level for a whole bracket in one launch: item
 * (y, j) packs row y of frame groups[j].x (at img + groups[j].x * istride) at
 * each of its groups[j].z thresholds thr[b], b = groups[j].y ..
 * groups[j].y + groups[j].z - 1, into bitmap b: threshold words at
 * bits + b * bstride, valid words H * wpr words after them.  The row is read
 * from memory once and from cache for the further thresholds (the reference
 * frame has one per pair).  Global size (>= H rounded to the local size, groups). */
__kernel void pack(__global const uchar *img, const ulong istride,
                   __global uint *bits, const ulong bstride,
                   __global const int4 *groups, __global const int *thr,
                   const int W, const int H, const int wpr, const int excl)
{
    const int y = get_global_id(0);
    if (y >= H)
        return;
    const int4 g = groups[get_global_id(1)];
    __global const uchar *row = img + (size_t)g.x * istride + (size_t)y * W;
    for (int b = g.y; b < g.y + g.z; ++b) {
        __global uint *bo = bits + (size_t)b * bstride + (size_t)y * wpr;
        pack_row(row, bo, bo + (size_t)H * wpr, W, wpr, thr[b], excl);
    }
}

/* The 32 frame bits that land on ref pixels 32w .. 32w+31 for shift dx:
 * frame bit at x - dx, i.e. starting bit position 32*(w + q) + r with
 * q = floor(-dx / 32), r = (-dx) mod 32.  Words outside the row read as 0. */
inline uint fetch(__global const uint *row, const int wpr, const int w, const int q, const int r)
{
    const int i = w + q;
    const uint lo = (i >= 0 && i < wpr) ? row[i] : 0u;
    if (r == 0)
        return lo;
    const uint hi = (i + 1 >= 0 && i + 1 < wpr) ? row[i + 1] : 0u;
    return (lo >> r) | (hi << (32 - r));
}

/* 16 words at any 4-byte boundary (vload16 is lowered element by element, see above) */
typedef uint uint16u __attribute__((ext_vector_type(16), aligned(4)));
#define LDU16(p) (*(__global const uint16u *)(p))

inline uint16 fetch16(__global const uint *row, const int i, const int r)
{
    return (LDU16(row + i) >> (uint)r) | (LDU16(row + i + 1) << (uint)(32 - r));
}

/* Population count with operators only (SWAR, Hacker's Delight 5-1): PoCL's
 * popcount builtin is an out-of-line call.  popc16 sums the per-byte counts of
 * each lane (<= 32, no overflow) with the multiply. */
inline uint16 popc16(uint16 x)
{
    x = x - ((x >> (uint16)1u) & (uint16)0x55555555u);
    x = (x & (uint16)0x33333333u) + ((x >> (uint16)2u) & (uint16)0x33333333u);
    x = (x + (x >> (uint16)4u)) & (uint16)0x0f0f0f0fu;
    return (x * (uint16)0x01010101u) >> (uint16)24u;
}

inline uint popc(uint x)
{
    x = x - ((x >> 1) & 0x55555555u);
    x = (x & 0x33333333u) + ((x >> 2) & 0x33333333u);
    x = (x + (x >> 4)) & 0x0f0f0f0fu;
    return (x * 0x01010101u) >> 24;
}

inline uint hsum16(const uint16 v)
{
    const uint8 a = v.lo + v.hi;
    const uint4 b = a.lo + a.hi;
    const uint2 c = b.lo + b.hi;
    return c.x + c.y;
}

/* Scores of the 9 candidates (dx0 + cx, dy0 + cy), cx, cy in {-1, 0, 1}, for
 * one row y of the reference bitmaps.  The moving frame shifted by (dx, dy)
 * (shifted(x+dx, y+dy) = frame(x, y)) is compared with the reference, so ref
 * pixel (x, y) meets frame pixel (x - dx, y - dy).
 *   diff  = popcount((rb ^ fb) & rv & fv)      disagreeing valid bits
 *   count = popcount(rv & fv)                  valid bits (overlap, both outside band)
 * Candidate k = (cy + 1) * 3 + (cx + 1); partial[(p*H + y)*18 + 2k] = diff,
 * [.. + 2k+1] = count for pair p.  All pairs of a level in one launch: pair p =
 * pairs[p] = (reference bitmap, frame bitmap, dx0, dy0), bitmap b's threshold
 * words at bm + b * bstride and its valid words H * wpr words after them (as
 * pack writes them).  One item per reference row and pair (global size (>= H,
 * pairs)), looping over the row's words, 16 at a time where both source words
 * are inside the row; the host sums the per-row partial sums. */
__kernel void score9(__global const uint *bm, const ulong bstride,
                     __global const int4 *pairs,
                     __global uint *partial,
                     const int H, const int wpr)
{
    const int y = get_global_id(0);
    if (y >= H)
        return;
    const size_t p = get_global_id(1);
    const int4 pr = pairs[p];
    const int dx0 = pr.z, dy0 = pr.w;
    __global const uint *rbits = bm + (size_t)pr.x * bstride;
    __global const uint *rvalid = rbits + (size_t)H * wpr;
    __global const uint *fbits = bm + (size_t)pr.y * bstride;
    __global const uint *fvalid = fbits + (size_t)H * wpr;
    partial += p * (size_t)H * 18;
    uint acc[18];
    for (int k = 0; k < 18; ++k)
        acc[k] = 0u;
    __global const uint *rb_row = rbits + (size_t)y * wpr;
    __global const uint *rv_row = rvalid + (size_t)y * wpr;
    for (int cy = 0; cy < 3; ++cy) {
        const int fy = y - (dy0 + cy - 1);
        if (fy < 0 || fy >= H)
            continue;
        __global const uint *fb_row = fbits + (size_t)fy * wpr;
        __global const uint *fv_row = fvalid + (size_t)fy * wpr;
        for (int cx = 0; cx < 3; ++cx) {
            const int s = -(dx0 + cx - 1);
            const int q = s >> 5; /* arithmetic shift: floor division */
            const int r = s & 31;
            /* interior words: w + q >= 0 and w + q + 1 < wpr */
            int wlo = -q;
            if (wlo < 0)
                wlo = 0;
            int whi = wpr - q - 1;
            if (whi > wpr)
                whi = wpr;
            if (whi < wlo)
                whi = wlo;
            uint d = 0u, c = 0u;
            int w = 0;
            for (; w < wlo && w < wpr; ++w) {
                const uint m = rv_row[w] & fetch(fv_row, wpr, w, q, r);
                d += popc((rb_row[w] ^ fetch(fb_row, wpr, w, q, r)) & m);
                c += popc(m);
            }
            uint16 dv = (uint16)0u, cv = (uint16)0u;
            if (r == 0) {
                for (; w + 16 <= whi; w += 16) {
                    const uint16 m = LDU16(rv_row + w) & LDU16(fv_row + w + q);
                    dv += popc16((LDU16(rb_row + w) ^ LDU16(fb_row + w + q)) & m);
                    cv += popc16(m);
                }
            } else {
                for (; w + 16 <= whi; w += 16) {
                    const uint16 m = LDU16(rv_row + w) & fetch16(fv_row, w + q, r);
                    dv += popc16((LDU16(rb_row + w) ^ fetch16(fb_row, w + q, r)) & m);
                    cv += popc16(m);
                }
            }
            d += hsum16(dv);
            c += hsum16(cv);
            for (; w < wpr; ++w) {
                const uint m = rv_row[w] & fetch(fv_row, wpr, w, q, r);
                d += popc((rb_row[w] ^ fetch(fb_row, wpr, w, q, r)) & m);
                c += popc(m);
            }
            acc[2 * (cy * 3 + cx)] = d;
            acc[2 * (cy * 3 + cx) + 1] = c;
        }
    }
    __global uint *out = partial + (size_t)y * 18;
    for (int k = 0; k < 18; ++k)
        out[k] = acc[k];
}
