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

/* grey = (54 R + 183 G + 19 B) >> 8 */
inline uint grey_of(__global const uchar *p)
{
    return (54u * (uint)p[0] + 183u * (uint)p[1] + 19u * (uint)p[2]) >> 8;
}

/* RGB -> grey level 0 and the 2x2 box average level 1, one 2x2 block per item.
 * Global size: (ceil(W/2), ceil(H/2)).  Level 1 is (W/2) x (H/2) (floor); the
 * odd last row/column of level 0 is converted but not averaged. */
__kernel void grey_pyr(__global const uchar *rgb,
                       __global uchar *g0,
                       __global uchar *g1,
                       const int W, const int H)
{
    const int bx = get_global_id(0);
    const int by = get_global_id(1);
    const int x = 2 * bx, y = 2 * by;
    if (x >= W || y >= H)
        return;
    const int has_r = (x + 1 < W);
    const int has_d = (y + 1 < H);
    __global const uchar *row0 = rgb + ((size_t)y * W + x) * 3;
    const uint a = grey_of(row0);
    g0[(size_t)y * W + x] = (uchar)a;
    uint b = 0, c = 0, d = 0;
    if (has_r) {
        b = grey_of(row0 + 3);
        g0[(size_t)y * W + x + 1] = (uchar)b;
    }
    if (has_d) {
        __global const uchar *row1 = row0 + (size_t)W * 3;
        c = grey_of(row1);
        g0[(size_t)(y + 1) * W + x] = (uchar)c;
        if (has_r) {
            d = grey_of(row1 + 3);
            g0[(size_t)(y + 1) * W + x + 1] = (uchar)d;
        }
    }
    if (has_r && has_d)
        g1[(size_t)by * (W / 2) + bx] = (uchar)((a + b + c + d + 2u) >> 2);
}

/* 2x2 box average, rounded half up: dst(x,y) = (s(2x,2y)+s(2x+1,2y)+s(2x,2y+1)+s(2x+1,2y+1)+2)>>2.
 * Global size: (Wd, Hd) = (Ws/2, Hs/2). */
__kernel void downsample(__global const uchar *src,
                         __global uchar *dst,
                         const int Ws, const int Wd, const int Hd)
{
    const int x = get_global_id(0);
    const int y = get_global_id(1);
    if (x >= Wd || y >= Hd)
        return;
    __global const uchar *s = src + (size_t)(2 * y) * Ws + 2 * x;
    const uint v = (uint)s[0] + (uint)s[1] + (uint)s[Ws] + (uint)s[Ws + 1];
    dst[(size_t)y * Wd + x] = (uchar)((v + 2u) >> 2);
}

/* 256-bin histogram of n pixels: item i counts pixels [i*chunk, min(n,(i+1)*chunk))
 * into a private histogram and writes it to partial[i*256 ...]; the host sums
 * the rows.  Launch with local size 1 (no cross-item vectorisation, no atomics). */
__kernel void histogram(__global const uchar *img,
                        __global uint *partial,
                        const uint n, const uint chunk)
{
    const uint i = get_global_id(0);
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
 * the exclusion band) of every 32-pixel segment of row y.  One item per row
 * (global size >= H, rounded up to the local size).  Full words use 16-byte
 * vector compares; the 0/0xFF bytes of a compare are turned into 8 bits by
 * weighting byte k with bit k and summing the bytes with one multiply. */
__kernel void pack(__global const uchar *img,
                   __global uint *bits,
                   __global uint *valid,
                   const int W, const int H, const int wpr,
                   const int t, const int excl)
{
    const int y = get_global_id(0);
    if (y >= H)
        return;
    __global const uchar *row = img + (size_t)y * W;
    __global uint *bo = bits + (size_t)y * wpr;
    __global uint *vo = valid + (size_t)y * wpr;
    const int full = W / 32;
    const uchar16 tt = (uchar16)((uchar)t);
    const uchar16 ee = (uchar16)((uchar)excl);
    const ulong WT = 0x8040201008040201UL, MUL = 0x0101010101010101UL;
    for (int w = 0; w < full; ++w) {
        __global const uchar *p = row + 32 * w;
        const uchar16 g0 = vload16(0, p), g1 = vload16(1, p);
        const ulong2 b0 = ((as_ulong2(g0 > tt) & WT) * MUL) >> 56;
        const ulong2 b1 = ((as_ulong2(g1 > tt) & WT) * MUL) >> 56;
        const ulong2 v0 = ((as_ulong2(abs_diff(g0, tt) > ee) & WT) * MUL) >> 56;
        const ulong2 v1 = ((as_ulong2(abs_diff(g1, tt) > ee) & WT) * MUL) >> 56;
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

inline uint16 fetch16(__global const uint *row, const int i, const int r)
{
    return (vload16(0, row + i) >> (uint)r) | (vload16(0, row + i + 1) << (uint)(32 - r));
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
 * Candidate k = (cy + 1) * 3 + (cx + 1); partial[y*18 + 2k] = diff, [.. + 2k+1] = count.
 * One item per reference row (global size >= H), looping over the row's
 * words, 16 at a time where both source words are inside the row; the host
 * sums the per-row partial sums. */
__kernel void score9(__global const uint *rbits,
                     __global const uint *rvalid,
                     __global const uint *fbits,
                     __global const uint *fvalid,
                     __global uint *partial,
                     const int H, const int wpr,
                     const int dx0, const int dy0)
{
    const int y = get_global_id(0);
    if (y >= H)
        return;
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
                d += popcount((rb_row[w] ^ fetch(fb_row, wpr, w, q, r)) & m);
                c += popcount(m);
            }
            uint16 dv = (uint16)0u, cv = (uint16)0u;
            if (r == 0) {
                for (; w + 16 <= whi; w += 16) {
                    const uint16 m = vload16(0, rv_row + w) & vload16(0, fv_row + w + q);
                    dv += popcount((vload16(0, rb_row + w) ^ vload16(0, fb_row + w + q)) & m);
                    cv += popcount(m);
                }
            } else {
                for (; w + 16 <= whi; w += 16) {
                    const uint16 m = vload16(0, rv_row + w) & fetch16(fv_row, w + q, r);
                    dv += popcount((vload16(0, rb_row + w) ^ fetch16(fb_row, w + q, r)) & m);
                    cv += popcount(m);
                }
            }
            d += hsum16(dv);
            c += hsum16(cv);
            for (; w < wpr; ++w) {
                const uint m = rv_row[w] & fetch(fv_row, wpr, w, q, r);
                d += popcount((rb_row[w] ^ fetch(fb_row, wpr, w, q, r)) & m);
                c += popcount(m);
            }
            acc[2 * (cy * 3 + cx)] = d;
            acc[2 * (cy * 3 + cx) + 1] = c;
        }
    }
    __global uint *out = partial + (size_t)y * 18;
    for (int k = 0; k < 18; ++k)
        out[k] = acc[k];
}
