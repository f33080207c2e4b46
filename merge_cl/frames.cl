/* The frame arguments shared by the merge and ghost kernels (included by
 * merge_cl.context.program): up to MAX_FRAMES frames, each its own buffer so
 * the host passes the callers' arrays without stacking them into one copy;
 * unused slots get any valid buffer and are never read. */

#ifndef HDRCAP_FRAMES_CL
#define HDRCAP_FRAMES_CL

#ifndef MAX_FRAMES
#define MAX_FRAMES 32
#endif

#ifdef IS16
typedef ushort pix_t;
#else
typedef uchar pix_t;
#endif

#define FRAME_PARAM(i) global const pix_t *restrict f##i
#define FRAME_PARAMS \
    FRAME_PARAM(0), FRAME_PARAM(1), FRAME_PARAM(2), FRAME_PARAM(3), \
    FRAME_PARAM(4), FRAME_PARAM(5), FRAME_PARAM(6), FRAME_PARAM(7), \
    FRAME_PARAM(8), FRAME_PARAM(9), FRAME_PARAM(10), FRAME_PARAM(11), \
    FRAME_PARAM(12), FRAME_PARAM(13), FRAME_PARAM(14), FRAME_PARAM(15), \
    FRAME_PARAM(16), FRAME_PARAM(17), FRAME_PARAM(18), FRAME_PARAM(19), \
    FRAME_PARAM(20), FRAME_PARAM(21), FRAME_PARAM(22), FRAME_PARAM(23), \
    FRAME_PARAM(24), FRAME_PARAM(25), FRAME_PARAM(26), FRAME_PARAM(27), \
    FRAME_PARAM(28), FRAME_PARAM(29), FRAME_PARAM(30), FRAME_PARAM(31)
#define FRAME_POINTERS { \
    f0, f1, f2, f3, f4, f5, f6, f7, f8, f9, f10, f11, f12, f13, f14, f15, \
    f16, f17, f18, f19, f20, f21, f22, f23, f24, f25, f26, f27, f28, f29, f30, f31}

#endif
