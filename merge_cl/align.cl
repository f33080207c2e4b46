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
 * pointer to element-wise accesses (measured: three uchar16 vloads per 16 RGB
 * pixels 9 ms per 12 MP frame, the same loads through a uchar16 pointer 3 ms).
 * Built with -DALIGNED16 (the host does so only when every row these kernels
 * touch starts on a 16-byte boundary: width a multiple of 16 and an aligned
 * frame) the accesses go through vector pointers. */
#ifdef ALIGNED16
#define LD16(k, p) (((__global const uchar16 *)(p))[k])
#define ST16(v, k, p) (((__global uchar16 *)(p))[k] = (v))
#define ST8(v, k, p) (((__global uchar8 *)(p))[k] = (v))
#else
#define LD16(k, p) vload16(k, p)
#define ST16(v, k, p) vstore16(v, k, p)
#define ST8(v, k, p) vstore8(v, k, p)
#endif

/* a 64-byte vector at any byte address (clang extended vector; OpenCL C stops at 16) */
typedef uchar uchar64u __attribute__((ext_vector_type(64), aligned(1)));

/* grey = (54 R + 183 G + 19 B) >> 8 */
inline uint grey_of(__global const uchar *p)
{
    return (54u * (uint)p[0] + 183u * (uint)p[1] + 19u * (uint)p[2]) >> 8;
}

/* ---- fused level 0/1 pass (issue 7) ------------------------------------
 * One work-item per RP row pairs: RGB -> grey level 0, the 2x2 level 1 and
 * both levels' 256-bin histograms, in one read of the frame.  16 pixels per
 * step: three uchar16 loads of interleaved RGB deinterleaved with swizzles,
 * grey computed on even/odd bytes as ushort8 (54+183+19 = 256, so
 * 54 R + 183 G + 19 B <= 65280 fits), even + odd grey of a row is the
 * horizontal half of the 2x2 sum.  Operators only besides vload/vstore
 * (PoCL's builtins are out-of-line calls, bench/NOTES.md).
 * Built with -DNO_HIST0 (every pyramid with a level 1: the level-0 thresholds
 * come from level 1's histogram, merge_cl/align.py) the level-0 histogram is
 * left out: its 12 M scalar increments per 12 MP frame were 7 of the pass's
 * 11 ms; its part of partial[] is then zeros.
 * Histograms are private per item (four interleaved sub-histograms for level
 * 0, two for level 1, hiding the store->load dependency of equal bins) and
 * written to partial[item * 512 + (0..255 level 0, 256..511 level 1)]; the
 * host sums the rows.  Exact: the integer formulas of grey_of and downsample
 * (tests/test_align.py compares levels and histograms with numpy).
 * Global size: ceil(ceil(H/2) / RP), local size 1. */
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
    h[0][v.s0]++; h[1][v.s1]++; h[0][v.s2]++; h[1][v.s3]++; \
    h[0][v.s4]++; h[1][v.s5]++; h[0][v.s6]++; h[1][v.s7]++; } while (0)

__kernel void grey_pyr_hist(__global const uchar *rgb,
                            __global uchar *g0,
                            __global uchar *g1,
                            __global uint *partial,
                            const int W, const int H)
{
    const int item = get_global_id(0);
    const int ylo = item * 2 * RP;
    if (ylo >= H)
        return;
    uint h0[4][256], h1[2][256];
    for (int k = 0; k < 256; ++k) {
        h0[0][k] = 0u; h0[1][k] = 0u; h0[2][k] = 0u; h0[3][k] = 0u;
        h1[0][k] = 0u; h1[1][k] = 0u;
    }
    const int W1 = W / 2;
    const int nv = W / 16;
    for (int rp = 0; rp < RP; ++rp) {
        const int y = ylo + 2 * rp;
        if (y >= H)
            break;
        const int two = (y + 1 < H);
        __global const uchar *s0 = rgb + (size_t)y * W * 3;
        __global const uchar *s1 = two ? s0 + (size_t)W * 3 : s0;
        __global uchar *d0 = g0 + (size_t)y * W;
        __global uchar *d1 = d0 + W;
        __global uchar *e = g1 + (size_t)(y / 2) * W1;
        int v = 0;
        for (; v < nv; ++v) {
            ushort8 pa, pb;
            const uchar16 a = grey16(s0 + 48 * v, &pa);
            const uchar16 b = grey16(s1 + 48 * v, &pb);
            ST16(a, v, d0);
#ifndef NO_HIST0
            H4(h0, a);
#endif
            if (two) {
                ST16(b, v, d1);
#ifndef NO_HIST0
                H4(h0, b);
#endif
                const uchar8 m = as_uchar16((pa + pb + (ushort8)2u) >> (ushort8)2u).even;
                ST8(m, v, e);
                H2(h1, m);
            }
        }
        for (int x = 16 * nv; x < W; ++x) {
            const uint a = grey_of(s0 + 3 * x);
            d0[x] = (uchar)a;
#ifndef NO_HIST0
            h0[0][a]++;
#endif
            if (two) {
                const uint b = grey_of(s1 + 3 * x);
                d1[x] = (uchar)b;
#ifndef NO_HIST0
                h0[1][b]++;
#endif
            }
        }
        if (two) {
            for (int bx = 8 * nv; bx < W1; ++bx) {
                const uint m = ((uint)d0[2 * bx] + (uint)d0[2 * bx + 1] + (uint)d1[2 * bx]
                                + (uint)d1[2 * bx + 1] + 2u) >> 2;
                e[bx] = (uchar)m;
                h1[0][m]++;
            }
        }
    }
    __global uint *out = partial + (size_t)item * 512u;
    for (int k = 0; k < 256; ++k) {
        out[k] = h0[0][k] + h0[1][k] + h0[2][k] + h0[3][k];
        out[256 + k] = h1[0][k] + h1[1][k];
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

/* Threshold word (bit g > t) and valid word (bit |g - t| > excl, i.e. outside
 * the exclusion band) of every 32-pixel segment of one row, into bo[] and vo[].
 * Full words use vector compares; the 0/0xFF bytes of a compare are turned
 * into 8 bits by weighting byte k with bit k and summing the bytes with one
 * multiply. */
inline void pack_row(__global const uchar *row, __global uint *bo, __global uint *vo,
                     const int W, const int wpr, const int t, const int excl)
{
    const int full = W / 32;
    const uchar16 tt = (uchar16)((uchar)t);
    /* |g - t| > excl  <=>  g > t + excl  or  g < t - excl (bounds clamped to 0..255:
     * nothing is > 255 or < 0); operators only (abs_diff is an out-of-line call) */
    const uchar16 hh = (uchar16)((uchar)min(t + excl, 255));
    const uchar16 ll = (uchar16)((uchar)max(t - excl, 0));
    const ulong WT = 0x8040201008040201UL, MUL = 0x0101010101010101UL;
    int w = 0;
    /* 64 pixels at a time as one 512-bit vector: the same byte-weight multiply on
     * ulong8, the eight mask bytes narrowed to one 64-bit word (two output words) */
    const uchar64u t64 = (uchar64u)((uchar)t), h64 = (uchar64u)((uchar)min(t + excl, 255)),
                   l64 = (uchar64u)((uchar)max(t - excl, 0));
    for (; w + 2 <= full; w += 2) {
        const uchar64u g = *(__global const uchar64u *)(row + 32 * w);
        const ulong8 b = ((__builtin_astype(g > t64, ulong8) & WT) * MUL) >> 56;
        const ulong8 v = ((__builtin_astype((g > h64) | (g < l64), ulong8) & WT) * MUL) >> 56;
        const uint2 bw = as_uint2(convert_uchar8(b));
        const uint2 vw = as_uint2(convert_uchar8(v));
        bo[w] = bw.x;
        bo[w + 1] = bw.y;
        vo[w] = vw.x;
        vo[w + 1] = vw.y;
    }
    for (; w < full; ++w) {
        __global const uchar *p = row + 32 * w;
        const uchar16 g0 = LD16(0, p), g1 = LD16(1, p);
        const ulong2 b0 = ((as_ulong2(g0 > tt) & WT) * MUL) >> 56;
        const ulong2 b1 = ((as_ulong2(g1 > tt) & WT) * MUL) >> 56;
        const ulong2 v0 = ((as_ulong2((g0 > hh) | (g0 < ll)) & WT) * MUL) >> 56;
        const ulong2 v1 = ((as_ulong2((g1 > hh) | (g1 < ll)) & WT) * MUL) >> 56;
        bo[w] = (uint)(b0.x | (b0.y << 8) | (b1.x << 16) | (b1.y << 24));
        vo[w] = (uint)(v0.x | (v0.y << 8) | (v1.x << 16) | (v1.y << 24));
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
