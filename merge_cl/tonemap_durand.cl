/* Durand & Dorsey 2002, "Fast Bilateral Filtering for the Display of
 * High-Dynamic-Range Images": base = bilateral(log10 I), I = (20R + 40G + B) / 61,
 * detail = log10 I - base, output log10 I' = (base - max base) * c + detail with
 * c = log10(contrast) / (max base - min base); colours keep their ratios to I.
 *
 * The bilateral filter is the bilateral grid of Chen, Paris & Durand 2007:
 * grid_splat accumulates (v, 1) into the nearest cell (spatial cell of CELL px,
 * range cell CR); grid_blur is a separable Gaussian along one grid axis (zero
 * outside); durand_scale slices the blurred grid trilinearly at (x/CELL,
 * y/CELL, (v - vmin)/CR), base = sum(w v) / sum(w), and writes the colour
 * scale k = I' / I = 10^((base - max base) * c - base) for tonemap.cl.
 *
 * Speed: log10 and exp10 are written with the
 * call-free tm_log2 / tm_exp2 below (log10 x = log2 x * log10 2, 10^y = 2^(y log2 10))
 * and clamp/min/max/fmax/floor are selects, so PoCL vectorises the per-pixel
 * kernels.
 */

#define POS(v) ((v) > 0.0f ? (v) : 0.0f)
#define LOG10_2 0.301029996f
#define LOG2_10 3.32192809f
#include "fastmath.cl"

kernel void log_intensity(global const float *restrict rgb, const int npix, const float delta,
                          global float *restrict logi)
{
    const int i = get_global_id(0);
    if (i >= npix)
        return;
    const float r = POS(rgb[3 * i]), g = POS(rgb[3 * i + 1]), b = POS(rgb[3 * i + 2]);
    logi[i] = LOG10_2 * tm_log2((20.0f * r + 40.0f * g + b) / 61.0f + delta);
}

/* One work-item per spatial cell (gx, gy): it owns its column of nz cells, so no atomics.
 * Pixel x belongs to gx = (x + cell/2) / cell (integer division). */
kernel void grid_splat(global const float *restrict logi, const int w, const int h, const int cell,
                       const int nx, const int ny, const int nz, const float vmin, const float inv_cr,
                       global float2 *restrict grid)
{
    const int gx = get_global_id(0), gy = get_global_id(1);
    if (gx >= nx || gy >= ny)
        return;
    global float2 *col = grid + ((size_t)gy * nx + gx) * nz;
    for (int z = 0; z < nz; ++z)
        col[z] = (float2)(0.0f, 0.0f);
    const int x0 = max(gx * cell - cell / 2, 0), x1 = min(gx * cell - cell / 2 + cell, w);
    const int y0 = max(gy * cell - cell / 2, 0), y1 = min(gy * cell - cell / 2 + cell, h);
    for (int y = y0; y < y1; ++y)
        for (int x = x0; x < x1; ++x) {
            const float v = logi[(size_t)y * w + x];
            const int z = clamp((int)floor((v - vmin) * inv_cr + 0.5f), 0, nz - 1);
            col[z] += (float2)(v, 1.0f);
        }
}

/* Gaussian along one axis of the (ny, nx, nz) grid; stride = 1 (z), nz (x) or nx*nz (y). */
kernel void grid_blur(global const float2 *restrict src, global float2 *restrict dst,
                      const int n_total, const int len, const int stride,
                      constant float *weights, const int r)
{
    const int i = get_global_id(0);
    if (i >= n_total)
        return;
    const int pos = (i / stride) % len;
    float2 acc = (float2)(0.0f, 0.0f);
    for (int j = -r; j <= r; ++j) {
        const int q = pos + j;
        if (q >= 0 && q < len)
            acc += weights[j + r] * src[i + j * stride];
    }
    dst[i] = acc;
}

inline float2 grid_at(global const float2 *grid, int nx, int nz, int gx, int gy, int gz)
{
    return grid[((size_t)gy * nx + gx) * nz + gz];
}

kernel void durand_slice(global const float *restrict logi, global const float2 *restrict grid,
                         const int w, const int h, const int cell, const int nx, const int ny, const int nz,
                         const float vmin, const float inv_cr, global float *restrict base)
{
    const int x = get_global_id(0), y = get_global_id(1);
    if (x >= w || y >= h)
        return;
    const size_t i = (size_t)y * w + x;
    const float v = logi[i];
    /* x / cell and y / cell are inside the grid by construction (grid_dims) */
    const float fx = (float)x / cell, fy = (float)y / cell;
    const float fz0 = (v - vmin) * inv_cr;
    const float fz = fz0 < 0.0f ? 0.0f : (fz0 > (float)(nz - 1) ? (float)(nz - 1) : fz0);
    const int ix = (int)fx, iy = (int)fy, iz = (int)fz;
    const int x0 = ix < nx - 2 ? ix : nx - 2, y0 = iy < ny - 2 ? iy : ny - 2, z0 = iz < nz - 2 ? iz : nz - 2;
    const float tx = fx - x0, ty = fy - y0, tz = fz - z0;
    float2 acc = (float2)(0.0f, 0.0f);
    for (int dy = 0; dy < 2; ++dy)
        for (int dx = 0; dx < 2; ++dx)
            for (int dz = 0; dz < 2; ++dz) {
                const float wgt = (dx ? tx : 1.0f - tx) * (dy ? ty : 1.0f - ty) * (dz ? tz : 1.0f - tz);
                acc += wgt * grid_at(grid, nx, nz, x0 + dx, y0 + dy, z0 + dz);
            }
    base[i] = acc.y > 1e-12f ? acc.x / acc.y : v;
}

kernel void durand_scale(global const float *restrict base, const int npix, const float bmax,
                         const float factor, global float *restrict k)
{
    const int i = get_global_id(0);
    if (i >= npix)
        return;
    const float b = base[i];
    k[i] = tm_exp2(LOG2_10 * ((b - bmax) * factor - b));
}
