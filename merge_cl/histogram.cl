/* Per-channel 256-bin code histograms of 8-bit frames (grey or interleaved RGB).
 *
 * Built with -DCH=1 (grey) or -DCH=3 (RGB).  Item i of a launch counts the
 * pixels [i*chunk, min(npix, (i+1)*chunk)) of one frame into private
 * histograms and writes their sum to partial[(first + i) * CH * 256 ...] (channel-major,
 * 256 bins per channel); the host sums the rows.  Launch with local size 1:
 * no cross-item vectorisation, no atomics.
 *
 * Speed: four pixels a step, each into its own sub-histogram, so that runs of
 * equal codes (flat sky, clipped areas) do not chain each increment to the
 * store of the one before (store-to-load forwarding) — close to one
 * increment per cycle per core on PoCL's CPU device.
 * Bytes are read one by one: unpacking vector loads costs more than the loads. */

#ifndef CH
#error "build with -DCH=1 or -DCH=3"
#endif

#define NB (CH * 256)

__kernel void code_histogram(__global const uchar *img, const uint npix, const uint chunk,
                             __global uint *partial, const uint first)
{
    const uint i = get_global_id(0);
    const uint p0 = i * chunk;
    const uint p1 = (npix - p0 < chunk) ? npix : p0 + chunk; /* p0 + chunk may pass 2^32 */
    uint h[4 * NB];
    for (int k = 0; k < 4 * NB; ++k)
        h[k] = 0u;
    __global const uchar *q = img + (size_t)CH * p0;
    __global const uchar *const end = img + (size_t)CH * p1;
#if CH == 3
    for (; q + 12 <= end; q += 12) {
        h[q[0]]++;            h[256 + q[1]]++;      h[512 + q[2]]++;
        h[NB + q[3]]++;       h[NB + 256 + q[4]]++; h[NB + 512 + q[5]]++;
        h[2 * NB + q[6]]++;   h[2 * NB + 256 + q[7]]++;  h[2 * NB + 512 + q[8]]++;
        h[3 * NB + q[9]]++;   h[3 * NB + 256 + q[10]]++; h[3 * NB + 512 + q[11]]++;
    }
    for (; q < end; q += 3) {
        h[q[0]]++;
        h[256 + q[1]]++;
        h[512 + q[2]]++;
    }
#else
    for (; q + 4 <= end; q += 4) {
        h[q[0]]++;
        h[NB + q[1]]++;
        h[2 * NB + q[2]]++;
        h[3 * NB + q[3]]++;
    }
    for (; q < end; ++q)
        h[q[0]]++;
#endif
    __global uint *out = partial + ((size_t)first + i) * NB;
    for (int k = 0; k < NB; ++k)
        out[k] = h[k] + h[NB + k] + h[2 * NB + k] + h[3 * NB + k];
}
