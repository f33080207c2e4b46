/* Call-free log2 / exp2 shared by the tone-mapping programs.
 * Included textually by merge_cl.context.program (`#include "fastmath.cl"`),
 * so each program's source — and PoCL's cache key — contains it. */

#ifndef HDRCAP_FASTMATH_CL
#define HDRCAP_FASTMATH_CL

/* log2 and exp2 from arithmetic and bit operations only. PoCL's log2/exp2
 * are out-of-line library calls, and a call in the body stops the work-item
 * loop from being vectorised. x > 0 finite (normal or not):
 *   log2 x = e + log2 m, m in [sqrt(1/2), sqrt 2), ln m = 2 atanh t,
 *   t = (m - 1) / (m + 1), |t| < 0.1716, series to t^9 (truncation < 4e-10);
 *   2^x = 2^n 2^f, n = round(x), |f| <= 1/2, Taylor of e^(f ln 2) to degree 7
 *   (truncation < 6e-9 relative), 2^n assembled in the exponent bits
 *   (x clamped to [-126, 127]).  Abramowitz & Stegun 4.1.28 (atanh series)
 *   and 4.2.1 (exponential series). */
inline float tm_log2(float x)
{
    const float xs = x < 1.17549435e-38f ? x * 16777216.0f : x;   /* subnormal: scale by 2^24 */
    const int bits = as_int(xs);
    int e = ((bits >> 23) & 0xff) - 127 - (x < 1.17549435e-38f ? 24 : 0);
    float m = as_float((bits & 0x007fffff) | 0x3f800000);          /* [1, 2) */
    const int big = m > 1.41421356f;
    m = big ? 0.5f * m : m;
    e += big;
    const float t = (m - 1.0f) / (m + 1.0f), t2 = t * t;
    const float s = t * (2.0f + t2 * (0.666666667f + t2 * (0.4f + t2 * (0.285714286f + t2 * 0.222222222f))));
    return (float)e + s * 1.44269504f;
}

inline float tm_exp2(float x)
{
    const float xc = x < -126.0f ? -126.0f : (x > 127.0f ? 127.0f : x);
    const int n = (int)(xc + (xc >= 0.0f ? 0.5f : -0.5f));
    const float f = (xc - (float)n) * 0.693147181f;
    const float p = 1.0f + f * (1.0f + f * (0.5f + f * (0.166666667f + f * (0.0416666667f
                    + f * (0.00833333333f + f * (0.00138888889f + f * 0.000198412698f))))));
    return p * as_float((n + 127) << 23);
}

/* e^x = 2^n e^r, n = rint(x / ln 2), r = x - n ln 2 by Cody and Waite's two-part
 * ln 2 (the high part's 12 significant bits make n * LN2_HI exact), Taylor of e^r
 * to degree 7 in Estrin's scheme. Max relative error 1.7e-7 over |x| <= 20, where
 * tm_exp2(x * log2 e) reaches 9.9e-7 from rounding the product. The scalar form
 * of merge.cl's exp_v (same operations), so the scalar and vector merge kernels
 * agree to rounding. x clamped to [ln 2^-126, 88]. Cody & Waite 1980, ch. 6. */
inline float tm_exp(float x)
{
    const float xc = x < -87.33654f ? -87.33654f : (x > 88.0f ? 88.0f : x);
    const float n = rint(xc * 1.44269504088896341f);
    const float r = (xc - n * 0.693145751953125f) - n * 1.4286068202862268e-6f;
    const float r2 = r * r;
    const float p = ((1.0f + r) + r2 * (0.5f + r * (1.0f / 6.0f)))
                    + (r2 * r2) * (((1.0f / 24.0f) + r * (1.0f / 120.0f)) + r2 * ((1.0f / 720.0f) + r * (1.0f / 5040.0f)));
    return p * as_float(((int)n + 127) << 23);
}

/* tm_exp on vectors (the same operations lane by lane): tm_exp_8, tm_exp_16 -- the
 * merge kernels' exp; the short chain matters there: their two exps per pixel sit
 * on the critical path. rint of the vector is taken in line as (y + 1.5 * 2^23) -
 * 1.5 * 2^23, exact for |y| < 2^22 (here |y| <= 127): the sum lies where the float
 * spacing is 1, so round-to-nearest-even makes it rint(y) + 1.5 * 2^23 and the
 * difference is exact -- the value rint gives, but PoCL's vector rint is an
 * out-of-line library call per vector. y is its own statement, so the multiply is
 * not contracted with the add into one fused rounding. */
#define TM_EXP_VEC(N) \
inline float##N tm_exp_##N(const float##N x) \
{ \
    float##N xc = x < -87.33654f ? (float##N)(-87.33654f) : x; \
    xc = xc > 88.0f ? (float##N)(88.0f) : xc; \
    const float##N y = xc * 1.44269504088896341f; \
    const float##N n = (y + 12582912.0f) - 12582912.0f; \
    const float##N r = (xc - n * 0.693145751953125f) - n * 1.4286068202862268e-6f; \
    const float##N r2 = r * r; \
    const float##N p = ((1.0f + r) + r2 * (0.5f + r * (1.0f / 6.0f))) \
                       + (r2 * r2) * (((1.0f / 24.0f) + r * (1.0f / 120.0f)) + r2 * ((1.0f / 720.0f) + r * (1.0f / 5040.0f))); \
    return p * as_float##N((convert_int##N(n) + 127) << 23); \
}
TM_EXP_VEC(8)
TM_EXP_VEC(16)
#undef TM_EXP_VEC

/* tm_log2 on vectors (the same operations lane by lane): tm_log2_8, tm_log2_16 */
#define TM_LOG2_VEC(N) \
inline float##N tm_log2_##N(const float##N x) \
{ \
    const int##N sub = x < 1.17549435e-38f; \
    const float##N xs = sub ? x * 16777216.0f : x; \
    const int##N bits = as_int##N(xs); \
    int##N e = ((bits >> 23) & 0xff) - 127 - (sub & 24); \
    float##N m = as_float##N((bits & 0x007fffff) | 0x3f800000); \
    const int##N big = m > 1.41421356f; \
    m = big ? 0.5f * m : m; \
    e += big & 1; \
    const float##N t = (m - 1.0f) / (m + 1.0f), t2 = t * t; \
    const float##N s = t * (2.0f + t2 * (0.666666667f + t2 * (0.4f + t2 * (0.285714286f + t2 * 0.222222222f)))); \
    return convert_float##N(e) + s * 1.44269504f; \
}
TM_LOG2_VEC(8)
TM_LOG2_VEC(16)
#undef TM_LOG2_VEC

#endif
